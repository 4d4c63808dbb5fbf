"""calib.flatfield: synthetic vignetting (off-centre cos^4 falloff with colour shading)
on a uniform target, through fixtures.rawsim's noisy RAW, recovered as a gain.

Truth: the closed-form falloff used to render, normalized at the sensor centre. The
Legendre basis is checked against numpy.polynomial.legendre.legval2d.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.polynomial import legendre

from calib.flatfield import calibrate, evaluate_gain, fit_gain, legendre_basis, load_gain, polynomial_terms
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from pipeline.errors import CaptureError, StageError
from pipeline.files import read_exr
from stages.linearize import linearize_view

TOL = {
    # Basis and exact polynomial fits: float64 round-off only.
    "basis": 1e-12,
    "exact_fit": 1e-9,
    # Three noisy 14-bit photos at ~45 % of full scale, averaged over 16 x 16 tiles:
    # the shot noise left in a degree-6 fit is ~0.05 %; cos^4 itself is fitted to
    # < 0.05 %. 0.4 % bounds the worst pixel of the map.
    "gain_max_rel": 0.004,
    # A linearized flat photo divided by the gain, averaged over 16 x 16 tiles: its
    # spread is noise (~0.1 %) plus the fit error; 0.5 % worst tile.
    "flat_after_rel": 0.005,
}

WIDTH, HEIGHT = 480, 320
EXPOSURE = Exposure(time_s=1 / 100, f_number=8.0, iso=100)


def true_vignetting(height, width):
    """(H, W, 3) cos^4 natural falloff of a lens of focal length 380 px whose axis is
    offset (+17, -9) px from the sensor centre, with blue falling off 30 % faster in
    angle (colour shading), normalized to 1 at the sensor centre."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    uu, vv = np.meshgrid(u - width / 2 - 17, v - height / 2 + 9)
    out = []
    for stretch in (1.0, 1.0, 1.3):
        r2 = (uu ** 2 + vv ** 2) * stretch ** 2 / 380.0 ** 2
        c = 1 / (1 + r2) ** 2  # cos^4 of the field angle
        r2c = (17 ** 2 + 9 ** 2) * stretch ** 2 / 380.0 ** 2
        out.append(c * (1 + r2c) ** 2)
    return np.stack(out, axis=-1)


def test_basis_matches_numpy_legendre():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-1, 1, (2, 50))
    degree = 6
    basis = legendre_basis(x, y, degree)
    for k, (i, j) in enumerate(polynomial_terms(degree)):
        c = np.zeros((i + 1, j + 1))
        c[i, j] = 1.0
        np.testing.assert_allclose(basis[:, k], legendre.legval2d(x, y, c), atol=TOL["basis"])


def test_exact_polynomial_is_fitted_exactly():
    rng = np.random.default_rng(1)
    degree = 4
    coeffs = rng.normal(0, 0.05, len(polynomial_terms(degree)))
    coeffs[0] = 1.0
    # Tile centres of 8-pixel tiles coincide with the evaluation below only through the
    # polynomial itself, so a fit that reproduced the samples but not the surface fails.
    surface = evaluate_gain(coeffs, degree, 96, 128)[:, :, 0]
    fitted, resid = fit_gain(surface, np.ones(surface.shape, bool), degree, 8)
    assert resid < 0.01
    again = evaluate_gain(fitted, degree, 96, 128)[:, :, 0]
    # Tile means of a polynomial differ from its centre values by O(block^2) terms; a
    # degree-4 surface on 8-pixel tiles of a 128-pixel image stays far under 1e-3.
    np.testing.assert_allclose(again, surface, rtol=1e-3)


def _write_flats(folder, rng, levels=(0.45, 0.40, 0.5)):
    folder.mkdir(parents=True, exist_ok=True)
    sensor = Sensor()
    v = true_vignetting(HEIGHT, WIDTH)
    files = []
    for k, level in enumerate(levels):
        photo = v * (level / EXPOSURE.value)
        path = folder / f"flat_{k}.dng"
        write_dng(path, photo_to_raw(photo, sensor, EXPOSURE, rng), sensor, EXPOSURE)
        files.append(path)
    return files


@pytest.fixture(scope="module")
def flat_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("calib") / "flatfield"
    _write_flats(folder, np.random.default_rng(20))
    return folder


def test_recovers_vignetting(flat_dir, tmp_path):
    out = tmp_path / "flatfield.exr"
    summary = calibrate(flat_dir, out)
    gain, channels, meta = read_exr(out)
    assert channels == ["R", "G", "B"] and gain.shape == (HEIGHT, WIDTH, 3)
    truth = true_vignetting(HEIGHT, WIDTH)
    rel = np.abs(gain / truth - 1)
    assert rel.max() < TOL["gain_max_rel"], rel.max()
    assert summary["gain_min"][2] < summary["gain_min"][0]  # blue falls off faster
    # load_gain at full size returns the map, at half size the polynomial re-evaluated.
    np.testing.assert_array_equal(load_gain(out, (HEIGHT, WIDTH)), gain)
    half = load_gain(out, (HEIGHT // 2, WIDTH // 2))
    truth_half = truth.reshape(HEIGHT // 2, 2, WIDTH // 2, 2, 3).mean(axis=(1, 3))
    assert np.abs(half / truth_half - 1).max() < TOL["gain_max_rel"]


def test_linearize_with_gain_is_flat(flat_dir, tmp_path):
    out = tmp_path / "flatfield.exr"
    calibrate(flat_dir, out)
    photo = sorted(flat_dir.glob("*.dng"))[0]
    image = linearize_view([photo], flatfield=out)
    tiles = image.rgb[:HEIGHT // 16 * 16, :WIDTH // 16 * 16].reshape(HEIGHT // 16, 16, WIDTH // 16, 16, 3).mean(axis=(1, 3))
    spread = np.abs(tiles / np.median(tiles, axis=(0, 1)) - 1)
    assert spread.max() < TOL["flat_after_rel"], spread.max()
    raw = linearize_view([photo])
    raw_tiles = raw.rgb[:HEIGHT // 16 * 16, :WIDTH // 16 * 16].reshape(HEIGHT // 16, 16, WIDTH // 16, 16, 3).mean(axis=(1, 3))
    # Without the gain the corners are tens of percent darker: the test can fail.
    assert np.abs(raw_tiles / np.median(raw_tiles, axis=(0, 1)) - 1).max() > 10 * TOL["flat_after_rel"]


def test_non_uniform_target_is_refused(tmp_path):
    folder = tmp_path / "flatfield"
    folder.mkdir()
    sensor = Sensor()
    photo = np.full((HEIGHT, WIDTH, 3), 0.4 / EXPOSURE.value)
    photo[:, : WIDTH // 2] *= 0.5  # a hard shadow edge, not vignetting
    write_dng(folder / "shadow.dng", photo_to_raw(photo, sensor, EXPOSURE, None), sensor, EXPOSURE)
    with pytest.raises(StageError, match="uniform, evenly lit target"):
        calibrate(folder, tmp_path / "ff.exr")
    assert not (tmp_path / "ff.exr").exists()


def test_empty_folder_is_refused(tmp_path):
    with pytest.raises(CaptureError, match="no photos found for the flat field"):
        calibrate(tmp_path, tmp_path / "ff.exr")
