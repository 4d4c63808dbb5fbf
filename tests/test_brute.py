"""The brute-force reference integrator against closed forms and a slow loop.

References: E = pi L under constant radiance; E = A_l Y_lm(n) under a single SH
band (Funk-Hecke, Ramamoorthi and Hanrahan 2001); E = pi L sin^2(delta) cos(theta)
under a uniform disc of angular radius delta fully above the horizon (the classic
spherical-cap result) and its point-light limit; a per-pixel Python loop.
"""

import math

import numpy as np
import pytest

from core.reflect import brute, sh
from core.reflect.irradiance import clamped_cosine_coeffs, irradiance
from core.reflect.latlong import latlong_directions, latlong_solid_angles
from core.reflect.microfacet import Material, brdf_eval

TOL = {
    # Pixel-centre sampling of the clamped cosine at a 64 x 128 map: measured 1.8e-4
    # (constant) and 2.1e-4 (single bands); it falls as pixel^2 (x4 per halving).
    "map64": 3e-4,
    # A 5-degree disc rasterized on a 256 x 512 map (0.7-degree pixels): the raster's
    # flux differs from the cap's by 0.6% and its centroid by ~0.2% (measured 0.79%
    # against the cap formula, 0.22% after normalizing by the raster's own flux).
    "disc_cap": 1.5e-2,
    "disc_cap_raster_flux": 5e-3,
    # Point-light limit: the finite disc changes the mean cosine by (1 - cos delta) / 2
    # = 0.19% at 5 degrees; plus the raster centroid error above.
    "disc_point": 2e-3 + 5e-3,
    # Specular lobe (roughness 0.3) across a 5-degree disc: measured 0.39%.
    "disc_specular": 1e-2,
    # Same sums, different order of float64 additions.
    "exact": 1e-12,
}


def test_constant_map_gives_pi_l():
    normals = sh.fibonacci_sphere(200)
    errors = {}
    for h in (32, 64):
        e = brute.irradiance_brute(np.full((h, 2 * h, 3), 2.0), normals)
        errors[h] = np.max(np.abs(e / (2.0 * math.pi) - 1))
    assert errors[64] < TOL["map64"], errors
    assert errors[32] / errors[64] > 3.5, errors  # second-order convergence


@pytest.mark.parametrize("l, m", [(0, 0), (1, -1), (2, 1), (3, 2), (4, -3), (6, 2)])
def test_single_band_map_gives_a_l_times_band(l, m):
    h = 64
    band = sh.sh_eval(latlong_directions(h, 2 * h), l)[..., sh.sh_index(l, m), None]
    normals = sh.fibonacci_sphere(200)
    e = brute.irradiance_brute(band, normals)[:, 0]
    expected = clamped_cosine_coeffs(l)[l] * sh.sh_eval(normals, l)[:, sh.sh_index(l, m)]
    assert np.max(np.abs(e - expected)) < TOL["map64"]


def test_sh_irradiance_agrees_with_brute_force_on_band_limited_light():
    h = 64
    coeffs = np.random.default_rng(0).normal(size=(sh.sh_count(4), 3))
    image = sh.sh_render_latlong(coeffs, h, 2 * h)
    normals = sh.fibonacci_sphere(100)
    scale = np.sum(np.abs(coeffs))
    assert np.max(np.abs(brute.irradiance_brute(image, normals) - irradiance(coeffs, normals))) < TOL["map64"] * scale


def disc_map(height, center, delta, radiance=1.0):
    inside = latlong_directions(height, 2 * height) @ center > math.cos(delta)
    return np.where(inside, radiance, 0.0)[..., None] * np.ones(3)


@pytest.fixture(scope="module")
def disc_scene():
    center = np.array([0.3, -0.2, 0.9])
    center /= np.linalg.norm(center)
    delta = math.radians(5.0)
    image = disc_map(256, center, delta, radiance=3.0)
    normals = sh.fibonacci_sphere(300)
    normals = normals[normals @ center > math.cos(math.radians(75.0))]  # disc fully above the horizon
    flux = np.sum(image[..., 0] * latlong_solid_angles(256, 512))
    return center, delta, image, normals, flux


