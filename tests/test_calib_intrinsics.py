"""calib.intrinsics: ChArUco photos rendered through a known distorted camera, turned
into RAW (DNG) by fixtures.rawsim with sensor noise, calibrated back.

Truth: the camera used to render (COLMAP OPENCV model, core.camera). The renderer
(calib.charts) traces every sub-pixel ray through core.camera.unproject onto the
board plane and samples OpenCV's own board texture, so it shares no code with the
calibration (OpenCV's detector and calibrateCamera).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from calib.charts import render_charuco, rotation_from_euler_deg
from calib.intrinsics import Board, calibrate, detect_corners, load_board
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from core.camera import project
from core.errors import CaptureError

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
    """Corners projected by core.camera.project (COLMAP convention) and shifted by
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
    fit = calibrate_from_corners(board, detections, (WIDTH, HEIGHT))
    params, rms, per_photo = fit.params, fit.rms_px, fit.per_photo_rms_px
    assert rms < TOL["exact_rms_px"] and per_photo.max() < TOL["exact_rms_px"]
    np.testing.assert_allclose(params, TRUE_PARAMS, rtol=TOL["exact_params"], atol=TOL["exact_params"])


def test_detected_corners_match_projection():
    """The corner detector against the true projection of the board's corners
    (core.camera.project, COLMAP pixels, minus 0.5 for OpenCV's convention)."""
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


# ---------------------------------------------------------------------------
# The real ChArUco set (../shared/realdata/charuco, see its README.md): OpenCV's own
# tutorial photos (640 x 480 JPEGs) and OpenCV's calibration of them.

REAL_CHARUCO = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "charuco"
needs_real_charuco = pytest.mark.skipif(not REAL_CHARUCO.is_dir(),
                                        reason=f"{REAL_CHARUCO} is absent (the shared real-data folder)")
# The board of the README: 5 x 7 squares of 0.04 m, markers 0.02 m, DICT_6X6_250, and the
# detector parameters shipped with the photos.
REAL_BOARD_TOML = """squares_x = 5
squares_y = 7
square_length = 0.04
marker_length = 0.02
dictionary = "DICT_6X6_250"
detector_params = "detector_params.yml"
"""
REAL_TOL = {
    # Issue 21: fx, fy, cx, cy within 1 % of OpenCV's calibration, by the same procedure
    # (its detector parameters, its corners, its 5-coefficient model). Four photos pin
    # the focal length to only ~3.5 % (OpenCV's standard error), so the bound checks the
    # procedure, not the camera (bench/README.md, "calibration on a real ChArUco set").
    "reference_rel": 0.01,
    "rms_px": 0.3,
}


def _real_charuco(folder: Path) -> Path:
    folder.mkdir(parents=True)
    for f in sorted(REAL_CHARUCO.glob("*.jpg")) + [REAL_CHARUCO / "detector_params.yml"]:
        shutil.copyfile(f, folder / f.name)
    (folder / "board.toml").write_text(REAL_BOARD_TOML)
    return folder


def _opencv_reference() -> tuple[np.ndarray, float]:
    """fx, fy, cx, cy (OpenCV's pixel convention) and the average reprojection error of
    tutorial_camera_charuco.yml, as OpenCV wrote them."""
    import cv2

    fs = cv2.FileStorage(str(REAL_CHARUCO / "tutorial_camera_charuco.yml"), cv2.FILE_STORAGE_READ)
    k = fs.getNode("camera_matrix").mat()
    rms = fs.getNode("avg_reprojection_error").real()
    fs.release()
    return np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]]), rms


@needs_real_charuco
def test_real_charuco_jpegs_match_opencv_reference(tmp_path):
    """OpenCV's procedure on its own tutorial JPEGs (the set's detector parameters,
    CharucoDetector's corners, k1 k2 p1 p2 k3) through calib.intrinsics' reader, detector
    and calibration: within 1 % of OpenCV's reference calibration."""
    from calib.intrinsics import _display_gray, calibrate_from_corners

    folder = _real_charuco(tmp_path / "charuco")
    spec = load_board(folder / "board.toml")
    board, params = spec.opencv(), spec.detector_parameters()
    detections = []
    for f in sorted(folder.glob("*.jpg")):
        gray = _display_gray(f)
        assert gray.shape == (480, 640)
        detections.append(detect_corners(gray, board, params, refine=False))
    fit = calibrate_from_corners(board, detections, (640, 480), fix_k3=False)
    reference, reference_rms = _opencv_reference()
    ours = fit.params[:4] - np.array([0, 0, 0.5, 0.5])  # back to OpenCV's pixel centres
    rel = np.abs(ours / reference - 1)
    assert np.all(rel < REAL_TOL["reference_rel"]), (ours, reference, rel)
    assert fit.rms_px < REAL_TOL["rms_px"] and reference_rms < REAL_TOL["rms_px"]


@needs_real_charuco
def test_real_charuco_jpegs_calibrate(tmp_path):
    """`calibrate` on the JPEG folder (the pipeline's defaults: OPENCV model, refined
    corners): accepted, RMS < 0.3 px, the record saying geometry only, and a warning that
    four photos leave the focal length undetermined."""
    folder = _real_charuco(tmp_path / "charuco")
    result = calibrate(folder, tmp_path / "intrinsics.json")
    assert (result["model"], result["width"], result["height"]) == ("OPENCV", 640, 480)
    assert result["rms_px"] < REAL_TOL["rms_px"]
    assert "geometry only" in result["inputs"]
    assert len(result["photos"]) == 4 and set(result["se_px"]) == {"fx", "fy", "cx", "cy"}
    assert any("do not determine it" in w for w in result["warnings"])


def test_calibration_folder_without_photos_names_images(tmp_path):
    folder = tmp_path / "charuco"
    folder.mkdir()
    (folder / "board.toml").write_text(BOARD_TOML)
    with pytest.raises(CaptureError, match="JPG"):
        calibrate(folder, tmp_path / "intrinsics.json")


def test_bad_detector_params_named(tmp_path):
    folder = tmp_path / "charuco"
    folder.mkdir()
    (folder / "board.toml").write_text(BOARD_TOML + 'detector_params = "params.yml"\n')
    with pytest.raises(CaptureError, match="params.yml.*missing"):
        load_board(folder / "board.toml")
    (folder / "params.yml").write_text("not: [yaml\n")
    with pytest.raises(CaptureError, match="params.yml: not an OpenCV DetectorParameters"):
        load_board(folder / "board.toml")
