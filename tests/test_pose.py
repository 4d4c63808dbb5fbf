"""Stages pose and register on the committed fixture captures, against their truth
cameras (fixtures/truth/<capture>.json): every photo registered, rotation and camera
centre errors in physical units, a COLMAP model COLMAP can read, and a wrong mesh
refused. One linearize + pose + register run per capture is shared by the tests."""

import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from fixtures.meshes import ellipsoid, write_ply
from core.camera import load_cameras
from core.capture import load_capture
from core.errors import StageError
from stages import linearize, pose, register
from stages.pose import tone_map, tone_map_range
from stages.register.edges import register_photos
from stages.register.model import copy_scale

ROOT = Path(__file__).resolve().parents[1] / "fixtures"

TOL = {
    # Camera centres: the target, 0.5% of the object size, for every photo.
    "centre_frac_max": 0.005,
    # Rotations: the target is 0.1 deg per photo. Measured over 11 small
    # perturbations of the pose stage (SIFT threshold 0.00097-0.00103, tone map's high
    # percentile 98.8-99.2), which stand in for another machine's floating point
    # (2026-12-18, edge searches at 0.6 px blur): default mean 0.043-0.047 deg, worst
    # photo 0.073-0.083, centre worst 0.20-0.23 %; textured+intrinsics mean 0.046-0.049,
    # worst 0.088-0.093, centre worst 0.23-0.25 %. The project's CI once got 0.274 deg on
    # one photo (a wrong basin of its edge fit, since mended by restarts and the feature
    # guard), so the mean is held to the target and the worst photo to 0.15 deg.
    "rotation_deg_mean": 0.1,
    "rotation_deg_max": 0.15,
}

CAPTURES = ("default", "textured", "textured+intrinsics")
"""Fixture captures run through linearize, pose and register; NAME+intrinsics is NAME's
capture with its true intrinsics given in [camera] (a calibrated camera)."""

SELF_CALIBRATED = {"textured"}
"""Captures that give no intrinsics (no [camera], no calib/charuco): pose self-calibrates."""

SELF_CALIBRATED_TOL = {
    # textured's six equal cards around a sphere are 6-fold symmetric and its texture is
    # unknown; the known lighting's view-dependent light picks the turn. Its camera is
    # self-calibrated, and register's joint adjustment refines the shared intrinsics
    # against the mesh. The principal point and a common turn of every camera differ only
    # in the photos' second-order perspective terms: at the truth, the edge offsets fix cy
    # to about 0.5 px (their Gauss-Newton SE at 0.5 px per sample, counted as independent,
    # which they are not), i.e. 0.1 deg of pitch at f = 330 px, so ten self-calibrated
    # 320 x 240 photos cannot meet the 0.1 deg. Measured 2026-12-18 (edge blur
    # 0.6 px): cy 118.1 against 117.0, f 0.27 % short, rotation 0.20 / 0.26 deg mean /
    # max, centre 0.53 / 0.63 % of the size (with the 1 px blur before: 0.29 / 0.41 deg,
    # centre 1.15 %); over the 11 perturbations of TOL's note, mean 0.16-0.22, worst
    # 0.23-0.31 deg, centre worst 0.49-0.71 %. The same photos with the true intrinsics
    # (textured+intrinsics) are held to the targets (TOL).
    "rotation_deg_mean": 0.3,
    "rotation_deg_max": 0.4,
    "centre_frac_max": 0.01,
}
"""Bounds for the self-calibrated captures (see test_poses_match_the_truth)."""

SFM_WRONG_DEG = 5.0
"""COLMAP's own model more than this far off the truth (mean rotation after the best
similarity) is wrong, and a refusal of it is right."""

TURN_DEG = 5.0
"""A registration turned by a wrong multiple of a symmetry angle is 60 deg or more off;
this bound tells the right turn from a wrong one, whatever the precision."""


def rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


