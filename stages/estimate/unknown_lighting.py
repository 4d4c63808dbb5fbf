"""Unknown lighting -> the material and the lighting up to a scale per colour channel: the
Lambertian fit against the factorization with a Beckmann lobe, with the near field's
photo-unit-to-gauge scale, and the lobe's uncertainty with the lighting marginalized."""

from __future__ import annotations

import dataclasses

import numpy as np

from core.capture import Capture
from core.inverse import forward, select
from core.inverse.brdf_fit import lobe_t_statistic
from core.inverse.factorize import FactorizeConf, profile_factorize
from core.inverse.lighting_fit import GAUGE_L00, fit_diffuse_lighting, joint_near_scale, near_share
from core.inverse.uncertainty import brdf_uncertainty
from core.reflect.sh import sh_render_latlong

from .conf import Conf, LIGHTING_EXR_HEIGHT
from .inputs import candidates, noise_model
from .records import (Solution, covariance_record, estimated_lighting, material_json, order_warning,
                      texture_confounded)


def solve_unknown_lighting(conf: Conf, capture: Capture, sub, warnings: list[str]):
    """Unknown lighting with a near field: the measured near field is in photo units, the
    estimated lighting (and so the material) in the gauge of mean radiance 1, and their ratio
    per channel is unknown. So the photos less the near field's share (at the last round's
    ratio) are factorized under the distant-only model, and the ratio is then solved with
    that fit's material jointly with the distant lighting (`conf.near_scale_joint`; else the
    weighted least-squares scale of the near-field prediction against what the distant
    lighting leaves unexplained); `conf.near_rounds` rounds, from ratio 0 (the distant-only
    fit). Object hits stay dark here (no one-bounce term under unknown lighting yet). Returns
    what unknown_lighting_distant returns, the prediction including the near field, and
    info["near_field_scale"]."""
    near_vis = sub.vis if sub.vis is not None and sub.vis.near is not None else None
    if near_vis is None:
        return unknown_lighting_distant(conf, capture, sub, warnings)
    distant = dataclasses.replace(sub, vis=near_vis.without_near())
    scale = np.zeros(3)
    share = np.zeros_like(sub.radiance)
    w = sub.fit_weights()
    history = []
    for rnd in range(conf.near_rounds + 1):
        round_warnings: list[str] = []
        corrected = dataclasses.replace(distant, radiance=sub.radiance - share)
        result = unknown_lighting_distant(conf, capture, corrected, round_warnings, final=rnd == conf.near_rounds)
        material, pred = result.material, result.pred
        if rnd == conf.near_rounds:
            break
        spec = material["model"] != "lambert"
        kd = np.broadcast_to(np.asarray(material["kd"], float), sub.radiance.shape)
        ks = np.asarray(material["ks"], float)
        rough, ior = (material["roughness"], material["ior"]) if spec else (None, None)
        unit = near_share(sub, kd, ks, rough, ior, conf.forward)
        if conf.near_scale_joint:
            scale = joint_near_scale(sub, kd, ks, rough, ior, unit, conf.lighting, conf.forward,
                                     FactorizeConf().env_height)
        else:
            resid = sub.radiance - pred
            scale = np.maximum(np.sum(w * resid * unit, axis=0) / np.maximum(np.sum(w * unit * unit, axis=0),
                                                                            1e-300), 0.0)
        share = unit * scale
        history.append(scale.tolist())
    warnings.extend(round_warnings)
    result.info["near_field_scale"] = {"scale": scale.tolist(), "rounds": history,
                                       "meaning": "photo-unit near-field radiance x scale = its radiance in the gauge"}
    return dataclasses.replace(result, pred=result.pred + share)


SCALE_WARNING = ("unknown lighting: the per-channel scale is not determined (gauge: mean lighting radiance 1 in "
                 "every channel; kd and ks carry the light's colour and level)")


