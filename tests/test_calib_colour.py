"""calib.colour: CIEDE2000 against Sharma et al.'s published test pairs, the colour
conversions against published matrices and OpenCV, and the whole calibration on a
ColorChecker rendered through fixtures.rawsim by one camera and written to DNG with
another camera's colour matrix (and white balance), so the file's own matrix is wrong.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.charts import render_colorchecker
from calib.colour import (
    NEUTRAL_PATCHES, PATCH_NAMES, WHITE_D65, bradford_matrix, calibrate, ciede2000, fit_colour_matrix,
    lab_to_xyz, load_matrix, patch_means, patches_from_corners, rec709_to_lab, reference_rec709, xyz_to_lab,
)
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from core.errors import CaptureError
from core.develop import linearize_view

TOL = {
    # Sharma et al. (2005) table 1 gives Delta E 2000 to 4 decimals.
    "sharma": 1e-4,
    # Lindbloom tabulates the Bradford D50 -> D65 matrix to 7 decimals.
    "bradford": 5e-7,
    # OpenCV's float LRGB2Lab uses its own rounded sRGB matrix (measured <= 0.01).
    "opencv_lab": 0.03,
    # Exact arithmetic: round-off only.
    "exact": 1e-9,
    # The acceptance bound: the recovered chart within Delta E 2000 < 1.
    "delta_e": 1.0,
    # The same photo sampled by mcc's patch polygons or by the given corners' central
    # halves: different pixels of noisy patches, so the matrices differ by noise.
    "matrix_given_vs_detected": 0.02,
    # Grey patches keep their photo units: patch means of 14-bit noisy pixels (~0.1 %)
    # and the fit's neutral constraint; 1 % bounds it.
    "grey_units_rel": 0.01,
}

# Sharma, Wu and Dalal, Color Res. Appl. 30(1), 2005, table 1: (L1 a1 b1), (L2 a2 b2), dE00.
SHARMA_PAIRS = [
    (50.0000, 2.6772, -79.7751, 50.0000, 0.0000, -82.7485, 2.0425),
    (50.0000, 3.1571, -77.2803, 50.0000, 0.0000, -82.7485, 2.8615),
    (50.0000, 2.8361, -74.0200, 50.0000, 0.0000, -82.7485, 3.4412),
    (50.0000, -1.3802, -84.2814, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -1.1848, -84.8006, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, -0.9009, -85.5211, 50.0000, 0.0000, -82.7485, 1.0000),
    (50.0000, 0.0000, 0.0000, 50.0000, -1.0000, 2.0000, 2.3669),
    (50.0000, -1.0000, 2.0000, 50.0000, 0.0000, 0.0000, 2.3669),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0009, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0010, 7.1792),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0011, 7.2195),
    (50.0000, 2.4900, -0.0010, 50.0000, -2.4900, 0.0012, 7.2195),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0009, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0010, -2.4900, 4.8045),
    (50.0000, -0.0010, 2.4900, 50.0000, 0.0011, -2.4900, 4.7461),
    (50.0000, 2.5000, 0.0000, 50.0000, 0.0000, -2.5000, 4.3065),
    (50.0000, 2.5000, 0.0000, 73.0000, 25.0000, -18.0000, 27.1492),
    (50.0000, 2.5000, 0.0000, 61.0000, -5.0000, 29.0000, 22.8977),
    (50.0000, 2.5000, 0.0000, 56.0000, -27.0000, -3.0000, 31.9030),
    (50.0000, 2.5000, 0.0000, 58.0000, 24.0000, 15.0000, 19.4535),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.1736, 0.5854, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2972, 0.0000, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 1.8634, 0.5757, 1.0000),
    (50.0000, 2.5000, 0.0000, 50.0000, 3.2592, 0.3350, 1.0000),
    (60.2574, -34.0099, 36.2677, 60.4626, -34.1751, 39.4387, 1.2644),
    (63.0109, -31.0961, -5.8663, 62.8187, -29.7946, -4.0864, 1.2630),
    (61.2901, 3.7196, -5.3901, 61.4292, 2.2480, -4.9620, 1.8731),
    (35.0831, -44.1164, 3.7933, 35.0232, -40.0716, 1.5901, 1.8645),
    (22.7233, 20.0904, -46.6940, 23.0331, 14.9730, -42.5619, 2.0373),
    (36.4612, 47.8580, 18.3852, 36.2715, 50.5065, 21.2231, 1.4146),
    (90.8027, -2.0831, 1.4410, 91.1528, -1.6435, 0.0447, 1.4441),
    (90.9257, -0.5406, -0.9208, 88.6381, -0.8985, -0.7239, 1.5381),
    (6.7747, -0.2908, -2.4247, 5.8714, -0.0985, -2.2286, 0.6377),
    (2.0776, 0.0795, -1.1350, 0.9033, -0.0636, -0.5514, 0.9082),
]

# Lindbloom, "Chromatic Adaptation": Bradford, D50 (0.96422, 1, 0.82521) -> D65
# (0.95047, 1, 1.08883).
LINDBLOOM_BRADFORD_D50_TO_D65 = np.array([
    [0.9555766, -0.0230393, 0.0631636],
    [-0.0282895, 1.0099416, 0.0210077],
    [0.0122982, -0.0204830, 1.3299098],
])


def test_ciede2000_sharma_pairs():
    data = np.array(SHARMA_PAIRS)
    d = ciede2000(data[:, 0:3], data[:, 3:6])
    np.testing.assert_allclose(d, data[:, 6], atol=TOL["sharma"])
    # Symmetric, and zero for identical colours.
    np.testing.assert_allclose(ciede2000(data[:, 3:6], data[:, 0:3]), data[:, 6], atol=TOL["sharma"])
    assert np.all(ciede2000(data[:, 0:3], data[:, 0:3]) == 0)


def test_ciede2000_detects_a_wrong_formula():
    """The comparison can fail: CIE76 (Euclidean Lab) misses the published values."""
    data = np.array(SHARMA_PAIRS)
    cie76 = np.linalg.norm(data[:, 0:3] - data[:, 3:6], axis=1)
    assert np.abs(cie76 - data[:, 6]).max() > 100 * TOL["sharma"]


def test_bradford_matches_lindbloom():
    m = bradford_matrix(np.array([0.96422, 1.0, 0.82521]), np.array([0.95047, 1.0, 1.08883]))
    np.testing.assert_allclose(m, LINDBLOOM_BRADFORD_D50_TO_D65, atol=TOL["bradford"])


def test_lab_matches_opencv_and_inverts():
    import cv2

    rng = np.random.default_rng(5)
    rgb = rng.uniform(0.0, 1.0, (200, 3))
    ours = rec709_to_lab(rgb)
    theirs = cv2.cvtColor(rgb.astype(np.float32)[:, None, :], cv2.COLOR_LRGB2Lab)[:, 0, :]
    np.testing.assert_allclose(ours, theirs, atol=TOL["opencv_lab"])
    xyz = rng.uniform(0.0, 1.0, (200, 3))
    np.testing.assert_allclose(lab_to_xyz(xyz_to_lab(xyz, WHITE_D65), WHITE_D65), xyz, atol=TOL["exact"])


def test_fit_recovers_an_exact_linear_camera():
    rng = np.random.default_rng(6)
    ref = reference_rec709()
    a = np.eye(3) + rng.normal(0, 0.2, (3, 3))          # Rec.709 -> camera
    a = a / (a @ np.ones(3))[:, None]                   # neutral -> neutral (white-balanced)
    camera = ref @ a.T * 3.7
    m, scale = fit_colour_matrix(camera, ref, np.ones(3))
    np.testing.assert_allclose(m @ np.ones(3), np.ones(3), atol=TOL["exact"])
    np.testing.assert_allclose(camera @ m.T / scale, ref, atol=TOL["exact"])
    assert scale == pytest.approx(3.7, rel=TOL["exact"])


# ----------------------------------------------------------------------------- rawsim

WIDTH, HEIGHT = 640, 480
CORNERS = np.array([[112.0, 95.0], [545.0, 120.0], [530.0, 400.0], [120.0, 380.0]])
EXPOSURE = Exposure(time_s=1 / 100, f_number=8.0, iso=100)
TRUE_SENSOR = Sensor()
# A wrong file matrix: the true one with its rows mixed by 20 %.
WRONG_MATRIX = tuple(tuple(r) for r in (np.array([[0.9, 0.2, -0.1], [0.1, 0.8, 0.1], [-0.1, 0.15, 0.95]])
                                        @ np.asarray(TRUE_SENSOR.xyz_to_camera)))
ILLUMINATION = 0.55 / EXPOSURE.value   # white patch at ~50 % of the sensor's range


def _write_chart(folder, file_sensor, rng, corners=CORNERS):
    folder.mkdir(parents=True, exist_ok=True)
    reflectance = render_colorchecker(reference_rec709(), corners, WIDTH, HEIGHT)
    photo = reflectance * ILLUMINATION
    cfa = photo_to_raw(photo, TRUE_SENSOR, EXPOSURE, rng)
    path = folder / "chart.dng"
    write_dng(path, cfa, file_sensor, EXPOSURE)
    return path


def _measured_delta_e(path, matrix):
    """Delta E 2000 of the chart linearized with `matrix`, sampled at the known corners
    (not the detector's), against the reference scaled by the known illumination."""
    image = linearize_view([path], colour_matrix=matrix)
    means, _ = patch_means(image.rgb, image.mask, patches_from_corners(CORNERS - 0.5), 0.5)
    ref = reference_rec709()
    grey = list(NEUTRAL_PATCHES[1:5])
    scale = means[grey].mean() / ref[grey].mean()
    return ciede2000(rec709_to_lab(ref), rec709_to_lab(means / scale)), means


@pytest.fixture(scope="module")
def wrong_matrix_chart(tmp_path_factory):
    """The file's matrix is wrong, its white balance (the true camera's daylight neutral) right."""
    file_sensor = Sensor(xyz_to_camera=WRONG_MATRIX, as_shot_neutral=tuple(TRUE_SENSOR.neutral))
    folder = tmp_path_factory.mktemp("calib") / "colorchecker"
    return _write_chart(folder, file_sensor, np.random.default_rng(30))


def test_recovers_chart_colours(wrong_matrix_chart, tmp_path):
    out = tmp_path / "colour.json"
    result = calibrate(wrong_matrix_chart.parent, out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["detection"] == "OpenCV mcc"
    assert len(result["delta_e2000"]) == 24 and "X-Rite" in result["reference"]
    assert max(result["delta_e2000"]) < TOL["delta_e"], result["delta_e2000"]
    m = load_matrix(out)
    np.testing.assert_allclose(m @ np.ones(3), np.ones(3), atol=TOL["exact"])
    # Independently of the fit's own report: linearize with the matrix, sample the known
    # patch positions, compare with the rendered truth.
    delta_e, means = _measured_delta_e(wrong_matrix_chart, m)
    assert delta_e.max() < TOL["delta_e"], dict(zip(PATCH_NAMES, np.round(delta_e, 2)))
    ref = reference_rec709()
    grey = list(NEUTRAL_PATCHES[1:5])
    np.testing.assert_allclose(means[grey].mean(axis=1), ref[grey].mean(axis=1) * ILLUMINATION,
                               rtol=TOL["grey_units_rel"])
    # The file's own (wrong) matrix is far off: the check can fail.
    file_delta_e, _ = _measured_delta_e(wrong_matrix_chart, None)
    assert file_delta_e.max() > 3 * TOL["delta_e"]


def test_detection_on_a_shrunk_copy(wrong_matrix_chart, tmp_path):
    """mcc on a half-size copy (as on a large sensor): patches mapped back to full size."""
    from calib.colour import Conf

    result = calibrate(wrong_matrix_chart.parent, tmp_path / "colour.json", Conf(detection_max_size=WIDTH // 2))
    assert max(result["delta_e2000"]) < TOL["delta_e"], result["delta_e2000"]


def test_given_corners_match_detection(wrong_matrix_chart, tmp_path):
    folder = tmp_path / "colorchecker"
    folder.mkdir()
    (folder / "chart.dng").write_bytes(wrong_matrix_chart.read_bytes())
    (folder / "colorchecker.toml").write_text(f"corners_px = {CORNERS.tolist()}\n")
    given = calibrate(folder, tmp_path / "given.json")
    detected = calibrate(wrong_matrix_chart.parent, tmp_path / "detected.json")
    assert given["detection"] == "corners_px of colorchecker.toml"
    assert max(given["delta_e2000"]) < TOL["delta_e"]
    np.testing.assert_allclose(given["matrix"], detected["matrix"], atol=TOL["matrix_given_vs_detected"])


def test_wrong_white_balance_is_corrected_and_warned(tmp_path):
    file_sensor = Sensor(xyz_to_camera=WRONG_MATRIX)  # its own daylight neutral: wrong
    path = _write_chart(tmp_path / "colorchecker", file_sensor, np.random.default_rng(31))
    result = calibrate(path.parent, tmp_path / "colour.json")
    assert max(result["delta_e2000"]) < TOL["delta_e"], result["delta_e2000"]
    assert any("not neutral" in w for w in result["warnings"])
    delta_e, _ = _measured_delta_e(path, load_matrix(tmp_path / "colour.json"))
    assert delta_e.max() < TOL["delta_e"]


def test_no_chart_is_refused(tmp_path):
    folder = tmp_path / "colorchecker"
    folder.mkdir()
    photo = np.full((HEIGHT, WIDTH, 3), 0.3 / EXPOSURE.value)
    write_dng(folder / "grey.dng", photo_to_raw(photo, TRUE_SENSOR, EXPOSURE, None), TRUE_SENSOR, EXPOSURE)
    with pytest.raises(CaptureError, match="colorchecker.toml"):
        calibrate(folder, tmp_path / "colour.json")
    assert not (tmp_path / "colour.json").exists()


def test_bad_corners_file_is_refused(tmp_path):
    (tmp_path / "colorchecker.toml").write_text("corners_px = [[1, 2], [3, 4]]\n")
    photo = np.full((HEIGHT, WIDTH, 3), 0.3 / EXPOSURE.value)
    write_dng(tmp_path / "grey.dng", photo_to_raw(photo, TRUE_SENSOR, EXPOSURE, None), TRUE_SENSOR, EXPOSURE)
    with pytest.raises(CaptureError, match="corners_px must be four"):
        calibrate(tmp_path, tmp_path / "colour.json")
