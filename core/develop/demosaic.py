"""Demosaicing: linear filters on the normalized CFA, so that linearity is exact, with
the noise variance carried through their squared weights and an estimate of the
interpolation error at edges and texture."""

from __future__ import annotations

import numpy as np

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
    (bench/README.md, "linearize: the simulated sensor's noise model", measures it).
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
    sigma). It brings the z-scores' std near 1 on textured scenes and leaves it there on
    smooth ones (bench/README.md, "linearize: the simulated sensor's noise model", measures it).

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
