"""The photos of a calibration folder (calib/charuco, calib/colorchecker, calib/probe,
calib/flatfield of ../shared/CAPTURE.md), found and linearized the same way for every
kind of calibration.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from core.capture import PHOTO_SUFFIXES
from core.errors import CaptureError


def find_photos(folder: Path, what: str, exclude: Path | None = None, images: Sequence[str] = ()) -> list[Path]:
    """The RAW (or linear EXR/TIFF) files directly in `folder`, sorted, except `exclude`
    (the calibration's own output, when it is written into the same folder).

    `what` names the calibration in the error raised when there is none; `images`: more
    suffixes the calibration accepts (display images, for geometry-only ChArUco).
    """
    folder = Path(folder)
    skip = Path(exclude).resolve() if exclude is not None else None
    if not folder.is_dir():
        raise CaptureError(f"{folder}: not a directory; give the {what} folder")
    files = sorted(
        p for p in folder.iterdir()
        if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in PHOTO_SUFFIXES + tuple(images)
        and p.resolve() != skip
    )
    if not files:
        also = f" or images ({', '.join(s.lstrip('.').upper() for s in images)})" if images else ""
        raise CaptureError(
            f"{folder}: no photos found for the {what}; put its RAW files "
            f"({', '.join(PHOTO_SUFFIXES[:4])}, ...){also} directly in this folder"
        )
    return files


def linearize(files: Sequence[Path], linearize_conf=None, colour_matrix=None, flatfield=None):
    """One view (a photo, or a bracket merged to HDR) developed by core.develop, in
    photo units: returns its LinearImage (rgb (H, W, 3), mask (H, W), variance, meta).

    Calibrations measure in full-sensor pixels, so a downscale asked for in
    `linearize_conf` (max_size, for the stages' speed) is overridden here.
    """
    import dataclasses

    from core.develop import DevelopConf, linearize_view

    conf = DevelopConf() if linearize_conf is None else dataclasses.replace(linearize_conf, max_size=0)
    return linearize_view(list(files), conf, colour_matrix=colour_matrix, flatfield=flatfield)


def tone_map_bgr8(rgb: np.ndarray, mask: np.ndarray | None = None, percentile: float = 99.0) -> np.ndarray:
    """A linear image (H, W, 3) -> 8-bit sRGB-encoded BGR (H, W, 3) for OpenCV's
    detectors, which expect display-referred images: the `percentile` of the valid
    pixels' maximum channel maps to 1, then the sRGB transfer function (IEC 61966-2-1)."""
    rgb = np.nan_to_num(np.asarray(rgb, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    peak = rgb.max(axis=2)
    valid = peak[mask] if mask is not None and mask.any() else peak.ravel()
    scale = np.percentile(valid, percentile) if valid.size else 1.0
    x = np.clip(rgb / (scale if scale > 0 else 1.0), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.ascontiguousarray((srgb[:, :, ::-1] * 255.0 + 0.5).astype(np.uint8))


def shrink_for_detection(image: np.ndarray, max_size: int = 2048) -> tuple[np.ndarray, int]:
    """An image (H, W[, C]) area-averaged by an integer factor until its longer side is at
    most `max_size` (OpenCV's detectors are slow on full-size sensor images, and need no
    more resolution to find a target), and the factor. An OpenCV pixel position x in the
    small image is (x + 0.5) * factor - 0.5 in the full one."""
    import cv2

    h, w = image.shape[:2]
    factor = max(1, -(-max(h, w) // max_size))
    if factor == 1:
        return image, 1
    return cv2.resize(image, (w // factor, h // factor), interpolation=cv2.INTER_AREA), factor
