"""Known material ([material] known) -> the lighting alone, in the material's units."""

from __future__ import annotations


import numpy as np

from core.capture import Capture
from core.inverse.brdf_fit import BrdfProblem, robust_weights
from core.inverse.factorize import FactorizeConf, estimated_environment
from core.inverse.lighting_fit import fit_lighting

from .conf import Conf
from .records import Solution, estimated_lighting, order_warning


def solve_known_material(conf: Conf, capture: Capture, sub, warnings: list[str]):
    """Known BRDF -> lighting ([material] known, capture.known_values): the lighting in
    the angular basis by Tikhonov-regularized non-negative least squares with GCV
    (lighting_fit.fit_lighting, the factorization's lighting step), with two Cauchy
    reweightings, and its SH orders reported where the data determine them (the BRDF is the
    filter: a Lambertian material passes orders <= 2). In the material's units, so the scale
    is known. Returns what solve_unknown_lighting does."""
    given = capture.known_values
    kd = np.asarray(given["kd"])
    ks = np.asarray(given["ks"])
    alpha, ior = given["roughness"], given["ior"]
    env_height = FactorizeConf().env_height
    robust = np.ones(len(sub))
    w0 = sub.fit_weights()
    for it in range(3):
        light = fit_lighting(sub, np.broadcast_to(kd, (len(sub), 3)), ks, alpha, ior, robust, conf.lighting,
                             conf.forward, env_height)
        env = estimated_environment(light.radiance, env_height, conf.forward, sub)
        pred = BrdfProblem(env, sub, np.zeros(len(sub), np.int64), 1, conf.forward).predict(kd[None], ks, alpha, ior)
        if it < 2:
            robust = robust_weights(sub.radiance - pred, w0, conf.fit.robust_k)
    order = light.identifiable_order
    lw = []
    if given["model"] == "lambert":
        order = min(order, 2)
        lw.append("lighting estimated from a diffuse object: orders above 2 cannot be determined (the clamped "
                  "cosine's A_l vanish or are < 1 % of A_0 beyond l = 2)")
    elif order < conf.lighting.sh_order:
        lw.append(order_warning(order))
    warnings.extend(lw)
    rel = capture.known_material.relative_to(capture.root).as_posix()
    none = {"kd": None, "ks": None, "roughness": None, "ior": None}
    material = {**{k: given[k] for k in ("model", "kd", "ks", "roughness", "ior")}, "uncertainty": none,
                "identifiable": {"kd": True, "ks": given["model"] != "lambert",
                                 "roughness": given["model"] != "lambert", "ior": given["model"] != "lambert"},
                "scale_known": True, "given": rel}
    warnings.append(f"the material is given ([material] known = {rel}), not measured: only the lighting is "
                    "estimated, in the material's units")
    lighting, image = estimated_lighting(conf, light, order, lw)
    n_basis = light.radiance.shape[0] * light.radiance.shape[1]
    red = float(np.sum(w0 * robust[:, None] * (sub.radiance - pred) ** 2)) / max(3 * len(sub) - 3 * n_basis, 1)
    info = {"selection": {"chosen": given["model"], "criterion": f"given: [material] known = {rel}"},
            "reduced_chi2": red, "regularization": light.lam.tolist()}
    return Solution(material, lighting, image, env, pred, info)
