"""The Gauss-Newton standard errors of the BRDF fit (core.inverse.uncertainty) against
the spread of the fit (core.inverse.brdf_fit) over many fresh-noise datasets of one
synthetic capture; and the fixture generator's fresh-noise seeds (Case.noise_seed).

The datasets' truth is the fit's own forward model at the true material, so the model is
exact and the spread is noise alone: what the covariance algebra (Schur complement of
the albedo block, reduced-chi^2 scaling, robust weights) must reproduce. The declared
noise variance is 4 x the noise actually drawn, so that the SEs are right only through
the reduced-chi^2 scaling (unscaled they would be 2 x too wide). The check against
Mitsuba renders, with the pipeline's floors and checks, is bench/calibration.py.
"""

import dataclasses

import numpy as np
import pytest

from fixtures import LIGHTING
from core.inverse import forward
from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfProblem, fit_brdf
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.inverse.uncertainty import brdf_uncertainty
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material

MAT = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
NAMES = ["kd_r", "kd_g", "kd_b", "ks_r", "ks_g", "ks_b", "roughness", "ior"]
REPEATS = 24
"""Fresh-noise datasets (~0.5 s per fit on the shared 2 cores)."""
NOISE = 0.01
"""Relative noise actually drawn per sample and channel."""
DECLARED = 2.0
"""Declared noise standard deviation / drawn: the reduced chi^2 must absorb it (~1/4)."""
TOL = {
    # Sample std of 24 draws over the true sigma: sqrt(chi^2_23 / 23) lies in [0.59, 1.47]
    # with probability 99.8 %; wider would let a 1.6x error pass, narrower fail on luck.
    "ratio": (0.55, 1.6),
    # Mean Mahalanobis distance^2 / 5 of the shared parameters (ks, roughness, ior) under
    # their covariance: chi^2_5 / 5 averaged over 24 repeats has sd sqrt(2 / 120) = 0.13;
    # 3 sd either side. Wrong correlations (the Schur complement) move it, not only the SEs.
    "mahalanobis": (0.6, 1.4),
    # Reduced chi^2 over its expectation (declared variance 4x the drawn one, robust weights,
    # see robust_chi2_of_gaussian_noise): sd sqrt(2 / dof) ~ 3 % per repeat, 0.6 % over 24.
    "reduced_chi2": 0.03,
}
MAP_H = 32


@pytest.fixture(scope="module")
def repeats():
    """(estimates (R, 8), Gauss-Newton SEs (R, 8), shared covariances (R, 5, 5), reduced chi^2 (R,))."""
    image = downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), MAP_H, 2 * MAP_H)
    # The geometry of synthetic_samples (its brute-force radiance, on an 8-row map, is not used).
    geometry, _ = synthetic_samples(image, MAT, SyntheticScene(n_samples=600, map_height=8, noise=0.0, seed=3))
    fconf = forward.ForwardConf(lobe_radial=4, lobe_azimuth=6)
    env = forward.Environment.from_latlong(image, fconf)
    truth = BrdfProblem(env, geometry, np.zeros(len(geometry), int), 1, fconf).predict(
        np.array([MAT.kd]), np.array(MAT.ks), MAT.roughness, MAT.ior)
    sd = NOISE * truth
    rng = np.random.default_rng(7)
    est, se, cov, red = [], [], [], []
    for _ in range(REPEATS):
        s = dataclasses.replace(geometry, radiance=truth + rng.normal(size=truth.shape) * sd,
                                variance=(DECLARED * sd) ** 2)
        problem = BrdfProblem(env, s, np.zeros(len(s), int), 1, fconf)
        fit = fit_brdf(problem, "lambert+beckmann", start=(MAT.roughness, MAT.ior))
        unc = brdf_uncertainty(problem, fit)
        est.append(np.r_[fit.kd[0], fit.ks, fit.roughness, fit.ior])
        se.append(np.r_[unc.kd_se[0], np.sqrt(np.diag(unc.shared_cov))])
        cov.append(unc.shared_cov)
        red.append(unc.reduced_chi2)
    return np.array(est), np.array(se), np.array(cov), np.array(red)


def true_values() -> np.ndarray:
    return np.r_[MAT.kd, MAT.ks, MAT.roughness, MAT.ior]


def test_gauss_newton_se_matches_fresh_noise_spread(repeats):
    est, se, _, _ = repeats
    ratio = np.std(est, axis=0, ddof=1) / np.mean(se, axis=0)
    lo, hi = TOL["ratio"]
    bad = {n: round(float(r), 3) for n, r in zip(NAMES, ratio) if not lo < r < hi}
    assert not bad, f"std over {REPEATS} fresh-noise fits / mean Gauss-Newton SE outside {TOL['ratio']}: {bad}"


def test_shared_covariance_has_the_right_correlations(repeats):
    est, _, cov, _ = repeats
    d = est[:, 3:] - true_values()[3:]
    m = np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, cov)]) / d.shape[1]
    lo, hi = TOL["mahalanobis"]
    assert lo < m < hi, f"mean Mahalanobis distance^2 / 5 = {m:.3f}"


def robust_chi2_of_gaussian_noise(k: float = 2.385, n: int = 200_000) -> float:
    """E[u z^2 per channel] for standard normal residuals in 3 channels under the fit's
    Cauchy weights u = 1 / (1 + (z / (k s))^2), z the sample's RMS over channels and s =
    1.4826 median(z) (brdf_fit.robust_weights' definition, re-implemented): the reduced
    chi^2 that honest noise gives (~0.86, not 1: the weights shrink every residual a little)."""
    e = np.random.default_rng(0).normal(size=(n, 3))
    z = np.sqrt(np.mean(e ** 2, axis=1))
    u = 1.0 / (1.0 + (z / (k * 1.4826 * np.median(z))) ** 2)
    return float(np.mean(u[:, None] * e ** 2))


def test_reduced_chi2_absorbs_a_misstated_noise_level(repeats):
    *_, red = repeats
    expected = robust_chi2_of_gaussian_noise() / DECLARED ** 2
    assert abs(np.mean(red) / expected - 1) < TOL["reduced_chi2"], (np.mean(red), expected)


def test_noise_seed_changes_only_the_noise_seeds():
    """Case.noise_seed None keeps the committed fixtures' seeds and render keys (so their
    renders stay byte-identical and cached); a set one gives new, distinct seeds and keys."""
    from fixtures.cases import CASES
    from fixtures.generate import case_views, render_key, render_seed, sensor_noise_rng

    env = np.zeros((4, 8, 3), np.float32)
    for case in CASES.values():
        view = case_views(case)[0]
        assert render_seed(case, 3) == 100 * case.seed + 3
        assert np.array_equal(sensor_noise_rng(case).normal(size=4),
                              np.random.default_rng(10_000 + case.seed).normal(size=4))
        fresh = [dataclasses.replace(case, noise_seed=k) for k in (0, 1)]
        # Same cameras: the views come from case.seed only.
        assert [case_views(f)[0] for f in fresh] == [view, view]
        seeds = {render_seed(c, k) for c in [case, *fresh] for k in range(case.views)}
        assert len(seeds) == 3 * case.views and max(seeds) < 2 ** 30
        keys = {render_key(c, view, [], env) for c in [case, *fresh]}
        assert len(keys) == 3
        draws = {float(sensor_noise_rng(c).normal()) for c in [case, *fresh]}
        assert len(draws) == 3
    with pytest.raises(ValueError, match="noise_seed"):
        dataclasses.replace(CASES["default"], noise_seed=-1)
