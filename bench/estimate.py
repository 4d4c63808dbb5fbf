"""Known-lighting BRDF recovery: time against error over the fit's sample budget, the
angular resolution of the specular term (lobe nodes, prefiltered or point lookups) and
of the lighting map, as a Pareto table; plus the estimate stage's wall time on 2 million samples.

Truth: radiance of a sphere under the sunset map (the hardest: a small bright sun)
from core.reflect.brute.radiance_brute over the map at `TRUTH_H` rows, 1 % noise
(core.inverse.synthetic). Errors are relative, in percent, of kd (worst channel),
ks (worst channel), roughness and ior. A row is on the Pareto front when no other row
is both faster and at least as accurate in the worst of the four errors.

Two more tables, where the synthetic one cannot discriminate (its sunset map is a sun,
handled exactly as a point light, over a smooth sky, and 1 % noise dominates):

- **forward**: the specular term alone against the brute-force sum over every pixel of
  a 128-row map, for each of the four real maps and alpha 0.1 / 0.3: RMS error of S and of
  d ln S / d ln alpha (from alpha / 1.1 and x 1.1), which drives the roughness fit, for
  the lobe nodes with prefiltered and with point lookups;
- **fixture**: fixtures/default (Mitsuba renders, 12 photos) from its true cameras through
  linearize and gather, then the fit for each lobe setting, scored against its truth.

`python -m bench estimate [--quick]`; `run(quick)` returns the rows.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from core.inverse import forward
from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfProblem, fit_brdf
from core.inverse.samples import stratified_subset
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material
from fixtures import LIGHTING

LIGHT = LIGHTING / "sunset.exr"
MAT = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)


def _errors(fit) -> dict:
    return {"kd_err_%": 100 * float(np.max(np.abs(fit.kd[0] / np.array(MAT.kd) - 1))),
            "ks_err_%": 100 * float(np.max(np.abs(fit.ks / np.array(MAT.ks) - 1))),
            "rough_err_%": 100 * abs(fit.roughness / MAT.roughness - 1),
            "ior_err_%": 100 * abs(fit.ior / MAT.ior - 1)}


def _pareto(rows: list[dict]) -> None:
    for r in rows:
        r["worst_%"] = max(r["kd_err_%"], r["ks_err_%"], r["rough_err_%"], r["ior_err_%"])
    for r in rows:
        r["pareto"] = not any(o is not r and o["seconds"] <= r["seconds"] and o["worst_%"] <= r["worst_%"]
                              and (o["seconds"] < r["seconds"] or o["worst_%"] < r["worst_%"]) for o in rows)


def stage_timing(n: int, glossy: bool, known: bool = True) -> dict:
    """Wall time of stages.estimate.run on n synthetic samples under known lighting (or,
    `known` False, unknown: the roughness profile), model lambert+beckmann: a glossy sphere
    (MAT, rendered by the forward model: timing only), or a diffuse one, the worst case of
    the roughness search (ks -> 0 leaves it flat); with Gaussian noise of the variances it
    declares."""
    from core.capture import load_capture
    from core.files import write_exr
    from stages import estimate

    rng = np.random.default_rng(0)
    env_map = downsample_latlong(load_envmap(LIGHT), 64, 128)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    view = normal + rng.normal(size=(n, 3)) * 0.5
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    env = forward.Environment.from_latlong(env_map)
    if glossy:
        rad = forward.render(env, normal, view, np.array(MAT.kd), np.array(MAT.ks), MAT.roughness, MAT.ior)
    else:
        rad = 0.5 / np.pi * env.irradiance(normal)
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "cap", Path(tmp) / "out"
        (data / "photos").mkdir(parents=True)
        (data / "object.ply").write_text("ply\n")
        (data / "photos" / "a.dng").write_bytes(b"raw")
        write_exr(data / "env.exr", np.ascontiguousarray(env_map, dtype=np.float32))
        (data / "capture.toml").write_text(('[lighting]\nenvmap = "env.exr"\n' if known else '')
                                           + '[material]\nmodel = "lambert+beckmann"\ntextured = "false"\n')
        (out / "gather").mkdir(parents=True)
        # Noise as the variances say (shot noise, a few % at these levels): noise-free radiance would
        # make every lobe misfit significant and no search resolved.
        variance = np.maximum(1e-4 * rad, 1e-8)
        noisy = rad + rng.normal(size=rad.shape) * np.sqrt(variance)
        np.savez(out / "gather" / "samples.npz", normal=normal.astype(np.float32), view=view.astype(np.float32),
                 radiance=noisy.astype(np.float32), variance=variance.astype(np.float32),
                 photo=(np.arange(n) % 8).astype(np.int32), weight=np.ones(n, np.float32),
                 uv=np.full((n, 2), np.nan, np.float32), photos=np.array([f"v{i}" for i in range(8)]))
        t0, c0 = time.perf_counter(), time.process_time()
        estimate.run(estimate.Conf(render=False), load_capture(data), out, force=True)
        # The machine is shared: CPU time (this process, all threads) beside the wall time.
        return {"config": f"stage, {n} samples, {'glossy' if glossy else 'diffuse (worst case)'}, "
                          f"{'known' if known else 'unknown'} lighting",
                "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def forward_rows(quick: bool) -> list[dict]:
    from core.reflect.brute import radiance_brute

    rng = np.random.default_rng(5)
    n = rng.normal(size=(400, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    v = rng.normal(size=(400, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = np.where(np.sum(v * n, 1, keepdims=True) < 0, -v, v)
    keep = np.sum(v * n, 1) >= 0.2
    n, v = n[keep][:100 if quick else 200], v[keep][:100 if quick else 200]
    rows = []
    for name in ("courtyard", "forest") if quick else ("courtyard", "forest", "studio", "sunset"):
        m = downsample_latlong(load_envmap(LIGHTING / f"{name}.exr"), 128, 256)
        for alpha in (0.1, 0.3):
            alphas = (alpha / 1.1, alpha * 1.1)
            ref = [radiance_brute(m, Material(kd=(0, 0, 0), ks=(1, 1, 1), roughness=a, ior=1.5), n, v) for a in alphas]
            d_ref = np.log(ref[1] / ref[0])
            for (lr, la), pixels in (((4, 6), 2.0), ((6, 8), None), ((6, 8), 2.0), ((16, 24), 2.0)):
                fconf = forward.ForwardConf(lobe_radial=lr, lobe_azimuth=la, lobe_footprint_pixels=pixels)
                env = forward.Environment.from_latlong(m, fconf)
                t0 = time.perf_counter()
                got = [forward.render(env, n, v, (0, 0, 0), (1, 1, 1), a, 1.5, fconf) for a in alphas]
                sec = (time.perf_counter() - t0) / 2
                rows.append({"config": f"forward {name}, alpha {alpha}, lobe {lr}x{la} "
                                       f"{'prefiltered' if pixels else 'point'}",
                             "seconds_per_1000": 1000 * sec / len(n),
                             "S_rms_%": 100 * float(np.sqrt(np.mean((got[1] - ref[1]) ** 2) / np.mean(ref[1] ** 2))),
                             "dlnS_rms_%": 100 * float(np.sqrt(np.mean((np.log(got[1] / got[0]) - d_ref) ** 2)
                                                               / np.mean(d_ref ** 2)))})
    return rows


def fixture_rows(quick: bool) -> list[dict]:
    """fixtures/default from its true cameras: linearize + gather once, then the fit per lobe setting."""
    import json

    from fixtures.posed import posed_copy
    from core.capture import load_capture
    from core.inverse.samples import NoiseModel
    from core.samplefile import load_samples
    from stages import estimate, gather, linearize, pose, register

    root = Path(__file__).resolve().parents[1] / "fixtures"
    truth = json.loads((root / "truth" / "default.json").read_text())
    mat = truth["material"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cap, out = posed_copy(root / "captures" / "default", Path(tmp) / "cap", truth["cameras"]), Path(tmp) / "out"
        capture = load_capture(cap)
        for stage in (linearize, pose, register, gather):
            stage.run(stage.Conf(), capture, out)
        image, _ = estimate.inputs.read_known_lighting(capture, out)
        samples, _ = load_samples(out / "gather" / "samples.npz")
        sub = samples.subset(stratified_subset(samples, 8000))
        settings = (((6, 8), 2.0), ((6, 8), None)) if quick else (((4, 6), 2.0), ((6, 8), None), ((6, 8), 2.0),
                                                                  ((10, 16), None), ((10, 16), 2.0))
        for (lr, la), pixels in settings:
            fconf = forward.ForwardConf(lobe_radial=lr, lobe_azimuth=la, lobe_footprint_pixels=pixels)
            t0 = time.perf_counter()
            env = forward.Environment.from_latlong(estimate.inputs.fit_height(image, 256), fconf)
            if sub.vis is not None:
                env = env.with_visibility(sub.vis)
            fit = fit_brdf(BrdfProblem(env, sub, np.zeros(len(sub), int), 1, fconf, NoiseModel.fit(sub)),
                           "lambert+beckmann")
            rows.append({"config": f"fixture default, lobe {lr}x{la} {'prefiltered' if pixels else 'point'}",
                         "seconds": time.perf_counter() - t0,
                         "kd_err_%": 100 * float(np.max(np.abs(fit.kd[0] / np.array(mat["kd"]) - 1))),
                         "ks_err_%": 100 * float(np.max(np.abs(fit.ks / np.array(mat["ks"]) - 1))),
                         "rough_err_%": 100 * (fit.roughness / mat["roughness"] - 1),
                         "ior_err_%": 100 * (fit.ior / mat["ior"] - 1)})
    return rows


def run(quick: bool = False) -> list[dict]:
    truth_h = 32 if quick else 128
    n = 3000 if quick else 12000
    env_map = downsample_latlong(load_envmap(LIGHT), truth_h, 2 * truth_h)
    samples, _ = synthetic_samples(env_map, MAT, SyntheticScene(n_samples=n, map_height=truth_h, noise=0.01, seed=7))
    budgets = (1000, 3000) if quick else (2000, 8000, 12000)
    lobes = ((4, 6), (6, 8)) if quick else ((4, 6), (6, 8), (8, 12))
    heights = (32,) if quick else (64, 128)
    prefilters = (None, 2.0)
    default = forward.ForwardConf()
    rows = []
    for height in heights:
        fmap = downsample_latlong(env_map, height, 2 * height) if height < truth_h else env_map
        for (lr, la), pixels in ((lobe, p) for lobe in lobes for p in prefilters):
            fconf = dataclasses.replace(default, lobe_radial=lr, lobe_azimuth=la, lobe_footprint_pixels=pixels)
            env = forward.Environment.from_latlong(fmap, fconf)
            for budget in budgets:
                sub = samples.subset(stratified_subset(samples, budget))
                t0 = time.perf_counter()
                fit = fit_brdf(BrdfProblem(env, sub, np.zeros(len(sub), int), 1, fconf), "lambert+beckmann")
                row = {"config": f"map {height} rows, lobe {lr}x{la} {'prefiltered' if pixels else 'point'}, "
                                 f"{len(sub)} samples",
                       "map_rows": height, "lobe_nodes": lr * la, "prefilter": pixels, "samples": len(sub),
                       "seconds": time.perf_counter() - t0, **_errors(fit),
                       "default": (lr, la) == (default.lobe_radial, default.lobe_azimuth) and budget == 8000
                       and height == truth_h and pixels == default.lobe_footprint_pixels}
                rows.append(row)
    _pareto(rows)
    for glossy, known in ((True, True), (False, True), (True, False)):
        rows.append(stage_timing(200_000 if quick else 2_000_000, glossy, known))
    return rows + forward_rows(quick) + fixture_rows(quick)
