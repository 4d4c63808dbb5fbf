"""Lighting from known BRDF (core.inverse.lighting_fit) and the factorization
(core.inverse.factorize), on brute-force samples (core.reflect.brute) under a
real map; SH truth from core.reflect.sh.sh_project_latlong of the same map."""

import math

import numpy as np
import pytest

from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfFitConf
from core.inverse.factorize import FactorizeConf, _gcv_ridge, pole_merge, profile_factorize, tikhonov_ratio
from core.inverse.forward import ForwardConf
from core.inverse.lighting_fit import LightingFitConf, fit_lighting
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.reflect.latlong import latlong_solid_angles, load_envmap
from core.reflect.microfacet import Material
from core.reflect.sh import sh_project_latlong
from fixtures import LIGHTING

TOL = {
    "gcv": 1e-8,             # eigen-space GCV vs explicit ridge solves (round-off)
    "sh2_known_brdf": 0.05,  # order <= 2 lighting, known BRDF, 1 % noise (issue 7: 5 %)
    "kd_unknown": 0.02,      # factorization, after the best per-channel scale (issue 7)
    "sh2_unknown": 0.05,
    # The fast factorization (forest, 16-row map, 8-row lighting basis of 22.5 deg pixels,
    # 1200 samples, lobe 4x6): the basis is as coarse as a roughness-0.3 lobe, which moves
    # the profile's minimum (measured +30 %, -19 % before the prefiltered lookups: the bias
    # depends on how the blocky basis is integrated; the stage's roughness SE, the profile's
    # jackknife over photo groups, carries such a trade); kd and order <= 2 lighting are
    # unaffected (measured 0.3 % and 1 %).
    "roughness_coarse_basis": 0.35,
    # The joint near-field scale against 1 / c (the gauge's), per channel: the 16-row basis's
    # pixels straddle the floor's edge, where the distant lighting and the floor trade; the
    # data are noise-free, so this is the basis's share alone.
    "near_joint": 0.03,
}
MAP_H = 16


@pytest.fixture(scope="module")
def sunset():
    return downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), MAP_H, 2 * MAP_H)


def test_gcv_matches_explicit_ridge():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(60, 8)) @ np.diag(np.logspace(0, -4, 8))
    b = a @ rng.normal(size=8) + rng.normal(0, 0.01, 60)
    g, r, btb = a.T @ a, a.T @ b, float(b @ b)
    score, lam = _gcv_ridge(g, r, btb, 60, 40)
    x = np.linalg.solve(g + lam * np.eye(8), r)
    hat = a @ np.linalg.solve(g + lam * np.eye(8), a.T)
    explicit = np.sum((b - a @ x) ** 2) / (60 - np.trace(hat)) ** 2
    assert abs(score - explicit) <= TOL["gcv"] * explicit


def test_lighting_from_known_brdf(sunset):
    true_sh = sh_project_latlong(sunset, 8)
    # Diffuse object: order 2 determined, not beyond.
    mat_d = Material(kd=(0.6, 0.5, 0.4), ks=(0.0, 0.0, 0.0), model="lambert")
    s, _ = synthetic_samples(sunset, mat_d, SyntheticScene(n_samples=1500, map_height=MAP_H, noise=0.01, seed=1))
    kd = np.broadcast_to(np.array(mat_d.kd), (len(s), 3))
    fit_d = fit_lighting(s, kd, np.zeros(3), None, None, np.ones(len(s)))
    rel = np.linalg.norm(fit_d.sh[:9] - true_sh[:9], axis=0) / np.linalg.norm(true_sh[:9], axis=0)
    assert np.all(rel < TOL["sh2_known_brdf"]), rel
    assert fit_d.identifiable_order <= 2
    # Glossy object: the highlights determine higher orders.
    mat_s = Material(kd=(0.3, 0.25, 0.2), ks=(0.3, 0.3, 0.3), roughness=0.1, ior=1.5)
    s2, _ = synthetic_samples(sunset, mat_s, SyntheticScene(n_samples=1500, map_height=MAP_H, noise=0.01, seed=2))
    kd2 = np.broadcast_to(np.array(mat_s.kd), (len(s2), 3))
    fit_s = fit_lighting(s2, kd2, np.array(mat_s.ks), 0.1, 1.5, np.ones(len(s2)))
    rel2 = np.linalg.norm(fit_s.sh[:9] - true_sh[:9], axis=0) / np.linalg.norm(true_sh[:9], axis=0)
    assert np.all(rel2 < TOL["sh2_known_brdf"]), rel2
    assert fit_s.identifiable_order > 2
    assert np.all(fit_s.radiance >= 0)


