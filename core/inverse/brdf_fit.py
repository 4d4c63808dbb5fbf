"""Known lighting -> BRDF: kd (per texel), ks, roughness, ior from radiance samples.

Variable projection (Golub & Pereyra 1973): for a given roughness alpha and ior mu the
model B_c = kd_c(texel) E_c / pi + ks_c S_c(alpha, mu) is linear in kd and ks, solved
per channel in closed form with non-negativity (texel albedos eliminated by their
normal equations, then ks; a negative coefficient is clamped to 0 and the other
re-solved). The weighted residual of that solution is minimized over mu (inner,
bounded Brent, cheap: mu only changes the Fresnel factor of precomputed lobe nodes)
and alpha (outer: a log-spaced grid on a cheap forward model (fewer lobe nodes, a
subsample), then bounded Brent on log alpha with the full model around its minimum).
Weights are 1/variance times the gathered sample weight, times robust Huber weights from
an IRLS loop (Holland & Welsch 1977) so that clipped or misregistered samples do not
pull the fit.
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
    error, which bench/README.md, "estimate", measures)."""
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
    (covers the coarse quadrature's bias, bench/README.md, "estimate"); re-centred once at an edge."""
    resolution_chi2: float = 0.01
    """A roughness search stops once the best roughness's evaluated neighbours on both sides
    are within this many reduced-chi^2 units of it: the data then cannot place the minimum
    better (a 1-sigma step changes the weighted RSS by one unit, so the best point is within
    about sqrt(0.01) = 0.1 standard error of the minimum). A well-determined roughness reaches
    `roughness_xtol` first; on the matte worst case of bench estimate it saved 10 of 67 lobe
    evaluations on noise-free samples and none on noisy ones (`lobe_min_t` ends that search)."""
    lobe_min_t: float = 2.0
    """A lobe whose ks is under this many standard errors in every channel at the coarse
    minimum (lobe_t_statistic) is not refined: its roughness is undetermined (stage estimate
    flags it, as its ks misses the identifiability bound by far), and refining only chases the
    noise (a matte sphere fitted with a lobe, bench estimate's worst case: 44 full-model lobe
    evaluations, most crawling to the roughness bound, against 3 once this holds)."""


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
    lobe_determined: bool = True
    """False when the lobe's ks was under BrdfFitConf.lobe_min_t standard errors at the coarse
    minimum, so the roughness was not refined (it is undetermined)."""


def _lobe_information(ep_c: np.ndarray, s_c: np.ndarray, w_c: np.ndarray, texel: np.ndarray,
                      a_t: np.ndarray) -> tuple[np.ndarray, float, float]:
    """One channel's ks information with the texel albedos eliminated: (c_t (T,), the texels'
    cross terms sum w (E/pi) S; d = sum w S^2; den = d - sum_t c_t^2 / a_t, the Schur complement),
    from a_t (T,) = sum w (E/pi)^2 per texel."""
    c_t = np.bincount(texel, w_c * ep_c * s_c, len(a_t))
    d = float(np.sum(w_c * s_c ** 2))
    den = d - np.sum(np.where(a_t > 0, c_t ** 2 / np.where(a_t > 0, a_t, 1.0), 0.0))
    return c_t, d, den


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
            c_t, d, den = _lobe_information(ep[:, c], s[:, c], wc, texel, a_t)
            e_ = np.sum(wc * s[:, c] * b[:, c])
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


def lobe_t_statistic(problem: "BrdfProblem", alpha: float, ior: float, robust: np.ndarray) -> np.ndarray:
    """(3,) ks_c over its standard error at (alpha, ior): the Schur complement of the per-texel
    albedos in the normal equations, the noise scale from the reduced chi^2 (0 where ks is 0)."""
    w = problem.w0 * robust[:, None]
    kd, ks, rss, s = problem.solve(alpha, ior, robust)
    ep = problem.e / math.pi
    used = 0
    info = np.zeros(3)
    for c in range(3):
        a_t = np.bincount(problem.texel, w[:, c] * ep[:, c] ** 2, problem.n_texels)
        info[c] = _lobe_information(ep[:, c], s[:, c], w[:, c], problem.texel, a_t)[2]
        used += int(np.sum(a_t > 0))
    red = rss / max(3 * len(problem.samples) - used - 5, 1)
    good = (info > 0) & (red > 0)
    return np.where(good, ks / np.sqrt(np.where(good, red / np.where(good, info, 1.0), 1.0)), 0.0)


class _Located(Exception):
    """Raised by a search's objective once the data cannot place the minimum better."""

    def __init__(self, x: float):
        super().__init__(x)
        self.x = x


def resolved_minimum(points: list[tuple[float, float]], ftol: float) -> float | None:
    """x of the best of the evaluated (x, f) points when its nearest evaluated neighbours on
    both sides are within ftol of it (the minimum is located to the data's resolution), else None."""
    pts = sorted(points)
    i = min(range(len(pts)), key=lambda j: pts[j][1])
    if 0 < i < len(pts) - 1 and pts[i - 1][1] - pts[i][1] < ftol and pts[i + 1][1] - pts[i][1] < ftol:
        return pts[i][0]
    return None


def bounded_search(fun, a: float, b: float, xatol: float, n_values: int, resolution_chi2: float,
                   known: list[tuple[float, float]] = ()) -> tuple[float, float]:
    """Bounded Brent minimum (x, fun(x)) of fun on [a, b] to xatol, stopped early once
    resolved_minimum holds at resolution_chi2 reduced-chi^2 units (fun: a weighted RSS over
    n_values values) over the evaluated points and the `known` (x, fun(x)) ones."""
    points = [(float(x), float(v)) for x, v in known]

    def check() -> None:
        if points:
            x_best = resolved_minimum(points, resolution_chi2 * min(p[1] for p in points) / max(n_values, 1))
            if x_best is not None:
                raise _Located(x_best)

    def watched(x: float) -> float:
        v = float(fun(x))
        points.append((float(x), v))
        check()
        return v

    try:
        check()
        res = minimize_scalar(watched, bounds=(a, b), method="bounded", options={"xatol": xatol})
    except _Located as done:
        return done.x, dict(points)[done.x]
    return float(res.x), float(res.fun)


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
             start: tuple[float, float] | None = None, start_halfwidth: float = 0.4) -> BrdfFit:
    """Fit `model` ("lambert" or "lambert+beckmann") by variable projection with IRLS.

    `start` (roughness, ior) restricts the first search to within `start_halfwidth` (in log
    roughness) of that point (used by the factorization's later rounds; 0: no first search,
    only the last reweighting pass's +-0.05, as after the photos' alignment, whose sub-pixel
    shifts move the roughness little, bench/README.md, "estimate"); a started fit keeps the problem's current
    weights (w0).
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

    def search(fun, a_lo: float, a_hi: float, grid: int, xatol: float, n_values: int) -> float:
        xs = np.linspace(a_lo, a_hi, grid)
        vals = [fun(x) for x in xs]
        i = int(np.argmin(vals))
        lo_i, hi_i = xs[max(i - 1, 0)], xs[min(i + 1, grid - 1)]
        if hi_i - lo_i < 1e-9:
            return float(xs[i])
        x, v = bounded_search(fun, lo_i, hi_i, xatol, n_values, conf.resolution_chi2, list(zip(xs, vals)))
        return x if v <= vals[i] else float(xs[i])

    def lobe_determined(log_alpha: float) -> bool:
        alpha = math.exp(log_alpha)
        mu, _ = best_ior(problem, alpha, robust, conf)
        return bool(np.any(lobe_t_statistic(problem, alpha, mu, robust) > conf.lobe_min_t))

    def refine(centre: float, half: float) -> float:
        # Bounded Brent on the full model; once re-centred if the minimum sits at an inner edge.
        for _ in range(2):
            a, b = max(lo, centre - half), min(hi, centre + half)
            x, _ = bounded_search(outer, a, b, conf.roughness_xtol, 3 * n, conf.resolution_chi2)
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
        log_alpha = search(make_outer(coarse, lambda: ones), lo, hi, conf.roughness_grid, 0.02, 3 * len(idx))
        determined = lobe_determined(log_alpha)
        if determined:
            log_alpha = refine(log_alpha, conf.refine_halfwidth)
    elif start is None:
        log_alpha = search(outer, lo, hi, conf.roughness_grid, conf.roughness_xtol, 3 * n)
        determined = True
    else:
        log_alpha = math.log(start[0])
        determined = lobe_determined(log_alpha)
        if determined and start_halfwidth > 0:
            log_alpha = refine(log_alpha, start_halfwidth)
    for it in range(conf.irls_iterations):
        alpha = math.exp(log_alpha)
        mu, _ = best_ior(problem, alpha, robust, conf)
        kd, ks, _, _ = problem.solve(alpha, mu, robust)
        pred = problem.predict(kd, ks, alpha, mu)
        problem.reweight(pred)
        resid = problem.samples.radiance - pred
        robust = robust_weights(resid, problem.w0, conf.robust_k)
        # Reweighting at a fixed roughness reuses its cached lobe terms; only the last pass re-searches it.
        if it == conf.irls_iterations - 1 and determined:
            log_alpha = refine(log_alpha, 0.05)
    alpha = math.exp(log_alpha)
    mu, _ = best_ior(problem, alpha, robust, conf)
    kd, ks, rss, _ = problem.solve(alpha, mu, robust)
    return BrdfFit("lambert+beckmann", kd, ks, alpha, mu, rss, robust, len(history), history, problem.w0,
                   determined)
