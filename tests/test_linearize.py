"""Stage linearize on synthetic truth radiance through fixtures.rawsim (DNGs written
into tmp_path): accuracy, clipping masks, bracket merge, linearity over 12 stops,
demosaics against OpenCV and slow loops, downscale, I/O, and bad input."""

import json

import cv2
import numpy as np
import pytest

from fixtures.rawsim import Exposure, Sensor, photo_to_camera, photo_to_raw, write_dng
from core.capture import load_capture
from core.errors import CaptureError
from core.linear import read_linear, write_linear
from core.develop.colour import camera_to_rec709_matrix
from core.develop.decode import _dng_colour_matrix, decode_raw
from core.develop.demosaic import DEMOSAIC_FOOTPRINT, DEMOSAIC_METHODS, demosaic_bilinear, interpolation_variance
from core.develop.downscale import block_variance_factor, downscale_area, downscale_factor
from core.develop.merge import merge_exposures
import core.develop as develop
from stages import linearize as lin

TOL = {
    # OpenCV's bilinear demosaic rounds to integer DN.
    "opencv_dn": 0.5 + 1e-3,
    # float32 filters against float64 loops.
    "float32_rel": 2e-6,
    # Noiseless: 0.5 DN of quantization on >= 1% of full scale (>= 158 DN) is 0.3%, and
    # the colour matrix (row norm ~3.7) amplifies it; 1% is the bound.
    "noiseless_rel": 0.01,
    # Noisy: bias of the mean over ~8000 well-exposed pixels (per-pixel noise ~2%).
    "bias_rel": 0.002,
    # The predicted variance is exact for bilinear: z-scores' std within 5% of 1 (the
    # std of a std over 8000 samples is ~1%).
    "zscore_std": 0.05,
    # Merged z-scores over ~4000 background pixels: weights evaluated at the merged
    # estimate slightly over-state the variance (measured std 0.96-0.99).
    "merged_zscore_std": 0.1,
    # The interpolation-variance heuristic on texture: measured z std 0.9-1.5 per channel
    # (it under-covers G, whose errors Malvar shares); the band says "near 1", against
    # 16-21 without it.
    "interp_zscore": (0.7, 1.8),
    # Issue 4: a bracket recovers highlights that clip in the long exposure to 2%.
    "bracket_rel": 0.02,
    # 12 stops: each patch mean within 5 standard errors of truth, a conservative SE
    # from the largest pixel variance in the patch and its number of R (or B) sites.
    "stops_sigmas": 5.0,
    # Log-log slope of measured against true radiance over 12 stops.
    "slope": 0.005,
    # Exposure normalization: the same scene at different t, N, ISO, pixel means agree.
    "exposure_rel": 0.003,
}

SENSOR = Sensor()


def smooth_scene(h=96, w=128, peak=1.0):
    """A colourful smooth radiance field (no edges, where demosaics differ from truth)."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w], dtype=np.float64)[:, None, None]
    rgb = np.stack([0.25 + 0.6 * x, 0.35 + 0.4 * y, 0.6 - 0.35 * x * y], axis=-1)
    return rgb * peak


def exposure_for(peak_fraction, photo_peak, exposure_settings=(1 / 100, 8.0, 100)):
    """Scale so that the photo value `photo_peak` records `peak_fraction` of full scale in G."""
    e = Exposure(*exposure_settings)
    return e, peak_fraction / (photo_peak * e.value)


def shoot(tmp_path, name, photo, exposure=Exposure(), sensor=SENSOR, seed=0, noise=True):
    rng = np.random.default_rng(seed) if noise else None
    return write_dng(tmp_path / f"{name}.dng", photo_to_raw(photo, sensor, exposure, rng), sensor, exposure)


# ---------------------------------------------------------------------------
# Demosaics


def slow_demosaic(cfa, colours, method, variance):
    """Per-pixel loop over the published kernels: bilinear = mean of the same-colour
    sites in the 3x3 window; Malvar-He-Cutler = ICASSP 2004 figure 2 (interior only)."""
    g_at_rb = np.array([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1], [0, 0, 2, 0, 0], [0, 0, -1, 0, 0]]) / 8
    at_g_row = np.array([[0, 0, .5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1], [0, -1, 0, -1, 0],
                         [0, 0, .5, 0, 0]]) / 8
    rb_at_br = np.array([[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5], [0, 2, 0, 2, 0],
                         [0, 0, -1.5, 0, 0]]) / 8
    h, w = cfa.shape
    out = np.full((h, w, 3), np.nan)
    var = np.full((h, w, 3), np.nan)
    for i in range(2, h - 2):
        for j in range(2, w - 2):
            for c in range(3):
                if colours[i, j] == c:
                    out[i, j, c], var[i, j, c] = cfa[i, j], variance[i, j]
                    continue
                if method == "bilinear":
                    win = colours[i - 1:i + 2, j - 1:j + 2] == c
                    vals = cfa[i - 1:i + 2, j - 1:j + 2][win]
                    out[i, j, c] = vals.mean()
                    var[i, j, c] = variance[i - 1:i + 2, j - 1:j + 2][win].sum() / win.sum() ** 2
                    continue
                if c == 1:
                    k = g_at_rb
                elif colours[i, j] == 1:
                    k = at_g_row if colours[i, j - 1] == c else at_g_row.T
                else:
                    k = rb_at_br
                out[i, j, c] = (k * cfa[i - 2:i + 3, j - 2:j + 3]).sum()
                var[i, j, c] = (k ** 2 * variance[i - 2:i + 3, j - 2:j + 3]).sum()
    return out, var


def bayer(h, w):
    return np.tile(np.array([[0, 1], [1, 2]]), (h // 2, w // 2))


@pytest.mark.parametrize("method", list(DEMOSAIC_METHODS))
def test_demosaic_against_slow_loop(method):
    rng = np.random.default_rng(4)
    cfa = rng.uniform(0, 1, (12, 14)).astype(np.float32)
    var = rng.uniform(0.1, 1, (12, 14)).astype(np.float32)
    colours = bayer(12, 14)
    rgb, v = DEMOSAIC_METHODS[method](cfa, colours, var)
    ref, ref_var = slow_demosaic(cfa.astype(np.float64), colours, method, var.astype(np.float64))
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(rgb[inner], ref[inner], rtol=TOL["float32_rel"], atol=TOL["float32_rel"])
    np.testing.assert_allclose(v[inner], ref_var[inner], rtol=TOL["float32_rel"], atol=TOL["float32_rel"])


def test_bilinear_matches_opencv():
    """OpenCV's bilinear Bayer demosaic (COLOR_BayerRGGB2RGB) as the independent reference."""
    cfa = np.random.default_rng(5).integers(0, 4000, (24, 30)).astype(np.uint16)
    ours, _ = demosaic_bilinear(cfa.astype(np.float32), bayer(24, 30))
    ref = cv2.demosaicing(cfa, cv2.COLOR_BayerRGGB2RGB).astype(np.float64)
    # OpenCV's border rows/columns use their own extrapolation.
    assert np.abs(ours[1:-1, 1:-1] - ref[1:-1, 1:-1]).max() <= TOL["opencv_dn"]