class Lines(logging.Handler):
    def __init__(self):
        super().__init__()
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module", params=CAPTURES)
def run(request, tmp_path_factory):
    name = request.param
    base = name.split("+")[0]
    data = ROOT / "captures" / base
    truth_file = ROOT / "truth" / f"{base}.json"
    if not (data / "capture.toml").is_file() or not truth_file.is_file():
        pytest.skip(f"fixture capture {base} is not generated (make fixtures)")
    truth = json.loads(truth_file.read_text())
    if name.endswith("+intrinsics"):
        data = with_true_intrinsics(data, tmp_path_factory.mktemp(f"capture_{base}") / base, truth)
    out = tmp_path_factory.mktemp(f"run_{base}")
    capture = load_capture(data)
    handler, logger = Lines(), logging.getLogger("pipeline")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    refused = None
    try:
        linearize.run(linearize.Conf(), capture, out)
        pose_result = pose.run(pose.Conf(), capture, out)
        try:
            register_result = register.run(register.Conf(), capture, out)
        except StageError as exc:
            register_result, refused = None, str(exc)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)  # later tests (the CLI's -q) rely on the level they set
    from bench.generalize import sfm_errors

    return {"name": name, "capture": capture, "out": out, "truth": truth, "pose": pose_result,
            "register": register_result, "log": handler.lines, "refused": refused, "sfm": sfm_errors(out, truth)}


def _need_registration(run) -> None:
    """Skip a test of the registered cameras where register refused the capture
    (test_registered_or_rightly_refused judges the refusal)."""
    if run["refused"] is not None:
        pytest.skip(f"{run['name']}: register refused it (COLMAP's own model "
                    f"{run['sfm'].get('sfm_rot_mean_deg', float('nan')):.1f} deg off the truth on average)")


def test_registered_or_rightly_refused(run):
    # A capture registers, or register refuses it because COLMAP's own model is wrong:
    # more than SFM_WRONG_DEG off the truth on average after the best similarity (so no
    # registration could hold). Self-calibration from ten 320 x 240 photos is fragile:
    # on the full-transport render of textured, COLMAP converged to f = 162 px (truth 330)
    # and a model 79 deg off; with the true intrinsics the same photos register.
    if run["refused"] is None:
        return
    assert run["sfm"].get("sfm_rot_mean_deg", 0.0) > SFM_WRONG_DEG, (run["sfm"], run["refused"])
    assert "does not" in run["refused"] or "ambiguous" in run["refused"], run["refused"]
    assert run["name"] in SELF_CALIBRATED, f"{run['name']}: a capture with known intrinsics must register"


def with_true_intrinsics(src: Path, dst: Path, truth: dict) -> Path:
    """A copy of capture `src` whose capture.toml gives the truth's camera in [camera]."""
    shutil.copytree(src, dst)
    cam = truth["cameras"][0]
    assert all(c["params"] == cam["params"] and c["model"] == cam["model"] for c in truth["cameras"])
    toml = (dst / "capture.toml").read_text()
    assert "[camera]" not in toml
    params = ", ".join(repr(float(v)) for v in cam["params"])
    (dst / "capture.toml").write_text(toml + f'\n[camera]\nmodel = "{cam["model"]}"\nparams = [{params}]\n')
    return dst


def test_every_photo_registered(run):
    _need_registration(run)
    n = len(run["capture"].views)
    assert run["pose"].counts["registered"] == n
    assert f"registered {n} of {n} photos" in run["log"]
    cams = load_cameras(run["out"] / "cameras.json")
    assert [c.photo for c in cams] == [v.photo for v in run["capture"].views]
    assert all(c.registered for c in cams)


def pose_errors(run) -> tuple[list[float], list[float]]:
    """Per photo: rotation error (deg) and camera-centre error (fraction of the object size)."""
    truth = {c["photo"]: c for c in run["truth"]["cameras"]}
    size = run["truth"]["object_size"]
    rot, centre = [], []
    for cam in load_cameras(run["out"] / "cameras.json"):
        t = truth[cam.photo]
        R, tvec = np.array(t["R"]), np.array(t["t"])
        rot.append(rotation_deg(cam.rotation, R))
        centre.append(np.linalg.norm(cam.centre - (-R.T @ tvec)) / size)
        assert (cam.width, cam.height) == (t["width"], t["height"])
    return rot, centre


