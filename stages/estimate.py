"""Stage estimate: material and lighting, with error bars, from OUT/gather/samples.npz.

Which inverse problem is solved follows from the capture:
- known lighting ([lighting] envmap, or probe -> OUT/calib/probe.exr): the BRDF by
  variable projection (core.inverse.brdf_fit), for each candidate model
  (lambert, lambert+beckmann) and texture (homogeneous, per texel) that
  capture.toml [material] allows, chosen by held-out photos (each photo predicted
  from the fit without it; BIC, core.inverse.select, with fewer than 3 photos);
  error bars: the larger of Gauss-Newton and jackknife (photos, surface regions),
  plus a dense-quadrature check and the roughness profile (see quadrature_systematic,
  roughness_profile_spread), and a radiometric floor on kd and ks; then each photo is
  aligned to the chosen fit by a sub-pixel shift and the fit redone on the re-read
  samples (`_align_photos`, core.inverse.align; the shifts marginalized in the error
  bars) when some shift is significant; a chosen texture's
  texels are then solved again from more of the gathered samples with the specular
  parameters held, at the kd.exr resolution held-out photos choose (`_texture_pass`);
- known material ([material] known, an extension of CAPTURE.md), unknown lighting: the
  lighting alone, in the angular basis with GCV (`_known_material`), in the material's units;
- unknown lighting: the Lambertian fit of the albedo and the lighting (even orders to
  `diffuse_order`, orders <= 2 reported; core.inverse.lighting_fit) against the
  factorization with a Beckmann lobe (core.inverse.factorize: the roughness profile
  by GCV, then alternating BRDF and lighting fits), chosen by BIC; both up to one scale
  per channel. A texture asked for under unknown lighting is flagged (confounded).
Fit weights come from the photos' noise model at the prediction when the SNR is low
(`model_variance`, core.inverse.samples.NoiseModel).

Outputs: OUT/material.json, OUT/lighting.json, OUT/lighting.exr (CAPTURE.md),
OUT/kd.exr for textured objects, OUT/estimate/estimate.json (record, selection
evidence, covariance, condition numbers, residuals, timings) and
OUT/estimate/render/<view>.exr, each view re-rendered from gather/maps/<view>.npz
through the fit's forward model, occluded by the maps' per-pixel visibility (vis_index,
visibility over vis_dirs) when gather wrote it, else unoccluded (with a warning).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from core.capture import Capture
from core.errors import CaptureError
from core.files import write_exr, write_json
from core.inverse import align, forward, select, texture
from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfFitConf, BrdfProblem, best_ior, fit_brdf, lobe_t_statistic, robust_weights
from core.inverse.factorize import FactorizeConf, estimated_environment, profile_factorize
from core.inverse.lighting_fit import GAUGE_L00, LightingFitConf, fit_diffuse_lighting, fit_lighting, near_share
from core.inverse.samples import NoiseModel, load_samples, read_near_field, stratified_subset
from core.inverse.uncertainty import brdf_uncertainty, combine_larger, normal_groups
from core.reflect.latlong import load_envmap, upsample_latlong
from core.reflect.microfacet import fresnel_dielectric
from core.reflect.sh import sh_project_latlong, sh_render_latlong
from core.stage import StageResult, fingerprint, log, up_to_date, write_record

LIGHTING_EXR_HEIGHT = 64
"""Rows of an estimated lighting.exr (the estimate's basis repeated up to it, or the SH
rendered at it)."""


@dataclass(frozen=True)
class Conf:
    """Options of the estimate stage."""

    max_fit_samples: int = 8000
    """Samples (stratified over photos) the nonlinear fit runs on; more only narrows error bars."""
    align_photos: bool = True
    """Known lighting: after the fit, align each photo to it by a sub-pixel image shift
    (core.inverse.align), read the samples again there and refit, the shifts'
    uncertainty marginalized into the error bars; applied when the shifts predict across
    the surface, to the photos whose shift is significant (align.shift_test). fixtures/default
    with COLMAP poses (rotation 0.056 deg median, 0.1-0.25 px on the object), 9 of 12 photos
    shifted: ks 6.7 -> 4.2 % off, ior -1.5 -> -0.96 %, roughness 0.39 -> 0.17 %, kd 0.20 %
    (all targets met; ks was the miss); on poses 1e-5 rad apart (another register run) ks 4.5 %.
    Truth poses: default 3 photos shifted (v04 by -0.3 px in rows, a consistent offset of that
    rendered photo or a misfit the test could not tell apart; not traced): ks 2.3 -> 2.0 %,
    ior -0.71 -> -0.62 %, roughness 0.42 -> 0.34 %; textured and bracket not aligned (their
    shifts do not predict across the surface: summed gains -0.089, -0.006), glossy_known,
    few_views, low_snr no significant shift: all five identical to no alignment. Costs one
    read of the photos, 1-4 linear re-solves, a started refit and the error bars again (3-4 s
    on fixtures/default beside a 7 s fit, 2 loaded cores)."""
    align_iterations: int = 4
    """Shift-and-re-solve rounds at most (the image gradient's noise attenuates each step)."""
    align_min_t: float = 3.0
    """Alignment is applied only when some photo's first shift exceeds this many of its standard errors."""
    align_tol_px: float = 0.02
    """Rounds stop when no photo's shift changes by more than this (pixels)."""
    align_max_px: float = 1.0
    """A photo whose shift exceeds this is left unshifted, with a warning: its registration is
    off by more than a sub-pixel correction should mend (and the patches hold 1 px)."""
    map_height: int = 256
    """Rows the known lighting map is downsampled to before the forward model (halving H while
    above): the finest level of the lobe nodes' prefiltered lookups, so it costs memory, not time."""
    sh_order: int = 8
    """Order of the SH coefficients written to lighting.json for known lighting."""
    texture_size: int = 32
    """Texels per side of the joint fit's albedo grid for textured objects (and of kd.exr when
    fewer than 3 photos leave no held-out choice)."""
    texture_sizes: tuple[int, ...] = (8, 16, 32, 64)
    """kd.exr resolutions the texture pass chooses among by held-out photos: finer resolves more
    of the texture, coarser averages more samples per texel."""
    texture_models: tuple[str, ...] = ("box", "affine")
    """In-texel albedo models (texture.TEXEL_MODELS) the texture pass chooses among by held-out
    photos at kd.exr's resolution (chosen first, by the box model: kd.exr holds one value per
    texel): box, the samples' weighted mean, or affine, plus slopes along u and v, whose
    intercept is the texel's area average however the samples crowd inside it (a texel seen
    obliquely or half hidden). Measured with the real samples of fixtures/textured (truth poses)
    and their noise, on its texture shifted off the texel grid by (5, 3) and (11, 6) texture
    pixels and blurred as its photos are (Gaussian, 1 texture pixel: the best fit to their
    residuals): the box gave 1.55 and 1.63 % median per-texel error at the chosen 64 x 64, the
    affine 1.14 and 0.99 % (held-out RSS 16 % lower); at a fixed 32 x 32, 3.5 and 2.8 % against
    1.4 and 1.3 % (the box's robust weights keep each texel's majority patch). On
    fixtures/textured itself, whose patch edges all lie on texel borders, held-out photos keep
    the box (32 x 32 box 7.71e6 vs affine 7.83e6; 1.32 vs 1.89 %): the affine's slopes follow
    the blur across those borders, which the box's robust weights reject (bench texture_models)."""
    texture_footprint: bool = True
    """The texture pass may average each sample's texel regressors over its pixel's footprint on
    the surface (texture.texel_matrix, d uv / d pixel from gather's uv maps), so that pixels
    across a texel border see both albedos: the resolution and the in-texel model are chosen
    with footprints, then held-out photos choose between them and the pixel centres' uvs at
    that model (False: centres only). Footprints resolve a texture's edges but couple the
    texels, which costs variance when the texels are small (bench texture_models, the truth
    texture blurred and averaged over the same footprints): median per-texel error, footprint
    against centre, on fixtures/textured 0.92 against 1.33 % (32 box), the texture moved off
    the texel grid by (5, 3) and (11, 6) texture pixels 1.18 / 1.13 against 1.15 / 0.95 %
    (64 affine)."""
    min_texel_samples: int = 3
    """Texels with fewer samples take the mean albedo."""
    texture_samples_per_texel: int = 64
    """After the joint fit (on max_fit_samples, ~8 per texel), each texel's albedo is solved again
    with the specular parameters held, from up to this many of all the gathered samples on it
    (texture.texel_albedos), at a cost bounded by the texels (<= 65 k samples at 32 x 32).
    fixtures/textured (truth poses, before texture_footprint): median per-texel kd error 1.49 %
    without the pass, 1.32 % at 64, 1.22 % at 128, 1.18 % with all 135 k samples (0.92 % at 64
    with footprints); the error falls as 1/sqrt(samples) per texel
    (3.2 % under 50 samples, 0.6 % over 200). The box fit's reduced chi^2 (~58) is the texture
    inside the texels, not photo noise: against the truth texture at the gathered uvs the
    residuals are the noise's (MAD 0.8-1.1 sigma) more than 2 texture pixels from a patch edge,
    and within 1 pixel of one 23-28 % exceed 4 sigma (the photos' blur, ~1 texture pixel);
    removing the lobe shifts them by up to 0.7 % only where it is over 10 % of the radiance (1 %
    of the samples). The pass's cost is the forward model per sample (irradiance and the lobe at
    two roughnesses), so 64 keeps it bounded for 2 M-sample captures."""
    diffuse_order: int = 8
    """Highest SH order of the Lambertian unknown-lighting fit (l <= 1 and even l; only
    orders <= 2 are reported: the higher ones keep a sun's irradiance from biasing kd and
    the model choice, not to be read as lighting)."""
    radiometric_rel_se: float = 0.005
    """Relative standard uncertainty of the photo units and of the known lighting's scale
    together, a floor added in quadrature to kd's and ks's standard errors when the scale is
    known (a type-B uncertainty, no fit can see it: it scales every sample alike). The
    tests hold linearize within 1 % per pixel of the simulated camera's radiance, and the
    gathered radiance of fixtures/default is 0.36 % above Mitsuba's truth (kd +0.2-0.3 %,
    where the statistical errors alone were 0.03-0.15 %); a real capture's calibration
    (calib colour, flatfield, the map's own scale) is rarely better."""
    model_variance: bool = True
    """Weight the known-lighting fit and the Lambertian unknown-lighting fit by the photos'
    noise model at their prediction, not at the measured radiance
    (core.inverse.samples.NoiseModel: removes a low-SNR bias), when the samples' median
    relative variance exceeds `model_variance_min_rel`."""
    model_variance_min_rel: float = 1e-3
    """The bias of measured-variance weights is about the relative variance (-4 to -5 % on
    fixtures/low_snr, median 0.067); below 1e-3 (0.1 %, a fifth of the radiometric floor) the
    linear noise model's scatter costs more than it removes (fixtures/textured, 5.7e-4:
    per-texel kd 1.5 % with measured weights, 2.2 % with the model's)."""
    max_rel_se: float = 0.1
    """A parameter whose relative standard error exceeds this is reported as not identifiable."""
    max_rel_se_ior: float = 0.05
    """ior is reported only with a relative standard error below this (issue 7's 5 % target)."""
    max_ks_ior_corr: float = 0.995
    """ior is not identifiable when |corr(ks_c, ior)| exceeds this (only ks x F0(ior) is measured)."""
    min_lobe_over_pixel: float = 3.0
    """Roughness is reported only if it exceeds this many times the median change of the
    surface normal across one pixel (gather/maps). Within a pixel's footprint the normals
    spread, which widens the observed lobe: slope variances add, as in Toksvig's filtering
    of normal maps; measured on a roughness-0.02 sphere at 0.0143 rad per pixel, the fit
    gave 0.0283, i.e. alpha_fit^2 = alpha^2 + 2 step^2 (9 of its standard errors off). At 3
    steps that widening is 12 % of the fitted value, flagged; above, the same widening
    (alpha_fit - sqrt(alpha_fit^2 - 2 step^2)) is added in quadrature to the standard
    error."""
    min_grazing_deg: float = 60.0
    """ior is determined only if some view is at least this far from the normal."""
    held_ior: float = 1.5
    """The ior reported where the photos do not determine it (a typical dielectric: glass 1.5,
    plastics and varnishes 1.45-1.6). Only ks x F0(ior) is measured then, so ks is reported as
    that product over F0 at this ior, with its standard error at the ior held."""
    max_ks: float = 1.0
    """With the photo units known, ks at the held ior may not exceed this (a specular albedo
    above 1 reflects more than arrives); the held ior is raised until it does not."""
    near_field: bool = True
    """Light the samples by gather's near field too (core.inverse.forward.NearField): the
    radiance the photos measured on the context surfaces an occluded direction hits, and the
    object's own (one bounce) where it hits the object. False is the distant-only model, in
    which an occluded direction is dark (bench/README.md "Near-field light" compares them)."""
    bounce_rounds: int = 1
    """Where occluded directions hit the object itself: fits whose radiance fills those
    directions before the final fit (each starts from the previous one's object radiance)."""
    near_rounds: int = 1
    """Unknown lighting: rounds of the near field's scale into the lighting's gauge (the
    measured near field is in photo units, the estimated lighting in its gauge), each a
    factorization of the photos less the near field's share at the last round's scale."""
    render: bool = True
    """Re-render every view from gather/maps for the report."""
    check_lobe: tuple[int, int] | None = (10, 16)
    """Lobe nodes of the second quadrature whose fit's difference is the systematic error term
    (see `quadrature_systematic`); None skips it."""
    min_lobe_over_basis: float = 1.5
    """Unknown lighting: roughness (radians of slope) below this many lighting-basis pixels is flagged."""
    unknown_roughness_rel_se: float = 0.085
    """Unknown lighting: the least relative standard error of roughness, a systematic floor
    for the lobe width's trade with the lighting basis's blockiness (the RMS error of the
    profile's roughness over synthetic spheres under sunset, courtyard and forest, bench/README.md
    "Unknown lighting over more maps and roughnesses"). The reported SE is the larger of it and
    the factorization's lighting-marginalized SE (profile_se: the profile's curvature and its
    jackknife over photo groups), which exceeds it where the capture's views move the lobe
    width more (bench/README.md "unknown_lobe"); added in quadrature to the fit's own SE."""
    max_unknown_reduced_chi2: float = 2.0
    """Unknown lighting: a factorization whose reduced chi^2 exceeds this leaves roughness (and
    ior) not determined: the lighting basis does not hold the light, and the lobe width absorbs
    the misfit. The synthetic spheres above under studio (sharp-edged area lights): reduced
    chi^2 2.2-3.3, roughness -3 to -26 % at 0.35-0.7; under sunset, courtyard, forest 0.85-1.05;
    fixtures/glossy_unknown (Mitsuba) 1.42."""
    check_samples: int = 1200
    """Samples (every k-th of the fit's) of the dense-quadrature check."""
    render_lobe: tuple[int, int] = (4, 6)
    """Lobe nodes (radial, azimuth) for the re-renders (cheaper than the fit's)."""
    render_max_pixels: int = 1_000_000
    """A view larger than this is re-rendered on every s-th pixel in rows and columns (s the
    smallest making it fit), each value held over its s x s block in the full-size EXR: the
    report shows views at most 360 px wide, and a 6 MP view rendered pixel by pixel took
    longer than its fit (bench stages --full)."""
    render_threads: int = 2
    """Views re-rendered at a time (threads: numpy releases the GIL in its loops). On 2 cores,
    glossy_unknown's 10 views took 4.6 s on one and 3.0 s on two, the pixels identical."""
    forward: forward.ForwardConf = field(default_factory=forward.ForwardConf)
    """Resolution of the forward model used by the fit."""
    fit: BrdfFitConf = field(default_factory=BrdfFitConf)
    """Search ranges and robust weighting of the BRDF fit."""
    lighting: LightingFitConf = field(default_factory=LightingFitConf)
    """Angular basis and regularization of the lighting fit (unknown lighting)."""
    seed: int = 0
    """Seed of the stratified fit subsample."""


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(max_fit_samples=3000, map_height=32, forward=forward.ForwardConf(lobe_radial=4, lobe_azimuth=6)),
    "full": Conf(max_fit_samples=30000, forward=forward.ForwardConf(lobe_radial=10, lobe_azimuth=16)),
}


