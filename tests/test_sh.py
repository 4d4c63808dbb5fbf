"""Real spherical harmonics: evaluation, projection, fitting and rotation.

References: scipy.special.sph_harm_y (complex SH with the Condon-Shortley phase),
Gauss-Legendre x uniform-azimuth quadrature, the closed forms of CAPTURE.md, the
addition theorem sum_m Y_lm(w)^2 = (2l + 1) / (4 pi), numpy least squares.
"""

import math

import numpy as np
import pytest
from scipy.special import sph_harm_y

from core.reflect import sh
from core.reflect.latlong import latlong_directions, latlong_lookup, rotate_latlong

TOL = {
    # Recurrence vs scipy's independent implementation, relative to each function's
    # largest magnitude on the samples: both are double precision; 1e-10 is the brief.
    "scipy": 1e-10,
    # Polynomial identities evaluated in double precision.
    "closed_form": 1e-12,
    # Gauss-Legendre (L + 1 nodes in z) x 2L + 2 azimuths integrates degree-2L products exactly.
    "orthonormal": 1e-12,
    # Addition theorem at l up to 120: sums of 241 squares in double precision.
    "addition": 1e-10,
    # Fejer's rule is exact for band-limited maps; only rounding remains.
    "fejer": 1e-10,
    # The brief's bar for projecting a band-limited map back with pixel solid angles.
    "area_fine": 1e-6,
    # Noiseless least squares and exact per-band rotation fits: rounding only.
    "fit": 1e-10,
    "rotation": 1e-11,
    # Bilinear resampling of a 256 x 512 map of an order-6 function: O(pixel^2) error.
    "rotation_resampled": 2e-3,
}


def random_dirs(count, seed):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def scipy_real_sh(l, m, dirs):
    """Real SH in the CAPTURE.md convention built from scipy's complex ones (mapping of sh.py)."""
    theta = np.arccos(np.clip(dirs[:, 2], -1, 1))
    phi = np.arctan2(dirs[:, 1], dirs[:, 0])
    y = sph_harm_y(l, abs(m), theta, phi)
    if m > 0:
        return math.sqrt(2) * (-1) ** m * y.real
    if m < 0:
        return math.sqrt(2) * (-1) ** m * y.imag
    return y.real


def test_matches_scipy_to_order_40():
    dirs = np.vstack([random_dirs(300, 1), [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]]])
    values = sh.sh_eval(dirs, 40)
    worst = 0.0
    for l in range(41):
        for m in range(-l, l + 1):
            ref = scipy_real_sh(l, m, dirs)
            scale = np.max(np.abs(ref))
            worst = max(worst, np.max(np.abs(values[:, sh.sh_index(l, m)] - ref)) / scale)
    assert worst < TOL["scipy"], worst
    # The comparison is sensitive to the phase convention: with the Condon-Shortley
    # phase (no (-1)^m) Y11 would be -0.488603 x, which this check must reject.
    with_cs_phase = scipy_real_sh(1, 1, dirs) * -1
    assert np.max(np.abs(values[:, sh.sh_index(1, 1)] - with_cs_phase)) > 0.1


def test_order2_closed_forms():
    d = random_dirs(200, 2)
    x, y, z = d.T
    c0, c1 = 0.5 / math.sqrt(math.pi), math.sqrt(3 / (4 * math.pi))
    c2, c20, c22 = 0.5 * math.sqrt(15 / math.pi), 0.25 * math.sqrt(5 / math.pi), 0.25 * math.sqrt(15 / math.pi)
    expected = np.stack(
        [np.full_like(x, c0), c1 * y, c1 * z, c1 * x, c2 * x * y, c2 * y * z, c20 * (3 * z * z - 1), c2 * x * z,
         c22 * (x * x - y * y)],
        axis=1,
    )
    assert np.max(np.abs(sh.sh_eval(d, 2) - expected)) < TOL["closed_form"]
    # CAPTURE.md's 6-digit constants are these values rounded.
    assert np.allclose([c0, c1, c2, c20, c22], [0.282095, 0.488603, 1.092548, 0.315392, 0.546274], atol=5e-7)


def test_orthonormal_by_quadrature():
    order = 12
    z, wz = np.polynomial.legendre.leggauss(order + 1)
    nphi = 2 * order + 2
    phi = 2 * np.pi * np.arange(nphi) / nphi
    s = np.sqrt(1 - z * z)
    dirs = np.stack(np.broadcast_arrays(s[:, None] * np.cos(phi), s[:, None] * np.sin(phi), z[:, None]), axis=-1)
    w = (wz[:, None] * np.full(nphi, 2 * np.pi / nphi)).ravel()
    y = sh.sh_eval(dirs.reshape(-1, 3), order)
    gram = (y * w[:, None]).T @ y
    assert np.max(np.abs(gram - np.eye(sh.sh_count(order)))) < TOL["orthonormal"]


