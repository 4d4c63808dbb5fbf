"""BRDF fit under known lighting (core.inverse.brdf_fit, .uncertainty): the linear
solve against scipy's NNLS, recovery from brute-force samples, robustness to outliers,
textures, and standard errors against the spread over fresh-noise repeats."""

import math

import numpy as np
import pytest
from scipy.optimize import nnls

from core.inverse import forward, texture
from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfFitConf, BrdfProblem, bounded_search, fit_brdf, solve_linear
from core.inverse.samples import SampleSet
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.inverse.uncertainty import brdf_uncertainty, photo_jackknife
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material
from fixtures import LIGHTING

TOL = {
    "noise_model_kd": 0.012,  # kd with noise-model weights at SNR 4, 6000 samples: 3 x its ~0.4 % statistical error
    "nnls": 1e-8,            # closed-form 2-unknown NNLS vs scipy.optimize.nnls (round-off)
    "kd_rel": 0.01,          # issue 7 target, known lighting
    "ks_rel": 0.05,
    "roughness_rel": 0.03,
    "outlier_kd_rel": 0.01,  # 5 % of samples x3 (misregistered / clipped), Cauchy IRLS
    "texel_kd_rel": 0.03,    # per texel, ~40 samples per texel at 1 % noise
    # Affine texel model, 0.5 % noise, >= 258 skewed samples per texel (seeds 21-23): median
    # error 0.03-0.04 % (intercept SE ~0.03 %), so 0.3 % leaves room for the sphere's geometry
    # without admitting the box's bias (slope x centroid offset, measured 2.8-2.9 % median):
    # the test fails with the box estimator. z: the largest of 48 was 3.5-4.7 over those seeds
    # (the reduced chi^2 is shared by all texels); 5 allows that, not a missing error term.
    "affine_texel": {"rel": 0.003, "box_bias_min": 0.01, "z": 5.0},
    # Pixel footprints on a 4 x 4 checker (0.3-texel footprints, 1 % noise, seeds 6-7): median
    # error 0.14-0.16 %, largest of 48 1.3-1.6 % (the 4 x 4 grid's quadrature); at the centres'
    # uv the median is 3.9-4.3 % (largest 26-27 %).
    "footprint": {"median": 0.005, "max": 0.03, "centre_bias_min": 0.02},
    "held_out_exact": 1e-9,
    # Probed texel variances vs the dense inverse (16 x 16 affine, 0.6-texel footprints): worst
    # 3e-5 at distance 6 (0.4 % at 4, 19 % at 2, which this fails); 2 % on fixtures/textured's 64 x 64.
    "probe_rel": 1e-3,  # closed-form leave-one-photo-out vs explicit refits (round-off)
    # SE vs spread over 6 repeats: the sample std of 6 draws is within a factor ~1.7 of the
    # true sigma with ~95 % probability (chi^2 with 5 dof); allow 2.
    "se_ratio": 2.0,
    # The one-step jackknife is exact for a linear fit (lambert): vs explicit delete-one-photo solves.
    "jackknife_linear": 1e-6,
    # Per-photo gains of 2 %: the kd error they cause is their weighted mean, sd ~ kd std(g) / sqrt(P)
    # over 12 photos; the jackknife must see it within a factor 2 (photos differ in weight), the
    # per-sample Gauss-Newton SE (1 % noise over 1200 samples) cannot.
    "jackknife_gain_factor": 2.0,
}
MAT = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=0.15, ior=1.6)
MAP_H = 32


@pytest.fixture(scope="module")
def sunset():
    return downsample_latlong(load_envmap(str(LIGHTING / "sunset.exr")), MAP_H, 2 * MAP_H)


@pytest.fixture(scope="module")
def truth_samples(sunset):
    return synthetic_samples(sunset, MAT, SyntheticScene(n_samples=1800, map_height=MAP_H, noise=0.01, seed=11))


