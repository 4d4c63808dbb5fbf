"""The records a solve writes (material.json's, lighting.json's, estimate.json's parts), the
one result type of the solvers (Solution), and the stage's clock."""

from __future__ import annotations

import math
import contextlib
import time
from dataclasses import dataclass

import numpy as np

from core.inverse import forward
from core.inverse.brdf_fit import BrdfProblem, best_ior
from core.reflect.latlong import upsample_latlong
from core.reflect.microfacet import fresnel_dielectric
from core.inverse.samples import SampleSet

from .conf import Conf, LIGHTING_EXR_HEIGHT


def covariance_record(unc) -> dict:
    return {"parameters": unc.shared_names, "matrix": unc.shared_cov.tolist(),
            "jackknife_matrix": None if unc.jackknife_cov is None else unc.jackknife_cov.tolist(),
            "jackknife_photos": unc.photos,
            "kd_jackknife_se": None if unc.kd_jackknife_se is None else unc.kd_jackknife_se.tolist(),
            "reported_se": "the larger of the Gauss-Newton (reduced-chi2 scaled) and jackknife (leave one photo "
                           "/ one surface region out) standard errors, with the quadrature_systematic difference "
                           "and, for kd and ks under known lighting, the radiometric floor "
                           "(estimate.radiometric_rel_se) added in quadrature"}