def unknown_lighting_distant(conf: Conf, capture: Capture, sub, warnings: list[str], final: bool = True):
    """Unknown lighting: the diffuse order-2 fit and, if the model allows, the factorization
    with a specular lobe; chosen by BIC. Returns the Solution (its env for the re-renders, its
    pred on `sub`). Not `final` (a round
    of the near field's scale, which reads only the fit): no jackknife of the roughness."""
    models, textured = candidates(capture, sub)
    texture_asked = True in textured and False not in textured
    dl = fit_diffuse_lighting(sub, conf.fit, order=conf.diffuse_order, noise=noise_model(conf, sub))
    pred_l = dl.predict(sub.normal)
    n_lambert = 3 * len(dl.columns)
    cands = {}
    w = sub.fit_weights()
    if "lambert" in models:
        cands["lambert"] = (float(np.sum(w * dl.robust[:, None] * (sub.radiance - pred_l) ** 2)), n_lambert)
    fac = None
    if "lambert+beckmann" in models:
        fac_conf = FactorizeConf(lighting=conf.lighting)
        if not final:
            fac_conf = dataclasses.replace(fac_conf, jackknife_groups=0)
        fac, profile = profile_factorize(sub, conf.forward, conf.fit, fac_conf)
        fit = fac.brdf
        pred_s = fac.problem.predict(fit.kd, fit.ks, fit.roughness, fit.ior)
        common = fit.robust if "lambert" not in cands else np.minimum(fit.robust, dl.robust)
        cands["lambert+beckmann"] = (float(np.sum(w * common[:, None] * (sub.radiance - pred_s) ** 2)),
                                     3 * (fac.lighting.identifiable_order + 1) ** 2 + 8)
        if "lambert" in cands:
            cands["lambert"] = (float(np.sum(w * common[:, None] * (sub.radiance - pred_l) ** 2)), n_lambert)
    name, scores = select.choose(cands, 3 * len(sub))
    info = {"selection": {"chosen": name, "criterion": "BIC (unknown noise scale); lighting parameters counted "
                          "as 3 (identifiable order + 1)^2", "bic": scores,
                          "rss": {k: v[0] for k, v in cands.items()},
                          "parameters": {k: v[1] for k, v in cands.items()}}}
    if name == "lambert+beckmann":
        lobe_warnings: list[str] = []
        lobe = unknown_lobe(conf, fac, profile, pred_s, sub, texture_asked, lobe_warnings, info)
        t = lobe_t_statistic(fac.problem, fac.brdf.roughness, fac.brdf.ior, fac.brdf.robust)
        info["selection"]["lobe_t"] = t.tolist()
        ident = lobe.material["identifiable"]
        if ident["ks"] or ident["roughness"] or np.all(t >= conf.fit.lobe_min_t) or "lambert" not in cands:
            warnings.extend(lobe_warnings)
            return lobe
        # The model's lobe is a dielectric's, which reflects every wavelength: one missing from
        # some channel (ks under lobe_min_t of its standard errors there), whose strength and
        # width the data both leave undetermined, is not a detected lobe. BIC's gain from it is
        # light it absorbs (the near field's, or lighting the basis cannot hold), so the model
        # without a lobe is reported, with the evidence.
        info["selection"]["chosen"] = "lambert"
        info["selection"]["overruled"] = {
            "model": "lambert+beckmann", "ks": lobe.material["ks"], "roughness": lobe.material["roughness"],
            "lobe_t": t.tolist(),
            "why": f"ks under {conf.fit.lobe_min_t:g} standard errors in some channel, and neither ks nor roughness "
                   "determined (relative standard errors above estimate.max_rel_se)"}
        warnings.append("a specular lobe improved the fit (BIC) but is missing from some colour channel and neither "
                        "its strength nor its width is determined: lambert reported (estimate.json selection.overruled "
                        "has the lobe)")
    if name == "lambert" or "overruled" in info["selection"]:
        rel_se = dl.sh_se[1:9] / GAUGE_L00
        ident_order = 2 if np.all(rel_se < conf.max_rel_se) else 1 if np.all(rel_se[:3] < conf.max_rel_se) else 0
        kd_ok = bool(np.all(dl.kd_se <= conf.max_rel_se * np.maximum(dl.kd, 1e-12)))
        lw = ["lighting estimated from a diffuse object: orders above 2 cannot be determined (the clamped "
              "cosine's A_l vanish or are < 1 % of A_0 beyond l = 2)", SCALE_WARNING]
        warnings.extend(lw)
        if "overruled" not in info["selection"]:
            warnings.append("no specular reflection detected (lambert chosen): ks is 0 and roughness, ior are not "
                            "determined")
        material = {"model": "lambert", "kd": dl.kd.tolist(), "ks": [0.0, 0.0, 0.0], "roughness": None,
                    "ior": None, "uncertainty": {"kd": dl.kd_se.tolist(), "ks": None, "roughness": None, "ior": None},
                    "identifiable": {"kd": kd_ok, "ks": False, "roughness": False, "ior": False},
                    "scale_known": False}
        lighting = {"sh_order": 2, "sh": dl.sh[:9].tolist(), "sh_se": dl.sh_se[:9].tolist(),
                    "identifiable_order": ident_order, "envmap": "lighting.exr", "estimated": True,
                    "gauge": "mean lighting radiance = 1 per channel (L00 = 2 sqrt(pi))", "warnings": lw}
        image = np.maximum(sh_render_latlong(dl.sh[:9], LIGHTING_EXR_HEIGHT, 2 * LIGHTING_EXR_HEIGHT), 0.0)
        info.update(condition_number=dl.condition, reduced_chi2=dl.reduced_chi2)
        if texture_asked:
            texture_confounded(material, lighting, warnings)
        return Solution(material, lighting, image, forward.Environment.from_latlong(image, conf.forward), pred_l, info)


