"""The scorer against answers whose errors are known by construction: exact answers score
zero, a known perturbation scores its closed-form size (rotation angles checked against
scipy's Rotation), a wrong answer fails the targets, malformed input is a CaptureError."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import CaptureError
from core.files import write_exr
from pipeline.score import ACCURACY_TARGETS, best_channel_scale, failures, main, score, targets_for

TOL = {
    "exact": 1e-9,       # exact answers: float64 rounding of the error formulas
    "rotation_deg": 1e-9,  # atan2(sin, cos) of the relative rotation: float64 rounding
    "texture_pct": 0.5,  # bilinear lookups of two textures at different resolutions of the same linear ramp
    "texture_exact_pct": 1e-3,  # the same texels through a float32 EXR (measured 1e-5 %)
}


def _truth(tmp_path, known=True, textured=False):
    rng = np.random.default_rng(3)
    sh = rng.normal(size=(81, 3))
    sh[0] = [3.0, 2.5, 2.0]
    cams = []
    for k in range(4):
        R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        cams.append({"photo": f"photos/v{k:02d}.dng", "model": "PINHOLE", "width": 320, "height": 240,
                     "params": [330, 330, 160, 120], "R": R.tolist(), "t": rng.normal(size=3).tolist(),
                     "registered": True})
    material = {"model": "lambert+beckmann", "kd": [0.5, 0.4, 0.3], "ks": [0.2, 0.2, 0.25],
                "roughness": 0.2, "ior": 1.5}
    if textured:
        (tmp_path / "truth" / "t").mkdir(parents=True)
        u = np.linspace(0, 1, 64)[None, :, None] * np.ones((32, 64, 3))
        write_exr(tmp_path / "truth" / "t" / "kd.exr", 0.2 + 0.5 * u)
        material["kd_texture"] = "truth/t/kd.exr"
    truth = {"capture": "t", "material": material,
             "lighting": {"sh_order": 8, "sh": sh.tolist(), "known": known},
             "cameras": cams, "object_size": 2.0,
             "identifiable": {"kd": True, "ks": True, "roughness": True, "ior": True, "lighting_order": 2}}
    path = tmp_path / "truth" / "t.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(json.dumps(truth))
    return path, truth


def _run(tmp_path, truth, material=None, sh=None, cameras=None, estimated=False):
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    m = dict(truth["material"]) if material is None else material
    m.pop("kd_texture", None) if material is None else None
    (run / "material.json").write_text(json.dumps(m))
    (run / "lighting.json").write_text(json.dumps(
        {"sh_order": 2, "sh": (np.asarray(truth["lighting"]["sh"])[:9] if sh is None else sh).tolist(),
         "estimated": estimated}))
    (run / "cameras.json").write_text(json.dumps(truth["cameras"] if cameras is None else cameras))
    return run


def test_exact_answer_scores_zero_and_passes(tmp_path):
    path, truth = _truth(tmp_path)
    s = score(_run(tmp_path, truth), path)
    for key in ("kd_rel_pct", "ks_rel_pct", "roughness_rel_pct", "ior_rel_pct"):
        assert s["material"][key] < TOL["exact"], key
    assert s["lighting"]["rel_l2"] < TOL["exact"]
    assert s["cameras"]["registered"] == 4
    assert s["cameras"]["rotation_deg_max"] < TOL["rotation_deg"]
    assert s["cameras"]["centre_frac_max"] < TOL["exact"]
    assert failures(s, ACCURACY_TARGETS["known_lighting"]) == []


def test_known_perturbations_score_their_size(tmp_path):
    path, truth = _truth(tmp_path)
    rng = np.random.default_rng(5)
    material = dict(truth["material"], kd=[0.55, 0.4, 0.3], roughness=0.21, ior=1.2)
    cams, angles, shifts = [], [], []
    for cam in truth["cameras"]:
        delta = Rotation.from_rotvec(rng.normal(size=3) * 0.01)
        R = delta.as_matrix() @ np.asarray(cam["R"])
        c_true = -np.asarray(cam["R"]).T @ np.asarray(cam["t"])
        shift = rng.normal(size=3) * 0.01
        c = c_true + shift
        cams.append(dict(cam, R=R.tolist(), t=(-R @ c).tolist()))
        angles.append(np.degrees(delta.magnitude()))  # scipy's angle: the independent reference
        shifts.append(np.linalg.norm(shift) / truth["object_size"])
    sh = np.asarray(truth["lighting"]["sh"])[:9] * 1.1
    s = score(_run(tmp_path, truth, material=material, sh=sh, cameras=cams), path)
    kd_true = np.array([0.5, 0.4, 0.3])
    assert s["material"]["kd_rel_pct"] == pytest.approx(100 * 0.05 / np.linalg.norm(kd_true), abs=TOL["exact"])
    assert s["material"]["kd_rel_pct_per_channel"][0] == pytest.approx(10.0, abs=TOL["exact"])
    assert s["material"]["roughness_rel_pct"] == pytest.approx(5.0, abs=TOL["exact"])
    assert s["material"]["ior_rel_pct"] == pytest.approx(20.0, abs=TOL["exact"])
    assert s["lighting"]["rel_l2"] == pytest.approx(0.1, abs=TOL["exact"])  # known lighting: no rescale
    got = [p["rotation_deg"] for p in s["cameras"]["per_photo"]]
    assert np.allclose(got, angles, atol=TOL["rotation_deg"])
    assert np.allclose([p["centre_frac"] for p in s["cameras"]["per_photo"]], shifts, atol=TOL["exact"])


def test_estimated_lighting_is_compared_after_per_channel_scale(tmp_path):
    path, truth = _truth(tmp_path, known=False)
    s_c = np.array([2.0, 0.5, 1.25])  # run's lighting is truth / s, its material truth * s
    sh = np.asarray(truth["lighting"]["sh"])[:9] / s_c
    tm = truth["material"]
    material = dict(tm, kd=(np.asarray(tm["kd"]) * s_c).tolist(), ks=(np.asarray(tm["ks"]) * s_c).tolist())
    s = score(_run(tmp_path, truth, material=material, sh=sh, estimated=True), path)
    assert np.allclose(s["scale"], s_c, rtol=TOL["exact"])
    assert s["lighting"]["rel_l2"] < TOL["exact"]
    assert s["material"]["kd_rel_pct"] < TOL["exact"]
    assert s["material"]["ks_rel_pct"] < TOL["exact"]
    assert failures(s, ACCURACY_TARGETS["unknown_lighting"]) == []
    assert targets_for(s) == ACCURACY_TARGETS["unknown_lighting"]


def test_best_channel_scale_is_least_squares():
    rng = np.random.default_rng(0)
    est, ref = rng.normal(size=(9, 3)), rng.normal(size=(9, 3))
    s = best_channel_scale(est, ref)
    for c in range(3):  # numpy's least squares as the reference
        ls = np.linalg.lstsq(est[:, c:c + 1], ref[:, c], rcond=None)[0][0]
        assert s[c] == pytest.approx(ls, rel=1e-12)


def test_wrong_answer_fails(tmp_path):
    path, truth = _truth(tmp_path, known=False)
    rng = np.random.default_rng(9)
    material = dict(truth["material"], kd=[0.3, 0.4, 0.5], roughness=0.4, ior=1.5)
    sh = rng.normal(size=(9, 3))
    sh[0] = np.abs(sh[0]) + 1.0
    cams = [dict(c, R=np.eye(3).tolist(), t=[0.0, 0.0, 5.0]) for c in truth["cameras"]]
    s = score(_run(tmp_path, truth, material=material, sh=sh, cameras=cams, estimated=True), path)
    missed = failures(s, ACCURACY_TARGETS["unknown_lighting"])
    assert {"kd_rel_pct", "roughness_rel_pct", "lighting_rel_l2", "centre_frac_max"} <= {
        m.split(":")[0] for m in missed}
    assert s["material"]["kd_rel_pct"] > 20 and s["lighting"]["rel_l2"] > 0.3
    assert s["cameras"]["rotation_deg_median"] > 10


def test_unregistered_and_missing_parts(tmp_path):
    path, truth = _truth(tmp_path)
    cams = [dict(c) for c in truth["cameras"]]
    cams[1]["registered"] = False
    run = _run(tmp_path, truth, cameras=cams[:3])
    (run / "lighting.json").unlink()
    s = score(run, path)
    assert s["missing"] == ["lighting.json"]
    assert s["cameras"]["registered"] == 2 and s["cameras"]["total"] == 4
    assert failures(s, {"lighting_rel_l2": 0.05}) == ["lighting_rel_l2: not measured"]


def test_not_identifiable_parameters_are_not_failed(tmp_path):
    path, truth = _truth(tmp_path)
    truth["identifiable"]["ior"] = False
    path.write_text(json.dumps(truth))
    s = score(_run(tmp_path, truth, material=dict(truth["material"], ior=3.0)), path)
    assert s["material"]["ior_rel_pct"] == pytest.approx(100.0)
    assert failures(s, {"ior_rel_pct": 5.0}) == []


def test_ks_scored_as_ks_f0_where_the_ior_is_not_identifiable(tmp_path):
    # The same lobe at normal incidence reported at another ior: ks x F0(ior) equal, ks not.
    # F0 = ((mu - 1) / (mu + 1))^2 in closed form (the scorer uses the model's Fresnel).
    path, truth = _truth(tmp_path)
    f0 = lambda mu: ((mu - 1) / (mu + 1)) ** 2  # noqa: E731
    ks = (np.asarray(truth["material"]["ks"]) * f0(1.5) / f0(1.8)).tolist()
    run = _run(tmp_path, truth, material=dict(truth["material"], ks=ks, ior=1.8))
    s = score(run, path)
    assert s["material"]["ks_f0_rel_pct"] < TOL["exact"]
    assert s["material"]["ks_rel_pct"] == pytest.approx(100 * (1 - f0(1.5) / f0(1.8)), rel=1e-9)
    truth["identifiable"]["ior"] = False
    path.write_text(json.dumps(truth))
    assert score(run, path)["material"]["ks_rel_pct"] < TOL["exact"]


def test_texture_scored_in_uv_space(tmp_path):
    path, truth = _truth(tmp_path, textured=True)
    run = _run(tmp_path, truth)
    u = np.linspace(0, 1, 128)[None, :, None] * np.ones((16, 128, 3))
    write_exr(run / "kd.exr", 0.2 + 0.5 * u)
    (run / "material.json").write_text(json.dumps(dict(truth["material"], kd_texture="kd.exr")))
    good = score(run, path)["material"]["kd_rel_pct"]
    assert good < TOL["texture_pct"]
    write_exr(run / "kd.exr", 0.7 - 0.5 * u)  # mirrored in u: wrong
    assert score(run, path)["material"]["kd_rel_pct"] > 20


@pytest.mark.parametrize("breakage", ["no_run", "empty_run", "bad_json", "short_sh", "bad_kd", "bad_truth", "bad_R"])
def test_malformed_input_raises_capture_error(tmp_path, breakage):
    path, truth = _truth(tmp_path)
    run = _run(tmp_path, truth)
    if breakage == "no_run":
        run = tmp_path / "nowhere"
    elif breakage == "empty_run":
        for f in run.iterdir():
            f.unlink()
    elif breakage == "bad_json":
        (run / "material.json").write_text("{not json")
    elif breakage == "short_sh":
        (run / "lighting.json").write_text(json.dumps({"sh": [[1, 1, 1]] * 4}))
    elif breakage == "bad_kd":
        (run / "material.json").write_text(json.dumps({"kd": [0.5, "x"]}))
    elif breakage == "bad_truth":
        path.write_text(json.dumps({"material": {}}))
    elif breakage == "bad_R":
        (run / "cameras.json").write_text(json.dumps([dict(truth["cameras"][0], R=[[1, 0], [0, 1]])]))
    with pytest.raises(CaptureError) as info:
        score(run, path)
    assert str(run.name) in str(info.value) or str(path.name) in str(info.value)


def test_cli_prints_and_writes_json(tmp_path, capsys):
    path, truth = _truth(tmp_path)
    run = _run(tmp_path, truth)
    assert main([str(run), str(path), "--json", str(tmp_path / "s.json")]) == 0
    assert "kd_rel_pct" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["material"]["kd_rel_pct"] < TOL["exact"]


def test_texture_scored_per_texel_over_measured_texels(tmp_path):
    """A texture of 8x8-pixel blocks (as the fixtures' are) estimated exactly at its block
    resolution: zero error, though bilinear point lookups would score its edges; texels
    marked unmeasured (alpha 0) do not count, wrong measured ones do."""
    path, truth = _truth(tmp_path, textured=True)
    rng = np.random.default_rng(0)
    blocks = rng.uniform(0.1, 0.7, (4, 8, 3))
    write_exr(tmp_path / "truth" / "t" / "kd.exr", np.kron(blocks, np.ones((8, 8, 1))))
    run = _run(tmp_path, truth)
    (run / "material.json").write_text(json.dumps(dict(truth["material"], kd_texture="kd.exr")))
    est = np.concatenate([blocks, np.ones((4, 8, 1))], axis=2)
    write_exr(run / "kd.exr", est)
    assert score(run, path)["material"]["kd_rel_pct"] < TOL["texture_exact_pct"]
    est[:2, :, :3] = 0.4  # half the texels filled with a mean...
    est[:2, :, 3] = 0.0   # ...and marked unmeasured
    write_exr(run / "kd.exr", est)
    assert score(run, path)["material"]["kd_rel_pct"] < TOL["texture_exact_pct"]
    est[:2, :, 3] = 1.0   # the same, claimed measured: scored
    write_exr(run / "kd.exr", est)
    assert score(run, path)["material"]["kd_rel_pct"] > 5


def test_estimated_lighting_scored_in_the_truths_frame(tmp_path):
    # A symmetric scene registered turned by 180 deg about z (the gauge register warns of
    # under unknown lighting): the run's cameras and lighting are both in the turned frame.
    # Scored in the truth's frame the lighting is exact; the cameras still show the turn.
    from core.reflect.sh import sh_rotation
    from pipeline.score import frame_rotation

    path, truth = _truth(tmp_path, known=False)
    turn = Rotation.from_rotvec([0.0, 0.0, np.pi * 0.999]).as_matrix()  # X_run = turn X_truth
    cams = [dict(c, R=(np.asarray(c["R"]) @ turn.T).tolist()) for c in truth["cameras"]]
    assert np.allclose(frame_rotation(cams, truth["cameras"]), turn, atol=1e-9)
    true_sh = np.asarray(truth["lighting"]["sh"])[:9]
    run_sh = sh_rotation(turn, 2) @ true_sh  # L_run(d) = L_truth(turn^T d)
    # exact: a least-squares fit within the band
    assert np.allclose(sh_rotation(turn.T, 2) @ run_sh, true_sh, atol=1e-9)
    assert np.linalg.norm(run_sh - true_sh) > 0.5 * np.linalg.norm(true_sh[1:])  # the turn matters
    s = score(_run(tmp_path, truth, sh=run_sh, cameras=cams, estimated=True), path)
    assert s["lighting"]["rel_l2"] < 1e-5
    assert s["lighting"]["frame_turn_deg"] == pytest.approx(179.82, abs=0.01)
    assert s["material"]["kd_rel_pct"] < 1e-3
    assert s["cameras"]["rotation_deg_max"] > 179
