"""Camera models (COLMAP/OpenCV conventions) and the cameras.json schema of CAPTURE.md.

Frames: x right, y down, z forward; x_cam = R x_world + t. Pixel coordinates are
COLMAP's: the centre of pixel (row i, column j) is at (u, v) = (j + 0.5, i + 0.5).
Distortion follows COLMAP's models exactly (colmap/src/colmap/sensor/models.h).
"""

from __future__ import annotations

from dataclasses import dataclass, field, asdict
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import CaptureError
from .files import read_json, write_json

# name -> parameter names, in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}


def check_model(model: str, params: Sequence[float], where: str = "camera") -> np.ndarray:
    """Validate a COLMAP model name and its parameter count; return params as float64."""
    if model not in CAMERA_MODELS:
        raise CaptureError(f"{where}: camera model {model!r} is not one of {', '.join(CAMERA_MODELS)}")
    params = np.asarray(params, dtype=np.float64).ravel()
    if params.size != len(CAMERA_MODELS[model]):
        raise CaptureError(
            f"{where}: model {model} takes {len(CAMERA_MODELS[model])} params "
            f"({', '.join(CAMERA_MODELS[model])}), got {params.size}"
        )
    return params


def _split(model: str, params: np.ndarray):
    """(fx, fy, cx, cy, k1, k2, p1, p2) for any supported model."""
    p = params
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2], 0.0, 0.0, 0.0, 0.0
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3], 0.0, 0.0, 0.0, 0.0
    if model == "SIMPLE_RADIAL":
        return p[0], p[0], p[1], p[2], p[3], 0.0, 0.0, 0.0
    if model == "RADIAL":
        return p[0], p[0], p[1], p[2], p[3], p[4], 0.0, 0.0
    return tuple(p)  # OPENCV


def distort(model: str, params: Sequence[float], xy: np.ndarray) -> np.ndarray:
    """Normalized image coordinates (..., 2) -> distorted normalized coordinates (..., 2)."""
    _, _, _, _, k1, k2, p1, p2 = _split(model, check_model(model, params))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = k1 * r2 + k2 * r2 * r2
    dx = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y)
    return np.stack([x + dx, y + dy], axis=-1)


def project(model: str, params: Sequence[float], x_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3) -> pixel coordinates (u, v) (..., 2). z must be > 0."""
    params = check_model(model, params)
    fx, fy, cx, cy = _split(model, params)[:4]
    xy = x_cam[..., :2] / x_cam[..., 2:3]
    d = distort(model, params, xy)
    return np.stack([fx * d[..., 0] + cx, fy * d[..., 1] + cy], axis=-1)


def undistort(model: str, params: Sequence[float], xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Distorted normalized coordinates (..., 2) -> undistorted, by Newton iteration
    (COLMAP's IterativeUndistortion uses the same fixed point with a numerical Jacobian)."""
    params = check_model(model, params)
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return np.array(xy_d, dtype=np.float64, copy=True)
    _, _, _, _, k1, k2, p1, p2 = _split(model, params)
    xy = np.array(xy_d, dtype=np.float64, copy=True)
    for _ in range(iterations):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        dr = 2 * k1 + 4 * k2 * r2  # d radial / d r2
        fx_ = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xy_d[..., 0]
        fy_ = y * radial + 2 * p2 * x * y + p1 * (r2 + 2 * y * y) - xy_d[..., 1]
        j11 = radial + x * dr * 2 * x + 2 * p1 * y + p2 * 6 * x
        j12 = x * dr * 2 * y + 2 * p1 * x + p2 * 2 * y
        j21 = y * dr * 2 * x + 2 * p2 * y + p1 * 2 * x
        j22 = radial + y * dr * 2 * y + 2 * p2 * x + p1 * 6 * y
        det = j11 * j22 - j12 * j21
        step_x = (j22 * fx_ - j12 * fy_) / det
        step_y = (-j21 * fx_ + j11 * fy_) / det
        xy[..., 0] -= step_x
        xy[..., 1] -= step_y
        if max(np.max(np.abs(step_x), initial=0.0), np.max(np.abs(step_y), initial=0.0)) < 1e-14:
            break
    return xy


