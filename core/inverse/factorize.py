"""Both unknown -> factorization of the reflected light field into BRDF and lighting.

The estimate stage uses `profile_factorize`: the roughness profiled by GCV, the lighting
shape solved at the best roughness, the gauge fixed, and one known-lighting BRDF fit at
that roughness under the recovered map (its docstring gives the details).

`factorize` is the alternating least squares the stage does not use (RH2001 sec. 6 factor
the light field the same way, up to a global scale):
0. start: the diffuse fit's order-2 lighting (lighting_fit.fit_diffuse_lighting: the
   seed's DC bootstrapping, carried to the 9 terms a Lambertian object determines),
   rendered into the angular basis and clamped to be non-negative;
1. BRDF given lighting: brdf_fit.fit_brdf (variable projection) under that map;
2. lighting given BRDF: lighting_fit.fit_lighting (angular basis, GCV, NNLS);
3. the gauge, fixed explicitly after every round: per channel, the lighting's mean
   radiance is 1 and kd, ks carry the scale (CAPTURE.md scale_known false);
until the weighted residual changes by less than `rtol` between rounds.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar
from threadpoolctl import threadpool_limits

from ..reflect.latlong import upsample_latlong
from .basis import latlong_directions, latlong_solid_angles, sh_eval
from .brdf_fit import BrdfFit, BrdfFitConf, BrdfProblem, best_ior, fit_brdf, robust_weights
from .forward import Environment, ForwardConf
from .lighting_fit import AngularLightingFit, LightingFitConf, fit_diffuse_lighting, fit_lighting, gauge_sh_se
from .samples import SampleSet


@dataclass(frozen=True)
class FactorizeConf:
    """Options of the alternating factorization."""

    max_rounds: int = 8
    """Upper bound on BRDF/lighting alternations."""
    rtol: float = 2e-3
    """Stop when the residual changes by less than this fraction between rounds."""
    env_height: int = 32
    """Rows of the map the BRDF step renders the current lighting at (nearest upsampling of the basis)."""
    lighting: LightingFitConf = field(default_factory=LightingFitConf)
    """The lighting step's options."""
    profile_pole_merge: bool = True
    """The roughness profile's lighting basis merges lat-long pixels along the rows near
    the poles (`pole_merge`), so that each spans about as many radians east-west as
    north-south: 392 unknowns per channel instead of 512 at 16 rows, the same angular
    resolution. Fewer unknowns fit the same: the Gram blocks, eigendecompositions and
    Cholesky factors all shrink, the GCV is lower at every roughness and the roughness errors
    stay within their spread over seeds (bench/README.md, "estimate", measures it). The
    errors that remain are the lobe width's trade with the basis, which the stage's roughness SE
    carries (estimate.unknown_roughness_rel_se and `profile_se`)."""
    profile_xtol: float = 0.005
    """Tolerance of the profile's minimum in log roughness (0.5 %). The jackknife's spread is
    a spread of minima, so they must be resolved well below it: Brent's steps from the same
    grid bracket can land every leave-one-out minimum on one point, a jackknife of 0
    (bench/README.md "Unknown lighting: the lobe's uncertainty")."""
    jackknife_groups: int = 8
    """The roughness's standard error with the lighting marginalized: the photos are dealt
    round-robin into at most this many groups, and the whole profile (the lighting re-solved
    at every roughness) is run again without each group in turn; the delete-a-group
    jackknife of log roughness (0: none). It sees what the profile's curvature cannot: how
    far the lobe width moves with the views that trade it against the lighting basis's
    blockiness. bench/README.md "Unknown lighting: the lobe's uncertainty"."""


@dataclass
class Factorization:
    brdf: BrdfFit
    lighting: AngularLightingFit
    env: Environment
    problem: BrdfProblem
    rounds: int
    history: list
    """Per round: rss of the BRDF step, roughness, ior."""
    converged: bool
    profile_se: dict | None = None
    """Roughness's relative standard errors with the lighting marginalized: the profile's
    curvature (`profile_curvature`), the photo-group jackknife (FactorizeConf.jackknife_groups)
    and rel_se, the larger."""


def mean_radiance(radiance: np.ndarray) -> np.ndarray:
    """(3,) solid-angle-weighted mean of an (h, 2h, 3) lat-long map."""
    om = latlong_solid_angles(radiance.shape[0], radiance.shape[1])
    return (radiance * om[..., None]).sum((0, 1)) / (4 * math.pi)