def test_the_symmetric_turn_is_the_true_one(run):
    _need_registration(run)
    rot, _ = pose_errors(run)
    assert np.max(rot) < TURN_DEG, rot
    record = json.loads((run["out"] / "register" / "register.json").read_text())
    if "ambiguity" in record:
        assert record["ambiguity"]["resolved"]


def test_poses_match_the_truth(run):
    _need_registration(run)
    rot, centre = pose_errors(run)
    tol = SELF_CALIBRATED_TOL if run["name"] in SELF_CALIBRATED else TOL
    assert np.mean(rot) < tol["rotation_deg_mean"], rot
    assert np.max(rot) < tol["rotation_deg_max"], rot
    assert np.max(centre) < tol["centre_frac_max"], centre
    # A self-calibrated camera's cost is said, and only then.
    warned = any("self-calibrated" in w for w in run["register"].warnings)
    assert warned == (run["name"] in SELF_CALIBRATED), run["register"].warnings


def test_self_calibrated_intrinsics_carry_their_error_bars(run):
    _need_registration(run)
    # The joint adjustment's SEs of the shared camera, with the photos as clusters (an edge
    # search's biases are common to a photo): the truth within 3 SEs of each parameter,
    # and the warning says them. Measured (2026-12-18): textured f 329.2 +- 0.49 (truth
    # 330), cx 156.1 +- 0.14 (156.0), cy 118.1 +- 0.61 (117.0), |z| <= 1.7; the same
    # photos' SEs counting edge samples as independent were 0.24 px for cy, a 6-SE miss.
    if run["name"] not in SELF_CALIBRATED:
        pytest.skip("intrinsics given")
    metrics = run["register"].metrics
    after, se = np.array(metrics["joint_intrinsics_after"]), np.array(metrics["joint_intrinsics_se"])
    truth = run["truth"]["cameras"][0]
    assert truth["model"] == "PINHOLE" and metrics["joint_model"] == "SIMPLE_RADIAL"
    f, cx, cy = truth["params"][0], truth["params"][2], truth["params"][3]
    z = (after[:3] - [f, cx, cy]) / se[:3]
    assert np.all(np.abs(z) < 3.0), (after, se, z)
    assert any(f"+- ({se[1]:.1f}, {se[2]:.1f}) px" in w for w in run["register"].warnings), run["register"].warnings


def test_colmap_model_and_database_are_readable(run):
    _need_registration(run)
    import pycolmap

    rec = pycolmap.Reconstruction(str(run["out"] / "pose" / "sparse"))
    assert rec.num_reg_images() == run["pose"].counts["registered"]
    assert rec.num_points3D() == run["pose"].counts["points"]
    with pycolmap.Database.open(str(run["out"] / "pose" / "database.db")) as db:
        assert db.num_images() == len(run["capture"].views)
    record = json.loads((run["out"] / "register" / "register.json").read_text())
    assert record["result"]["metrics"]["rms_fraction_of_size"] < register.Conf().max_rms_fraction


def test_the_same_photos_give_the_same_cameras(run, tmp_path):
    _need_registration(run)
    # Issue 18: the same capture gives the same cameras.json, bit for bit. pose and
    # register again on the fixture run's linear photos, in this process after that run
    # (COLMAP's and open3d's generators keep their state between calls, and threads that
    # share work or a generator reorder it): COLMAP's model and cameras.json byte for byte,
    # and every hypothesis of register's global search the same (open3d's threaded RANSAC
    # gave other ones in each run, which lose on this capture and leave cameras.json alone).
    if run["name"] != "default":
        pytest.skip("one capture is enough")
    out = tmp_path / "again"
    shutil.copytree(run["out"] / "linear", out / "linear")
    pose.run(pose.Conf(), run["capture"], out)
    register.run(register.Conf(), run["capture"], out)
    outputs = [f"pose/sparse/{f.name}" for f in sorted((run["out"] / "pose" / "sparse").iterdir())] + ["cameras.json"]
    differ = [name for name in outputs if (out / name).read_bytes() != (run["out"] / name).read_bytes()]
    assert not differ, differ
    first, again = (json.loads((d / "register" / "register.json").read_text())["hypotheses"] for d in (run["out"], out))
    assert again == first


