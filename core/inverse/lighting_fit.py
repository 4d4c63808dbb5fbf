"""Unknown lighting on a diffuse object: albedo and lighting to SH order 2, up to one
scale per colour channel.

For a Lambertian surface B(n) = kd/pi sum_lm A_l L_lm Y_lm(n) (RH2001, JOSA A 18(10)):
the radiance determines the products kd A_l L_lm only, and only for l <= 2 (A_l is
zero for odd l > 1 and below 1 % of A_0 beyond), so the fit is a weighted linear
least squares in the 9 products per channel. The gauge, fixed explicitly: the
lighting's mean radiance (L00 Y00) is 1 in every channel, so kd carries the unknown
per-channel scale of the light (CAPTURE.md scale_known false).

Covariances, here and in the angular fit (fit_lighting): per coefficient the larger of
the Gauss-Newton one (reduced-chi^2 scaled) and the leave-one-photo-out jackknife
(uncertainty.photo_jackknife, one Gauss-Newton step per photo), as for the BRDF: the
demosaic correlates neighbouring pixels' noise and registration error is shared by a
photo's samples, which a per-sample chi^2 cannot see (bench/README.md, "calibration",
measures the unknown-lighting SH SEs with Gauss-Newton alone against fresh noise).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .basis import clamped_cosine_coeffs, sh_eval, sh_orders
from .brdf_fit import BrdfFitConf, robust_weights
from .samples import NoiseModel, SampleSet
from .uncertainty import combine_larger, photo_jackknife

GAUGE_L00 = 2.0 * math.sqrt(math.pi)
"""L00 that makes the lighting's mean radiance 1 (Y00 = 1 / (2 sqrt(pi)))."""


@dataclass
class DiffuseLightingFit:
    kd: np.ndarray
    """(3,) albedo in the gauge above."""
    kd_se: np.ndarray
    sh: np.ndarray
    """(K, 3) lighting coefficients of the bands fitted (`columns`), L00 = GAUGE_L00; the
    first 9 are orders 0-2, the identifiable ones."""
    sh_se: np.ndarray
    """(K, 3) their standard errors."""
    rss: float
    robust: np.ndarray
    condition: float
    reduced_chi2: float
    order: int = 2
    """Highest SH order in the fit."""
    columns: np.ndarray | None = None
    """(K,) indices into the (order+1)^2 SH coefficients: l <= 1 and the even l."""

    def predict(self, normals: np.ndarray) -> np.ndarray:
        """(N, 3) radiance kd/pi E(n) of this fit at unit normals (N, 3)."""
        return diffuse_design(normals, self.order) @ (self.sh * self.kd)


def diffuse_columns(order: int) -> np.ndarray:
    """The SH coefficients a Lambertian surface reflects at all: l <= 1 and even l
    (A_l = 0 for odd l > 1)."""
    l = sh_orders(order)
    return np.flatnonzero((l <= 1) | (l % 2 == 0))


def diffuse_design(normals: np.ndarray, order: int) -> np.ndarray:
    """(N, K) design of B = sum_k A_l/pi Y_k(n) beta_k over `diffuse_columns(order)`."""
    cols = diffuse_columns(order)
    a = clamped_cosine_coeffs(order)[sh_orders(order)[cols]] / math.pi
    return sh_eval(normals, order)[:, cols] * a[None]


