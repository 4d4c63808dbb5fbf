"""linearize's fast path (Conf.fast) against its reference path (Conf(fast=False)).

The reference functions (demosaic_bilinear, interpolation_variance, per-site levels,
numpy colour products) are the definition; the fast ones compute the same filters on
the Bayer sub-planes. Tolerances:

- KERNEL_EXACT: the sub-plane demosaic sums the same taps in another order, which in
  float32 changes a value by at most a few units in the last place; interpolation
  variance filters the same kernels (once instead of twice) and is bit-identical.
- VIEW_REL: a whole view adds OpenCV's colour transform (the same three products per
  pixel summed in another order): a few float32 ulps, 2**-23 = 1.2e-7 each, so 1e-6
  of the brightest valid value; the masks, which threshold those values, must agree
  exactly on these scenes (no pixel sits within an ulp of a threshold).
"""

from __future__ import annotations

import numpy as np
import pytest

from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from core.capture import load_capture
from core.linear import read_linear
from core.linear import LinearImage
from core.develop.demosaic import (bayer_phases, demosaic_bilinear, demosaic_bilinear_fast, interpolation_variance,
                                   interpolation_variance_fast)
from stages import linearize as lin

KERNEL_ULPS = 4
"""Units in the last place (float32) between the fast and the reference demosaic."""
VIEW_REL = 1e-6
"""Largest difference of a whole view's values, relative to its brightest valid value (masked
pixels: to its brightest value)."""

PATTERNS = {"RGGB": [[0, 1], [1, 2]], "GRBG": [[1, 0], [2, 1]], "BGGR": [[2, 1], [1, 0]], "GBRG": [[1, 2], [0, 1]]}


def _ulps(a, b):
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), np.finfo(np.float32).tiny)
    return np.abs(a.astype(np.float64) - b) / (scale * np.finfo(np.float32).eps)


@pytest.mark.parametrize("name", sorted(PATTERNS))
def test_fast_kernels_match_reference(name):
    rng = np.random.default_rng(3)
    h, w = 36, 50
    colours = np.tile(np.array(PATTERNS[name], np.int8), (h // 2, w // 2))
    cfa = rng.random((h, w), dtype=np.float32)
    var = rng.random((h, w), dtype=np.float32) * 1e-3
    ref_rgb, ref_var = demosaic_bilinear(cfa, colours, var)
    rgb, v = demosaic_bilinear_fast(cfa, colours, var)
    assert rgb.shape == ref_rgb.shape and v.shape == ref_var.shape
    # Every pixel, the renormalized rim included.
    assert _ulps(rgb, ref_rgb).max() <= KERNEL_ULPS
    assert _ulps(v, ref_var).max() <= KERNEL_ULPS
    np.testing.assert_array_equal(interpolation_variance_fast(cfa, colours, var),
                                  interpolation_variance(cfa, colours, var))


def _assert_close(fast, ref):
    """Valid pixels within VIEW_REL of the brightest valid value; masked ones (clipped
    pixels keep a large fallback value) within VIEW_REL of the brightest of all."""
    np.testing.assert_array_equal(fast.mask, ref.mask)
    for a, b in ((fast.rgb, ref.rgb), (fast.variance, ref.variance)):
        err = np.abs(a - b)
        assert err[ref.mask].max() <= VIEW_REL * float(np.abs(b[ref.mask]).max())
        assert err.max() <= VIEW_REL * float(np.abs(b).max())


def test_assert_close_fails_on_a_difference():
    ref = LinearImage(np.ones((4, 4, 3), np.float32), np.ones((4, 4), bool), np.ones((4, 4, 3), np.float32))
    off = LinearImage(ref.rgb * (1 + 1e-5), ref.mask, ref.variance)
    _assert_close(ref, ref)
    with pytest.raises(AssertionError):
        _assert_close(off, ref)


def test_ulps_helper_fails_on_a_difference():
    a = np.ones(4, np.float32)
    b = a.copy()
    b[2] = np.nextafter(np.nextafter(b[2], 2, dtype=np.float32), 2, dtype=np.float32)
    assert _ulps(a, a).max() == 0 and _ulps(a, b).max() == pytest.approx(2, abs=0.01)


def test_bayer_phases_only_for_one_even_pattern():
    rggb = np.tile(np.array([[0, 1], [1, 2]], np.int8), (8, 8))
    np.testing.assert_array_equal(bayer_phases(rggb), [[0, 1], [1, 2]])
    assert bayer_phases(rggb[:, :-1]) is None          # odd width: reference path
    broken = rggb.copy()
    broken[5, 6] = 2
    assert bayer_phases(broken) is None               # not one 2x2 tiling
    assert bayer_phases(np.zeros((16, 16), np.int8)) is None


def _scene(h, w):
    y, x = np.mgrid[0:h, 0:w] / max(h, w)
    base = 0.2 + 0.6 * np.stack([x, y, 1 - x * y], axis=-1)
    edge = (x > 0.5)[..., None] * 0.3          # a sharp edge: interpolation variance at work
    photo = (base + edge) / Exposure().value * 0.5
    photo[: h // 6, : w // 6] *= 40.0          # clipped corner
    return photo


@pytest.mark.parametrize("cfa", ["RGGB", "GRBG"])
@pytest.mark.parametrize("max_size", [0, 30])
def test_fast_view_matches_reference(tmp_path, cfa, max_size):
    sensor = Sensor(cfa=cfa)
    path = tmp_path / "a.dng"
    write_dng(path, photo_to_raw(_scene(48, 64), sensor, Exposure(), np.random.default_rng(5)), sensor, Exposure())
    ref = lin.linearize_view([path], lin.Conf(fast=False, max_size=max_size))
    fast = lin.linearize_view([path], lin.Conf(fast=True, max_size=max_size))
    assert 0 < ref.mask.mean() < 1                        # clipped pixels masked: the masks are tested
    _assert_close(fast, ref)
    assert fast.meta == ref.meta


def test_fast_bracket_and_stage_in_processes(tmp_path):
    """A bracket (second-pass variance through the reference) and the stage's process pool
    (two workers) give the reference's output."""
    root = tmp_path / "cap"
    (root / "photos" / "b").mkdir(parents=True)
    (root / "capture.toml").write_text("")
    (root / "object.ply").write_text("ply\n")
    sensor = Sensor()
    rng = np.random.default_rng(9)
    for rel, exposure in (("a.dng", Exposure()), ("b/1.dng", Exposure(1 / 100, 8, 100)),
                          ("b/2.dng", Exposure(1 / 400, 8, 100))):
        write_dng(root / "photos" / rel, photo_to_raw(_scene(48, 64), sensor, exposure, rng), sensor, exposure)
    capture = load_capture(root)
    lin.run(lin.Conf(fast=False, workers=1), capture, tmp_path / "ref")
    result = lin.run(lin.Conf(fast=True, workers=2), capture, tmp_path / "fast")
    assert sorted(result.outputs) == ["a", "b"]
    for name in ("a", "b"):
        ref = read_linear(tmp_path / "ref" / "linear" / f"{name}.exr")
        fast = read_linear(tmp_path / "fast" / "linear" / f"{name}.exr")
        _assert_close(fast, ref)
