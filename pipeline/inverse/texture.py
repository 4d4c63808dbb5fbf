"""Textured objects: samples to texels, and the per-texel albedo as an image.

UV follows OBJ: (0, 0) is the image's bottom-left corner, so texel row = (1 - v) H.
Texels with too few samples take the object's mean albedo (and are counted), so the
written texture never holds NaN.
"""

from __future__ import annotations

import math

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


def _normal_sums(key: np.ndarray, n: int, w: np.ndarray, ep: np.ndarray, y: np.ndarray | None,
                 x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Per group of `key` (N,) in [0, n) and channel: sum w ep^2 x x^T (n, 3, k, k) and, given
    y, sum w ep x y (n, 3, k), for the regression y ~ ep (x . beta)."""
    k = x.shape[1]
    a = np.zeros((n, 3, k, k))
    b = None if y is None else np.zeros((n, 3, k))
    for c in range(3):
        wee = w[:, c] * ep[:, c] ** 2
        for i in range(k):
            if b is not None:
                b[:, c, i] = np.bincount(key, w[:, c] * ep[:, c] * x[:, i] * y[:, c], n)
            for j in range(i, k):
                a[:, c, i, j] = a[:, c, j, i] = np.bincount(key, wee * x[:, i] * x[:, j], n)
    return a, b


def _regularized(a: np.ndarray) -> np.ndarray:
    """a (..., k, k) with the slope ridge (AFFINE_SLOPE_RIDGE x a00) on its slope diagonal."""
    k = a.shape[-1]
    if k == 1:
        return a
    ridge = np.zeros((k, k))
    ridge[1:, 1:] = AFFINE_SLOPE_RIDGE * np.eye(k - 1)
    return a + ridge * a[..., :1, :1]


def _solve(a: np.ndarray, b: np.ndarray, seen: np.ndarray, fallback: np.ndarray | float = 0.0) -> np.ndarray:
    """beta (..., k) of the regularized normal equations where `seen`, else (fallback, 0...);
    the intercept floored at 0 (an albedo)."""
    beta = np.zeros(b.shape)
    beta[..., 0] = fallback
    if a.shape[-1] == 1:
        beta[seen] = b[seen] / a[seen][..., 0]
    else:
        beta[seen] = np.linalg.solve(_regularized(a[seen]), b[seen][..., None])[..., 0]
    beta[..., 0] = np.maximum(beta[..., 0], 0.0)
    return beta


def held_out_rss(ep: np.ndarray, target: np.ndarray, w: np.ndarray, texel: np.ndarray, photo: np.ndarray,
                 n_texels: int, design: np.ndarray | None = None) -> float:
    """Weighted RSS of every sample predicted by the per-texel albedo fitted without its photo.

    ep, target, w: (N, 3) E/pi, radiance minus the specular term, weights; texel (N,) in [0, T);
    photo (N,) int; design (N, k): the in-texel model's regressors (texel_design; default the
    box model, 1). Exact leave-one-photo-out of the per-texel fits target ~ ep (design . beta)
    (texel_albedos' solve), from per (texel, photo) sums; a texel seen only by the held-out photo
    is predicted by the object's mean albedo without that photo (a texture finer than the views
    cover pays for it)."""
    n_photo = int(photo.max()) + 1 if len(photo) else 1
    x = np.ones((len(ep), 1)) if design is None else design
    key = texel * n_photo + photo
    size = n_texels * n_photo
    a, b = _normal_sums(key, size, w, ep, target, x)
    k = x.shape[1]
    a = a.reshape(n_texels, n_photo, 3, k, k)
    b = b.reshape(n_texels, n_photo, 3, k)
    s_yy = np.stack([np.bincount(key, w[:, c] * target[:, c] ** 2, size) for c in range(3)], axis=1)
    s_yy = s_yy.reshape(n_texels, n_photo, 3)
    a_out = a.sum(1, keepdims=True) - a
    b_out = b.sum(1, keepdims=True) - b
    s_ee, s_ey = a[..., 0, 0], b[..., 0]
    mean_out = (s_ey.sum((0, 1)) - s_ey.sum(0)) / np.maximum(s_ee.sum((0, 1)) - s_ee.sum(0), 1e-300)
    seen = a_out[..., 0, 0] > 1e-12 * max(float(s_ee.max()), 1e-300)
    beta = _solve(a_out, b_out, seen, np.broadcast_to(mean_out[None], seen.shape))
    return float(np.sum(s_yy - 2.0 * np.einsum("...k,...k->...", beta, b)
                        + np.einsum("...i,...ij,...j->...", beta, a, beta)))


def has_lobe(fit) -> bool:
    """Whether `fit` (a brdf_fit.BrdfFit) has a specular lobe to hold."""
    return fit.model != "lambert" and bool(np.any(fit.ks > 0))


def specular_removed(problem, fit) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) the lobe's integral S at `fit`'s roughness and ior on `problem`'s samples (zeros
    without a lobe), and the radiance with ks S taken away: what the texel albedos explain."""
    spec = problem.specular(fit.roughness, fit.ior) if has_lobe(fit) else np.zeros_like(problem.e)
    return spec, problem.samples.radiance - fit.ks * spec


