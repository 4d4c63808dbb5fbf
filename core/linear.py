"""The linear-image format, linear/<view>.exr: one view in photo units (CAPTURE.md), as
linearize writes it and every later stage reads it, and the luminance of its colours.

Channels R, G, B (float32 linear Rec.709 radiance), mask (1 where the pixel is valid: not
clipped, dead or black), var.R, var.G, var.B (the noise variance of R, G, B); metadata under
"pipeline:" (lists and dicts as JSON strings), among them "pipeline:downscale", how many
sensor pixels one pixel spans along each axis (1 when absent).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .errors import CaptureError
from .files import read_exr, read_exr_header, write_exr

LINEAR_CHANNELS = ("R", "G", "B", "mask", "var.R", "var.G", "var.B")

LUMA_709 = np.array([0.2126, 0.7152, 0.0722])
"""Rec.709 relative-luminance weights of linear R, G, B (ITU-R BT.709-6, item 3.2)."""


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Linear Rec.709 RGB (..., 3) -> relative luminance Y (...), same units."""
    return np.asarray(rgb, dtype=np.float64) @ LUMA_709


@dataclass
class LinearImage:
    """One view in photo units: linearize's output and what calib and the later stages consume."""

    rgb: np.ndarray
    """(H, W, 3) float32 linear Rec.709 radiance, photo units (CAPTURE.md)."""
    mask: np.ndarray
    """(H, W) bool, True where the pixel is valid (not clipped, dead or black)."""
    variance: np.ndarray
    """(H, W, 3) float32 noise variance of rgb (photo units squared)."""
    meta: dict = field(default_factory=dict)
    """Metadata: exposure, downscale, source files, dynamic range, camera, warnings."""

    @property
    def downscale(self) -> float:
        """Sensor pixels per pixel along each axis (metadata "pipeline:downscale", else 1)."""
        return float(self.meta.get("pipeline:downscale", 1.0))


def write_linear(path: str | os.PathLike, image: LinearImage, compression: str) -> os.PathLike:
    """linear/<view>.exr: float32 channels R, G, B, mask, var.R, var.G, var.B, and the
    metadata (lists and dicts as JSON strings), atomically; `compression` one of
    core.files.EXR_COMPRESSIONS (the linearize stage's Conf.compression).

    The var channels are per-pixel variances. Pixels share CFA sites through the
    demosaic, so a mean over n pixels has about "pipeline:noise_correlation" (per camera
    channel, ~7/3/7 for bilinear at full size, ~1.4 after a 4x downscale) times the
    variance sum / n^2.
    """
    data = np.concatenate([image.rgb, image.mask[:, :, None].astype(np.float32), image.variance], axis=2)
    return write_exr(path, data, channels=LINEAR_CHANNELS, metadata=image.meta, compression=compression)


def read_linear(path: str | os.PathLike, rows: slice | Sequence[int] | None = None) -> LinearImage:
    """Read a linear/<view>.exr written by write_linear (only `rows` of it: core.files.read_exr);
    a CaptureError naming the file when it was not (channels missing) or its downscale is not
    a positive number."""
    image, channels, meta, _ = _read_linear_channels(path, LINEAR_CHANNELS, rows)
    decoded = {}
    for k, v in meta.items():
        if isinstance(v, str) and k.startswith("pipeline:") and v[:1] in "[{":
            try:
                v = json.loads(v)
            except json.JSONDecodeError:
                pass
        decoded[k] = v
    idx = [channels.index(c) for c in LINEAR_CHANNELS]
    return LinearImage(
        rgb=np.ascontiguousarray(image[:, :, idx[:3]]),
        mask=image[:, :, idx[3]] > 0.5,
        variance=np.ascontiguousarray(image[:, :, idx[4:]]),
        meta=decoded,
    )


def linear_header(path: str | os.PathLike) -> tuple[int, int, float]:
    """A linear/<view>.exr's width, height and downscale, from its header alone (checked as
    read_linear checks them)."""
    width, height, meta = read_exr_header(path)
    return width, height, checked_downscale(path, meta)


def _read_linear_channels(path: str | os.PathLike, wanted: tuple[str, ...],
                          rows: slice | Sequence[int] | None = None) -> tuple[np.ndarray, list[str], dict, float]:
    """`read_exr` of the `wanted` channels of a linear/<view>.exr, and its downscale,
    checked: a CaptureError naming the file when a channel is missing (not written by
    linearize) or the downscale is not a positive number."""
    image, channels, meta = read_exr(path, channels=wanted, rows=rows)
    missing = [c for c in wanted if c not in channels]
    if missing:
        raise CaptureError(f"{path}: channels {', '.join(missing)} missing (has {', '.join(channels)}); "
                           f"it was not written by linearize: re-run `python -m pipeline linearize`")
    return image, channels, meta, checked_downscale(path, meta)


def checked_downscale(path: str | os.PathLike, meta: dict) -> float:
    """A linear photo's (or its reduced copy's) metadata pipeline:downscale (1 when absent),
    checked: a CaptureError naming the file when it is not a positive number."""
    value = meta.get("pipeline:downscale", 1)
    try:
        downscale = float(value)
    except (TypeError, ValueError):
        raise CaptureError(f"{path}: metadata pipeline:downscale = {value!r} is not a number; "
                           f"re-run the linearize stage") from None
    if not downscale > 0:
        raise CaptureError(f"{path}: metadata pipeline:downscale = {downscale} must be > 0; re-run linearize")
    return downscale


def read_rgb(path: str | os.PathLike, rows: slice | Sequence[int] | None = None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """A linear/<view>.exr's R, G, B (H, W, 3) float32, its mask (H, W) and its downscale,
    without the variances (about half of the file): for readers of the radiance alone
    (only `rows` of it: core.files.read_exr)."""
    wanted = LINEAR_CHANNELS[:4]
    image, channels, _, downscale = _read_linear_channels(path, wanted, rows)
    rgb = np.ascontiguousarray(image[:, :, [channels.index(c) for c in wanted[:3]]])
    return rgb, image[:, :, channels.index("mask")] > 0.5, downscale


def read_luminance(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, float]:
    """A linear/<view>.exr as luminance (H, W), its valid pixels (H, W: the mask, and R, G, B
    finite) and its downscale: what the geometric stages (pose, register) look at."""
    rgb, mask, downscale = read_rgb(path)
    return luminance(rgb), mask & np.all(np.isfinite(rgb), axis=-1), downscale