def material_json(conf: Conf, key, problem, fit, unc, samples, warnings: list[str], scale_known: bool,
                   systematic: dict | None = None, normal_step: float | None = None,
                   counts: np.ndarray | None = None, level_rel_se: np.ndarray | None = None,
                   roughness_floor: float = 0.0, ior_conditional: bool = False) -> dict:
    """material.json's record; `ior_conditional` (unknown lighting): the ior's SE holds the
    recovered lighting fixed, so the ior is never reported as determined (on glossy_unknown
    that SE was a quarter of the error; bench/README.md, "estimate"), and ks is judged by
    ks x F0 at the held ior. `roughness_floor`: a systematic relative SE of the roughness
    added in quadrature before it is carried into kd and ks (roughness_profile_spread; under
    unknown lighting, the larger of Conf.unknown_roughness_rel_se and the factorization's
    lighting-marginalized profile_se). `counts` (T,): the texels' sample counts
    behind fit.kd (default: the problem's own). `level_rel_se` (3,), under unknown lighting: the lighting level's
    relative SE (factorize, before the gauge fixed L00), which the gauge moves into kd and ks,
    so each of their SEs is at least value x it. The fit's own SEs hold the lighting fixed, which
    makes kd's too narrow without it (bench/README.md, "calibration", unknown lighting); a floor,
    not added in quadrature: both measure the same diffuse level."""
    model, tex = key
    if counts is None:
        counts = np.bincount(problem.texel, minlength=problem.n_texels)
    w = counts / max(counts.sum(), 1)
    kd_mean = (fit.kd * w[:, None]).sum(0)
    # Texels without samples, or not fitted (texture.MIN_COVERAGE), have no standard error (NaN,
    # inf) and add none to the mean's.
    if tex:
        fitted = (w[:, None] > 0) & np.isfinite(unc.kd_se)
        kd_se = np.sqrt((np.where(fitted, unc.kd_se, 0.0) ** 2 * w[:, None] ** 2).sum(0))
    else:
        kd_se = unc.kd_combined_se()[0]
    sys_ = systematic or {}
    if "kd" in sys_:
        kd_se = np.hypot(kd_se, sys_["kd"])
    if scale_known:
        kd_se = np.hypot(kd_se, conf.radiometric_rel_se * kd_mean)
    if level_rel_se is not None:
        kd_se = np.maximum(kd_se, level_rel_se * kd_mean)
    ident = {"kd": bool(np.all(kd_se <= conf.max_rel_se * np.maximum(kd_mean, 1e-12)))}
    if not ident["kd"]:
        warnings.append(f"kd is poorly determined (standard errors {np.round(kd_se, 4).tolist()} for "
                        f"{np.round(kd_mean, 4).tolist()}): too few samples or too little light")
    out = {"model": model, "kd": kd_mean.tolist()}
    unc_out = {"kd": kd_se.tolist()}
    if model == "lambert":
        out.update(ks=[0.0, 0.0, 0.0], roughness=None, ior=None)
        unc_out.update(ks=None, roughness=None, ior=None)
        ident.update(ks=False, roughness=False, ior=False)
        warnings.append("no specular reflection detected (lambert chosen): ks is 0 and roughness, ior are "
                        "not determined")
    else:
        se = unc.shared_se()
        ks_se, a_se, mu_se = se[:3], float(se[3]), float(se[4])
        if sys_:
            ks_se = np.hypot(ks_se, sys_["ks"])
            a_se, mu_se = float(np.hypot(a_se, sys_["roughness"])), float(np.hypot(mu_se, sys_["ior"]))
        if normal_step is not None:
            widening = fit.roughness - math.sqrt(max(fit.roughness ** 2 - 2.0 * normal_step ** 2, 0.0))
            a_se = float(np.hypot(a_se, widening))
        a_se = float(np.hypot(a_se, roughness_floor * fit.roughness))
        if scale_known:
            ks_se = np.hypot(ks_se, conf.radiometric_rel_se * fit.ks)
        if level_rel_se is not None:
            ks_se = np.maximum(ks_se, level_rel_se * fit.ks)
        dkd, dks = roughness_profile_spread(conf, problem, fit, a_se)
        kd_se, ks_se = np.maximum(kd_se, dkd), np.maximum(ks_se, dks)
        unc_out["kd"] = kd_se.tolist()
        if ident["kd"] and not np.all(kd_se <= conf.max_rel_se * np.maximum(kd_mean, 1e-12)):
            ident["kd"] = False
            warnings.append(f"kd is poorly determined (standard errors {np.round(kd_se, 4).tolist()} for "
                            f"{np.round(kd_mean, 4).tolist()}, the roughness's uncertainty included)")
        corr = unc.shared_corr()
        ks_ior_corr = float(np.max(np.abs(corr[:3, 4])))
        out.update(ks=fit.ks.tolist(), roughness=fit.roughness, ior=fit.ior)
        grazing = grazing_deg(samples)
        ident["roughness"] = bool(a_se <= conf.max_rel_se * fit.roughness)
        ident["ior"] = bool(mu_se <= conf.max_rel_se_ior * fit.ior and grazing >= conf.min_grazing_deg
                            and ks_ior_corr < conf.max_ks_ior_corr)
        ident["ks"] = bool(np.all(ks_se <= conf.max_rel_se * np.maximum(fit.ks, 1e-12)))
        unresolved = normal_step is not None and fit.roughness < conf.min_lobe_over_pixel * normal_step
        if unresolved:
            ident["roughness"] = False
            warnings.append(f"roughness {fit.roughness:.3g} is not resolved: the surface normal turns by "
                            f"{normal_step:.3g} rad across one pixel, and a lobe narrower than "
                            f"{conf.min_lobe_over_pixel:g} x that is widened by the pixels' footprint; "
                            "the value is an upper bound (photograph closer or at a higher resolution)")
        elif not ident["roughness"]:
            warnings.append(f"roughness is ill-conditioned (standard error {a_se:.3g} for {fit.roughness:.3g}): "
                            "soft lighting or weak highlights do not constrain the lobe width")
        if ior_conditional:
            ident["ior"] = False
            warnings.append("ior is not determined under unknown lighting: the Fresnel factor is read off the lobe "
                            "against the recovered lighting, whose trade with it its standard error does not include")
        elif grazing < conf.min_grazing_deg:
            warnings.append(f"ior is not determined: no grazing views (largest view angle from the normal "
                            f"{grazing:.0f} deg < {conf.min_grazing_deg:.0f}); ks and ior trade off, only "
                            "ks x F0(ior) is measured")
        elif not ident["ior"]:
            warnings.append(f"ior is not determined (standard error {mu_se:.3g} for {fit.ior:.3g}, ks-ior "
                            f"correlation {ks_ior_corr:.3f}): ks and F(ior) trade off except at grazing "
                            "half-angles, which these views sample too sparsely; only ks x F0(ior) is well measured")
        ks_f0, ks_f0_se = ks_times_f0(fit, unc, ks_se)
        out["ks_f0"], unc_out["ks_f0"] = ks_f0.tolist(), ks_f0_se.tolist()
        at_bound = min(fit.ior - conf.fit.ior_min, conf.fit.ior_max - fit.ior) < 1e-3 * fit.ior
        if ident["ior"] and at_bound:
            ident["ior"] = False
            warnings.append(f"ior is not determined: the fit reached the search bound ({fit.ior:.3g}), where the "
                            "photos prefer an even more extreme Fresnel curve")
        if not ident["ior"]:
            # Only ks x F0 is measured: ks is determined as far as that product is.
            ident["ks"] = bool(np.all(ks_f0_se <= conf.max_rel_se * np.maximum(ks_f0, 1e-12)))
        if not ident["ks"]:
            warnings.append(f"ks is poorly determined (standard errors {np.round(ks_se, 4).tolist()} for "
                            f"{np.round(fit.ks, 4).tolist()})")
            if ident["roughness"] or ident["ior"]:
                # The lobe's shape means nothing without its strength (bench stability,
                # matte under unknown light: a noise-level lobe of roughness 0.57 for ks 0).
                ident["roughness"] = ident["ior"] = False
                warnings.append("roughness and ior are not determined: the lobe they shape is not (ks)")
        if not ident["ior"]:
            ks_se = hold_ior(conf, out, ks_f0_se, scale_known, warnings)
        unc_out.update(ks=ks_se.tolist() if ident["ks"] else None,
                       roughness=a_se if ident["roughness"] else None,
                       ior=mu_se if ident["ior"] else None)
    out["uncertainty"] = unc_out
    out["identifiable"] = ident
    out["scale_known"] = scale_known
    if tex:
        out["kd_texture"] = "kd.exr"
    return out