def _no_lights(fconf: ForwardConf) -> ForwardConf:
    """The forward model of an estimated (piecewise-constant) lighting: all of it in the
    prefiltered lobe lookups, none as point lights, exactly as the lighting fit's design
    (lighting_fit._specular_design) sees it."""
    return dataclasses.replace(fconf, max_lights=0)


def estimated_environment(radiance: np.ndarray, env_height: int, fconf: ForwardConf,
                          samples: SampleSet) -> Environment:
    """The BRDF step's Environment of an estimated basis map: upsampled to env_height rows, no
    point lights (`_no_lights`), occluded by the samples' visibility when they carry it."""
    env = Environment.from_latlong(upsample_latlong(radiance, env_height), _no_lights(fconf))
    return env.with_visibility(samples.vis) if samples.vis is not None else env


def _to_gauge(light: AngularLightingFit, radiance: np.ndarray, sh_order: int) -> None:
    """Put `light` in the gauge of `radiance` (its map over its mean radiance, which the last BRDF
    step used): the SEs by the delta method from the unscaled fit's coefficients and covariance
    (lighting_fit.gauge_sh_se), the level's relative SE kept as l00_rel_se, the map and its SH."""
    light.l00_rel_se = light.sh_se[0] / np.maximum(np.abs(light.sh[0]), 1e-300)
    light.sh_se = gauge_sh_se(light.sh, light.sh_cov, light.sh_se)
    h = radiance.shape[0]
    light.radiance = radiance
    light.sh = (sh_eval(latlong_directions(h, 2 * h).reshape(-1, 3), sh_order)
                * latlong_solid_angles(h, 2 * h).reshape(-1, 1)).T @ radiance.reshape(-1, 3)


def factorize(samples: SampleSet, model: str, fconf: ForwardConf = ForwardConf(),
              bconf: BrdfFitConf = BrdfFitConf(), conf: FactorizeConf = FactorizeConf()) -> Factorization:
    """Alternate BRDF and lighting fits on homogeneous `samples` (see module docstring)."""
    h = conf.lighting.height
    # The starting lighting: the diffuse fit's order-2 SH (what a Lambertian fit determines).
    diffuse = fit_diffuse_lighting(samples, bconf, order=2)
    pdirs = latlong_directions(h, 2 * h)
    radiance = np.maximum(sh_eval(pdirs, 2) @ diffuse.sh, 0.0)
    radiance /= mean_radiance(radiance)
    texel = np.zeros(len(samples), np.int64)
    history: list = []
    start = None
    prev = math.inf
    converged = False
    fit = light = env = problem = None
    for rnd in range(conf.max_rounds):
        env = estimated_environment(radiance, conf.env_height, fconf, samples)
        problem = BrdfProblem(env, samples, texel, 1, fconf)
        fit = fit_brdf(problem, model, bconf, start=start)
        history.append({"round": rnd, "rss": fit.rss, "roughness": fit.roughness, "ior": fit.ior,
                        "kd": fit.kd[0].tolist(), "ks": fit.ks.tolist()})
        if abs(prev - fit.rss) <= conf.rtol * fit.rss:
            converged = True
            break
        prev = fit.rss
        kd = np.broadcast_to(fit.kd[0], (len(samples), 3))
        light = fit_lighting(samples, kd, fit.ks, None if model == "lambert" else fit.roughness,
                             None if model == "lambert" else fit.ior, fit.robust, conf.lighting, fconf,
                             conf.env_height)
        mean = mean_radiance(light.radiance)
        radiance = light.radiance / np.maximum(mean, 1e-300)
        if model != "lambert":
            start = (fit.roughness, fit.ior)
    if light is None:
        raise RuntimeError("factorization ran no lighting step")
    if not converged:
        # The last lighting step came after the last BRDF step: refit the BRDF under it.
        env = estimated_environment(radiance, conf.env_height, fconf, samples)
        problem = BrdfProblem(env, samples, texel, 1, fconf)
        fit = fit_brdf(problem, model, bconf, start=start)
    # Gauge: the lighting used by the last BRDF step has mean radiance 1 per channel.
    _to_gauge(light, radiance, conf.lighting.sh_order)
    return Factorization(fit, light, env, problem, len(history), history, converged)


