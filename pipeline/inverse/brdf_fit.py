"""Known lighting -> BRDF: kd (per texel), ks, roughness, ior from radiance samples.

Variable projection (Golub & Pereyra 1973): for a given roughness alpha and ior mu the
model B_c = kd_c(texel) E_c / pi + ks_c S_c(alpha, mu) is linear in kd and ks, solved
per channel in closed form with non-negativity (texel albedos eliminated by their
normal equations, then ks; a negative coefficient is clamped to 0 and the other
re-solved). The weighted residual of that solution is minimized over mu (inner,
bounded Brent, cheap: mu only changes the Fresnel factor of precomputed lobe nodes)
and alpha (outer: a log-spaced grid on a cheap forward model (fewer lobe nodes, a
subsample), then bounded Brent on log alpha with the full model around its minimum). Weights are 1/variance times the gathered sample weight, times robust
Huber weights from an IRLS loop (Holland & Welsch 1977) so that clipped or
misregistered samples do not pull the fit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from .forward import Environment, ForwardConf, specular_terms
from .samples import NoiseModel, SampleSet


@dataclass(frozen=True)
class BrdfFitConf:
    """Options of the BRDF fit under known lighting."""

    roughness_min: float = 0.02
    """Smallest roughness (Beckmann RMS slope) searched."""
    roughness_max: float = 1.0
    """Largest roughness searched."""
    ior_min: float = 1.05
    """Smallest relative index of refraction searched."""
    ior_max: float = 3.0
    """Largest relative index searched."""
    roughness_grid: int = 7
    """Log-spaced roughness values tried before the Brent refinement."""
    roughness_xtol: float = 0.005
    """Refinement tolerance in log(roughness) (0.5 % relative, a fifth of the quadrature's systematic
    error on fixtures/default)."""
    robust_k: float = 2.385
    """Cauchy scale in robust standard deviations of the standardized residual."""
    irls_iterations: int = 2
    """Robust reweighting passes after the first fit (0: plain weighted least squares)."""
    coarse_lobe: tuple[int, int] | None = (4, 6)
    """Lobe nodes (radial, azimuth) of the cheap forward model the global roughness grid runs on
    (None: the grid uses the full model); the full model then refines around its minimum."""
    coarse_samples: int = 3000
    """Samples (every k-th) the coarse grid runs on."""
    refine_halfwidth: float = 0.15
    """Half-width in log(roughness) of the full model's search around the coarse minimum
    (covers the coarse quadrature's bias, measured within 8 %); re-centred once at an edge."""


@dataclass
class BrdfFit:
    """A fitted lambert(+beckmann) material and its residuals on the fit samples."""

    model: str
    kd: np.ndarray
    """(T, 3) albedo per texel (T = 1 for a homogeneous object)."""
    ks: np.ndarray
    """(3,) specular coefficient (0 for lambert)."""
    roughness: float
    ior: float
    rss: float
    """Weighted residual sum of squares (robust weights included)."""
    robust: np.ndarray
    """(N,) final robust weights in [0, 1]."""
    evaluations: int = 0
    history: list = field(default_factory=list)
    """(roughness, ior, rss) of every outer evaluation."""
    weights: np.ndarray | None = None
    """(N, 3) the fit weights it ended with (BrdfProblem.w0: noise-model weights at its prediction)."""


def solve_linear(e: np.ndarray, s: np.ndarray | None, b: np.ndarray, w: np.ndarray,
                 texel: np.ndarray, n_texels: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Non-negative weighted LS for kd (T, 3) and ks (3,) in b = kd[texel] e / pi + ks s.

    e, s, b, w: (N, 3) irradiance, specular integral (None: lambert), radiance, weights.
    texel: (N,) int in [0, T). Returns kd, ks, weighted RSS.
    """
    ep = e / math.pi
    kd = np.zeros((n_texels, 3))
    ks = np.zeros(3)
    for c in range(3):
        wc = w[:, c]
        a_t = np.bincount(texel, wc * ep[:, c] ** 2, n_texels)
        bt = np.bincount(texel, wc * ep[:, c] * b[:, c], n_texels)
        safe = np.where(a_t > 0, a_t, 1.0)
        if s is not None:
            c_t = np.bincount(texel, wc * ep[:, c] * s[:, c], n_texels)
            d = np.sum(wc * s[:, c] ** 2)
            e_ = np.sum(wc * s[:, c] * b[:, c])
            den = d - np.sum(np.where(a_t > 0, c_t ** 2 / safe, 0.0))
            k = (e_ - np.sum(np.where(a_t > 0, c_t * bt / safe, 0.0))) / den if den > 0 else 0.0
            k = max(k, 0.0)
            kdc = np.where(a_t > 0, (bt - k * c_t) / safe, 0.0)
            if np.any(kdc < 0):
                neg = kdc < 0
                kdc[neg] = 0.0
                # ks alone against the residual of the texels held at zero albedo and the others.
                num = e_ - np.sum(kdc * c_t)
                k = max(num / d, 0.0) if d > 0 else 0.0
                kdc = np.where(a_t > 0, np.maximum((bt - k * c_t) / safe, 0.0), 0.0)
            ks[c] = k
        else:
            kdc = np.where(a_t > 0, np.maximum(bt / safe, 0.0), 0.0)
        kd[:, c] = kdc
    pred = kd[texel] * ep + (ks * s if s is not None else 0.0)
    return kd, ks, float(np.sum(w * (b - pred) ** 2))


def robust_weights(residual: np.ndarray, w: np.ndarray, k: float) -> np.ndarray:
    """Cauchy weights (N,) from residuals (N, 3) and LS weights (N, 3).

    The per-sample standardized residual z = sqrt(mean_c w r^2) is scaled by its robust
    spread 1.4826 MAD (so model error and noise both set the scale); weight
    1 / (1 + (z / (k scale))^2). Redescending, so gross outliers (clipped or misregistered
    samples) lose nearly all weight (Holland & Welsch 1977; k = 2.385 is 95 % efficient).
    """
    z = np.sqrt(np.mean(w * residual ** 2, axis=1))
    scale = 1.4826 * np.median(z)
    if not np.isfinite(scale) or scale <= 0:
        return np.ones(len(z))
    return 1.0 / (1.0 + (z / (k * scale)) ** 2)


class BrdfProblem:
    """The fit's precomputed state: irradiance per sample and lobe terms per roughness."""

    def __init__(self, env: Environment, samples: SampleSet, texel: np.ndarray, n_texels: int,
                 fconf: ForwardConf = ForwardConf(), noise: NoiseModel | None = None):
        self.env, self.samples, self.texel, self.n_texels, self.fconf = env, samples, texel, n_texels, fconf
        self.noise = noise
        self.e = env.irradiance(samples.normal, samples.vis)
        self.w0 = samples.fit_weights()
        self._terms: dict[float, object] = {}

    def reweight(self, prediction: np.ndarray | None) -> None:
        """Fit weights from the noise model at `prediction` (samples.NoiseModel); None, or no
        noise model, restores the measured variances' weights."""
        if prediction is None or self.noise is None:
            self.w0 = self.samples.fit_weights()
            return
        self.w0 = self.noise.fit_weights(self.samples, prediction)

    def terms(self, alpha: float):
        key = round(float(alpha), 12)
        if key not in self._terms:
            if len(self._terms) > 6:
                self._terms.pop(next(iter(self._terms)))
            self._terms[key] = specular_terms(self.env, self.samples.normal, self.samples.view, alpha,
                                              self.fconf, self.samples.vis)
        return self._terms[key]

    def specular(self, alpha: float, ior: float) -> np.ndarray:
        return self.terms(alpha).evaluate(ior)

    def solve(self, alpha: float | None, ior: float | None, robust: np.ndarray):
        w = self.w0 * robust[:, None]
        s = None if alpha is None else self.specular(alpha, ior)
        kd, ks, rss = solve_linear(self.e, s, self.samples.radiance, w, self.texel, self.n_texels)
        return kd, ks, rss, s

    def predict(self, kd: np.ndarray, ks: np.ndarray, alpha: float | None, ior: float | None) -> np.ndarray:
        b = kd[self.texel] * self.e / math.pi
        if alpha is not None and np.any(ks > 0):
            b = b + ks * self.specular(alpha, ior)
        return b


def best_ior(problem: BrdfProblem, alpha: float, robust: np.ndarray, conf: BrdfFitConf) -> tuple[float, float]:
    res = minimize_scalar(lambda mu: problem.solve(alpha, mu, robust)[2], bounds=(conf.ior_min, conf.ior_max),
                          method="bounded", options={"xatol": 2e-3})
    # The bounded search never evaluates the ends; an ior at the bound is common (F flat in mu).
    best = (float(res.x), float(res.fun))
    for mu in (conf.ior_min, conf.ior_max):
        r = problem.solve(alpha, mu, robust)[2]
        if r < best[1]:
            best = (mu, r)
    return best


def fit_brdf(problem: BrdfProblem, model: str, conf: BrdfFitConf = BrdfFitConf(),
             start: tuple[float, float] | None = None) -> BrdfFit:
    """Fit `model` ("lambert" or "lambert+beckmann") by variable projection with IRLS.

    `start` (roughness, ior) restricts the first search to around that point (used by
    the factorization's later rounds); a started fit keeps the problem's current weights (w0).
    """
    n = len(problem.samples)
    robust = np.ones(n)
    history: list = []
    if start is None:
        problem.reweight(None)  # a fresh fit starts from the measured variances
    if model == "lambert":
        kd, ks, rss, _ = problem.solve(None, None, robust)
        for _ in range(conf.irls_iterations):
            pred = problem.predict(kd, ks, None, None)
            problem.reweight(pred)
            resid = problem.samples.radiance - pred
            robust = robust_weights(resid, problem.w0, conf.robust_k)
            kd, ks, rss, _ = problem.solve(None, None, robust)
        return BrdfFit("lambert", kd, np.zeros(3), float("nan"), float("nan"), rss, robust, 1, history,
                       problem.w0)
    if model != "lambert+beckmann":
        raise ValueError(f"unknown BRDF model {model!r}; valid: lambert, lambert+beckmann")

    lo, hi = math.log(conf.roughness_min), math.log(conf.roughness_max)

    def make_outer(prob: BrdfProblem, weights):
        def outer(log_alpha: float) -> float:
            alpha = math.exp(log_alpha)
            mu, rss = best_ior(prob, alpha, weights(), conf)
            history.append((alpha, mu, rss))
            return rss
        return outer

    outer = make_outer(problem, lambda: robust)

    def search(fun, a_lo: float, a_hi: float, grid: int, xatol: float) -> float:
        xs = np.linspace(a_lo, a_hi, grid)
        vals = [fun(x) for x in xs]
        i = int(np.argmin(vals))
        lo_i, hi_i = xs[max(i - 1, 0)], xs[min(i + 1, grid - 1)]
        if hi_i - lo_i < 1e-9:
            return float(xs[i])
        res = minimize_scalar(fun, bounds=(lo_i, hi_i), method="bounded", options={"xatol": xatol})
        return float(res.x) if res.fun <= vals[i] else float(xs[i])

    def refine(centre: float, half: float) -> float:
        # Bounded Brent on the full model; once re-centred if the minimum sits at an inner edge.
        for _ in range(2):
            a, b = max(lo, centre - half), min(hi, centre + half)
            res = minimize_scalar(outer, bounds=(a, b), method="bounded", options={"xatol": conf.roughness_xtol})
            x = float(res.x)
            at_edge = (x - a < 2 * conf.roughness_xtol and a > lo) or (b - x < 2 * conf.roughness_xtol and b < hi)
            centre = x
            if not at_edge:
                break
        return centre

    if start is None and conf.coarse_lobe is not None:
        step = max(1, n // max(conf.coarse_samples, 1))
        idx = np.arange(0, n, step)
        coarse = BrdfProblem(problem.env, problem.samples.subset(idx), problem.texel[idx], problem.n_texels,
                             dataclasses.replace(problem.fconf, lobe_radial=conf.coarse_lobe[0],
                                                 lobe_azimuth=conf.coarse_lobe[1]))
        ones = np.ones(len(idx))
        log_alpha = search(make_outer(coarse, lambda: ones), lo, hi, conf.roughness_grid, 0.02)
        log_alpha = refine(log_alpha, conf.refine_halfwidth)
    elif start is None:
        log_alpha = search(outer, lo, hi, conf.roughness_grid, conf.roughness_xtol)
    else:
        log_alpha = refine(math.log(start[0]), 0.4)
    for it in range(conf.irls_iterations):
        alpha = math.exp(log_alpha)
        mu, _ = best_ior(problem, alpha, robust, conf)
        kd, ks, _, _ = problem.solve(alpha, mu, robust)
        pred = problem.predict(kd, ks, alpha, mu)
        problem.reweight(pred)
        resid = problem.samples.radiance - pred
        robust = robust_weights(resid, problem.w0, conf.robust_k)
        # Reweighting at a fixed roughness reuses its cached lobe terms; only the last pass re-searches it.
        if it == conf.irls_iterations - 1:
            log_alpha = refine(log_alpha, 0.05)
    alpha = math.exp(log_alpha)
    mu, _ = best_ior(problem, alpha, robust, conf)
    kd, ks, rss, _ = problem.solve(alpha, mu, robust)
    return BrdfFit("lambert+beckmann", kd, ks, alpha, mu, rss, robust, len(history), history, problem.w0)
