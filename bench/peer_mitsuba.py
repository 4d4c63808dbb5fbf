"""Benchmark against a peer: Mitsuba 3's differentiable rendering fits the same material
(kd, ks, roughness) with the known lighting, on the same photos, and the time each method
needs to reach the same parameter error is compared.

The photos are the default fixture capture (fixtures/captures/default with its truth
cameras; rendered into bench/out/peer from fixtures.cases' "default" case when the
committed photos are absent). Both methods start from the same linear photos: the
pipeline's linearize stage runs once, then

- ours: the gather and estimate stages (pipeline.run, given poses). Its time is gather's
  wall time plus estimate's, without estimate's re-renders for the report;
- peer: set up as Mitsuba's own inverse-rendering tutorials do: the `prb` integrator
  (path replay backpropagation; max_depth 2, direct light, as the fixtures were
  rendered), Adam, a few spp per pass, an L2 loss on linear radiance over the object's
  pixels of every view (gather's object mask and linearize's validity mask), the
  parameters clamped to their valid range after each step. The scene is the capture's
  mesh, its context meshes (occluders) and its known envmap; each sensor is the true
  camera, cropped to the object. The material is Mitsuba's blendbsdf of diffuse and
  roughconductor (Beckmann) with a fixed weight w, so kd = (1 - w) R_d and ks = w R_s
  (fixtures.mitsuba_scene.blend_weights). The peer is given the true ior (Fresnel eta),
  which ours estimates as well.

Parameter error = the largest of the scorer's kd, ks and roughness relative errors (%).
The peer's time to target is its time (scene load and JIT included) when its error
first falls to ours; the ratios are that time over ours, in wall time and in CPU time
of this process (all threads: on a shared machine CPU time is the steadier clock).
The peer's trajectory is kept in its row: [wall s, CPU s, error %, loss] per Adam step.

    python -m bench peer_mitsuba [--quick]
"""

from __future__ import annotations

import dataclasses
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.stability import SCRATCH, subset_capture, synthetic_capture
from fixtures.cases import CASES
from core.camera import load_cameras
from core.capture import load_capture
from core.errors import CaptureError
from core.files import read_json
from core.reflect.latlong import load_envmap
from pipeline.run import Options, run_pipeline
from pipeline.score import relative_pct, score
from core.linear import read_linear

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "fixtures" / "captures" / "default"
FIXTURE_TRUTH = ROOT / "fixtures" / "truth" / "default.json"


@dataclass(frozen=True)
class PeerConf:
    """How the Mitsuba peer is run."""

    spp: int = 16
    """Samples per pixel of each forward and gradient pass (the tutorials use 4-32)."""
    learning_rate: float = 0.05
    """Adam's first step size, in parameter units (reflectances and alpha are all O(0.1-1));
    the tutorials' value for reflectance fits."""
    learning_rate_decay: float = 0.92
    """Step size multiplier per Adam step: with a constant 0.05 Adam's steps keep alpha
    oscillating by ~0.05 (25 % of 0.2) around its optimum (measured), so it decays."""
    learning_rate_min: float = 0.005
    """Floor of the decayed step size."""
    max_iterations: int = 200
    """Adam steps at most (each renders every view once)."""
    max_seconds: float = 1800.0
    """Wall-time budget of the peer, setup included."""
    max_cpu_seconds: float = 400.0
    """CPU-time budget of the peer (all threads), setup included: the budget that means
    the same on a loaded machine."""
    blend_weight: float = 0.4
    """blendbsdf weight w: R_d = kd / (1 - w), R_s = ks / w stay in [0, 1] for kd <= 0.6, ks <= 0.4."""
    start_kd: float = 0.3
    """Starting kd (grey) of both methods' comparison (ours needs no start: it grids roughness)."""
    start_ks: float = 0.05
    """Starting ks (grey)."""
    start_roughness: float = 0.5
    """Starting Beckmann alpha: a node of ours' log grid over [0.02, 1] (7 nodes)."""
    alpha_range: tuple[float, float] = (0.02, 1.0)
    """Clamp of alpha after each step: ours' search range."""
    crop_margin: int = 2
    """Pixels around the object's bounding box kept in each sensor's crop."""