def _known_lighting(capture: Capture, out_dir: Path) -> tuple[np.ndarray | None, Path | None]:
    lc = capture.conf.lighting
    if capture.envmap is not None:
        return load_envmap(capture.envmap, lc.scale, lc.rotation_deg), capture.envmap
    if capture.probe is not None:
        probe = out_dir / "calib" / "probe.exr"
        if not probe.is_file():
            raise CaptureError(f"{probe}: missing; capture.toml names a probe, run `python -m pipeline calib probe` "
                               "(make run does) before estimate")
        return load_envmap(probe, lc.scale, lc.rotation_deg), probe
    return None, None


def _fit_height(image: np.ndarray, height: int) -> np.ndarray:
    h = image.shape[0]
    while h > height and h % 2 == 0:
        h //= 2
    return downsample_latlong(image, h, 2 * h) if h < image.shape[0] else image


def _grazing_deg(samples) -> float:
    cos = np.sum(samples.normal * samples.view, axis=1)
    return float(np.degrees(np.arccos(np.clip(np.percentile(cos, 1), -1, 1))))


def _candidates(capture: Capture, samples) -> tuple[list[str], list[bool]]:
    mc = capture.conf.material
    models = ["lambert", "lambert+beckmann"] if mc.model == "auto" else [mc.model]
    has_uv = float(np.mean(np.all(np.isfinite(samples.uv), axis=1))) > 0.9
    if mc.textured == "true" and not has_uv:
        raise CaptureError(f"{capture.root / 'capture.toml'} [material] textured = true, but the samples have no UVs; "
                           "give the mesh texture coordinates (OBJ vt) or set textured = \"auto\"")
    textured = [True] if mc.textured == "true" else [False] if mc.textured == "false" or not has_uv else [False, True]
    return models, textured