def _database_contents(path: Path) -> tuple[list, list]:
    import pycolmap

    with pycolmap.Database.open(str(path)) as db:
        images = [(im.image_id, im.name, im.camera_id, im.frame_id, db.read_keypoints(im.image_id).tobytes(),
                   db.read_descriptors(im.image_id).data.tobytes()) for im in db.read_all_images()]
        frames = [(f.frame_id, f.rig_id, [(str(d.sensor_id), d.id) for d in f.data_ids]) for f in db.read_all_frames()]
    return sorted(images), sorted(frames)


def test_extraction_on_two_threads_gives_the_one_thread_database(run, tmp_path):
    # On two threads COLMAP numbers the photos as their extraction finishes; number_by_name
    # gives back the one-thread database exactly (features, numbers, frames), so matching and
    # mapping see the same input whatever the thread count.
    import pycolmap

    if run["name"] != "default":
        pytest.skip("one capture is enough")
    images = run["out"] / "pose" / "images"
    names = sorted(p.name for p in images.glob("*.png"))
    contents = []
    for threads in (1, 2):
        db = tmp_path / f"threads{threads}.db"
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = threads
        extraction.sift.max_num_features = pose.Conf().max_features
        extraction.sift.peak_threshold = pose.Conf().sift_peak_threshold
        extraction.sift.estimate_affine_shape = pose.Conf().affine_shape
        pycolmap.extract_features(db, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        if threads > 1:
            pose.number_by_name(db)
        contents.append(_database_contents(db))
    assert [im[1] for im in contents[0][0]] == names
    assert contents[1] == contents[0]


def test_wrong_mesh_is_refused(run, tmp_path):
    _need_registration(run)
    # The same photos and COLMAP model, with an ellipsoid in place of the object's mesh.
    data = tmp_path / "data"
    shutil.copytree(run["capture"].root, data)
    wrong = ellipsoid((1.3, 0.85, 0.7), 4)
    mesh = run["capture"].mesh.relative_to(run["capture"].root)
    write_ply(data / mesh.with_suffix(".ply"), wrong)
    if mesh.suffix != ".ply":
        (data / mesh).unlink()
        toml = (data / "capture.toml").read_text().replace(str(mesh), str(mesh.with_suffix(".ply")))
        (data / "capture.toml").write_text(toml)
    out = tmp_path / "out"
    for sub in ("linear", "pose"):
        shutil.copytree(run["out"] / sub, out / sub)
    with pytest.raises(StageError, match="object"):
        register.run(register.Conf(), load_capture(data), out)


def test_tone_map_is_global_and_monotone():
    # Closed form: the gamma map is 255 (Y / Y_high)^(1/2.2), the same for every view; a
    # view twice as bright maps 2^(1/2.2) times higher (below white), never reordered.
    rng = np.random.default_rng(0)
    a = rng.uniform(0.01, 1.0, (40, 50))
    b = 2 * a
    masks = [np.ones_like(a, bool)] * 2
    lo, hi = tone_map_range([a, b], masks, "gamma", 1.0, 99.0)
    ref_hi = np.percentile(np.concatenate([a.ravel(), b.ravel()]), 99.0) ** (1 / 2.2)
    assert lo == 0.0 and abs(hi - ref_hi) < 1e-12
    ga, gb = tone_map(a, "gamma", lo, hi), tone_map(b, "gamma", lo, hi)
    expect = np.round(255 * np.clip(a ** (1 / 2.2) / ref_hi, 0, 1))
    assert np.array_equal(ga, expect.astype(np.uint8))
    order = np.argsort(a.ravel())
    assert np.all(np.diff(ga.ravel()[order].astype(int)) >= 0)
    assert np.all(gb.astype(int) >= ga.astype(int))


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("BRDF_SLOW_TESTS"), reason=(
    "glossy_unknown's structure from motion is fragile: with pose's sift_peak_threshold at 0.00101 instead of "
    "0.001 only 6 of 10 photos register and register refuses the model, and another machine's floating point "
    "changes the features as much; set BRDF_SLOW_TESTS=1 to run (about 25 s)"))