def _prepare(root: Path, views: int | None) -> tuple[Path, Path]:
    """A copy of the default capture (first `views` photos) with its true cameras as [poses]."""
    photos = sorted((FIXTURE / "photos").glob("*.dng")) if FIXTURE.is_dir() else []
    if not photos or not FIXTURE_TRUTH.is_file():
        case = CASES["default"]
        if views is not None:
            case = dataclasses.replace(case, views=views)
        return synthetic_capture(case, root / "rendered")
    cap = subset_capture(FIXTURE, root / "capture", views, read_json(FIXTURE_TRUTH)["cameras"], given_poses=True)
    return cap, FIXTURE_TRUTH


def parameter_error(kd, ks, roughness, truth_material: dict) -> dict:
    """The scorer's relative errors (%) of kd, ks (RGB norms) and roughness, and their maximum."""
    e = {"kd_rel_pct": relative_pct(np.asarray(kd), np.asarray(truth_material["kd"], float)),
         "ks_rel_pct": relative_pct(np.asarray(ks), np.asarray(truth_material["ks"], float)),
         "roughness_rel_pct": 100.0 * abs(roughness - truth_material["roughness"]) / truth_material["roughness"]}
    e["error_pct"] = max(e.values())
    return e


def _cpu_s() -> float:
    """CPU seconds of this process, all threads: on a shared machine a fairer clock than
    wall time, which also counts the other jobs' share of the cores."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _ours(cap: Path, run_dir: Path, truth_path: Path) -> dict:
    """linearize (and the given poses), then gather + estimate timed on their own; the
    estimate's re-renders for the report are switched off (they are not part of the fit)."""
    run_pipeline(cap, run_dir, force=True, report=False, stages=("linearize", "pose", "register"))
    no_render = Options(flags={"estimate": {"render": False}})
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    run_pipeline(cap, run_dir, no_render, force=True, report=False, stages=("gather", "estimate"))
    wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
    m = score(run_dir, truth_path)["material"]
    err = {k: m[k] for k in ("kd_rel_pct", "ks_rel_pct", "roughness_rel_pct")}
    err["error_pct"] = max(err.values())
    return {"seconds": wall, "cpu_s": cpu, "ior_rel_pct": m.get("ior_rel_pct"), **err}


