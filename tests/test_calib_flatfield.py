"""calib.flatfield: synthetic vignetting (off-centre cos^4 falloff, mechanical
vignetting and colour shading) on a uniform target, through fixtures.rawsim's noisy RAW,
recovered as a gain.

Truth: the closed-form falloff used to render, normalized at the sensor centre.
"""

from __future__ import annotations

import numpy as np
import pytest

from calib.flatfield import calibrate, fit_gain, load_gain, vignetting
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from core.errors import CaptureError, StageError
from core.files import read_exr
from core.develop import linearize_view
from core.develop.colour import camera_to_rec709_matrix

TOL = {
    # Closed forms evaluated two ways: float64 round-off only.
    "closed_form": 1e-12,
    # A noiseless cos^4 image on 1-pixel tiles: the centre search stops at xtol, and the
    # fitted gain then matches the closed form to round-off.
    "centre_px": 1e-4,
    "noiseless_fit": 1e-9,
    # Three noisy 14-bit photos at ~45 % of full scale, averaged over 5 x 5 tiles. Measured:
    # RMS 0.03 %, 99th percentile 0.10 %, worst 0.57 % in the far corner (gain 0.2), which
    # lies beyond the last tile centre and is extrapolated; bounds at about twice those.
    "gain_rms_rel": 0.001,
    "gain_p99_rel": 0.003,
    "gain_max_rel": 0.01,
    # The same photo linearized with the fitted gain and with the true one, 16 x 16 tile
    # means: the noise is common to both, so the ratio is the gain error in Rec.709 (the
    # colour matrix mixes the channels' errors with weights up to 2); 0.5 % worst tile.
    "flat_after_rel": 0.005,
}

WIDTH, HEIGHT = 480, 320
EXPOSURE = Exposure(time_s=1 / 100, f_number=8.0, iso=100)
AXIS = (17.0, -9.0)  # optical axis offset from the sensor centre, px
FOCAL = 380.0


def true_vignetting(height, width, mechanical=0.1):
    """(H, W, 3) cos^4 natural falloff of a lens of focal length 380 px whose axis is
    offset (+17, -9) px from the sensor centre, times a mechanical falloff
    1 - mechanical (r / half-diagonal)^6, with blue falling off 30 % faster in angle
    (colour shading); normalized to 1 at the sensor centre."""
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    cu, cv = width / 2 + AXIS[0], height / 2 + AXIS[1]
    uu, vv = np.meshgrid(u, v)
    half_diag2 = (width ** 2 + height ** 2) / 4
    out = []
    for stretch in (1.0, 1.0, 1.3):
        def falloff(du, dv):
            r2 = du ** 2 + dv ** 2
            return (1 + r2 * stretch ** 2 / FOCAL ** 2) ** -2 * (1 - mechanical * (r2 / half_diag2) ** 3)
        out.append(falloff(uu - cu, vv - cv) / falloff(width / 2 - cu, height / 2 - cv))
    return np.stack(out, axis=-1)


def test_cos4_is_exact_in_the_radial_model():
    """1 / cos^4 = (1 + r^2 / f^2)^2 = 1 + 2 a s + a^2 s^2 with s = r^2 / half-diagonal^2
    and a = half-diagonal^2 / f^2: the model's closed form for natural falloff."""
    a = (WIDTH ** 2 + HEIGHT ** 2) / 4 / FOCAL ** 2
    centre = [(WIDTH / 2 + AXIS[0]) / WIDTH, (HEIGHT / 2 + AXIS[1]) / HEIGHT]
    gain = vignetting(np.array(centre + [1.0, 2 * a, a * a]), HEIGHT, WIDTH)
    np.testing.assert_allclose(gain, true_vignetting(HEIGHT, WIDTH, mechanical=0.0)[:, :, 0],
                               rtol=TOL["closed_form"])


def test_noiseless_fit_finds_the_optical_centre():
    v = true_vignetting(HEIGHT, WIDTH, mechanical=0.0)[:, :, 2]
    params, resid = fit_gain(v, np.ones(v.shape, bool), terms=3, block=1)
    centre = params[:2] * [WIDTH, HEIGHT]
    np.testing.assert_allclose(centre, [WIDTH / 2 + AXIS[0], HEIGHT / 2 + AXIS[1]], atol=TOL["centre_px"])
    np.testing.assert_allclose(vignetting(params, HEIGHT, WIDTH), v, rtol=TOL["noiseless_fit"])


def _write_flats(folder, rng, levels=(0.45, 0.40, 0.5)):
    folder.mkdir(parents=True, exist_ok=True)
    sensor = Sensor()
    # Vignetting acts on the camera's own channels (optics before the CFA): a grey target
    # gives white-balanced camera RGB level * v, which rawsim receives as Rec.709 through
    # the camera's colour matrix.
    m = camera_to_rec709_matrix(np.asarray(sensor.xyz_to_camera), sensor.neutral)
    v = true_vignetting(HEIGHT, WIDTH) @ m.T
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
    assert np.sqrt(np.mean(rel ** 2)) < TOL["gain_rms_rel"]
    assert np.percentile(rel, 99) < TOL["gain_p99_rel"]
    assert rel.max() < TOL["gain_max_rel"], rel.max()
    assert summary["gain_min"][2] < summary["gain_min"][0]  # blue falls off faster
    # load_gain at full size returns the map, at half size the polynomial re-evaluated.
    np.testing.assert_array_equal(load_gain(out, (HEIGHT, WIDTH)), gain)
    half = load_gain(out, (HEIGHT // 2, WIDTH // 2))
    truth_half = truth.reshape(HEIGHT // 2, 2, WIDTH // 2, 2, 3).mean(axis=(1, 3))
    assert np.percentile(np.abs(half / truth_half - 1), 99) < TOL["gain_p99_rel"]


def _tile_means(image, size=16):
    """Means of the valid pixels of (H, W, 3) over size x size tiles."""
    h, w = HEIGHT // size * size, WIDTH // size * size
    m = image.mask[:h, :w, None].astype(np.float64)
    rgb = np.where(m > 0, image.rgb[:h, :w], 0.0)
    total = rgb.reshape(h // size, size, w // size, size, 3).sum(axis=(1, 3))
    count = m.reshape(h // size, size, w // size, size, 1).sum(axis=(1, 3))
    return total / count


def test_linearize_with_gain_is_flat(flat_dir, tmp_path):
    out = tmp_path / "flatfield.exr"
    calibrate(flat_dir, out)
    photo = sorted(flat_dir.glob("*.dng"))[0]
    reference = _tile_means(linearize_view([photo], flatfield=true_vignetting(HEIGHT, WIDTH)))
    tiles = _tile_means(linearize_view([photo], flatfield=out))
    error = np.abs(tiles / reference - 1)
    assert error.max() < TOL["flat_after_rel"], error.max()
    raw_tiles = _tile_means(linearize_view([photo]))
    # Without the gain the corners are tens of percent darker: the test can fail.
    assert np.abs(raw_tiles / reference - 1).max() > 10 * TOL["flat_after_rel"]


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
