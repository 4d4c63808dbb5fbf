"""Stage estimate: material and lighting, with error bars, from OUT/gather/samples.npz.

`run` only sequences the parts: the inputs (inputs.py), one of three solvers returning a
Solution (known_lighting.py, known_material.py, unknown_lighting.py), the records
(records.py) and the re-rendered views (render.py).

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
  samples (known_lighting.align_photos, core.inverse.align; the shifts marginalized in the error
  bars) when some shift is significant; a chosen texture's
  texels are then solved again from more of the gathered samples with the specular
  parameters held, at the kd.exr resolution held-out photos choose (texels.py);
- known material ([material] known, an extension of CAPTURE.md), unknown lighting: the
  lighting alone, in the angular basis with GCV (known_material.py), in the material's units;
- unknown lighting: the Lambertian fit of the albedo and the lighting (even orders to
  `diffuse_order`, orders <= 2 reported; core.inverse.lighting_fit) against the
  factorization with a Beckmann lobe (core.inverse.factorize.profile_factorize: the
  roughness profile by GCV, the lighting at its best roughness, then one BRDF fit at that
  roughness), chosen by BIC; both up to one scale
  per channel. A texture asked for under unknown lighting is flagged (confounded).
Fit weights come from the photos' noise model at the prediction when the SNR is low
(`model_variance`, core.inverse.samples.NoiseModel).

Outputs: OUT/material.json, OUT/lighting.json, OUT/lighting.exr (CAPTURE.md),
OUT/kd.exr for textured objects, OUT/estimate/estimate.json (record, selection
evidence, covariance, condition numbers, residuals, timings) and
OUT/estimate/render/<view>.exr, each view re-rendered from gather/maps/<view>.npz
(on the map's grid: every t-th pixel of the photo where gather traced a stride, its
metadata pipeline:stride = t) through the fit's forward model, occluded by the maps' per-pixel visibility (vis_index,
visibility over vis_dirs) when gather wrote it, else unoccluded (with a warning).
"""


from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from core.capture import Capture
from core.files import write_exr, write_json
from core.inverse.samples import stratified_subset
from core.samplefile import load_samples
from core.stage import StageResult, fingerprint, log, up_to_date, write_record

from .conf import PRESETS, Conf
from .inputs import read_known_lighting
from .known_lighting import solve_known_lighting
from .known_material import solve_known_material
from .records import Timings, residual_record
from .render import NearSource, render_views
from .unknown_lighting import solve_unknown_lighting

__all__ = ["Conf", "PRESETS", "run"]


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Estimate material and lighting from OUT/gather/samples.npz into OUT (see module docstring)."""
    # The stage's parallelism is its own threads (the lobe's sample chunks, the profile's
    # channels, the views): OpenBLAS threading on its few-hundred-wide matrices as well
    # oversubscribes the two cores (bench/README.md, "estimate", measures it).
    with threadpool_limits(limits=1, user_api="blas"):
        return _run(conf, capture, out_dir, force)


def _run(conf: Conf, capture: Capture, out_dir: Path, force: bool) -> StageResult:
    out_dir = Path(out_dir)
    samples_path = out_dir / "gather" / "samples.npz"
    image, light_path = read_known_lighting(capture, out_dir)
    inputs = ([samples_path] + ([light_path] if light_path else []) + [out_dir / "gather" / "maps"]
              + ([capture.known_material] if capture.known_material else []))
    extra = {"material": dataclasses.asdict(capture.conf.material),
             "lighting": dataclasses.asdict(capture.conf.lighting)}
    fp = fingerprint(conf, inputs, extra)
    record = out_dir / "estimate" / "estimate.json"
    if not force:
        done = up_to_date(record, fp, out_dir)
        if done is not None:
            return done
    clock = Timings()
    warnings: list[str] = []
    samples_all, photo_names = load_samples(samples_path)
    if not conf.near_field and samples_all.vis is not None:
        samples_all = dataclasses.replace(samples_all, vis=samples_all.vis.without_near())
    sub = samples_all.subset(stratified_subset(samples_all, conf.max_fit_samples, conf.seed))
    info: dict = {"samples": len(samples_all), "fit_samples": len(sub), "photos": photo_names}
    if image is not None:
        solution = solve_known_lighting(conf, capture, image, sub, samples_all, photo_names, out_dir,
                                        warnings, clock)
    else:
        solve = solve_known_material if capture.known_material is not None else solve_unknown_lighting
        with clock("fit"):
            solution = solve(conf, capture, sub, warnings)
    info.update(solution.info)

    outputs: dict[str, str] = {}
    if solution.kd_image is not None:
        write_exr(out_dir / "kd.exr", np.ascontiguousarray(solution.kd_image, dtype=np.float32))
        outputs["kd_texture"] = "kd.exr"
    write_exr(out_dir / "lighting.exr", np.ascontiguousarray(solution.lighting_image, dtype=np.float32))
    fit_samples = sub if solution.samples is None else solution.samples
    samples_all = samples_all if solution.samples_all is None else solution.samples_all
    if solution.pred is not None:
        info["residual"] = residual_record(fit_samples, solution.pred)
    material = {**solution.material, "warnings": warnings}
    write_json(out_dir / "material.json", material)
    write_json(out_dir / "lighting.json", solution.lighting)
    outputs.update({"material": "material.json", "lighting": "lighting.json", "lighting_exr": "lighting.exr"})
    if conf.render:
        with clock("render"):
            near = NearSource.of(samples_path, samples_all, material, solution.env, conf,
                                 info.get("near_field_scale", {}).get("scale"))
            outputs.update(render_views(conf, out_dir, solution.env, material, solution.kd_image, warnings,
                                        near))
    info["timings"] = clock.done()
    result = StageResult(stage="estimate", outputs=outputs,
                         counts={"samples": len(samples_all), "fit_samples": len(fit_samples)},
                         metrics={"residual": info.get("residual"), "condition_number": info.get("condition_number"),
                                  "model": info["selection"]["chosen"], "selection": info["selection"],
                                  "texture_resolution": info.get("texture_resolution"),
                                  "seconds": info["timings"]["total"]},
                         warnings=warnings)
    write_record(record, fp, result, **info)
    log.info("estimate: %s in %.1f s", info["selection"]["chosen"], info["timings"]["total"])
    return result
