"""Irradiance from SH lighting: A_l, E_lm = A_l L_lm, and the 9-term quadratic form.

References: scipy.integrate.quad of the clamped cosine against Legendre polynomials
(scipy.special.eval_legendre); a Gauss-Legendre x uniform-azimuth quadrature of the
hemisphere around each normal (exact for polynomial lighting); the rounded constants
printed in Ramamoorthi and Hanrahan (2001), eq. 12.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import eval_legendre

from core.reflect import irradiance as ir
from core.reflect import sh

TOL = {
    # scipy.integrate.quad of a polynomial of degree <= 41 on [0, 1]: near machine precision.
    "quad": 1e-10,
    # Closed-form algebra in double precision.
    "exact": 1e-12,
    # The paper prints c1..c5 to 6 digits; its c2 and c3 are 1 unit high in the last digit.
    "paper_constants": 2e-6,
    # Hemisphere quadrature exact for polynomials of the degree used (order 6 lighting + cosine).
    "hemisphere": 1e-11,
}


def test_clamped_cosine_matches_quadrature():
    lmax = 40
    a = ir.clamped_cosine_coeffs(lmax)
    for l in range(lmax + 1):
        # A_l = 2 pi int_0^1 x P_l(x) dx (Funk-Hecke for max(cos, 0)).
        ref = 2 * math.pi * quad(lambda x: x * eval_legendre(l, x), 0, 1, epsabs=1e-14, epsrel=1e-13, limit=200)[0]
        assert abs(a[l] - ref) < TOL["quad"], (l, a[l], ref)
    assert abs(a[0] - math.pi) < TOL["exact"] and abs(a[1] - 2 * math.pi / 3) < TOL["exact"]
    assert abs(a[2] - math.pi / 4) < TOL["exact"]
    assert np.all(a[3::2] == 0)


def test_clamped_cosine_is_finite_at_high_order():
    a = ir.clamped_cosine_coeffs(400)
    assert np.all(np.isfinite(a))
    # The even coefficients decay as l^(-5/2) (RH2001 eq. 10): |A_l| l^2.5 tends to a constant.
    ratio = abs(a[400]) * 400 ** 2.5 / (abs(a[200]) * 200 ** 2.5)
    assert abs(ratio - 1) < 0.01


def hemisphere_irradiance(coeffs, normal, nodes=40):
    """E(n) = int L(w) max(n.w, 0) dw by Gauss-Legendre in cos(theta') about n x uniform phi'."""
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    t = np.cross(normal, helper)
    t /= np.linalg.norm(t)
    b = np.cross(normal, t)
    x, wx = np.polynomial.legendre.leggauss(nodes)
    c = 0.5 * (x + 1)  # cos(theta') in [0, 1]
    phi = 2 * math.pi * np.arange(2 * nodes) / (2 * nodes)
    s = np.sqrt(1 - c * c)
    dirs = (c[:, None, None] * normal + (s[:, None] * np.cos(phi))[..., None] * t
            + (s[:, None] * np.sin(phi))[..., None] * b)
    weights = (0.5 * wx * c)[:, None] * (2 * math.pi / (2 * nodes))
    return np.einsum("ij,ijc->c", weights, sh.sh_evaluate(coeffs, dirs))


def test_irradiance_equals_direct_hemisphere_integral():
    rng = np.random.default_rng(0)
    coeffs = rng.normal(size=(sh.sh_count(6), 3))
    normals = rng.normal(size=(8, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    fast = ir.irradiance(coeffs, normals)
    for n, e in zip(normals, fast):
        # Odd bands above 1 contribute nothing; the quadrature, being exact, agrees.
        assert np.max(np.abs(e - hemisphere_irradiance(coeffs, n))) < TOL["hemisphere"]


def test_irradiance_sh_scales_each_band():
    coeffs = np.arange(1.0, 17.0)
    e = ir.irradiance_sh(coeffs)
    a = ir.clamped_cosine_coeffs(3)
    assert np.allclose(e, coeffs * np.repeat(a, [1, 3, 5, 7]), rtol=0, atol=TOL["exact"])


def test_quadratic_form_equals_general_path():
    rng = np.random.default_rng(1)
    coeffs = rng.normal(size=(9, 3))
    normals = rng.normal(size=(100, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert np.max(np.abs(ir.irradiance_quadratic(coeffs, normals) - ir.irradiance(coeffs, normals))) < TOL["exact"]
    assert ir.irradiance_quadratic(coeffs[:, 0], normals).shape == (100,)


def test_quadratic_constants_are_the_papers():
    ours = np.array([ir.C1, ir.C2, ir.C3, ir.C4, ir.C5])
    paper = np.array([0.429043, 0.511664, 0.743125, 0.886227, 0.247708])
    assert np.max(np.abs(ours - paper)) < TOL["paper_constants"]


def test_quadratic_form_needs_nine_coefficients():
    with pytest.raises(ValueError, match="9 coefficients"):
        ir.irradiance_quadratic(np.zeros((16, 3)), np.array([0, 0, 1.0]))
