"""Known lighting -> the BRDF: the candidates fitted and one chosen by held-out photos, the
photos aligned to the fit by sub-pixel shifts where the data support it, the checks of the
fit against a denser quadrature and a registration shift, and the texture pass."""

from __future__ import annotations

import copy
import dataclasses
import time
from pathlib import Path

import numpy as np

from core.capture import Capture
from core.errors import CaptureError
from core.inverse import align, forward, select, texture
from core.inverse.brdf_fit import BrdfProblem, fit_brdf
from core.inverse.uncertainty import brdf_uncertainty, normal_groups
from core.reflect.sh import sh_project_latlong

from .conf import Conf
from .inputs import candidates, fit_height, linear_loader, noise_model, pixel_normal_step
from .records import Solution, Timings, covariance_record, material_json
from .texels import texture_pass


def align_photos(conf: Conf, load, names: list[str], problem: BrdfProblem, fit, warnings: list[str]):
    """Sub-pixel shifts of the photos to the fit (Conf.align_*, core.inverse.align), the
    photos read by `load` (inputs.linear_loader): returns (record, alignment), alignment None
    when the photos are not shifted, else (aligned samples, shifts (P, 2), their nuisance
    columns). Leaves `problem` as it found it."""
    s = problem.samples
    try:
        patches = align.Patches.read(s.pixel, s.photo, load)
    except CaptureError as exc:
        warnings.append(f"alignment skipped: {exc}")
        return {"applied": False, "reason": f"a linearized photo could not be read: {exc}"}, None
    base = patches.value(np.zeros((len(s), 2))).astype(np.float64)
    n_photos = len(names)
    alpha, ior = (fit.roughness, fit.ior) if fit.model != "lambert" else (None, None)
    kd, ks = fit.kd, fit.ks
    w = problem.w0 * fit.robust[:, None] * patches.ok[:, None]  # only alignable samples place the shifts
    shift = np.zeros((n_photos, 2))
    rounds = []
    cur = s
    try:
        for it in range(conf.align_iterations):
            problem.samples = cur
            resid = cur.radiance - problem.predict(kd, ks, alpha, ior)
            grad = patches.gradient(-shift[s.photo])
            if it == 0:
                test = align.shift_test(resid, w, grad, s.photo, n_photos, normal_groups(s.normal, 16) % 2,
                                        conf.align_min_t)
                tested = {"t": {names[p]: float(test.t[p]) for p in range(n_photos)},
                          "cv_gain": {names[p]: float(test.cv_gain[p]) for p in range(n_photos)},
                          "predicts": test.predicts,
                          "rule": f"the capture is aligned when the photos' shifts fitted on either half of the "
                                  f"surface (alternate normal regions) lower the other half's residuals, summed "
                                  f"over the photos (cv_gain); then every photo whose shift exceeds "
                                  f"{conf.align_min_t:g} standard errors is shifted"}
                use, probing = test.use, False
                if not use.any():
                    why = ("no photo's shift exceeds the significance bar" if test.predicts else
                           "the shifts do not predict across the surface (summed cross-validation gain "
                           f"{float(np.sum(test.cv_gain)):.3g} <= 0): they would stand in for a misfit")
                    use = np.isfinite(test.t) & (test.t > conf.align_min_t)
                    if test.predicts or not use.any():
                        return {"applied": False, "reason": why, "test": tested}, None
                    # Significant shifts that do not predict: not applied, but the fit's sensitivity
                    # to them is measured (registration_systematic).
                    probing = True
                step = test.step
            else:
                step = align.shift_step(resid, w, grad, s.photo, n_photos)
            ok = use & np.all(np.isfinite(step.se), axis=1)
            rounds.append({"step_px": step.shift.tolist(), "se_px": np.where(np.isfinite(step.se), step.se,
                                                                             None).tolist()})
            shift[ok] += step.shift[ok]
            cur = align.shifted(s, patches, base, shift)
            problem.samples = cur
            kd, ks, _, _ = problem.solve(alpha, ior, fit.robust)
            if not np.any(np.abs(step.shift[ok]) > conf.align_tol_px):
                break
    finally:
        problem.samples = s
    far = np.linalg.norm(shift, axis=1) > conf.align_max_px
    if far.any():
        warnings.append(f"alignment: photos {', '.join(names[p] for p in np.flatnonzero(far))} would shift by "
                        f"{', '.join(f'{np.linalg.norm(shift[p]):.2f}' for p in np.flatnonzero(far))} px "
                        f"(> {conf.align_max_px:g}); left unshifted: check their registration")
        shift[far] = 0.0
        cur = align.shifted(s, patches, base, shift)
    if probing:  # the probe needs the shifted samples only, not the shifts' nuisance columns
        return ({"applied": False, "reason": why + "; the significant shifts were applied to a copy of the samples "
                 "only, to measure the fit's sensitivity to them (registration_systematic)", "test": tested,
                 "probe_shift_px": {names[p]: shift[p].tolist() for p in range(n_photos)}}, (cur, shift, None))
    cols = align.shift_columns(patches.gradient(-shift[s.photo]) * patches.ok[:, None, None], s.photo,
                               np.unique(s.photo))
    record = {"applied": True, "test": tested, "shift_px": {names[p]: shift[p].tolist() for p in range(n_photos)},
              "left_unshifted": [names[p] for p in np.flatnonzero(far)], "rounds": rounds,
              "method": "per-photo image shift (row, col) fitted to the residuals by the photo's gradient, "
                        "samples re-read at pixel - shift, the linear parameters re-solved each round, then the "
                        "fit redone from its roughness and ior; the shifts marginalized in the error bars"}
    return record, (cur, shift, cols)