def test_factorization_fast_coarse_basis():
    """The factorization on a small problem (about 15 s): kd and order <= 2 lighting after
    the best per-channel scale, and an interior roughness minimum."""
    forest = downsample_latlong(load_envmap(str(LIGHTING / "forest.exr")), 16, 32)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.15, 0.15, 0.15), roughness=0.3, ior=1.6)
    s, _ = synthetic_samples(forest, mat, SyntheticScene(n_samples=1200, map_height=16, noise=0.01, seed=2))
    fac, profile = profile_factorize(s, ForwardConf(lobe_radial=4, lobe_azimuth=6),
                                     BrdfFitConf(roughness_grid=5, irls_iterations=1),
                                     FactorizeConf(env_height=16, lighting=LightingFitConf(height=8)))
    true_sh = sh_project_latlong(forest, 8)
    scale = true_sh[0] / fac.lighting.sh[0]
    np.testing.assert_allclose(fac.brdf.kd[0] / scale, mat.kd, rtol=TOL["kd_unknown"])
    assert abs(fac.brdf.roughness / mat.roughness - 1) < TOL["roughness_coarse_basis"]
    rel = np.linalg.norm(fac.lighting.sh[:9] * scale - true_sh[:9], axis=0) / np.linalg.norm(true_sh[:9], axis=0)
    assert np.all(rel < TOL["sh2_unknown"]), rel
    best = min(profile, key=lambda p: p["gcv"])
    assert min(p["roughness"] for p in profile) < best["roughness"] < max(p["roughness"] for p in profile)


@pytest.fixture(scope="module")
def sunset_factorization():
    # A 32-row map, the default 16-row lighting basis (0.196 rad pixels) and roughness 0.3,
    # 1.5 basis pixels. About 10 s (once 4 minutes, before the profile's faster Gram blocks).
    sunset32 = downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), 32, 64)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.3, ior=1.6)
    s, _ = synthetic_samples(sunset32, mat, SyntheticScene(n_samples=3000, map_height=32, noise=0.01, seed=2))
    fac, profile = profile_factorize(s)
    true_sh = sh_project_latlong(sunset32, 8)
    scale = true_sh[0] / fac.lighting.sh[0]  # best per-channel scale via the lighting's DC
    return mat, fac, profile, true_sh, scale


def test_factorization_recovers_up_to_channel_scale(sunset_factorization):
    mat, fac, profile, true_sh, scale = sunset_factorization
    np.testing.assert_allclose(fac.brdf.kd[0] / scale, mat.kd, rtol=TOL["kd_unknown"])
    rel = np.linalg.norm(fac.lighting.sh[:9] * scale - true_sh[:9], axis=0) / np.linalg.norm(true_sh[:9], axis=0)
    assert np.all(rel < TOL["sh2_unknown"]), rel
    # The profile has an interior minimum (the roughness is determined, not at a bound).
    best = min(profile, key=lambda p: p["gcv"])
    assert min(p["roughness"] for p in profile) < best["roughness"] < max(p["roughness"] for p in profile)


def test_factorization_roughness_within_target():
    """The profile's roughness on the sunset scene of `sunset_factorization` over seeds 2-9
    (each seed its own views and noise): no bias (the mean error within 2.5 of its standard
    errors of 0) and an RMS error under 8 %. One seed cannot test the issue-7 target of 5 %:
    the noise of 3000 samples at 1 % alone moves the roughness by about 5 % (SD) here, so the
    RMS bound is the spread's, with a margin for the 8 seeds' sampling of it. Under studio,
    whose area lights the 16-row basis cannot hold (reduced chi^2 over 2), the errors are
    -28 to -8 % (bench/README.md "unknown_lobe"): there the stage reports roughness as not
    determined."""
    from core.inverse.factorize import roughness_profile

    sunset32 = downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), 32, 64)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.3, ior=1.6)
    errors = []
    for seed in range(2, 10):
        s, _ = synthetic_samples(sunset32, mat, SyntheticScene(n_samples=3000, map_height=32, noise=0.01, seed=seed))
        best = roughness_profile(s, ForwardConf(), BrdfFitConf(), FactorizeConf(), 1.5, curvature=False)[0]
        errors.append(math.log(best.roughness / mat.roughness))
    errors = np.array(errors)
    assert abs(errors.mean()) < 2.5 * errors.std(ddof=1) / math.sqrt(len(errors)), errors
    assert math.sqrt(np.mean(errors ** 2)) < 0.08, errors


