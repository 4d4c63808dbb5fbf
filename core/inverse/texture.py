"""Textured objects: samples to texels, and the per-texel albedo as an image.

UV follows OBJ: (0, 0) is the image's bottom-left corner, so texel row = (1 - v) H.
Texels with too few samples take the object's mean albedo (and are counted), so the
written texture never holds NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix, diags, identity
from scipy.sparse.linalg import splu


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


def per_texel_subset(texel: np.ndarray, per_texel: int, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of at most `per_texel` samples of every texel (-1: none), drawn at random:
    the texture pass's cost is then bounded by the texels, not by the photos' pixels."""
    rng = np.random.default_rng(seed)
    idx = rng.permutation(np.flatnonzero(texel >= 0))
    idx = idx[np.argsort(texel[idx], kind="stable")]
    group = texel[idx]
    first = np.searchsorted(group, group, side="left")
    return np.sort(idx[np.arange(len(idx)) - first < per_texel])


TEXEL_MODELS = {"box": 1, "affine": 3}
"""The albedo inside one texel (name: parameters per channel): `box` one constant; `affine` a
constant and slopes along u and v about the texel's centre. An affine function's mean over
the texel is its centre value, so either model's intercept is the texel's area-average
albedo, the value kd.exr holds (and pipeline.score compares with the truth's area average)."""

AFFINE_SLOPE_RIDGE = 1e-3
"""Ridge on the affine slopes, times the texel's intercept information: conditioning only
(a uniformly covered texel has a00 / 12 of slope information, 83 x this), so a texel whose
samples lie on a line or a point still has a finite intercept, and the box value at one sample."""


def texel_design(uv: np.ndarray, size: int, model: str) -> np.ndarray:
    """(N, k) regressors of `model` (TEXEL_MODELS) at uv (N, 2) on a size x size grid: 1 and, for
    affine, the offsets (du, dv) from the texel centre in texel widths, in (-1/2, 1/2), du along
    the columns (u) and dv down the rows (1 - v), the texel as texel_index assigns it (0 where uv is NaN)."""
    if model not in TEXEL_MODELS:
        raise ValueError(f"unknown texel model {model!r}; valid: {', '.join(TEXEL_MODELS)}")
    ones = np.ones((len(uv), 1))
    if model == "box":
        return ones
    ok = np.all(np.isfinite(uv), axis=1)
    x = np.clip(np.where(ok, uv[:, 0], 0.5), 0.0, 1.0 - 1e-9) * size
    y = (1.0 - np.clip(np.where(ok, uv[:, 1], 0.5), 0.0, 1.0 - 1e-9)) * size
    du = np.where(ok, x - np.floor(x) - 0.5, 0.0)
    dv = np.where(ok, y - np.minimum(np.floor(y), size - 1) - 0.5, 0.0)
    return np.concatenate([ones, du[:, None], dv[:, None]], axis=1)


FOOTPRINT_SPACING = 0.125
"""Largest spacing, in texel widths, of the square grid of points that averages a sample's
pixel footprint (`footprint_nodes`): a border crossing a footprint is then placed to within
1/16 of a texel, so the albedos mix in about the right shares."""

FOOTPRINT_MAX_NODES = 8
"""At most this many points per side (64 per sample): footprints wider than a texel at the
finest resolutions are rare (the texels are then finer than the photos can resolve)."""


def footprint_nodes(jacobian: np.ndarray, size: int, quantile: float = 0.9) -> int:
    """Points per side of the footprint grid on a size x size texture: the footprints' extent in
    texel widths (the larger of |du/dcol| + |du/drow| and the same for v; `quantile` of the
    samples) over FOOTPRINT_SPACING, rounded up to a power of 2 (so the grids of successive
    resolutions nest), in [1, FOOTPRINT_MAX_NODES]."""
    if not len(jacobian):
        return 1
    extent = np.abs(jacobian).sum(axis=2).max(axis=1) * size
    q = float(np.quantile(extent, quantile)) / FOOTPRINT_SPACING
    return int(min(2 ** math.ceil(math.log2(q)) if q > 1 else 1, FOOTPRINT_MAX_NODES))