@pytest.mark.parametrize("method", list(DEMOSAIC_METHODS))
def test_demosaic_exact_on_grey_ramp_and_linear(method):
    """A grey ramp (all channels equal, linear in x and y) is reproduced exactly by both
    (bilinear interpolation and MHC's zero-sum gradient terms are exact on planes), and
    the demosaic is linear: scaling the CFA by 2^-k over 12 stops scales the output."""
    h, w = 16, 20
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = 0.1 + 0.01 * x + 0.02 * y
    rgb, _ = DEMOSAIC_METHODS[method](ramp.astype(np.float32), bayer(h, w))
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(rgb[inner], np.repeat(ramp[inner][:, :, None], 3, axis=2), rtol=1e-5)
    cfa = np.random.default_rng(6).uniform(0, 1, (h, w)).astype(np.float32)
    base, _ = DEMOSAIC_METHODS[method](cfa, bayer(h, w))
    for k in range(13):
        scaled, _ = DEMOSAIC_METHODS[method](cfa * np.float32(2.0 ** -k), bayer(h, w))
        np.testing.assert_allclose(scaled * 2.0 ** k, base, rtol=TOL["float32_rel"], atol=1e-6)


def test_interpolation_variance_against_slow_loop():
    """max(d^2 - 3 n, 0) with d = bilinear - Malvar from the slow loops, and n its noise
    variance sum_s (w_bilinear - w_malvar)^2 var_s from their impulse responses."""
    rng = np.random.default_rng(15)
    h, w = 12, 14
    colours = bayer(h, w)
    cfa = rng.uniform(0, 1, (h, w))
    var = rng.uniform(0.001, 0.01, (h, w))
    ones = np.ones((h, w))
    d = slow_demosaic(cfa, colours, "bilinear", ones)[0] - slow_demosaic(cfa, colours, "malvar", ones)[0]
    n = np.zeros((h, w, 3))
    for i in range(h):
        for j in range(w):
            impulse = np.zeros((h, w))
            impulse[i, j] = 1.0
            wd = (slow_demosaic(impulse, colours, "bilinear", ones)[0]
                  - slow_demosaic(impulse, colours, "malvar", ones)[0])
            n += wd ** 2 * var[i, j]
    ref = np.maximum(d ** 2 - 3 * n, 0)
    got = interpolation_variance(cfa.astype(np.float32), colours, var.astype(np.float32))
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_allclose(got[inner], ref[inner], rtol=1e-4, atol=1e-7)
    # Both demosaics are exact on a plane: no interpolation variance there.
    y, x = np.mgrid[0:h, 0:w]
    plane = interpolation_variance((0.2 + 0.01 * x + 0.02 * y).astype(np.float32), colours, np.zeros((h, w)))
    assert np.abs(plane[inner]).max() < 1e-10