def noisy(samples: SampleSet, truth, seed, noise=0.01):
    rng = np.random.default_rng(seed)
    var = (noise * truth) ** 2 + 1e-8
    return SampleSet(samples.normal, samples.view, truth + rng.normal(size=truth.shape) * np.sqrt(var), var,
                     samples.weight, samples.photo, samples.uv, None)


def test_linear_solve_matches_scipy_nnls():
    rng = np.random.default_rng(0)
    n, t = 400, 5
    e = rng.uniform(0.5, 2.0, (n, 3))
    s = rng.uniform(0.0, 1.0, (n, 3))
    texel = rng.integers(0, t, n)
    kd_true = rng.uniform(0.1, 0.8, (t, 3))
    kd_true[2, 1] = 0.0
    b = kd_true[texel] * e / math.pi + np.array([0.05, -0.02, 0.1]) * s + rng.normal(0, 0.01, (n, 3))
    w = rng.uniform(0.5, 2.0, (n, 3))
    kd, ks, rss = solve_linear(e, s, b, w, texel, t)
    ref_rss = 0.0
    for c in range(3):
        a = np.zeros((n, t + 1))
        a[np.arange(n), texel] = e[:, c] / math.pi
        a[:, t] = s[:, c]
        sw = np.sqrt(w[:, c])
        x, r = nnls(a * sw[:, None], b[:, c] * sw)
        ref_rss += r ** 2
        if ks[c] > 0 and np.all(kd[:, c] > 0):
            np.testing.assert_allclose(np.append(kd[:, c], ks[c]), x, atol=TOL["nnls"])
    # Where the active set differs (a clamped coefficient) the closed form may only match the optimum.
    assert rss <= ref_rss * (1 + 1e-6) + 1e-12 or np.isclose(rss, ref_rss, rtol=1e-3)