def pixel_normal_step(maps_dir: Path, stride: int = 2) -> float | None:
    """Median angle (rad) between the normals of horizontally or vertically adjacent object
    pixels over every view of gather/maps (every `stride`-th row and column), None without maps."""
    steps = []
    for path in sorted(Path(maps_dir).glob("*.npz")):
        with np.load(path) as m:
            if "normal" not in m.files:
                continue
            n = np.asarray(m["normal"][::stride, ::stride], dtype=np.float64)
            ok = np.all(np.isfinite(n), axis=-1) & (np.asarray(m["object"][::stride, ::stride]) if "object" in m.files
                                                     else True)
        for a, b, va, vb in ((n[:, :-1], n[:, 1:], ok[:, :-1], ok[:, 1:]), (n[:-1], n[1:], ok[:-1], ok[1:])):
            both = va & vb
            cos = np.clip(np.sum(a[both] * b[both], axis=-1), -1.0, 1.0)
            steps.append(np.arccos(cos) / stride)
    if not steps or not sum(len(x) for x in steps):
        return None
    return float(np.median(np.concatenate(steps)))


def _noise_model(conf: Conf, samples) -> NoiseModel | None:
    """The photos' noise model for the fit weights, when the SNR is low enough to need it (Conf.model_variance)."""
    rel = np.median(samples.variance / np.maximum(samples.radiance, 1e-12) ** 2)
    return NoiseModel.fit(samples) if conf.model_variance and rel > conf.model_variance_min_rel else None


def _align_photos(conf: Conf, load, names: list[str], problem: BrdfProblem, fit, warnings: list[str]):
    """Sub-pixel shifts of the photos to the fit (Conf.align_*, core.inverse.align), the
    photos read by `load` (align.linear_loader): returns (record, alignment), alignment None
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


def _known_lighting_fit(conf: Conf, capture: Capture, env: forward.Environment, samples, warnings: list[str]):
    """Fit every candidate on the subsample, choose by BIC, and compute error bars."""
    models, textured = _candidates(capture, samples)
    noise = _noise_model(conf, samples)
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


def _object_bounce(conf: Conf, capture: Capture, env: forward.Environment, samples):
    """`samples` with the object's own radiance in the near-field directions that hit it: the
    radiance of a homogeneous lambert+beckmann fit (lambert if that is the only model), under
    known lighting, `conf.bounce_rounds` times. Unchanged when no direction hits the object."""
    vis = samples.vis
    if vis is None or vis.near is None or not vis.near.has_object:
        return samples
    models, _ = _candidates(capture, samples)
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


@dataclass
class _NearSource:
    """The near field for re-renders: each object pixel borrows the near field of the gathered
    sample nearest to it (positions within a sample spacing: a context point a unit away is
    seen from there along nearly the same line), its object entries filled from the material
    (one bounce) when the fit's environment is known."""

    tree: object
    vis: forward.Visibility
    material: dict
    env: forward.Environment | None
    fconf: forward.ForwardConf
    scale: np.ndarray | None = None
    """(3,) the measured near field's radiance into the lighting's gauge (unknown lighting), None: 1."""

    @classmethod
    def of(cls, samples_path: Path, samples, material: dict, env, conf: Conf,
           scale=None) -> "_NearSource | None":
        if samples.vis is None or samples.vis.near is None:
            return None
        from scipy.spatial import cKDTree

        # Every gathered row, as written (load_samples drops rows it cannot use).
        with np.load(samples_path) as z:
            if "position" not in z.files:
                return None
            position = np.asarray(z["position"], np.float64)
            near = read_near_field(z, len(position), samples_path)
        vis = dataclasses.replace(samples.vis, bits=np.zeros((len(position), samples.vis.bits.shape[1]), np.uint8),
                                  near=near)
        return cls(cKDTree(position), vis, material, env, conf.forward,
                   None if scale is None else np.asarray(scale, np.float64))

    def for_points(self, points: np.ndarray, bits: np.ndarray) -> forward.NearField:
        _, nearest = self.tree.query(points)
        near = self.vis.near.subset(np.asarray(nearest, np.int64))
        if self.scale is not None:
            near = dataclasses.replace(near, radiance=(near.radiance * self.scale).astype(np.float32))
        if near.has_object and self.env is not None:
            m = self.material
            spec = m["model"] != "lambert"
            own = forward.Visibility(self.vis.dirs, bits, self.vis.table, near)
            values = forward.object_radiance(self.env, own, np.asarray(m["kd"]), np.asarray(m["ks"]),
                                             m["roughness"] if spec else None, m["ior"] if spec else None,
                                             self.fconf)
            near = near.with_object_radiance(values)
        return near