def unknown_lobe(conf: Conf, fac, profile, pred_s: np.ndarray, sub, texture_asked: bool, warnings: list[str],
                  info: dict):
    """The lambert+beckmann result of `unknown_lighting_distant` from its factorization and
    that fit's predictions on `sub` (`pred_s`)."""
    fit, light = fac.brdf, fac.lighting
    unc = brdf_uncertainty(fac.problem, fit)
    marginal = fac.profile_se["rel_se"]
    lobe_rel = max(conf.unknown_roughness_rel_se, marginal)
    cond_warn = ("roughness's standard error includes "
                 f"{100 * lobe_rel:.2g} % for the lighting's trade with the lobe width (the larger of the systematic "
                 f"floor estimate.unknown_roughness_rel_se and this capture's lighting-marginalized "
                 f"{100 * marginal:.2g} %: the roughness profile's curvature and its jackknife over photo groups); "
                 "those of kd and ks include the lighting's overall level (the lighting's own uncertainty is in "
                 "lighting.json sh_se)")
    material = material_json(conf, ("lambert+beckmann", False), fac.problem, fit, unc, sub, warnings,
                              scale_known=False, level_rel_se=light.l00_rel_se, roughness_floor=lobe_rel,
                              ior_conditional=True)
    if material["identifiable"].get("roughness") and unc.reduced_chi2 > conf.max_unknown_reduced_chi2:
        material["identifiable"]["roughness"] = False
        material["uncertainty"]["roughness"] = None
        warnings.append(f"roughness {fit.roughness:.3g} is not determined under unknown lighting: the recovered "
                        f"lighting does not explain the photos (reduced chi^2 {unc.reduced_chi2:.2f} > "
                        f"{conf.max_unknown_reduced_chi2:g}: light the basis cannot hold, e.g. sharp-edged area "
                        "lights), and the lobe width absorbs the misfit")
    lw = [SCALE_WARNING]
    if light.identifiable_order < conf.lighting.sh_order:
        lw.append(order_warning(light.identifiable_order))
    warnings.extend(lw + [cond_warn])
    lighting, image = estimated_lighting(conf, light, light.identifiable_order, lw,
                                          gauge="mean lighting radiance = 1 per channel")
    info.update(condition_number=unc.condition, reduced_chi2=unc.reduced_chi2,
                covariance=covariance_record(unc), roughness_profile=profile, regularization=light.lam.tolist(),
                roughness_marginal=fac.profile_se)
    if not material["identifiable"]["ks"] and lighting["identifiable_order"] > 2:
        # Orders above 2 are seen only through the lobe; an undetermined lobe cannot carry them.
        lighting["identifiable_order"] = 2
        msg = ("lighting above order 2 is not determined: only the specular lobe sees it, and the lobe is not "
               "determined (ks)")
        lighting["warnings"].append(msg)
        warnings.append(msg)
    if texture_asked:
        texture_confounded(material, lighting, warnings)
    return Solution(material, lighting, image, fac.env, pred_s, info)