def test_known_lighting_recovery_and_outliers(sunset, truth_samples):
    samples, truth = truth_samples
    env = forward.Environment.from_latlong(sunset)
    s = noisy(samples, truth, 1)
    fit = fit_brdf(BrdfProblem(env, s, np.zeros(len(s), int), 1), "lambert+beckmann")
    np.testing.assert_allclose(fit.kd[0], MAT.kd, rtol=TOL["kd_rel"])
    np.testing.assert_allclose(fit.ks, MAT.ks, rtol=TOL["ks_rel"])
    assert abs(fit.roughness / MAT.roughness - 1) < TOL["roughness_rel"]
    # 5 % of the samples three times too bright.
    rng = np.random.default_rng(2)
    bad = rng.choice(len(s), len(s) // 20, replace=False)
    rad = s.radiance.copy()
    rad[bad] *= 3.0
    s_bad = SampleSet(s.normal, s.view, rad, s.variance, s.weight, s.photo, s.uv, None)
    fit_bad = fit_brdf(BrdfProblem(env, s_bad, np.zeros(len(s), int), 1), "lambert+beckmann")
    np.testing.assert_allclose(fit_bad.kd[0], MAT.kd, rtol=TOL["outlier_kd_rel"])
    assert np.median(fit_bad.robust[bad]) < 0.2 < np.median(np.delete(fit_bad.robust, bad))


def test_search_stops_once_the_data_cannot_place_the_minimum():
    # A weighted RSS over n values: a 1-sigma step changes it by one unit, so a profile that
    # changes by 1e-4 units over the whole bracket cannot place its minimum at all.
    n = 3000
    calls = []

    def flat(x):
        calls.append(x)
        return n + 1e-4 * (x - 0.3) ** 2

    bounded_search(flat, -1.0, 1.0, 1e-4, n, 0.01)
    assert len(calls) <= 4, calls
    # A sharply determined minimum (curvature 1e6 units) is still located to xatol, as Brent alone does.
    x, v = bounded_search(lambda x: n + 1e6 * (x - 0.3) ** 2, -1.0, 1.0, 1e-4, n, 0.01)
    assert abs(x - 0.3) < 2e-4 and v < n + 1.0


def test_a_lobe_on_a_matte_object_is_not_refined(sunset, truth_samples):
    samples, truth = truth_samples
    env = forward.Environment.from_latlong(sunset)
    matte = Material(kd=MAT.kd, ks=(0.0, 0.0, 0.0), roughness=0.15, ior=1.6)
    m_samples, m_truth = synthetic_samples(sunset, matte, SyntheticScene(n_samples=1800, map_height=MAP_H,
                                                                         noise=0.01, seed=11))
    fit = fit_brdf(BrdfProblem(env, noisy(m_samples, m_truth, 3), np.zeros(len(m_samples), int), 1),
                   "lambert+beckmann")
    assert not fit.lobe_determined
    np.testing.assert_allclose(fit.kd[0], MAT.kd, rtol=TOL["kd_rel"])
    # The glossy sphere's lobe, 8 % of the albedo, is determined and refined.
    glossy = fit_brdf(BrdfProblem(env, noisy(samples, truth, 3), np.zeros(len(samples), int), 1), "lambert+beckmann")
    assert glossy.lobe_determined and glossy.evaluations > fit.evaluations


def test_standard_errors_match_repeat_spread(sunset, truth_samples):
    samples, truth = truth_samples
    env = forward.Environment.from_latlong(sunset)
    est, ses = [], []
    conf = BrdfFitConf(irls_iterations=0)
    for seed in range(6):
        s = noisy(samples, truth, 100 + seed)
        problem = BrdfProblem(env, s, np.zeros(len(s), int), 1)
        fit = fit_brdf(problem, "lambert+beckmann", conf, start=(MAT.roughness, MAT.ior))
        unc = brdf_uncertainty(problem, fit)
        se = np.sqrt(np.diag(unc.shared_cov))
        est.append([fit.kd[0, 1], fit.ks[1], fit.roughness])
        ses.append([unc.kd_se[0, 1], se[1], se[3]])
    spread = np.std(est, axis=0, ddof=1)
    mean_se = np.mean(ses, axis=0)
    ratio = spread / mean_se
    assert np.all(ratio < TOL["se_ratio"]) and np.all(ratio > 1 / TOL["se_ratio"]), ratio


def test_textured_albedo(sunset):
    def checker(uv):
        on = ((np.floor(uv[:, 0] * 4) + np.floor(uv[:, 1] * 4)) % 2)[:, None]
        return np.where(on > 0, np.array([0.7, 0.5, 0.3]), np.array([0.2, 0.3, 0.4]))

    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.06, 0.06, 0.06), roughness=0.2, ior=1.5)
    s, truth = synthetic_samples(sunset, mat, SyntheticScene(n_samples=1800, map_height=MAP_H, noise=0.01, seed=4),
                                 texture=checker)
    size = 4
    texel = texture.texel_index(s.uv, size)
    env = forward.Environment.from_latlong(sunset)
    fit = fit_brdf(BrdfProblem(env, s, texel, size * size), "lambert+beckmann")
    counts = np.bincount(texel, minlength=size * size)
    centres = np.stack(np.meshgrid((np.arange(size) + 0.5) / size, 1 - (np.arange(size) + 0.5) / size), -1)
    want = checker(centres.reshape(-1, 2)[:, ::1])
    seen = counts >= 20
    assert seen.sum() >= 8
    np.testing.assert_allclose(fit.kd[seen], want[seen], rtol=TOL["texel_kd_rel"])
    image, filled = texture.texture_image(fit.kd, counts, size, 20)
    assert image.shape == (size, size, 4) and np.all(np.isfinite(image)) and filled == int((~seen).sum())
    # Alpha marks the measured texels (the scorer counts only those).
    assert np.array_equal(image[..., 3].ravel() > 0, counts >= 20)