def test_tikhonov_ratio_finds_the_scanned_minimum():
    # Newton in log rho from a coarse grid, and from a far start, against a dense scan of
    # the ridge objective with explicit solves.
    rng = np.random.default_rng(3)
    d = rng.normal(size=(300, 20))
    sp = rng.normal(size=(300, 20)) * 0.5 + 0.3 * d
    b = d @ rng.random(20) + 0.6 * (sp @ rng.random(20)) + rng.normal(0, 0.05, 300)
    a, s, c = d.T @ d, d.T @ sp + sp.T @ d, sp.T @ sp
    r_a, r_c, btb, lam = d.T @ b, sp.T @ b, float(b @ b), 1e-2

    def f(u):
        rho = np.exp(u)
        r = r_a + rho * r_c
        return btb - r @ np.linalg.solve(a + rho * s + rho * rho * c + lam * np.eye(20), r)

    scan = np.linspace(-6.0, 1.0, 1401)
    best = scan[np.argmin([f(u) for u in scan])]
    for start in (None, -5.5, 0.9):
        u = tikhonov_ratio(a, s, c, r_a, r_c, btb, lam, start)
        assert abs(u - best) <= 0.005 and f(u) <= f(best) + 1e-9 * btb, (start, u, best)


def test_profile_is_smooth_in_roughness():
    """The profile's GCV must be a smooth function of roughness: its ratios ks/kd are
    solved to 1e-6 (GCV moves to first order in their error) at a ridge that does not
    depend on the order of evaluation, and its ridge is located continuously. With the
    ratios to 10 % at the previous roughness's ridge, and the ridge on a 2.4x grid, its
    second differences on this grid reached 2.7e-3 of the score (measured), which over
    these +-7 % of roughness is as much as the profile rises (the minimum jittered by
    several per cent); now up to 5e-4 (measured; what is left is the lobe's bilinear lookups)."""
    m = downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), 32, 64)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.3, ior=1.6)
    s, _ = synthetic_samples(m, mat, SyntheticScene(n_samples=1500, map_height=32, noise=0.01, seed=5))
    _, profile = profile_factorize(s, bconf=BrdfFitConf(roughness_min=0.28, roughness_max=0.32, roughness_grid=9))
    gcv = np.array([p["gcv"] for p in profile[:9]])
    assert np.max(np.abs(np.diff(gcv, 2))) < 1e-3 * gcv.mean(), np.diff(gcv, 2) / gcv.mean()


def test_diffuse_fit_with_higher_even_orders_is_unbiased_under_a_sun():
    """A Lambertian object seen over one hemisphere of normals (an object on a table)
    under the sunset map, whose sun puts several per cent of the irradiance in orders
    4-8. On a half sphere those orders are not orthogonal to orders <= 2, so truncating
    the fit at order 2 biases kd x L00 (measured 4.9 %); fitting the even orders up to 8
    does not (measured 0.38 %, the remainder is orders > 8). Reference: brute-force
    irradiance over the map, independent of the SH code."""
    from core.inverse.brdf_fit import BrdfFitConf
    from core.inverse.lighting_fit import fit_diffuse_lighting
    from core.inverse.samples import SampleSet
    from core.reflect.brute import irradiance_brute

    light = downsample_latlong(load_envmap(LIGHTING / "sunset.exr"), 32, 64)
    rng = np.random.default_rng(3)
    n = rng.normal(size=(8000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] > 0][:4000]
    m = len(n)
    kd = np.array([0.6, 0.5, 0.4])
    radiance = kd / np.pi * irradiance_brute(light, n)
    samples = SampleSet(n, n, radiance, np.full_like(radiance, 1e-6), np.ones(m), np.zeros(m, int),
                        np.full((m, 2), np.nan))
    # kd in the gauge: kd_true x (the map's mean radiance), the per-channel scale.
    mean = (light * latlong_solid_angles(*light.shape[:2])[..., None]).sum((0, 1)) / (4 * np.pi)
    err2 = np.abs(fit_diffuse_lighting(samples, BrdfFitConf(), order=2).kd / (kd * mean) - 1).max()
    err8 = np.abs(fit_diffuse_lighting(samples, BrdfFitConf(), order=8).kd / (kd * mean) - 1).max()
    assert err8 < 0.01 and err2 > 3 * err8, (err2, err8)