def test_addition_theorem_high_order_is_stable():
    order = 120
    dirs = np.vstack([random_dirs(50, 3), [[0, 0, 1], [0, 0, -1], [1, 0, 0]]])
    y = sh.sh_eval(dirs, order)
    assert np.all(np.isfinite(y))
    l, _ = sh.sh_degrees(order)
    for band in (0, 1, 7, 40, 80, 120):
        total = np.sum(y[:, l == band] ** 2, axis=1)
        assert np.max(np.abs(total / ((2 * band + 1) / (4 * np.pi)) - 1)) < TOL["addition"]


def test_indexing_and_errors():
    assert sh.sh_count(2) == 9 and sh.sh_index(2, -2) == 4 and sh.sh_index(1, 1) == 3
    assert sh.sh_order_of(81) == 8
    l, m = sh.sh_degrees(3)
    assert all(sh.sh_index(a, b) == k for k, (a, b) in enumerate(zip(l, m)))
    with pytest.raises(ValueError, match="not \\(L \\+ 1\\)\\^2"):
        sh.sh_order_of(10)
    with pytest.raises(ValueError):
        sh.sh_index(1, 2)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        sh.sh_eval(np.zeros((4, 2)), 2)


def band_limited(order, channels, seed):
    return np.random.default_rng(seed).normal(size=(sh.sh_count(order), channels))


def test_render_matches_evaluate():
    coeffs = band_limited(5, 3, 4)
    image = sh.sh_render_latlong(coeffs, 16, 32)
    ref = sh.sh_evaluate(coeffs, latlong_directions(16, 32))
    assert np.max(np.abs(image - ref)) < TOL["closed_form"]


def test_fejer_projection_is_exact_for_band_limited_maps():
    order = 8
    coeffs = band_limited(order, 3, 5)
    image = sh.sh_render_latlong(coeffs, 2 * order + 1, 4 * order + 2)
    assert np.max(np.abs(sh.sh_project_latlong(image, order, rule="fejer") - coeffs)) < TOL["fejer"]
    # Projecting to a higher order than the content gives zeros in the extra bands.
    higher = sh.sh_project_latlong(sh.sh_render_latlong(coeffs, 40, 80), 12, rule="fejer")
    assert np.max(np.abs(higher[: sh.sh_count(order)] - coeffs)) < TOL["fejer"]
    assert np.max(np.abs(higher[sh.sh_count(order):])) < TOL["fejer"]


def test_area_projection_converges_to_coefficients():
    coeffs = band_limited(2, 1, 6)[:, 0]
    errors = {}
    for height in (256, 512, 2048):
        image = sh.sh_render_latlong(coeffs, height, 2 * height)
        errors[height] = np.max(np.abs(sh.sh_project_latlong(image, 2) - coeffs))
    assert errors[2048] < TOL["area_fine"], errors
    # Midpoint rule in theta: the error falls as dtheta^2 (ratio 4 per halving, allow 3.5-4.5).
    assert 3.5 < errors[256] / errors[512] < 4.5, errors


def test_area_projection_of_constant_is_exact():
    # Pixel solid angles sum to 4 pi, so the Y00 coefficient of 1 is sqrt(4 pi) exactly.
    coeffs = sh.sh_project_latlong(np.ones((37, 74)), 0)
    assert abs(coeffs[0] - math.sqrt(4 * math.pi)) < TOL["closed_form"]


def test_fit_recovers_coefficients_and_matches_lstsq():
    order = 4
    coeffs = band_limited(order, 3, 7)
    dirs = random_dirs(70000, 8)  # more than two streaming chunks
    values = sh.sh_evaluate(coeffs, dirs)
    fitted, info = sh.sh_fit(dirs, values, order)
    assert np.max(np.abs(fitted - coeffs)) < TOL["fit"]
    assert info["rank"] == sh.sh_count(order) and info["determined_order"] == order
    assert np.max(info["residual_rms"]) < TOL["fit"]

    rng = np.random.default_rng(9)
    noisy = values[:500] + rng.normal(scale=0.1, size=(500, 3))
    w = rng.uniform(0.5, 2.0, size=500)
    a = sh.sh_eval(dirs[:500], order) * np.sqrt(w)[:, None]
    ref = np.linalg.lstsq(a, noisy * np.sqrt(w)[:, None], rcond=None)[0]
    fitted, info = sh.sh_fit(dirs[:500], noisy, order, weights=w)
    assert np.max(np.abs(fitted - ref)) < TOL["fit"]
    s = np.linalg.svd(a, compute_uv=False)
    assert abs(info["cond"] / (s[0] / s[-1]) - 1) < TOL["fit"]
    assert (np.max(np.abs(info["covariance"] - np.linalg.inv(a.T @ a)))
            < TOL["fit"] * np.max(np.abs(np.linalg.inv(a.T @ a))))
    resid = np.sqrt(np.sum(w[:, None] * (sh.sh_eval(dirs[:500], order) @ ref - noisy) ** 2, axis=0) / w.sum())
    assert np.max(np.abs(info["residual_rms"] - resid)) < TOL["fit"]