def _covariance_record(unc) -> dict:
    return {"parameters": unc.shared_names, "matrix": unc.shared_cov.tolist(),
            "jackknife_matrix": None if unc.jackknife_cov is None else unc.jackknife_cov.tolist(),
            "jackknife_photos": unc.photos,
            "kd_jackknife_se": None if unc.kd_jackknife_se is None else unc.kd_jackknife_se.tolist(),
            "reported_se": "the larger of the Gauss-Newton (reduced-chi2 scaled) and jackknife (leave one photo "
                           "/ one surface region out) standard errors, with the quadrature_systematic difference "
                           "and, for kd and ks under known lighting, the radiometric floor "
                           "(estimate.radiometric_rel_se) added in quadrature"}


def quadrature_systematic(conf: Conf, problem: BrdfProblem, fit) -> dict | None:
    """The fit's sensitivity to the lobe quadrature: the same fit with a dense node set
    (`conf.check_lobe`) on a subsample (`conf.check_samples`), started at the result. On
    fixtures/default (truth poses) the roughness error is -0.4 % with 48 nodes, +0.4 % with
    96 and +0.6 % with 160 (before the lookups were prefiltered and the horizon cut
    integrated exactly: -4.6 %, -1.3 % with 160). The check runs without robust
    reweighting, so the difference holds the quadrature error, the robust weights' effect
    and the subsample's noise (conservative); it is returned per parameter and added in
    quadrature to the statistical standard errors; None for lambert, and for a lobe the
    fit found undetermined (BrdfFit.lobe_determined: its roughness is flagged, and the
    check would only measure the noise it was fitted to). Textured: the subsample is whole
    texels (`_whole_texels`) and the difference is against the same subsample's fit with the
    fit's quadrature: every 8000 / 1200-th sample left ~1 per texel of fixtures/textured's
    32 x 32, and the difference (kd 10 %, ks 4-19 %, roughness 4 %, while its errors were 0.9,
    4.4 and 0.6 %) flagged everything."""
    if fit.model == "lambert" or conf.check_lobe is None or not fit.lobe_determined:
        return None
    fconf = dataclasses.replace(problem.fconf, lobe_radial=conf.check_lobe[0], lobe_azimuth=conf.check_lobe[1])
    textured = problem.n_texels > 1
    if textured:
        idx = _whole_texels(problem.texel, conf.check_samples, conf.seed)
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
            **_fit_difference(alt, ref, problem.texel[idx] if textured else problem.texel, problem.n_texels)}


def _fit_difference(alt, ref, texel: np.ndarray, n_texels: int) -> dict:
    """|alt - ref| of two BrdfFits: kd's sample-weighted mean over the texels (`texel`, (N,)), ks,
    and, with a lobe, roughness and ior: a systematic error term (quadrature_systematic,
    registration_systematic)."""
    counts = np.bincount(texel, minlength=n_texels)
    w = counts / max(counts.sum(), 1)
    out = {"kd": np.abs((alt.kd - ref.kd) * w[:, None]).sum(0), "ks": np.abs(alt.ks - ref.ks)}
    if ref.model != "lambert":
        out.update(roughness=abs(alt.roughness - ref.roughness), ior=abs(alt.ior - ref.ior))
    return out


def _with_systematic(systematic: dict | None, extra: dict | None) -> dict | None:
    """Two systematic terms (kd, ks, roughness, ior) in quadrature; either may be None."""
    if systematic is None or extra is None:
        return systematic if extra is None else extra
    return {k: (np.hypot(v, extra[k]) if k in extra else v) for k, v in systematic.items()}


def registration_systematic(conf: Conf, problem: BrdfProblem, fit, shifted) -> dict:
    """The fit's sensitivity to photo shifts that are significant but were not applied (they do
    not predict across the surface, align.shift_test): the same fit on the samples re-read with
    them (`shifted`, from _align_photos), started at the result; the absolute differences of kd
    (mean), ks, roughness and ior, added in quadrature to the error bars like the quadrature
    check. fixtures/textured through COLMAP (self-calibrated poses, 0.26 / 0.41 deg): ks moved
    0.012-0.014 (its error 0.027-0.037, SE 0.011-0.012: z 2.3-3.2 without it, 1.5-2.2 with);
    from its true cameras the difference is under 3e-4."""
    saved = problem.samples, problem.w0
    try:
        problem.samples = shifted
        start = None if fit.model == "lambert" else (fit.roughness, fit.ior)
        alt = fit_brdf(problem, fit.model, conf.fit, start=start, start_halfwidth=0.0)
    finally:
        problem.samples, problem.w0 = saved
    return _fit_difference(alt, fit, problem.texel, problem.n_texels)