def unproject(model: str, params: Sequence[float], uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) -> unit ray directions in the camera frame (..., 3)."""
    params = check_model(model, params)
    fx, fy, cx, cy = _split(model, params)[:4]
    xy_d = np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy], axis=-1)
    xy = undistort(model, params, xy_d)
    rays = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def intrinsic_matrix(model: str, params: Sequence[float]) -> np.ndarray:
    """The 3x3 pinhole matrix K of a model (distortion left out)."""
    fx, fy, cx, cy = _split(model, check_model(model, params))[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


@dataclass
class Camera:
    """One entry of cameras.json (CAPTURE.md), in the world (mesh) frame."""

    photo: str
    model: str
    width: int
    height: int
    params: list[float]
    R: list[list[float]] = field(default_factory=lambda: np.eye(3).tolist())
    t: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    registered: bool = True

    @property
    def rotation(self) -> np.ndarray:
        return np.asarray(self.R, dtype=np.float64)

    @property
    def translation(self) -> np.ndarray:
        return np.asarray(self.t, dtype=np.float64)

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates, -R^T t."""
        return -self.rotation.T @ self.translation

    def world_to_pixel(self, x_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> pixel coordinates (..., 2) and depth z (...)."""
        # einsum, not matmul: numpy's (N,3)@(3,3) is slower on millions of rows (bench/README.md,
        # "stages").
        x_cam = np.einsum("ij,...j->...i", self.rotation, x_world) + self.translation
        return project(self.model, self.params, x_cam), x_cam[..., 2]

    def pixel_rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (..., 2) -> world ray origin (3,) and unit directions (..., 3)."""
        d_cam = unproject(self.model, self.params, uv)
        return self.centre, np.einsum("ji,...j->...i", self.rotation, d_cam)

    def scaled(self, factor: float) -> "Camera":
        """The same camera for an image downscaled by `factor` (>1 shrinks): focal lengths
        and principal point scale; distortion coefficients (on normalized coordinates) do not."""
        p = np.asarray(self.params, dtype=np.float64).copy()
        n_focal = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 3, "RADIAL": 3, "OPENCV": 4}[self.model]
        p[:n_focal] /= factor
        return Camera(self.photo, self.model, int(round(self.width / factor)), int(round(self.height / factor)),
                      p.tolist(), self.R, self.t, self.registered)


def load_cameras(path: str | Path) -> list[Camera]:
    """Read and validate a cameras.json (CAPTURE.md schema)."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise CaptureError(f"{path}: expected a JSON list of cameras (see CAPTURE.md cameras.json)")
    cams = []
    keys = {"photo", "model", "width", "height", "params", "R", "t", "registered"}
    for i, entry in enumerate(data):
        where = f"{path} entry {i}"
        if not isinstance(entry, dict):
            raise CaptureError(f"{where}: expected an object")
        missing = {"photo", "model", "width", "height", "params"} - set(entry)
        if missing:
            raise CaptureError(f"{where}: missing key(s) {', '.join(sorted(missing))}")
        params = check_model(entry["model"], entry["params"], where)
        R = np.asarray(entry.get("R", np.eye(3)), dtype=np.float64)
        t = np.asarray(entry.get("t", [0, 0, 0]), dtype=np.float64)
        if R.shape != (3, 3) or t.shape != (3,):
            raise CaptureError(f"{where}: R must be 3x3 and t of length 3")
        if entry.get("registered", True) and abs(np.linalg.det(R) - 1) > 1e-4:
            raise CaptureError(f"{where}: R is not a rotation (det {np.linalg.det(R):.6f})")
        extra = {k: v for k, v in entry.items() if k not in keys}
        cam = Camera(str(entry["photo"]), entry["model"], int(entry["width"]), int(entry["height"]),
                     params.tolist(), R.tolist(), t.tolist(), bool(entry.get("registered", True)))
        cam.extra = extra  # extensions are kept, never lost
        cams.append(cam)
    return cams


def save_cameras(path: str | Path, cameras: Sequence[Camera]) -> Path:
    """Write cameras.json atomically."""
    out = []
    for cam in cameras:
        entry = asdict(cam)
        entry.update(getattr(cam, "extra", {}) or {})
        out.append(entry)
    return write_json(path, out)