def test_fit_ridge_matches_closed_form():
    order = 3
    dirs = random_dirs(60, 10)
    values = np.random.default_rng(11).normal(size=60)
    ridge = 0.7
    a = sh.sh_eval(dirs, order)
    ref = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ values)
    fitted, _ = sh.sh_fit(dirs, values, order, ridge=ridge)
    assert fitted.shape == (sh.sh_count(order),)
    assert np.max(np.abs(fitted - ref)) < TOL["fit"]


def test_fit_reports_undetermined_bands():
    # Directions on the equator: z = 0, so Y10 (= c z) vanishes: band 1 is not determined.
    phi = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    dirs = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    _, info = sh.sh_fit(dirs, np.cos(phi), 1)
    assert info["band_determined"] == [True, False]
    assert info["determined_order"] == 0
    assert info["rank"] == 3 and info["cond"] == float("inf")
    # At order 2, Y20 = c (3 z^2 - 1) is constant there too, so even band 0 is confounded.
    _, info = sh.sh_fit(dirs, np.cos(phi), 2)
    assert info["band_determined"] == [False, False, False]
    assert info["determined_order"] == -1


def rotation_matrix(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_rotation_against_rotated_function():
    order = 10
    coeffs = band_limited(order, 2, 12)
    r = rotation_matrix(13)
    m = sh.sh_rotation(r, order)
    # The rotated map g(w) = f(R^T w), sampled at pixel centres and projected exactly.
    dirs = latlong_directions(2 * order + 2, 4 * order + 4)
    rotated_map = sh.sh_evaluate(coeffs, dirs @ r)
    projected = sh.sh_project_latlong(rotated_map, order, rule="fejer")
    assert np.max(np.abs(m @ coeffs - projected)) < TOL["rotation"]
    # A rotation is orthogonal and composes: M(R1 R2) = M(R1) M(R2).
    assert np.max(np.abs(m @ m.T - np.eye(m.shape[0]))) < TOL["rotation"]
    r2 = rotation_matrix(14)
    assert np.max(np.abs(sh.sh_rotation(r @ r2, order) - m @ sh.sh_rotation(r2, order))) < TOL["rotation"]


def test_rotation_against_resampled_map():
    order = 6
    coeffs = band_limited(order, 1, 15)
    r = rotation_matrix(16)
    image = sh.sh_render_latlong(coeffs, 256, 512)
    dirs = latlong_directions(256, 512)
    resampled = latlong_lookup(image, dirs @ r)
    projected = sh.sh_project_latlong(resampled, order, rule="fejer")
    expected = sh.sh_rotation(r, order) @ coeffs
    assert np.max(np.abs(projected - expected)) < TOL["rotation_resampled"] * np.max(np.abs(coeffs))


def test_rotation_about_z_matches_rotate_latlong():
    order = 5
    coeffs = band_limited(order, 1, 17)
    image = sh.sh_render_latlong(coeffs, 32, 64)
    turned = rotate_latlong(image, 45.0)  # 8 whole columns: exact
    a = np.radians(45.0)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    expected = sh.sh_rotation(rz, order) @ coeffs
    assert np.max(np.abs(sh.sh_project_latlong(turned, order, rule="fejer") - expected)) < TOL["rotation"]


def test_rotation_rejects_non_rotations():
    with pytest.raises(ValueError, match="proper rotation"):
        sh.sh_rotation(np.diag([1.0, 1.0, -1.0]), 2)


def test_fit_with_fewer_samples_than_coefficients():
    dirs = random_dirs(5, 18)
    coeffs, info = sh.sh_fit(dirs, np.ones(5), 2)
    assert info["rank"] == 5 and info["cond"] == float("inf") and info["determined_order"] == -1
    # The minimum-norm solution still interpolates the samples.
    assert np.max(np.abs(sh.sh_evaluate(coeffs, dirs) - 1)) < TOL["fit"]