def test_gauge_standard_errors_match_monte_carlo():
    # Coefficients drawn from their covariance, then put in the gauge L00 = GAUGE_L00: the
    # delta-method SEs must match the spread (20000 draws: the sample std is within ~1 % of
    # the true one; the delta method's own error at these 2-5 % relative SEs is ~0.1 %); L00's is 0.
    from core.inverse.lighting_fit import GAUGE_L00, gauge_sh_se

    rng = np.random.default_rng(4)
    k = 4
    sh = np.array([[3.0, 2.5, 4.0], [0.8, -0.5, 1.2], [-0.3, 0.4, 0.1], [0.5, 0.2, -0.6]])
    cov = np.zeros((3, k, k))
    for c in range(3):
        a = rng.normal(size=(k, k)) * 0.05
        cov[c] = a @ a.T + np.eye(k) * 0.002
    se = np.sqrt(np.stack([np.diag(cov[c]) for c in range(3)], 1))
    got = gauge_sh_se(sh, cov, se)
    draws = np.stack([rng.multivariate_normal(sh[:, c], cov[c], 20000) for c in range(3)], 2)  # (D, K, 3)
    gauged = GAUGE_L00 * draws / draws[:, :1, :]
    np.testing.assert_allclose(got[1:], gauged.std(0)[1:], rtol=0.03)
    assert np.all(got[0] == 0.0)
    # Dividing by the level alone, as before, misses L00's share.
    assert np.any(np.abs(se[1:] * GAUGE_L00 / sh[0] - gauged.std(0)[1:]) > 0.1 * gauged.std(0)[1:])
    se_inf = se.copy()
    se_inf[3, 1] = np.inf
    assert np.isinf(gauge_sh_se(sh, cov, se_inf)[3, 1])


@pytest.mark.parametrize("height", [8, 16, 32])
def test_pole_merge_keeps_pixels_about_square(height):
    # Every lat-long pixel goes to exactly one merged pixel, whole rows stay whole, and a
    # merged pixel spans about as many radians east-west as its row does north-south
    # (between half and twice: merging doubles the width in steps).
    M = pole_merge(height).toarray()
    width = 2 * height
    assert M.shape[0] == height * width
    np.testing.assert_array_equal(M.sum(axis=1), 1.0)
    for r in range(height):
        block = M[r * width:(r + 1) * width]
        used = np.flatnonzero(block.sum(axis=0))
        assert np.all(M[:, used].sum(axis=0) == block[:, used].sum(axis=0))  # no pixel of another row
        k = width // len(used)
        east_west = k * (2 * np.pi / width) * np.sin(np.pi * (r + 0.5) / height)
        north_south = np.pi / height
        assert 0.5 <= east_west / north_south <= 2.0, (r, k)
    assert pole_merge(16).shape[1] == 392


def test_roughness_jackknife_covers_what_the_floor_misses():
    """The lighting-marginalized roughness SE (profile_factorize's profile_se) on the tune case
    of bench/unknown_lobe.py whose profile is furthest off (sunset, roughness 0.6, seed 3: the
    lobe width traded against the 16-row basis), beyond the 2-SE interval of the stage's 8.5 %
    floor (estimate.unknown_roughness_rel_se) alone and 5 x the profile's curvature SE off: the
    jackknife over photo groups, each profile run again with the lighting re-solved, sees the
    views move the minimum and covers the error within 2 of its SEs (bench/README.md
    "unknown_lobe"). The floor's bound is 1.8 of its SEs, not 2, so that the profile's
    tolerance (0.5 % in log roughness) cannot decide the test."""
    from bench.unknown_lobe import one_case

    case = one_case("sunset", 0.6, 3)
    assert abs(case["log_error"]) > 1.8 * 0.085 and abs(case["log_error"]) > 5 * case["curvature_se"]
    assert case["jackknife_se"] > 0.085 and abs(case["z"]) < 2, case