def _whole_texels(texel: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Sorted indices of all the samples of texels drawn at random until they hold >= n samples
    (or all): a subsample on which every drawn texel's albedo is as well determined as in the
    whole, where every n-th sample would leave about one per texel and the albedos free."""
    order = np.random.default_rng(seed).permutation(np.unique(texel))
    counts = np.bincount(texel, minlength=int(texel.max()) + 1)[order]
    keep = order[:int(np.searchsorted(np.cumsum(counts), n)) + 1]
    return np.flatnonzero(np.isin(texel, keep))


def roughness_profile_spread(conf: Conf, problem: BrdfProblem, fit, a_se: float) -> tuple[np.ndarray, np.ndarray]:
    """(kd (3,), ks (3,)) largest change of the linear parameters when the roughness moves by
    its standard error either way (ior re-optimized, kd and ks re-solved: the variable-projection
    profile). Carries an ill-determined roughness into kd and ks beyond the linear propagation,
    which a broad, weak lobe trading against the albedo breaks (fixtures/low_snr)."""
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


def pixel_jacobians(maps_dir: Path, names: list[str], samples) -> np.ndarray | None:
    """(N, 2, 2) d uv / d (column, row) at every sample's pixel, from its view's uv map in
    gather's maps (texture.uv_jacobian); None without pixels or maps (the texels are then
    looked up at the samples' uvs alone)."""
    if samples.pixel is None:
        return None
    jac = np.zeros((len(samples), 2, 2))
    for p, name in enumerate(names):
        sel = np.flatnonzero(samples.photo == p)
        path = Path(maps_dir) / f"{name}.npz"
        if not len(sel):
            continue
        if not path.is_file():
            return None
        with np.load(path) as m:
            uv = np.asarray(m["uv"], np.float64)
            on = np.asarray(m["object"] if "object" in m.files else m["hit"], bool) & np.all(np.isfinite(uv), -1)
        jac[sel] = texture.uv_jacobian(uv, on, samples.pixel[sel])
    return jac


def _texture_pass(conf: Conf, env: forward.Environment, samples_all, problem: BrdfProblem, fit, unc,
                  maps_dir: Path | None = None, photo_names: list[str] | None = None):
    """The texels' albedos again from up to conf.texture_samples_per_texel of all samples each
    (per texel of the joint fit's grid), with the joint fit's specular parameters held
    (texture.texel_albedos), over each sample's pixel footprint given gather's `maps_dir` (the
    views' uv maps, `photo_names` in the samples' photo order: `pixel_jacobians` of the pass's
    samples) and conf.texture_footprint. kd.exr's resolution is the one of conf.texture_sizes
    whose box albedos (what kd.exr holds: one value per texel) predict held-out photos best
    (texture.held_out_rss, common weights); at that resolution the in-texel model of
    conf.texture_models that predicts them best gives the texels' values (the affine model's
    slopes are not written, only its intercept, the texel's area average), and then
    footprints or the pixel centres' uvs, whichever predicts them better; each candidate's
    texel matrix is built once. Returns the fit and the uncertainty with its kd and kd_se, the
    texels' sample counts, the chosen size and the evidence."""
    unknown = sorted(set(conf.texture_models) - set(texture.TEXEL_MODELS))
    if unknown or not conf.texture_models:
        raise CaptureError(f"[estimate] texture_models = {list(conf.texture_models)}: "
                           f"{'unknown ' + ', '.join(unknown) if unknown else 'empty'}; valid: "
                           f"{', '.join(texture.TEXEL_MODELS)}")
    texel_base = texture.texel_index(samples_all.uv, conf.texture_size)
    idx = texture.per_texel_subset(texel_base, conf.texture_samples_per_texel, conf.seed)
    tex_samples = samples_all.subset(idx)
    jac = (pixel_jacobians(maps_dir, photo_names, tex_samples)
           if conf.texture_footprint and maps_dir is not None and photo_names is not None else None)
    footprint = jac is not None
    matrices: dict[tuple[int, str, bool], texture.TexelMatrix] = {}

    def matrix(key: tuple[int, str, bool]) -> texture.TexelMatrix:
        if key not in matrices:
            matrices[key] = texture.texel_matrix(tex_samples.uv, key[0], key[1], jac if key[2] else None)
        return matrices[key]

    tex_problem = BrdfProblem(env, tex_samples, texel_base[idx], problem.n_texels, conf.forward, problem.noise)
    cov = unc.shared_cov if unc.jackknife_cov is None else combine_larger([unc.shared_cov, unc.jackknife_cov])
    base_key = (conf.texture_size, "box", footprint)
    base = texture.texel_albedos(tex_problem, fit, cov, conf.fit.robust_k, matrix=matrix(base_key))
    weights = base[3]
    ep = tex_problem.e / math.pi
    _, target = texture.specular_removed(tex_problem, fit)
    results, held_out = {base_key: base}, {}

    def candidate(size: int, model: str, fp: bool) -> None:
        if (size, model, fp) not in held_out:
            held_out[size, model, fp] = texture.held_out_rss(ep, target, weights, tex_samples.photo,
                                                             matrix((size, model, fp)))

    choice = (conf.texture_size, "box", footprint)
    if len(np.unique(tex_samples.photo)) >= 3:
        for size in sorted(set(conf.texture_sizes) | {conf.texture_size}):
            candidate(size, "box", footprint)
        size = min((k for k in held_out if k[1] == "box"), key=held_out.get)[0]
        for model in conf.texture_models:
            candidate(size, model, footprint)
        choice = min((k for k in held_out if k[0] == size and k[1] in conf.texture_models), key=held_out.get)
        if footprint:  # and the footprints against the pixel centres' uvs, for that model
            candidate(choice[0], choice[1], False)
            choice = min((choice, (choice[0], choice[1], False)), key=held_out.get)
    if choice not in results:  # only the chosen candidate's albedos and standard errors
        results[choice] = texture.texel_albedos(tex_problem, fit, cov, conf.fit.robust_k, choice[0], choice[1],
                                                matrix=matrix(choice))
    kd, kd_se, counts, _ = results[choice]
    evidence = {"criterion": "held-out photos: each sample predicted by its texel's albedo fitted without "
                             "its photo (specular parameters held), weighted RSS with common weights; the "
                             "resolution by the box model's, then the in-texel model at it, then pixel "
                             "footprints against the pixel centres' uvs",
                "chosen_size": choice[0], "chosen_model": choice[1], "chosen_footprint": choice[2],
                "held_out_rss": {_candidate_name(k): v for k, v in held_out.items()},
                "samples": len(tex_samples)}
    return dataclasses.replace(fit, kd=kd), dataclasses.replace(unc, kd_se=kd_se), counts, choice[0], evidence


def _candidate_name(key: tuple[int, str, bool]) -> str:
    """The texture pass's name of a (size, model, footprint) candidate, e.g. "32 box footprint"."""
    return f"{key[0]} {key[1]} {'footprint' if key[2] else 'centre'}"


def _material_json(conf: Conf, key, problem, fit, unc, samples, warnings: list[str], scale_known: bool,
                   systematic: dict | None = None, normal_step: float | None = None,
                   counts: np.ndarray | None = None, level_rel_se: np.ndarray | None = None,
                   roughness_floor: float = 0.0) -> dict:
    """material.json's record; `roughness_floor`: a systematic relative SE of the roughness
    added in quadrature before it is carried into kd and ks (roughness_profile_spread; under
    unknown lighting, the larger of Conf.unknown_roughness_rel_se and the factorization's
    lighting-marginalized profile_se). `counts` (T,): the texels' sample counts
    behind fit.kd (default: the problem's own). `level_rel_se` (3,), under unknown lighting: the lighting level's
    relative SE (factorize, before the gauge fixed L00), which the gauge moves into kd and ks,
    so each of their SEs is at least value x it. The fit's own SEs hold the lighting fixed (bench
    calibration, 8 fresh-noise repeats: kd's 1.55-1.9x narrower than the spread without it);
    a floor, not added in quadrature: both measure the same diffuse level."""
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
        grazing = _grazing_deg(samples)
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
        if grazing < conf.min_grazing_deg:
            warnings.append(f"ior is not determined: no grazing views (largest view angle from the normal "
                            f"{grazing:.0f} deg < {conf.min_grazing_deg:.0f}); ks and ior trade off, only "
                            "ks x F0(ior) is measured")
        elif not ident["ior"]:
            warnings.append(f"ior is not determined (standard error {mu_se:.3g} for {fit.ior:.3g}, ks-ior "
                            f"correlation {ks_ior_corr:.3f}): ks and F(ior) trade off except at grazing "
                            "half-angles, which these views sample too sparsely; only ks x F0(ior) is well measured")
        ks_f0, ks_f0_se = _ks_f0(fit, unc, ks_se)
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


def _ks_f0(fit, unc, ks_se: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _texture_confounded(material: dict, lighting: dict, warnings: list[str]) -> None:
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


def _unknown_lighting(conf: Conf, capture: Capture, sub, warnings: list[str]):
    """Unknown lighting with a near field: the measured near field is in photo units, the
    estimated lighting (and so the material) in the gauge of mean radiance 1, and their ratio
    per channel is unknown. So the photos less the near field's share (at the last round's
    ratio) are factorized under the distant-only model, and the ratio is then the weighted
    least-squares scale of the near-field prediction of that fit against what the distant
    lighting leaves unexplained; `conf.near_rounds` rounds, from ratio 0 (the distant-only
    fit). Object hits stay dark here (no one-bounce term under unknown lighting yet). Returns
    what _unknown_lighting_distant returns, the prediction including the near field, and
    info["near_field_scale"]."""
    near_vis = sub.vis if sub.vis is not None and sub.vis.near is not None else None
    if near_vis is None:
        return _unknown_lighting_distant(conf, capture, sub, warnings)
    distant = dataclasses.replace(sub, vis=near_vis.without_near())
    scale = np.zeros(3)
    share = np.zeros_like(sub.radiance)
    w = sub.fit_weights()
    history = []
    for rnd in range(conf.near_rounds + 1):
        round_warnings: list[str] = []
        corrected = dataclasses.replace(distant, radiance=sub.radiance - share)
        result = _unknown_lighting_distant(conf, capture, corrected, round_warnings, final=rnd == conf.near_rounds)
        material, pred = result[0], result[4]
        if rnd == conf.near_rounds:
            break
        spec = material["model"] != "lambert"
        unit = near_share(sub, np.broadcast_to(np.asarray(material["kd"], float), sub.radiance.shape),
                          np.asarray(material["ks"], float), material["roughness"] if spec else None,
                          material["ior"] if spec else None, conf.forward)
        resid = sub.radiance - pred
        scale = np.maximum(np.sum(w * resid * unit, axis=0) / np.maximum(np.sum(w * unit * unit, axis=0), 1e-300), 0.0)
        share = unit * scale
        history.append(scale.tolist())
    warnings.extend(round_warnings)
    material, lighting, image, env, pred, info = result
    info["near_field_scale"] = {"scale": scale.tolist(), "rounds": history,
                                "meaning": "photo-unit near-field radiance x scale = its radiance in the gauge"}
    return material, lighting, image, env, pred + share, info


SCALE_WARNING = ("unknown lighting: the per-channel scale is not determined (gauge: mean lighting radiance 1 in "
                 "every channel; kd and ks carry the light's colour and level)")


def _unknown_lighting_distant(conf: Conf, capture: Capture, sub, warnings: list[str], final: bool = True):
    """Unknown lighting: the diffuse order-2 fit and, if the model allows, the factorization
    with a specular lobe; chosen by BIC. Returns material, lighting (JSON), lighting map,
    Environment for re-renders, predictions on `sub`, and record info. Not `final` (a round
    of the near field's scale, which reads only the fit): no jackknife of the roughness."""
    models, textured = _candidates(capture, sub)
    texture_asked = True in textured and False not in textured
    dl = fit_diffuse_lighting(sub, order=conf.diffuse_order, noise=_noise_model(conf, sub))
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
                          "rss": {k: v[0] for k, v in cands.items()}, "parameters": {k: v[1] for k, v in cands.items()}}}
    if name == "lambert+beckmann":
        lobe_warnings: list[str] = []
        lobe = _unknown_lobe(conf, fac, profile, pred_s, sub, texture_asked, lobe_warnings, info)
        t = lobe_t_statistic(fac.problem, fac.brdf.roughness, fac.brdf.ior, fac.brdf.robust)
        info["selection"]["lobe_t"] = t.tolist()
        ident = lobe[0]["identifiable"]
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
            "model": "lambert+beckmann", "ks": lobe[0]["ks"], "roughness": lobe[0]["roughness"], "lobe_t": t.tolist(),
            "why": f"ks under {conf.fit.lobe_min_t:g} standard errors in some channel, and neither ks nor roughness "
                   "determined (relative standard errors above estimate.max_rel_se)"}
        warnings.append("a specular lobe improved the fit (BIC) but is missing from some colour channel and neither its "
                        "strength nor its width is determined: lambert reported (estimate.json selection.overruled "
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
            _texture_confounded(material, lighting, warnings)
        return material, lighting, image, forward.Environment.from_latlong(image, conf.forward), pred_l, info


def _unknown_lobe(conf: Conf, fac, profile, pred_s: np.ndarray, sub, texture_asked: bool, warnings: list[str],
                  info: dict):
    """The lambert+beckmann result of `_unknown_lighting_distant` from its factorization and
    that fit's predictions on `sub` (`pred_s`)."""
    fit, light = fac.brdf, fac.lighting
    unc = brdf_uncertainty(fac.problem, fit)
    marginal = fac.profile_se["rel_se"]
    lobe_rel = max(conf.unknown_roughness_rel_se, marginal)
    cond_warn = ("standard errors of ior are conditional on the recovered lighting; roughness's include "
                 f"{100 * lobe_rel:.2g} % for the lighting's trade with the lobe width (the larger of the systematic "
                 f"floor estimate.unknown_roughness_rel_se and this capture's lighting-marginalized "
                 f"{100 * marginal:.2g} %: the roughness profile's curvature and its jackknife over photo groups); "
                 "those of kd and ks include the lighting's overall level (the lighting's own uncertainty is in "
                 "lighting.json sh_se)")
    material = _material_json(conf, ("lambert+beckmann", False), fac.problem, fit, unc, sub, warnings,
                              scale_known=False, level_rel_se=light.l00_rel_se, roughness_floor=lobe_rel)
    pixel = math.pi / conf.lighting.height
    why = None
    if fit.roughness < conf.min_lobe_over_basis * pixel:
        why = (f"the lobe is narrower than {conf.min_lobe_over_basis:g} x the lighting basis pixel ({pixel:.3g} "
               "rad), whose blockiness trades against the lobe width")
    elif unc.reduced_chi2 > conf.max_unknown_reduced_chi2:
        why = (f"the recovered lighting does not explain the photos (reduced chi^2 {unc.reduced_chi2:.2f} > "
               f"{conf.max_unknown_reduced_chi2:g}: light the basis cannot hold, e.g. sharp-edged area lights), and "
               "the lobe width absorbs the misfit")
    if material["identifiable"].get("roughness") and why is not None:
        material["identifiable"]["roughness"] = False
        material["uncertainty"]["roughness"] = None
        warnings.append(f"roughness {fit.roughness:.3g} is not determined under unknown lighting: {why}")
        if material["identifiable"].get("ior"):
            # The ior shapes the lobe's strength over half-angles, measured against the same lobe and
            # lighting: its SE is conditional on a width that is not determined (fixtures/glossy_unknown:
            # ior 1.579 +- 0.005 for 1.6, 4 of those SEs off).
            material["identifiable"]["ior"] = False
            material["uncertainty"]["ior"] = None
            warnings.append("ior is not determined either: the Fresnel factor is read off the same lobe, whose "
                            "width the recovered lighting does not fix")
            ks_se = hold_ior(conf, material, np.asarray(material["uncertainty"]["ks_f0"]), False, warnings)
            if material["uncertainty"]["ks"] is not None:
                material["uncertainty"]["ks"] = ks_se.tolist()
    lw = [SCALE_WARNING]
    if light.identifiable_order < conf.lighting.sh_order:
        lw.append(_order_warning(light.identifiable_order))
    warnings.extend(lw + [cond_warn])
    lighting, image = _estimated_lighting(conf, light, light.identifiable_order, lw,
                                          gauge="mean lighting radiance = 1 per channel")
    info.update(condition_number=unc.condition, reduced_chi2=unc.reduced_chi2,
                covariance=_covariance_record(unc), roughness_profile=profile, regularization=light.lam.tolist(),
                roughness_marginal=fac.profile_se)
    if not material["identifiable"]["ks"] and lighting["identifiable_order"] > 2:
        # Orders above 2 are seen only through the lobe; an undetermined lobe cannot carry them.
        lighting["identifiable_order"] = 2
        msg = ("lighting above order 2 is not determined: only the specular lobe sees it, and the lobe is not "
               "determined (ks)")
        lighting["warnings"].append(msg)
        warnings.append(msg)
    if texture_asked:
        _texture_confounded(material, lighting, warnings)
    return material, lighting, image, fac.env, pred_s, info


def _render_views(conf: Conf, out_dir: Path, env, material: dict, kd_image, warnings: list[str],
                  near: "_NearSource | None" = None) -> dict[str, str]:
    maps_dir = out_dir / "gather" / "maps"
    outputs = {}
    if not maps_dir.is_dir():
        warnings.append(f"{maps_dir}: missing, no re-renders written (run gather)")
        return outputs
    # The views render side by side (render_threads), each in one thread.
    rconf = dataclasses.replace(conf.forward, lobe_radial=conf.render_lobe[0], lobe_azimuth=conf.render_lobe[1],
                                threads=1 if conf.render_threads > 1 else conf.forward.threads)
    kd = np.asarray(material["kd"])
    ks = np.asarray(material["ks"])
    unoccluded = []
    tables: dict[bytes, forward.Visibility] = {}  # the nearest-direction table, per set of vis_dirs
    def render_one(path: Path) -> tuple[str, str]:
        m = np.load(path)
        normal = np.asarray(m["normal"], dtype=np.float64)
        h, w = normal.shape[:2]
        mask = np.asarray(m["object"] if "object" in m.files else m["hit"], bool) & np.all(np.isfinite(normal), -1)
        stride = max(1, math.ceil(math.sqrt(h * w / max(conf.render_max_pixels, 1))))
        block = np.zeros((h, w), bool)
        block[::stride, ::stride] = True
        idx = np.nonzero((mask & block).ravel())[0]
        img = np.zeros((h * w, 3), np.float32)
        if len(idx):
            n = normal.reshape(-1, 3)[idx]
            v = np.asarray(m["view"], dtype=np.float64).reshape(-1, 3)[idx]
            good = np.sum(n * v, axis=1) > 0
            vis, renv = _map_visibility(path, m, idx, env, tables)
            if vis is None:
                unoccluded.append(path.stem)
            elif near is not None and len(vis.dirs) == len(near.vis.dirs):
                points = np.asarray(m["position"], np.float64).reshape(-1, 3)[idx]
                vis = dataclasses.replace(vis, near=near.for_points(points, vis.bits))
            kdp = kd
            if kd_image is not None:
                kdp = texture.sample_texture(kd_image, np.asarray(m["uv"], dtype=np.float64).reshape(-1, 2)[idx], kd)
            if material["model"] == "lambert":
                b = forward.render(renv, n, v, kdp, np.zeros(3), 0.5, 1.5, rconf, vis)
            else:
                b = forward.render(renv, n, v, kdp, ks, material["roughness"], material["ior"], rconf, vis)
            img[idx] = np.where(good[:, None], b, 0.0)
        img = img.reshape(h, w, 3)
        if stride > 1:
            # Each rendered pixel over its block, on the object only (a block whose corner pixel
            # is off the object stays 0: an edge band under `stride` pixels wide).
            img = np.repeat(np.repeat(img[::stride, ::stride], stride, 0), stride, 1)[:h, :w] * mask[..., None]
        out = out_dir / "estimate" / "render" / f"{path.stem}.exr"
        write_exr(out, np.ascontiguousarray(img, dtype=np.float32))
        return f"render/{path.stem}", str(out.relative_to(out_dir))

    # The views are independent and mostly numpy, which releases the GIL in its loops.
    from concurrent.futures import ThreadPoolExecutor

    paths = sorted(maps_dir.glob("*.npz"))
    if conf.render_threads <= 1:
        outputs.update(map(render_one, paths))
    else:
        with ThreadPoolExecutor(conf.render_threads) as pool:
            outputs.update(pool.map(render_one, paths))
    if unoccluded:
        # Sorted: the views finish in any order on the threads.
        warnings.append(f"{maps_dir}: no per-pixel visibility in the maps of {', '.join(sorted(unoccluded))} "
                        f"(gather map_visibility_stride = 0, or an older gather); those re-renders ignore occlusion")
    return outputs


def _map_visibility(path: Path, m, idx: np.ndarray, env, tables: dict) -> tuple:
    """The maps' visibility of object pixels `idx` (flat) as a forward.Visibility, and the
    environment prepared for it; (None, env) when the maps carry none."""
    if not {"visibility", "vis_index", "vis_dirs"} <= set(m.files) or len(m["vis_dirs"]) == 0:
        return None, env
    dirs = np.asarray(m["vis_dirs"], dtype=np.float64)
    key = dirs.tobytes()
    if key not in tables:
        tables[key] = forward.Visibility.build(dirs, np.zeros((0, (len(dirs) + 7) // 8), np.uint8))
    rows = np.asarray(m["vis_index"]).ravel()[idx]
    if np.any(rows < 0):
        raise CaptureError(f"{path}: vis_index is -1 on object pixels; re-run gather with --force")
    vis = dataclasses.replace(tables[key], bits=np.asarray(m["visibility"], np.uint8)[rows])
    return vis, env.with_visibility(vis)


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Estimate material and lighting from OUT/gather/samples.npz into OUT (see module docstring)."""
    # The stage's parallelism is its own threads (the lobe's sample chunks, the profile's
    # channels, the views): OpenBLAS threading on its few-hundred-wide matrices as well
    # oversubscribes the two cores (glossy_unknown's stage 11.6 -> 8.7 s without it).
    with threadpool_limits(limits=1, user_api="blas"):
        return _run(conf, capture, out_dir, force)


def _order_warning(order: int) -> str:
    return (f"lighting above SH order {order} is not determined by these data (the BRDF's filter or the "
            "sampled normals do not reach it)")


def _estimated_lighting(conf: Conf, light, order: int, warnings: list[str], **extra) -> tuple[dict, np.ndarray]:
    """lighting.json's record of a lighting estimated in the angular basis (`light`, an
    AngularLightingFit) with `order` its identifiable SH order, and lighting.exr's image."""
    sh_se = np.where(np.isfinite(light.sh_se), light.sh_se, None).tolist()
    record = {"sh_order": conf.lighting.sh_order, "sh": light.sh.tolist(), "sh_se": sh_se,
              "identifiable_order": order, "envmap": "lighting.exr", "estimated": True, **extra, "warnings": warnings}
    return record, upsample_latlong(light.radiance, LIGHTING_EXR_HEIGHT)


def _known_material(conf: Conf, capture: Capture, sub, warnings: list[str]):
    """Known BRDF -> lighting ([material] known, capture.known_values): the lighting in
    the angular basis by Tikhonov-regularized non-negative least squares with GCV
    (lighting_fit.fit_lighting, the factorization's lighting step), with two Cauchy
    reweightings, and its SH orders reported where the data determine them (the BRDF is the
    filter: a Lambertian material passes orders <= 2). In the material's units, so the scale
    is known. Returns what _unknown_lighting does."""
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
        lw.append(_order_warning(order))
    warnings.extend(lw)
    rel = capture.known_material.relative_to(capture.root).as_posix()
    none = {"kd": None, "ks": None, "roughness": None, "ior": None}
    material = {**{k: given[k] for k in ("model", "kd", "ks", "roughness", "ior")}, "uncertainty": none,
                "identifiable": {"kd": True, "ks": given["model"] != "lambert",
                                 "roughness": given["model"] != "lambert", "ior": given["model"] != "lambert"},
                "scale_known": True, "given": rel}
    warnings.append(f"the material is given ([material] known = {rel}), not measured: only the lighting is "
                    "estimated, in the material's units")
    lighting, image = _estimated_lighting(conf, light, order, lw)
    n_basis = light.radiance.shape[0] * light.radiance.shape[1]
    red = float(np.sum(w0 * robust[:, None] * (sub.radiance - pred) ** 2)) / max(3 * len(sub) - 3 * n_basis, 1)
    info = {"selection": {"chosen": given["model"], "criterion": f"given: [material] known = {rel}"},
            "reduced_chi2": red, "regularization": light.lam.tolist()}
    return material, lighting, image, env, pred, info


def _run(conf: Conf, capture: Capture, out_dir: Path, force: bool) -> StageResult:
    out_dir = Path(out_dir)
    samples_path = out_dir / "gather" / "samples.npz"
    image, light_path = _known_lighting(capture, out_dir)
    inputs = ([samples_path] + ([light_path] if light_path else []) + [out_dir / "gather" / "maps"]
              + ([capture.known_material] if capture.known_material else []))
    extra = {"material": dataclasses.asdict(capture.conf.material), "lighting": dataclasses.asdict(capture.conf.lighting)}
    fp = fingerprint(conf, inputs, extra)
    record = out_dir / "estimate" / "estimate.json"
    if not force:
        done = up_to_date(record, fp, out_dir)
        if done is not None:
            return done
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    samples_all, photo_names = load_samples(samples_path)
    if not conf.near_field and samples_all.vis is not None:
        samples_all = dataclasses.replace(samples_all, vis=samples_all.vis.without_near())
    sub = samples_all.subset(stratified_subset(samples_all, conf.max_fit_samples, conf.seed))
    info: dict = {"samples": len(samples_all), "fit_samples": len(sub), "photos": photo_names}
    outputs: dict[str, str] = {}
    kd_image = None
    if image is not None:
        t0 = time.perf_counter()
        env = forward.Environment.from_latlong(_fit_height(image, conf.map_height), conf.forward)
        if sub.vis is not None:
            env = env.with_visibility(sub.vis)
        timings["prepare_lighting"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        sub = _object_bounce(conf, capture, env, sub)
        timings["object_bounce"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        key, problem, fit, unc, evidence = _known_lighting_fit(conf, capture, env, sub, warnings)
        timings["fit"] = time.perf_counter() - t0
        registration = None
        if conf.align_photos and sub.pixel is not None and (out_dir / "linear").is_dir():
            t0 = time.perf_counter()
            load = align.linear_loader(out_dir / "linear", photo_names, out_dir / "gather" / "maps")
            info["photo_alignment"], aligned = _align_photos(conf, load, photo_names, problem, fit, warnings)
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
                if key[1]:  # only the texture pass reads the other samples
                    samples_all = align.resample(samples_all, shift, load)
            timings["align"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        quad = quadrature_systematic(conf, problem, fit)
        systematic = _with_systematic(quad, registration)
        timings["quadrature_check"] = time.perf_counter() - t0
        texel_counts = None
        if key[1]:
            t0 = time.perf_counter()
            fit, unc, texel_counts, tex_size, info["texture_resolution"] = _texture_pass(
                conf, env, samples_all, problem, fit, unc, out_dir / "gather" / "maps", photo_names)
            timings["texture_pass"] = time.perf_counter() - t0
        material = _material_json(conf, key, problem, fit, unc, sub, warnings, scale_known=True,
                                  systematic=systematic, normal_step=pixel_normal_step(out_dir / "gather" / "maps"),
                                  counts=texel_counts)
        if quad is not None:
            info["quadrature_systematic"] = {k: np.asarray(v).tolist() for k, v in quad.items()}
        if key[1]:
            counts = texel_counts
            kd_image, filled = texture.texture_image(fit.kd, counts, tex_size, conf.min_texel_samples,
                                                     unc.kd_se, conf.max_rel_se)
            if filled:
                warnings.append(f"kd.exr: {filled} of {tex_size ** 2} texels had fewer than "
                                f"{conf.min_texel_samples} samples or a relative standard error above "
                                f"{conf.max_rel_se:g}, and hold the mean albedo (alpha 0 there)")
            write_exr(out_dir / "kd.exr", np.ascontiguousarray(kd_image, dtype=np.float32))
            outputs["kd_texture"] = "kd.exr"
        pred_problem = problem
        if key[1] and tex_size ** 2 != problem.n_texels:
            # fit.kd is on kd.exr's grid now, which held-out photos may have chosen finer or coarser.
            pred_problem = copy.copy(problem)
            pred_problem.texel = np.maximum(texture.texel_index(sub.uv, tex_size), 0)
            pred_problem.n_texels = tex_size ** 2
        pred = pred_problem.predict(fit.kd, fit.ks, None if fit.model == "lambert" else fit.roughness,
                                    None if fit.model == "lambert" else fit.ior)
        sh = sh_project_latlong(image, conf.sh_order)
        lighting = {"sh_order": conf.sh_order, "sh": sh.tolist(), "identifiable_order": conf.sh_order,
                    "envmap": "lighting.exr", "estimated": False, "warnings": []}
        write_exr(out_dir / "lighting.exr", np.ascontiguousarray(image, dtype=np.float32))
        info.update(selection=evidence, condition_number=unc.condition, reduced_chi2=unc.reduced_chi2,
                        covariance=_covariance_record(unc), evaluations=fit.evaluations)
    else:
        t0 = time.perf_counter()
        solve = _known_material if capture.known_material is not None else _unknown_lighting
        material, lighting, image, env, pred, sel_info = solve(conf, capture, sub, warnings)
        timings["fit"] = time.perf_counter() - t0
        write_exr(out_dir / "lighting.exr", np.ascontiguousarray(image, dtype=np.float32))
        info.update(sel_info)
    if pred is not None:
        rel = np.abs(sub.radiance - pred) / np.maximum(np.abs(sub.radiance), 1e-12)
        info["residual"] = {"rms_relative": float(np.sqrt(np.mean(np.sum((sub.radiance - pred) ** 2, 1))
                                                          / np.mean(np.sum(sub.radiance ** 2, 1)))),
                            "median_relative": float(np.median(rel)),
                            "rms_noise_relative": float(np.sqrt(np.mean(np.sum(sub.variance, 1))
                                                               / np.mean(np.sum(sub.radiance ** 2, 1))))}
    material["warnings"] = warnings
    write_json(out_dir / "material.json", material)
    write_json(out_dir / "lighting.json", lighting)
    outputs.update({"material": "material.json", "lighting": "lighting.json", "lighting_exr": "lighting.exr"})
    if conf.render:
        t0 = time.perf_counter()
        outputs.update(_render_views(conf, out_dir, env, material, kd_image, warnings,
                                     _NearSource.of(samples_path, samples_all, material, env, conf,
                                                    info.get("near_field_scale", {}).get("scale"))))
        timings["render"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    info["timings"] = timings
    result = StageResult(stage="estimate", outputs=outputs,
                         counts={"samples": len(samples_all), "fit_samples": len(sub)},
                         metrics={"residual": info.get("residual"), "condition_number": info.get("condition_number"),
                                  "model": info["selection"]["chosen"], "selection": info["selection"],
                                  "texture_resolution": info.get("texture_resolution"), "seconds": timings["total"]},
                         warnings=warnings)
    write_record(record, fp, result, **info)
    log.info("estimate: %s in %.1f s", info["selection"]["chosen"], timings["total"])
    return result