def ks_times_f0(fit, unc, ks_se: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ks x F0(ior) per channel, the strength of the lobe at normal incidence, which the photos
    measure even where ks and ior trade off, and its standard error: the delta method on the
    shared covariance (the larger of Gauss-Newton's and the jackknife's), plus what ks_se
    holds beyond the covariance (systematic terms, floors) at the same relative size."""
    mu, h = fit.ior, 1e-4
    f0 = float(fresnel_dielectric(np.array(1.0), mu))
    df0 = float(fresnel_dielectric(np.array(1.0), mu + h) - fresnel_dielectric(np.array(1.0), mu - h)) / (2 * h)
    q = fit.ks * f0
    covs = [unc.shared_cov] + ([unc.jackknife_cov] if unc.jackknife_cov is not None else [])
    var = np.max([f0 ** 2 * np.diag(c)[:3] + 2 * f0 * fit.ks * df0 * c[:3, 4] + (fit.ks * df0) ** 2 * c[4, 4]
                  for c in covs], axis=0)
    ks_var = np.max([np.diag(c)[:3] for c in covs], axis=0)
    extra_rel = np.sqrt(np.maximum(ks_se ** 2 - ks_var, 0.0)) / np.maximum(fit.ks, 1e-300)
    return q, np.sqrt(np.maximum(var, 0.0) + (extra_rel * q) ** 2)


def hold_ior(conf: Conf, material: dict, ks_f0_se: np.ndarray, scale_known: bool, warnings: list[str]) -> np.ndarray:
    """An ior the photos do not determine is held (material.json ior_held): at Conf.held_ior,
    raised where ks at it would exceed Conf.max_ks with the photo units known (F0(mu) =
    ((mu - 1) / (mu + 1))^2 = max ks_f0 / max_ks), and ks becomes the measured ks x F0 over
    F0 at the held ior. Updates `material` (ks, ior, ior_held) and returns ks's standard
    errors at the held ior."""
    ks_f0 = np.asarray(material["ks_f0"], float)
    held, need = conf.held_ior, float(np.max(ks_f0)) / conf.max_ks
    if scale_known and need > float(fresnel_dielectric(np.array(1.0), held)):
        r = math.sqrt(min(need, 0.99))
        held = (1 + r) / (1 - r)
    f0 = float(fresnel_dielectric(np.array(1.0), held))
    warnings.append(f"ior held at {held:.3g} (fitted {material['ior']:.3g}, not determined): only ks x F0(ior) is "
                    f"measured ({np.round(ks_f0, 4).tolist()}, material.json ks_f0); ks is reported at the held ior"
                    + ("" if held == conf.held_ior else
                       f", raised from {conf.held_ior:g} so that ks <= {conf.max_ks:g}"))
    material.update(ks=(ks_f0 / f0).tolist(), ior=held, ior_held=True)
    return ks_f0_se / f0


def texture_confounded(material: dict, lighting: dict, warnings: list[str]) -> None:
    """A texture asked for under unknown lighting: B = kd(x)/pi E(n(x)) + S, and for any smooth
    E' the texture kd' = kd E / E' gives the same diffuse radiance, so neither the texture nor
    the lighting's diffuse orders are determined (only a specular lobe, if any, sees the
    lighting apart from kd). One albedo is fitted, and it and the lighting are flagged."""
    msg = ("textured object under unknown lighting: an albedo texture and the lighting's low orders are "
           "confounded (any smooth irradiance fits with the texture rescaled point by point), so one albedo "
           "is fitted and neither it nor the lighting's diffuse orders are determined; give the lighting "
           "(lighting/env.exr or a probe) to measure the texture")
    material["identifiable"]["kd"] = False
    material["uncertainty"]["kd"] = None
    if material.get("model") == "lambert":
        lighting["identifiable_order"] = 0
        lighting.setdefault("warnings", []).append(msg)
    warnings.append(msg)


def order_warning(order: int) -> str:
    return (f"lighting above SH order {order} is not determined by these data (the BRDF's filter or the "
            "sampled normals do not reach it)")


def estimated_lighting(conf: Conf, light, order: int, warnings: list[str], **extra) -> tuple[dict, np.ndarray]:
    """lighting.json's record of a lighting estimated in the angular basis (`light`, an
    AngularLightingFit) with `order` its identifiable SH order, and lighting.exr's image."""
    sh_se = np.where(np.isfinite(light.sh_se), light.sh_se, None).tolist()
    record = {"sh_order": conf.lighting.sh_order, "sh": light.sh.tolist(), "sh_se": sh_se,
              "identifiable_order": order, "envmap": "lighting.exr", "estimated": True, **extra, "warnings": warnings}
    return record, upsample_latlong(light.radiance, LIGHTING_EXR_HEIGHT)