def known_lighting_fit(conf: Conf, capture: Capture, env: forward.Environment, samples, warnings: list[str]):
    """Fit every candidate on the subsample, choose by BIC, and compute error bars."""
    models, textured = candidates(capture, samples)
    noise = noise_model(conf, samples)
    fits = {}
    for tex in textured:
        if tex:
            texel = texture.texel_index(samples.uv, conf.texture_size)
            ok = texel >= 0
            texel = np.where(ok, texel, 0)
            n_texels = conf.texture_size ** 2
        else:
            texel, n_texels = np.zeros(len(samples), np.int64), 1
        problem = BrdfProblem(env, samples, texel, n_texels, conf.forward, noise)
        for model in models:
            t0 = time.perf_counter()
            fit = fit_brdf(problem, model, conf.fit)
            fits[(model, tex)] = (problem, fit, time.perf_counter() - t0)
    # Compare every candidate with the same robust weights (those of the richest fit).
    richest = max(fits, key=lambda k: (k[0] == "lambert+beckmann", k[1]))
    common = fits[richest][1].robust
    common_w = fits[richest][1].weights
    cands = {}
    for (model, tex), (problem, fit, _) in fits.items():
        problem.w0 = common_w
        alpha = None if model == "lambert" else fit.roughness
        ior = None if model == "lambert" else fit.ior
        pred = problem.predict(fit.kd, fit.ks, alpha, ior)
        rss = float(np.sum(problem.w0 * common[:, None] * (samples.radiance - pred) ** 2))
        k = select.MODEL_PARAMETERS[model] + 3 * int(np.sum(np.bincount(problem.texel, minlength=problem.n_texels) > 0))
        cands[f"{model}{' textured' if tex else ''}"] = (rss, k)
    _, scores = select.choose(cands, 3 * len(samples))
    uncs, cv = {}, {}
    for (model, tex), (problem, fit, _) in fits.items():
        label = f"{model}{' textured' if tex else ''}"
        problem.w0 = common_w
        uncs[label] = brdf_uncertainty(problem, fit, cv_weights=common)
        cv[label] = uncs[label].cv_rss
    many = len(np.unique(samples.photo)) >= 3
    if all(np.isfinite(v) for v in cv.values()) and many:
        name = min(cv, key=cv.get)
        criterion = ("held-out photos: each photo predicted from the fit without it (one Gauss-Newton step), "
                     "weighted RSS with common robust weights; BIC recorded beside it")
    else:
        name = min(scores, key=scores.get)
        # A textured lambert fit has no shared parameter to carry a held-out photo's prediction.
        why = ("fewer than 3 photos" if not many else "no held-out prediction for "
               + ", ".join(k for k, v in cv.items() if not np.isfinite(v)))
        criterion = f"BIC (unknown noise scale), n = 3 x fit samples, common robust weights ({why})"
    key = next(k for k in fits if f"{k[0]}{' textured' if k[1] else ''}" == name)
    problem, fit, seconds = fits[key]
    unc = uncs[name]
    evidence = {"criterion": criterion, "chosen": name, "held_out_rss": {k: (v if np.isfinite(v) else None)
                                                                          for k, v in cv.items()},
                "bic": scores, "rss": {k: v[0] for k, v in cands.items()},
                "parameters": {k: v[1] for k, v in cands.items()},
                "fit_seconds": {f"{m}{' textured' if t else ''}": s for (m, t), (_, _, s) in fits.items()}}
    return key, problem, fit, unc, evidence