def test_self_calibrated_principal_point(tmp_path):
    # glossy_unknown gives no intrinsics: pose self-calibrates (COLMAP holds the principal
    # point at the frame's centre, 160 x 120), and register's joint adjustment refines
    # it against the mesh. The principal point and a common pitch of every camera are a
    # long, flat valley: with loose trust-region steps it crawled and stopped 1.9 px off
    # in y (119.9 against the truth's 118.05), every camera turned 0.3 deg. Measured
    # with tight steps over the default run and five perturbed ones (pose's SIFT
    # threshold, tone map; bench.pose's series): the principal point within 0.3 px per
    # axis, and after the layout's turn (under unknown lighting the six equal cards'
    # turns cannot be told apart; register declares one, 180 deg in 3 of 6 runs) the
    # rotations 0.10-0.17 deg mean, 0.14-0.26 worst. Bounds: the principal point within
    # 1 px per axis (half the crawl's error), the worst rotation within 0.35 deg. Not
    # the 0.1 deg: this capture misses it.
    from pipeline.score import frame_rotation

    data = ROOT / "captures" / "glossy_unknown"
    truth_file = ROOT / "truth" / "glossy_unknown.json"
    if not (data / "capture.toml").is_file():
        pytest.skip("fixture capture glossy_unknown is not generated (make fixtures)")
    capture = load_capture(data)
    truth = json.loads(truth_file.read_text())
    linearize.run(linearize.Conf(), capture, tmp_path)
    pose.run(pose.Conf(), capture, tmp_path)
    result = register.run(register.Conf(), capture, tmp_path)
    assert result.counts["registered"] == len(capture.views)
    _, cx, cy, _ = result.metrics["joint_intrinsics_after"]
    _, _, cx_true, cy_true = truth["cameras"][0]["params"]
    assert abs(cx - cx_true) < 1.0 and abs(cy - cy_true) < 1.0, (cx, cy)
    cams = json.loads((tmp_path / "cameras.json").read_text())
    M = frame_rotation(cams, truth["cameras"])
    turn = rotation_deg(M, np.eye(3))
    assert min(abs(turn - 60 * k) for k in range(4)) < 1.0, turn
    by_photo = {Path(c["photo"]).stem: c for c in truth["cameras"]}
    errors = [rotation_deg(np.asarray(c["R"]) @ M, np.asarray(by_photo[Path(c["photo"]).stem]["R"])) for c in cams]
    assert max(errors) < 0.35, errors


def _model_in_mesh_frame(run):
    """The COLMAP model under register's similarity (before the edge refinement), the
    similarity, register.json, and the linear photos by COLMAP image name."""
    import pycolmap

    record = json.loads((run["out"] / "register" / "register.json").read_text())
    sim = record["similarity"]
    best = register.Similarity(sim["scale"], np.array(sim["R"]), np.array(sim["t"]))
    recon = pycolmap.Reconstruction(str(run["out"] / "pose" / "sparse"))
    recon.transform(pycolmap.Sim3d(best.scale, pycolmap.Rotation3d(best.R), best.t))
    pose_record = json.loads((run["out"] / "pose" / "pose.json").read_text())
    images, _ = register_photos(run["out"], pose_record, copy_scale(pose_record))
    return recon, best, record, images