@dataclass(frozen=True)
class TexelMatrix:
    """Every sample's albedo as a linear function of the texels' parameters: albedo_n =
    matrix[n] @ beta, beta (T k,) texel-major (the k = TEXEL_MODELS[model] parameters of
    texel t at t k ... t k + k - 1, the intercept first)."""

    matrix: csr_matrix
    """(N, T k)."""
    n_texels: int
    k: int

    @classmethod
    def from_texels(cls, texel: np.ndarray, n_texels: int, x: np.ndarray | None = None) -> "TexelMatrix":
        """Each sample in one texel (N,) in [0, n_texels), with its regressors x (N, k) (default 1)."""
        x = np.ones((len(texel), 1)) if x is None else np.asarray(x, dtype=np.float64)
        n, k = x.shape
        cols = texel[:, None] * k + np.arange(k)[None]
        return cls(csr_matrix((x.ravel(), cols.ravel(), np.arange(0, n * k + 1, k)), shape=(n, n_texels * k)),
                   n_texels, k)


def texel_matrix(uv: np.ndarray, size: int, model: str, jacobian: np.ndarray | None = None,
                 nodes: int | None = None) -> TexelMatrix:
    """The texels' parameters to each sample's albedo on a size x size grid, `model`'s regressors
    (texel_design) evaluated where the sample looks.

    Without `jacobian`, at the sample's uv (its pixel centre). With it ((N, 2, 2): d uv / d
    (column, row) of the sample's pixel, `uv_jacobian`), averaged over the pixel: a photo's pixel
    is the mean radiance over its square (a box pixel filter), so a pixel on a texel border mixes
    the two albedos. Averaging over a nodes x nodes grid of the square (its cells' centres;
    default `footprint_nodes`) makes such samples consistent with the texels instead of
    outliers, which lowers both the per-texel error and the reduced chi^2 (bench/README.md,
    "estimate", textures, measures it; 1 x 1 is the centre only)."""
    if jacobian is None:
        return TexelMatrix.from_texels(np.maximum(texel_index(uv, size), 0), size * size,
                                       texel_design(uv, size, model))
    nodes = footprint_nodes(jacobian, size) if nodes is None else nodes
    o = (np.arange(nodes) + 0.5) / nodes - 0.5
    ox, oy = (a.ravel() for a in np.meshgrid(o, o))
    k = texel_design(uv[:1], size, model).shape[1]  # (and an unknown model's ValueError)
    n = len(uv)
    vals = np.empty((n, len(ox), k))
    cols = np.empty((n, len(ox), k), np.int64)
    ok = np.all(np.isfinite(uv), axis=1)
    for j, (x, y) in enumerate(zip(ox, oy)):
        at = uv + jacobian[:, :, 0] * x + jacobian[:, :, 1] * y
        at[:, 0] = np.mod(at[:, 0], 1.0)  # u wraps around the seam (the uv_jacobian convention)
        at = np.where(ok[:, None], at, uv)
        vals[:, j] = texel_design(at, size, model) / len(ox)
        cols[:, j] = np.maximum(texel_index(at, size), 0)[:, None] * k + np.arange(k)[None]
    per = len(ox) * k
    m = csr_matrix((vals.ravel(), cols.ravel(), np.arange(0, n * per + 1, per)), shape=(n, size * size * k))
    m.sum_duplicates()
    return TexelMatrix(m, size * size, k)