def test_held_out_rss_is_exact_leave_one_photo_out():
    rng = np.random.default_rng(3)
    n, t, p = 300, 5, 4
    ep = rng.uniform(0.2, 1.0, (n, 3))
    y = rng.uniform(0.0, 0.5, (n, 3))
    w = rng.uniform(0.5, 2.0, (n, 3))
    texel = rng.integers(0, t, n)
    photo = rng.integers(0, p, n)
    texel[photo == 3] = 4  # texel 4 is seen by photo 3 alone: predicted by the mean albedo without photo 3
    texel[(texel == 4) & (photo != 3)] = 0
    want = 0.0
    for q in range(p):
        out, held = photo != q, photo == q
        for c in range(3):
            mean = np.sum(w[out, c] * ep[out, c] * y[out, c]) / np.sum(w[out, c] * ep[out, c] ** 2)
            for k in range(t):
                sel_fit, sel_pred = out & (texel == k), held & (texel == k)
                a = np.sum(w[sel_fit, c] * ep[sel_fit, c] ** 2)
                kd = max(np.sum(w[sel_fit, c] * ep[sel_fit, c] * y[sel_fit, c]) / a, 0.0) if a > 0 else mean
                want += np.sum(w[sel_pred, c] * (y[sel_pred, c] - kd * ep[sel_pred, c]) ** 2)
    got = texture.held_out_rss(ep, y, w, photo, texture.TexelMatrix.from_texels(texel, t))
    assert got == pytest.approx(want, rel=1e-10)


def test_per_texel_subset_caps_every_texel():
    texel = np.repeat(np.arange(-1, 6), [7, 1, 50, 3, 200, 0, 9])
    idx = texture.per_texel_subset(texel, 8, seed=1)
    counts = np.bincount(texel[idx] + 1, minlength=7)
    assert counts.tolist() == [0, 1, 8, 3, 8, 0, 8] and np.all(np.diff(idx) > 0)


def test_texture_resolution_chosen_by_held_out_photos(sunset):
    # A 4 x 4 checker: 2 x 2 texels cannot represent it, 8 x 8 and 16 x 16 can but average
    # fewer samples each, so held-out photos must prefer 4 x 4; its texels then match the
    # checker, and their standard errors cover the errors.
    def checker(uv):
        on = ((np.floor(uv[:, 0] * 4) + np.floor(uv[:, 1] * 4)) % 2)[:, None]
        return np.where(on > 0, np.array([0.7, 0.5, 0.3]), np.array([0.2, 0.3, 0.4]))

    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.06, 0.06, 0.06), roughness=0.2, ior=1.5)
    s, truth = synthetic_samples(sunset, mat, SyntheticScene(n_samples=3000, n_photos=8, map_height=MAP_H,
                                                             noise=0.03, seed=6), texture=checker)
    s = noisy(s, truth, 7, noise=0.03)
    env = forward.Environment.from_latlong(sunset)
    problem = BrdfProblem(env, s, texture.texel_index(s.uv, 4), 16)
    fit = fit_brdf(problem, "lambert+beckmann")
    ep = problem.e / math.pi
    target = s.radiance - fit.ks * problem.specular(fit.roughness, fit.ior)
    _, _, _, weights = texture.texel_albedos(problem, fit, None, 2.385)
    held = {size: texture.held_out_rss(ep, target, weights, s.photo, texture.texel_matrix(s.uv, size, "box"))
            for size in (2, 4, 8, 16)}
    assert min(held, key=held.get) == 4, held
    kd, kd_se, counts, _ = texture.texel_albedos(problem, fit, None, 2.385)
    centres = np.stack(np.meshgrid((np.arange(4) + 0.5) / 4, 1 - (np.arange(4) + 0.5) / 4), -1)
    want = checker(centres.reshape(-1, 2))
    seen = counts >= 20
    assert seen.sum() >= 8
    z = np.abs(kd[seen] - want[seen]) / kd_se[seen]
    # 3 sigma for ~50 values, ks held at its fitted value (its error is not in kd_se without shared_cov).
    assert np.all(z < 4.0), z.max()