def test_joint_near_scale_finds_what_the_distant_lighting_would_take():
    """Unknown lighting with a measured near field: a matte object over a floor that hides
    every direction more than 12 deg below the horizon, the floor's radiance measured (in
    photo units) as the near field. The material is known only in the lighting's gauge (kd
    times the map's mean radiance c), so the near field enters times 1 / c. The photos are the
    brute-force sum over a 32-row map (each pixel's visibility) plus the near field over the
    hidden pixels, independent of the fit's 16-row basis. Tolerances: NEAR_JOINT for the joint
    scale (TOL); the fit to a distant-only fit's residual misses more than a quarter of it,
    the failure it replaces (the distant map takes the floor's light first: about half here,
    since the diffuse design integrates each pixel's visibility over its sub-pixels; most of
    it when the design took each pixel's centre alone)."""
    from core.inverse.forward import Environment, NearField, Visibility, render
    from core.inverse.lighting_fit import joint_near_scale, near_share
    from core.inverse.samples import SampleSet
    from core.reflect.brute import radiance_brute
    from core.reflect.latlong import latlong_directions
    from core.reflect.sh import fibonacci_sphere

    light = downsample_latlong(load_envmap(LIGHTING / "forest.exr"), 32, 64)
    rng = np.random.default_rng(11)
    normal = rng.normal(size=(2000, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    dirs = fibonacci_sphere(128)
    below = normal @ dirs.T <= 0  # gather's rule: under the surface's own plane counts as open
    open_ = (dirs[:, 2] > -0.2)[None] | below
    occluded = ~open_
    rows, cols = np.nonzero(occluded)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(normal)))])
    floor = np.array([0.9, 0.7, 0.5]) * float(light.mean())  # the floor's radiance, photo units
    near = NearField.build(ptr, cols, np.tile(floor, (len(rows), 1)), np.zeros(len(rows), bool),
                           np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 16), np.uint8))
    vis = Visibility.build(dirs, np.packbits(open_.astype(np.uint8), axis=1), near=near)
    nearest = vis.nearest(latlong_directions(32, 64).reshape(-1, 3))
    mat = Material(kd=(0.6, 0.5, 0.4), ks=(0.0, 0.0, 0.0), model="lambert")
    pix_open = open_[:, nearest].reshape(len(normal), 32, 64).astype(float)
    photos = (radiance_brute(light, mat, normal, normal, visibility=pix_open)
              + radiance_brute(np.broadcast_to(floor, (32, 64, 3)).copy(), mat, normal, normal,
                               visibility=1.0 - pix_open))
    n = len(normal)
    samples = SampleSet(normal, normal, photos, np.full_like(photos, 1e-8), np.ones(n), np.zeros(n, int),
                        np.full((n, 2), np.nan), vis)
    c = (light * latlong_solid_angles(32, 64)[..., None]).sum((0, 1)) / (4 * np.pi)
    kd_gauge = np.broadcast_to(np.asarray(mat.kd) * c, (n, 3))
    unit = near_share(samples, kd_gauge, np.zeros(3), None, None, ForwardConf())
    joint = joint_near_scale(samples, kd_gauge, np.zeros(3), None, None, unit)
    assert np.all(np.abs(joint * c - 1) < TOL["near_joint"]), joint * c
    # What the distant-only fit leaves over (its lighting free below the floor's edge).
    distant = SampleSet(normal, normal, photos, samples.variance, samples.weight, samples.photo, samples.uv,
                        vis.without_near())
    fit = fit_lighting(distant, kd_gauge, np.zeros(3), None, None, np.ones(n))
    dark = distant.vis
    env = Environment.from_latlong(fit.radiance).with_visibility(dark)
    resid = photos - render(env, normal, normal, kd_gauge, np.zeros(3), 0.5, 1.5, ForwardConf(), dark)
    leftover = np.sum(resid * unit, axis=0) / np.sum(unit * unit, axis=0)
    assert np.all(leftover * c < 0.75), leftover * c
