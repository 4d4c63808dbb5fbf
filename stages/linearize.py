"""Stage linearize: RAW photos to linear HDR radiance in photo units (issue 4).

Every step of the RAW development is explicit, none of rawpy's picture-making
defaults are used:

1. per-channel black level (LibRaw has already mapped a DNG LinearizationTable, or a
   maker's compression curve, while decoding) and white level:
   x = (raw - black_c) / (white - black_c) per CFA site;
2. a linear demosaic of x (DEMOSAIC_METHODS: bilinear, Malvar-He-Cutler), so the
   result is exactly linear in radiance;
3. exposure normalization of ../shared/CAPTURE.md, divide by E = t (ISO / 100) / N^2
   (E = 1 and a warning when the metadata is missing);
4. white balance as shot (divide by AsShotNeutral, green = 1) and the colour matrix to
   linear Rec.709 (from the DNG ColorMatrix, LibRaw's camera table, or a ColorChecker
   calibration), mapping neutral to neutral with unit gain.

Per pixel it also gives a validity mask (clipped or dead CFA sites dilated by the
demosaic's footprint, the footprint-wide rim, black pixels) and a noise variance from
the shot-plus-read model var(x) = S x + O of the DNG NoiseProfile (or a documented
default), propagated exactly through the linear demosaic and, channel by channel
(covariances dropped), through white balance and the colour matrix, plus an estimate
of the demosaic's interpolation error at edges and texture (`interpolation_variance`).
Brackets merge by inverse variance without their clipped pixels.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import functools
import logging
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from core.capture import LINEAR_SUFFIXES, Capture
from core.errors import CaptureError
from core.files import read_exr, read_json
from core.linear import LinearImage, write_linear
from core.stage import StageResult, fingerprint, progress, up_to_date, write_record

log = logging.getLogger("pipeline.linearize")

# CIE 1931 chromaticities of the Rec.709 / sRGB primaries and of the D65 white
# point (ITU-R BT.709-6 table 1; IEC 61966-2-1).
REC709_PRIMARIES_XY = ((0.640, 0.330), (0.300, 0.600), (0.150, 0.060))
D65_WHITE_XY = (0.3127, 0.3290)


def rgb_to_xyz_matrix(primaries_xy=REC709_PRIMARIES_XY, white_xy=D65_WHITE_XY) -> np.ndarray:
    """The 3x3 matrix taking linear RGB of the given primaries to CIE XYZ, with the
    white point (1, 1, 1) -> XYZ of `white_xy` at Y = 1.

    Closed form: the columns are the primaries' XYZ (x/y, 1, (1-x-y)/y), each scaled
    so that they sum to the white's XYZ (SMPTE RP 177-1993, section 3.3).
    """
    p = np.array([[x / y, 1.0, (1.0 - x - y) / y] for x, y in primaries_xy]).T
    wx, wy = white_xy
    white = np.array([wx / wy, 1.0, (1.0 - wx - wy) / wy])
    return p * np.linalg.solve(p, white)[None, :]


XYZ_FROM_REC709 = rgb_to_xyz_matrix()


def camera_to_rec709_matrix(xyz_to_camera: np.ndarray, neutral: np.ndarray | None = None) -> np.ndarray:
    """The 3x3 matrix M taking white-balanced camera RGB to linear Rec.709 (D65).

    Args:
        xyz_to_camera: (3, 3) the DNG ColorMatrix (XYZ -> camera native RGB); its
            overall scale is irrelevant.
        neutral: (3,) AsShotNeutral, the camera RGB of a neutral (white-balance
            divisor); None derives it from the matrix as the camera's response to D65
            white, `camera_neutral(xyz_to_camera)`.

    Returns:
        (3, 3) M with rgb709 = M @ (camera_rgb / neutral). Each row of its inverse is
        normalized to sum to 1, so a white-balanced neutral maps to Rec.709 neutral
        with unit gain and photo units are unchanged (dcraw's `cam_xyz_coeff`, which
        normalizes the rows of cam_rgb the same way). With a neutral that agrees with
        the matrix, the normalization only removes an overall scale.
    """
    cam = np.asarray(xyz_to_camera, dtype=np.float64)
    if cam.shape != (3, 3) or not np.all(np.isfinite(cam)):
        raise ValueError(f"colour matrix must be a finite 3x3 array, got {cam!r}")
    n = camera_neutral(cam) if neutral is None else np.asarray(neutral, dtype=np.float64)
    if n.shape != (3,) or not np.all(n > 0):
        raise ValueError(f"neutral must be 3 positive numbers, got {n!r}")
    # Rec.709 -> white-balanced camera RGB.
    wb_from_709 = (cam @ XYZ_FROM_REC709) / n[:, None]
    wb_from_709 = wb_from_709 / wb_from_709.sum(axis=1, keepdims=True)
    return np.linalg.inv(wb_from_709)


def camera_neutral(xyz_to_camera: np.ndarray) -> np.ndarray:
    """(3,) camera RGB of D65 white under ColorMatrix `xyz_to_camera`, scaled to max 1
    (the AsShotNeutral of a photo white-balanced for daylight)."""
    n = np.asarray(xyz_to_camera, dtype=np.float64) @ (XYZ_FROM_REC709 @ np.ones(3))
    return n / n.max()


def photo_exposure(time_s: float | None, f_number: float | None, iso: float | None) -> float | None:
    """E = t (ISO / 100) / N^2 of ../shared/CAPTURE.md (t in seconds); None when any
    of the three is missing or not positive."""
    values = (time_s, f_number, iso)
    if any(v is None or not np.isfinite(v) or v <= 0 for v in values):
        return None
    return float(time_s) * (float(iso) / 100.0) / float(f_number) ** 2


# ---------------------------------------------------------------------------
# Demosaicing: linear filters on the normalized CFA, so that linearity is exact.

def _bayer_planes(colours: np.ndarray) -> np.ndarray:
    """(H, W) colour index per CFA site -> (3, H, W) float32 0/1 indicator planes."""
    return np.stack([(colours == c) for c in range(3)]).astype(np.float32)


def _filter(image: np.ndarray, kernel: np.ndarray, border: int) -> np.ndarray:
    import cv2

    # Every kernel here is symmetric, so OpenCV's correlation is the convolution.
    return cv2.filter2D(image, cv2.CV_32F, kernel.astype(np.float32), borderType=border)


_BILINEAR_RB = np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]], np.float32) / 4
_BILINEAR_G = np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]], np.float32) / 4


def demosaic_bilinear(cfa: np.ndarray, colours: np.ndarray, variance: np.ndarray | None = None):
    """Bilinear demosaic by normalized convolution.

    Args:
        cfa: (H, W) float, linear CFA values (any units).
        colours: (H, W) int, colour index 0 R, 1 G, 2 B of each site.
        variance: optional (H, W) noise variance of each site (independent sites).

    Returns:
        (rgb (H, W, 3) float32, variance (H, W, 3) float32 or None). At a site, its own
        colour is kept; a missing colour is the mean of its nearest same-colour sites
        (2 or 4), with the weights renormalized at the image border. The output
        variance is sum_k w_k^2 var_k, exact for a linear filter of independent sites.
    """
    import cv2

    planes = _bayer_planes(colours)
    cfa = cfa.astype(np.float32, copy=False)
    v32 = None if variance is None else variance.astype(np.float32, copy=False)
    # Contiguous planes, interleaved once at the end: strided channel writes cost more
    # than the filters.
    rgb, var = [], []
    for c in range(3):
        k = _BILINEAR_G if c == 1 else _BILINEAR_RB
        norm = _bilinear_norm(planes[c], k)
        out = _filter(cfa * planes[c], k, cv2.BORDER_CONSTANT)
        out /= norm
        rgb.append(out)
        if v32 is not None:
            out = _filter(v32 * planes[c], k * k, cv2.BORDER_CONSTANT)
            out /= norm * norm
            var.append(out)
    return cv2.merge(rgb), (cv2.merge(var) if v32 is not None else None)


def _bilinear_norm(plane: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """The normalized convolution's weight sum: 1 wherever the 3x3 window lies inside a
    Bayer image (each kernel's same-colour weights sum to 1), computed only on the rim."""
    import cv2

    norm = np.ones(plane.shape, np.float32)
    if min(plane.shape) < 3:
        return _filter(plane, kernel, cv2.BORDER_CONSTANT)
    norm[0] = _filter(plane[:3], kernel, cv2.BORDER_CONSTANT)[0]
    norm[-1] = _filter(plane[-3:], kernel, cv2.BORDER_CONSTANT)[-1]
    norm[:, 0] = _filter(plane[:, :3], kernel, cv2.BORDER_CONSTANT)[:, 0]
    norm[:, -1] = _filter(plane[:, -3:], kernel, cv2.BORDER_CONSTANT)[:, -1]
    return norm


# Malvar, He and Cutler, "High-quality linear interpolation for demosaicing of
# Bayer-patterned color images", ICASSP 2004, figure 2 (coefficients / 8).
_MHC_G_AT_RB = np.array([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1],
                         [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]], np.float32) / 8
_MHC_AT_G_ROW = np.array([[0, 0, 0.5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1],
                          [0, -1, 0, -1, 0], [0, 0, 0.5, 0, 0]], np.float32) / 8
_MHC_AT_G_COL = _MHC_AT_G_ROW.T.copy()
_MHC_RB_AT_BR = np.array([[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5],
                          [0, 2, 0, 2, 0], [0, 0, -1.5, 0, 0]], np.float32) / 8