def _gauged_se(coef: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(K,) standard errors of GAUGE_L00 coef / coef[0] from the covariance (K, K) of coef (K,):
    the delta method through J = (GAUGE_L00 / c0) (I - coef e0^T / c0); the first is 0."""
    jac = np.eye(len(coef)) * (GAUGE_L00 / coef[0])
    jac[:, 0] -= GAUGE_L00 * coef / coef[0] ** 2
    return np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0))


def _with_jackknife(cov: np.ndarray, design: np.ndarray, w: np.ndarray, resid: np.ndarray,
                    photo: np.ndarray) -> np.ndarray:
    """(K, K) the larger, per coefficient, of the Gauss-Newton covariance `cov` and the
    leave-one-photo-out jackknife of the linear fit resid ~ design (N, K) with weights w (N,)
    (module docstring); `cov` alone with fewer than 2 photos."""
    jk = photo_jackknife(design[:, None, :], w[:, None], resid[:, None], photo)
    return cov if jk is None else combine_larger([cov, jk])


def fit_diffuse_lighting(samples: SampleSet, bconf: BrdfFitConf, order: int,
                         noise: NoiseModel | None = None) -> DiffuseLightingFit:
    """Fit kd x lighting to the samples; see the module docstring. The Cauchy reweighting is
    the BRDF fit's (`bconf.robust_k`, `bconf.irls_iterations` passes), so that the Lambertian
    and the specular models are compared on the same robust weights.

    Orders above 2 are weakly determined (A_4/A_0 = 4.2 %, A_6/A_0 = 1.6 %), but under a
    sun they still carry several per cent of the irradiance: fitting them (`order` > 2)
    keeps that from aliasing into kd and the order-2 lighting, and gives the Lambertian
    model a fair residual when it is compared with a specular one. With `noise`, each
    reweighting pass takes the weights from the noise model at the fit's prediction
    (samples.NoiseModel: measured-value variances bias a low-SNR fit low)."""
    cols = diffuse_columns(order)
    nk = len(cols)
    x = diffuse_design(samples.normal, order)  # (N, K): B_c = x @ beta_c, beta_c = kd_c L_c
    w_fit = samples.fit_weights()
    w_info = w_fit / samples.weight[:, None]
    robust = np.ones(len(samples))
    for it in range(bconf.irls_iterations + 1):
        beta = np.zeros((nk, 3))
        for c in range(3):
            sw = np.sqrt(w_fit[:, c] * robust)
            beta[:, c] = np.linalg.lstsq(x * sw[:, None], samples.radiance[:, c] * sw, rcond=None)[0]
        pred = x @ beta
        resid = samples.radiance - pred
        if it < bconf.irls_iterations:
            if noise is not None:
                w_fit = noise.fit_weights(samples, pred)
                w_info = w_fit / samples.weight[:, None]
            robust = robust_weights(resid, w_fit, bconf.robust_k)
    rss = float(np.sum(w_fit * robust[:, None] * resid ** 2))
    chi2 = float(np.sum(w_info * robust[:, None] * resid ** 2))
    dof = max(3 * len(samples) - 3 * nk, 1)
    red = chi2 / dof
    kd = beta[0] / GAUGE_L00
    cov_beta = []
    conds = []
    for c in range(3):
        info = (x * (w_info[:, c] * robust)[:, None]).T @ x
        sc = np.sqrt(np.maximum(np.diag(info), 1e-300))
        ev = np.linalg.eigvalsh(info / np.outer(sc, sc))
        conds.append(ev[-1] / max(ev[0], 1e-300))
        cov_beta.append(_with_jackknife(red * np.linalg.pinv(info), x, w_fit[:, c] * robust, resid[:, c],
                                        samples.photo))
    sh = np.zeros((nk, 3))
    sh_se = np.zeros((nk, 3))
    kd_se = np.zeros(3)
    for c in range(3):
        if kd[c] <= 0:
            sh[:, c], sh_se[:, c], kd_se[c] = 0.0, np.inf, np.inf
            continue
        sh[:, c] = beta[:, c] / kd[c]
        # L_k = L00 beta_k / beta_0: first-order propagation of the covariance of beta.
        sh_se[:, c] = _gauged_se(beta[:, c], cov_beta[c])
        kd_se[c] = math.sqrt(max(cov_beta[c][0, 0], 0.0)) / GAUGE_L00
    sh[0] = GAUGE_L00
    sh_se[0] = 0.0
    return DiffuseLightingFit(kd, kd_se, sh, sh_se, rss, robust, float(max(conds)), red, order, cols)


# ------------------------------------------------------------------ known BRDF -> lighting


@dataclass(frozen=True)
class LightingFitConf:
    """Options of the lighting fit in the angular basis."""

    height: int = 16
    """Rows of the lat-long basis (pixels of 180/height degrees, constant radiance each)."""
    sh_order: int = 8
    """Order of the SH coefficients reported (and tested for identifiability)."""
    lambdas: int = 25
    """Regularization values tried by GCV (log-spaced over the Gram matrix's spectrum)."""
    max_rel_se: float = 0.1
    """An SH order is identifiable when its coefficients' RMS standard error is below this fraction of L00."""
    diffuse_quadrature: int = 2
    """Sub-pixels per basis pixel side over which the clamped-cosine design integrates
    (`diffuse_basis_design`). A pixel's centre alone puts its whole solid angle on one side
    of a sample's horizon and of its occluders' edges, half a pixel wrong at worst; the
    profile then trades that error against the lobe width (bench/README.md "unknown_lobe",
    "The diffuse design's quadrature")."""


@dataclass
class AngularLightingFit:
    radiance: np.ndarray
    """(h, 2h, 3) non-negative radiance of each basis pixel."""
    sh: np.ndarray
    """(K, 3) SH coefficients of the piecewise-constant map."""
    sh_se: np.ndarray
    """(K, 3) their standard errors (unregularized: Gauss-Newton scaled by reduced chi^2, or the
    photo jackknife where larger; module docstring)."""
    identifiable_order: int
    lam: np.ndarray
    """(3,) GCV-chosen regularization per channel."""
    gcv: list
    rss: float
    sh_cov: np.ndarray | None = None
    """(3, K, K) the covariance behind sh_se, per channel."""
    l00_rel_se: np.ndarray | None = None
    """(3,) L00's relative standard error before a gauge fixed it (factorize): the lighting's
    overall level, which the gauge moves into the material's scale."""


def _diffuse_design(normals: np.ndarray, pdirs: np.ndarray, pom: np.ndarray, vis, rows) -> np.ndarray:
    """(N, M) Omega_j max(0, n.w_j) [visible], the irradiance from each basis pixel at unit radiance."""
    d = np.maximum(normals @ pdirs.T, 0.0) * pom[None]
    if vis is not None:
        near = vis.nearest(pdirs)
        d *= vis.visible(rows[:, None], near[None, :], normals[:, None, :])
    return d


def diffuse_basis_design(samples: SampleSet, height: int, quadrature: int, chunk: int = 4096) -> np.ndarray:
    """(N, 2 h^2) the clamped-cosine design over pi of the `height`-row basis, each pixel's
    cosine (and visibility) integrated over its quadrature x quadrature sub-pixels: the
    irradiance of each sample from each basis pixel at unit radiance, divided by pi. In
    chunks of samples, so the sub-pixel design is never held whole."""
    qdirs, qom, to_basis = _sub_pixels(height, quadrature)
    n = len(samples)
    out = np.empty((n, 2 * height * height))
    for lo in range(0, n, chunk):
        rows = np.arange(lo, min(lo + chunk, n))
        out[rows] = _diffuse_design(samples.normal[rows], qdirs, qom, samples.vis, rows) @ to_basis
    return out / math.pi


@functools.lru_cache(maxsize=4)
def _sub_pixels(height: int, quadrature: int):
    """The sub-pixels of `diffuse_basis_design`: their directions (M', 3), solid angles (M',)
    and the sparse map from them to the `height`-row basis pixels (`block_map`)."""
    from .basis import latlong_directions, latlong_solid_angles

    hq = height * quadrature
    return (latlong_directions(hq, 2 * hq).reshape(-1, 3), latlong_solid_angles(hq, 2 * hq).ravel(),
            block_map(hq, height))


def block_map(fine_height: int, height: int):
    """Sparse (2 H^2, 2 h^2) 0/1 map from the pixels of a `fine_height`-row lat-long map (H) to
    the `height`-row one (h) whose pixel holds each of them: fine pixel (r, c) lies in pixel
    (r // f, c // f), f = H // h (reflect.latlong.upsample_latlong repeats a pixel so)."""
    from scipy.sparse import csr_matrix

    r, c = np.divmod(np.arange(2 * fine_height * fine_height), 2 * fine_height)
    f = fine_height // height
    return csr_matrix((np.ones(len(r)), (np.arange(len(r)), (r // f) * 2 * height + c // f)),
                      shape=(len(r), 2 * height * height))


def _specular_design(samples, alpha: float, ior: float, fconf, height: int, env_height: int | None = None):
    """Sparse (N, M) weights of each basis pixel in S (Fresnel included; ks excluded).

    The same taps as forward.specular_terms on the basis image repeated to `env_height`
    rows (default `height`) with no point lights: the prefiltered lookups of each lobe node,
    expanded to the basis pixels, so that the lighting fit and the BRDF fit of the
    factorization see one forward model."""
    from .basis import fresnel_dielectric
    from .forward import lobe_directions

    env_height = env_height or height
    wi, cos_dh, weight, cell = lobe_directions(samples.normal, samples.view, alpha, fconf, footprint=True)
    if samples.vis is not None:
        weight = weight * samples.vis.visible(np.arange(len(samples))[:, None], samples.vis.nearest(wi),
                                             samples.normal[:, None, :])
    val = fresnel_dielectric(cos_dh, ior) * weight
    pyr, to_basis = _design_geometry(min(fconf.remainder_height, env_height), height)
    level = None if fconf.lobe_footprint_pixels is None else pyr.level_for(cell, fconf.lobe_footprint_pixels)
    return (pyr.tap_matrix(wi, level, val) @ to_basis).tocsr()


@functools.lru_cache(maxsize=8)
def _design_geometry(env_height: int, height: int):
    """The pyramid of an `env_height`-row map (geometry only) and the sparse map from its
    levels' pixels to the `height`-row basis pixels: each level pixel is a solid-angle mean
    of env pixels (MapPyramid.expansion), and env pixel (r, c) repeats basis pixel
    (r // f, c // f) (reflect.latlong.upsample_latlong). Shared by every roughness of a profile."""
    from .forward import MapPyramid

    pyr = MapPyramid.build(np.zeros((env_height, 2 * env_height, 1)))
    return pyr, (pyr.expansion @ block_map(env_height, height)).tocsr()


def near_share(samples: SampleSet, kd: np.ndarray, ks: np.ndarray, roughness: float | None, ior: float | None,
               fconf) -> np.ndarray:
    """(N, 3) the radiance the samples' near field alone gives (kd (N, 3) per sample): kd / pi
    E_near + ks S_near, the forward model under a black distant map."""
    import dataclasses

    from .forward import Environment, specular_terms

    vis = samples.vis
    out = kd * vis.near_irradiance(samples.normal) / math.pi
    if roughness is not None and np.any(ks > 0):
        black = Environment.from_latlong(np.zeros((8, 16, 3)), dataclasses.replace(fconf, max_lights=0))
        out = out + ks * specular_terms(black.with_visibility(vis), samples.normal, samples.view, roughness,
                                        fconf, vis).evaluate(ior)
    return out


def _angular_designs(samples: SampleSet, ks: np.ndarray, roughness: float | None, ior: float | None,
                     conf: LightingFitConf, fconf, env_height: int | None):
    """The angular basis of `conf`: its directions (M, 3), pixel solid angles (M,), the
    clamped-cosine design over pi (N, M), and the lobe design (sparse (N, M); None for lambert
    or ks 0)."""
    from .basis import latlong_directions, latlong_solid_angles

    h = conf.height
    pdirs = latlong_directions(h, 2 * h).reshape(-1, 3)
    pom = latlong_solid_angles(h, 2 * h).ravel()
    dd = diffuse_basis_design(samples, h, conf.diffuse_quadrature)
    spec = None
    if roughness is not None and np.any(ks > 0):
        spec = _specular_design(samples, roughness, ior, fconf, h, env_height)
    return pdirs, pom, dd, spec


def _channel_design(dd: np.ndarray, spec, kd: np.ndarray, ks: np.ndarray, c: int) -> np.ndarray:
    """(N, M) the radiance of channel c per unit of each basis pixel: kd_c D / pi + ks_c S."""
    a = dd * kd[:, c:c + 1]
    if spec is not None:
        a = a + (spec * ks[c]).toarray()
    return a


def _gcv_lambda(gs: np.ndarray, rs: np.ndarray, btb: float, n_eff: float, lambdas: int):
    """The ridge of Gram `gs`, moment `rs` and b^T W b `btb` chosen by GCV over `lambdas`
    values log-spaced over the spectrum: (lambda, the values, their GCV scores)."""
    ev, vec = np.linalg.eigh(gs)
    ev = np.maximum(ev, 0.0)
    z = vec.T @ rs
    top = max(ev[-1], 1e-300)
    lams = top * np.logspace(-9, 0, lambdas)
    scores = []
    for lam in lams:
        f = ev / (ev + lam)
        rss = btb - 2 * np.sum(z * z / (ev + lam)) + np.sum(ev * z * z / (ev + lam) ** 2)
        scores.append(max(rss, 0.0) / (n_eff - np.sum(f)) ** 2)
    return float(lams[int(np.argmin(scores))]), lams, scores


def fit_lighting(samples: SampleSet, kd: np.ndarray, ks: np.ndarray, roughness: float | None, ior: float | None,
                 robust: np.ndarray, conf: LightingFitConf = LightingFitConf(), fconf=None,
                 env_height: int | None = None) -> AngularLightingFit:
    """Known BRDF -> lighting: per channel, Tikhonov-regularized non-negative least squares
    in the angular basis, the regularization chosen by generalized cross-validation
    (Golub, Heath & Wahba 1979), the penalty sum_j Omega_j L_j^2 (the L2 norm on the sphere).

    kd: (N, 3) albedo per sample; ks (3,); roughness None for lambert.
    The diffuse rows are the clamped cosine integrated over each pixel's sub-pixels
    (`diffuse_basis_design`: frequency content to all orders the pixels carry), the specular
    rows the lobe quadrature of forward.py with each node falling into its pixel.
    """
    from scipy.optimize import nnls

    from .forward import ForwardConf

    fconf = fconf or ForwardConf()
    h = conf.height
    pdirs, pom, dd, spec = _angular_designs(samples, ks, roughness, ior, conf, fconf, env_height)
    w_fit = samples.fit_weights() * robust[:, None]
    w_info = w_fit / samples.weight[:, None]
    m = len(pdirs)
    radiance = samples.radiance
    if samples.vis is not None and samples.vis.near is not None:
        # The near field is known (measured, in the photos' units): its share of each sample
        # is taken off before the distant lighting is fitted to the rest.
        radiance = radiance - near_share(samples, kd, ks, roughness, ior, fconf)
    scale = np.sqrt(pom)  # c' = sqrt(Omega) c turns the penalty into a plain ridge
    out = np.zeros((m, 3))
    lam_out = np.zeros(3)
    gcv_curves = []
    grams = []
    rss_total = 0.0
    for c in range(3):
        a = _channel_design(dd, spec, kd, ks, c)
        aw = a * w_fit[:, c:c + 1]
        g = a.T @ aw
        r = aw.T @ radiance[:, c]
        grams.append((a.T @ (a * w_info[:, c:c + 1]), a))
        gs = g / np.outer(scale, scale)
        rs = r / scale
        btb = float(np.sum(w_fit[:, c] * radiance[:, c] ** 2))
        lam, lams, scores = _gcv_lambda(gs, rs, btb, len(samples), conf.lambdas)
        gcv_curves.append({"lambda": lams.tolist(), "gcv": scores})
        chol = np.linalg.cholesky(gs + lam * np.eye(m))
        rhs = np.linalg.solve(chol, rs)
        xs, _ = nnls(chol.T, rhs, maxiter=50 * m)
        out[:, c] = xs / scale
        lam_out[c] = lam
        rss_total += float(np.sum(w_fit[:, c] * (radiance[:, c] - a @ out[:, c]) ** 2))
    # SH of the map and their unregularized standard errors.
    from .basis import sh_eval

    ypix = sh_eval(pdirs, conf.sh_order)  # (M, K)
    sh = (ypix * pom[:, None]).T @ out
    sh_se = np.zeros_like(sh)
    sh_cov = np.zeros((3, sh.shape[0], sh.shape[0]))
    gn_se = np.zeros_like(sh)
    dof = max(3 * len(samples) - 3 * m, 1)
    chi2 = 0.0
    for c in range(3):
        _, a = grams[c]
        chi2 += float(np.sum(w_info[:, c] * (radiance[:, c] - a @ out[:, c]) ** 2))
    red = chi2 / dof
    for c in range(3):
        g_info, a = grams[c]
        g_sh = ypix.T @ g_info @ ypix
        # The jackknife's design is the map's SH coefficients' (a Y, the map x = Y s),
        # its residuals the regularized fit's.
        gn = red * np.linalg.pinv(g_sh, rcond=1e-12, hermitian=True)
        cov = _with_jackknife(gn, a @ ypix, w_fit[:, c], radiance[:, c] - a @ out[:, c], samples.photo)
        sh_cov[c] = cov
        sh_se[:, c] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        gn_se[:, c] = np.sqrt(np.maximum(np.diag(gn), 0.0))
        # Directions the data do not see at all have zero information: pinv gives them
        # zero variance, so mark them explicitly as unbounded.
        unseen = np.diag(g_sh) <= 1e-12 * max(np.diag(g_sh).max(), 1e-300)
        sh_se[unseen, c] = gn_se[unseen, c] = np.inf
    # Which orders the data determine is a property of the design (the seed's criterion: the
    # BRDF's energy at each order, seen through the samples), so it is read off the
    # information (Gauss-Newton); the jackknife widens the reported SEs, not the orders: the
    # delete-one jackknife over-estimates with few photos (Efron & Stein 1981), so it would
    # refuse orders the data determine (bench/README.md, "calibration", measures both).
    ident = -1
    l00 = np.abs(sh[0])
    for l in range(conf.sh_order + 1):
        block = gn_se[l * l:(l + 1) ** 2]
        rel = np.sqrt(np.mean(block ** 2, axis=0)) / np.maximum(l00, 1e-300)
        if np.all(rel < conf.max_rel_se):
            ident = l
        else:
            break
    return AngularLightingFit(out.reshape(h, 2 * h, 3), sh, sh_se, max(ident, 0), lam_out, gcv_curves, rss_total,
                              sh_cov)


def joint_near_scale(samples: SampleSet, kd: np.ndarray, ks: np.ndarray, roughness: float | None, ior: float | None,
                     unit: np.ndarray, conf: LightingFitConf = LightingFitConf(), fconf=None,
                     env_height: int | None = None) -> np.ndarray:
    """(3,) the scale s_c that carries the samples' measured near field (photo units) into the
    gauge of a material fitted under unknown lighting (kd, ks, roughness, ior in that gauge),
    solved jointly with the distant lighting: per channel the distant map (the angular basis
    and ridge of `fit_lighting`, the ridge chosen by GCV with the near column projected out)
    and s_c >= 0 unpenalized, times `unit` (N, 3), the near field's radiance under the
    material (`near_share`), fit the photos together by non-negative least squares. Fitting s_c to
    what a distant-only fit leaves over instead finds little: the distant map has taken up
    most of the near light first."""
    from scipy.optimize import nnls

    from .forward import ForwardConf

    fconf = fconf or ForwardConf()
    pdirs, pom, dd, spec = _angular_designs(samples, ks, roughness, ior, conf, fconf, env_height)
    w_fit = samples.fit_weights()
    scale = np.sqrt(pom)
    m = len(pdirs)
    out = np.zeros(3)
    for c in range(3):
        a = _channel_design(dd, spec, kd, ks, c)
        b, u, w = samples.radiance[:, c], unit[:, c], w_fit[:, c]
        uwu = float(np.sum(w * u * u))
        if uwu <= 0:
            continue
        aw = (a / scale) * w[:, None]
        gs = (a / scale).T @ aw
        rs = aw.T @ b
        gu = aw.T @ u
        uwb = float(np.sum(w * u * b))
        # GCV of the ridge with the near column projected out (a rank-one downdate).
        gp = gs - np.outer(gu, gu) / uwu
        rp = rs - gu * uwb / uwu
        btb = float(np.sum(w * b * b)) - uwb * uwb / uwu
        lam = _gcv_lambda(gp, rp, btb, len(samples) - 1, conf.lambdas)[0]  # one more unknown: the scale
        # The near column's own term nudged by 1e-12 so that a column the basis nearly spans
        # still factors (its scale is then whatever the NNLS gives it, and small).
        g_aug = np.block([[gs + lam * np.eye(m), gu[:, None]], [gu[None, :], np.array([[uwu * (1 + 1e-12)]])]])
        r_aug = np.concatenate([rs, [uwb]])
        chol = np.linalg.cholesky(g_aug)
        x, _ = nnls(chol.T, np.linalg.solve(chol, r_aug), maxiter=50 * (m + 1))
        out[c] = x[m]
    return out


def gauge_sh_se(sh: np.ndarray, sh_cov: np.ndarray, sh_se: np.ndarray) -> np.ndarray:
    """(K, 3) standard errors of the coefficients in the gauge L00 = GAUGE_L00 (g = GAUGE_L00 L / L00),
    from the unscaled coefficients sh (K, 3), their covariance sh_cov (3, K, K) and standard errors
    sh_se (K, 3) (inf kept where the data do not see a coefficient). The delta method through
    J = (GAUGE_L00 / L00) (I - L e0^T / L00) (`_gauged_se`, as fit_diffuse_lighting): L00's SE is 0,
    and the others carry their correlation with L00's uncertainty (dividing the SEs by the mean
    alone reports L00 with a nonzero SE and the rest too narrow; bench/README.md, "calibration")."""
    out = np.zeros_like(sh_se)
    for c in range(3):
        l0 = sh[0, c]
        if not np.isfinite(l0) or abs(l0) < 1e-300:
            out[:, c] = np.inf
            continue
        out[:, c] = _gauged_se(sh[:, c], sh_cov[c])
    out[~np.isfinite(sh_se)] = np.inf
    out[0] = 0.0
    return out