@dataclass
class ProfilePoint:
    roughness: float
    ratio: np.ndarray
    """(3,) ks / kd per channel."""
    gcv: float
    lam: np.ndarray
    rss: float = float("nan")
    """Weighted residual sum of squares of the ridge fits at their GCV lambdas, summed over channels."""
    dof: float = float("nan")
    """Their effective degrees of freedom, summed over channels."""


def _gcv_ridge(g: np.ndarray, r: np.ndarray, btb: float, n: int, lambdas: int) -> tuple[float, float]:
    """min over lambda of the GCV score of ridge regression with Gram g, moment r, b^T W b; (score, lambda)."""
    return _gcv_ridge_full(g, r, btb, n, lambdas)[:2]


def _gcv_ridge_full(g: np.ndarray, r: np.ndarray, btb: float, n: int,
                    lambdas: int) -> tuple[float, float, float, float]:
    """`_gcv_ridge`, and at its lambda the weighted residual sum of squares and the
    effective degrees of freedom (trace of the hat matrix): (score, lambda, rss, dof)."""
    ev, vec = np.linalg.eigh(g)
    ev = np.maximum(ev, 0.0)
    z2 = (vec.T @ r) ** 2
    top = max(ev[-1], 1e-300)

    def at(log_lams: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lams = top * np.power(10.0, log_lams)[:, None]
        rss = btb - 2 * np.sum(z2 / (ev + lams), axis=1) + np.sum(ev * z2 / (ev + lams) ** 2, axis=1)
        dof = np.sum(ev / (ev + lams), axis=1)
        return np.maximum(rss, 0.0) / (n - dof) ** 2, np.maximum(rss, 0.0), dof

    grid = np.linspace(-9.0, 0.0, lambdas)
    score, _, _ = at(grid)
    i = int(np.argmin(score))
    # The grid's best lambda, then the minimum between its neighbours (golden section on
    # log lambda, every step O(P) on the spectrum): the score is then a smooth function of
    # the Gram matrix, where the grid's step (2.4x) made it jump as the roughness moved.
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    x = minimize_scalar(lambda v: float(at(np.array([v]))[0][0]), bounds=(a, b), method="bounded",
                        options={"xatol": 1e-4}).x
    sc, rs, df = at(np.array([x, grid[i]]))
    j = 0 if sc[0] <= sc[1] else 1
    return float(sc[j]), float(top * 10.0 ** (x if j == 0 else grid[i])), float(rs[j]), float(df[j])


def tikhonov_ratio(a: np.ndarray, s: np.ndarray, c: np.ndarray, r_a: np.ndarray, r_c: np.ndarray, btb: float,
                   lam: float, u0: float | None, bounds: tuple[float, float] = (-6.0, 1.0),
                   tol: float = 1e-6, max_iter: int = 40) -> float:
    """u = log rho in `bounds` minimizing the ridge objective f(rho) = b^T W b - r^T M^-1 r with
    M = a + rho s + rho^2 c + lam I and r = r_a + rho r_c (the profile's design [D, rho S]
    collapsed to D + rho S: a = D^T W D, s = D^T W S + S^T W D, c = S^T W S).

    Newton steps in u with exact derivatives, one Cholesky factor each: with x = M^-1 r and
    q = r_c - M' x, M' = s + 2 rho c, f' = x^T M' x - 2 r_c^T x and f'' = 2 x^T c x - 2 q^T M^-1 q
    (in rho). Started at u0, or (None) at the best of a coarse grid; a step where f is not
    convex goes half a unit downhill instead; converged when a step is below `tol`."""
    from scipy.linalg import cho_factor, cho_solve

    eye = lam * np.eye(len(a))

    def state(u: float):
        rho = math.exp(u)
        m = a + rho * s + rho * rho * c + eye
        r = r_a + rho * r_c
        factor = cho_factor(m, lower=True, check_finite=False)
        x = cho_solve(factor, r, check_finite=False)
        return rho, factor, x, btb - float(r @ x)

    lo, hi = bounds
    if u0 is None:
        grid = np.linspace(lo, hi, 8)
        u0 = float(grid[int(np.argmin([state(float(u))[3] for u in grid]))])
    u = float(np.clip(u0, lo, hi))
    for _ in range(max_iter):
        rho, factor, x, _ = state(u)
        mp_x = s @ x + 2 * rho * (c @ x)
        q = r_c - mp_x
        d1 = float(x @ mp_x - 2 * r_c @ x)
        d2 = float(2 * x @ (c @ x) - 2 * q @ cho_solve(factor, q, check_finite=False))
        g_u, h_u = rho * d1, rho * rho * d2 + rho * d1  # d/du and d2/du2 of f(e^u)
        step = -g_u / h_u if h_u > 0 else -0.5 * math.copysign(1.0, g_u)
        step = float(np.clip(step, -1.0, 1.0))
        new = float(np.clip(u + step, lo, hi))
        if abs(new - u) < tol:
            return new
        u = new
    return u


def fit_at_roughness(problem: BrdfProblem, roughness: float, bconf: BrdfFitConf) -> BrdfFit:
    """kd, ks and ior at a fixed roughness (variable projection in ior, Cauchy IRLS)."""
    robust = np.ones(len(problem.samples))
    for it in range(bconf.irls_iterations + 1):
        mu, _ = best_ior(problem, roughness, robust, bconf)
        kd, ks, rss, _ = problem.solve(roughness, mu, robust)
        if it < bconf.irls_iterations:
            resid = problem.samples.radiance - problem.predict(kd, ks, roughness, mu)
            robust = robust_weights(resid, problem.w0, bconf.robust_k)
    return BrdfFit("lambert+beckmann", kd, ks, roughness, mu, rss, robust, bconf.irls_iterations + 1, [])


def _profile_minimum(cached, grid: np.ndarray, xtol: float):
    """The profile's minimum over log roughness: the grid, then Brent from its bracket, to
    `xtol` in log roughness."""
    vals = [cached(float(x)) for x in grid]
    i = int(np.argmin(vals))
    if 0 < i < len(grid) - 1:
        # Brent's method from the grid's own bracket (its three values are cached): the
        # first steps are parabolic through points already known, where the bounded
        # search on the bracket's interval started over with golden-section points, each
        # one design and three Gram blocks (bench/README.md, "estimate", measures it).
        res = minimize_scalar(cached, bracket=(float(grid[i - 1]), float(grid[i]), float(grid[i + 1])),
                              method="brent", options={"xtol": xtol / max(abs(float(grid[i])), 1.0)})
    else:
        res = minimize_scalar(cached, bounds=(grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]),
                              method="bounded", options={"xatol": xtol})
    return res