def demosaic_malvar(cfa: np.ndarray, colours: np.ndarray, variance: np.ndarray | None = None):
    """Malvar-He-Cutler gradient-corrected linear demosaic (ICASSP 2004, fig. 2).

    Same arguments and returns as `demosaic_bilinear`. Linear in the CFA (so exactly
    linear in radiance) but not positive: near edges it can over- and undershoot.
    Borders mirror the CFA (reflect-101 keeps the Bayer phase). Variance through the
    squared kernels, as for any linear filter of independent sites. Unlike bilinear,
    the three channels of a pixel share sites, so they are positively correlated and
    the per-channel colour-matrix propagation over-estimates the Rec.709 variance
    (measured: z-score std 0.75-0.9 instead of 1 with the default sensor).
    """
    import cv2

    border = cv2.BORDER_REFLECT_101
    cfa = cfa.astype(np.float32, copy=False)
    h, w = cfa.shape
    rgb = np.empty((h, w, 3), np.float32)
    var = None if variance is None else np.empty_like(rgb)
    v32 = None if variance is None else variance.astype(np.float32, copy=False)
    for c in range(3):
        own = colours == c
        rgb[:, :, c] = np.where(own, cfa, 0)
        if var is not None:
            var[:, :, c] = np.where(own, v32, 0)
    for c, where, case in _bayer_cases(colours):
        k = _MHC_KERNELS[case]
        rgb[:, :, c] = np.where(where, _filter(cfa, k, border), rgb[:, :, c])
        if var is not None:
            var[:, :, c] = np.where(where, _filter(v32, k * k, border), var[:, :, c])
    return rgb, var


_MHC_KERNELS = {"g_at_rb": _MHC_G_AT_RB, "at_g_row": _MHC_AT_G_ROW, "at_g_col": _MHC_AT_G_COL,
                "rb_at_br": _MHC_RB_AT_BR}


def _pad5(kernel) -> np.ndarray:
    k = np.asarray(kernel, np.float32)
    out = np.zeros((5, 5), np.float32)
    out[1:4, 1:4] = k
    return out


# The bilinear demosaic away from the border, as 5x5 kernels of the same four cases.
_BILINEAR_KERNELS = {
    "g_at_rb": _pad5([[0, 1, 0], [1, 0, 1], [0, 1, 0]]) / 4,
    "at_g_row": _pad5([[0, 0, 0], [1, 0, 1], [0, 0, 0]]) / 2,
    "at_g_col": _pad5([[0, 1, 0], [0, 0, 0], [0, 1, 0]]) / 2,
    "rb_at_br": _pad5([[1, 0, 1], [0, 0, 0], [1, 0, 1]]) / 4,
}


def _bayer_cases(colours: np.ndarray):
    """(channel, where (H, W) bool, case) for every missing colour of a Bayer image:
    G at R/B sites, R or B at G sites whose row (or column) holds them, B at R, R at B."""
    # A G site "in an R row" has R sites left and right of it.
    left = np.roll(colours, 1, axis=1)
    left[:, 0] = colours[:, 1]
    green = colours == 1
    for c in (0, 2):
        other = 2 - c
        yield c, green & (left == c), "at_g_row"
        yield c, green & (left == other), "at_g_col"
        yield c, colours == other, "rb_at_br"
    yield 1, ~green, "g_at_rb"


def interpolation_variance(cfa: np.ndarray, colours: np.ndarray, site_variance: np.ndarray,
                           threshold: float = 3.0) -> np.ndarray:
    """An estimate of the demosaic's interpolation error, from two demosaics' disagreement.

    Bilinear and Malvar-He-Cutler interpolate a missing colour differently wherever the
    scene has detail at the CFA's scale (edges, texture); where it is smooth they agree
    up to noise. With d = bilinear - Malvar (a zero-sum linear filter of the CFA) and
    n = its noise variance (its squared kernel on the site variances), the estimate is
    max(d^2 - threshold n, 0): the squared disagreement at edges, and little where the
    scene is smooth and d is noise (threshold 3 counts only disagreement beyond 1.7
    sigma). Measured with the default sensor at ISO 100 (camera RGB, bilinear): on a
    textured scene the z-scores' std drops from 16-21 to 0.9-1.5 (0.7-1.9 after a 4x
    downscale); on a smooth one it moves from 1.00 to 0.98 (0.92-0.98 downscaled).

    Args:
        cfa: (H, W) normalized CFA; colours: (H, W) 0 R, 1 G, 2 B; site_variance: (H, W).
        threshold: multiple of d's noise variance subtracted before clamping at 0.

    Returns:
        (H, W, 3) float32 variance in the CFA's units, 0 at each site's own colour.
    """
    import cv2

    border = cv2.BORDER_REFLECT_101
    cfa = cfa.astype(np.float32, copy=False)
    v32 = site_variance.astype(np.float32, copy=False)
    out = np.zeros(cfa.shape + (3,), np.float32)
    for c, where, case in _bayer_cases(colours):
        k = _BILINEAR_KERNELS[case] - _MHC_KERNELS[case]
        d = _filter(cfa, k, border)
        excess = d * d - np.float32(threshold) * _filter(v32, k * k, border)
        out[:, :, c] = np.where(where, np.maximum(excess, 0), out[:, :, c])
    return out


# ---------------------------------------------------------------------------
# The fast path: the same filters on the four Bayer sub-planes (each a quarter of the
# sensor), for even-sized images with one 2x2 pattern, the common case. The reference
# functions above stay the definition; tests/test_linearize_fast.py holds the two
# together (the tolerances and their reasons are there).


def bayer_phases(colours: np.ndarray) -> np.ndarray | None:
    """(2, 2) colour index of the four Bayer phases when `colours` (H, W; 0 R, 1 G, 2 B)
    is an even-sized tiling of one 2x2 pattern with all three colours, else None (the
    reference path then runs)."""
    pattern = periodic_pattern(colours)
    if pattern is None or set(pattern.ravel().tolist()) != {0, 1, 2}:
        return None
    return pattern


def periodic_pattern(colours: np.ndarray) -> np.ndarray | None:
    """The (2, 2) block of which `colours` (H, W, any labels) is an even-sized tiling, else None."""
    h, w = colours.shape
    if h % 2 or w % 2 or h < 8 or w < 8:
        return None
    pattern = np.array(colours[:2, :2])
    for py in (0, 1):
        for px in (0, 1):
            if not np.all(colours[py::2, px::2] == pattern[py, px]):
                return None
    return pattern