def grazing_deg(samples) -> float:
    cos = np.sum(samples.normal * samples.view, axis=1)
    return float(np.degrees(np.arccos(np.clip(np.percentile(cos, 1), -1, 1))))


def roughness_profile_spread(conf: Conf, problem: BrdfProblem, fit, a_se: float) -> tuple[np.ndarray, np.ndarray]:
    """(kd (3,), ks (3,)) largest change of the linear parameters when the roughness moves by
    its standard error either way (ior re-optimized, kd and ks re-solved: the variable-projection
    profile). Carries an ill-determined roughness into kd and ks beyond the linear propagation,
    which a broad, weak lobe trading against the albedo breaks."""
    counts = np.bincount(problem.texel, minlength=problem.n_texels)
    w = counts / max(counts.sum(), 1)
    # The profile's own albedo at the fit (fit.kd may come from a later texture pass).
    kd0 = (problem.solve(fit.roughness, fit.ior, fit.robust)[0] * w[:, None]).sum(0)
    dkd, dks = np.zeros(3), np.zeros(3)
    for sign in (-1.0, 1.0):
        alpha = float(np.clip(fit.roughness * math.exp(sign * a_se / fit.roughness),
                              conf.fit.roughness_min, conf.fit.roughness_max))
        mu, _ = best_ior(problem, alpha, fit.robust, conf.fit)
        kd, ks, _, _ = problem.solve(alpha, mu, fit.robust)
        dkd = np.maximum(dkd, np.abs((kd * w[:, None]).sum(0) - kd0))
        dks = np.maximum(dks, np.abs(ks - fit.ks))
    return dkd, dks


@dataclass
class Solution:
    """What each solver (known lighting, known material, unknown lighting) returns."""

    material: dict
    """material.json's record (the stage adds its warnings)."""
    lighting: dict
    """lighting.json's record."""
    lighting_image: np.ndarray
    """lighting.exr: the known map, or the estimate's lat-long rendering."""
    env: forward.Environment
    """The lighting the views are re-rendered under."""
    pred: np.ndarray | None
    """(N, 3) the fit's prediction of the fit samples, None when there is none."""
    info: dict
    """estimate.json's records of the solve (selection, covariance, scale, ...)."""
    samples: SampleSet | None = None
    """The fit samples as the solve used them (re-read where photos were aligned); None: the
    ones it was given."""
    samples_all: SampleSet | None = None
    """Every gathered sample (re-read where photos were aligned); None: the ones given."""
    kd_image: np.ndarray | None = None
    """kd.exr of a textured fit."""


class Timings:
    """Wall time per part of the stage: `with clock("fit"): ...`; `done()` adds the total."""

    def __init__(self):
        self.start = time.perf_counter()
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = time.perf_counter() - t0

    def done(self) -> dict[str, float]:
        return {**self.seconds, "total": time.perf_counter() - self.start}


def residual_record(samples, pred: np.ndarray) -> dict:
    """estimate.json's `residual`: the fit samples' relative RMS and median residual, and the
    noise's RMS on the same scale."""
    rel = np.abs(samples.radiance - pred) / np.maximum(np.abs(samples.radiance), 1e-12)
    power = np.mean(np.sum(samples.radiance ** 2, 1))
    return {"rms_relative": float(np.sqrt(np.mean(np.sum((samples.radiance - pred) ** 2, 1)) / power)),
            "median_relative": float(np.median(rel)),
            "rms_noise_relative": float(np.sqrt(np.mean(np.sum(samples.variance, 1)) / power))}
