"""Standard errors and identifiability of a BRDF fit (Gauss-Newton covariance).

Parameters: kd per texel and channel, and the shared ks (3), roughness, ior. The
information matrix J^T W J (W = robust weight / noise variance, gathered sample weights
left out: only the samples actually used carry information) has a diagonal kd block,
so the shared block's covariance is the inverse of its Schur complement, and each
texel albedo's variance is its own term plus the propagated shared covariance.
Everything is scaled by the reduced chi^2 (residual chi^2 / degrees of freedom), so
model error widens the error bars instead of hiding (Press et al., Numerical Recipes
3rd ed., sec. 15.4-15.5).

Per-sample chi^2 scaling still assumes independent errors; registration error and
model mismatch are correlated within a photo. The leave-one-photo-out jackknife
catches those: for each photo p, one Gauss-Newton step from the fit with p's samples
removed, theta_-p = theta - (H - H_p)^-1 g_p (H, H_p the information of all samples and
of p's; g_p = J_p^T W_p r_p, and sum_p g_p = 0 at the optimum), exact for the linear
parameters; cov = (P-1)/P sum_p (d_p - mean d)(d_p - mean d)^T (Efron & Stein 1981;
the one-step form is Efron's "infinitesimal jackknife" with the photo's own curvature
kept). The same is done leaving out one surface region at a time (normals grouped by the
nearest of 16 directions), which catches errors shared by every photo of a region
(visibility, geometry, model mismatch). Homogeneous fits jackknife kd with the shared parameters; textured fits
jackknife the shared parameters with the albedos profiled out. The reported standard
error is the larger of the two (`combined_se`).

Against fresh noise the Gauss-Newton SE alone is narrower than the estimates' spread,
because the demosaic correlates neighbouring pixels' noise and a per-sample chi^2 cannot see
it; a per-sample sandwich covariance does no better. The larger of it and the jackknife
matches the spread, so the jackknife is what makes the error bars honest, not a refinement
(bench/README.md, "calibration", measures both). tests/test_uncertainty_calibration.py
checks the Gauss-Newton algebra itself on independent noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .brdf_fit import BrdfFit, BrdfProblem
from .forward import specular_terms


@dataclass
class FitUncertainty:
    kd_se: np.ndarray
    """(T, 3) standard error of each texel albedo."""
    shared_names: list
    """Names of the shared parameters, in covariance order."""
    shared_cov: np.ndarray
    """(p, p) covariance of the shared parameters."""
    condition: float
    """Condition number of the correlation-normalized information matrix."""
    reduced_chi2: float
    dof: int
    jackknife_cov: np.ndarray | None = None
    """(p, p) jackknife covariance of the shared parameters: per parameter the larger of
    leave-one-photo-out and leave-one-surface-region-out (None with one photo and region)."""
    kd_jackknife_se: np.ndarray | None = None
    """(3,) jackknife standard error of the (homogeneous) albedo, None for textures."""
    photos: int = 1
    """Photos the jackknife left out in turn."""
    cv_rss: float = float("nan")
    """Held-out-photo weighted RSS (`held_out_rss`, scored with `cv_weights`)."""

    def shared_se(self) -> np.ndarray:
        """(p,) the larger of the Gauss-Newton and jackknife standard errors."""
        gn = np.diag(self.shared_cov)
        jk = gn if self.jackknife_cov is None else np.diag(self.jackknife_cov)
        return np.sqrt(np.maximum(np.maximum(gn, jk), 0.0))

    def shared_corr(self) -> np.ndarray:
        """(p, p) correlation of the shared parameters, from the covariance with the larger trace."""
        cov = self.shared_cov
        if self.jackknife_cov is not None and np.trace(self.jackknife_cov) > np.trace(cov):
            cov = self.jackknife_cov
        sd = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        return cov / np.outer(sd, sd)

    def kd_combined_se(self) -> np.ndarray:
        """(T, 3) albedo standard errors, the jackknife's where larger (homogeneous fits)."""
        if self.kd_jackknife_se is None:
            return self.kd_se
        return np.maximum(self.kd_se, self.kd_jackknife_se[None, :])


def combine_larger(covs: list) -> np.ndarray:
    """(q, q): each parameter's largest variance among `covs`, with the correlations of the
    covariance that is larger overall (sum of variances relative to the element-wise maximum)."""
    var = np.max([np.diag(c) for c in covs], axis=0)
    sd_max = np.sqrt(np.maximum(var, 1e-300))
    best = max(covs, key=lambda c: float(np.sum(np.diag(c) / np.maximum(var, 1e-300))))
    sd = np.sqrt(np.maximum(np.diag(best), 1e-300))
    return best / np.outer(sd, sd) * np.outer(sd_max, sd_max)