def test_photo_jackknife_exact_for_linear_and_catches_photo_gains(sunset):
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.0, 0.0, 0.0), model="lambert")
    scene = SyntheticScene(n_samples=1200, n_photos=12, map_height=MAP_H, noise=0.01, seed=5)
    s, truth = synthetic_samples(sunset, mat, scene)
    rng = np.random.default_rng(9)
    gains = 1.0 + 0.02 * rng.normal(size=scene.n_photos)
    s = SampleSet(s.normal, s.view, s.radiance * gains[s.photo][:, None], s.variance, s.weight, s.photo, s.uv, None)
    env = forward.Environment.from_latlong(sunset)
    texel = np.zeros(len(s), int)
    problem = BrdfProblem(env, s, texel, 1)
    fit = fit_brdf(problem, "lambert", BrdfFitConf(irls_iterations=0))
    unc = brdf_uncertainty(problem, fit)
    # Reference: explicit delete-one-photo refits (slow loop over photos), the textbook jackknife.
    kd_p = []
    for p in range(scene.n_photos):
        keep = s.photo != p
        kd, _, _ = solve_linear(problem.e[keep], None, s.radiance[keep], problem.w0[keep], texel[keep], 1)
        kd_p.append(kd[0])
    kd_p = np.array(kd_p)
    ref = np.sqrt((scene.n_photos - 1) / scene.n_photos * np.sum((kd_p - kd_p.mean(0)) ** 2, axis=0))
    # The region jackknife may only widen it.
    resid = s.radiance - problem.predict(fit.kd, fit.ks, None, None)
    jac = np.eye(3)[None] * (problem.e / math.pi)[:, :, None]
    photo_only = np.sqrt(np.diag(photo_jackknife(jac, problem.w0, resid, s.photo)))
    np.testing.assert_allclose(photo_only, ref, rtol=TOL["jackknife_linear"])
    assert np.all(unc.kd_jackknife_se >= photo_only * (1 - 1e-12))
    expected = np.array(mat.kd) * np.std(gains, ddof=1) / math.sqrt(scene.n_photos)
    ratio = unc.kd_combined_se()[0] / expected
    assert np.all(ratio < TOL["jackknife_gain_factor"]) and np.all(ratio > 1 / TOL["jackknife_gain_factor"]), ratio
    assert np.all(unc.kd_se[0] < expected / 3)


def test_noise_model_weights_remove_the_low_snr_bias(sunset):
    """Poisson-Gaussian noise at SNR ~4 whose variance is computed from the *measured*
    values, as linearize does: weighting by it biases kd low (the low pixels get the large
    weights); weights from the noise model at the prediction (samples.NoiseModel, the
    IRLS of fit_brdf) do not. Truth: brute-force radiance (synthetic_samples)."""
    from core.inverse.samples import NoiseModel

    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.0, 0.0, 0.0), model="lambert")
    s, truth = synthetic_samples(sunset, mat, SyntheticScene(n_samples=6000, map_height=MAP_H, noise=0.0, seed=4))
    rng = np.random.default_rng(4)
    gain = truth.mean(0) / 16.0  # variance = gain x radiance + floor: SNR 4 at the mean
    floor = (0.05 * truth.mean(0)) ** 2
    measured = truth + rng.normal(size=truth.shape) * np.sqrt(gain * truth + floor)
    var = gain * np.maximum(measured, 0) + floor
    noisy = SampleSet(s.normal, s.view, measured, var, s.weight, s.photo, s.uv)
    env = forward.Environment.from_latlong(sunset)
    err = {}
    for label, noise in (("measured", None), ("model", NoiseModel.fit(noisy))):
        fit = fit_brdf(BrdfProblem(env, noisy, np.zeros(len(noisy), np.int64), 1, noise=noise), "lambert",
                       BrdfFitConf(irls_iterations=3, robust_k=1e9))
        err[label] = fit.kd[0] / np.array(mat.kd) - 1
    # Measured -8 to -9 % per channel with measured-variance weights, under 0.5 % with the model's
    # (the statistical error is ~0.4 %).
    assert np.all(err["measured"] < -0.03), err
    assert np.all(np.abs(err["model"]) < TOL["noise_model_kd"]), err


