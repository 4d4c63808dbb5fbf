"""pose on reduced copies (Conf.max_image_size) against pose at the photos' own size,
through the real COLMAP.

fixtures/captures/default (12 photos of 320 x 240, PINHOLE intrinsics given) is
linearized; a copy of its linear photos upsampled 2x (fixtures.upsample: 640 x 480, the
intrinsics doubled, exactly, in COLMAP's pixel convention) is posed with
max_image_size 320, so COLMAP works on 2x2 block means of the upsampled photos and the
model is scaled back to 640 x 480. The original is posed at its own size. Both are
compared with the truth cameras after the best common rotation (the SfM frame is
arbitrary). Ranked matching (each photo matched to its best partners, ranked on few
features) is compared with exhaustive matching on the original the same way.

Tolerances, with reasons:
- INTRINSICS_REL: the given intrinsics pass through a division and a multiplication by
  2 in float64: exact up to rounding.
- SFM_MAX_DEG: COLMAP's own poses on this fixture, before register refines them, are
  off the truth by up to ~1 degree per camera after the common rotation (the 320 x 240
  photos hold a few hundred features each); 2.5 degrees fails a broken scale (a wrong
  principal point or focal length turns every camera by several degrees).
- SCALED_NOT_WORSE_DEG: the reduced-copy path (and ranked matching) may differ from the
  full-size exhaustive one by SfM noise, not by more: its RMS error stays within this of
  the full-size path's.
- REGISTERED: register on the 2x photos works on their 2x2 block means (the original
  photos, blurred by the bilinear upsampling and the block mean) and is held to
  tests/test_pose.py's bounds for this fixture at its own size (the issue's 0.1 deg mean,
  0.15 deg for the worst photo, camera centres within 0.5 % of the object's size).
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from fixtures.upsample import copy_capture_layout, upsample_linear_image
from core.camera import load_cameras
from core.capture import load_capture
from core.linear import read_linear, write_linear
from stages import linearize, pose, register

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "fixtures" / "captures" / "default"
TRUTH = ROOT / "fixtures" / "truth" / "default.json"
INTRINSICS_REL = 1e-12
SFM_MAX_DEG = 2.5
SCALED_NOT_WORSE_DEG = 0.5
REGISTERED = {"rot_mean_deg": 0.1, "rot_max_deg": 0.15, "centre_max_pct": 0.5}


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def rotation_errors(model: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, float]:
    """Per camera, the angle (deg) between its world-to-camera rotation and the truth's
    after the one world rotation Q that fits all best (R_i Q ~ T_i, orthogonal Procrustes)."""
    names = sorted(set(model) & set(truth))
    m = sum(model[n].T @ truth[n] for n in names)
    u, _, vt = np.linalg.svd(m)
    q = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    return {n: _angle(model[n] @ q, truth[n]) for n in names}


def test_rotation_errors_sees_a_turned_camera():
    rng = np.random.default_rng(0)
    truth = {f"v{i}": np.linalg.qr(rng.normal(size=(3, 3)))[0] for i in range(6)}
    truth = {k: v * np.sign(np.linalg.det(v)) for k, v in truth.items()}
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    q *= np.sign(np.linalg.det(q))
    model = {k: v @ q.T for k, v in truth.items()}
    # a common rotation is free (arccos near 1: ~1e-6 deg)
    assert max(rotation_errors(model, truth).values()) < 1e-4
    c, s = np.cos(np.radians(3)), np.sin(np.radians(3))
    model["v2"] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ model["v2"]
    assert rotation_errors(model, truth)["v2"] > 2.0


def _rotations(out: Path) -> dict[str, np.ndarray]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "pose" / "sparse"))
    return {Path(im.name).stem: im.cam_from_world().rotation.matrix() for im in rec.images.values() if im.has_pose}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("pose_scale")
    small = base / "small"
    linearize.run(linearize.Conf(), load_capture(DEFAULT), small)
    pose.run(pose.Conf(), load_capture(DEFAULT), small)
    cap2 = copy_capture_layout(DEFAULT, base / "cap2", 2)
    for p in sorted((DEFAULT / "photos").glob("*.dng")):
        shutil.copy2(p, cap2 / "photos" / p.name)       # names the views; pose reads the linear photos
    big = base / "big"
    (big / "linear").mkdir(parents=True)
    for p in sorted((small / "linear").glob("*.exr")):
        write_linear(big / "linear" / p.name, upsample_linear_image(read_linear(p), 2), "zip")
    result = pose.run(pose.Conf(max_image_size=320), load_capture(cap2), big)
    return small, big, result


def test_reduced_copies_are_scaled_back_exactly(runs):
    import pycolmap

    small, big, result = runs
    info = json.loads((big / "pose" / "pose.json").read_text())["camera"]
    assert info["colmap_scale"] == 2 and (info["colmap_width"], info["colmap_height"]) == (320, 240)
    assert (info["width"], info["height"]) == (640, 480)
    given = np.array([330.0, 330.0, 160.900759, 116.125604])
    np.testing.assert_allclose(info["params"], 2 * given, rtol=INTRINSICS_REL)
    rec = pycolmap.Reconstruction(str(big / "pose" / "sparse"))
    cam = next(iter(rec.cameras.values()))
    assert (cam.width, cam.height) == (640, 480)
    np.testing.assert_allclose(cam.params, 2 * given, rtol=INTRINSICS_REL)
    # The features are in the 640 x 480 photos' pixels, and the stored errors agree with a
    # projection by the rescaled camera.
    xy = np.array([p.xy for im in rec.images.values() for p in im.points2D])
    assert xy[:, 0].max() > 320 and xy[:, 0].max() < 640 and xy[:, 1].max() < 480
    errors: dict[int, list[float]] = {}
    for im in rec.images.values():
        pose_ = im.cam_from_world()
        for p in im.points2D:
            if p.has_point3D():
                x = pose_.rotation.matrix() @ rec.points3D[p.point3D_id].xyz + pose_.translation
                errors.setdefault(p.point3D_id, []).append(np.linalg.norm(cam.img_from_cam(x[None])[0] - p.xy))
    # COLMAP's mean reprojection error: the mean over points of each point's mean error.
    mean = np.mean([np.mean(e) for e in errors.values()])
    assert mean == pytest.approx(result.metrics["reprojection_px"], rel=1e-6)
    # The PNG copies are what COLMAP saw.
    import cv2

    assert cv2.imread(str(big / "pose" / "images" / "v00.png"), cv2.IMREAD_GRAYSCALE).shape == (240, 320)


def test_reduced_copies_give_the_same_poses(runs):
    small, big, _ = runs
    truth = {Path(c["photo"]).stem: np.array(c["R"]) for c in json.loads(TRUTH.read_text())["cameras"]}
    full, reduced = _rotations(small), _rotations(big)
    assert len(full) == len(reduced) == 12
    e_full, e_reduced = rotation_errors(full, truth), rotation_errors(reduced, truth)
    assert max(e_full.values()) < SFM_MAX_DEG
    assert max(e_reduced.values()) < SFM_MAX_DEG
    rms = {k: float(np.sqrt(np.mean(np.square(list(e.values()))))) for k, e in (("full", e_full),
                                                                               ("reduced", e_reduced))}
    assert rms["reduced"] <= rms["full"] + SCALED_NOT_WORSE_DEG, rms


def test_pose_reads_linearizes_copies_instead_of_the_photos(runs, tmp_path):
    # linearize writes each photo's 2x2 block means (core.copies.write_reduced, as it does
    # for photos larger than its reduced_size); pose, asked for that factor, reads those and
    # not the photos (emptied here), and hands COLMAP the same grey copies as when it
    # reduces the photos itself: luminance of block means against block means of luminance,
    # equal up to float rounding, so at most one grey level apart on a few pixels.
    import cv2

    from core.copies import reduced_header, reduced_path, write_reduced

    _, big, _ = runs
    out = tmp_path / "copies"
    (out / "linear" / "reduced").mkdir(parents=True)
    for p in sorted((big / "linear").glob("*.exr")):
        image = read_linear(p)
        (out / "linear" / p.name).write_bytes(b"")  # the photo first, then its copy, as linearize
        write_reduced(reduced_path(out / "linear" / p.name), image.rgb, image.mask, image.downscale, 2)
    assert reduced_header(out / "linear" / "reduced" / "v00.exr") == (2, (640, 480))
    result = pose.run(pose.Conf(max_image_size=320), load_capture(big.parent / "cap2"), out)
    assert result.counts["registered"] == 12 and result.counts["colmap_scale"] == 2
    made, read = (json.loads((d / "pose" / "pose.json").read_text())["camera"] for d in (big, out))
    assert made == read
    for name in ("v00", "v05", "v11"):
        a, b = (cv2.imread(str(d / "pose" / "images" / f"{name}.png"), cv2.IMREAD_GRAYSCALE).astype(int)
                for d in (big, out))
        assert np.abs(a - b).max() <= 1 and np.mean(a != b) < 0.01
    truth = {Path(c["photo"]).stem: np.array(c["R"]) for c in json.loads(TRUTH.read_text())["cameras"]}
    e_made, e_read = rotation_errors(_rotations(big), truth), rotation_errors(_rotations(out), truth)
    assert max(e_read.values()) < SFM_MAX_DEG
    rms = [float(np.sqrt(np.mean(np.square(list(e.values()))))) for e in (e_made, e_read)]
    assert rms[1] <= rms[0] + SCALED_NOT_WORSE_DEG, rms
    # With another factor asked the copies do not fit, and a photo written after its copy (not
    # by linearize) has none: pose reads the photos (empty here).
    with pytest.raises(Exception, match="v00.exr"):
        pose.run(pose.Conf(max_image_size=200), load_capture(big.parent / "cap2"), out)
    later = (out / "linear" / "v07.exr").stat().st_mtime_ns + 10 ** 9
    os.utime(out / "linear" / "v07.exr", ns=(later, later))
    with pytest.raises(Exception, match="v00.exr"):
        pose.run(pose.Conf(max_image_size=320), load_capture(big.parent / "cap2"), out, force=True)


def test_largest_features_keeps_the_largest_scales():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 2, 2))
    kp = np.concatenate([rng.uniform(0, 100, (50, 2)), a.reshape(50, 4)], axis=1)
    keep = pose.largest_features(kp, 10)
    # Reference: the scale sqrt |det A| of each row by a per-row loop, the ten largest.
    scales = [abs(np.linalg.det(kp[i, 2:].reshape(2, 2))) ** 0.5 for i in range(50)]
    assert list(keep) == sorted(np.argsort(scales)[-10:])
    kp4 = np.stack([kp[:, 0], kp[:, 1], np.asarray(scales), np.zeros(50)], axis=1)
    assert list(pose.largest_features(kp4, 10)) == list(keep)
    assert list(pose.largest_features(kp[:5], 10)) == [0, 1, 2, 3, 4]


def test_best_partners_follows_the_scores_not_the_order():
    # Eight photos on a ring, named out of order: a pair's score falls with its distance
    # on the ring, so each photo's two best partners are its ring neighbours.
    ring = [3, 7, 0, 5, 1, 6, 2, 4]
    at = {photo: k for k, photo in enumerate(ring)}
    scores = {}
    for i, j in itertools.combinations(range(8), 2):
        d = min(abs(at[i] - at[j]), 8 - abs(at[i] - at[j]))
        scores[(i, j)] = (float(max(0, 3 - d)), 1.0)
    neighbours = sorted(tuple(sorted((ring[k], ring[(k + 1) % 8]))) for k in range(8))
    assert pose.best_partners(8, scores, 2) == neighbours
    # A pair of no score is never chosen, however few partners a photo has.
    scores = {(0, 1): (5.0, 9.0), (1, 2): (0.0, 0.0), (2, 3): (0.0, 4.0)}
    assert pose.best_partners(4, scores, 3) == [(0, 1), (2, 3)]
    # Equal scores: the lower index (photo 0 takes 1, not 2; 1 and 2 take each other).
    assert pose.best_partners(3, {(0, 1): (1.0,), (0, 2): (1.0,), (1, 2): (5.0,)}, 1) == [(0, 1), (1, 2)]


def test_ranked_matching_poses_the_fixture(runs, tmp_path):
    small, _, _ = runs
    out = tmp_path / "ranked"
    shutil.copytree(small / "linear", out / "linear")
    # Four partners of twelve photos: fewer pairs than all 66.
    conf = pose.Conf(matcher="ranked", rank_partners=4)
    result = pose.run(conf, load_capture(DEFAULT), out)
    assert result.counts["registered"] == 12
    assert result.counts["matched_pairs"] < 66
    truth = {Path(c["photo"]).stem: np.array(c["R"]) for c in json.loads(TRUTH.read_text())["cameras"]}
    e_full, e_ranked = rotation_errors(_rotations(small), truth), rotation_errors(_rotations(out), truth)
    assert max(e_ranked.values()) < SFM_MAX_DEG
    rms = {k: float(np.sqrt(np.mean(np.square(list(e.values()))))) for k, e in (("full", e_full),
                                                                               ("ranked", e_ranked))}
    assert rms["ranked"] <= rms["full"] + SCALED_NOT_WORSE_DEG, rms


def test_register_works_at_the_copies_scale(runs):
    # The 2x photos were posed on 2x2 block means (colmap_scale 2): register reduces the
    # photos and the model alike, fits the edges at 320 x 240 and writes cameras.json in
    # the 640 x 480 photos' pixels.
    from bench.pose import pose_errors

    from stages.register.edges import Photo

    _, big, _ = runs
    # register reads pose's reduced luminance, the very numbers it would make from the photo.
    copy = Photo(big / "pose" / "luminance" / "v03.exr", reduced=True).luminance()
    made = Photo(big / "linear" / "v03.exr", 2).luminance()
    assert copy[0].shape == (240, 320)
    assert np.array_equal(copy[0], made[0]) and np.array_equal(copy[1], made[1])
    result = register.run(register.Conf(), load_capture(big.parent / "cap2"), big)
    assert result.counts["photo_reduction"] == 2
    assert result.counts["registered"] == 12
    given = np.array([330.0, 330.0, 160.900759, 116.125604])
    for cam in load_cameras(big / "cameras.json"):
        assert (cam.width, cam.height) == (640, 480)
        np.testing.assert_allclose(cam.params, 2 * given, rtol=INTRINSICS_REL)
    errors = pose_errors(big / "cameras.json", json.loads(TRUTH.read_text()))
    assert all(errors[k] < bound for k, bound in REGISTERED.items()), errors
