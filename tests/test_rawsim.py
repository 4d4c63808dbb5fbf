"""Camera simulation (fixtures/rawsim.py): colour maths against published and LibRaw
references, the DNG round trip through rawpy and exifread, and the noise model's
statistics."""

import exifread
import numpy as np
import pytest
import rawpy

from fixtures.rawsim import CANON_5D2_XYZ_TO_CAMERA, Exposure, Sensor, photo_to_camera, photo_to_raw, write_dng
from core.develop.colour import XYZ_FROM_REC709, camera_to_rec709_matrix
from core.develop.merge import photo_exposure

TOL = {
    # IEC 61966-2-1 prints the sRGB -> XYZ matrix to 4 decimals; the closed form from
    # the BT.709 chromaticities differs by up to 1.1e-4 (rounding plus the standard's
    # own rounding of the primaries' white scaling).
    "iec_matrix": 2e-4,
    # LibRaw's rgb_cam uses its own 6-digit xyz_rgb constant (dcraw's), which differs
    # from the closed form by ~1e-4 per entry; propagated through the inverse: 3e-4.
    "libraw_rgb_cam": 1e-3,
    # DNG stores the matrix as SRATIONAL with denominators <= 10000: exact for 4 decimals.
    "colour_matrix": 1e-9,
    # AsShotNeutral is stored as RATIONAL with denominators <= 1e6.
    "neutral": 2e-6,
    # Rounding to integer DN: the noiseless signal is within half a DN.
    "quantization_dn": 0.5 + 1e-9,
    # Sample mean/variance over N = 20000 sites: relative standard error of the
    # variance ~ sqrt(2/N) = 1%, so 5% is a 5-sigma bound.
    "noise_variance_rel": 0.05,
}

IEC_SRGB_TO_XYZ = np.array([[0.4124, 0.3576, 0.1805],
                            [0.2126, 0.7152, 0.0722],
                            [0.0193, 0.1192, 0.9505]])


def test_rec709_to_xyz_matches_iec_61966():
    """Closed form from BT.709 primaries vs the matrix printed in IEC 61966-2-1."""
    assert np.abs(XYZ_FROM_REC709 - IEC_SRGB_TO_XYZ).max() < TOL["iec_matrix"]
    # RGB white maps to the XYZ of D65's chromaticity (0.3127, 0.3290) at Y = 1.
    np.testing.assert_allclose(XYZ_FROM_REC709 @ np.ones(3), [0.3127 / 0.3290, 1.0, 0.3583 / 0.3290], rtol=1e-12)


def test_colour_matrix_neutral_and_libraw(tmp_path):
    """M maps a white-balanced neutral to neutral with unit gain, a camera whose native
    RGB is Rec.709 gets the identity, and M equals LibRaw's own rgb_cam (computed by
    LibRaw's cam_xyz_coeff from the DNG's ColorMatrix1) for a daylight neutral."""
    cam = np.array(CANON_5D2_XYZ_TO_CAMERA)
    m = camera_to_rec709_matrix(cam)
    np.testing.assert_allclose(m @ np.ones(3), np.ones(3), atol=1e-12)
    np.testing.assert_allclose(camera_to_rec709_matrix(np.linalg.inv(XYZ_FROM_REC709)), np.eye(3), atol=1e-12)
    sensor = Sensor()
    path = write_dng(tmp_path / "a.dng", np.full((32, 32), 600, np.uint16), sensor, Exposure())
    with rawpy.imread(str(path)) as raw:
        rgb_cam = np.array(raw.color_matrix)[:, :3]
    assert np.abs(m - rgb_cam).max() < TOL["libraw_rgb_cam"]
    with pytest.raises(ValueError, match="3x3"):
        camera_to_rec709_matrix(np.ones((2, 3)))


def test_noiseless_raw_levels():
    """A neutral grey records the neutral's camera ratios at (white - black) E value."""
    sensor = Sensor()
    exposure = Exposure(time_s=1 / 30, f_number=4.0, iso=400)
    grey = 0.3
    photo = np.full((4, 6, 3), grey)
    cfa = photo_to_raw(photo, sensor, exposure, rng=None).astype(np.float64)
    e = photo_exposure(1 / 30, 4.0, 400)
    assert exposure.value == pytest.approx(e) and e == pytest.approx((1 / 30) * 4 / 16)
    black = np.array(sensor.black_level, dtype=np.float64).reshape(2, 2)
    colours = sensor.site_colours()
    for i in range(2):
        for j in range(2):
            expected = black[i, j] + (sensor.white_level - black[i, j]) * e * grey * sensor.neutral[colours[i, j]]
            assert np.abs(cfa[i::2, j::2] - expected).max() <= TOL["quantization_dn"]
    np.testing.assert_allclose(photo_to_camera(photo, sensor)[0, 0], grey * sensor.neutral, rtol=1e-12)


def test_clipping_and_bounds():
    sensor = Sensor()
    photo = np.zeros((4, 4, 3))
    photo[:2] = 1e6
    cfa = photo_to_raw(photo, sensor, Exposure(), np.random.default_rng(0))
    assert cfa.dtype == np.uint16
    assert np.all(cfa[:2] == sensor.white_level)
    assert cfa.max() <= sensor.white_level
    with pytest.raises(ValueError, match="even"):
        photo_to_raw(np.zeros((3, 4, 3)), sensor, Exposure(), None)
    with pytest.raises(ValueError, match="NaN"):
        photo_to_raw(np.full((2, 2, 3), np.nan), sensor, Exposure(), None)


