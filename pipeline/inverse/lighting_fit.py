"""Unknown lighting on a diffuse object: albedo and lighting to SH order 2, up to one
scale per colour channel.

For a Lambertian surface B(n) = kd/pi sum_lm A_l L_lm Y_lm(n) (RH2001, JOSA A 18(10)):
the radiance determines the products kd A_l L_lm only, and only for l <= 2 (A_l is
zero for odd l > 1 and below 1 % of A_0 beyond), so the fit is a weighted linear
least squares in the 9 products per channel. The gauge, fixed explicitly: the
lighting's mean radiance (L00 Y00) is 1 in every channel, so kd carries the unknown
per-channel scale of the light (CAPTURE.md scale_known false).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .basis import clamped_cosine_coeffs, sh_eval, sh_orders
from .brdf_fit import robust_weights
from .samples import SampleSet

GAUGE_L00 = 2.0 * math.sqrt(math.pi)
"""L00 that makes the lighting's mean radiance 1 (Y00 = 1 / (2 sqrt(pi)))."""


@dataclass
class DiffuseLightingFit:
    kd: np.ndarray
    """(3,) albedo in the gauge above."""
    kd_se: np.ndarray
    sh: np.ndarray
    """(9, 3) lighting coefficients, L00 = GAUGE_L00."""
    sh_se: np.ndarray
    """(9, 3) their standard errors."""
    rss: float
    robust: np.ndarray
    condition: float
    reduced_chi2: float


def fit_diffuse_lighting(samples: SampleSet, irls_iterations: int = 2, robust_k: float = 2.385) -> DiffuseLightingFit:
    """Fit kd x lighting (order 2) to the samples; see the module docstring."""
    y = sh_eval(samples.normal, 2)
    a = clamped_cosine_coeffs(2)[sh_orders(2)] / math.pi
    x = y * a[None]  # (N, 9): B_c = x @ beta_c, beta_c = kd_c L_c
    w_fit = samples.fit_weights()
    w_info = w_fit / samples.weight[:, None]
    robust = np.ones(len(samples))
    for it in range(irls_iterations + 1):
        beta = np.zeros((9, 3))
        for c in range(3):
            sw = np.sqrt(w_fit[:, c] * robust)
            beta[:, c] = np.linalg.lstsq(x * sw[:, None], samples.radiance[:, c] * sw, rcond=None)[0]
        resid = samples.radiance - x @ beta
        if it < irls_iterations:
            robust = robust_weights(resid, w_fit, robust_k)
    rss = float(np.sum(w_fit * robust[:, None] * resid ** 2))
    chi2 = float(np.sum(w_info * robust[:, None] * resid ** 2))
    dof = max(3 * len(samples) - 27, 1)
    red = chi2 / dof
    kd = beta[0] / GAUGE_L00
    cov_beta = []
    conds = []
    for c in range(3):
        info = (x * (w_info[:, c] * robust)[:, None]).T @ x
        sc = np.sqrt(np.maximum(np.diag(info), 1e-300))
        ev = np.linalg.eigvalsh(info / np.outer(sc, sc))
        conds.append(ev[-1] / max(ev[0], 1e-300))
        cov_beta.append(red * np.linalg.pinv(info))
    sh = np.zeros((9, 3))
    sh_se = np.zeros((9, 3))
    kd_se = np.zeros(3)
    for c in range(3):
        if kd[c] <= 0:
            sh[:, c], sh_se[:, c], kd_se[c] = 0.0, np.inf, np.inf
            continue
        sh[:, c] = beta[:, c] / kd[c]
        # L_k = L00 beta_k / beta_0: first-order propagation of the covariance of beta.
        jac = np.zeros((9, 9))
        jac[:, :] = np.eye(9) * (GAUGE_L00 / beta[0, c])
        jac[:, 0] -= GAUGE_L00 * beta[:, c] / beta[0, c] ** 2
        cov = jac @ cov_beta[c] @ jac.T
        sh_se[:, c] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        kd_se[c] = math.sqrt(max(cov_beta[c][0, 0], 0.0)) / GAUGE_L00
    sh[0] = GAUGE_L00
    sh_se[0] = 0.0
    return DiffuseLightingFit(kd, kd_se, sh, sh_se, rss, robust, float(max(conds)), red)