def _scene(mi, capture, conf: PeerConf, cameras, crops):
    """The Mitsuba scene: object (blendbsdf), context occluders, envmap, one sensor per camera."""
    from fixtures import mitsuba_scene as ms

    lc = capture.conf.lighting
    env = load_envmap(capture.envmap)
    w = conf.blend_weight
    bsdf = {"type": "blendbsdf", "weight": w,
            "bsdf_0": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [conf.start_kd / (1 - w)] * 3}},
            "bsdf_1": {"type": "roughconductor", "distribution": "beckmann", "alpha": conf.start_roughness,
                       "eta": 1.5, "k": 0.0, "sample_visible": True,
                       "specular_reflectance": {"type": "rgb", "value": [conf.start_ks / w] * 3}}}
    scene = {"type": "scene", "integrator": {"type": "prb", "max_depth": 2, "hide_emitters": False},
             "emitter": ms.envmap_dict(mi, env, lc.scale, lc.rotation_deg),
             "object": {"type": capture.mesh.suffix.lstrip(".").lower(), "filename": str(capture.mesh), "bsdf": bsdf}}
    for i, c in enumerate(capture.context):
        scene[f"context{i}"] = {"type": c.suffix.lstrip(".").lower(), "filename": str(c),
                                "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0] * 3}}}
    for i, (cam, crop) in enumerate(zip(cameras, crops)):
        fx, fy, cx, cy = cam.params[:4]
        view = ms.PinholeView(cam.width, cam.height, fx, cx, cy, tuple(map(tuple, np.asarray(cam.R).tolist())),
                              tuple(np.asarray(cam.t).tolist()))
        sensor = ms.sensor_dict(mi, view, conf.spp, seed=i)
        r0, r1, c0, c1 = crop
        sensor["film"].update(crop_offset_x=c0, crop_offset_y=r0, crop_width=c1 - c0, crop_height=r1 - r0)
        scene[f"sensor{i}"] = sensor
    return mi.load_dict(scene)


def _targets(run_dir: Path, cameras, margin: int):
    """Per view: crop (r0, r1, c0, c1), target radiance (h, w, 3) and pixel weights (h, w, 1)."""
    crops, targets, weights = [], [], []
    for cam in cameras:
        name = Path(cam.photo).stem
        lin = read_linear(run_dir / "linear" / f"{name}.exr")
        maps = np.load(run_dir / "gather" / "maps" / f"{name}.npz")
        if float(maps["downscale"]) != 1.0:
            raise CaptureError(f"{run_dir / 'linear' / (name + '.exr')}: downscaled; the peer needs full-size "
                               "linear photos (run linearize without max_size)")
        mask = maps["object"] & lin.mask & ~maps["edge"]
        rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
        crop = (max(int(rows[0]) - margin, 0), min(int(rows[-1]) + 1 + margin, cam.height),
                max(int(cols[0]) - margin, 0), min(int(cols[-1]) + 1 + margin, cam.width))
        r0, r1, c0, c1 = crop
        crops.append(crop)
        targets.append(np.ascontiguousarray(np.where(mask[:, :, None], lin.rgb, 0.0)[r0:r1, c0:c1], np.float32))
        weights.append(np.ascontiguousarray(mask[r0:r1, c0:c1, None], np.float32))
    return crops, targets, weights


def run_peer(cap: Path, run_dir: Path, truth_material: dict, target_error: float, conf: PeerConf) -> dict:
    """Adam on (R_d, R_s, alpha) until the parameter error reaches `target_error` or the budget ends."""
    from fixtures import mitsuba_scene as ms

    t0, cpu0 = time.perf_counter(), _cpu_s()
    mi = ms.load_mitsuba("llvm_ad_rgb")
    import drjit as dr

    capture = load_capture(cap)
    cameras = load_cameras(cap / "cameras.json")
    crops, targets, weights = _targets(run_dir, cameras, conf.crop_margin)
    scene = _scene(mi, capture, conf, cameras, crops)
    # The truth's ior, in place of the scene's placeholder: the peer fits kd, ks and alpha only.
    params = mi.traverse(scene)
    params["object.bsdf.bsdf_1.eta.value"] = float(truth_material["ior"])
    keys = {"rd": "object.bsdf.bsdf_0.reflectance.value", "rs": "object.bsdf.bsdf_1.specular_reflectance.value",
            "alpha": "object.bsdf.bsdf_1.alpha.value"}
    opt = mi.ad.Adam(lr=conf.learning_rate)
    for k in keys.values():
        opt[k] = params[k]
    params.update(opt)
    sensors = scene.sensors()
    tgt = [mi.TensorXf(t) for t in targets]
    wts = [mi.TensorXf(w) for w in weights]
    n_pixels = float(sum(w.sum() for w in weights))
    w = conf.blend_weight

    def current():
        rd = np.array(params[keys["rd"]], dtype=np.float64).ravel()
        rs = np.array(params[keys["rs"]], dtype=np.float64).ravel()
        alpha = float(np.array(params[keys["alpha"]]).ravel()[0])
        return (1 - w) * rd, w * rs, alpha

    setup_s = time.perf_counter() - t0
    trajectory = []
    reached = None
    for it in range(conf.max_iterations):
        loss_total = 0.0
        for i, sensor in enumerate(sensors):
            img = mi.render(scene, params, sensor=sensor, spp=conf.spp, seed=it * len(sensors) + i)
            loss = dr.sum(wts[i] * dr.square(img - tgt[i]), axis=None) / n_pixels
            dr.backward(loss)
            loss_total += float(loss.array[0]) if hasattr(loss, "array") else float(loss)
        opt.step()
        opt.set_learning_rate(max(conf.learning_rate * conf.learning_rate_decay ** (it + 1), conf.learning_rate_min))
        opt[keys["rd"]] = dr.clip(opt[keys["rd"]], 0.0, 1.0)
        opt[keys["rs"]] = dr.clip(opt[keys["rs"]], 0.0, 1.0)
        opt[keys["alpha"]] = dr.clip(opt[keys["alpha"]], *conf.alpha_range)
        params.update(opt)
        kd, ks, alpha = current()
        err = parameter_error(kd, ks, alpha, truth_material)
        elapsed, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        trajectory.append([round(elapsed, 3), round(cpu, 3), round(err["error_pct"], 4), loss_total])
        if reached is None and err["error_pct"] <= target_error:
            reached = (elapsed, cpu)
            break
        if elapsed > conf.max_seconds or cpu > conf.max_cpu_seconds:
            break
    kd, ks, alpha = current()
    err = parameter_error(kd, ks, alpha, truth_material)
    return {"setup_s": setup_s, "iterations": len(trajectory), "seconds": time.perf_counter() - t0,
            "cpu_s": _cpu_s() - cpu0, "seconds_to_ours": None if reached is None else reached[0],
            "cpu_s_to_ours": None if reached is None else reached[1], "kd": kd.tolist(), "ks": ks.tolist(),
            "roughness": alpha, "best_error_pct": min(t[2] for t in trajectory), "trajectory": trajectory, **err}


def run(quick: bool = False) -> list[dict]:
    """Two rows (ours, peer) and the ratio; quick: 4 photos and a 120 s peer budget."""
    root = SCRATCH / ("peer_quick" if quick else "peer")
    views = 4 if quick else None
    conf = PeerConf(max_iterations=40, max_seconds=120.0, max_cpu_seconds=60.0) if quick else PeerConf()
    cap, truth_path = _prepare(root, views)
    truth_material = read_json(truth_path)["material"]
    run_dir = root / "run"
    ours = _ours(cap, run_dir, truth_path)
    peer = run_peer(cap, run_dir, truth_material, ours["error_pct"], conf)
    return table(ours, peer, conf, truth_path, len(load_cameras(cap / "cameras.json")))


def table(ours: dict, peer: dict, conf: PeerConf, truth_path: Path, photos: int) -> list[dict]:
    """The two rows (ours, peer) from their measurements."""
    base = {"capture": truth_path.stem, "photos": photos, "target_error_pct": ours["error_pct"]}

    def ratio(peer_value, ours_value):
        return None if peer_value is None else peer_value / ours_value

    return [
        {**base, "method": "ours (gather+estimate)", "wall_s_to_target": ours["seconds"],
         "cpu_s_to_target": ours["cpu_s"], "wall_ratio": 1.0, "cpu_ratio": 1.0, "error_pct": ours["error_pct"],
         "kd_rel_pct": ours["kd_rel_pct"], "ks_rel_pct": ours["ks_rel_pct"],
         "roughness_rel_pct": ours["roughness_rel_pct"],
         "notes": f"one run to convergence; also fits ior ({ours['ior_rel_pct']:.3g} % error)"},
        {**base, "method": f"mitsuba prb+Adam ({conf.spp} spp)", "wall_s_to_target": peer["seconds_to_ours"],
         "cpu_s_to_target": peer["cpu_s_to_ours"], "wall_ratio": ratio(peer["seconds_to_ours"], ours["seconds"]),
         "cpu_ratio": ratio(peer["cpu_s_to_ours"], ours["cpu_s"]), "error_pct": peer["error_pct"],
         "kd_rel_pct": peer["kd_rel_pct"], "ks_rel_pct": peer["ks_rel_pct"],
         "roughness_rel_pct": peer["roughness_rel_pct"],
         "notes": (f"{peer['iterations']} Adam steps in {peer['seconds']:.0f} s wall / {peer['cpu_s']:.0f} s CPU, "
                   f"setup {peer['setup_s']:.1f} s, best error {peer['best_error_pct']:.3g} %; given the true ior"
                   + ("" if peer["seconds_to_ours"] is not None else
                      f"; did not reach ours within {conf.max_seconds:.0f} s wall, {conf.max_cpu_seconds:.0f} s CPU, "
                      f"{conf.max_iterations} steps")),
         "trajectory": peer["trajectory"]},
    ]


if __name__ == "__main__":
    import argparse
    import json

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    for row in run(args.quick):
        print(json.dumps({k: v for k, v in row.items() if k != "trajectory"}, default=str))