def test_noise_statistics_match_poisson_gaussian():
    """DN variance over a flat field = signal / gain + read^2 + 1/12 (quantization),
    the model whose (S, O) write_dng stores as the DNG NoiseProfile."""
    sensor = Sensor(black_level=(512, 512, 512, 512))
    exposure = Exposure(time_s=1 / 100, f_number=8.0, iso=400)
    rng = np.random.default_rng(1)
    # Photo value giving ~3000 DN of green signal.
    value = 3000.0 / ((sensor.white_level - 512) * exposure.value)
    cfa = photo_to_raw(np.full((200, 200, 3), value), sensor, exposure, rng).astype(np.float64)
    green = cfa[0::2, 1::2].ravel() - 512
    mean_signal = (sensor.white_level - 512) * exposure.value * value * sensor.neutral[1]
    gain = sensor.gain_at(400)
    expected_var = mean_signal / gain + sensor.read_noise_dn ** 2 + 1 / 12
    assert abs(green.mean() - mean_signal) < 5 * np.sqrt(expected_var / green.size)
    assert abs(green.var() / expected_var - 1) < TOL["noise_variance_rel"]
    s, o = sensor.noise_profile(400)
    scale = sensor.white_level - 512
    x = mean_signal / scale
    assert (s * x + o) * scale ** 2 == pytest.approx(expected_var - 1 / 12, rel=1e-12)


def test_dng_round_trip_rawpy_and_exifread(tmp_path):
    """rawpy reads the CFA unchanged with the levels, pattern and white balance; exifread
    reads the exposure metadata, the colour matrix and the noise profile."""
    sensor = Sensor()
    exposure = Exposure(time_s=1 / 250, f_number=5.6, iso=200)
    rng = np.random.default_rng(2)
    photo = rng.uniform(0.0, 3.0, (48, 64, 3))
    cfa = photo_to_raw(photo, sensor, exposure, rng)
    path = write_dng(tmp_path / "shot.dng", cfa, sensor, exposure)
    with rawpy.imread(str(path)) as raw:
        np.testing.assert_array_equal(raw.raw_image_visible, cfa)
        assert raw.white_level == sensor.white_level
        colours = raw.raw_colors_visible[:2, :2]
        black = np.array(raw.black_level_per_channel)[colours]
        np.testing.assert_array_equal(black, np.array(sensor.black_level).reshape(2, 2))
        desc = raw.color_desc.decode()
        assert "".join(desc[c] for c in colours.ravel()) == "RGGB"
        wb = np.array(raw.camera_whitebalance[:3])
        np.testing.assert_allclose(wb / wb[1], sensor.neutral[1] / sensor.neutral, rtol=TOL["neutral"])
        assert raw.other.shutter_speed == pytest.approx(1 / 250, rel=1e-6)
        assert raw.other.aperture == pytest.approx(5.6, rel=1e-6)
    with open(path, "rb") as f:
        tags = exifread.process_file(f, details=False)
    assert float(tags["Image ExposureTime"].values[0]) == pytest.approx(1 / 250)
    assert float(tags["Image FNumber"].values[0]) == pytest.approx(5.6)
    assert int(tags["Image ISOSpeedRatings"].values[0]) == 200
    assert str(tags["Image Make"]) == sensor.make and str(tags["Image Model"]) == sensor.model
    matrix = np.array([float(v) for v in tags["Image Tag 0xC621"].values]).reshape(3, 3)
    np.testing.assert_allclose(matrix, CANON_5D2_XYZ_TO_CAMERA, atol=TOL["colour_matrix"])
    assert int(tags["Image Tag 0xC65A"].values[0]) == 21  # CalibrationIlluminant1 = D65
    neutral = np.array([float(v) for v in tags["Image Tag 0xC628"].values])
    np.testing.assert_allclose(neutral, sensor.neutral, rtol=TOL["neutral"])
    profile = [float(np.ravel(v)[0]) for v in tags["Image Tag 0xC761"].values]
    np.testing.assert_allclose(profile, sensor.noise_profile(200), rtol=1e-12)


def test_libraw_minimum_size(tmp_path):
    """LibRaw refuses images narrower than 22 pixels: fixtures must be at least that big."""
    path = write_dng(tmp_path / "tiny.dng", np.full((16, 16), 600, np.uint16), Sensor(), Exposure())
    with pytest.raises(rawpy.LibRawFileUnsupportedError):
        rawpy.imread(str(path))


def test_missing_metadata_leaves_tags_out(tmp_path):
    path = write_dng(tmp_path / "bare.dng", np.full((32, 32), 700, np.uint16), Sensor(),
                     Exposure(time_s=None, f_number=None, iso=None))
    with open(path, "rb") as f:
        tags = exifread.process_file(f, details=False)
    assert not {"Image ExposureTime", "Image FNumber", "Image ISOSpeedRatings"} & set(tags)
    assert Exposure(None, None, None).value == 1.0


def test_linearization_table_applied_by_libraw(tmp_path):
    """LibRaw maps stored values through a DNG LinearizationTable while decoding."""
    table = np.round(np.linspace(0, 1, 4096) ** 2 * 16383).astype(np.uint16)
    stored = np.random.default_rng(3).integers(0, 4096, (32, 32)).astype(np.uint16)
    path = write_dng(tmp_path / "lut.dng", stored, Sensor(), Exposure(), linearization_table=table)
    with rawpy.imread(str(path)) as raw:
        np.testing.assert_array_equal(raw.raw_image_visible, table[stored])