def _skewed_gradient_samples(sunset, size, seed):
    """Lambertian sphere samples with kd linear in uv (so affine inside every texel; a texel's
    area average is its centre value), kept with probability 0.1 + 0.9 (du + 1/2)^2 (du the
    in-texel offset): the samples crowd towards each texel's u = high side, as a texel seen
    obliquely or half hidden is sampled. Returns the samples, the truth and the texel grid."""
    def linear(uv):
        return 0.25 + np.array([0.4, 0.3, 0.2]) * uv[:, :1] + np.array([0.1, 0.2, 0.3]) * uv[:, 1:]

    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.0, 0.0, 0.0), roughness=0.3, ior=1.5, model="lambert")
    s, truth = synthetic_samples(sunset, mat, SyntheticScene(n_samples=24000, n_photos=8, map_height=MAP_H,
                                                             noise=0.005, seed=seed), texture=linear)
    du = texture.texel_design(s.uv, size, "affine")[:, 1]
    keep = np.random.default_rng(seed + 1).uniform(size=len(du)) < 0.1 + 0.9 * (du + 0.5) ** 2
    idx = np.flatnonzero(keep)
    s = SampleSet(s.normal[idx], s.view[idx], s.radiance[idx], s.variance[idx], s.weight[idx], s.photo[idx],
                  s.uv[idx], None)
    centres = np.stack(np.meshgrid((np.arange(size) + 0.5) / size, 1 - (np.arange(size) + 0.5) / size), -1)
    return s, linear(centres.reshape(-1, 2))


def test_affine_texel_model_recovers_area_average_under_skewed_sampling(sunset):
    # The box albedo is the samples' weighted mean, so with the samples crowded to one side of
    # a texel it is off by slope x centroid offset (~2.8 % here); the affine intercept is the
    # centre value whatever the sampling. Tolerances in TOL["affine_texel"].
    size = 4
    s, want = _skewed_gradient_samples(sunset, size, seed=21)
    env = forward.Environment.from_latlong(sunset)
    problem = BrdfProblem(env, s, texture.texel_index(s.uv, size), size * size)
    fit = fit_brdf(problem, "lambert")
    err, z = {}, None
    for model in ("box", "affine"):
        kd, kd_se, counts, _ = texture.texel_albedos(problem, fit, None, 2.385, model=model)
        seen = counts >= 200
        assert seen.sum() >= 8
        err[model] = float(np.median(np.abs(kd[seen] / want[seen] - 1)))
        if model == "affine":
            z = np.abs(kd[seen] - want[seen]) / kd_se[seen]
    assert err["box"] > TOL["affine_texel"]["box_bias_min"], err
    assert err["affine"] < TOL["affine_texel"]["rel"], err
    assert np.all(z < TOL["affine_texel"]["z"]), z.max()


def test_affine_held_out_rss_is_exact_leave_one_photo_out():
    # Reference: each left-out fit by np.linalg.lstsq on the rows augmented with the slope ridge
    # (sqrt(AFFINE_SLOPE_RIDGE a00) per slope), an independent form of the same least squares.
    rng = np.random.default_rng(5)
    n, size, p = 400, 2, 4
    t = size * size
    uv = rng.uniform(0, 1, (n, 2))
    ep = rng.uniform(0.2, 1.0, (n, 3))
    y = rng.uniform(0.1, 0.5, (n, 3))
    w = rng.uniform(0.5, 2.0, (n, 3))
    photo = rng.integers(0, p, n)
    texel = texture.texel_index(uv, size)
    x = texture.texel_design(uv, size, "affine")
    want = 0.0
    for q in range(p):
        out, held = photo != q, photo == q
        for c in range(3):
            for k in range(t):
                f, h = out & (texel == k), held & (texel == k)
                sw = np.sqrt(w[f, c])
                a00 = np.sum(w[f, c] * ep[f, c] ** 2)
                rows = np.vstack([x[f] * (sw * ep[f, c])[:, None],
                                  np.sqrt(texture.AFFINE_SLOPE_RIDGE * a00) * np.eye(3)[1:]])
                beta = np.linalg.lstsq(rows, np.concatenate([sw * y[f, c], [0.0, 0.0]]), rcond=None)[0]
                want += np.sum(w[h, c] * (y[h, c] - ep[h, c] * (x[h] @ beta)) ** 2)
    got = texture.held_out_rss(ep, y, w, photo, texture.TexelMatrix.from_texels(texel, t, x))
    assert got == pytest.approx(want, rel=TOL["held_out_exact"])
    with pytest.raises(ValueError, match="box, affine"):
        texture.texel_design(uv, size, "bilinear")