def test_disc_light_matches_cap_and_point_light_formulas(disc_scene):
    center, delta, image, normals, flux = disc_scene
    e = brute.irradiance_brute(image, normals)[:, 0]
    cos = normals @ center
    cap = 3.0 * math.pi * math.sin(delta) ** 2 * cos
    assert np.max(np.abs(e / cap - 1)) < TOL["disc_cap"]
    assert np.max(np.abs(e / (flux * cos * (1 + math.cos(delta)) / 2) - 1)) < TOL["disc_cap_raster_flux"]
    assert np.max(np.abs(e / (flux * cos) - 1)) < TOL["disc_point"]


def test_specular_radiance_under_disc_matches_point_light(disc_scene):
    center, _, image, normals, flux = disc_scene
    material = Material(kd=(0.2, 0.3, 0.1), ks=(0.8, 0.6, 0.4), roughness=0.3, ior=1.5)
    wo = np.broadcast_to(np.array([0.0, 0.0, 1.0]), normals.shape)
    keep = normals[:, 2] > 0.05
    lo = brute.radiance_brute(image, material, normals[keep], wo[keep])
    point = brdf_eval(material, normals[keep], center, wo[keep]) * ((normals[keep] @ center) * flux)[:, None]
    assert np.max(np.abs(lo / point - 1)) < TOL["disc_specular"]


def test_lambertian_radiance_is_albedo_over_pi_times_irradiance():
    h = 16
    image = np.random.default_rng(1).uniform(size=(h, 2 * h, 3))
    normals = sh.fibonacci_sphere(40)
    material = Material(kd=(0.2, 0.5, 0.8), model="lambert")
    lo = brute.radiance_brute(image, material, normals, normals)  # viewed along the normal
    expected = np.array(material.kd) / math.pi * brute.irradiance_brute(image, normals)
    assert np.max(np.abs(lo - expected)) < TOL["exact"]


def slow_radiance(image, material, normals, wo, vis):
    """Per-pixel, per-point Python loop: sum L f cos V Omega."""
    h, w, _ = image.shape
    dirs, omega = latlong_directions(h, w), latlong_solid_angles(h, w)
    out = np.zeros((len(normals), 3))
    for k, (n, v) in enumerate(zip(normals, wo)):
        for i in range(h):
            for j in range(w):
                cos = float(n @ dirs[i, j])
                if cos > 0:
                    out[k] += image[i, j] * brdf_eval(material, n, dirs[i, j], v) * cos * vis[k, i, j] * omega[i, j]
    return out


def test_radiance_matches_slow_loop_with_visibility(monkeypatch):
    rng = np.random.default_rng(2)
    h = 6
    image = rng.uniform(size=(h, 2 * h, 3))
    image[0, :3] = 0.0  # black pixels are skipped; the result must not change
    normals = sh.fibonacci_sphere(5)
    wo = normals + 0.3 * rng.normal(size=(5, 3))
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    material = Material(kd=(0.3, 0.2, 0.1), ks=(0.5, 0.6, 0.7), roughness=0.25, ior=1.6)
    per_point = (rng.uniform(size=(5, h, 2 * h)) > 0.3).astype(float)
    ref = slow_radiance(image, material, normals, wo, per_point)
    assert np.max(np.abs(brute.radiance_brute(image, material, normals, wo, per_point) - ref)) < TOL["exact"]
    flat = per_point.reshape(5, -1)
    by_callable = brute.radiance_brute(image, material, normals, wo, lambda index, _d: flat[index])
    assert np.max(np.abs(by_callable - ref)) < TOL["exact"]
    shared = per_point[0]
    ref_shared = slow_radiance(image, material, normals, wo, np.broadcast_to(shared, per_point.shape))
    # One point per chunk exercises the chunking.
    monkeypatch.setattr(brute, "_CHUNK_BYTES", 1)
    assert np.max(np.abs(brute.radiance_brute(image, material, normals, wo, shared) - ref_shared)) < TOL["exact"]
    dense = np.maximum(normals @ latlong_directions(h, 2 * h).reshape(-1, 3).T, 0) @ (
        image * latlong_solid_angles(h, 2 * h)[..., None]
    ).reshape(-1, 3)
    assert np.max(np.abs(brute.irradiance_brute(image, normals) - dense)) < TOL["exact"]


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="visibility"):
        brute.radiance_brute(np.ones((4, 8, 3)), Material(), sh.fibonacci_sphere(3), sh.fibonacci_sphere(3),
                             np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"\(H, W, C\)"):
        brute.irradiance_brute(np.ones((4, 8)), sh.fibonacci_sphere(3))
