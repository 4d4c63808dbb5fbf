"""BRDF models: identities of lambert and lambert+beckmann.

References: scipy.integrate.quad (D normalization, Smith's masking identity);
Gauss-Legendre x uniform-azimuth quadrature of the hemisphere (directional albedo);
the Cook-Torrance form of the dielectric Fresnel equation (Walter et al. 2007,
eq. 22), an algebraically different expression of the same reflectance; Walter's
rational approximation of Beckmann's G1 (eq. 27), as Mitsuba 3 uses it.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from core.errors import CaptureError
from core.reflect import microfacet as mf

TOL = {
    # Symmetric expressions evaluated in double precision.
    "reciprocity": 1e-12,
    # Two closed forms of the same Fresnel reflectance.
    "fresnel": 1e-12,
    # scipy.integrate.quad of smooth 1-D integrands.
    "quad": 1e-8,
    # Half-vector quadrature, 250 x 400 nodes: halving the nodes changes the albedo by
    # < 1e-4 (measured); the Lambertian part is exact.
    "albedo_quadrature": 1e-3,
    # The docstring's claim about Mitsuba's rational approximation.
    "walter_g1": 5e-3,
}


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def upper_dirs(count, seed):
    d = unit(np.random.default_rng(seed).normal(size=(count, 3)))
    d[:, 2] = np.abs(d[:, 2])
    return d


def test_reciprocity():
    n = np.array([0, 0, 1.0])
    wi, wo = upper_dirs(500, 0), upper_dirs(500, 1)
    m = mf.Material(kd=(0.2, 0.3, 0.4), ks=(0.5, 0.4, 0.3), roughness=0.15, ior=1.7)
    forward, backward = mf.brdf_eval(m, n, wi, wo), mf.brdf_eval(m, n, wo, wi)
    assert forward.shape == (500, 3)
    assert np.max(np.abs(forward - backward) / forward) < TOL["reciprocity"]


def test_zero_below_horizon():
    m = mf.Material(kd=(0.5, 0.5, 0.5), ks=(0.5, 0.5, 0.5))
    n = np.array([0, 0, 1.0])
    below, above = np.array([0.3, 0, -0.9]), unit([0.1, 0.2, 0.9])
    assert np.all(mf.brdf_eval(m, n, below, above) == 0) and np.all(mf.brdf_eval(m, n, above, below) == 0)


def test_lambert_is_albedo_over_pi():
    m = mf.Material(kd=(0.1, 0.5, 0.9), model="lambert", ks=(0.7, 0.7, 0.7))  # ks ignored by lambert
    f = mf.brdf_eval(m, np.array([0, 0, 1.0]), upper_dirs(10, 2), upper_dirs(10, 3))
    assert np.max(np.abs(f - np.array([0.1, 0.5, 0.9]) / math.pi)) < TOL["reciprocity"]


@pytest.mark.parametrize("alpha", [0.02, 0.1, 0.5, 1.0])
def test_beckmann_d_is_normalized(alpha):
    integrand = lambda t: float(mf.beckmann_d(math.cos(t), alpha)) * math.cos(t) * math.sin(t) * 2 * math.pi  # noqa: E731
    total = quad(integrand, 0, math.pi / 2, points=[min(alpha, 1.0)], limit=200, epsabs=1e-12)[0]
    assert abs(total - 1) < TOL["quad"]


@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.8])
@pytest.mark.parametrize("theta_o_deg", [0.0, 45.0, 80.0])
def test_smith_g1_satisfies_the_masking_identity(alpha, theta_o_deg):
    """int G1(o, h) <o.h>+ D(h) dw_h = cos theta_o (Heitz 2014, eq. 7): true only for the exact Lambda."""
    to = math.radians(theta_o_deg)
    g1 = float(mf.smith_g1(math.cos(to), None, alpha))

    def over_phi(th):
        # int_0^2pi max(a + b cos(phi), 0) dphi for h.o = a + b cos(phi), in closed form.
        a, b = math.cos(th) * math.cos(to), math.sin(th) * math.sin(to)
        if a >= b:
            ring = 2 * math.pi * a
        else:
            phi0 = math.acos(-a / b)
            ring = 2 * (a * phi0 + b * math.sin(phi0))
        return ring * float(mf.beckmann_d(math.cos(th), alpha)) * math.sin(th)

    total = quad(over_phi, 0, math.pi / 2, points=[alpha], limit=200, epsabs=1e-10)[0]
    assert abs(g1 * total - math.cos(to)) < TOL["quad"]


def test_smith_g1_close_to_walters_approximation():
    alpha = 0.3
    cos_v = np.cos(np.radians(np.linspace(1.0, 89.0, 89)))
    a = cos_v / (alpha * np.sqrt(1 - cos_v ** 2))
    walter = np.where(a < 1.6, (3.535 * a + 2.181 * a * a) / (1 + 2.276 * a + 2.577 * a * a), 1.0)
    exact = mf.smith_g1(cos_v, None, alpha)
    assert np.max(np.abs(exact - walter)) < TOL["walter_g1"]


@pytest.mark.parametrize("ior", [1.33, 1.5, 2.4])
def test_fresnel(ior):
    assert abs(float(mf.fresnel_dielectric(1.0, ior)) - ((ior - 1) / (ior + 1)) ** 2) < TOL["fresnel"]
    c = np.linspace(0.01, 1.0, 50)
    g = np.sqrt(ior * ior - 1 + c * c)
    cook_torrance = 0.5 * (g - c) ** 2 / (g + c) ** 2 * (1 + (c * (g + c) - 1) ** 2 / (c * (g - c) + 1) ** 2)
    assert np.max(np.abs(mf.fresnel_dielectric(c, ior) - cook_torrance)) < TOL["fresnel"]
    assert abs(float(mf.fresnel_dielectric(0.0, ior)) - 1) < TOL["fresnel"]


def test_fresnel_total_internal_reflection():
    # From inside glass (relative index 1/1.5) beyond the critical angle (41.8 deg) all light reflects.
    assert float(mf.fresnel_dielectric(math.cos(math.radians(60)), 1 / 1.5)) == 1.0


def _gauss(a, b, nodes):
    x, w = np.polynomial.legendre.leggauss(nodes)
    return 0.5 * (b - a) * (x + 1) + a, 0.5 * (b - a) * w


def _sphere_dirs(theta, phi):
    st = np.sin(theta)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(phi), st * np.sin(phi), np.cos(theta)[:, None]), axis=-1)


def directional_albedo(material, theta_o, nodes=200):
    """int f(wi, wo) cos(theta_i) dw_i over the hemisphere, per channel (3,).

    The Lambertian part by Gauss-Legendre in theta_i (exact); the specular part in
    half-vector space, dw_i = 4 (wo.h) dw_h, where the lobe sits at the normal for
    every view, with the theta_h nodes concentrated within 6 alpha of it.
    """
    n = np.array([0, 0, 1.0])
    wo = np.array([math.sin(theta_o), 0.0, math.cos(theta_o)])
    nphi = 2 * nodes
    phi = 2 * math.pi * (np.arange(nphi) + 0.5) / nphi
    dphi = 2 * math.pi / nphi

    theta, wt = _gauss(0.0, math.pi / 2, nodes)
    wi = _sphere_dirs(theta, phi)
    diffuse = mf.brdf_eval(mf.Material(kd=material.kd, model="lambert"), n, wi, wo)
    weight = (wt * np.cos(theta) * np.sin(theta))[:, None] * dphi
    total = np.einsum("ij,ijc->c", weight, diffuse)

    if material.model == "lambert+beckmann":
        split = min(6 * material.roughness, math.pi / 2)
        parts = [_gauss(0.0, split, nodes)] + ([_gauss(split, math.pi / 2, nodes // 4)] if split < math.pi / 2 else [])
        theta_h = np.concatenate([p[0] for p in parts])
        w_h = np.concatenate([p[1] for p in parts])
        h = _sphere_dirs(theta_h, phi)
        oh = h @ wo
        wi = 2 * oh[..., None] * h - wo
        spec = mf.brdf_eval(mf.Material(kd=(0, 0, 0), ks=material.ks, roughness=material.roughness, ior=material.ior),
                            n, wi, wo)
        weight = (w_h * np.sin(theta_h))[:, None] * dphi * 4 * np.maximum(oh, 0) * np.maximum(wi[..., 2], 0)
        total = total + np.einsum("ij,ijc->c", weight, spec)
    return total


def test_directional_albedo_quadrature_is_exact_for_lambert():
    m = mf.Material(kd=(0.8, 0.8, 0.8), model="lambert")
    assert np.max(np.abs(directional_albedo(m, 0.7) - 0.8)) < 1e-9


@pytest.mark.parametrize(
    "kd, ks, roughness, ior",
    [(0.0, 1.0, 0.05, 1.5), (0.0, 1.0, 0.5, 2.4), (0.5, 0.5, 0.2, 1.5), (0.9, 0.1, 1.0, 3.0)],
)
def test_directional_albedo_at_most_one(kd, ks, roughness, ior):
    m = mf.Material(kd=(kd,) * 3, ks=(ks,) * 3, roughness=roughness, ior=ior)
    for theta_o_deg in (0, 30, 60, 75, 85, 89):
        albedo = directional_albedo(m, math.radians(theta_o_deg))[0]
        assert albedo <= 1.0 + TOL["albedo_quadrature"], (theta_o_deg, albedo)
        assert albedo >= kd - TOL["albedo_quadrature"]


def test_unknown_model_lists_valid_names():
    with pytest.raises(CaptureError, match="lambert, lambert\\+beckmann"):
        mf.Material(model="phong")
    with pytest.raises(ValueError, match="roughness"):
        mf.Material(roughness=0.0)
    with pytest.raises(ValueError, match="kd"):
        mf.Material(kd=(0.5, 0.5))


def test_specular_lobe_conserves_energy_when_fresnel_is_one():
    # A near-perfect conductor-like mirror (F ~ 1) with a smooth Beckmann surface viewed
    # head-on loses almost nothing: the single-scattering albedo approaches 1 from below.
    # A wrong normalization (e.g. a missing 4 in the denominator) fails this both ways.
    m = mf.Material(kd=(0, 0, 0), ks=(1, 1, 1), roughness=0.05, ior=1e6)
    albedo = directional_albedo(m, 0.0)[0]
    assert 0.99 < albedo <= 1.0 + TOL["albedo_quadrature"], albedo
