"""Exposures: the photo units of ../shared/CAPTURE.md (E = t (ISO / 100) / N^2) and the
inverse-variance merge of an exposure bracket without its clipped pixels."""

from __future__ import annotations

from typing import Sequence

import numpy as np

def photo_exposure(time_s: float | None, f_number: float | None, iso: float | None) -> float | None:
    """E = t (ISO / 100) / N^2 of ../shared/CAPTURE.md (t in seconds); None when any
    of the three is missing or not positive."""
    values = (time_s, f_number, iso)
    if any(v is None or not np.isfinite(v) or v <= 0 for v in values):
        return None
    return float(time_s) * (float(iso) / 100.0) / float(f_number) ** 2


def merge_exposures(values: Sequence[np.ndarray], variances: Sequence[np.ndarray],
                    valid: Sequence[np.ndarray], fallback: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-variance weighted mean of K exposures of one scene, per channel.

    Args:
        values: K arrays (H, W, C), each already divided by its exposure (same units).
        variances: K arrays (H, W, C), their noise variances.
        valid: K arrays (H, W) bool, False where that exposure is clipped or dead.
        fallback: the exposure used where none is valid (give the shortest: least clipped).

    Returns:
        (merged (H, W, C), variance (H, W, C) = 1 / sum of weights, any_valid (H, W)).
        Where no exposure is valid the merge takes exposure `fallback`, with its variance.
    """
    if len(values) == 1:
        return values[0].astype(np.float32, copy=False), variances[0].astype(np.float32, copy=False), valid[0]
    num = np.zeros(values[0].shape, np.float32)
    den = np.zeros_like(num)
    tiny = np.finfo(np.float32).tiny
    for v, var, ok in zip(values, variances, valid):
        w = 1.0 / np.maximum(var, tiny, dtype=np.float32)
        w[~ok] = 0.0
        num += w * v
        den += w
    any_valid = np.logical_or.reduce(valid)
    none = den <= 0
    den[none] = 1.0
    merged = num / den
    variance = 1.0 / den
    merged[none] = values[fallback][none]
    variance[none] = variances[fallback][none]
    return merged, variance, any_valid