def _bilinear_terms(pattern: np.ndarray, c: int, py: int, px: int) -> list[tuple[int, int, int, int, float]]:
    """The bilinear kernel's taps for channel c at phase (py, px), as (qy, qx, oy, ox, w):
    the sub-plane (qy, qx) holding the tap, its offset (oy, ox) in sub-plane pixels and
    the weight (the reference's kernel, whose taps of one colour sum to 1 inside)."""
    k = _BILINEAR_G if c == 1 else _BILINEAR_RB
    terms = []
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            qy, qx = (py + dy) % 2, (px + dx) % 2
            if pattern[qy, qx] == c and k[dy + 1, dx + 1] != 0:
                terms.append((qy, qx, (py + dy) // 2, (px + dx) // 2, float(k[dy + 1, dx + 1])))
    return terms


def demosaic_bilinear_fast(cfa: np.ndarray, colours: np.ndarray, variance: np.ndarray | None = None,
                           pattern: np.ndarray | None = None):
    """`demosaic_bilinear` on the sub-planes: each output phase is a weighted sum of at most
    four shifted sub-planes, so no work is spent on the zeros of the normalized
    convolution. The outermost rows and columns, where the reference renormalizes its
    weights, are taken from the reference run on thin strips. Same arguments and
    returns; `pattern` is `bayer_phases(colours)` (computed when None; it must not be None)."""
    import cv2

    pattern = bayer_phases(colours) if pattern is None else pattern
    if pattern is None:
        raise ValueError("demosaic_bilinear_fast needs an even-sized image of one 2x2 Bayer pattern")
    cfa = cfa.astype(np.float32, copy=False)
    v32 = None if variance is None else variance.astype(np.float32, copy=False)
    h, w = cfa.shape

    def planes(a):
        return {(qy, qx): cv2.copyMakeBorder(np.ascontiguousarray(a[qy::2, qx::2]), 1, 1, 1, 1,
                                             cv2.BORDER_REPLICATE)
                for qy in (0, 1) for qx in (0, 1)}

    subs = planes(cfa)
    vsubs = planes(v32) if v32 is not None else None
    h2, w2 = h // 2, w // 2
    # Written in place, phase by phase: interleaving separate planes (cv2.merge) costs
    # more than all the sums.
    out = np.empty((h, w, 3), np.float32)
    vout = np.empty((h, w, 3), np.float32) if v32 is not None else None
    for c in range(3):
        for py in (0, 1):
            for px in (0, 1):
                terms = _bilinear_terms(pattern, c, py, px)
                acc = vacc = None
                for qy, qx, oy, ox, wt in terms:
                    window = (slice(1 + oy, 1 + oy + h2), slice(1 + ox, 1 + ox + w2))
                    term = subs[qy, qx][window] * np.float32(wt)
                    acc = term if acc is None else acc + term
                    if vsubs is not None:
                        vterm = vsubs[qy, qx][window] * np.float32(wt * wt)
                        vacc = vterm if vacc is None else vacc + vterm
                out[py::2, px::2, c] = acc
                if vout is not None:
                    vout[py::2, px::2, c] = vacc
    # The rim (one pixel, the kernels' radius) from the reference on 4-pixel strips:
    # a strip's own cut edge changes only its pixels next to that edge.
    vs = (lambda r, c: None) if v32 is None else (lambda r, c: v32[r, c])
    strips = (((slice(0, 4), slice(None)), (0, slice(None)), (0, slice(None))),
              ((slice(h - 4, h), slice(None)), (3, slice(None)), (h - 1, slice(None))),
              ((slice(None), slice(0, 4)), (slice(None), 0), (slice(None), 0)),
              ((slice(None), slice(w - 4, w)), (slice(None), 3), (slice(None), w - 1)))
    for (rows, cols), keep, target in strips:
        s_rgb, s_var = demosaic_bilinear(cfa[rows, cols], colours[rows, cols], vs(rows, cols))
        out[target] = s_rgb[keep]
        if vout is not None:
            vout[target] = s_var[keep]
    return out, vout


def interpolation_variance_fast(cfa: np.ndarray, colours: np.ndarray, site_variance: np.ndarray,
                                threshold: float = 3.0, pattern: np.ndarray | None = None) -> np.ndarray:
    """`interpolation_variance` with each of its four kernels filtered once (the reference
    filters R's and B's cases separately) and evaluated only at the phases that use it.
    Same arguments and returns; `pattern` as in `demosaic_bilinear_fast`."""
    import cv2

    pattern = bayer_phases(colours) if pattern is None else pattern
    if pattern is None:
        raise ValueError("interpolation_variance_fast needs an even-sized image of one 2x2 Bayer pattern")
    border = cv2.BORDER_REFLECT_101
    cfa = cfa.astype(np.float32, copy=False)
    v32 = site_variance.astype(np.float32, copy=False)
    # Which phases each case serves, from a tile of the pattern (its inner 2x2 block).
    tile = np.tile(pattern, (3, 3)).astype(np.int8)
    uses: dict[str, list[tuple[int, int, int]]] = {}
    for c, where, case in _bayer_cases(tile):
        for py in (0, 1):
            for px in (0, 1):
                if where[2 + py, 2 + px]:
                    uses.setdefault(case, []).append((c, py, px))
    out = np.zeros(cfa.shape + (3,), np.float32)
    for case, targets in uses.items():
        k = _BILINEAR_KERNELS[case] - _MHC_KERNELS[case]
        d = _filter(cfa, k, border)
        n = _filter(v32, k * k, border)
        for c, py, px in targets:
            dd = d[py::2, px::2]
            excess = dd * dd - np.float32(threshold) * n[py::2, px::2]
            out[py::2, px::2, c] = np.maximum(excess, 0)
    return out


DEMOSAIC_METHODS = {"bilinear": demosaic_bilinear, "malvar": demosaic_malvar}
"""Demosaic name -> function(cfa, colours, variance) -> (rgb, variance)."""
DEMOSAIC_FOOTPRINT = {"bilinear": 1, "malvar": 2}
"""Demosaic name -> the radius in sites of its kernels: how far a clipped site spoils."""


# ---------------------------------------------------------------------------
# Options


@dataclass(frozen=True)
class Conf:
    """Options of the linearize stage."""

    demosaic: str = "bilinear"
    """A key of DEMOSAIC_METHODS: "bilinear" (positive, 3x3) or "malvar" (sharper, 5x5, can overshoot)."""
    max_size: int = 0
    """Downscale by an integer factor, area averaging in linear space, until the longer side is
    at most this many pixels; 0 keeps the full sensor size."""
    clip_fraction: float = 0.98
    """A CFA site at or above black + clip_fraction (white - black) counts as clipped."""
    dead_sigma: float = 8.0
    """A CFA site this many read-noise sigmas below the black level is dead (LibRaw zeroes bad pixels)."""
    black_snr: float = 0.0
    """A pixel is masked as black when no channel exceeds black_snr times its noise sigma;
    0 masks only pixels that recorded no light at all. Higher values bias dark regions
    upward (the mask then selects on the noisy value itself)."""
    interpolation_variance: float = 1.0
    """Add this multiple of `interpolation_variance` (the bilinear / Malvar disagreement beyond
    noise) to the variance, so that edges and texture, where any demosaic errs by far more
    than the noise, are not over-trusted; 0 gives the shot-plus-read noise alone."""
    default_gain_e_per_dn: float = 1.0
    """Noise model when a file has no DNG NoiseProfile: electrons per DN at ISO 100 (scales as 100/ISO)."""
    default_read_noise_dn: float = 3.0
    """Noise model when a file has no DNG NoiseProfile: read noise sigma in DN."""
    skip_bad: bool = False
    """Skip (and list) unreadable, empty or inconsistent photos instead of stopping with an error
    (`--skip-bad`)."""
    min_valid_fraction: float = 0.01
    """A view with fewer valid pixels than this fraction (the rest clipped or black) is an
    error naming its files: a photo that yields nothing is not a measurement."""
    workers: int = 2
    """Views linearized concurrently: worker processes, each holding one view's bracket in
    memory (fewer when the free memory would not hold them, `_bounded_workers`)."""
    fast: bool = True
    """The vectorized path (`demosaic_bilinear_fast`, `interpolation_variance_fast`, per-phase
    levels, OpenCV colour transforms) wherever it applies: bilinear demosaic of an even-sized
    2x2 Bayer RAW. It gives the reference path's output to float32 rounding
    (tests/test_linearize_fast.py); False runs the reference everywhere."""
    compression: str = "none"
    """OpenEXR compression of linear/<view>.exr (lossless, core.files.EXR_COMPRESSIONS).
    Noisy float32 photos shrink little ("zip": 17 % on a 24 MP photo) while zip costs more
    than all of linearize's arithmetic (bench/README.md, "scale")."""

    def __post_init__(self):
        _check_conf(self)


def _check_conf(conf: Conf) -> None:
    if conf.demosaic not in DEMOSAIC_METHODS:
        raise CaptureError(f"linearize demosaic: {conf.demosaic!r} is not one of {', '.join(DEMOSAIC_METHODS)}")
    if not 0.0 < conf.clip_fraction <= 1.0:
        raise CaptureError(f"linearize clip_fraction: {conf.clip_fraction} must be in (0, 1]")
    from core.files import EXR_COMPRESSIONS

    if conf.compression not in EXR_COMPRESSIONS:
        raise CaptureError(f"linearize compression: {conf.compression!r} is not one of {', '.join(EXR_COMPRESSIONS)}")
    if conf.max_size < 0 or conf.workers < 1:
        raise CaptureError("linearize: max_size must be >= 0 and workers >= 1")
    if not 0.0 <= conf.min_valid_fraction < 1.0:
        raise CaptureError(f"linearize min_valid_fraction: {conf.min_valid_fraction} must be in [0, 1)")
    if conf.interpolation_variance < 0:
        raise CaptureError(f"linearize interpolation_variance: {conf.interpolation_variance} must be >= 0")
    if conf.default_gain_e_per_dn <= 0 or conf.default_read_noise_dn < 0:
        raise CaptureError("linearize: default_gain_e_per_dn must be > 0 and default_read_noise_dn >= 0")


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(max_size=1024),
    "sharp": Conf(demosaic="malvar"),
}
"""Named option sets: "fast" writes linear/<view>.exr downscaled to <= 1024 px, "sharp" uses Malvar."""


# ---------------------------------------------------------------------------
# Reading one file


@dataclass
class Shot:
    """One file's metadata, read without decoding the pixels."""

    path: Path
    kind: str
    """"raw" (LibRaw) or "linear" (TIFF/EXR already in linear units)."""
    width: int
    height: int
    make: str
    model: str
    time_s: float | None
    f_number: float | None
    iso: float | None
    xyz_to_camera: np.ndarray | None
    """(3, 3) ColorMatrix (XYZ -> camera) of the file, None when it has none."""
    noise_profile: tuple[float, float] | None
    """DNG NoiseProfile (S, O) for normalized values, None when absent."""
    warnings: list[str] = field(default_factory=list)
    rgb_cam: np.ndarray | None = None
    """(3, 3) LibRaw's camera -> sRGB matrix (libraw_identity), the fallback when the file
    has no usable ColorMatrix; None when LibRaw gave none."""
    matrix_source: str = "file ColorMatrix"
    """Where xyz_to_camera comes from: the file's DNG ColorMatrix or LibRaw's camera table."""

    @property
    def camera(self) -> str:
        return f"{self.make} {self.model}".strip()

    @property
    def exposure(self) -> float:
        e = photo_exposure(self.time_s, self.f_number, self.iso)
        return 1.0 if e is None else e


class BadFile(CaptureError):
    """A CaptureError about one photo; `path` lets --skip-bad drop just that file."""

    def __init__(self, path: Path, message: str):
        super().__init__(message)
        self.path = Path(path)

    def __reduce__(self):
        # Raised in a worker process, it crosses back by pickle with both arguments.
        return type(self), (self.path, str(self))


class BadView(CaptureError):
    """A CaptureError about a whole view (its merged photo yields nothing); `files` lets
    --skip-bad drop the view."""

    def __init__(self, files: Sequence[Path], message: str):
        super().__init__(message)
        self.files = [Path(f) for f in files]

    def __reduce__(self):
        return type(self), (self.files, str(self))


_JPEG_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".png", ".heic", ".heif", ".webp", ".gif", ".bmp")


def _exif_tags(path: Path) -> dict:
    import exifread

    try:
        with open(path, "rb") as f:
            return exifread.process_file(f, details=False, debug=False)
    except Exception:
        # Metadata is optional (E = 1 and a warning); LibRaw decides whether the file is readable.
        return {}