def _symmetric_candidates(run):
    """The COLMAP model in the mesh frame under register's similarity, and the
    similarity with each symmetric turn register considered (register.json)."""
    from scipy.spatial.transform import Rotation

    recon, best, record, images = _model_in_mesh_frame(run)
    amb = record.get("ambiguity")
    if amb is None:
        pytest.skip(f"{run['name']}: no symmetric alternatives")
    candidates = [best]
    for axis, turn in zip(amb["axes"][1:], amb["turns_deg"][1:]):
        G = Rotation.from_rotvec(np.radians(turn) * np.array(axis)).as_matrix()
        candidates.append(register.Similarity(best.scale, G @ best.R, best.t))
    return recon, candidates, images


def test_view_dependence_needs_light_that_varies(run):
    _need_registration(run)
    # Under a uniform map the mirror radiance is the same in every direction: the view
    # test must find nothing to choose by (R^2 0, no decision), and so must the shading
    # test, rather than pick a turn from noise.
    recon, candidates, images = _symmetric_candidates(run)
    surfaces = register.load_surfaces(run["capture"].mesh, run["capture"].context,
                                      register.Conf().target_samples, 0)
    uniform = np.ones((32, 64, 3))
    px = register.object_pixels(recon, surfaces, images, 2)
    dep = register.view_dependent_choice(candidates, px, uniform)
    assert max(dep.r2) < 1e-6, dep.r2
    chosen, evidence = register.photometric_decision(candidates, list(range(len(candidates))), px, uniform,
                                                     run["capture"], register.Conf())
    assert chosen is None, evidence


def test_sign_test():
    assert register.sign_test_p(10, 10) == pytest.approx(2 ** -10)
    assert register.sign_test_p(0, 10) == pytest.approx(1.0)
    assert register.sign_test_p(9, 10) == pytest.approx(11 / 1024)
    assert register.sign_test_p(0, 0) == 1.0


def test_object_shape_checked_by_silhouette_when_no_points_lie_on_it(run):
    _need_registration(run)
    # default's glossy sphere gives SIFT nothing (0 sparse points on it): the silhouette
    # check of the edge refinement tests its shape instead, and no warning says otherwise.
    record = json.loads((run["out"] / "register" / "register.json").read_text())
    metrics = record["result"]["metrics"]
    if metrics["object_region_points"] >= register.Conf().min_object_points:
        pytest.skip(f"{run['name']}: its sparse points check the object's shape")
    assert metrics["contour_agreement"] >= register.Conf().min_contour_agreement
    assert not any("sparse points on or outside the object" in w for w in run["register"].warnings)
    assert any("checked by its silhouette" in line for line in run["log"])


def _wrong_basin(monkeypatch, run, turn_deg: float, victims=None, times: int = 1):
    """refine_camera_multistart patched so that the fits of `victims` (default: the 4th
    photo by name; "all": every photo) end turned by `turn_deg` about the object's centre,
    the first `times` times each is fitted. Returns the model in the mesh frame, the
    surfaces, the linear photos, the victims, and the list of photos fitted so far."""
    recon, _, _, linear = _model_in_mesh_frame(run)
    surfaces = register.load_surfaces(run["capture"].mesh, run["capture"].context,
                                      register.Conf().target_samples, 0)
    centre = 0.5 * (surfaces.object_bounds[0] + surfaces.object_bounds[1])
    names = sorted(img.name for img in recon.images.values())
    victims = names if victims == "all" else [names[3]]
    fit_one = register.refine_camera_multistart
    fitted = []

    def wrong(camera, image, *args, **kwargs):
        new, info = fit_one(camera, image, *args, **kwargs)
        if camera.photo in victims and fitted.count(camera.photo) < times:
            new = register.orbit(new, centre, np.radians([turn_deg, 0.0, 0.0]))
        fitted.append(camera.photo)
        return new, info

    # Patched where refine_with_edges looks it up (stages/register/refine.py).
    monkeypatch.setattr(register.refine, "refine_camera_multistart", wrong)
    return recon, surfaces, linear, victims, fitted