def texel_albedos(problem, fit, shared_cov: np.ndarray | None, robust_k: float, texel: np.ndarray | None = None,
                  n_texels: int | None = None, step: float = 2e-3,
                  model: str = "box") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-texel albedo (T, 3), its standard error (T, 3), sample counts (T,) and the final fit
    weights (N, 3) with the shared specular parameters held at `fit`'s, on the samples of
    `problem` (a brdf_fit.BrdfProblem, usually more per texel than the joint fit's subsample had),
    over the problem's texels or the given `texel` (N,) in [0, n_texels) (another resolution;
    a square grid, texel_index's).

    With ks, roughness and ior fixed, each texel's albedo is a weighted least squares of
    B - ks S on (E/pi) x texel_design(`model`): box, kd = sum w (E/pi) (B - ks S) / sum w (E/pi)^2;
    affine, the intercept of a plane in the offsets from the texel centre (its area average).
    The intercept is floored at 0; two Cauchy reweightings as in the joint fit (noise-model
    weights at the prediction where the problem has a noise model). Its variance is the texel's
    own, reduced-chi^2 scaled, plus the shared parameters' covariance `shared_cov` (ks_r, ks_g,
    ks_b, roughness, ior) carried through d kd / d theta = -u, with u the intercept of the texel's
    regression of the lobe's derivative columns on its regressors (as in uncertainty.brdf_uncertainty).
    """
    from .brdf_fit import robust_weights

    s = problem.samples
    texel, t = (problem.texel, problem.n_texels) if texel is None else (texel, n_texels)
    size = int(round(math.sqrt(t)))
    if size * size != t:
        raise ValueError(f"texel_albedos: {t} texels is not a square grid")
    x = texel_design(s.uv, size, model)
    k = x.shape[1]
    ep = problem.e / np.pi
    lobe = has_lobe(fit)
    spec, target = specular_removed(problem, fit)
    robust = np.ones(len(s))
    problem.reweight(None)
    for it in range(3):
        w = problem.w0 * robust[:, None]
        a, b = _normal_sums(texel, t, w, ep, target, x)
        used = a[..., 0, 0] > 0
        beta = _solve(a, b, used)
        pred = np.einsum("nck,nk->nc", beta[texel], x) * ep + fit.ks * spec
        if it < 2:
            problem.reweight(pred)
            robust = robust_weights(s.radiance - pred, problem.w0, robust_k)
    kd = beta[..., 0]
    counts = np.bincount(texel, minlength=t)
    red = float(np.sum(w * (s.radiance - pred) ** 2)) / max(3 * len(s) - k * int(used.sum()) - 5 * lobe, 1)
    inv = np.zeros_like(a)
    inv[used] = np.linalg.inv(_regularized(a[used]))
    var = np.where(used, red * inv[..., 0, 0], np.inf)
    if lobe and shared_cov is not None and shared_cov.shape == (5, 5):
        terms = problem.terms(fit.roughness)
        plus = problem.specular(fit.roughness * (1 + step), fit.ior)
        cols = np.zeros((len(s), 3, 5))
        for c in range(3):
            cols[:, c, c] = spec[:, c]
        cols[:, :, 3] = fit.ks * (plus - spec) / (fit.roughness * step)
        cols[:, :, 4] = fit.ks * terms.derivative_ior(fit.ior)
        g = np.zeros((t, 3, k, 5))
        for c in range(3):
            for i in range(k):
                for j in range(5):
                    g[:, c, i, j] = np.bincount(texel, w[:, c] * ep[:, c] * x[:, i] * cols[:, c, j], t)
        u = np.einsum("tck,tckj->tcj", inv[..., 0, :], g)
        var = var + np.einsum("tcj,jk,tck->tc", u, shared_cov, u)
    return kd, np.sqrt(np.maximum(var, 0.0)), counts, w