def pole_merge(height: int):
    """Sparse (2 h^2, P) 0/1 map from a lat-long basis of `height` rows (2 h columns) to
    one whose pixels near the poles are merged along their row: k neighbours into one,
    k the largest power of two (dividing 2 h) not above 1 / sin(theta) at the row's
    centre, so that every merged pixel spans about as many radians east-west as its row
    does north-south. At 16 rows: 8, 4 and 2 merged in the first three rows from each
    pole, 392 pixels in all instead of 512."""
    from scipy.sparse import csr_matrix

    width = 2 * height
    rows, cols = [], []
    first = 0
    for r in range(height):
        sin_theta = math.sin(math.pi * (r + 0.5) / height)
        k = 1
        while 2 * k * sin_theta <= 1.0 and width % (2 * k) == 0:
            k *= 2
        c = np.arange(width)
        rows.append(r * width + c)
        cols.append(first + c // k)
        first += width // k
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    return csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(height * width, first))


def roughness_profile(samples: SampleSet, fconf: ForwardConf, bconf: BrdfFitConf, conf: FactorizeConf, ior: float,
                      curvature: bool = True) -> tuple[ProfilePoint, list, bool, dict | None]:
    """The roughness profile (see profile_factorize): its best point, every point evaluated,
    whether Brent converged, and the curvature's standard error (`profile_curvature`)."""
    from .lighting_fit import _specular_design, diffuse_basis_design

    h = conf.lighting.height
    pom = latlong_solid_angles(h, 2 * h).ravel()
    n = len(samples)
    w = samples.fit_weights()
    dd = diffuse_basis_design(samples, h, conf.lighting.diffuse_quadrature)
    merge = pole_merge(h) if conf.profile_pole_merge else None
    if merge is not None:
        dd = np.asarray(dd @ merge)
        pom = np.asarray(merge.T @ pom).ravel()
    scale = np.sqrt(pom)
    dd_s = dd / scale
    dd32, w32 = dd_s.astype(np.float32), w.astype(np.float32)
    g_dd = [dd_s.T @ (dd_s * w[:, c:c + 1]) for c in range(3)]
    r_d = [dd_s.T @ (w[:, c] * samples.radiance[:, c]) for c in range(3)]
    btb = [float(np.sum(w[:, c] * samples.radiance[:, c] ** 2)) for c in range(3)]
    profile: list[ProfilePoint] = []
    # Every alpha's ratios are solved at each channel's diffuse-only GCV ridge (the same for all
    # alphas, so the profile is a function of alpha alone), each from the last alpha's ratio.
    lam_d = [_gcv_ridge(g_dd[c], r_d[c], btb[c], n, conf.lighting.lambdas)[1] for c in range(3)]
    u_prev = [None, None, None]

    def at_alpha(log_alpha: float) -> float:
        alpha = math.exp(log_alpha)
        ss = _specular_design(samples, alpha, ior, fconf, h, conf.env_height)
        if merge is not None:
            ss = ss @ merge
        ss = ss.toarray() / scale
        # The Gram blocks in float32 (BLAS twice as fast; 1e-7 relative, far below the ridge;
        # bench/README.md, "estimate", measures the profile with them).
        ss32 = ss.astype(np.float32)

        def channel(c: int) -> tuple[float, float, float, float, float]:
            sw = ss32 * w32[:, c:c + 1]
            g_ds = (dd32.T @ sw).astype(np.float64)
            g_ss = (ss32.T @ sw).astype(np.float64)
            r_s = ss.T @ (w[:, c] * samples.radiance[:, c])
            # rho at the diffuse-only ridge, solved to 1e-6: GCV at rho moves to first order in
            # rho's error, so a looser solve jitters the profile's roughness (bench/README.md,
            # "estimate").
            u_prev[c] = tikhonov_ratio(g_dd[c], g_ds + g_ds.T, g_ss, r_d[c], r_s, btb[c], lam_d[c], u_prev[c])
            rho = math.exp(u_prev[c])
            g = g_dd[c] + rho * (g_ds + g_ds.T) + rho * rho * g_ss
            return (rho,) + _gcv_ridge_full(g, r_d[c] + rho * r_s, btb[c], n, conf.lighting.lambdas)

        # The channels are independent, and BLAS and LAPACK release the GIL: two at a time.
        with ThreadPoolExecutor(max(1, fconf.threads)) as pool:
            per = list(pool.map(channel, range(3)))
        ratios = np.array([p[0] for p in per])
        lams = np.array([p[2] for p in per])
        rss_total = sum(p[3] for p in per)
        dof_total = sum(p[4] for p in per)
        total = sum(p[1] * btb[c] for c, p in enumerate(per))  # GCV is per channel scale; weight by energy
        profile.append(ProfilePoint(alpha, ratios, total, lams, rss_total, dof_total))
        return total

    lo, hi = math.log(bconf.roughness_min), math.log(bconf.roughness_max)
    grid = np.linspace(lo, hi, bconf.roughness_grid)
    seen: dict[float, float] = {}

    def cached(log_alpha: float) -> float:
        if log_alpha not in seen:
            seen[log_alpha] = at_alpha(log_alpha)
        return seen[log_alpha]

    # The profile's parallelism is its channel threads: OpenBLAS's own threads on these
    # 392-wide matrices oversubscribe the cores (bench/README.md, "estimate", measures it).
    with threadpool_limits(limits=1, user_api="blas"):
        res = _profile_minimum(cached, grid, conf.profile_xtol)
        best = min(profile, key=lambda p: p.gcv)
        curv = profile_curvature(cached, best, 3 * n) if curvature else None
    return best, profile, bool(res.success), curv