def _tag(tags: dict, *names: str):
    for name in names:
        if name in tags:
            return tags[name].values
    return None


def _tag_float(tags: dict, *names: str) -> float | None:
    values = _tag(tags, *names)
    if values is None or isinstance(values, str) or len(values) == 0:
        return None
    v = values[0]
    try:
        v = float(np.ravel(v)[0]) if isinstance(v, (list, tuple)) else float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if np.isfinite(v) and v > 0 else None


def _tag_floats(tags: dict, *names: str) -> np.ndarray | None:
    values = _tag(tags, *names)
    if values is None or isinstance(values, str):
        return None
    try:
        return np.array([float(np.ravel(v)[0]) if isinstance(v, (list, tuple)) else float(v) for v in values])
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def _dng_colour_matrix(tags: dict) -> np.ndarray | None:
    """The DNG ColorMatrix calibrated for D65 (illuminant 21) when there is one, else
    ColorMatrix2 (conventionally the daylight one), else ColorMatrix1."""
    matrices = {}
    for i, (cm, ill) in enumerate((("0xC621", "0xC65A"), ("0xC622", "0xC65B")), start=1):
        m = _tag_floats(tags, f"Image Tag {cm}", f"Image ColorMatrix{i}")
        if m is not None and m.size >= 9:
            illum = _tag_floats(tags, f"Image Tag {ill}", f"Image CalibrationIlluminant{i}")
            matrices[i] = (m[:9].reshape(3, 3), None if illum is None else int(illum[0]))
    for m, illum in matrices.values():
        if illum == 21:
            return m
    for i in (2, 1):
        if i in matrices:
            return matrices[i][0]
    return None


@dataclass(frozen=True)
class LibRawIdentity:
    """What LibRaw knows of a file that rawpy does not expose: the camera's make and model
    (CRW and other pre-TIFF formats carry them where EXIF readers do not look) and
    LibRaw's camera -> sRGB matrix rgb_cam (rawpy's `color_matrix` is LibRaw's cmatrix,
    filled for DNGs only; rgb_cam also holds the matrices some makers, e.g. Kodak, store
    in their own tags)."""

    make: str
    model: str
    rgb_cam: np.ndarray | None
    """(3, 3) white-balanced camera RGB -> linear sRGB, rows summing to 1; LibRaw's
    default, the identity, when it knows no matrix for the camera."""


def _libraw_c():
    """LibRaw's C API in the library rawpy ships (libraw_r), or None when it cannot be
    loaded or is older than 0.20 (whose libraw_iparams_t starts with make[64], not guard[4])."""
    import ctypes
    import glob as globlib

    import rawpy

    candidates = sorted(globlib.glob(os.path.join(os.path.dirname(rawpy.__file__), "libraw_r.so*")))
    for name in candidates + ["libraw_r.so"]:
        try:
            lib = ctypes.CDLL(name)
            break
        except OSError:
            continue
    else:
        return None
    lib.libraw_versionNumber.restype = ctypes.c_int
    if lib.libraw_versionNumber() < (0 << 16 | 20 << 8):
        return None
    lib.libraw_init.restype = ctypes.c_void_p
    lib.libraw_init.argtypes = [ctypes.c_uint]
    lib.libraw_open_file.restype = ctypes.c_int
    lib.libraw_open_file.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.libraw_get_iparams.restype = ctypes.c_void_p
    lib.libraw_get_iparams.argtypes = [ctypes.c_void_p]
    lib.libraw_get_rgb_cam.restype = ctypes.c_float
    lib.libraw_get_rgb_cam.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    lib.libraw_close.argtypes = [ctypes.c_void_p]
    return lib


_LIBRAW_C = None


def libraw_identity(path: Path) -> LibRawIdentity | None:
    """Make, model and rgb_cam of a RAW file from LibRaw (metadata only, no decoding);
    None when LibRaw's C API is unavailable or cannot open the file."""
    import ctypes

    global _LIBRAW_C
    if _LIBRAW_C is None:
        _LIBRAW_C = _libraw_c() or False
    lib = _LIBRAW_C
    if not lib:
        return None
    handle = lib.libraw_init(0)
    if not handle:
        return None
    try:
        if lib.libraw_open_file(handle, os.fsencode(str(path))) != 0:
            return None
        # libraw_iparams_t (LibRaw >= 0.20): char guard[4]; char make[64]; char model[64]; ...
        params = ctypes.string_at(lib.libraw_get_iparams(handle), 4 + 2 * 64)
        make, model = (params[4 + 64 * i:4 + 64 * (i + 1)].split(b"\0")[0].decode(errors="replace").strip()
                       for i in range(2))
        rgb_cam = np.array([[lib.libraw_get_rgb_cam(handle, i, j) for j in range(3)] for i in range(3)],
                           dtype=np.float64)
    finally:
        lib.libraw_close(handle)
    return LibRawIdentity(make, model, rgb_cam if np.all(np.isfinite(rgb_cam)) else None)


def colour_matrix_problem(m: np.ndarray | None) -> str | None:
    """Why a 3x3 colour matrix cannot map camera RGB to Rec.709 (missing, not finite,
    all zeros, singular), or None when it can."""
    if m is None:
        return "missing"
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        return "not a finite 3x3 matrix"
    if not np.any(m):
        return "all zeros"
    # Relative to its size: a rank-deficient matrix maps some colour to black.
    if abs(np.linalg.det(m)) < 1e-6 * np.abs(m).max() ** 3:
        return "singular (rank < 3)"
    return None


def inspect_file(path: Path) -> Shot:
    """Open one photo and read its metadata (not its pixels).

    Raises CaptureError naming the file for a JPEG (or other display-referred image), a
    file LibRaw cannot read (corrupt, truncated, not RAW) and an unreadable TIFF/EXR.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in _JPEG_SUFFIXES:
        raise BadFile(
            path, f"{path}: a {suffix[1:].upper()} image is tone-mapped and gamma-encoded, not a measurement; "
            f"give the camera's RAW file (DNG, CR2, NEF, ...) or a linear 16-bit TIFF / float EXR"
        )
    tags = _exif_tags(path)
    make = str(tags.get("Image Make", "")).strip()
    model = str(tags.get("Image Model", "")).strip()
    time_s = _tag_float(tags, "EXIF ExposureTime", "Image ExposureTime")
    f_number = _tag_float(tags, "EXIF FNumber", "Image FNumber")
    iso = _tag_float(tags, "EXIF ISOSpeedRatings", "Image ISOSpeedRatings", "EXIF PhotographicSensitivity",
                     "Image PhotographicSensitivity")
    if suffix in LINEAR_SUFFIXES:
        import OpenImageIO as oiio

        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise BadFile(path, f"{path}: cannot read as a linear TIFF/EXR ({oiio.geterror()}); re-export it")
        spec = inp.spec()
        inp.close()
        time_s = time_s or _positive(spec.getattribute("ExposureTime"))
        f_number = f_number or _positive(spec.getattribute("FNumber"))
        iso = iso or _positive(spec.getattribute("Exif:PhotographicSensitivity")) \
            or _positive(spec.getattribute("Exif:ISOSpeedRatings"))
        shot = Shot(path, "linear", spec.width, spec.height, make or str(spec.getattribute("Make") or ""),
                    model or str(spec.getattribute("Model") or ""), time_s, f_number, iso, None, None)
    else:
        import rawpy

        try:
            with rawpy.imread(str(path)) as raw:
                sizes = raw.sizes
                other = raw.other
                cam_xyz = np.array(raw.rgb_xyz_matrix)[:3]
                if raw.num_colors != 3 or raw.raw_pattern is None or raw.raw_pattern.shape != (2, 2):
                    raise BadFile(
                        path, f"{path}: not a 2x2 Bayer RAW (LibRaw reports {raw.num_colors} colours, pattern "
                        f"{None if raw.raw_pattern is None else raw.raw_pattern.shape}); X-Trans, Foveon and "
                        f"linear DNGs are not supported: convert it to a linear 16-bit TIFF"
                    )
        except rawpy.LibRawError as exc:
            raise BadFile(
                path, f"{path}: LibRaw cannot read this file ({type(exc).__name__}: {exc}); it is corrupt, truncated "
                f"or not a RAW photo. Copy it again from the camera card, or remove it (--skip-bad skips it)"
            ) from None
        # LibRaw reads DNG exposure from the EXIF IFD only; EXIF tags in IFD0 come from exifread.
        time_s = time_s or _positive(other.shutter_speed)
        f_number = f_number or _positive(other.aperture)
        iso = iso or _positive(other.iso_speed)
        identity = libraw_identity(path)
        # EXIF readers find nothing in CRW (CIFF) files, for one: LibRaw parses them.
        if identity is not None:
            make, model = make or identity.make, model or identity.model
        notes = []
        matrix = _dng_colour_matrix(tags)
        if matrix is not None and (problem := colour_matrix_problem(matrix)):
            notes.append(f"{path.name}: the file's ColorMatrix is {problem}: not used")
            matrix = None
        source = "file ColorMatrix"
        if matrix is None and colour_matrix_problem(cam_xyz) is None:
            matrix, source = cam_xyz, "LibRaw camera table (XYZ -> camera)"
        profile = _tag_floats(tags, "Image Tag 0xC761", "Image NoiseProfile")
        noise = (float(profile[0]), float(profile[1])) if profile is not None and profile.size >= 2 else None
        shot = Shot(path, "raw", int(sizes.width), int(sizes.height), make, model, time_s, f_number, iso,
                    matrix, noise, notes, None if identity is None else identity.rgb_cam, source)
    if photo_exposure(shot.time_s, shot.f_number, shot.iso) is None:
        missing = [n for n, v in (("exposure time", shot.time_s), ("f-number", shot.f_number), ("ISO", shot.iso))
                   if v is None]
        shot.warnings.append(f"{path.name}: no {', '.join(missing)} in the metadata: exposure E = 1 "
                             f"(photo units are then relative to this file only)")
    return shot


def _positive(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) and v > 0 else None


# ---------------------------------------------------------------------------
# One exposure -> camera RGB (normalized, before exposure, white balance and colour)


@dataclass
class CameraFrame:
    """One exposure demosaiced in camera space, normalized to [0, 1] of (white - black)."""

    camera: np.ndarray
    """(H, W, 3) float32 camera RGB, normalized raw units (not yet divided by E)."""
    variance: np.ndarray
    """(H, W, 3) float32 its noise variance, from the noise model at the measured value."""
    valid: np.ndarray
    """(H, W) bool: no clipped or dead CFA site within the demosaic's footprint."""
    clipped: np.ndarray
    """(H, W) bool: the part of ~valid due to clipping."""
    colours: np.ndarray | None
    """(H, W) CFA colour index (RAW only), to re-evaluate the noise at a better estimate."""
    noise: tuple[float, float]
    """(S, O): site variance S x + O for normalized value x."""
    neutral: np.ndarray
    """(3,) camera RGB of a neutral (white balance divisor), green = 1."""
    levels: dict
    """Black (per channel) and white levels, as read."""
    interpolation: np.ndarray | None = None
    """(H, W, 3) float32 demosaic interpolation variance (normalized units), RAW only."""


