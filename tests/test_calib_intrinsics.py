"""calib.intrinsics: ChArUco photos rendered through a known distorted camera, turned
into RAW (DNG) by fixtures.rawsim with sensor noise, calibrated back.

Truth: the camera used to render (COLMAP OPENCV model, pipeline.camera). The renderer
(calib.charts) traces every sub-pixel ray through pipeline.camera.unproject onto the
board plane and samples OpenCV's own board texture, so it shares no code with the
calibration (OpenCV's detector and calibrateCamera).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.charts import render_charuco, rotation_from_euler_deg
from calib.intrinsics import Board, calibrate, detect_corners, load_board
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from pipeline.camera import project
from pipeline.errors import CaptureError

TOL = {
    # The acceptance bounds (issue 10).
    "focal_rel": 0.002,       # fx, fy within 0.2 %
    "principal_px": 1.0,      # cx, cy within 1 px
    "k1": 0.01,               # k1 within 0.01
    # Noisy 14-bit RAW, bilinear demosaic: corner noise well under 0.1 px gives an
    # overall RMS of this order; 0.25 px leaves room without hiding a wrong model.
    "rms_px": 0.25,
    # calibrateCamera on exact corner positions (no image): its convergence, and the
    # float32 image points it works in (~1e-5 px).
    "exact_params": 1e-6,
    "exact_rms_px": 1e-4,
    # Corner detection on a noiseless render: cornerSubPix brings OpenCV's ChArUco
    # corners to ~0.05 px RMS (measured 0.02-0.05 px); 0.1 px bounds it.
    "corner_rms_px": 0.1,
}

WIDTH, HEIGHT = 800, 600
TRUE_PARAMS = [700.0, 704.0, 402.3, 297.6, -0.12, 0.03, 0.0005, -0.0003]
BOARD = Board(11, 8, 0.03, 0.022, "DICT_5X5_100")
BOARD_TOML = """squares_x = 11
squares_y = 8
square_length = 0.030
marker_length = 0.022
dictionary = "DICT_5X5_100"
"""
POSES_DEG = [(0, 0, 0), (28, 0, 0), (-28, 0, 5), (0, 28, -5), (0, -28, 0), (20, 20, 10)]
BOARD_CENTRE = np.array([0.165, 0.12, 0.0])
DISTANCE = 0.42
EXPOSURE = Exposure(time_s=1 / 100, f_number=8.0, iso=100)


def _pose(angles):
    R = rotation_from_euler_deg(*angles)
    return R, np.array([0.0, 0.0, DISTANCE]) - R @ BOARD_CENTRE


def _write_board_photos(folder, poses, rng):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "board.toml").write_text(BOARD_TOML)
    board = BOARD.opencv()
    sensor = Sensor()
    # White paper at 70 % of the sensor's range.
    illumination = 0.7 / 0.85 / EXPOSURE.value
    for k, angles in enumerate(poses):
        R, t = _pose(angles)
        reflectance = render_charuco(board, 40, "OPENCV", TRUE_PARAMS, WIDTH, HEIGHT, R, t, supersample=2)
        photo = np.repeat(reflectance[:, :, None], 3, axis=2) * illumination
        write_dng(folder / f"board_{k}.dng", photo_to_raw(photo, sensor, EXPOSURE, rng), sensor, EXPOSURE)


@pytest.fixture(scope="module")
def charuco_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("calib") / "charuco"
    _write_board_photos(folder, POSES_DEG, np.random.default_rng(10))
    return folder


def test_recovers_known_camera(charuco_dir, tmp_path):
    out = tmp_path / "intrinsics.json"
    result = calibrate(charuco_dir, out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["model"] == "OPENCV"
    assert (result["width"], result["height"]) == (WIDTH, HEIGHT)
    p = np.array(result["params"])
    truth = np.array(TRUE_PARAMS)
    focal_rel = np.abs(p[:2] - truth[:2]) / truth[:2]
    assert np.all(focal_rel < TOL["focal_rel"]), (p[:2], truth[:2], focal_rel)
    assert np.all(np.abs(p[2:4] - truth[2:4]) < TOL["principal_px"]), (p[2:4], truth[2:4])
    assert abs(p[4] - truth[4]) < TOL["k1"], (p[4], truth[4])
    assert result["rms_px"] < TOL["rms_px"]
    assert len(result["photos"]) == len(POSES_DEG)
    for entry in result["photos"]:
        assert set(entry) == {"photo", "rms_px", "corners"}
        assert entry["corners"] >= 12 and entry["rms_px"] < TOL["rms_px"]


def test_exact_corners_give_exact_camera():
    """Corners projected by pipeline.camera.project (COLMAP convention) and shifted by
    -0.5 to OpenCV's: the calibration must return the same COLMAP parameters, which
    checks the half-pixel shift and the OPENCV model's parameter order exactly."""
    from calib.intrinsics import calibrate_from_corners

    board = BOARD.opencv()
    obj = np.asarray(board.getChessboardCorners())
    ids = np.arange(len(obj))
    detections = []
    for angles in POSES_DEG:
        R, t = _pose(angles)
        detections.append((project("OPENCV", TRUE_PARAMS, obj @ R.T + t) - 0.5, ids))
    params, rms, per_photo = calibrate_from_corners(board, detections, (WIDTH, HEIGHT))
    assert rms < TOL["exact_rms_px"] and per_photo.max() < TOL["exact_rms_px"]
    np.testing.assert_allclose(params, TRUE_PARAMS, rtol=TOL["exact_params"], atol=TOL["exact_params"])