def _footprint_checker_samples(sunset, size, width, seed):
    """Lambertian sphere samples of a size x size checker (its edges on the texel borders) seen
    through pixel footprints: each pixel a parallelogram uv + J (x, y), x, y in [-1/2, 1/2], J
    random in orientation and anisotropy, `width` texels across at most, and the radiance E/pi x
    the checker's mean over it by brute force (16 x 16 points; the brute-force irradiance of
    synthetic_samples). Returns the samples, their Jacobians and the texels' truth."""
    a, b = np.array([0.7, 0.5, 0.3]), np.array([0.2, 0.3, 0.4])

    def checker(uv):
        on = ((np.floor(uv[:, 0] * size) + np.floor(uv[:, 1] * size)) % 2)[:, None]
        return np.where(on > 0, a, b)

    white = Material(kd=(1.0, 1.0, 1.0), ks=(0.0, 0.0, 0.0), roughness=0.3, ior=1.5, model="lambert")
    s, irradiance = synthetic_samples(sunset, white, SyntheticScene(n_samples=6000, n_photos=8, map_height=MAP_H,
                                                                    noise=0.0, seed=seed))
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, np.pi, len(s))
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    jac = rot * (width / size * rng.uniform(0.5, 1.0, (len(s), 2)))[:, None, :]
    o = (np.arange(16) + 0.5) / 16 - 0.5
    albedo = np.zeros((len(s), 3))
    for x in o:
        for y in o:
            at = s.uv + jac[:, :, 0] * x + jac[:, :, 1] * y
            at[:, 0] = np.mod(at[:, 0], 1.0)
            albedo += checker(np.clip(at, 0.0, 1.0 - 1e-9)) / 256
    sigma = 0.01 * (irradiance * albedo).mean(0)
    radiance = irradiance * albedo + rng.normal(size=albedo.shape) * sigma
    s = SampleSet(s.normal, s.view, radiance, np.broadcast_to(sigma ** 2, radiance.shape).copy(), s.weight, s.photo,
                  s.uv, None)
    centres = np.stack(np.meshgrid((np.arange(size) + 0.5) / size, 1 - (np.arange(size) + 0.5) / size), -1)
    return s, jac, checker(centres.reshape(-1, 2))


@pytest.mark.parametrize("seed", [6, 7])
def test_pixel_footprints_remove_the_texel_border_bias(sunset, seed):
    # A pixel across a texel border sees both albedos. At its centre's uv alone, the texel takes
    # the neighbour's share as its own (or the robust weights drop it): median error 3.9 %. Over
    # the footprint (texel_matrix with the Jacobians) the shares are modelled; what is left is
    # the 4 x 4 grid's quadrature error (0.3-texel footprints; with 16 x 16 points the median is
    # 0.05 %) and 1 % noise over ~370 samples per texel. Tolerances in TOL["footprint"].
    size = 4
    s, jac, want = _footprint_checker_samples(sunset, size, 0.3, seed)
    env = forward.Environment.from_latlong(sunset)
    problem = BrdfProblem(env, s, texture.texel_index(s.uv, size), size * size)
    fit = fit_brdf(problem, "lambert")
    err = {}
    for label, j in (("centre", None), ("footprint", jac)):
        kd, _, counts, _ = texture.texel_albedos(problem, fit, None, 2.385, jacobian=j)
        assert np.all(counts >= 50)
        err[label] = np.abs(kd / want - 1)
    assert texture.footprint_nodes(jac, size) == 4
    assert np.median(err["centre"]) > TOL["footprint"]["centre_bias_min"], err
    assert np.median(err["footprint"]) < TOL["footprint"]["median"], err
    assert err["footprint"].max() < TOL["footprint"]["max"], err
    # Zero footprints are the centre's lookup.
    centre = texture.texel_matrix(s.uv, size, "affine")
    zero = texture.texel_matrix(s.uv, size, "affine", np.zeros_like(jac), nodes=2)
    assert abs(centre.matrix - zero.matrix).max() < 1e-12