def uv_jacobian(uv_map: np.ndarray, on_object: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """(N, 2, 2) d uv / d (column, row) at the pixels (N, 2) (row, column) of a view's uv map
    (H, W, 2): central differences over the neighbours on the object (`on_object` (H, W)),
    one-sided at its outline and the image's border, 0 where neither neighbour is on it; u's
    differences wrapped into [-1/2, 1/2) (the seam)."""
    h, w = on_object.shape
    r, c = pixel[:, 0], pixel[:, 1]
    out = np.zeros((len(pixel), 2, 2))
    for axis, (dr, dc) in enumerate(((0, 1), (1, 0))):
        r1, c1 = np.clip(r + dr, 0, h - 1), np.clip(c + dc, 0, w - 1)
        r0, c0 = np.clip(r - dr, 0, h - 1), np.clip(c - dc, 0, w - 1)
        ok1 = on_object[r1, c1] & (r + dr < h) & (c + dc < w)  # a neighbour off the image is not one
        ok0 = on_object[r0, c0] & (r - dr >= 0) & (c - dc >= 0)
        here = uv_map[r, c]
        d = np.where(ok1[:, None], uv_map[r1, c1], here) - np.where(ok0[:, None], uv_map[r0, c0], here)
        d[:, 0] = np.mod(d[:, 0] + 0.5, 1.0) - 0.5
        steps = ok1.astype(np.float64) + ok0.astype(np.float64)
        out[:, :, axis] = np.where(steps[:, None] > 0, d / np.maximum(steps, 1.0)[:, None], 0.0)
    return np.where(np.isfinite(out), out, 0.0)


def _normal_equations(x: TexelMatrix, w: np.ndarray, ep: np.ndarray, y: np.ndarray,
                      rows: np.ndarray | None = None):
    """Per channel c, the sparse X^T diag(w ep^2) X (P, P) and X^T (w ep y) (P,), over `rows`
    (default all), for the regression y ~ ep (X beta)."""
    if rows is not None:
        m, w, ep, y = x.matrix[rows], w[rows], ep[rows], y[rows]
    else:
        m = x.matrix
    out = []
    for c in range(3):
        xc = diags(np.sqrt(w[:, c]) * ep[:, c]) @ m
        out.append(((xc.T @ xc).tocsc(), m.T @ (w[:, c] * ep[:, c] * y[:, c])))
    return out


MIN_COVERAGE = 1.0
"""Texels covered by less than this many samples' worth of footprint (the sum of their shares)
are not fitted: they hold the fallback albedo. A texel touched only by the edges of its
neighbours' pixels would otherwise take a value from slivers, in held-out photos mostly noise
(bench/README.md, "estimate", textures, measures it)."""


def coverage(x: TexelMatrix, rows: np.ndarray | None = None) -> np.ndarray:
    """(T,) each texel's footprint share summed over the samples (`rows`, default all): its
    sample count at the pixel centres, the area it is seen over in pixels with footprints."""
    m = x.matrix if rows is None else x.matrix[rows]
    return np.asarray(m[:, ::x.k].sum(axis=0)).ravel()


def _used(a, x: TexelMatrix, cover: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T,) texels with intercept information and MIN_COVERAGE (`cover`, `coverage`), and (P,) their parameters."""
    a00 = a.diagonal()[::x.k]
    seen = a00 > 1e-12 * max(float(a00.max()), 1e-300) if len(a00) else a00 > 0
    seen &= cover >= MIN_COVERAGE - 1e-9
    return seen, np.repeat(seen, x.k)


def _regularized(a, x: TexelMatrix):
    """a with the slope ridge (AFFINE_SLOPE_RIDGE x the texel's intercept information) on its slope diagonal."""
    if x.k == 1:
        return a
    a00 = a.diagonal()[::x.k]
    ridge = np.zeros((x.n_texels, x.k))
    ridge[:, 1:] = AFFINE_SLOPE_RIDGE * a00[:, None]
    return (a + diags(ridge.ravel())).tocsc()


def _solve(a, b: np.ndarray, x: TexelMatrix, cover: np.ndarray, fallback: float = 0.0):
    """beta (T, k) of the regularized normal equations on the texels with information and
    coverage (`_used`), the others held at (fallback, 0...) (their shares of the samples they
    touch moved to the right-hand side); the intercept floored at 0 (an albedo). Also returns
    the factor of the used block and the used parameters (for variances), None if none is used."""
    seen, used = _used(a, x, cover)
    beta = np.zeros(x.n_texels * x.k)
    beta[::x.k] = fallback
    lu = None
    if used.any():
        a = _regularized(a, x).tocsr()
        rhs = b[used] - (a[used][:, ~used] @ beta[~used] if (~used).any() else 0.0)
        lu = splu(a[used][:, used].tocsc())
        beta[used] = lu.solve(rhs)
    beta = beta.reshape(x.n_texels, x.k)
    beta[:, 0] = np.maximum(beta[:, 0], 0.0)
    return beta, lu, used


INVERSE_PROBE_DISTANCE = 6
"""The texels' standard errors, the diagonal of the inverse normal equations at their
intercepts, are probed: one solve per colour of a colouring whose texels of one colour are
over this many couplings apart (`texel_colours`), with the sum of their unit vectors; each
texel's entry then also holds its covariances with the same-coloured ones, which fall off
with the distance, so this distance keeps them close to the exact diagonal at a fraction of
its cost (bench/README.md, "estimate", textures, measures both). Without footprints no
two texels couple, one colour holds them all, and the diagonal is exact."""


def texel_colours(x: TexelMatrix, distance: int) -> np.ndarray:
    """(T,) a greedy colouring of the texels in which two of one colour are more than
    `distance` couplings apart: two texels couple when a sample's footprint covers both."""
    xi = x.matrix[:, ::x.k].tocsc()
    step = (xi.T @ xi + identity(x.n_texels)).tocsr()
    step.data[:] = 1.0
    reach = step
    for _ in range(distance - 1):
        reach = reach @ step
        reach.data[:] = 1.0
    colour = np.full(x.n_texels, -1)
    for t in range(x.n_texels):
        near = colour[reach.indices[reach.indptr[t]:reach.indptr[t + 1]]]
        taken = np.zeros(len(near) + 1, bool)
        taken[near[(near >= 0) & (near <= len(near))]] = True
        colour[t] = int(np.argmin(taken))
    return colour


def intercept_variances(lu, used: np.ndarray, k: int, colours: np.ndarray):
    """The diagonal of the inverse of `lu`'s matrix (the normal equations on the `used` (P,)
    parameters, k a texel) at the intercepts, probed with `colours` (T,) (`texel_colours`).
    Returns the intercepts' texels, their places among the used parameters, and the entries."""
    where = np.flatnonzero(used)
    icpt = np.flatnonzero(where % k == 0)
    tex = where[icpt] // k
    probes = np.zeros((len(where), int(colours[tex].max()) + 1 if len(tex) else 1))
    probes[icpt, colours[tex]] = 1.0
    return tex, icpt, lu.solve(probes)[icpt, colours[tex]]


HELD_OUT_FOLDS = 10
"""With more photos than this, held_out_rss leaves out folds of photos (every HELD_OUT_FOLDS-th
photo in capture order together, so each fold's views spread around the object) instead of
single photos: its cost, one sparse solve per fold and channel, is then bounded whatever the
photo count."""


def held_out_rss(ep: np.ndarray, target: np.ndarray, w: np.ndarray, photo: np.ndarray, x: TexelMatrix,
                 folds: int = HELD_OUT_FOLDS) -> float:
    """Weighted RSS of every sample predicted by the texels' parameters fitted without its photo.

    ep, target, w: (N, 3) E/pi, radiance minus the specular term, weights; photo (N,) int; x:
    the samples' texel matrix (texel_matrix). Exact leave-one-photo-out of texel_albedos' solve
    (the normal equations less the photo's own, solved again), leave-one-fold-out with more
    than `folds` photos (HELD_OUT_FOLDS); a texel the other photos cover less than
    MIN_COVERAGE (seen only by the held-out photo, or only at its neighbours' pixel edges) is
    predicted by the object's mean albedo without that photo (a texture finer than the views
    cover pays for it)."""
    photos, rank = np.unique(photo, return_inverse=True)
    group = rank % folds if len(photos) > folds else rank
    full = _normal_equations(x, w, ep, target)
    full_cover = coverage(x)
    total = 0.0
    for q in np.unique(group):
        held = np.flatnonzero(group == q)
        own = _normal_equations(x, w, ep, target, held)
        cover = full_cover - coverage(x, held)
        out = group != q
        for c in range(3):
            a = (full[c][0] - own[c][0]).tocsc()
            b = full[c][1] - own[c][1]
            beta, _, _ = _solve(a, b, x, cover, _mean_albedo(ep[out, c], target[out, c], w[out, c]))
            pred = ep[held, c] * (x.matrix[held] @ beta.ravel())
            total += float(np.sum(w[held, c] * (target[held, c] - pred) ** 2))
    return total


def _mean_albedo(ep: np.ndarray, target: np.ndarray, w: np.ndarray) -> float:
    """The one albedo that best explains target ~ albedo x ep (weights w), all (N,): the fallback
    of texels that are not fitted."""
    return float(np.sum(w * ep * target) / max(np.sum(w * ep ** 2), 1e-300))


def has_lobe(fit) -> bool:
    """Whether `fit` (a brdf_fit.BrdfFit) has a specular lobe to hold."""
    return fit.model != "lambert" and bool(np.any(fit.ks > 0))


def specular_removed(problem, fit) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) the lobe's integral S at `fit`'s roughness and ior on `problem`'s samples (zeros
    without a lobe), and the radiance with ks S taken away: what the texel albedos explain."""
    spec = problem.specular(fit.roughness, fit.ior) if has_lobe(fit) else np.zeros_like(problem.e)
    return spec, problem.samples.radiance - fit.ks * spec


def texel_albedos(problem, fit, shared_cov: np.ndarray | None, robust_k: float, size: int | None = None,
                  model: str = "box", jacobian: np.ndarray | None = None, step: float = 2e-3,
                  matrix: TexelMatrix | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-texel albedo (T, 3), its standard error (T, 3), sample counts (T,) and the final fit
    weights (N, 3) with the shared specular parameters held at `fit`'s, on the samples of
    `problem` (a brdf_fit.BrdfProblem, usually more per texel than the joint fit's subsample had),
    on a size x size grid (default the problem's own texels, a square grid).

    With ks, roughness and ior fixed, the texels' parameters are the weighted least squares of
    B - ks S on (E/pi) x the samples' texel matrix (`texel_matrix` of `model`, over each pixel's
    footprint given the samples' `jacobian`, else at their uv): box, one albedo per texel;
    affine, also slopes in the offsets from the texel centre (the intercept is the area
    average). Without footprints every sample sees one texel and the texels separate (box: kd =
    sum w (E/pi) (B - ks S) / sum w (E/pi)^2); with them the normal equations couple neighbours
    across their borders, solved sparse. The intercept is floored at 0; two Cauchy reweightings
    as in the joint fit (noise-model weights at the prediction where the problem has a noise
    model). Its variance is the diagonal of the inverse normal equations (probed,
    INVERSE_PROBE_DISTANCE), reduced-chi^2 scaled, plus the shared parameters' covariance
    `shared_cov` (ks_r, ks_g, ks_b, roughness, ior) carried through d kd / d theta = -u, u the
    same solve with the lobe's derivative columns for targets (as in uncertainty.brdf_uncertainty).
    `matrix`: that texel matrix when the caller has built it already.
    """
    from .brdf_fit import robust_weights

    s = problem.samples
    if size is None:
        size = int(round(math.sqrt(problem.n_texels)))
        if size * size != problem.n_texels:
            raise ValueError(f"texel_albedos: {problem.n_texels} texels is not a square grid")
    x = texel_matrix(s.uv, size, model, jacobian) if matrix is None else matrix
    t, k = x.n_texels, x.k
    cover = coverage(x)
    ep = problem.e / np.pi
    lobe = has_lobe(fit)
    spec, target = specular_removed(problem, fit)
    robust = np.ones(len(s))
    problem.reweight(None)
    for it in range(3):
        w = problem.w0 * robust[:, None]
        sols = [_solve(a, b, x, cover, _mean_albedo(ep[:, c], target[:, c], w[:, c]))
                for c, (a, b) in enumerate(_normal_equations(x, w, ep, target))]
        beta = np.stack([sol[0] for sol in sols], axis=1)  # (T, 3, k)
        pred = np.stack([x.matrix @ beta[:, c].ravel() for c in range(3)], axis=1) * ep + fit.ks * spec
        if it < 2:
            problem.reweight(pred)
            robust = robust_weights(s.radiance - pred, problem.w0, robust_k)
    kd = beta[..., 0]
    centre = texel_index(s.uv, size)
    counts = np.bincount(centre[centre >= 0], minlength=t)
    n_used = sum(int(sol[2].sum()) for sol in sols)
    red = float(np.sum(w * (s.radiance - pred) ** 2)) / max(3 * len(s) - n_used - 5 * lobe, 1)
    cols = None
    if lobe and shared_cov is not None and shared_cov.shape == (5, 5):
        terms = problem.terms(fit.roughness)
        plus = problem.specular(fit.roughness * (1 + step), fit.ior)
        cols = np.zeros((len(s), 3, 5))
        for c in range(3):
            cols[:, c, c] = spec[:, c]
        cols[:, :, 3] = fit.ks * (plus - spec) / (fit.roughness * step)
        cols[:, :, 4] = fit.ks * terms.derivative_ior(fit.ior)
    var = np.full((t, 3), np.inf)
    colours = texel_colours(x, INVERSE_PROBE_DISTANCE)
    for c, (_, lu, used) in enumerate(sols):
        if lu is None:
            continue
        tex, icpt, diag = intercept_variances(lu, used, k, colours)
        var[tex, c] = red * diag
        if cols is not None:
            g = x.matrix.T @ (w[:, c, None] * ep[:, c, None] * cols[:, c, :])  # (P, 5)
            u = lu.solve(g[used])[icpt]
            var[tex, c] += np.einsum("tj,jk,tk->t", u, shared_cov, u)
    return kd, np.sqrt(np.maximum(var, 0.0)), counts, w
