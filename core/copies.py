"""Reduced copies of photos, and COLMAP models moved between a photo's pixels and its
copy's: what pose hands COLMAP and register fits its edges on, so that both work at the
resolution their job needs (at most a few megapixels) whatever the camera's size.

A copy reduced by f x f block means maps exactly, in COLMAP's convention (origin at the
image's top-left corner, pixel (i, j) centred at (j + 0.5, i + 0.5)), as u = f u_copy:
copy pixel j covers pixels [f j, f j + f), centred at f (j + 0.5). So a model moves
between the two by scaling its focal lengths, principal point and feature positions, with
no half-pixel term; distortion acts on normalized coordinates and is unchanged."""

from __future__ import annotations

import numpy as np

from core.errors import StageError

FOCAL_AND_CENTRE = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 3, "RADIAL": 3, "OPENCV": 4,
                    "FULL_OPENCV": 4, "SIMPLE_RADIAL_FISHEYE": 3, "RADIAL_FISHEYE": 3, "OPENCV_FISHEYE": 4}
"""COLMAP camera model -> how many leading parameters are pixel lengths (focal lengths and
principal point); the rest act on normalized coordinates."""


def rescale_reconstruction(rec, factor: float, size: tuple[int, int]) -> None:
    """Express a COLMAP reconstruction in pixels `factor` times smaller, for images of
    `size` (width, height), in place: f takes a model of copies reduced by f (module
    docstring) to the unreduced photos' pixels, 1 / f back. Focal lengths, principal point
    and every feature position scale by `factor`; distortion parameters, the poses and 3D
    points are unchanged; the points' reprojection errors are recomputed in the new pixels."""
    for cam in rec.cameras.values():
        name = cam.model.name
        if name not in FOCAL_AND_CENTRE:
            raise StageError(f"cannot rescale COLMAP camera model {name}")
        p = np.asarray(cam.params, dtype=np.float64).copy()
        p[:FOCAL_AND_CENTRE[name]] *= factor
        cam.params = p
        cam.width, cam.height = int(size[0]), int(size[1])
    for img in rec.images.values():
        # Point2DList holds references: the positions change in the reconstruction itself.
        for pt in img.points2D:
            pt.xy = np.asarray(pt.xy, dtype=np.float64) * factor
    rec.update_point_3d_errors()


def reduction_factor(height: int, width: int, max_size: int) -> int:
    """The smallest integer f with max(height, width) / f <= max_size (1 when max_size is 0
    or the image already fits)."""
    if max_size <= 0 or max(height, width) <= max_size:
        return 1
    return int(-(-max(height, width) // max_size))


def reduce_view(lum: np.ndarray, mask: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """Luminance (H, W) and mask (H, W) -> their f x f block means (H // f, W // f) float32
    and the blocks whose pixels are all valid; trailing rows and columns that fill no
    block are dropped (so reduced pixel j covers [f j, f j + f)). NaN counts as 0 in a
    block; factor 1 returns the inputs as they are."""
    if factor == 1:
        return lum, mask
    import cv2

    lum = np.nan_to_num(np.asarray(lum, dtype=np.float32), nan=0.0)
    h, w = (lum.shape[0] // factor) * factor, (lum.shape[1] // factor) * factor
    # INTER_AREA at an integer factor is exactly the f x f block mean.
    small = cv2.resize(lum[:h, :w], (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    valid = cv2.resize(mask[:h, :w].astype(np.float32), (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return small, valid >= 1.0 - 1e-6