def _default_noise(conf: Conf, iso: float | None, scale: float) -> tuple[float, float]:
    gain = conf.default_gain_e_per_dn * 100.0 / (iso or 100.0)
    return 1.0 / (gain * scale), (conf.default_read_noise_dn / scale) ** 2


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    import cv2

    if radius == 0 or not mask.any():
        return mask
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def decode_raw(shot: Shot, conf: Conf, alone: bool = True) -> CameraFrame:
    """Decode and demosaic one RAW file explicitly (no LibRaw post-processing).

    A file whose raw values are all 0 (its image data cut off) or one constant is a
    BadFile before anything else is computed; so is one that recorded no light, or
    saturated every site, when it is `alone` (a single-photo view; a bracket's shortest
    or longest exposure may legitimately be nearly black or white, and the merged view is
    checked instead).

    The CFA is normalized per site, x = (raw - black_c) / (white - black_c), with the
    per-channel black levels of LibRaw (which has already mapped a DNG
    LinearizationTable); sites at or above `clip_fraction` of the range are clipped and
    spoil every pixel within the demosaic's footprint, as do dead sites; the outer rim
    of footprint width is masked too.
    """
    import rawpy

    path = shot.path
    try:
        with rawpy.imread(str(path)) as raw:
            visible = raw.raw_image_visible
            # Before any arithmetic on the pixels: a file whose image data is cut off
            # decodes (LibRaw pads it with zeros) but holds nothing.
            lo, hi = int(visible.min()), int(visible.max())
            if lo == hi and (alone or lo < raw.white_level):
                raise BadFile(path, _constant_message(path, lo, int(raw.white_level)))
            data = visible.astype(np.float32)
            colours = raw.raw_colors_visible.astype(np.int8)
            desc = raw.color_desc.decode(errors="replace")
            black_c = np.array(raw.black_level_per_channel, dtype=np.float32)
            white = float(raw.white_level)
            white_c = raw.camera_white_level_per_channel
            wb = np.array(raw.camera_whitebalance[:4], dtype=np.float64)
            day = np.array(raw.daylight_whitebalance[:3], dtype=np.float64)
    except rawpy.LibRawError as exc:
        raise BadFile(
            path, f"{path}: LibRaw cannot decode the pixels ({type(exc).__name__}: {exc}); the file is truncated or "
            f"corrupt. Copy it again from the camera card, or remove it (--skip-bad skips it)"
        ) from None
    warnings = []
    # LibRaw numbers the second green of RGBG as colour 3; both greens are G here.
    lut = np.array([{"R": 0, "G": 1, "B": 2}.get(ch, 1) for ch in desc[:4]], dtype=np.int8)
    # Some formats give a saturation level per channel (LibRaw's linear_max); it wins.
    whites = None
    if white_c is not None and len(white_c) >= 4 and all(v > 0 for v in white_c[:4]):
        whites = np.array(white_c[:4], dtype=np.float32)
        white = float(whites.max())
    raw_phases = periodic_pattern(colours) if conf.fast and conf.demosaic == "bilinear" else None
    phases = None
    if raw_phases is not None and set(lut[raw_phases].ravel().tolist()) == {0, 1, 2}:
        phases = lut[raw_phases]
    if phases is not None:
        # Levels per Bayer phase (four numbers each) instead of per-site arrays.
        channel = phases[np.newaxis, :, np.newaxis, :]
        h2, w2 = data.shape[0] // 2, data.shape[1] // 2
        black = black_c[raw_phases][np.newaxis, :, np.newaxis, :]
        white_site = (whites[raw_phases][np.newaxis, :, np.newaxis, :] if whites is not None else np.float32(white))
        scale = white_site - black
        if np.any(scale <= 0):
            raise BadFile(path, f"{path}: white level {white} is not above the black levels {black_c.tolist()}; "
                               f"the file's levels are wrong")
        blocks = data.reshape(h2, 2, w2, 2)
        cfa = ((blocks - black) / scale).reshape(data.shape)
        channel = np.broadcast_to(channel, (h2, 2, w2, 2)).reshape(data.shape)
    else:
        black = black_c[colours]
        channel = lut[colours]
        white_site = whites[colours] if whites is not None else np.float32(white)
        scale = white_site - black
        if np.any(scale <= 0):
            raise BadFile(path, f"{path}: white level {white} is not above the black levels {black_c.tolist()}; "
                               f"the file's levels are wrong")
        cfa = (data - black) / scale
    mean_scale = float(white - black_c[:3].mean())
    if shot.noise_profile is not None:
        s_noise, o_noise = shot.noise_profile
    else:
        s_noise, o_noise = _default_noise(conf, shot.iso, mean_scale)
        warnings.append(f"{path.name}: no DNG NoiseProfile: noise from the default model "
                        f"({conf.default_gain_e_per_dn} e-/DN at ISO 100, read noise {conf.default_read_noise_dn} DN)")
    # Rounding to integer DN adds 1/12 DN^2.
    o_noise = o_noise + 1.0 / (12.0 * mean_scale ** 2)
    read_sigma_dn = math.sqrt(o_noise) * mean_scale
    if alone:
        _check_light(path, cfa, math.sqrt(o_noise))
    if phases is not None:
        blocks = data.reshape(h2, 2, w2, 2)
        clipped_sites = (blocks >= black + conf.clip_fraction * scale).reshape(data.shape)
        dead_sites = ((black > 0) & (blocks <= black - conf.dead_sigma * read_sigma_dn)).reshape(data.shape)
    else:
        clipped_sites = data >= black + conf.clip_fraction * scale
        dead_sites = (black > 0) & (data <= black - conf.dead_sigma * read_sigma_dn)
    site_var = s_noise * np.maximum(cfa, 0) + o_noise
    if phases is not None:
        camera, variance = demosaic_bilinear_fast(cfa, channel, site_var, phases)
        interp = (interpolation_variance_fast(cfa, channel, site_var, pattern=phases)
                  if conf.interpolation_variance > 0 else None)
    else:
        camera, variance = DEMOSAIC_METHODS[conf.demosaic](cfa, channel, site_var)
        interp = interpolation_variance(cfa, channel, site_var) if conf.interpolation_variance > 0 else None
    radius = DEMOSAIC_FOOTPRINT[conf.demosaic]
    clipped = _dilate(clipped_sites, radius)
    valid = ~(clipped | _dilate(dead_sites, radius))
    # Where the demosaic's footprint leaves the image it extrapolates, which is biased
    # on gradients (up to ~2% on smooth scenes): those rim pixels are not measurements.
    valid[:radius] = valid[-radius:] = False
    valid[:, :radius] = valid[:, -radius:] = False
    g = wb[1] if wb[1] > 0 else 0.0
    if g > 0 and np.all(wb[:3] > 0):
        neutral = g / wb[:3]
    else:
        neutral = day[1] / day if np.all(day > 0) else np.ones(3)
        # dcraw's convention: cam_mul[0] = -1 marks a camera set to auto white balance
        # whose file does not keep the multipliers it chose (the Canon EOS D30, for one).
        why = ("the camera was set to auto white balance and the file does not keep its multipliers"
               if wb[0] == -1 else "none in the file")
        used = "the camera's daylight balance (LibRaw)" if np.all(day > 0) else "no balance (1, 1, 1)"
        warnings.append(f"{path.name}: no as-shot white balance ({why}): {used} used")
    shot.warnings.extend(warnings)
    levels = {"black": black_c.tolist(), "white": white, "channels": desc[:4]}
    return CameraFrame(camera, variance, valid, clipped, channel, (s_noise, o_noise), neutral, levels, interp)