def object_bounce(conf: Conf, capture: Capture, env: forward.Environment, samples):
    """`samples` with the object's own radiance in the near-field directions that hit it: the
    radiance of a homogeneous lambert+beckmann fit (lambert if that is the only model), under
    known lighting, `conf.bounce_rounds` times. Unchanged when no direction hits the object."""
    vis = samples.vis
    if vis is None or vis.near is None or not vis.near.has_object:
        return samples
    models, _ = candidates(capture, samples)
    model = "lambert+beckmann" if "lambert+beckmann" in models else "lambert"
    for _ in range(conf.bounce_rounds):
        problem = BrdfProblem(env, samples, np.zeros(len(samples), np.int64), 1, conf.forward)
        fit = fit_brdf(problem, model, conf.fit)
        spec = model != "lambert"
        values = forward.object_radiance(env, samples.vis, fit.kd[0], fit.ks, fit.roughness if spec else None,
                                         fit.ior if spec else None, conf.forward)
        samples = dataclasses.replace(samples, vis=dataclasses.replace(
            samples.vis, near=samples.vis.near.with_object_radiance(values)))
    return samples


def quadrature_systematic(conf: Conf, problem: BrdfProblem, fit) -> dict | None:
    """The fit's sensitivity to the lobe quadrature: the same fit with a dense node set
    (`conf.check_lobe`) on a subsample (`conf.check_samples`), started at the result
    (bench/README.md, "estimate", measures the roughness against the node count). The check
    runs without robust
    reweighting, so the difference holds the quadrature error, the robust weights' effect
    and the subsample's noise (conservative); it is returned per parameter and added in
    quadrature to the statistical standard errors; None for lambert, and for a lobe the
    fit found undetermined (BrdfFit.lobe_determined: its roughness is flagged, and the
    check would only measure the noise it was fitted to). Textured: the subsample is whole
    texels (`whole_texels`) and the difference is against the same subsample's fit with the
    fit's quadrature: a regular subsample leaves about one sample per texel, so its difference
    is the subsample's noise with the albedos free and flags everything (bench/README.md,
    "estimate", the textured fit's identifiability)."""
    if fit.model == "lambert" or conf.check_lobe is None or not fit.lobe_determined:
        return None
    fconf = dataclasses.replace(problem.fconf, lobe_radial=conf.check_lobe[0], lobe_azimuth=conf.check_lobe[1])
    textured = problem.n_texels > 1
    if textured:
        idx = whole_texels(problem.texel, conf.check_samples, conf.seed)
    else:
        idx = np.arange(0, len(problem.samples), max(1, len(problem.samples) // max(conf.check_samples, 1)))
    fit_conf = dataclasses.replace(conf.fit, irls_iterations=0)

    def refit(fc):
        p = BrdfProblem(problem.env, problem.samples.subset(idx), problem.texel[idx], problem.n_texels, fc)
        p.w0 = problem.w0[idx]  # the same (noise-model) weights: only the quadrature differs
        return fit_brdf(p, fit.model, fit_conf, start=(fit.roughness, fit.ior))

    alt = refit(fconf)
    # Textured: the subsample's own fit with the fit's quadrature is the reference (paired), since
    # its texels' albedos are free and their noise would otherwise be the difference.
    ref = refit(problem.fconf) if textured else fit
    return {"check_lobe": list(conf.check_lobe),
            **fit_difference(alt, ref, problem.texel[idx] if textured else problem.texel, problem.n_texels)}


def fit_difference(alt, ref, texel: np.ndarray, n_texels: int) -> dict:
    """|alt - ref| of two BrdfFits: kd's sample-weighted mean over the texels (`texel`, (N,)), ks,
    and, with a lobe, roughness and ior: a systematic error term (quadrature_systematic,
    registration_systematic)."""
    counts = np.bincount(texel, minlength=n_texels)
    w = counts / max(counts.sum(), 1)
    out = {"kd": np.abs((alt.kd - ref.kd) * w[:, None]).sum(0), "ks": np.abs(alt.ks - ref.ks)}
    if ref.model != "lambert":
        out.update(roughness=abs(alt.roughness - ref.roughness), ior=abs(alt.ior - ref.ior))
    return out


def with_systematic(systematic: dict | None, extra: dict | None) -> dict | None:
    """Two systematic terms (kd, ks, roughness, ior) in quadrature; either may be None."""
    if systematic is None or extra is None:
        return systematic if extra is None else extra
    return {k: (np.hypot(v, extra[k]) if k in extra else v) for k, v in systematic.items()}


def registration_systematic(conf: Conf, problem: BrdfProblem, fit, shifted) -> dict:
    """The fit's sensitivity to photo shifts that are significant but were not applied (they do
    not predict across the surface, align.shift_test): the same fit on the samples re-read with
    them (`shifted`, from align_photos), started at the result; the absolute differences of kd
    (mean), ks, roughness and ior, added in quadrature to the error bars like the quadrature
    check (bench/README.md, "estimate", photometric alignment, measures it)."""
    saved = problem.samples, problem.w0
    try:
        problem.samples = shifted
        start = None if fit.model == "lambert" else (fit.roughness, fit.ior)
        alt = fit_brdf(problem, fit.model, conf.fit, start=start, start_halfwidth=0.0)
    finally:
        problem.samples, problem.w0 = saved
    return fit_difference(alt, fit, problem.texel, problem.n_texels)


def whole_texels(texel: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Sorted indices of all the samples of texels drawn at random until they hold >= n samples
    (or all): a subsample on which every drawn texel's albedo is as well determined as in the
    whole, where every n-th sample would leave about one per texel and the albedos free."""
    order = np.random.default_rng(seed).permutation(np.unique(texel))
    counts = np.bincount(texel, minlength=int(texel.max()) + 1)[order]
    keep = order[:int(np.searchsorted(np.cumsum(counts), n)) + 1]
    return np.flatnonzero(np.isin(texel, keep))




def solve_known_lighting(conf: Conf, capture: Capture, image: np.ndarray, sub, samples_all, photo_names: list[str],
                         out_dir: Path, warnings: list[str], clock: Timings) -> Solution:
    """Known lighting -> the BRDF: the candidates fitted and one chosen
    (`known_lighting_fit`), each photo aligned to the fit when the data support it
    (`align_photos`), the quadrature and registration checks, the texture pass for a
    textured choice, and the records. `image` is the known lighting map (lat-long)."""
    maps = out_dir / "gather" / "maps"
    info: dict = {}
    with clock("prepare_lighting"):
        env = forward.Environment.from_latlong(fit_height(image, conf.map_height), conf.forward)
        if sub.vis is not None:
            env = env.with_visibility(sub.vis)
    with clock("object_bounce"):
        sub = object_bounce(conf, capture, env, sub)
    with clock("fit"):
        key, problem, fit, unc, evidence = known_lighting_fit(conf, capture, env, sub, warnings)
    textured = key[1]
    registration = None
    if conf.align_photos and sub.pixel is not None and (out_dir / "linear").is_dir():
        with clock("align"):
            load = linear_loader(out_dir / "linear", photo_names, maps)
            info["photo_alignment"], aligned = align_photos(conf, load, photo_names, problem, fit, warnings)
            if aligned is not None and not info["photo_alignment"]["applied"]:
                registration = registration_systematic(conf, problem, fit, aligned[0])
                info["registration_systematic"] = {k: np.asarray(v).tolist() for k, v in registration.items()}
                aligned = None
            if aligned is not None:
                sub, shift, cols = aligned
                problem.samples = sub
                fit = fit_brdf(problem, fit.model, conf.fit, start=None if fit.model == "lambert"
                               else (fit.roughness, fit.ior), start_halfwidth=0.0)
                unc = brdf_uncertainty(problem, fit, nuisance=cols)
                if textured:  # only the texture pass reads the other samples
                    samples_all = align.resample(samples_all, shift, load)
    with clock("quadrature_check"):
        quad = quadrature_systematic(conf, problem, fit)
        systematic = with_systematic(quad, registration)
    texel_counts = None
    if textured:
        with clock("texture_pass"):
            fit, unc, texel_counts, tex_size, info["texture_resolution"] = texture_pass(
                conf, env, samples_all, problem, fit, unc, maps, photo_names)
    material = material_json(conf, key, problem, fit, unc, sub, warnings, scale_known=True,
                             systematic=systematic, normal_step=pixel_normal_step(maps), counts=texel_counts)
    if quad is not None:
        info["quadrature_systematic"] = {k: np.asarray(v).tolist() for k, v in quad.items()}
    kd_image = None
    pred_problem = problem
    if textured:
        kd_image, filled = texture.texture_image(fit.kd, texel_counts, tex_size, conf.min_texel_samples,
                                                 unc.kd_se, conf.max_rel_se)
        if filled:
            warnings.append(f"kd.exr: {filled} of {tex_size ** 2} texels had fewer than "
                            f"{conf.min_texel_samples} samples or a relative standard error above "
                            f"{conf.max_rel_se:g}, and hold the mean albedo (alpha 0 there)")
        if tex_size ** 2 != problem.n_texels:
            # fit.kd is on kd.exr's grid now, which held-out photos may have chosen finer or coarser.
            pred_problem = copy.copy(problem)
            pred_problem.texel = np.maximum(texture.texel_index(sub.uv, tex_size), 0)
            pred_problem.n_texels = tex_size ** 2
    pred = pred_problem.predict(fit.kd, fit.ks, None if fit.model == "lambert" else fit.roughness,
                                None if fit.model == "lambert" else fit.ior)
    sh = sh_project_latlong(image, conf.sh_order)
    lighting = {"sh_order": conf.sh_order, "sh": sh.tolist(), "identifiable_order": conf.sh_order,
                "envmap": "lighting.exr", "estimated": False, "warnings": []}
    info.update(selection=evidence, condition_number=unc.condition, reduced_chi2=unc.reduced_chi2,
                covariance=covariance_record(unc), evaluations=fit.evaluations)
    return Solution(material, lighting, image, env, pred, info, sub, samples_all, kd_image)
