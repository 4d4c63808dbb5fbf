"""Reduced copies of photos, and COLMAP models moved between a photo's pixels and its
copy's: what pose hands COLMAP and register fits its edges on, so that both work at the
resolution their job needs (at most a few megapixels) whatever the camera's size.

A copy reduced by f x f block means maps exactly, in COLMAP's convention (origin at the
image's top-left corner, pixel (i, j) centred at (j + 0.5, i + 0.5)), as u = f u_copy:
copy pixel j covers pixels [f j, f j + f), centred at f (j + 0.5). So a model moves
between the two by scaling its focal lengths, principal point and feature positions, with
no half-pixel term; distortion acts on normalized coordinates and is unchanged.

linearize writes each photo's copy, linear/reduced/<view>.exr (`write_reduced`), while it
holds the photo, so that the stages that need only a copy (pose, gather's near field) do
not read the full photo (0.7 GB at 24 MP) to reduce it again."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from core.errors import CaptureError, StageError
from core.files import read_exr, read_exr_header, write_exr
from core.linear import checked_downscale

REDUCED_CHANNELS = ("R", "G", "B", "mask")
"""Channels of linear/reduced/<view>.exr: the f x f block means of the linear photo's R, G, B
and its valid blocks (1 where every pixel of the block is valid and finite). No variance:
the photo's pixels share CFA sites through the demosaic, so a block mean's variance is not
the mean of theirs over f^2; the stages that weigh samples by their noise read the photo."""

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
    """Luminance (H, W) (or colour, (H, W, C)) and mask (H, W) -> their f x f block means
    (H // f, W // f[, C]) float32 and the blocks whose pixels are all valid; trailing rows and columns that fill no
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


def reduced_path(linear_path: str | os.PathLike) -> Path:
    """linear/<view>.exr -> the path of its reduced copy, linear/reduced/<view>.exr."""
    linear_path = Path(linear_path)
    return linear_path.parent / "reduced" / linear_path.name


def current_copy(linear_path: str | os.PathLike) -> Path | None:
    """The photo's reduced copy when there is one written since the photo (linearize writes
    the photo, then its copy), else None: a photo replaced after linearize has none."""
    copy = reduced_path(linear_path)
    try:
        return copy if copy.stat().st_mtime_ns >= Path(linear_path).stat().st_mtime_ns else None
    except OSError:
        return None


def write_reduced(path: str | os.PathLike, rgb: np.ndarray, valid: np.ndarray, downscale: float,
                  factor: int) -> Path:
    """Write a linear photo's copy reduced by `factor` (>1): `rgb` (H, W, 3), `valid` (H, W)
    its valid and finite pixels, `downscale` the photo's (metadata pipeline:downscale). The
    copy's pipeline:downscale is downscale x factor (a camera of the full sensor scaled by it
    is the copy's: module docstring), pipeline:reduction the factor, pipeline:full_size the
    photo's [width, height]."""
    small, mask = reduce_view(rgb, valid, factor)
    meta = {"pipeline:downscale": float(downscale) * factor, "pipeline:reduction": int(factor),
            "pipeline:full_size": [int(rgb.shape[1]), int(rgb.shape[0])]}
    return write_exr(path, np.concatenate([small, mask[:, :, None].astype(np.float32)], axis=2),
                     channels=REDUCED_CHANNELS, metadata=meta, compression="none")


def reduced_header(path: str | os.PathLike) -> tuple[int, tuple[int, int]]:
    """A reduced copy's factor and its photo's (width, height), from its header alone; a
    CaptureError naming the file when it was not written by `write_reduced`."""
    meta = read_exr_header(path)[2]
    try:
        factor = int(meta["pipeline:reduction"])
        width, height = (int(v) for v in _json_list(meta["pipeline:full_size"]))
    except (KeyError, TypeError, ValueError):
        raise CaptureError(f"{path}: not a reduced copy written by linearize (pipeline:reduction or "
                           f"pipeline:full_size missing); re-run `python -m pipeline linearize --force`") from None
    return factor, (width, height)


def read_reduced(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, float]:
    """A reduced copy's R, G, B (h, w, 3) float32, its valid blocks (h, w) and its downscale
    (the photo's times the factor): as core.linear.read_rgb gives a photo's."""
    image, channels, meta = read_exr(path, channels=REDUCED_CHANNELS)
    if list(channels) != list(REDUCED_CHANNELS):
        raise CaptureError(f"{path}: channels {', '.join(channels)}, not {', '.join(REDUCED_CHANNELS)}; "
                           f"re-run `python -m pipeline linearize --force`")
    return np.ascontiguousarray(image[:, :, :3]), image[:, :, 3] > 0.5, checked_downscale(path, meta)


def _json_list(value) -> list:
    return json.loads(value) if isinstance(value, str) else list(value)