def _constant_message(path: Path, value: int, white: int) -> str:
    if value == 0:
        cause = ("the image data is missing: the file was cut off (copied or downloaded incompletely) or holds "
                 "only metadata")
    elif value >= white:
        cause = "every sensor site is saturated: grossly overexposed"
    else:
        cause = "the sensor data is one constant value: a damaged file, or not a photo at all (a wrong file)"
    return (f"{path}: every raw value is {value}; {cause}. Copy it again from the camera card, or remove it "
            f"(--skip-bad skips it)")


NO_LIGHT_SIGMAS = 5.0
"""A RAW photo whose 99.9th percentile CFA value is within this many read-noise sigmas of
the black level recorded no light (lens cap, shutter closed)."""


def _check_light(path: Path, cfa: np.ndarray, read_sigma: float) -> None:
    """BadFile when the CFA (normalized, black subtracted) holds no light above the noise.
    A subsample is enough: the percentile of a 1/16 sample of millions of sites."""
    sample = cfa[::4, ::4]
    top = float(np.percentile(sample, 99.9)) if sample.size else 0.0
    if top <= NO_LIGHT_SIGMAS * read_sigma:
        raise BadFile(
            path, f"{path}: no light recorded: 99.9 % of the sensor sites are within {NO_LIGHT_SIGMAS:g} noise sigmas "
            f"of the black level (brightest 0.1 % at {top:.2e} of full scale). Was the lens cap on, or the exposure "
            f"far too short? Reshoot it, or remove it (--skip-bad skips it)")


def _check_usable(files: Sequence[Path], valid_fraction: float, clipped: float, black: float, stops: float,
                  conf: Conf) -> None:
    """BadView when the view yields (almost) no valid pixel or no dynamic range."""
    names = ", ".join(str(f) for f in files)
    if valid_fraction < conf.min_valid_fraction or stops <= 0:
        if clipped >= black and clipped > 0:
            cause = (f"{clipped:.1%} of the pixels are clipped: overexposed (a shorter exposure, or a bracket, "
                     f"records them)")
        elif black > 0:
            cause = f"{black:.1%} of the pixels recorded no light: underexposed, or the lens cap was on"
        else:
            cause = "the colour matrix or the file's levels leave no valid pixel: a wrong or damaged file"
        what = (f"{valid_fraction:.2%} of the pixels are valid (minimum {conf.min_valid_fraction:.0%}, "
                f"linearize.min_valid_fraction)" if valid_fraction < conf.min_valid_fraction
                else f"no dynamic range ({stops:.2f} stops above the noise floor)")
        raise BadView(files, f"{names}: this photo yields nothing: {what}; {cause}. Reshoot it, or remove it "
                             f"(--skip-bad skips it)")


def _read_linear_file(shot: Shot, conf: Conf) -> CameraFrame:
    """A linear TIFF or EXR, taken as linear Rec.709 already white-balanced (neutral 1)."""
    import OpenImageIO as oiio

    path = shot.path
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadFile(path, f"{path}: cannot read as a linear TIFF/EXR ({oiio.geterror()}); re-export it")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        fmt = str(spec.format)
    finally:
        inp.close()
    if pixels is None:
        raise BadFile(path, f"{path}: truncated or corrupt image; re-export it")
    image = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    names = list(spec.channelnames)
    if all(c in names for c in "RGB"):
        rgb = image[:, :, [names.index(c) for c in "RGB"]]
    elif spec.nchannels >= 3:
        rgb = image[:, :, :3]
    else:
        raise BadFile(path, f"{path}: {spec.nchannels} channel(s) ({', '.join(names)}); a photo needs R, G, B")
    integer = fmt in ("uint16", "uint8")
    if fmt == "uint8":
        raise BadFile(path, f"{path}: an 8-bit image is display-encoded, not linear; give the RAW file "
                           f"or a 16-bit linear TIFF")
    levels = 65535.0 if integer else 1.0
    valid = np.all(np.isfinite(rgb), axis=2)
    rgb = np.where(valid[:, :, None], rgb, 0)
    clipped = np.any(rgb >= conf.clip_fraction, axis=2) if integer else np.zeros(valid.shape, bool)
    if "mask" in names:
        valid &= image[:, :, names.index("mask")] > 0.5
    valid &= ~clipped
    s_noise, o_noise = _default_noise(conf, shot.iso, levels if integer else 16383.0)
    if integer:
        o_noise += 1.0 / (12.0 * levels ** 2)
    if all(f"var.{c}" in names for c in "RGB"):
        variance = image[:, :, [names.index(f"var.{c}") for c in "RGB"]].astype(np.float32)
    else:
        variance = (s_noise * np.maximum(rgb, 0) + o_noise).astype(np.float32)
        shot.warnings.append(f"{path.name}: linear input without variance: noise from the default model")
    shot.warnings.append(f"{path.name}: linear input taken as white-balanced linear Rec.709")
    return CameraFrame(rgb.astype(np.float32), variance, valid, clipped, None, (s_noise, o_noise), np.ones(3),
                       {"black": [0.0], "white": levels, "channels": "RGB"})


def _remosaic_variance(frame: CameraFrame, expected: np.ndarray, conf: Conf) -> np.ndarray:
    """Variance of RAW `frame` if its camera values were `expected` (H, W, 3): the noise
    model at each CFA site's expected value, through the demosaic's squared weights."""
    s_noise, o_noise = frame.noise
    x = np.take_along_axis(expected, frame.colours[:, :, None].astype(np.intp), axis=2)[:, :, 0]
    site_var = s_noise * np.maximum(x, 0) + o_noise
    _, var = DEMOSAIC_METHODS[conf.demosaic](np.zeros_like(x), frame.colours, site_var)
    return var


# ---------------------------------------------------------------------------
# A view: exposures merged to HDR, colour, downscale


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


def _check_consistent(shots: Sequence[Shot], what: str) -> None:
    first = shots[0]
    for s in shots[1:]:
        if s.camera != first.camera:
            raise BadFile(
                s.path, f"{s.path}: taken with {s.camera or 'an unknown camera'!r} but {first.path} with "
                f"{first.camera or 'an unknown camera'!r}; {what} must come from one camera "
                f"(one set of intrinsics and one colour response): remove the odd photos (--skip-bad skips them)"
            )
        if (s.width, s.height) != (first.width, first.height):
            raise BadFile(
                s.path, f"{s.path}: {s.width}x{s.height} pixels but {first.path} is {first.width}x{first.height}; "
                f"{what} must all have the sensor's full size (no crops or resized copies): "
                f"remove the odd photos (--skip-bad skips them)"
            )


def _colour_for(shot: Shot, frame: CameraFrame, colour_matrix) -> tuple[np.ndarray, str]:
    if shot.kind == "linear":
        return np.eye(3), "identity (linear Rec.709 input)"
    if colour_matrix is not None:
        m = np.asarray(colour_matrix, dtype=np.float64)
        if problem := colour_matrix_problem(m):
            raise CaptureError(f"colour matrix from calib is {problem} ({m.tolist()}); "
                               f"re-run `python -m pipeline calib colour`")
        return m, "calibrated (ColorChecker)"
    if shot.xyz_to_camera is not None:
        return camera_to_rec709_matrix(shot.xyz_to_camera, frame.neutral), shot.matrix_source
    rgb_cam = shot.rgb_cam
    problem = colour_matrix_problem(rgb_cam)
    if problem is None and not np.allclose(rgb_cam, np.eye(3)):
        shot.warnings.append(f"{shot.path.name}: no ColorMatrix in the file: LibRaw's camera matrix (rgb_cam) used")
        return np.asarray(rgb_cam, dtype=np.float64), "LibRaw rgb_cam"
    # LibRaw's rgb_cam is the identity when it knows no matrix for the camera.
    why = "LibRaw knows none for this camera" if problem is None else f"LibRaw's is {problem}"
    shot.warnings.append(
        f"{shot.path.name}: no colour matrix ({why}): camera RGB is taken as linear Rec.709 (identity matrix), "
        f"so colours are the camera's own; photograph a ColorChecker into calib/colorchecker to calibrate them")
    return np.eye(3), "identity (no colour matrix known)"


def _load_flatfield(flatfield, height: int, width: int) -> np.ndarray | None:
    if flatfield is None:
        return None
    if isinstance(flatfield, (str, os.PathLike)):
        image, channels, _ = read_exr(flatfield)
        names = [c for c in "RGB" if c in channels]
        ff = image[:, :, [channels.index(c) for c in names]] if len(names) == 3 else image[:, :, :1]
        where = str(flatfield)
    else:
        ff = np.asarray(flatfield, dtype=np.float32)
        ff = ff[:, :, None] if ff.ndim == 2 else ff
        where = "flat field"
    if ff.shape[:2] != (height, width):
        raise CaptureError(f"{where}: {ff.shape[1]}x{ff.shape[0]} but the photos are {width}x{height}; "
                           f"the flat field must be at full sensor size: re-run `python -m pipeline calib flatfield`")
    return ff.astype(np.float32)


def _colour_transform(image: np.ndarray, matrix: np.ndarray, fast: bool) -> np.ndarray:
    """(H, W, 3) float32 -> image @ matrix.T (float32), by OpenCV's per-pixel transform when
    `fast` (the same products, summed in another order)."""
    if fast:
        import cv2

        return cv2.transform(np.ascontiguousarray(image, dtype=np.float32), matrix.astype(np.float32))
    return image @ matrix.T.astype(np.float32)


