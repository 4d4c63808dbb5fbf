"""Lat-long maps: directions, exact solid angles, lookup, rotation, resampling, loading.

References: the CAPTURE.md formulas written out directly, scipy.integrate.quad for
the row solid angles, scipy's RegularGridInterpolator for bilinear lookup, slow
explicit loops for area-weighted block averages.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.interpolate import RegularGridInterpolator

from core.errors import CaptureError
from core.files import write_exr
from core.reflect import latlong as ll

TOL = {
    # Closed-form trigonometry in double precision.
    "exact": 1e-12,
    # Sums of ~1e5 positive terms in double precision.
    "sum": 1e-10,
    # Values stored as float32 EXR.
    "float32": 1e-6,
}


def test_directions_follow_capture_convention():
    h, w = 6, 12
    d = ll.latlong_directions(h, w)
    i, j = 2, 7
    theta, phi = math.pi * (i + 0.5) / h, 2 * math.pi * (j + 0.5) / w
    expected = [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]
    assert np.max(np.abs(d[i, j] - expected)) < TOL["exact"]
    assert d[0, 0, 2] > 0.9 and d[-1, 0, 2] < -0.9  # row 0 looks up (+Z)
    assert np.max(np.abs(np.linalg.norm(d, axis=-1) - 1)) < TOL["exact"]


def test_solid_angles_are_exact():
    h, w = 9, 18
    omega = ll.latlong_solid_angles(h, w)
    assert abs(omega.sum() - 4 * math.pi) < TOL["exact"]
    for i in range(h):
        ref = quad(math.sin, math.pi * i / h, math.pi * (i + 1) / h)[0] * 2 * math.pi / w
        assert abs(omega[i, 3] - ref) < TOL["exact"]


def test_direction_to_latlong_inverts_directions():
    h, w = 10, 20
    row, col = ll.direction_to_latlong(ll.latlong_directions(h, w), h, w)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    assert np.max(np.abs(row - rows)) < 1e-9 and np.max(np.abs(col - cols)) < 1e-9


def test_lookup_is_bilinear_with_azimuth_wrap():
    rng = np.random.default_rng(0)
    h, w = 16, 32
    image = rng.uniform(size=(h, w, 3))
    # Reference: scipy's bilinear interpolator on the map padded by one wrapped column each side.
    padded = np.concatenate([image[:, -1:], image, image[:, :1]], axis=1)
    interp = RegularGridInterpolator((np.arange(h), np.arange(-1, w + 1)), padded)
    theta = rng.uniform(math.pi * 0.5 / h, math.pi * (h - 0.5) / h, 500)  # inside the centre rows
    phi = rng.uniform(0, 2 * math.pi, 500)
    dirs = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
    row, col = ll.direction_to_latlong(dirs, h, w)
    ref = interp(np.stack([row, col], axis=1))
    assert np.max(np.abs(ll.latlong_lookup(image, dirs) - ref)) < TOL["exact"]
    # At the poles the half row beyond the first/last centre takes that row's value.
    pole = ll.latlong_lookup(image, np.array([0.0, 0.0, 1.0]))
    assert np.all(pole >= image[0].min(axis=0) - TOL["exact"]) and np.all(pole <= image[0].max(axis=0) + TOL["exact"])


def test_rotate_moves_features_counter_clockwise():
    h, w = 4, 360
    image = np.zeros((h, w))
    image[:, 10] = 1.0  # a feature at map azimuth 10.5 degrees
    turned = ll.rotate_latlong(image, 90.0)
    assert np.argmax(turned[0]) == 100  # now at world azimuth 100.5 degrees
    # Fractional turns: equal to looking the original map up at R_z^T w (linear in azimuth).
    rng = np.random.default_rng(1)
    image = rng.uniform(size=(h, 72))
    turned = ll.rotate_latlong(image, 12.3)
    a = math.radians(12.3)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    ref = ll.latlong_lookup(image, ll.latlong_directions(h, 72) @ rz)
    assert np.max(np.abs(turned - ref)) < TOL["exact"]
    assert np.max(np.abs(turned.sum(axis=1) - image.sum(axis=1))) < TOL["sum"]


def test_downsample_preserves_power_at_any_ratio():
    rng = np.random.default_rng(2)
    image = rng.uniform(size=(512, 1024, 3))
    small = ll.downsample_latlong(image, 150, 300)
    power = lambda im: np.einsum("ijc,ij->c", im, ll.latlong_solid_angles(*im.shape[:2]))  # noqa: E731
    assert np.max(np.abs(power(small) / power(image) - 1)) < TOL["sum"]
    assert np.max(np.abs(ll.downsample_latlong(np.ones((512, 1024)), 150, 300) - 1)) < TOL["sum"]


def test_downsample_integer_factor_is_weighted_block_mean():
    rng = np.random.default_rng(3)
    image = rng.uniform(size=(8, 16))
    omega = ll.latlong_solid_angles(8, 16)
    small = ll.downsample_latlong(image, 4, 8)
    ref = np.empty((4, 8))
    for r in range(4):
        for c in range(8):
            block = (slice(2 * r, 2 * r + 2), slice(2 * c, 2 * c + 2))
            ref[r, c] = np.sum(image[block] * omega[block]) / np.sum(omega[block])
    assert np.max(np.abs(small - ref)) < TOL["exact"]


def test_load_envmap_clamps_scales_and_rotates(tmp_path):
    rng = np.random.default_rng(4)
    image = rng.uniform(-0.01, 1.0, size=(8, 16, 3)).astype(np.float32)
    path = write_exr(tmp_path / "env.exr", image)
    loaded = ll.load_envmap(path, scale=2.0, rotation_deg=45.0)  # 2 whole columns
    expected = np.roll(np.maximum(image, 0) * 2.0, 2, axis=1)
    assert loaded.dtype == np.float32 and loaded.shape == (8, 16, 3)
    assert np.max(np.abs(loaded - expected)) < TOL["float32"]


def test_load_envmap_rejects_bad_maps(tmp_path):
    with pytest.raises(CaptureError, match="not found"):
        ll.load_envmap(tmp_path / "missing.exr")
    square = write_exr(tmp_path / "square.exr", np.ones((8, 8, 3)))
    with pytest.raises(CaptureError, match="square.exr.*2:1"):
        ll.load_envmap(square)
    bad = np.ones((8, 16, 3), dtype=np.float32)
    bad[2, 3, 1] = np.nan
    with pytest.raises(CaptureError, match="nan.exr.*NaN"):
        ll.load_envmap(write_exr(tmp_path / "nan.exr", bad))
    with pytest.raises(CaptureError, match="scale"):
        ll.load_envmap(write_exr(tmp_path / "ok.exr", np.ones((8, 16, 3))), scale=-1.0)