def test_uv_jacobian_of_an_affine_map_across_the_seam_and_outline():
    # uv = (0.97 + 0.01 col + 0.002 row mod 1, 0.5 - 0.003 row + 0.001 col): the differences are
    # exact for an affine map, across u's seam (col 3 -> 4 wraps 1.0 -> 0.0) and one-sided at
    # the object's outline (pixel (4, 8) has no right neighbour on it, (0, 0) no upper one).
    rows, cols = np.mgrid[0:6, 0:10].astype(float)
    uv = np.stack([np.mod(0.97 + 0.01 * cols + 0.002 * rows, 1.0), 0.5 - 0.003 * rows + 0.001 * cols], -1)
    on = np.ones((6, 10), bool)
    on[3:, 9] = False
    pixel = np.array([[0, 0], [2, 3], [2, 4], [2, 8], [4, 8], [5, 5]])
    jac = texture.uv_jacobian(uv, on, pixel)
    want = np.array([[0.01, 0.002], [0.001, -0.003]])
    np.testing.assert_allclose(jac, np.broadcast_to(want, jac.shape), atol=1e-12)
    off = texture.uv_jacobian(uv, np.zeros((6, 10), bool), pixel)
    assert np.all(off == 0)


def test_probed_texel_variances_match_the_exact_inverse(sunset):
    # The texels' variances are probed with a distance-6 colouring (texture.INVERSE_PROBE_DISTANCE);
    # against the dense inverse of the same normal equations (16 x 16 affine texels coupled by
    # 0.6-texel footprints) every one agrees to TOL["probe_rel"].
    size = 16
    s, jac, _ = _footprint_checker_samples(sunset, size, 0.6, 8)
    x = texture.texel_matrix(s.uv, size, "affine", jac)
    ep = np.abs(s.normal[:, 2:3]) + 0.2 + np.zeros((1, 3))
    w = np.ones_like(ep)
    a, b = texture._normal_equations(x, w, ep, s.radiance)[0]
    _, lu, used = texture._solve(a, b, x, texture.coverage(x))
    colours = texture.texel_colours(x, texture.INVERSE_PROBE_DISTANCE)
    assert colours.max() + 1 < x.n_texels  # probing, not one solve per texel
    _, icpt, probed = texture.intercept_variances(lu, used, x.k, colours)
    dense = texture._regularized(a, x).toarray()[np.ix_(used, used)]
    exact = np.diag(np.linalg.inv(dense))[icpt]
    np.testing.assert_allclose(probed, exact, rtol=TOL["probe_rel"])
    # Without footprints nothing couples: one colour, and exact.
    assert texture.texel_colours(texture.texel_matrix(s.uv, size, "affine"), 6).max() == 0


def test_held_out_rss_leaves_out_folds_of_photos_beyond_its_limit():
    # 12 photos, folds of 4: photos {0, 4, 8}, {1, 5, 9}, ... held out together; the same as
    # the leave-one-photo-out of the relabelled photos (one label per fold).
    rng = np.random.default_rng(4)
    n, t = 600, 6
    ep = rng.uniform(0.2, 1.0, (n, 3))
    y = rng.uniform(0.0, 0.5, (n, 3))
    w = rng.uniform(0.5, 2.0, (n, 3))
    x = texture.TexelMatrix.from_texels(rng.integers(0, t, n), t)
    photo = rng.integers(0, 12, n)
    folded = texture.held_out_rss(ep, y, w, photo, x, folds=4)
    assert folded == pytest.approx(texture.held_out_rss(ep, y, w, photo % 4, x), rel=1e-12)
    assert texture.held_out_rss(ep, y, w, photo, x, folds=12) != pytest.approx(folded, rel=1e-6)