def linearize_view(files: Sequence[Path], conf: Conf = Conf(), colour_matrix=None, flatfield=None) -> LinearImage:
    """One view (a photo, or an exposure bracket of one camera position) -> LinearImage.

    Args:
        files: the view's RAW (or linear TIFF/EXR) files; more than one is a bracket.
        conf: options.
        colour_matrix: optional (3, 3) ColorChecker matrix (white-balanced camera RGB ->
            linear Rec.709, neutral -> neutral); replaces the file's colour matrix.
        flatfield: optional (H, W[, 3]) gain or path to an EXR, at full sensor size;
            camera RGB is divided by it before white balance.

    Returns:
        LinearImage in photo units, ((raw - black)/(white - black)) / E, white-balanced
        (as shot) and in linear Rec.709; the bracket's exposures merged by inverse
        variance with clipped pixels left out; downscaled when conf.max_size asks.
    """
    _check_conf(conf)
    files = [Path(f) for f in files]
    if not files:
        raise CaptureError("linearize: a view with no files; give at least one photo")
    shots = [inspect_file(f) for f in files]
    _check_consistent(shots, "the photos of a bracket")
    frames = [_read_linear_file(s, conf) if s.kind == "linear" else decode_raw(s, conf, alone=len(shots) == 1)
              for s in shots]
    exposures = [s.exposure for s in shots]
    ff = _load_flatfield(flatfield, shots[0].height, shots[0].width)
    values, variances = [], []
    for frame, e in zip(frames, exposures):
        v, var = frame.camera / e, frame.variance / e ** 2
        if ff is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                v, var = v / ff, var / ff ** 2
            frame.valid &= np.all(ff > 0, axis=2)
        values.append(v)
        variances.append(var)
        # Only the CFA colours and noise model are needed again (second pass); free the rest.
        frame.camera = frame.variance = None
    valid = [f.valid for f in frames]
    shortest = int(np.argmin(exposures))
    merged, merged_var, any_valid = merge_exposures(values, variances, valid, shortest)
    if len(frames) > 1:
        # Weights from each exposure's own noisy value favour its low outliers; weigh
        # again with every exposure's noise evaluated at the merged estimate.
        # (A linear input's variance is not a function of its value: it is kept.)
        second = []
        for frame, e, first in zip(frames, exposures, variances):
            if frame.colours is None:
                second.append(first)
                continue
            expected = merged * e if ff is None else merged * ff * e
            var = _remosaic_variance(frame, expected, conf) / e ** 2
            second.append(var if ff is None else var / ff ** 2)
        merged, merged_var, any_valid = merge_exposures(values, second, valid, shortest)
        variances = second
    noise_var = merged_var
    if conf.interpolation_variance > 0 and any(f.interpolation is not None for f in frames):
        # Interpolation error is the same scene detail in every exposure, not independent
        # noise: the merge's weights average it, they do not reduce it.
        interps = []
        for frame, e in zip(frames, exposures):
            iv = np.zeros_like(values[0]) if frame.interpolation is None else frame.interpolation / e ** 2
            interps.append(iv if ff is None else iv / ff ** 2)
            frame.interpolation = None
        merged_interp, _, _ = merge_exposures(interps, variances, valid, shortest)
        merged_var = merged_var + np.float32(conf.interpolation_variance) * merged_interp
    neutral = frames[0].neutral
    m, colour_source = _colour_for(shots[0], frames[0], colour_matrix)
    # White balance folded into the colour matrix: rgb = M diag(1 / neutral) camera.
    m_wb = m / neutral[None, :]
    fast = conf.fast
    # The colour matrix mixes channels; per-pixel covariances are dropped (diagonal
    # approximation, exact for bilinear whose channels share no sites):
    # var_i = sum_j (M_ij / n_j)^2 var_j.
    rgb = _colour_transform(merged, m_wb, fast)
    variance = _colour_transform(merged_var, m_wb ** 2, fast)
    sigma = np.sqrt(_colour_transform(noise_var, m_wb ** 2, fast))
    if fast:
        # Or-ed over channel views: numpy's reductions over a last axis of 3 are slow.
        above = rgb > np.float32(conf.black_snr) * sigma
        black = ~(above[:, :, 0] | above[:, :, 1] | above[:, :, 2])
        finite = np.isfinite(rgb, out=above)
        mask = any_valid & ~black & finite[:, :, 0] & finite[:, :, 1] & finite[:, :, 2]
        del above, finite
    else:
        black = ~np.any(rgb > conf.black_snr * sigma, axis=2)
        mask = any_valid & ~black & np.all(np.isfinite(rgb), axis=2)
    del sigma
    clipped_all = frames[0].clipped if len(frames) == 1 else np.all(np.stack([f.clipped for f in frames]), axis=0)
    # Dynamic range: brightest valid green over the noise floor at zero signal of the
    # longest exposure (its read noise in photo units).
    longest = int(np.argmax(exposures))
    floor = math.sqrt(frames[longest].noise[1]) / exposures[longest] / float(neutral[1])
    peak = float(rgb[:, :, 1][mask].max()) if mask.any() else 0.0
    stops = math.log2(peak / floor) if peak > 0 and floor > 0 else 0.0
    _check_usable(files, float(mask.mean()), float(clipped_all.mean()), float((black & any_valid).mean()), stops,
                  conf)
    factor = downscale_factor(rgb.shape[0], rgb.shape[1], conf.max_size)
    if factor > 1:
        # Block means in camera space, where the demosaic's correlation factor is known
        # per channel; the colour matrix commutes with the mean.
        kappa = (1.0, 1.0, 1.0) if shots[0].kind == "linear" else block_variance_factor(conf.demosaic, factor)
        merged, merged_var, mask = downscale_area(merged, merged_var, mask, factor, kappa)
        rgb = _colour_transform(merged, m_wb, fast)
        variance = _colour_transform(merged_var, m_wb ** 2, fast)
    # Neighbouring output pixels stay correlated: a mean over many of them has this
    # much more variance (per camera channel) than the independent-pixel formula.
    if shots[0].kind == "linear":
        correlation = [1.0, 1.0, 1.0]
    else:
        large = np.array(block_variance_factor(conf.demosaic, 24))
        correlation = (large / np.array(block_variance_factor(conf.demosaic, factor)) if factor > 1 else large)
        correlation = [round(float(c), 4) for c in correlation]
    warnings = []
    for s in shots:
        warnings.extend(s.warnings)
    meta = {
        "pipeline:noise_correlation": correlation,
        "pipeline:interpolation_variance": float(conf.interpolation_variance),
        "pipeline:exposure": float(exposures[longest]),
        "pipeline:exposures": [float(e) for e in exposures],
        "pipeline:downscale": int(factor),
        "pipeline:source": [str(f) for f in files],
        "pipeline:dynamic_range_stops": round(stops, 3),
        "pipeline:make": shots[0].make,
        "pipeline:model": shots[0].model,
        "pipeline:colour_matrix": np.round(m, 8).tolist(),
        "pipeline:colour_source": colour_source,
        "pipeline:neutral": np.round(neutral, 8).tolist(),
        "pipeline:levels": frames[0].levels,
        "pipeline:noise_profile": [list(f.noise) for f in frames],
        "pipeline:clipped_fraction": float(clipped_all.mean()),
        "pipeline:valid_fraction": float(mask.mean()),
        "pipeline:sensor_size": [shots[0].width, shots[0].height],
        "pipeline:settings": [{"file": s.path.name, "time_s": s.time_s, "f_number": s.f_number, "iso": s.iso}
                              for s in shots],
        "pipeline:warnings": warnings,
    }
    return LinearImage(rgb.astype(np.float32, copy=False), mask, variance.astype(np.float32, copy=False), meta)


# ---------------------------------------------------------------------------
# The stage

SIDECAR_SUFFIXES = (".xmp",)
"""Files beside the photos that hold edits, not pixels: ignored with a warning."""


def _view_files(capture: Capture, result: StageResult) -> list[tuple[str, list[Path]]]:
    """The capture's views with their photo files; sidecars dropped, empty bracket
    folders refused."""
    from core.capture import PHOTO_SUFFIXES

    base = capture.root / capture.conf.photos.glob.split("*", 1)[0].rstrip("/")
    if base.is_dir():
        for sub in sorted(p for p in base.rglob("*") if p.is_dir() and not p.name.startswith(".")):
            if not any(q.is_file() and not q.name.startswith(".") for q in sub.rglob("*")):
                raise CaptureError(f"{sub}: an empty folder among the photos; put the bracket's RAW files in it "
                                   f"or remove it")
    views = []
    for view in capture.views:
        files = []
        for f in view.files:
            if f.suffix.lower() in SIDECAR_SUFFIXES:
                result.warnings.append(f"{f.name}: sidecar file ignored")
            elif f.suffix.lower() in PHOTO_SUFFIXES or f.suffix.lower() in _JPEG_SUFFIXES:
                files.append(f)
            else:
                raise CaptureError(f"{f}: not a photo ({f.suffix or 'no suffix'}); the photos folder holds RAW "
                                   f"files ({', '.join(PHOTO_SUFFIXES[:5])}, ...) or linear TIFF/EXR: move it out")
        views.append((view.name, files))
    return views


