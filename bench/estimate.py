"""Known-lighting BRDF recovery: time against error over the fit's sample budget, the
angular resolution of the specular term (lobe nodes) and of the lighting map, as a
Pareto table; plus the estimate stage's wall time on 2 million samples.

Truth: radiance of a sphere under the sunset map (the hardest: a small bright sun)
from pipeline.reflect.brute.radiance_brute over the map at `TRUTH_H` rows, 1 % noise
(pipeline.inverse.synthetic). Errors are relative, in percent, of kd (worst channel),
ks (worst channel), roughness and ior. A row is on the Pareto front when no other row
is both faster and at least as accurate in the worst of the four errors.

`python -m bench estimate [--quick]`; `run(quick)` returns the rows.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.inverse import forward
from pipeline.inverse.basis import downsample_latlong
from pipeline.inverse.brdf_fit import BrdfProblem, fit_brdf
from pipeline.inverse.samples import stratified_subset
from pipeline.inverse.synthetic import SyntheticScene, synthetic_samples
from pipeline.reflect.latlong import load_envmap
from pipeline.reflect.microfacet import Material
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


def stage_timing(n: int) -> dict:
    """Wall time of stages.estimate.run on n synthetic samples (diffuse radiance, known lighting)."""
    from pipeline.capture import load_capture
    from pipeline.files import write_exr
    from stages import estimate

    rng = np.random.default_rng(0)
    env_map = downsample_latlong(load_envmap(LIGHT), 64, 128)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    view = normal + rng.normal(size=(n, 3)) * 0.5
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    env = forward.Environment.from_latlong(env_map)
    rad = 0.5 / np.pi * env.irradiance(normal)
    with tempfile.TemporaryDirectory() as tmp:
        data, out = Path(tmp) / "cap", Path(tmp) / "out"
        (data / "photos").mkdir(parents=True)
        (data / "object.ply").write_text("ply\n")
        (data / "photos" / "a.dng").write_bytes(b"raw")
        write_exr(data / "env.exr", np.ascontiguousarray(env_map, dtype=np.float32))
        (data / "capture.toml").write_text('[lighting]\nenvmap = "env.exr"\n[material]\nmodel = "lambert+beckmann"\n'
                                           'textured = "false"\n')
        (out / "gather").mkdir(parents=True)
        np.savez(out / "gather" / "samples.npz", normal=normal.astype(np.float32), view=view.astype(np.float32),
                 radiance=rad.astype(np.float32), variance=np.full((n, 3), 1e-4, np.float32),
                 photo=(np.arange(n) % 8).astype(np.int32), weight=np.ones(n, np.float32),
                 uv=np.full((n, 2), np.nan, np.float32), photos=np.array([f"v{i}" for i in range(8)]))
        t0, c0 = time.perf_counter(), time.process_time()
        estimate.run(estimate.Conf(render=False), load_capture(data), out, force=True)
        # The machine is shared: CPU time (this process, all threads) beside the wall time.
        return {"config": f"stage, {n} samples", "seconds": time.perf_counter() - t0,
                "cpu_seconds": time.process_time() - c0}


def run(quick: bool = False) -> list[dict]:
    truth_h = 32 if quick else 64
    n = 3000 if quick else 12000
    env_map = downsample_latlong(load_envmap(LIGHT), truth_h, 2 * truth_h)
    samples, _ = synthetic_samples(env_map, MAT, SyntheticScene(n_samples=n, map_height=truth_h, noise=0.01, seed=7))
    budgets = (1000, 3000) if quick else (2000, 8000, 12000)
    lobes = ((4, 6), (6, 8)) if quick else ((4, 6), (6, 8), (8, 12))
    heights = (32,) if quick else (32, 64)
    default = forward.ForwardConf()
    rows = []
    for height in heights:
        fmap = downsample_latlong(env_map, height, 2 * height) if height < truth_h else env_map
        for lr, la in lobes:
            fconf = dataclasses.replace(default, lobe_radial=lr, lobe_azimuth=la)
            env = forward.Environment.from_latlong(fmap, fconf)
            for budget in budgets:
                sub = samples.subset(stratified_subset(samples, budget))
                t0 = time.perf_counter()
                fit = fit_brdf(BrdfProblem(env, sub, np.zeros(len(sub), int), 1, fconf), "lambert+beckmann")
                row = {"config": f"map {height} rows, lobe {lr}x{la}, {len(sub)} samples",
                       "map_rows": height, "lobe_nodes": lr * la, "samples": len(sub),
                       "seconds": time.perf_counter() - t0, **_errors(fit),
                       "default": (lr, la) == (default.lobe_radial, default.lobe_azimuth) and budget == 8000
                       and height == 64}
                rows.append(row)
    _pareto(rows)
    rows.append(stage_timing(200_000 if quick else 2_000_000))
    return rows
