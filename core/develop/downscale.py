"""Downscaling in linear space by integer block means, with the variance of a block mean
of demosaiced (correlated) pixels."""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from .demosaic import DEMOSAIC_FOOTPRINT, DEMOSAIC_METHODS

def downscale_area(rgb: np.ndarray, variance: np.ndarray, mask: np.ndarray, factor: int,
                   variance_factor: Sequence[float] | np.ndarray = (1.0, 1.0, 1.0)):
    """Average `factor` x `factor` blocks in linear space.

    Args:
        rgb, variance: (H, W, C); mask: (H, W) bool.
        factor: integer >= 1; trailing rows/columns that do not fill a block are dropped,
            so output pixel (i, j) covers full-size pixels [f i, f i + f) x [f j, f j + f)
            and pixel centres map as u_full = f u (COLMAP's +0.5 convention).
        variance_factor: (C,) kappa, the ratio of the block mean's true variance to that
            of f^2 independent pixels (`block_variance_factor` for demosaiced pixels,
            which share CFA sites and so are correlated); 1 for independent pixels.

    Returns:
        (rgb, variance, mask) at (H // f, W // f): the block means, kappa times the sum
        of the pixel variances / f^4, and a mask valid only where all pixels are.
    """
    if factor == 1:
        return rgb, variance, mask
    h, w = (rgb.shape[0] // factor) * factor, (rgb.shape[1] // factor) * factor

    def blocks(a):
        a = a[:h, :w]
        return a.reshape(h // factor, factor, w // factor, factor, *a.shape[2:])

    out_rgb = blocks(rgb.astype(np.float64)).mean(axis=(1, 3))
    out_var = blocks(variance.astype(np.float64)).sum(axis=(1, 3)) / factor ** 4
    out_var *= np.asarray(variance_factor, dtype=np.float64)
    out_mask = blocks(mask).all(axis=(1, 3))
    return out_rgb.astype(np.float32), out_var.astype(np.float32), out_mask


@functools.lru_cache(maxsize=64)
def block_variance_factor(method: str, factor: int) -> tuple[float, float, float]:
    """kappa_c: Var(block mean of demosaiced channel c) / (sum of its pixel variances / f^4).

    Demosaiced pixels share CFA sites, so a block mean averages fewer independent
    values than its f^2 pixels (bilinear R: one site in four carries the channel).
    With uniform site variance v, a block mean sum_s a_s x_s has variance v sum_s a_s^2
    and a pixel of channel c has variance v beta_c (beta_c: the demosaic's mean sum of
    squared weights), so kappa_c = f^2 sum_s a_s^2 / beta_c. The weights a_s are found
    exactly by demosaicing unit impulses, averaged over the four Bayer phases of the
    block. Large blocks approach bilinear's (7.1, 3.2, 7.1).
    """
    f = min(int(factor), 24)
    r = DEMOSAIC_FOOTPRINT[method] + 1
    demosaic = DEMOSAIC_METHODS[method]
    kappas = []
    for py in (0, 1):
        for px in (0, 1):
            n = 2 * ((f + 2 * r + 3) // 2 + r + 1)
            colours = np.tile(np.array([[0, 1], [1, 2]]), (n // 2, n // 2))[py:py + n - 2, px:px + n - 2]
            size = colours.shape
            o = r + 1
            block = (slice(o, o + f), slice(o, o + f))
            _, unit_var = demosaic(np.zeros(size, np.float32), colours, np.ones(size, np.float32))
            beta = unit_var[block].mean(axis=(0, 1))
            sum_a2 = np.zeros(3)
            for i in range(max(0, o - r), min(size[0], o + f + r)):
                for j in range(max(0, o - r), min(size[1], o + f + r)):
                    impulse = np.zeros(size, np.float32)
                    impulse[i, j] = 1.0
                    rgb, _ = demosaic(impulse, colours)
                    sum_a2 += rgb[block].astype(np.float64).mean(axis=(0, 1)) ** 2
            kappas.append(f * f * sum_a2 / beta)
    return tuple(float(k) for k in np.mean(kappas, axis=0))


def downscale_factor(height: int, width: int, max_size: int) -> int:
    """The smallest integer factor bringing max(height, width) to <= max_size (0: none)."""
    if max_size <= 0 or max(height, width) <= max_size:
        return 1
    return int(math.ceil(max(height, width) / max_size))
