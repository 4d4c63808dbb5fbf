"""Textured objects: samples to texels, and the per-texel albedo as an image.

UV follows OBJ: (0, 0) is the image's bottom-left corner, so texel row = (1 - v) H.
Texels with too few samples take the object's mean albedo (and are counted), so the
written texture never holds NaN.
"""

from __future__ import annotations

import numpy as np


def texel_index(uv: np.ndarray, size: int) -> np.ndarray:
    """(N,) int texel of each uv (N, 2) in a size x size texture (row-major); -1 where uv is NaN."""
    ok = np.all(np.isfinite(uv), axis=1)
    u = np.clip(np.where(ok, uv[:, 0], 0.0), 0.0, 1.0 - 1e-9)
    v = np.clip(np.where(ok, uv[:, 1], 0.0), 0.0, 1.0 - 1e-9)
    col = (u * size).astype(np.int64)
    row = ((1.0 - v) * size).astype(np.int64).clip(0, size - 1)
    return np.where(ok, row * size + col, -1)


def texture_image(kd: np.ndarray, counts: np.ndarray, size: int, min_count: int,
                  kd_se: np.ndarray | None = None, max_rel_se: float | None = None) -> tuple[np.ndarray, int]:
    """(size, size, 4) RGBA albedo image from per-texel kd (T, 3) and sample counts (T,):
    texels with fewer than `min_count` samples, or (given kd_se (T, 3) and max_rel_se) a
    relative standard error above `max_rel_se` in any channel, get the count-weighted mean
    of the others and A = 0 (not measured); the others their fit and A = 1. Returns the
    image and how many texels were filled."""
    good = counts >= min_count
    if kd_se is not None and max_rel_se is not None:
        good &= np.all(np.nan_to_num(kd_se, nan=np.inf) <= max_rel_se * np.maximum(kd, 1e-12), axis=1)
    mean = (kd[good] * counts[good, None]).sum(0) / max(counts[good].sum(), 1) if good.any() else np.zeros(3)
    out = np.concatenate([np.where(good[:, None], kd, mean[None]), good[:, None].astype(kd.dtype)], axis=1)
    return out.reshape(size, size, 4), int((~good).sum())


def sample_texture(image: np.ndarray, uv: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """(N, 3) albedo at uv (N, 2) by nearest texel; `fallback` (3,) where uv is NaN."""
    size = image.shape[0]
    idx = texel_index(uv, size)
    flat = image[..., :3].reshape(-1, 3)
    return np.where((idx >= 0)[:, None], flat[np.maximum(idx, 0)], fallback[None])
