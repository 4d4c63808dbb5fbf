"""Stage estimate end to end on a synthetic capture: samples from the brute-force
integrator (core.reflect.brute) under a real map, known and unknown lighting."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core.capture import load_capture
from core.errors import CaptureError
from core.files import read_exr, write_exr
from core.inverse.basis import downsample_latlong, latlong_directions
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material
from fixtures import LIGHTING
from stages import estimate

TOL = {
    # Known lighting, 1 % noise, 2400 samples, truth summed over a 16x32 map, fit on its 16-row map:
    "kd_rel": 0.01,          # target of issue 7
    "ks_rel": 0.05,          # target of issue 7
    "roughness_rel": 0.03,   # target of issue 7
    "ior_rel": 0.05,         # target of issue 7
    # Unknown lighting, lambert, after the best per-channel scale:
    "kd_unknown_rel": 0.02,  # target of issue 7
    "sh2_rel": 0.05,         # order <= 2 lighting, relative to the coefficient vector's norm
    "render_rel": 0.02,      # re-render vs noiseless truth, RMS relative
}
LIGHT = str(LIGHTING / "sunset.exr")
MAP_H = 32


def make_run(tmp_path, material, toml, scene):
    data = tmp_path / "cap"
    (data / "photos").mkdir(parents=True)
    (data / "object.ply").write_text("ply\n")
    (data / "photos" / "a.dng").write_bytes(b"raw")
    env = downsample_latlong(load_envmap(LIGHT), MAP_H, 2 * MAP_H)
    write_exr(data / "env.exr", np.ascontiguousarray(env, dtype=np.float32))
    (data / "capture.toml").write_text(toml)
    samples, truth = synthetic_samples(env, material, scene)
    out = tmp_path / "out"
    (out / "gather" / "maps").mkdir(parents=True)
    np.savez(out / "gather" / "samples.npz", normal=samples.normal, view=samples.view, radiance=samples.radiance,
             variance=samples.variance, photo=samples.photo.astype(np.int32), weight=samples.weight,
             uv=np.full_like(samples.uv, np.nan), photos=np.array(["a"]), vis_dirs=np.zeros((0, 3)),
             visibility=np.zeros((len(samples), 0), np.uint8), nbins=np.int64(1))
    # A 96x192 "view" whose pixels are the directions of a sphere seen from +X (1.9 deg
    # per pixel: estimate's pixel-footprint rule for roughness reads these maps).
    d = latlong_directions(96, 192)
    normal = np.where(d[..., :1] > 0.1, d, np.nan).astype(np.float32)
    view = np.broadcast_to(np.array([1.0, 0.0, 0.0], np.float32), d.shape).copy()
    np.savez(out / "gather" / "maps" / "a.npz", normal=normal, view=view, uv=np.full(d.shape[:2] + (2,), np.nan),
             object=np.isfinite(normal[..., 0]))
    return data, out, env, truth, samples


SCENE = SyntheticScene(n_samples=2400, n_photos=6, elevation_deg=20, map_height=MAP_H, noise=0.01, seed=3)


def test_known_lighting_recovers_material(tmp_path):
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
    data, out, env, truth, _ = make_run(tmp_path, mat, '[lighting]\nenvmap = "env.exr"\n', SCENE)
    result = estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["model"] == "lambert+beckmann"
    np.testing.assert_allclose(m["kd"], mat.kd, rtol=TOL["kd_rel"])
    np.testing.assert_allclose(m["ks"], mat.ks, rtol=TOL["ks_rel"])
    assert abs(m["roughness"] / mat.roughness - 1) < TOL["roughness_rel"]
    assert abs(m["ior"] / mat.ior - 1) < TOL["ior_rel"] or not m["identifiable"]["ior"]
    assert m["scale_known"] is True and m["identifiable"]["kd"] and m["identifiable"]["roughness"]
    lj = json.loads((out / "lighting.json").read_text())
    assert lj["estimated"] is False and len(lj["sh"]) == (lj["sh_order"] + 1) ** 2
    rec = json.loads((out / "estimate" / "estimate.json").read_text())
    assert rec["residual"]["rms_relative"] < TOL["render_rel"]
    assert "bic" in rec["selection"]
    img, _, _ = read_exr(out / "estimate" / "render" / "a.exr")
    assert img.shape == (96, 192, 3) and np.all(np.isfinite(img)) and img.max() > 0
    again = estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    assert again.skipped and not result.skipped


def test_no_grazing_views_flag_ior(tmp_path):
    """Views within 40 deg of the normal: F(ior) is nearly flat there, so ior must be
    reported as not identifiable, with a warning, never as a confident number."""
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
    data, out, env, truth, samples = make_run(tmp_path, mat, '[lighting]\nenvmap = "env.exr"\n', SCENE)
    keep = np.sum(samples.normal * samples.view, axis=1) > math.cos(math.radians(40))
    with np.load(out / "gather" / "samples.npz") as z:
        arrays = {k: z[k] for k in z.files}
    for k in ("normal", "view", "radiance", "variance", "photo", "weight", "uv"):
        arrays[k] = arrays[k][keep]
    arrays["visibility"] = arrays["visibility"][keep]
    np.savez(out / "gather" / "samples.npz", **arrays)
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["identifiable"]["ior"] is False and m["uncertainty"]["ior"] is None
    assert any("ior is not determined" in w for w in m["warnings"])
    assert np.all(np.isfinite(m["kd"])) and np.isfinite(m["roughness"])


def test_unknown_lighting_lambert(tmp_path):
    mat = Material(kd=(0.7, 0.5, 0.35), ks=(0.0, 0.0, 0.0), roughness=0.3, ior=1.5, model="lambert")
    data, out, env, truth, samples = make_run(tmp_path, mat, '[material]\nmodel = "lambert"\n', SCENE)
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    lj = json.loads((out / "lighting.json").read_text())
    assert m["scale_known"] is False and lj["estimated"] is True and lj["identifiable_order"] <= 2
    assert any("scale" in w for w in m["warnings"])
    from core.reflect.sh import sh_project_latlong
    true_sh = sh_project_latlong(env, 2)
    est_sh = np.asarray(lj["sh"])
    kd = np.asarray(m["kd"])
    # Best per-channel scale s_c: kd_true = s_c kd_est, L_true = L_est / s_c.
    s = np.asarray(mat.kd) / kd
    rel = np.linalg.norm(est_sh / s - true_sh, axis=0) / np.linalg.norm(true_sh, axis=0)
    assert np.all(rel < TOL["sh2_rel"]), rel
    # The scale that matches the lighting's DC must also match kd.
    s_light = true_sh[0] / est_sh[0]
    np.testing.assert_allclose(kd / s_light, mat.kd, rtol=TOL["kd_unknown_rel"])


def test_missing_samples_is_a_capture_error(tmp_path):
    data = tmp_path / "cap"
    (data / "photos").mkdir(parents=True)
    (data / "object.ply").write_text("ply\n")
    (data / "photos" / "a.dng").write_bytes(b"raw")
    (data / "capture.toml").write_text("")
    with pytest.raises(CaptureError, match="samples.npz"):
        estimate.run(estimate.PRESETS["default"], load_capture(data), tmp_path / "out")


FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.mark.parametrize("name", ["default", "few_views", "glossy_unknown", "textured", "matte_unknown"])
def test_fixture_from_truth_poses_meets_targets(tmp_path, name):
    """Regression on committed Mitsuba fixtures, the whole run from the truth poses (20-90 s
    each), scored by pipeline.score against fixtures/truth/NAME.json with its
    ACCURACY_TARGETS. The fixtures carry the light the cards bounce (max_depth 6), which the
    estimate's near field models; default, the glossy sphere over cards, misses the roughness
    target under the distant-only model (bench/README.md "nearfield"). few_views: 3 photos,
    known lighting. glossy_unknown: unknown lighting, scored after the best per-channel
    scale; its roughness determined by its lighting-marginalized SE, its ior held.
    matte_unknown: a Lambertian sphere under unknown lighting over cards, where a lobe
    improves the fit (BIC) by absorbing the cards' light, in one colour channel only, and
    neither its ks nor its width is determined: lambert is reported, the lobe kept as
    evidence, and the order <= 2 lighting meets its 5 % target (with the lobe it missed it).
    textured: kd.exr's median per-texel error; the shared lobe must be reported as
    determined, with SEs that cover its errors (3 sigma). Measured errors: bench/README.md."""
    from pipeline import score as scoring

    from fixtures.posed import posed_copy

    truth = FIXTURES / "truth" / f"{name}.json"
    cap = posed_copy(FIXTURES / "captures" / name, tmp_path / "cap", truth=truth)
    out = tmp_path / "out"
    # `run` with [poses] path: pose is skipped, register takes the given cameras.
    done = subprocess.run([sys.executable, "-m", "pipeline", "run", str(cap), "--out", str(out)],
                          cwd=FIXTURES.parent, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    scores = scoring.score(out, truth)
    targets = {k: v for k, v in scoring.targets_for(scores).items() if k.endswith("_rel_pct") or "lighting" in k}
    assert scoring.failures(scores, targets) == []
    m = json.loads((out / "material.json").read_text())
    assert all(np.isfinite(m["kd"])) and m["identifiable"]["kd"]
    # run.json records the model choice and its evidence (issue 7: "in run.json").
    metrics = json.loads((out / "run.json").read_text())["stages"]["estimate"]["metrics"]
    chosen = metrics["selection"]["chosen"]
    assert chosen.split()[0] == m["model"] and metrics["selection"]["criterion"]
    assert (metrics["texture_resolution"] is not None) == ("kd_texture" in m) == chosen.endswith("textured")
    if name == "default":
        # Over the cards the lobe is determined once their light is modelled (issue 19: the
        # distant-only model reported ks, roughness and ior not identifiable on glossy_known).
        assert m["scale_known"] and all(m["identifiable"][k] for k in ("kd", "ks", "roughness", "ior"))
    elif name == "few_views":
        assert m["identifiable"]["roughness"] and m["scale_known"]
    elif name == "textured":
        assert m["kd_texture"] == "kd.exr" and m["identifiable"]["ks"] and m["identifiable"]["roughness"]
        t = json.loads(truth.read_text())["material"]
        z_ks = np.abs(np.asarray(m["ks"]) - t["ks"]) / np.asarray(m["uncertainty"]["ks"])
        z_a = abs(m["roughness"] - t["roughness"]) / m["uncertainty"]["roughness"]
        assert np.all(z_ks < 3) and z_a < 3, (z_ks, z_a)
    elif name == "matte_unknown":
        assert m["model"] == "lambert" and not m["scale_known"] and "lighting_rel_l2" in targets, targets
        over = metrics["selection"].get("overruled")
        assert metrics["selection"]["chosen"] == "lambert" and (over is None or over["model"] == "lambert+beckmann")
    else:
        assert not m["scale_known"] and "lighting_rel_l2" in targets, targets
        # Its roughness (the lobe under 1.5 basis pixels) is judged by its lighting-marginalized
        # SE, which determines it here and covers its error (3 sigma); the ior is not determined
        # under unknown lighting: its SE holds the lighting fixed, and was 4x narrower than its
        # error (1.579 +- 0.005 for 1.6).
        t = json.loads(truth.read_text())["material"]
        assert m["identifiable"]["roughness"], m["warnings"] if "warnings" in m else m
        assert abs(m["roughness"] - t["roughness"]) < 3 * m["uncertainty"]["roughness"]
        assert not m["identifiable"]["ior"] and m["uncertainty"]["ior"] is None and m["ior_held"]
        # The lobe carries the lighting above order 2; where the run says those orders are
        # determined, its SEs (after the per-channel scale) cover the truth's: RMS z per order
        # 0.5-1.6 measured over orders 3-8, each band 2-20 % off.
        lj = json.loads((out / "lighting.json").read_text())
        true_sh = np.asarray(json.loads(truth.read_text())["lighting"]["sh"])
        est = np.asarray(lj["sh"])
        se = np.asarray([[np.inf if v is None else v for v in row] for row in lj["sh_se"]])
        scale = np.sum(est[:9] * true_sh[:9], 0) / np.sum(est[:9] ** 2, 0)
        assert lj["identifiable_order"] >= 3
        for band in range(3, min(lj["identifiable_order"], int(math.isqrt(len(true_sh))) - 1) + 1):
            b = slice(band * band, (band + 1) ** 2)
            z = np.sqrt(np.mean(((est[b] - true_sh[b] / scale) / se[b]) ** 2, axis=0))
            assert np.all(z < 3.0), (band, z)


def test_texture_under_unknown_lighting_is_flagged(tmp_path):
    """B = kd(x)/pi E(n(x)): a texture and the irradiance are confounded point by point, so a
    textured object under unknown lighting must not report a measured albedo or lighting."""
    mat = Material(kd=(0.7, 0.5, 0.35), ks=(0.0, 0.0, 0.0), roughness=0.3, ior=1.5, model="lambert")
    data, out, env, truth, samples = make_run(tmp_path, mat, '[material]\nmodel = "lambert"\ntextured = "true"\n',
                                              SCENE)
    with np.load(out / "gather" / "samples.npz") as z:
        arrays = {k: z[k] for k in z.files}
    n = arrays["normal"]
    arrays["uv"] = np.stack([np.arctan2(n[:, 1], n[:, 0]) / (2 * np.pi) + 0.5, 0.5 + 0.5 * n[:, 2]], axis=1)
    np.savez(out / "gather" / "samples.npz", **arrays)
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    lj = json.loads((out / "lighting.json").read_text())
    assert m["identifiable"]["kd"] is False and m["uncertainty"]["kd"] is None
    assert lj["identifiable_order"] == 0 and any("confounded" in w for w in m["warnings"])
    assert np.all(np.isfinite(m["kd"]))


def test_lobe_narrower_than_the_pixel_footprint_is_flagged(tmp_path):
    """The same known-lighting capture, its maps at 12x24 pixels (15 deg, 0.26 rad per
    pixel): a roughness-0.15 lobe is narrower than 3 pixels' normal change, so roughness is
    reported as an upper bound, not identifiable; pixel_normal_step reads the maps."""
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
    data, out, env, truth, _ = make_run(tmp_path, mat, '[lighting]\nenvmap = "env.exr"\n', SCENE)
    d = latlong_directions(12, 24)
    normal = np.where(d[..., :1] > 0.1, d, np.nan).astype(np.float32)
    np.savez(out / "gather" / "maps" / "a.npz", normal=normal, view=np.broadcast_to(
        np.array([1.0, 0.0, 0.0], np.float32), d.shape).copy(), uv=np.full(d.shape[:2] + (2,), np.nan),
        object=np.isfinite(normal[..., 0]))
    step = estimate.inputs.pixel_normal_step(out / "gather" / "maps", stride=1)
    assert abs(step - math.pi / 12) < 0.02  # the grid's 15 deg rows and (at the equator) columns
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["identifiable"]["roughness"] is False and m["uncertainty"]["roughness"] is None
    assert any("not resolved" in w for w in m["warnings"])


def test_undetermined_lobe_flags_its_shape(tmp_path):
    """A nearly matte sphere forced to lambert+beckmann under known lighting: ks is at the
    noise level, so neither roughness nor ior may be reported as measured."""
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.0005, 0.0005, 0.0005), roughness=0.3, ior=1.5)
    data, out, env, truth, _ = make_run(tmp_path, mat, '[lighting]\nenvmap = "env.exr"\n'
                                        '[material]\nmodel = "lambert+beckmann"\n', SCENE)
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["identifiable"]["ks"] is False
    assert m["identifiable"]["roughness"] is False and m["identifiable"]["ior"] is False
    assert m["uncertainty"]["roughness"] is None and np.all(np.isfinite(m["kd"]))


@pytest.mark.parametrize("model", ["lambert+beckmann", "lambert"])
def test_known_material_recovers_lighting(tmp_path, model):
    """[material] known (an extension of CAPTURE.md): the material given, the lighting estimated
    in its units, so without the per-channel scale. Brute-force samples under sunset; the order
    <= 2 lighting within TOL["sh2_rel"] (measured 0.16-0.27 % glossy, 0.04-0.25 % lambert), and
    only the orders the BRDF passes reported: <= 2 for a Lambertian material (measured 2), higher
    through a glossy lobe (8)."""
    glossy = model != "lambert"
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08) if glossy else (0.0, 0.0, 0.0), roughness=0.15,
                   ior=1.6, model=model)
    toml = '[material]\nknown = "known.json"\n'
    data, out, env, truth, samples = make_run(tmp_path, mat, toml, SCENE)
    given = {"model": model, "kd": list(mat.kd), "ks": list(mat.ks), "roughness": mat.roughness, "ior": mat.ior}
    (data / "known.json").write_text(json.dumps(given))
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    lj = json.loads((out / "lighting.json").read_text())
    assert m["scale_known"] is True and m["given"] == "known.json" and m["kd"] == list(mat.kd)
    assert lj["estimated"] is True
    assert (lj["identifiable_order"] > 2) if glossy else (lj["identifiable_order"] <= 2)
    from core.reflect.sh import sh_project_latlong
    true_sh = sh_project_latlong(env, 2)
    est_sh = np.asarray(lj["sh"])[:9]
    rel = np.linalg.norm(est_sh - true_sh, axis=0) / np.linalg.norm(true_sh, axis=0)
    assert np.all(rel < TOL["sh2_rel"]), rel
    # Above order 2 (glossy) the reported SEs cover the errors: RMS z per order 0.7-1.5 measured.
    full_sh = sh_project_latlong(env, lj["identifiable_order"])
    se = np.asarray([[np.inf if v is None else v for v in row] for row in lj["sh_se"]])
    for l in range(3, lj["identifiable_order"] + 1):
        b = slice(l * l, (l + 1) ** 2)
        z = np.sqrt(np.mean(((np.asarray(lj["sh"])[b] - full_sh[b]) / se[b]) ** 2, axis=0))
        assert np.all(z < 3.0), (l, z)
    metrics = json.loads((out / "estimate" / "estimate.json").read_text())["selection"]
    assert "given" in metrics["criterion"]


def test_known_material_bad_inputs_are_capture_errors(tmp_path):
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.0, 0.0, 0.0), roughness=0.3, ior=1.5, model="lambert")
    data, out, env, truth, samples = make_run(tmp_path, mat, '[material]\nknown = "known.json"\n', SCENE)
    with pytest.raises(CaptureError, match="known.json.*missing"):
        load_capture(data)
    (data / "known.json").write_text(json.dumps({"model": "lambert", "kd": [0.5, 0.5], "ks": [0, 0, 0]}))
    with pytest.raises(CaptureError, match="known.json: kd must be 3"):
        load_capture(data)
    (data / "known.json").write_text(json.dumps({"model": "lambert", "kd": [0.5] * 3, "kd_texture": "kd.exr"}))
    with pytest.raises(CaptureError, match="textured material"):
        load_capture(data)
    (data / "known.json").write_text(json.dumps({"model": "lambert+beckmann", "kd": [0.5] * 3, "ks": [0.1] * 3,
                                                 "roughness": 0.2, "ior": 0.9}))
    with pytest.raises(CaptureError, match="ior must be"):
        load_capture(data)
    (data / "capture.toml").write_text('[material]\nknown = "known.json"\n[lighting]\nenvmap = "env.exr"\n')
    with pytest.raises(CaptureError, match="nothing to estimate"):
        load_capture(data)
    (data / "capture.toml").write_text('[material]\nknown = "known.json"\ntextured = "true"\n')
    with pytest.raises(CaptureError, match="homogeneous"):
        load_capture(data)


@pytest.mark.parametrize("ks, ior, held", [(0.08, 1.6, 1.5), (0.9, 2.2, None)])
def test_an_undetermined_ior_is_held_and_ks_f0_reported(tmp_path, ks, ior, held):
    """Where the views do not determine ior (here by asking for views beyond any photo's:
    min_grazing_deg 90), material.json holds it (ior_held) at estimate.held_ior, reports the
    measured ks x F0(ior) (ks_f0) within 3 of its standard errors of the truth's, and ks as
    ks_f0 / F0(held). A lobe too strong for ks <= 1 at 1.5 (ks 0.9 at ior 2.2: ks_f0 0.126)
    raises the held ior until ks = 1 instead. F0 in closed form, independent of the model."""
    import dataclasses

    f0 = lambda mu: ((mu - 1) / (mu + 1)) ** 2  # noqa: E731
    kd = (0.6, 0.45, 0.3) if ks < 0.5 else (0.08, 0.06, 0.05)
    mat = Material(kd=kd, ks=(ks,) * 3, roughness=0.15, ior=ior)
    data, out, env, truth, _ = make_run(tmp_path, mat, '[lighting]\nenvmap = "env.exr"\n', SCENE)
    estimate.run(dataclasses.replace(estimate.PRESETS["default"], min_grazing_deg=90.0), load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["ior_held"] and not m["identifiable"]["ior"] and m["uncertainty"]["ior"] is None
    z = (np.asarray(m["ks_f0"]) - ks * f0(ior)) / np.asarray(m["uncertainty"]["ks_f0"])
    assert np.all(np.abs(z) < 3), z
    if held is not None:
        assert m["ior"] == held
    else:
        assert m["ior"] > 1.5 and max(m["ks"]) == pytest.approx(1.0, rel=1e-6)
    np.testing.assert_allclose(np.asarray(m["ks"]) * f0(m["ior"]), m["ks_f0"], rtol=1e-9)


@pytest.mark.parametrize("light, roughness", [("sunset", 0.55), ("studio", 0.45)])
def test_unknown_lighting_lobe_is_never_confidently_wrong(tmp_path, monkeypatch, light, roughness):
    """Unknown lighting on brute-force samples where the profile's lobe is off (sunset 0.55:
    roughness 0.47, ks 25 % low; studio 0.45: 0.40, its area lights beyond the basis, reduced
    chi^2 ~2.6): each of ks and roughness is flagged, or within 3 of its reported SEs of the
    truth after the best per-channel scale. Without estimate.unknown_roughness_rel_se and
    max_unknown_reduced_chi2 both were reported as determined: sunset roughness 0.474 +- 0.011
    (7 SEs off), ks 0.061 +- 0.003 (6); studio roughness 0.399 +- 0.003 (17)."""
    monkeypatch.setattr(sys.modules[__name__], "LIGHT", str(LIGHTING / f"{light}.exr"))
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=roughness, ior=1.6)
    data, out, env, truth, samples = make_run(tmp_path, mat, '[material]\nmodel = "lambert+beckmann"\n', SCENE)
    estimate.run(estimate.PRESETS["default"], load_capture(data), out)
    m = json.loads((out / "material.json").read_text())
    assert m["model"] == "lambert+beckmann" and not m["scale_known"]
    scale = np.asarray(mat.kd) / np.asarray(m["kd"])
    if m["identifiable"]["ks"]:
        z = (np.asarray(m["ks"]) * scale - mat.ks) / (np.asarray(m["uncertainty"]["ks"]) * scale)
        assert np.all(np.abs(z) < 3), z
    if m["identifiable"]["roughness"]:
        assert abs(m["roughness"] - roughness) < 3 * m["uncertainty"]["roughness"]
    if light == "studio":  # flagged (by ks's spread or, failing that, the misfit), whatever its SE
        assert not m["identifiable"]["roughness"] and m["uncertainty"]["roughness"] is None


def test_registration_systematic_is_the_refit_difference(tmp_path):
    """estimate.known_lighting.registration_systematic: the fit again on re-read samples, differenced. On the
    same samples it is 0 (to the search's tolerance); with one photo's radiance moved as a shift
    would move it (here 3 % brighter on one side of the sphere) the lobe parameters move."""
    from core.inverse import forward
    from core.inverse.brdf_fit import BrdfProblem, fit_brdf
    from core.inverse.samples import SampleSet

    env_map = downsample_latlong(load_envmap(LIGHT), MAP_H, 2 * MAP_H)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
    s, _ = synthetic_samples(env_map, mat, SCENE)
    conf = estimate.PRESETS["default"]
    problem = BrdfProblem(forward.Environment.from_latlong(env_map), s, np.zeros(len(s), np.int64), 1)
    fit = fit_brdf(problem, "lambert+beckmann", conf.fit)
    same = estimate.known_lighting.registration_systematic(conf, problem, fit, s)
    assert np.all(same["ks"] < 1e-3 * fit.ks) and same["roughness"] < 1e-3 * fit.roughness
    moved = s.radiance * np.where((s.photo == 0)[:, None] & (s.normal[:, :1] > 0), 1.03, 1.0)
    shifted = SampleSet(s.normal, s.view, moved, s.variance, s.weight, s.photo, s.uv, s.vis)
    diff = estimate.known_lighting.registration_systematic(conf, problem, fit, shifted)
    assert np.all(diff["ks"] > 10 * same["ks"]) and diff["roughness"] > 0
    assert problem.samples is s  # left as found