def normal_groups(normals: np.ndarray, n_groups: int) -> np.ndarray:
    """(N,) int: index of the nearest of `n_groups` Fibonacci-sphere directions to each normal (N, 3)."""
    from core.reflect.sh import fibonacci_sphere

    return np.argmax(normals @ fibonacci_sphere(n_groups).T, axis=1)


def photo_jackknife(jac: np.ndarray, w: np.ndarray, resid: np.ndarray, photo: np.ndarray) -> np.ndarray | None:
    """Leave-one-group-out covariance (q, q) by one Gauss-Newton step per group (module docstring).

    jac: (N, 3, q) d prediction / d parameter per channel; w: (N, 3) the fit's weights;
    resid: (N, 3) data - prediction at the fit; photo: (N,) int group (photo or surface
    region). None with fewer than 2 groups.
    """
    photos = np.unique(photo)
    if len(photos) < 2:
        return None
    steps = delete_one_steps(jac, w, resid, photo, photos)
    d = steps - steps.mean(axis=0)
    n = len(photos)
    return (n - 1) / n * d.T @ d


def delete_one_steps(jac: np.ndarray, w: np.ndarray, resid: np.ndarray, group: np.ndarray,
                     groups: np.ndarray) -> np.ndarray:
    """(G, q) parameter change when each of `groups` is left out (one Gauss-Newton step, see photo_jackknife)."""
    q = jac.shape[2]
    h_all = np.einsum("ncj,nc,nck->jk", jac, w, jac)
    steps = np.zeros((len(groups), q))
    for i, p in enumerate(groups):
        m = group == p
        hp = np.einsum("ncj,nc,nck->jk", jac[m], w[m], jac[m])
        gp = np.einsum("ncj,nc,nc->j", jac[m], w[m], resid[m])
        steps[i] = -np.linalg.pinv(h_all - hp, rcond=1e-12) @ gp
    return steps


def held_out_rss(jac: np.ndarray, w: np.ndarray, resid: np.ndarray, photo: np.ndarray,
                 score_w: np.ndarray) -> float:
    """Cross-validation by photo: sum over photos p of the `score_w`-weighted squared error
    of predicting p's samples from the fit without p (resid - J delta_p, one-step refit)."""
    photos = np.unique(photo)
    if len(photos) < 2:
        return float("nan")
    steps = delete_one_steps(jac, w, resid, photo, photos)
    total = 0.0
    for i, p in enumerate(photos):
        m = photo == p
        r = resid[m] - np.einsum("ncj,j->nc", jac[m], steps[i])
        total += float(np.sum(score_w[m] * r ** 2))
    return total