def _inspect_all(views, conf: Conf, skipped: list[dict]) -> tuple[list[tuple[str, list[Path]]], dict[Path, Shot]]:
    """Open every file once before any pixel is decoded, so that a bad file stops the
    stage before anything is written; with skip_bad, drop it (and photos from another
    camera or of another size than the majority)."""
    shots: dict[Path, Shot] = {}
    for name, files in views:
        for f in files:
            try:
                shots[f] = inspect_file(f)
            except BadFile as exc:
                if not conf.skip_bad:
                    raise
                skipped.append({"file": str(f), "reason": str(exc)})
    if not shots:
        raise CaptureError(f"no readable photos: {skipped[0]['reason'] if skipped else 'none given'}")
    ordered = list(shots.values())
    if conf.skip_bad:
        common = collections.Counter((s.camera, s.width, s.height) for s in ordered).most_common(1)[0][0]
        for s in ordered:
            if (s.camera, s.width, s.height) != common:
                skipped.append({"file": str(s.path), "reason": f"{s.camera!r} {s.width}x{s.height} differs from "
                                f"the other photos' {common[0]!r} {common[1]}x{common[2]}"})
                del shots[s.path]
    else:
        _check_consistent(ordered, "all photos of a capture")
    kept = [(name, [f for f in files if f in shots]) for name, files in views]
    return [(name, files) for name, files in kept if files], shots


BYTES_PER_PIXEL_SHOT = 96
"""Peak working memory of linearize_view per pixel and exposure: tracemalloc measured 84
bytes on a two-exposure bracket of 3 Mpixel DNGs; bounds the concurrent views."""


def _bounded_workers(requested: int, views, shots: dict[Path, Shot]) -> int:
    """At most `requested` views at once, fewer when their brackets would not fit in half
    of the memory available now."""
    largest = max(sum(shots[f].width * shots[f].height for f in files) for _, files in views)
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return max(1, min(requested, len(views)))
    fit = int(0.5 * available // max(1, largest * BYTES_PER_PIXEL_SHOT))
    workers = max(1, min(requested, len(views), fit))
    if workers < min(requested, len(views)):
        log.info("linearize: %d view(s) at once (memory: %.1f GB free)", workers, available / 1e9)
    return workers


def _worker_init() -> None:
    """A linearize worker process computes on one thread: the pool's processes are the
    parallelism (one view each), and nested OpenCV or OpenEXR threads would only contend."""
    import cv2
    import OpenImageIO as oiio

    cv2.setNumThreads(1)
    oiio.attribute("threads", 1)
    oiio.attribute("exr_threads", 1)


WORKER_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}
"""glibc malloc settings of the worker processes: freed blocks are kept for reuse instead of
returned to the system (no mmap for large blocks, no heap trimming). A view's arrays are
hundreds of MB each, above malloc's largest mmap threshold (32 MB), so by default every one
is fresh pages that the kernel zero-fills on first touch; on a 24 MP photo that was more
system time than the computation (bench/README.md, "scale"). A worker's resident memory then
stays at its largest view's peak, which bounds it anyway. Given by environment because
mallopt's trim threshold is an int, below one 24 MP view's heap. Ignored by other C libraries."""


@contextlib.contextmanager
def _environment(values: dict[str, str]):
    """os.environ updated by `values` for the body (processes spawned in it inherit them)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _linearize_task(name: str, files: list[Path], conf: Conf, colour_matrix, flatfield, staging: Path):
    """`_linearize_one` in a worker: (name, (summary or None, the files skip_bad dropped))."""
    skipped: list[dict] = []
    return name, (_linearize_one(name, files, conf, colour_matrix, flatfield, staging, skipped), skipped)


def _linearize_all(views, conf: Conf, colour_matrix, flatfield, staging: Path, workers: int):
    """Yield (name, (summary, skipped files)) per view as each finishes. With one worker in
    this process; otherwise in a pool of `workers` processes (spawned: the parent may hold
    threads), each holding one view at a time, so memory is bounded by the workers' count
    (`_bounded_workers`) and not by the views'."""
    if workers <= 1:
        for name, files in views:
            yield _linearize_task(name, files, conf, colour_matrix, flatfield, staging)
        return
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                initializer=_worker_init) as pool:
        # The workers are spawned by the submits, with this environment.
        with _environment(WORKER_MALLOC_ENV):
            futures = [pool.submit(_linearize_task, name, files, conf, colour_matrix, flatfield, staging)
                       for name, files in views]
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _linearize_one(name: str, files: list[Path], conf: Conf, colour_matrix, flatfield, staging: Path,
                   skipped: list[dict]) -> dict | None:
    """Linearize one view into staging/<name>.exr; its summary for linearize.json, or None
    when skip_bad dropped all its files."""
    import time

    files = list(files)
    while True:
        start = time.perf_counter()
        try:
            image = linearize_view(files, conf, colour_matrix=colour_matrix, flatfield=flatfield)
            break
        except BadFile as exc:
            if not conf.skip_bad or exc.path not in files:
                raise
            skipped.append({"file": str(exc.path), "reason": str(exc)})
            files.remove(exc.path)
            if not files:
                return None
        except BadView as exc:
            if not conf.skip_bad:
                raise
            skipped.extend({"file": str(f), "reason": str(exc)} for f in files)
            return None
    write_linear(staging / f"{name}.exr", image, conf.compression)
    seconds = time.perf_counter() - start
    meta = image.meta
    w, h = meta["pipeline:sensor_size"]
    return {
        "files": [str(f) for f in files],
        "make": meta["pipeline:make"], "model": meta["pipeline:model"],
        "levels": meta["pipeline:levels"], "exposure": meta["pipeline:exposures"],
        "settings": meta["pipeline:settings"],
        "colour_matrix": meta["pipeline:colour_matrix"], "colour_source": meta["pipeline:colour_source"],
        "neutral": meta["pipeline:neutral"], "noise_profile": meta["pipeline:noise_profile"],
        "downscale": meta["pipeline:downscale"], "size": [image.rgb.shape[1], image.rgb.shape[0]],
        "dynamic_range_stops": meta["pipeline:dynamic_range_stops"],
        "valid_fraction": round(meta["pipeline:valid_fraction"], 6),
        "clipped_fraction": round(meta["pipeline:clipped_fraction"], 6),
        "seconds": round(seconds, 4), "mpixels": w * h * len(files) / 1e6,
        "warnings": meta["pipeline:warnings"],
    }


def _calibration(out_dir: Path):
    """The ColorChecker matrix and flat field written by calib into OUT/calib/, if any."""
    colour_json = out_dir / "calib" / "colour.json"
    flat = out_dir / "calib" / "flatfield.exr"
    matrix = None
    if colour_json.is_file():
        data = read_json(colour_json)
        if not isinstance(data, dict) or "matrix" not in data:
            raise CaptureError(f"{colour_json}: no 'matrix' key; re-run `python -m pipeline calib colour`")
        matrix = np.asarray(data["matrix"], dtype=np.float64)
    return matrix, (flat if flat.is_file() else None), [p for p in (colour_json, flat) if p.is_file()]


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Linearize every view of `capture` into OUT/linear/<view>.exr and linear/linearize.json.

    All files are opened before any is decoded, and the EXRs are written to a staging
    folder moved into place only when every view succeeded, so a bad file never leaves
    a half-written output.
    """
    import dataclasses
    import time

    _check_conf(conf)
    out_dir = Path(out_dir)
    lin_dir = out_dir / "linear"
    record = lin_dir / "linearize.json"
    result = StageResult(stage="linearize")
    views = _view_files(capture, result)
    colour_matrix, flatfield, calib_inputs = _calibration(out_dir)
    inputs = [f for _, files in views for f in files] + calib_inputs
    # Worker count changes nothing in the output.
    fp = fingerprint(dataclasses.replace(conf, workers=1), inputs,
                     extra={"views": [[n, [str(f) for f in files]] for n, files in views]})
    if not force and (done := up_to_date(record, fp, out_dir)) is not None:
        return done
    skipped: list[dict] = []
    names = [name for name, _ in views]
    views, shots = _inspect_all(views, conf, skipped)
    lin_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=lin_dir))
    summaries: dict[str, dict] = {}
    start = time.perf_counter()
    workers = _bounded_workers(conf.workers, views, shots)
    try:
        for name, (summary, dropped_files) in progress(
                _linearize_all(views, conf, colour_matrix, flatfield, staging, workers), desc="linearize",
                total=len(views), unit="view"):
            skipped.extend(dropped_files)
            if summary is not None:
                summaries[name] = summary
        if not summaries:
            raise CaptureError(f"no usable photos: every file was skipped; the first: {skipped[0]['reason']}")
        views = [(name, files) for name, files in views if name in summaries]
        for name, _ in views:
            os.replace(staging / f"{name}.exr", lin_dir / f"{name}.exr")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    wall = time.perf_counter() - start
    dropped = sorted(set(names) - set(summaries))
    result.warnings.extend(f"view {name} dropped: none of its photos is usable" for name in dropped)
    for name, _ in views:
        result.outputs[name] = f"linear/{name}.exr"
        result.warnings.extend(f"{name}: {w}" for w in summaries[name]["warnings"])
    result.warnings.extend(f"skipped {s['file']}: {s['reason']}" for s in skipped)
    mpix = sum(s["mpixels"] for s in summaries.values())
    result.counts.update(views=len(views), photos=sum(len(s["files"]) for s in summaries.values()),
                         skipped_files=len(skipped), dropped_views=len(dropped))
    result.metrics.update(
        dynamic_range_stops={n: s["dynamic_range_stops"] for n, s in sorted(summaries.items())},
        valid_fraction={n: s["valid_fraction"] for n, s in sorted(summaries.items())},
        mpixel_per_s=round(mpix / wall, 3) if wall > 0 else None,
    )
    views_info = {n: summaries[n] for n, _ in views}
    write_record(record, fp, result, views=views_info, skipped=skipped, dropped_views=dropped,
                 conf=dataclasses.asdict(conf))
    return result