def profile_factorize(samples: SampleSet, fconf: ForwardConf = ForwardConf(), bconf: BrdfFitConf = BrdfFitConf(),
                      conf: FactorizeConf = FactorizeConf(), ior: float = 1.5) -> tuple[Factorization, list]:
    """lambert+beckmann under unknown lighting by profiling the roughness.

    For a given roughness alpha and ratio rho_c = ks_c / kd_c the radiance is linear in
    u_c = kd_c L_c: B_c = (D / pi + rho_c S_alpha) u_c, D the clamped-cosine design and
    S_alpha the lobe design of the angular basis (lighting_fit). Its ridge solution's GCV
    score (Golub, Heath & Wahba 1979), minimized over the ridge and rho_c, is the profile
    objective of alpha; the three Gram blocks D^T W D, D^T W S, S^T W S make every rho
    cheap. The best alpha (log grid, then Brent) fixes the lighting shape; the
    gauge (mean lighting radiance 1 per channel) gives kd, and a final known-lighting
    BRDF fit under that map refines kd, ks and ior at the profile's alpha. Returns the factorization
    and the profile (roughness, GCV) for the record.
    """
    best, profile, converged, curv = roughness_profile(samples, fconf, bconf, conf, ior)
    jk = photo_group_jackknife(samples, fconf, bconf, conf, ior)
    spread = {"curvature": curv, "jackknife": jk, "rel_se": max(curv["rel_se"], jk["rel_se"] or 0.0)}
    n = len(samples)
    # The lighting shape at the best roughness, with non-negativity, in the lighting fit's terms.
    kd_unit = np.ones((n, 3))
    light = fit_lighting(samples, kd_unit, best.ratio, best.roughness, ior, np.ones(n), conf.lighting, fconf,
                         conf.env_height)
    mean = mean_radiance(light.radiance)
    radiance = light.radiance / np.maximum(mean, 1e-300)
    env = estimated_environment(radiance, conf.env_height, fconf, samples)
    problem = BrdfProblem(env, samples, np.zeros(n, np.int64), 1, fconf)
    # The roughness stays the profile's: refitting it under the pixelized lighting would
    # trade lobe width against the basis's blockiness (bench/README.md, "estimate").
    fit = fit_at_roughness(problem, best.roughness, bconf)
    _to_gauge(light, radiance, conf.lighting.sh_order)
    history = [{"roughness": p.roughness, "gcv": p.gcv, "ks_over_kd": p.ratio.tolist(), "rss": p.rss, "dof": p.dof}
               for p in profile]
    return Factorization(fit, light, env, problem, len(profile), history, converged, spread), history


