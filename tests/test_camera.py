"""Camera models against OpenCV, an independent implementation of the same distortion."""

import cv2
import numpy as np
import pytest

from core.camera import Camera, load_cameras, project, save_cameras, unproject
from core.errors import CaptureError

# Tolerances: project is closed-form, so it agrees with OpenCV to float64 rounding on
# pixel coordinates of a few hundred (1e-9 px); unproject iterates Newton to 1e-14 in
# normalized coordinates, i.e. < 1e-9 px after re-projection.
PX_TOL = 1e-9


def test_project_matches_opencv():
    rng = np.random.default_rng(0)
    params = [520.0, 515.0, 161.3, 119.7, -0.21, 0.06, 0.0012, -0.0008]
    pts = rng.uniform([-0.6, -0.45, 1.0], [0.6, 0.45, 3.0], (500, 3))
    ours = project("OPENCV", params, pts)
    K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1]])
    dist = np.array(params[4:] + [0.0])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
    assert np.abs(ours - ref[:, 0]).max() < PX_TOL


@pytest.mark.parametrize("model,params", [
    ("SIMPLE_PINHOLE", [400.0, 160.0, 120.0]),
    ("PINHOLE", [400.0, 410.0, 160.0, 120.0]),
    ("SIMPLE_RADIAL", [400.0, 160.0, 120.0, -0.1]),
    ("RADIAL", [400.0, 160.0, 120.0, -0.1, 0.02]),
    ("OPENCV", [400.0, 410.0, 160.0, 120.0, -0.2, 0.05, 0.001, -0.002]),
])
def test_unproject_inverts_project(model, params):
    uv = np.stack(np.meshgrid(np.arange(0.5, 320, 7.0), np.arange(0.5, 240, 7.0)), -1)
    rays = unproject(model, params, uv)
    assert np.allclose(np.linalg.norm(rays, axis=-1), 1)
    assert np.abs(project(model, params, rays) - uv).max() < PX_TOL


def test_cameras_json_round_trip(tmp_path):
    rot, _ = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))
    cam = Camera("photos/a.dng", "PINHOLE", 320, 240, [400, 400, 160, 120], rot.tolist(), [0.1, 0.2, 3.0])
    save_cameras(tmp_path / "cameras.json", [cam])
    (back,) = load_cameras(tmp_path / "cameras.json")
    assert np.allclose(back.rotation, rot) and np.allclose(back.centre, -rot.T @ [0.1, 0.2, 3.0])
    # a point at the camera centre plus the optical axis projects to the principal point
    uv, z = back.world_to_pixel(back.centre + rot[2] * 2.0)
    assert np.allclose(uv, [160, 120]) and np.isclose(z, 2.0)


def test_cameras_json_refuses_wrong_param_count(tmp_path):
    (tmp_path / "cameras.json").write_text(
        '[{"photo": "a", "model": "PINHOLE", "width": 2, "height": 2, "params": [1, 2, 3]}]')
    with pytest.raises(CaptureError, match="PINHOLE takes 4 params"):
        load_cameras(tmp_path / "cameras.json")


def test_pixel_rays_hit_the_points_that_project_there():
    rot, _ = cv2.Rodrigues(np.array([0.3, 0.1, -0.2]))
    cam = Camera("a", "OPENCV", 320, 240, [300, 310, 160, 120, -0.1, 0.01, 0.001, 0.0], rot.tolist(), [0.2, -0.1, 4.0])
    pts = np.random.default_rng(1).normal(size=(400, 3))
    uv, depth = cam.world_to_pixel(pts)
    # Only points seen in the image: far outside it the distortion polynomial folds over
    # and no camera model has a unique inverse there.
    seen = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= 320) & (uv[:, 1] >= 0) & (uv[:, 1] <= 240)
    pts, uv, depth = pts[seen], uv[seen], depth[seen]
    assert len(pts) > 50
    origin, dirs = cam.pixel_rays(uv)
    along = (pts - origin) / np.linalg.norm(pts - origin, axis=-1, keepdims=True)
    assert np.abs(dirs - along).max() < 1e-9 and (depth > 0).all()