def test_detected_corners_match_projection():
    """The corner detector against the true projection of the board's corners
    (pipeline.camera.project, COLMAP pixels, minus 0.5 for OpenCV's convention)."""
    board = BOARD.opencv()
    R, t = _pose((20, -15, 8))
    img = render_charuco(board, 40, "OPENCV", TRUE_PARAMS, WIDTH, HEIGHT, R, t, supersample=2)
    gray = (np.clip(img, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
    corners, ids = detect_corners(gray, board)
    assert len(ids) >= 60
    obj = np.asarray(board.getChessboardCorners())[ids]
    truth = project("OPENCV", TRUE_PARAMS, obj @ R.T + t) - 0.5
    rms = np.sqrt(np.mean(np.sum((corners - truth) ** 2, axis=1)))
    assert rms < TOL["corner_rms_px"], rms


def test_too_few_corners_is_refused(tmp_path):
    folder = tmp_path / "charuco"
    # Two usable photos and a blank one: fewer than the three needed.
    _write_board_photos(folder, POSES_DEG[:2], np.random.default_rng(3))
    sensor = Sensor()
    blank = np.full((HEIGHT, WIDTH, 3), 0.3 / EXPOSURE.value)
    write_dng(folder / "blank.dng", photo_to_raw(blank, sensor, EXPOSURE, None), sensor, EXPOSURE)
    with pytest.raises(CaptureError) as exc:
        calibrate(folder, tmp_path / "out.json")
    message = str(exc.value)
    assert "too few ChArUco corners" in message and "blank.dng: 0" in message and "3 needed" in message
    assert not (tmp_path / "out.json").exists()


@pytest.mark.parametrize("text, words", [
    ("squares_x = 11\nsquares_y = 8\nsquare_length = 0.03\nmarker_length = 0.022\n", "missing key(s) dictionary"),
    (BOARD_TOML + "colour = 1\n", "unknown key(s) colour"),
    (BOARD_TOML.replace("DICT_5X5_100", "DICT_9X9_1"), "is not one of"),
    (BOARD_TOML.replace("0.022", "0.04"), "marker_length must be smaller"),
    (BOARD_TOML.replace("squares_x = 11", "squares_x = 1.5"), "squares_x must be an integer"),
])
def test_board_toml_validation(tmp_path, text, words):
    path = tmp_path / "board.toml"
    path.write_text(text)
    with pytest.raises(CaptureError) as exc:
        load_board(path)
    assert words in str(exc.value) and str(path) in str(exc.value)


def test_missing_board_toml(tmp_path):
    with pytest.raises(CaptureError, match="board.toml: missing"):
        calibrate(tmp_path, tmp_path / "out.json")
