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


def per_texel_subset(texel: np.ndarray, per_texel: int, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of at most `per_texel` samples of every texel (-1: none), drawn at random:
    the texture pass's cost is then bounded by the texels, not by the photos' pixels."""
    rng = np.random.default_rng(seed)
    idx = rng.permutation(np.flatnonzero(texel >= 0))
    idx = idx[np.argsort(texel[idx], kind="stable")]
    group = texel[idx]
    first = np.searchsorted(group, group, side="left")
    return np.sort(idx[np.arange(len(idx)) - first < per_texel])


def held_out_rss(ep: np.ndarray, target: np.ndarray, w: np.ndarray, texel: np.ndarray, photo: np.ndarray,
                 n_texels: int) -> float:
    """Weighted RSS of every sample predicted by the per-texel albedo fitted without its photo.

    ep, target, w: (N, 3) E/pi, radiance minus the specular term, weights; texel (N,) in [0, T);
    photo (N,) int. Exact leave-one-photo-out of the one-parameter fits kd = sum w ep y / sum w ep^2,
    from per (texel, photo) sums; a texel seen only by the held-out photo is predicted by the
    object's mean albedo without that photo (a texture finer than the views cover pays for it)."""
    n_photo = int(photo.max()) + 1 if len(photo) else 1
    key = texel * n_photo + photo
    size = n_texels * n_photo
    total = 0.0
    for c in range(3):
        s_ee = np.bincount(key, w[:, c] * ep[:, c] ** 2, size).reshape(n_texels, n_photo)
        s_ey = np.bincount(key, w[:, c] * ep[:, c] * target[:, c], size).reshape(n_texels, n_photo)
        s_yy = np.bincount(key, w[:, c] * target[:, c] ** 2, size).reshape(n_texels, n_photo)
        a_out = s_ee.sum(1, keepdims=True) - s_ee
        b_out = s_ey.sum(1, keepdims=True) - s_ey
        mean_out = (s_ey.sum() - s_ey.sum(0)) / np.maximum(s_ee.sum() - s_ee.sum(0), 1e-300)
        seen = a_out > 1e-12 * max(float(s_ee.max()), 1e-300)
        kd = np.where(seen, np.maximum(b_out / np.where(seen, a_out, 1.0), 0.0), mean_out[None, :])
        total += float(np.sum(s_yy - 2.0 * kd * s_ey + kd ** 2 * s_ee))
    return total


def has_lobe(fit) -> bool:
    """Whether `fit` (a brdf_fit.BrdfFit) has a specular lobe to hold."""
    return fit.model != "lambert" and bool(np.any(fit.ks > 0))


def specular_removed(problem, fit) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) the lobe's integral S at `fit`'s roughness and ior on `problem`'s samples (zeros
    without a lobe), and the radiance with ks S taken away: what the texel albedos explain."""
    spec = problem.specular(fit.roughness, fit.ior) if has_lobe(fit) else np.zeros_like(problem.e)
    return spec, problem.samples.radiance - fit.ks * spec


def texel_albedos(problem, fit, shared_cov: np.ndarray | None, robust_k: float, texel: np.ndarray | None = None,
                  n_texels: int | None = None, step: float = 2e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-texel albedo (T, 3), its standard error (T, 3), sample counts (T,) and the final fit
    weights (N, 3) with the shared specular parameters held at `fit`'s, on the samples of
    `problem` (a brdf_fit.BrdfProblem, usually more per texel than the joint fit's subsample had),
    over the problem's texels or the given `texel` (N,) in [0, n_texels) (another resolution).

    With ks, roughness and ior fixed, each texel's kd_c is a one-parameter weighted least squares:
    kd = sum w (E/pi) (B - ks S) / sum w (E/pi)^2, floored at 0; two Cauchy reweightings as in the
    joint fit (noise-model weights at the prediction where the problem has a noise model). Its
    variance is the texel's own, reduced-chi^2 scaled, plus the shared parameters' covariance
    `shared_cov` (ks_r, ks_g, ks_b, roughness, ior) carried through d kd / d theta = -u, with u the
    texel's regression of the lobe's derivative columns on E/pi (as in uncertainty.brdf_uncertainty).
    """
    from .brdf_fit import robust_weights

    s = problem.samples
    texel, t = (problem.texel, problem.n_texels) if texel is None else (texel, n_texels)
    ep = problem.e / np.pi
    lobe = has_lobe(fit)
    spec, target = specular_removed(problem, fit)
    robust = np.ones(len(s))
    problem.reweight(None)
    for it in range(3):
        w = problem.w0 * robust[:, None]
        a = np.stack([np.bincount(texel, w[:, c] * ep[:, c] ** 2, t) for c in range(3)], axis=1)
        num = np.stack([np.bincount(texel, w[:, c] * ep[:, c] * target[:, c], t) for c in range(3)], axis=1)
        kd = np.where(a > 0, np.maximum(num / np.where(a > 0, a, 1.0), 0.0), 0.0)
        pred = kd[texel] * ep + fit.ks * spec
        if it < 2:
            problem.reweight(pred)
            robust = robust_weights(s.radiance - pred, problem.w0, robust_k)
    counts = np.bincount(texel, minlength=t)
    used = a > 0
    red = float(np.sum(w * (s.radiance - pred) ** 2)) / max(3 * len(s) - int(used.sum()) - 5 * lobe, 1)
    var = np.where(used, red / np.where(used, a, 1.0), np.inf)
    if lobe and shared_cov is not None and shared_cov.shape == (5, 5):
        terms = problem.terms(fit.roughness)
        plus = problem.specular(fit.roughness * (1 + step), fit.ior)
        cols = np.zeros((len(s), 3, 5))
        for c in range(3):
            cols[:, c, c] = spec[:, c]
        cols[:, :, 3] = fit.ks * (plus - spec) / (fit.roughness * step)
        cols[:, :, 4] = fit.ks * terms.derivative_ior(fit.ior)
        u = np.zeros((t, 3, 5))
        for c in range(3):
            for j in range(5):
                u[:, c, j] = np.bincount(texel, w[:, c] * ep[:, c] * cols[:, c, j], t)
        u /= np.where(used, a, 1.0)[..., None]
        var = var + np.einsum("tcj,jk,tck->tc", u, shared_cov, u)
    return kd, np.sqrt(np.maximum(var, 0.0)), counts, w
