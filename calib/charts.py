"""Synthetic photos of calibration targets through a known camera, for the calibration
tests and fixtures: a ChArUco board seen through a distorted COLMAP camera, and an
X-Rite ColorChecker 24 placed by a homography.

Images are linear reflectance (the fraction of the light a surface returns); the caller
multiplies by the illumination in photo units and passes them to fixtures.rawsim.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from core.camera import unproject


def rotation_from_euler_deg(x_deg: float, y_deg: float, z_deg: float) -> np.ndarray:
    """(3, 3) rotation R = Rz @ Ry @ Rx from angles in degrees about the camera axes."""
    ax, ay, az = np.radians([x_deg, y_deg, z_deg])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _pixel_grid(width: int, height: int, supersample: int) -> np.ndarray:
    """(H*s, W*s, 2) COLMAP pixel coordinates of an s x s grid of sub-pixel centres."""
    offsets = (np.arange(supersample) + 0.5) / supersample
    u = (np.arange(width)[:, None] + offsets[None, :]).ravel()
    v = (np.arange(height)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def _box_down(image: np.ndarray, s: int) -> np.ndarray:
    h, w = image.shape[0] // s, image.shape[1] // s
    return image.reshape(h, s, w, s, *image.shape[2:]).mean(axis=(1, 3))


def _rays(model: str, params: Sequence[float], width: int, height: int, supersample: int,
          step: int = 8) -> np.ndarray:
    """(H*s, W*s, 3) camera-frame rays of the sub-pixel centres. The exact (iterative)
    unprojection runs on every `step`-th sub-pixel and is interpolated bilinearly in
    between: the distortion field is smooth, so the interpolation error stays far below
    1e-3 px, at a small fraction of the cost."""
    import cv2

    hs, ws = height * supersample, width * supersample
    coarse_i = np.arange(0, hs + step, step)
    coarse_j = np.arange(0, ws + step, step)
    jj, ii = np.meshgrid(coarse_j, coarse_i)
    uv = np.stack([(jj + 0.5) / supersample, (ii + 0.5) / supersample], axis=-1)
    coarse = unproject(model, params, uv)
    coarse = (coarse[..., :2] / coarse[..., 2:3]).astype(np.float64)
    map_x = np.tile((np.arange(ws) / step).astype(np.float32), (hs, 1))
    map_y = np.tile((np.arange(hs) / step).astype(np.float32)[:, None], (1, ws))
    xy = np.stack([cv2.remap(np.ascontiguousarray(coarse[..., k]), map_x, map_y, cv2.INTER_LINEAR)
                   for k in range(2)], axis=-1)
    rays = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def plane_hits(model: str, params: Sequence[float], width: int, height: int, R: np.ndarray, t: np.ndarray,
               supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each sub-pixel ray of a camera meets the plane z = 0 of a target frame.

    R, t: target-to-camera pose (x_cam = R x_target + t). Returns (H*s, W*s, 2) target
    coordinates (x, y) and a (H*s, W*s) bool of rays that hit the plane in front.
    """
    rays = _rays(model, params, width, height, supersample)  # camera frame
    # Ray x_cam = lambda d; in target frame x = R^T (lambda d - t); z = 0 gives lambda.
    d_t = rays @ R  # R^T d, as rows
    o_t = -R.T @ t
    lam = -o_t[2] / np.where(np.abs(d_t[..., 2]) > 1e-12, d_t[..., 2], np.nan)
    hit = np.isfinite(lam) & (lam > 0)
    xy = o_t[None, None, :2] + lam[..., None] * d_t[..., :2]
    return xy, hit


def render_charuco(board, pixels_per_square: int, model: str, params: Sequence[float], width: int,
                   height: int, R: np.ndarray, t: np.ndarray, background: float = 0.3,
                   supersample: int = 3) -> np.ndarray:
    """A ChArUco board photographed by a (distorted) camera, as reflectance (H, W).

    The board texture is OpenCV's own `board.generateImage` (white 0.85, black 0.04
    reflectance); its frame is OpenCV's board frame (origin at the top-left chessboard
    corner, x right, y down, z = 0), placed by R, t. Each pixel averages supersample^2
    rays through the exact COLMAP OPENCV distortion (core.camera.unproject).
    """
    import cv2

    sx, sy = board.getChessboardSize()
    length = board.getSquareLength()
    margin = pixels_per_square
    tex = board.generateImage((sx * pixels_per_square + 2 * margin, sy * pixels_per_square + 2 * margin),
                              marginSize=margin, borderBits=1)
    tex = 0.04 + (0.85 - 0.04) * tex.astype(np.float32) / 255.0
    xy, hit = plane_hits(model, params, width, height, R, t, supersample)
    # Board units -> texture pixel coordinates (OpenCV convention: centres at integers).
    map_x = (margin + xy[..., 0] / length * pixels_per_square - 0.5).astype(np.float32)
    map_y = (margin + xy[..., 1] / length * pixels_per_square - 0.5).astype(np.float32)
    map_x[~hit] = -1e6
    map_y[~hit] = -1e6
    # The white margin around the squares is part of the printed sheet.
    sheet = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    image = np.where(sheet < 0, background, sheet)
    return _box_down(image.astype(np.float64), supersample)


def render_colorchecker(reflectance: np.ndarray, corners_uv: np.ndarray, width: int, height: int,
                        background: Sequence[float] = (0.18, 0.18, 0.18), frame: float = 0.03,
                        supersample: int = 3) -> np.ndarray:
    """An X-Rite ColorChecker 24 as linear reflectance (H, W, 3).

    reflectance: (24, 3) patch colours in reading order. corners_uv: (4, 2) COLMAP pixel
    positions of the patch grid's corners (dark skin, bluish green, black, white corner).
    The chart's geometry follows the Classic: square patches at a pitch of 1, each 0.84
    wide, on a black frame of reflectance `frame` extending 0.3 pitch beyond the grid.
    """
    import cv2

    grid = np.array([[0, 0], [6, 0], [6, 4], [0, 4]], dtype=np.float32)
    h_img_from_grid = cv2.getPerspectiveTransform(grid, np.asarray(corners_uv, dtype=np.float32))
    h_grid_from_img = np.linalg.inv(h_img_from_grid)
    uv = _pixel_grid(width, height, supersample).reshape(-1, 2)
    g = cv2.perspectiveTransform(uv[None].astype(np.float64), h_grid_from_img)[0]
    gx, gy = g[:, 0], g[:, 1]
    col, row = np.floor(gx), np.floor(gy)
    fx, fy = gx - col, gy - row
    in_grid = (col >= 0) & (col < 6) & (row >= 0) & (row < 4)
    in_patch = in_grid & (np.abs(fx - 0.5) < 0.42) & (np.abs(fy - 0.5) < 0.42)
    on_chart = (gx > -0.3) & (gx < 6.3) & (gy > -0.3) & (gy < 4.3)
    out = np.tile(np.asarray(background, dtype=np.float64), (uv.shape[0], 1))
    out[on_chart] = frame
    k = (row * 6 + col)[in_patch].astype(int)
    out[in_patch] = np.asarray(reflectance, dtype=np.float64)[k]
    return _box_down(out.reshape(height * supersample, width * supersample, 3), supersample)