def _rotation_error(run, recon, photo) -> float:
    truth = {Path(c["photo"]).stem: c for c in run["truth"]["cameras"]}
    img = next(i for i in recon.images.values() if i.name == photo)
    assert img.has_pose
    return rotation_deg(img.cam_from_world().rotation.matrix(), np.array(truth[Path(photo).stem]["R"]))


def test_a_camera_fitted_to_wrong_edges_far_off_is_undone(run, monkeypatch):
    _need_registration(run)
    # One camera's edge fit settles in a wrong basin 8 deg off (the issue saw 80-167 deg):
    # its own feature tracks refuse it at once, the warning names the photo and the
    # numbers, and the camera, held by its tracks alone in the joint adjustment, still
    # ends within the target.
    if run["name"] != "default":
        pytest.skip("one capture is enough")
    recon, surfaces, linear, (victim,), _ = _wrong_basin(monkeypatch, run, 8.0)
    metrics, warnings = register.refine_with_edges(recon, surfaces, run["capture"], linear, register.Conf())
    assert len(warnings) == 1 and warnings[0].startswith(f"edge fit of {victim} not used"), warnings
    assert "deg from its SfM pose" in warnings[0] and "px at the fitted one" in warnings[0]
    assert "fitted again from the pose its feature tracks give" in warnings[0]
    assert metrics["joint_refitted"] == [victim] and metrics["edge_refined"] == len(recon.images)
    error = _rotation_error(run, recon, victim)
    assert error < TOL["rotation_deg_max"], error


def test_a_camera_fitted_to_wrong_edges_nearby_is_refitted(run, monkeypatch):
    _need_registration(run)
    # A wrong basin too near for the first check (3 deg about the object: its tracks and
    # its edges hardly tell). Its centre, which the SfM model fixes far better than its
    # direction, moves several times further than the other cameras' do: the stage holds
    # it by its tracks alone, fits its edges again from there (the wrong basin is found
    # once), and it ends within the target. (A turn of a few tenths of a degree is not
    # told from the SfM model's own error; bench/README.md, "register".)
    if run["name"] != "default":
        pytest.skip("one capture is enough")
    recon, surfaces, linear, (victim,), fitted = _wrong_basin(monkeypatch, run, 3.0)
    metrics, warnings = register.refine_with_edges(recon, surfaces, run["capture"], linear, register.Conf())
    assert metrics.get("joint_disagreed") == [victim] and metrics.get("joint_refitted") == [victim], metrics
    assert not warnings, warnings
    error = _rotation_error(run, recon, victim)
    assert error < TOL["rotation_deg_max"], error


def test_a_capture_whose_edges_confirm_no_pose_is_refused(run, monkeypatch):
    _need_registration(run)
    # Every camera's edge fit ends 30 deg off (props unlike their meshes): the stage must
    # refuse with the numbers and what to do, or, asked to, fall back to the SfM poses.
    if run["name"] != "default":
        pytest.skip("one capture is enough")
    recon, surfaces, linear, victims, _ = _wrong_basin(monkeypatch, run, 30.0, "all", times=99)
    with pytest.raises(StageError, match=r"registration does not hold: 0 of 12 posed photos.*on_failure=similarity"):
        register.refine_with_edges(recon, surfaces, run["capture"], linear, register.Conf())
    recon, surfaces, linear, victims, _ = _wrong_basin(monkeypatch, run, 30.0, "all", times=99)
    sfm = {img.name: img.cam_from_world().rotation.matrix() for img in recon.images.values()}
    metrics, warnings = register.refine_with_edges(recon, surfaces, run["capture"], linear,
                                                   register.Conf(on_failure="similarity"))
    assert any(w.startswith("registration fell back to the SfM poses") for w in warnings), warnings
    # The same matrices back, up to the quaternion round trip (a rotation's angle by
    # arccos near 1 would turn that rounding into 1e-6 deg).
    change = max(np.abs(img.cam_from_world().rotation.matrix() - sfm[img.name]).max() for img in recon.images.values())
    assert change < 1e-12, change