def photo_group_jackknife(samples: SampleSet, fconf: ForwardConf, bconf: BrdfFitConf, conf: FactorizeConf,
                          ior: float) -> dict:
    """The delete-a-group jackknife of the profile's log roughness over photo groups
    (FactorizeConf.jackknife_groups): {"rel_se", "groups", "roughness" per group left out};
    rel_se None with fewer than 2 groups."""
    photos = np.unique(samples.photo)
    g = min(conf.jackknife_groups, len(photos))
    if g < 2:
        return {"rel_se": None, "groups": g, "roughness": []}
    group = np.searchsorted(photos, samples.photo) % g
    u = np.array([math.log(roughness_profile(samples.subset(np.nonzero(group != k)[0]), fconf, bconf, conf, ior,
                                             curvature=False)[0].roughness) for k in range(g)])
    se = math.sqrt((g - 1) / g * float(np.sum((u - u.mean()) ** 2)))
    return {"rel_se": se, "groups": g, "roughness": np.exp(u).tolist()}


def profile_curvature(cached, best: ProfilePoint, n_obs: int, step: float = 0.1) -> dict:
    """Roughness's relative standard error from the profile, in which the lighting is
    re-solved at every roughness: the lighting's coefficients are nuisance parameters, so
    the profile's curvature over log roughness is the information on the lobe width with
    the lighting marginalized (its trade with the lobe included), where the Gauss-Newton
    covariance at the fitted lighting holds the lighting fixed. The profile's GCV, scaled
    to chi^2 at its minimum (the fit weights are 1 / variance; times the reduced chi^2 where
    that exceeds 1), is evaluated at log roughness +-step: the parabola's second difference."""
    u0 = math.log(best.roughness)
    lo, hi = cached(u0 - step), cached(u0 + step)
    red = best.rss / max(n_obs - best.dof, 1.0)
    curvature = best.rss * (lo + hi - 2 * best.gcv) / (best.gcv * step ** 2)
    rel_se = math.sqrt(2 * max(red, 1.0) / curvature) if curvature > 0 else float("inf")
    return {"rel_se": rel_se, "reduced_chi2": red, "curvature": curvature, "step": step}