def textured_scene(h, w, seed=0):
    """Random colour texture at 1-8 px scales and a checkerboard of sharp edges."""
    rng = np.random.default_rng(seed)
    tex = sum(cv2.GaussianBlur(rng.uniform(0, 1, (h, w, 3)), (0, 0), s) * s for s in (1.0, 2.0, 4.0, 8.0))
    tex = tex / tex.max()
    yy, xx = np.mgrid[0:h, 0:w]
    tex[(xx // 16 + yy // 16) % 2 == 0] *= 0.3
    return 0.1 + tex


def test_interpolation_variance_covers_demosaic_error(tmp_path):
    """On texture the demosaic errs by far more than the noise: with the interpolation
    term the z-scores' std is near 1, without it it is > 5."""
    photo = textured_scene(96, 128) * 0.5 / Exposure().value
    path = shoot(tmp_path, "tex", photo, seed=16)
    noise_only = lin.linearize_view([path], lin.Conf(interpolation_variance=0.0))
    with_interp = lin.linearize_view([path], lin.Conf())
    ok = with_interp.mask
    z0 = ((noise_only.rgb - photo) / np.sqrt(noise_only.variance))[ok].std(axis=0)
    z1 = ((with_interp.rgb - photo) / np.sqrt(with_interp.variance))[ok].std(axis=0)
    assert np.all(z0 > 5)
    assert np.all((z1 > TOL["interp_zscore"][0]) & (z1 < TOL["interp_zscore"][1])), z1
    np.testing.assert_array_equal(noise_only.rgb, with_interp.rgb)


# ---------------------------------------------------------------------------
# Accuracy, noise, clipping


@pytest.mark.parametrize("cfa,method", [("RGGB", "bilinear"), ("RGGB", "malvar"), ("GRBG", "bilinear"),
                                        ("BGGR", "malvar")])
def test_noiseless_accuracy(tmp_path, cfa, method):
    """Every unclipped pixel above 1% of full scale within 1% of the truth radiance, for
    each demosaic and Bayer phase (the pattern is read from the file)."""
    photo = smooth_scene()
    exposure, scale = exposure_for(0.8, photo.max())
    truth = photo * scale
    sensor = Sensor(cfa=cfa)
    image = lin.linearize_view([shoot(tmp_path, "a", truth, exposure, sensor=sensor, noise=False)],
                               lin.Conf(demosaic=method))
    # The demosaic's rim is masked by design; the rest is valid.
    r = DEMOSAIC_FOOTPRINT[method]
    assert image.rgb.shape == truth.shape and image.mask[r:-r, r:-r].all()
    assert not image.mask[0].any() and not image.mask[:, -1].any()
    bright = (truth.min(axis=2) * exposure.value > 0.01) & image.mask
    rel = np.abs(image.rgb - truth) / truth
    assert rel[bright].max() < TOL["noiseless_rel"]
    assert image.meta["pipeline:exposure"] == pytest.approx(exposure.value)


@pytest.mark.parametrize("iso", [100, 800])
def test_noisy_bias_and_variance_model(tmp_path, iso):
    """Relative bias < 0.2% well above the noise floor; the variance channels predict the
    actual error: z = (rgb - truth) / sigma has unit standard deviation, at base ISO and
    at ISO 800 (8x fewer electrons per DN, read from the file's NoiseProfile)."""
    photo = smooth_scene()
    exposure, scale = exposure_for(0.7, photo.max(), (1 / 100, 8.0, iso))
    truth = photo * scale
    image = lin.linearize_view([shoot(tmp_path, "a", truth, exposure, seed=7)], lin.Conf())
    inner = (slice(2, -2), slice(2, -2))
    rel = (image.rgb - truth) / truth
    assert np.all(np.abs(rel[inner].mean(axis=(0, 1))) < TOL["bias_rel"])
    z = (image.rgb - truth) / np.sqrt(image.variance)
    assert np.all(np.abs(z[inner].std(axis=(0, 1)) - 1) < TOL["zscore_std"])


def test_clipped_pixels_are_masked(tmp_path):
    """Every pixel whose demosaic footprint holds a site at or above the clip level is
    masked; pixels away from the highlight stay valid."""
    h, w = 64, 80
    photo = smooth_scene(h, w)
    yy, xx = np.mgrid[0:h, 0:w]
    disc = (yy - 30) ** 2 + (xx - 40) ** 2 < 12 ** 2
    photo[disc] *= 6.0
    exposure, scale = exposure_for(0.5, smooth_scene(h, w).max())
    truth = photo * scale
    for method, radius in DEMOSAIC_FOOTPRINT.items():
        image = lin.linearize_view([shoot(tmp_path, "c", truth, exposure, seed=8)], lin.Conf(demosaic=method))
        camera = photo_to_camera(truth, SENSOR) * exposure.value
        site = np.take_along_axis(camera, bayer(h, w)[:, :, None], axis=2)[:, :, 0]
        clipped_site = site >= lin.Conf().clip_fraction
        assert clipped_site.any()
        spoiled = cv2.dilate(clipped_site.astype(np.uint8), np.ones((2 * radius + 1,) * 2, np.uint8)) > 0
        assert not image.mask[spoiled].any()
        far = cv2.dilate(disc.astype(np.uint8), np.ones((9, 9), np.uint8)) == 0
        far[:radius] = far[-radius:] = far[:, :radius] = far[:, -radius:] = False
        assert image.mask[far].mean() > 0.999


def test_dead_sites_are_masked(tmp_path):
    """CFA sites read as 0 (LibRaw's mark for bad pixels, far below black) spoil exactly
    the pixels whose footprint holds them."""
    h, w = 32, 40
    photo = smooth_scene(h, w) * 0.4 / (smooth_scene(h, w).max() * Exposure().value)
    cfa = photo_to_raw(photo, SENSOR, Exposure(), np.random.default_rng(12))
    dead = np.zeros((h, w), bool)
    dead[[5, 11, 20], [7, 30, 16]] = True
    cfa[dead] = 0
    image = lin.linearize_view([write_dng(tmp_path / "dead.dng", cfa, SENSOR, Exposure())], lin.Conf())
    spoiled = cv2.dilate(dead.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert not image.mask[spoiled].any()
    assert image.mask[1:-1, 1:-1][~spoiled[1:-1, 1:-1]].all()


def test_bracket_recovers_highlights(tmp_path):
    """A highlight that clips in the long exposure is recovered from the short ones within
    2%, the background keeps the long exposure's low noise, and the merged dynamic range
    exceeds each single exposure's."""
    h, w = 64, 80
    photo = smooth_scene(h, w)
    yy, xx = np.mgrid[0:h, 0:w]
    spot = (yy - 32) ** 2 + (xx - 40) ** 2 < 10 ** 2
    photo[spot] *= 40.0
    base = Exposure(1 / 30, 8.0, 100)
    scale = 0.6 / (smooth_scene(h, w).max() * base.value)
    truth = photo * scale
    times = (1 / 30, 1 / 250, 1 / 2000)
    files = [shoot(tmp_path, f"b{i}", truth, Exposure(t, 8.0, 100), seed=10 + i) for i, t in enumerate(times)]
    long_only = lin.linearize_view(files[:1], lin.Conf())
    short_only = lin.linearize_view(files[2:], lin.Conf())
    merged = lin.linearize_view(files, lin.Conf())
    inner_spot = cv2.erode(spot.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert not long_only.mask[inner_spot].any()
    assert merged.mask[inner_spot].all()
    rel = np.abs(merged.rgb - truth) / truth
    assert np.median(rel[inner_spot]) < TOL["bracket_rel"]
    assert abs(((merged.rgb - truth) / truth)[inner_spot].mean()) < TOL["bracket_rel"] / 4
    background = cv2.dilate(spot.astype(np.uint8), np.ones((9, 9), np.uint8)) == 0
    assert np.median(merged.variance[background]) < 0.2 * np.median(short_only.variance[background])
    # The merged variance predicts the merged error (inverse-variance weights at the
    # merged estimate).
    background[:2] = background[-2:] = background[:, :2] = background[:, -2:] = False
    z = (merged.rgb - truth) / np.sqrt(merged.variance)
    assert np.all(np.abs(z[background].std(axis=0) - 1) < TOL["merged_zscore_std"])
    stops = merged.meta["pipeline:dynamic_range_stops"]
    assert stops > long_only.meta["pipeline:dynamic_range_stops"] + 2
    assert stops > short_only.meta["pipeline:dynamic_range_stops"]
    assert merged.meta["pipeline:exposures"] == pytest.approx([Exposure(t, 8.0, 100).value for t in times])


def test_merge_exposures_closed_form():
    """Inverse-variance mean sum(v / s2) / sum(1 / s2) over the valid exposures, variance
    1 / sum(1 / s2); where none is valid, the fallback exposure."""
    rng = np.random.default_rng(14)
    values = [rng.uniform(0, 1, (5, 6, 3)).astype(np.float32) for _ in range(3)]
    variances = [rng.uniform(0.1, 1, (5, 6, 3)).astype(np.float32) for _ in range(3)]
    valid = [rng.uniform(0, 1, (5, 6)) > 0.4 for _ in range(3)]
    merged, var, any_valid = merge_exposures(values, variances, valid, fallback=2)
    for i in range(5):
        for j in range(6):
            ks = [k for k in range(3) if valid[k][i, j]]
            assert any_valid[i, j] == bool(ks)
            if not ks:
                np.testing.assert_array_equal(merged[i, j], values[2][i, j])
                continue
            w = np.array([1 / variances[k][i, j] for k in ks], dtype=np.float64)
            v = np.array([values[k][i, j] for k in ks], dtype=np.float64)
            np.testing.assert_allclose(merged[i, j], (w * v).sum(0) / w.sum(0), rtol=1e-5)
            np.testing.assert_allclose(var[i, j], 1 / w.sum(0), rtol=1e-5)


def test_linear_over_12_stops(tmp_path):
    """13 grey patches from 90% of full scale down 12 stops in one photo: each patch's
    mean matches the truth within its standard error (a 1 DN black-level error would be
    25% at the darkest), and the log-log slope is 1."""
    n, size = 13, 32
    levels = 0.9 * 2.0 ** -np.arange(n)
    exposure = Exposure(1 / 100, 8.0, 100)
    photo = np.repeat(np.repeat(levels, size)[None, :, None], size, axis=0) * np.ones(3)
    photo = photo / exposure.value
    image = lin.linearize_view([shoot(tmp_path, "s", photo, exposure, seed=20)], lin.Conf(black_snr=-np.inf))
    means, truths = [], []
    for k in range(n):
        patch = (slice(2, size - 2), slice(k * size + 2, (k + 1) * size - 2))
        got = image.rgb[patch].mean(axis=(0, 1))
        truth = photo[0, k * size]
        n_rb = (size - 4) ** 2 / 4
        se = np.sqrt(image.variance[patch].max(axis=(0, 1)) / n_rb)
        assert np.all(np.abs(got - truth) < TOL["stops_sigmas"] * se), (k, got, truth, se)
        means.append(got[1])
        truths.append(truth[1])
    slope = np.polyfit(np.log2(truths[:10]), np.log2(means[:10]), 1)[0]
    assert abs(slope - 1) < TOL["slope"]


def test_exposure_normalization_and_missing_metadata(tmp_path):
    """Photo units do not depend on t, N or ISO; without metadata E = 1 and a warning."""
    photo = smooth_scene(48, 64)
    settings = [(1 / 60, 8.0, 100), (1 / 250, 4.0, 200), (1 / 30, 11.0, 100)]
    means = []
    for i, s in enumerate(settings):
        e = Exposure(*s)
        scale = 0.5 / (photo.max() * Exposure(*settings[0]).value)
        image = lin.linearize_view([shoot(tmp_path, f"e{i}", photo * scale, e, seed=30 + i)], lin.Conf())
        means.append(image.rgb[4:-4, 4:-4].mean(axis=(0, 1)) / scale)
    np.testing.assert_allclose(means, [means[0]] * 3, rtol=TOL["exposure_rel"])
    bare = Exposure(None, None, None)
    image = lin.linearize_view([shoot(tmp_path, "bare", photo * 0.3, bare)], lin.Conf())
    assert image.meta["pipeline:exposure"] == 1.0
    assert any("exposure E = 1" in w for w in image.meta["pipeline:warnings"])
    np.testing.assert_allclose(image.rgb[4:-4, 4:-4].mean(axis=(0, 1)) / 0.3, photo[4:-4, 4:-4].mean(axis=(0, 1)),
                               rtol=TOL["exposure_rel"])


def test_linearization_table_and_colour_matrix(tmp_path):
    """A DNG storing square-root-encoded values with a LinearizationTable linearizes like
    the plain DNG; the colour_matrix argument replaces the file's matrix; a flat field
    divides."""
    photo = smooth_scene(48, 64) * 0.5 / (smooth_scene(48, 64).max() * Exposure().value)
    cfa = photo_to_raw(photo, SENSOR, Exposure(), rng=None)
    table = np.round((np.arange(4096) / 4095.0) ** 2 * 16383).astype(np.uint16)
    # Stored index: the table entry closest to each value.
    stored = np.abs(table[None, :].astype(np.int64) - cfa.reshape(-1, 1)).argmin(axis=1).reshape(cfa.shape)
    encoded = write_dng(tmp_path / "lut.dng", stored.astype(np.uint16), SENSOR, Exposure(), linearization_table=table)
    plain_file = write_dng(tmp_path / "plain.dng", table[stored], SENSOR, Exposure())
    a = lin.linearize_view([encoded], lin.Conf())
    b = lin.linearize_view([plain_file], lin.Conf())
    np.testing.assert_array_equal(a.rgb, b.rgb)
    m = camera_to_rec709_matrix(np.array(SENSOR.xyz_to_camera), SENSOR.neutral)
    c = lin.linearize_view([plain_file], lin.Conf(), colour_matrix=m)
    np.testing.assert_allclose(c.rgb, b.rgb, rtol=1e-5, atol=1e-6)
    ident = lin.linearize_view([plain_file], lin.Conf(), colour_matrix=np.eye(3))
    np.testing.assert_allclose(ident.rgb @ m.T, b.rgb, rtol=1e-4, atol=1e-5)
    halved = lin.linearize_view([plain_file], lin.Conf(), flatfield=np.full((48, 64), 2.0))
    np.testing.assert_allclose(halved.rgb * 2, b.rgb, rtol=1e-6)
    np.testing.assert_allclose(halved.variance * 4, b.variance, rtol=1e-5)
    with pytest.raises(CaptureError, match="full sensor size"):
        lin.linearize_view([plain_file], lin.Conf(), flatfield=np.ones((10, 10)))


# ---------------------------------------------------------------------------
# Downscale and I/O


def test_downscale_area_against_loop():
    rng = np.random.default_rng(9)
    rgb = rng.uniform(0, 1, (10, 13, 3)).astype(np.float32)
    var = rng.uniform(0, 1, (10, 13, 3)).astype(np.float32)
    mask = rng.uniform(0, 1, (10, 13)) > 0.1
    f = 3
    out, out_var, out_mask = downscale_area(rgb, var, mask, f)
    assert out.shape == (3, 4, 3)
    for i in range(3):
        for j in range(4):
            block = (slice(f * i, f * i + f), slice(f * j, f * j + f))
            np.testing.assert_allclose(out[i, j], rgb[block].mean(axis=(0, 1)), rtol=1e-6)
            np.testing.assert_allclose(out_var[i, j], var[block].sum(axis=(0, 1)) / f ** 4, rtol=1e-6)
            assert out_mask[i, j] == mask[block].all()
    assert downscale_factor(3000, 4000, 1024) == 4 and downscale_factor(100, 100, 0) == 1


@pytest.mark.parametrize("method", list(DEMOSAIC_METHODS))
def test_downscaled_variance_predicts_block_noise(tmp_path, method):
    """After downscaling, the variance channels still predict the error: demosaiced
    pixels share sites, and without block_variance_factor the R variance of a 4x4 block
    mean would be ~4.7x too small (bilinear)."""
    h, w = 128, 160
    photo = np.ones((h, w, 3)) * 0.3 / Exposure().value
    image = lin.linearize_view([shoot(tmp_path, "n", photo, seed=60)], lin.Conf(demosaic=method, max_size=40))
    assert image.meta["pipeline:downscale"] == 4
    inner = (slice(1, -1), slice(1, -1))
    z = (image.rgb[inner] - photo[0, 0]) / np.sqrt(image.variance[inner])
    # 38 x 30 blocks: the std of a std over ~1100 samples is ~2%; the channels mix
    # correlated Malvar planes (its diagonal approximation over-states the variance).
    low = 0.65 if method == "malvar" else 0.85
    assert np.all((z.std(axis=(0, 1)) > low) & (z.std(axis=(0, 1)) < 1.15))
    assert block_variance_factor("bilinear", 4)[0] == pytest.approx(4.69, abs=0.01)
    # Means over many downscaled pixels: the residual correlation kappa(24) / kappa(4).
    k24, k4 = np.array(block_variance_factor(method, 24)), np.array(block_variance_factor(method, 4))
    np.testing.assert_allclose(image.meta["pipeline:noise_correlation"], k24 / k4, atol=1e-4)


def test_block_variance_factor_against_monte_carlo():
    """kappa from impulses vs white noise through the demosaic and block means (seeded)."""
    rng = np.random.default_rng(13)
    f, n = 4, 256
    colours = bayer(n, n)
    cfa = rng.normal(size=(n, n)).astype(np.float32)
    rgb, var = demosaic_bilinear(cfa, colours, np.ones((n, n), np.float32))
    blocks = rgb[4:-4, 4:-4].reshape(62, f, 62, f, 3).mean(axis=(1, 3))
    predicted = np.array(block_variance_factor("bilinear", f)) * var[4:-4, 4:-4].mean(axis=(0, 1)) / f ** 2
    # 3844 blocks: the sample variance has a relative standard error of ~2.3%.
    np.testing.assert_allclose(blocks.var(axis=(0, 1)), predicted, rtol=0.08)


def test_write_read_linear_and_max_size(tmp_path):
    from core.files import write_exr
    from core.linear import read_luminance

    photo = smooth_scene(48, 64) * 20
    image = lin.linearize_view([shoot(tmp_path, "d", photo)], lin.Conf(max_size=32))
    assert image.rgb.shape == (24, 32, 3) and image.meta["pipeline:downscale"] == 2
    path = write_linear(tmp_path / "linear" / "d.exr", image, "zip")
    back = read_linear(path)
    np.testing.assert_array_equal(back.rgb, image.rgb)
    np.testing.assert_array_equal(back.mask, image.mask)
    np.testing.assert_array_equal(back.variance, image.variance)
    assert back.meta["pipeline:downscale"] == 2 and back.downscale == 2.0
    assert back.meta["pipeline:source"] == [str(tmp_path / "d.dng")]
    assert back.meta["pipeline:colour_matrix"] == image.meta["pipeline:colour_matrix"]
    lum, valid, downscale = read_luminance(path)
    np.testing.assert_allclose(lum, image.rgb.astype(np.float64) @ [0.2126, 0.7152, 0.0722], rtol=1e-12)
    assert downscale == 2.0 and np.array_equal(valid, image.mask & np.isfinite(image.rgb).all(-1))
    write_exr(tmp_path / "rgb.exr", np.zeros((4, 4, 3)))
    with pytest.raises(CaptureError, match="not written by linearize"):
        read_linear(tmp_path / "rgb.exr")
    for bad, why in (("two", "is not a number"), ("0", "must be > 0")):
        image.meta["pipeline:downscale"] = bad
        with pytest.raises(CaptureError, match=why):
            read_linear(write_linear(tmp_path / "bad.exr", image, "zip"))


def test_linear_tiff_input(tmp_path):
    """A 16-bit linear TIFF is taken as linear Rec.709 (value / 65535), E = 1 with a warning."""
    import OpenImageIO as oiio

    values = np.random.default_rng(11).integers(1000, 60000, (24, 32, 3)).astype(np.uint16)
    path = tmp_path / "lin.tif"
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(32, 24, 3, oiio.UINT16))
    out.write_image(values)
    out.close()
    image = lin.linearize_view([path], lin.Conf())
    np.testing.assert_allclose(image.rgb, values / 65535.0, rtol=1e-6)
    assert image.mask.all()
    assert any("exposure E = 1" in w for w in image.meta["pipeline:warnings"])


def test_linear_exr_input_round_trip(tmp_path):
    """linearize's own EXR, fed back as input, comes out unchanged (mask and variance kept)."""
    photo = smooth_scene(32, 40) * 0.4 / (smooth_scene(32, 40).max() * Exposure().value)
    first = lin.linearize_view([shoot(tmp_path, "r", photo)], lin.Conf())
    path = write_linear(tmp_path / "r.exr", first, "zip")
    again = lin.linearize_view([path], lin.Conf())
    np.testing.assert_array_equal(again.rgb, first.rgb)
    np.testing.assert_array_equal(again.mask, first.mask)
    np.testing.assert_array_equal(again.variance, first.variance)


# ---------------------------------------------------------------------------
# The stage, and bad input


def make_capture(root, photos):
    """A capture directory with `photos` {relative path: (photo array, Exposure, Sensor)}."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "capture.toml").write_text("")
    (root / "object.ply").write_text("ply\n")
    for i, (rel, (photo, exposure, sensor)) in enumerate(sorted(photos.items())):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cfa = photo_to_raw(photo, sensor, exposure, np.random.default_rng(40 + i))
        write_dng(root / rel, cfa, sensor, exposure)
    return root


def scene(h=32, w=40):
    return smooth_scene(h, w) * 0.4 / (smooth_scene(h, w).max() * Exposure().value)


def test_run_writes_outputs_and_skips(tmp_path):
    e = Exposure()
    root = make_capture(tmp_path / "cap", {
        "photos/a.dng": (scene(), e, SENSOR),
        "photos/b/1.dng": (scene(), Exposure(1 / 100, 8, 100), SENSOR),
        "photos/b/2.dng": (scene(), Exposure(1 / 400, 8, 100), SENSOR),
    })
    capture = load_capture(root)
    out = tmp_path / "out"
    result = lin.run(lin.Conf(), capture, out)
    assert result.outputs == {"a": "linear/a.exr", "b": "linear/b.exr"}
    assert result.counts["views"] == 2 and result.counts["photos"] == 3 and not result.skipped
    record = json.loads((out / "linear" / "linearize.json").read_text())
    info = record["views"]["b"]
    assert info["make"] == SENSOR.make and info["model"] == SENSOR.model
    assert info["levels"]["white"] == SENSOR.white_level
    assert info["exposure"] == pytest.approx([Exposure(1 / 100, 8, 100).value, Exposure(1 / 400, 8, 100).value])
    assert np.array(info["colour_matrix"]).shape == (3, 3)
    b = read_linear(out / "linear" / "b.exr")
    np.testing.assert_allclose(np.median(b.rgb / scene(), axis=(0, 1)), 1.0, rtol=0.01)
    assert not list((out / "linear").glob(".staging-*"))
    again = lin.run(lin.Conf(workers=1), capture, out)
    assert again.skipped
    assert not lin.run(lin.Conf(), capture, out, force=True).skipped


def test_run_writes_reduced_copies_of_large_photos(tmp_path):
    # Photos longer than reduced_size get a copy of f x f block means beside them
    # (core.copies), exactly what pose would make of the photo; a run that makes none
    # (reduced_size 0) removes the last run's, which would no longer be of these photos.
    from core.copies import current_copy, read_reduced, reduce_view, reduced_header
    from core.linear import read_rgb

    root = make_capture(tmp_path / "cap", {"photos/a.dng": (scene(), Exposure(), SENSOR)})
    out = tmp_path / "out"
    result = lin.run(lin.Conf(reduced_size=16), load_capture(root), out)
    assert result.outputs == {"a": "linear/a.exr", "reduced/a": "linear/reduced/a.exr"}
    copy = out / "linear" / "reduced" / "a.exr"
    assert reduced_header(copy) == (3, (40, 32)) and current_copy(out / "linear" / "a.exr") == copy
    rgb, mask, downscale = read_rgb(out / "linear" / "a.exr")
    want_rgb, want_mask = reduce_view(rgb, mask & np.isfinite(rgb).all(-1), 3)
    got_rgb, got_mask, got_downscale = read_reduced(copy)
    assert got_rgb.shape == (10, 13, 3) and got_downscale == 3 * downscale
    np.testing.assert_array_equal(got_rgb, want_rgb)
    np.testing.assert_array_equal(got_mask, want_mask)
    np.testing.assert_allclose(got_rgb[1, 2], rgb[3:6, 6:9].reshape(-1, 3).mean(axis=0), rtol=1e-6)
    assert json.loads((out / "linear" / "linearize.json").read_text())["views"]["a"]["reduction"] == 3
    lin.run(lin.Conf(reduced_size=0), load_capture(root), out)
    assert not (out / "linear" / "reduced").exists()


def test_read_exr_rows(tmp_path):
    from core.files import read_exr, write_exr

    image = np.random.default_rng(3).normal(size=(23, 7, 5)).astype(np.float32)
    names = ["R", "G", "B", "mask", "var.R"]
    for compression in ("none", "zip"):
        path = write_exr(tmp_path / f"{compression}.exr", image, channels=names, compression=compression)
        for step in (1, 2, 5, 23, 30):
            rows, got, _ = read_exr(path, channels=("G", "mask"), rows=slice(None, None, step))
            assert got == ["G", "B", "mask"]
            np.testing.assert_array_equal(rows, image[::step, :, 1:4])
        some = [0, 1, 2, 7, 9, 10, 22]  # runs of consecutive rows, and single ones
        np.testing.assert_array_equal(read_exr(path, rows=some)[0], image[some])
        assert read_exr(path, rows=[])[0].shape == (0, 7, 5)
        for bad in ([3, 2], [5, 5], [23], [-1]):
            with pytest.raises(ValueError, match="rows must increase"):
                read_exr(path, rows=bad)


def bad_capture(tmp_path, case):
    good = (scene(), Exposure(), SENSOR)
    root = make_capture(tmp_path / case, {"photos/a.dng": good, "photos/b.dng": good})
    bad = root / "photos" / "b.dng"
    if case == "jpeg":
        bad.unlink()
        cv2.imwrite(str(root / "photos" / "b.jpg"), np.zeros((32, 40, 3), np.uint8))
        return root, "b.jpg", "JPG image is tone-mapped"
    if case == "truncated":
        bad.write_bytes(bad.read_bytes()[:-100])
        return root, "b.dng", "corrupt, truncated"
    if case == "corrupt":
        bad.write_bytes(b"II*\x00" + bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8)))
        return root, "b.dng", "LibRaw cannot read"
    if case == "empty_folder":
        (root / "photos" / "c").mkdir()
        return root, "photos/c", "empty folder"
    if case == "mixed_cameras":
        other = Sensor(model="OtherBody")
        write_dng(bad, photo_to_raw(scene(), other, Exposure(), None), other, Exposure())
        return root, "b.dng", "one camera"
    if case == "sizes":
        write_dng(bad, photo_to_raw(scene(40, 48), SENSOR, Exposure(), None), SENSOR, Exposure())
        return root, "b.dng", "48x40 pixels"
    raise ValueError(case)


@pytest.mark.parametrize("case", ["jpeg", "truncated", "corrupt", "empty_folder", "mixed_cameras", "sizes"])
def test_bad_input_names_the_file(tmp_path, case):
    root, name, match = bad_capture(tmp_path, case)
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match=match) as info:
        lin.run(lin.Conf(), load_capture(root), out)
    assert name in str(info.value)
    # Never a half-written output.
    assert not list((out / "linear").glob("*.exr")) if (out / "linear").exists() else True
    assert not (out / "linear" / "linearize.json").exists()
    if case != "empty_folder":
        result = lin.run(lin.Conf(skip_bad=True), load_capture(root), out)
        assert result.counts["skipped_files"] == 1 and list(result.outputs) == ["a"]
        assert any(name in w for w in result.warnings)


def test_failure_while_decoding_leaves_no_output(tmp_path, monkeypatch):
    """A view that fails after every file was opened (here: its pixels cannot be decoded)
    leaves no linear/*.exr and no record, even though other views succeeded."""
    good = (scene(), Exposure(), SENSOR)
    root = make_capture(tmp_path / "cap", {"photos/a.dng": good, "photos/b.dng": good, "photos/c.dng": good})
    real = decode_raw

    def failing(shot, conf, **kwargs):
        if shot.path.name == "c.dng":
            raise lin.BadFile(shot.path, f"{shot.path}: LibRaw cannot decode the pixels")
        return real(shot, conf, **kwargs)

    monkeypatch.setattr(develop, "decode_raw", failing)
    out = tmp_path / "out"
    with pytest.raises(CaptureError, match="c.dng"):
        lin.run(lin.Conf(workers=1), load_capture(root), out)
    assert list((out / "linear").iterdir()) == []
    # One worker: in this process, where the patched decode_raw is (worker processes are
    # spawned and import the real one).
    result = lin.run(lin.Conf(skip_bad=True, workers=1), load_capture(root), out)
    assert sorted(result.outputs) == ["a", "b"] and result.counts["dropped_views"] == 1


def test_dng_colour_matrix_prefers_d65():
    """With two calibrations, the one for D65 (illuminant 21) is used, in either slot."""

    class Tag:
        def __init__(self, values):
            self.values = values

    a = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    d65 = [2, 0, 0, 0, 2, 0, 0, 0, 2]
    tags = {"Image Tag 0xC621": Tag(a), "Image Tag 0xC65A": Tag([17]),
            "Image Tag 0xC622": Tag(d65), "Image Tag 0xC65B": Tag([21])}
    np.testing.assert_array_equal(_dng_colour_matrix(tags), np.diag([2.0, 2, 2]))
    tags = {"Image Tag 0xC621": Tag(d65), "Image Tag 0xC65A": Tag([21]),
            "Image Tag 0xC622": Tag(a), "Image Tag 0xC65B": Tag([17])}
    np.testing.assert_array_equal(_dng_colour_matrix(tags), np.diag([2.0, 2, 2]))
    assert _dng_colour_matrix({}) is None


@pytest.mark.parametrize("kwargs,match", [
    ({"demosaic": "vng"}, "not one of bilinear, malvar"),
    ({"clip_fraction": 1.5}, "clip_fraction"),
    ({"max_size": -1}, "max_size"),
    ({"reduced_size": -1}, "reduced_size"),
    ({"default_gain_e_per_dn": 0.0}, "default_gain_e_per_dn"),
])
def test_bad_conf(kwargs, match):
    with pytest.raises(CaptureError, match=match):
        lin.Conf(**kwargs)
    with pytest.raises(CaptureError, match="no files"):
        lin.linearize_view([], lin.Conf())