def brdf_uncertainty(problem: BrdfProblem, fit: BrdfFit, step: float = 2e-3, region_groups: int = 16,
                     cv_weights: np.ndarray | None = None, nuisance: np.ndarray | None = None) -> FitUncertainty:
    """Gauss-Newton covariance at `fit` on the problem's samples (relative step for d/d roughness).

    `cv_weights` (N,): robust weights the held-out-photo score uses (default the fit's), so that
    candidate models can be compared on equal terms. `nuisance` (N, 3, m): d prediction / d
    parameters fitted beside the BRDF but not reported (align.shift_columns: the photos'
    sub-pixel shifts); they join the shared block and are marginalized out of every covariance,
    the jackknife's included, and the condition number is the BRDF's own."""
    s = problem.samples
    w = s.fit_weights() / s.weight[:, None] * fit.robust[:, None]
    ep = problem.e / math.pi
    texel, t = problem.texel, problem.n_texels
    pred = problem.predict(fit.kd, fit.ks, None if fit.model == "lambert" else fit.roughness,
                           None if fit.model == "lambert" else fit.ior)
    resid = s.radiance - pred
    chi2 = float(np.sum(w * resid ** 2))
    if fit.model == "lambert":
        cols = np.zeros((len(s), 3, 0))
        names: list = []
    else:
        a = fit.roughness
        sp = specular_terms(problem.env, s.normal, s.view, a * (1 + step), problem.fconf, s.vis).evaluate(fit.ior)
        sm = specular_terms(problem.env, s.normal, s.view, a * (1 - step), problem.fconf, s.vis).evaluate(fit.ior)
        terms = problem.terms(a)
        spec = terms.evaluate(fit.ior)
        cols = np.zeros((len(s), 3, 5))
        for c in range(3):
            cols[:, c, c] = spec[:, c]
        cols[:, :, 3] = fit.ks * (sp - sm) / (2 * a * step)
        cols[:, :, 4] = fit.ks * terms.derivative_ior(fit.ior)
        names = ["ks_r", "ks_g", "ks_b", "roughness", "ior"]
    p_own = cols.shape[2]
    if nuisance is not None and nuisance.shape[2]:
        cols = np.concatenate([cols, nuisance], axis=2)
    p = cols.shape[2]
    kd_used = np.zeros((t, 3), bool)
    m_kk = np.zeros((t, 3))
    m_kt = np.zeros((t, 3, p))
    m_tt = np.zeros((p, p))
    for c in range(3):
        m_kk[:, c] = np.bincount(texel, w[:, c] * ep[:, c] ** 2, t)
        for j in range(p):
            m_kt[:, c, j] = np.bincount(texel, w[:, c] * ep[:, c] * cols[:, c, j], t)
        m_tt += (cols[:, c, :] * w[:, c:c + 1]).T @ cols[:, c, :]
    kd_used = (m_kk > 0) & (fit.kd > 0)
    n_par = int(kd_used.sum()) + p
    dof = max(3 * len(s) - n_par, 1)
    red = chi2 / dof
    safe = np.where(kd_used, m_kk, 1.0)
    schur = m_tt - np.einsum("tcj,tck->jk", m_kt * kd_used[..., None], m_kt / safe[..., None])
    if p:
        scale = np.sqrt(np.maximum(np.diag(schur), 1e-300))
        corr = schur / np.outer(scale, scale)
        ev = np.linalg.eigvalsh(corr[:p_own, :p_own]) if p_own else np.ones(1)
        cond = float(ev[-1] / max(ev[0], 1e-300 * ev[-1])) if ev[-1] > 0 else float("inf")
        cov = red * np.linalg.pinv(corr, rcond=1e-14) / np.outer(scale, scale)
    else:
        cov = np.zeros((0, 0))
        cond = 1.0
    u = m_kt / safe[..., None]
    kd_var = red / safe + np.einsum("tcj,jk,tck->tc", u, cov, u)
    kd_se = np.where(kd_used, np.sqrt(np.maximum(kd_var, 0.0)), np.where(m_kk > 0, np.sqrt(red / safe), np.inf))
    if t == 1 and p_own:
        # Homogeneous: the full information matrix's condition number (kd included).
        full = np.zeros((3 + p_own, 3 + p_own))
        full[:3, :3] = np.diag(m_kk[0])
        full[:3, 3:] = m_kt[0][:, :p_own]
        full[3:, :3] = m_kt[0][:, :p_own].T
        full[3:, 3:] = m_tt[:p_own, :p_own]
        sc = np.sqrt(np.maximum(np.diag(full), 1e-300))
        ev = np.linalg.eigvalsh(full / np.outer(sc, sc))
        cond = float(ev[-1] / max(ev[0], 1e-300 * ev[-1]))
    # The jackknife uses the fit's own weights (sample weights included), at whose optimum sum_p g_p = 0.
    wf = problem.w0 * fit.robust[:, None]
    kd_jk = None
    if t == 1:
        jac = np.concatenate([np.eye(3)[None] * ep[:, :, None], cols], axis=2)
    elif p_own:
        # Albedos profiled out: d pred / d theta with kd re-solved = J_theta - ep (M_kk^-1 M_kt)[texel].
        jac = cols - ep[:, :, None] * (m_kt / safe[..., None])[texel]
    else:
        jac = None
    jk = None
    if jac is not None:
        # Leave out photos (registration, exposure) and, separately, surface regions (visibility,
        # geometry and model mismatch shared by every photo of a region).
        covs = [c for c in (photo_jackknife(jac, wf, resid, g)
                            for g in (s.photo, normal_groups(s.normal, region_groups)))
                if c is not None]
        if covs:
            jk = combine_larger(covs)
    cv = float("nan")
    if jac is not None:
        cw = problem.w0 * (fit.robust if cv_weights is None else cv_weights)[:, None]
        cv = held_out_rss(jac, wf, resid, s.photo, cw)
    jk_shared = None if jk is None else (jk[3:3 + p_own, 3:3 + p_own] if t == 1 else jk[:p_own, :p_own])
    if jk is not None and t == 1:
        kd_jk = np.sqrt(np.maximum(np.diag(jk)[:3], 0.0))
    return FitUncertainty(kd_se, names, cov[:p_own, :p_own], cond, red, dof, jk_shared, kd_jk,
                          len(np.unique(s.photo)), cv)
