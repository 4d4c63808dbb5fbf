"""core.inverse.align: per-photo sub-pixel shifts recovered from residuals against a
known image, the samples re-read at the shifted place, and the shifts' uncertainty carried
into the BRDF's error bars (uncertainty.brdf_uncertainty's nuisance columns)."""

import numpy as np
import pytest

from core.inverse import align
from core.inverse.brdf_fit import BrdfFitConf, BrdfProblem, fit_brdf
from core.inverse.forward import Environment, ForwardConf
from core.inverse.samples import SampleSet
from core.inverse.uncertainty import brdf_uncertainty


def smooth_image(h: int = 80, w: int = 100, shift=(0.0, 0.0)) -> np.ndarray:
    """(h, w, 3) a smooth photo of blobs moved by `shift` (row, col): it shows at pixel x what
    the unmoved one shows at x - shift."""
    r, c = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    r, c = r - shift[0], c - shift[1]
    out = np.zeros((h, w, 3))
    for k, (y, x, s) in enumerate(((30, 40, 6.0), (50, 60, 9.0), (20, 75, 4.0))):
        blob = np.exp(-((r - y) ** 2 + (c - x) ** 2) / (2 * s * s))
        out += blob[..., None] * np.array([1.0, 0.8, 0.6])[None, None] * (1 + 0.3 * k)
    return 0.2 + out


def test_shifts_recovered_from_residuals():
    # Two photos whose registration puts each surface point d = (0.3, -0.2) and (-0.15, 0.25)
    # px from where it shows (it shows at pixel - d: the photo is the model's image moved by
    # -d); the model predicts the unshifted image exactly. Iterating shift_step on the
    # re-read samples must find d.
    rng = np.random.default_rng(0)
    truth = np.array([[0.3, -0.2], [-0.15, 0.25]])
    photos = [smooth_image(shift=tuple(-s)) for s in truth]
    n = 3000
    pixel = np.stack([rng.integers(8, 72, n), rng.integers(8, 92, n)], axis=1)
    photo = rng.integers(0, 2, n)
    patches = align.Patches.read(pixel, photo, lambda p, rows=None: (photos[p], np.ones(photos[p].shape[:2], bool)))
    model = smooth_image()[pixel[:, 0], pixel[:, 1]]
    base = patches.value(np.zeros((n, 2)))
    data = base.astype(np.float64)
    w = np.ones((n, 3))
    shift = np.zeros((2, 2))
    for _ in range(4):
        step = align.shift_step(data - model, w, patches.gradient(-shift[photo]), photo, 2)
        shift += step.shift
        data = base + patches.value(-shift[photo]) - base
    # Bilinear reads of a smooth image at 0.3 px: the interpolation error (second order,
    # ~ d(1-d)/2 |I''|) is a few 0.001 px of shift; 0.01 px is 30x the residual shift
    # error seen (0.0003 px) and 20x below the shifts themselves.
    assert np.allclose(shift, truth, atol=0.01), shift
    assert np.all(np.isfinite(step.se))


def test_resample_matches_patch_reads():
    # resample (cv2.remap over the whole photo) and Patches.value (the 7x7 patch) read the same values.
    rng = np.random.default_rng(1)
    img = smooth_image()
    n = 500
    pixel = np.stack([rng.integers(5, 75, n), rng.integers(5, 95, n)], axis=1)
    photo = np.zeros(n, np.int64)
    s = SampleSet(np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([0.0, 0.0, 1.0], (n, 1)),
                  img[pixel[:, 0], pixel[:, 1]].astype(np.float64), np.full((n, 3), 1e-4), np.ones(n), photo,
                  np.full((n, 2), np.nan), None, pixel)
    shift = np.array([[0.37, -0.61]])
    usable = np.ones(img.shape[:2], bool)
    usable[40, 50] = False  # a clipped pixel: samples beside it keep their radiance
    patches = align.Patches.read(pixel, photo, lambda p, rows=None: (img, usable))
    near = np.max(np.abs(pixel - [40, 50]), axis=1) <= 1
    assert near.any() and np.array_equal(~patches.ok, near)
    base = patches.value(np.zeros((n, 2))).astype(np.float64)
    a = align.shifted(s, patches, base, shift).radiance
    b = align.resample(s, shift, lambda p, rows=None: (img, usable)).radiance
    assert np.allclose(a, b, rtol=1e-5, atol=1e-6)  # float32 reads
    assert np.array_equal(a[near], s.radiance[near]) and not np.allclose(a[~near], s.radiance[~near])
    # A loader that reads only the rows asked (the others 0 and unusable, as linear_loader's)
    # gives the same patches and the same resampled radiance, at a shift over a pixel too.

    def rows_only(p, rows):
        part, part_usable = np.zeros_like(img), np.zeros_like(usable)
        part[rows], part_usable[rows] = img[rows], usable[rows]
        return part, part_usable

    again = align.Patches.read(pixel, photo, rows_only)
    assert np.array_equal(again.values, patches.values) and np.array_equal(again.ok, patches.ok)
    for d in (shift, np.array([[-2.4, 1.3]])):
        np.testing.assert_array_equal(align.resample(s, d, rows_only).radiance,
                                      align.resample(s, d, lambda p, rows=None: (img, usable)).radiance)


def test_shift_nuisance_widens_error_bars():
    # A lambert+beckmann fit whose samples carry per-photo gradient columns: marginalizing
    # shifts the data can trade against (the gradient here is the lobe's own shape, so the
    # shift and the roughness compete) can only widen the BRDF's covariance, never narrow it.
    from core.inverse.synthetic import SyntheticScene, synthetic_samples
    from core.reflect.microfacet import Material

    env_map = np.full((16, 32, 3), 0.2)
    env_map[3:5, 10:12] = 40.0  # a small bright light: a sharp highlight
    mat = Material(kd=(0.5, 0.4, 0.3), ks=(0.3, 0.3, 0.3), roughness=0.15, ior=1.5)
    s, _ = synthetic_samples(env_map, mat, SyntheticScene(n_samples=1500, map_height=16, noise=0.01, seed=3))
    env = Environment.from_latlong(env_map, ForwardConf())
    problem = BrdfProblem(env, s, np.zeros(len(s), np.int64), 1, ForwardConf())
    fit = fit_brdf(problem, "lambert+beckmann", BrdfFitConf())
    spec = problem.specular(fit.roughness, fit.ior)
    # Correlated with the lobe (its value times the normal's x and y), not in its span: an
    # image gradient is never exactly a combination of the model's own columns (if it were,
    # the information would be singular and no covariance meaningful).
    grad = np.stack([spec * s.normal[:, :1], spec * s.normal[:, 1:2]], axis=-1)
    cols = align.shift_columns(grad, s.photo, np.unique(s.photo))
    plain = brdf_uncertainty(problem, fit)
    marg = brdf_uncertainty(problem, fit, nuisance=cols)
    assert marg.shared_cov.shape == plain.shared_cov.shape
    # Marginalizing can only add variance (Schur complement); 1e-9 relative is rounding.
    assert np.all(np.diag(marg.shared_cov) >= np.diag(plain.shared_cov) * (1 - 1e-9))
    assert np.any(np.diag(marg.shared_cov) > 1.01 * np.diag(plain.shared_cov))
    assert marg.condition == pytest.approx(plain.condition, rel=1e-9)


def test_shift_test_tells_pose_errors_from_local_misfits():
    # Capture A: each photo's residuals are one shift of the whole photo (a pose error) plus
    # noise. Capture B: in every photo each half of the surface "wants" an opposite shift (a
    # local misfit a shift only mimics). All shifts are highly significant on all samples;
    # only capture A's shifts predict across the halves, so only A is aligned.
    rng = np.random.default_rng(4)
    n = 4000
    photo = np.repeat([0, 1], n // 2)
    half = rng.integers(0, 2, n)
    grad = rng.normal(size=(n, 3, 2))
    shifts = np.array([[0.2, -0.1], [0.3, 0.25]])
    d = shifts[photo]
    pose = np.einsum("nci,ni->nc", grad, d) + rng.normal(scale=0.05, size=(n, 3))
    misfit = np.einsum("nci,ni->nc", grad, d) * np.where(half == 0, 1.0, -0.4)[:, None] \
        + rng.normal(scale=0.05, size=(n, 3))
    a = align.shift_test(pose, np.ones((n, 3)), grad, photo, 2, half, min_t=3.0)
    b = align.shift_test(misfit, np.ones((n, 3)), grad, photo, 2, half, min_t=3.0)
    assert np.all(a.t > 3) and np.all(b.t > 3)
    assert a.predicts and a.use.tolist() == [True, True] and np.all(a.cv_gain > 0)
    assert not b.predicts and not b.use.any() and np.all(b.cv_gain < 0)


def test_stage_aligns_misregistered_photos(tmp_path):
    """End to end on fixtures/default (about a minute): its truth cameras each turned about
    their own centre by ~0.05-0.09 deg (0.3-0.5 px on the object, twice COLMAP's typical error
    there), then linearize, gather and estimate (`python -m pipeline run`). The estimate's
    alignment must find the photos' displacement and bring ks, the parameter the misregistration
    moves most (COLMAP poses, unaligned: +6.7 %), within issue 7's 5 %."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from fixtures.posed import posed_copy
    from pipeline import score as scoring
    from core.camera import load_cameras

    root = Path(__file__).resolve().parents[1]
    src = root / "fixtures" / "captures" / "default"
    if not (src / "capture.toml").is_file():
        pytest.skip("fixture capture default is not generated (make fixtures)")
    truth_path = root / "fixtures" / "truth" / "default.json"
    truth = json.loads(truth_path.read_text())
    rng = np.random.default_rng(5)
    cams = []
    for c in truth["cameras"]:
        ax = rng.normal(size=2)
        ax = np.array([*(ax / np.linalg.norm(ax)), 0.0]) * np.radians(rng.uniform(0.05, 0.09))
        k = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
        turn = np.eye(3) + k + k @ k / 2  # exp(k) to second order: a rotation to 1e-7
        cams.append({**c, "R": (turn @ np.asarray(c["R"])).tolist(), "t": (turn @ np.asarray(c["t"])).tolist()})
    cap = posed_copy(src, tmp_path / "cap", cams)
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "pipeline", "run", str(cap), "--out", str(out)],
                          cwd=root, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads((out / "estimate" / "estimate.json").read_text())["photo_alignment"]
    assert record["applied"]
    # The displacement each turn causes on the object: where the turned camera sees the
    # object's centre minus where the true one does, (row, col).
    tf = tmp_path / "truth_cameras.json"
    tf.write_text(json.dumps(truth["cameras"]))
    turned, true = load_cameras(cap / "cameras.json"), load_cameras(tf)
    errors, moved, shifted = [], [], 0
    for a, b in zip(turned, true):
        name = Path(a.photo).stem
        expect = (a.world_to_pixel(np.zeros(3))[0] - b.world_to_pixel(np.zeros(3))[0])[::-1]
        got = np.asarray(record["shift_px"][name])
        if np.any(got):
            shifted += 1
            errors.append(np.linalg.norm(got - expect))
            moved.append(np.linalg.norm(expect))
    # Most photos pass the shift test (measured 11 of 12; with COLMAP's poses 8 of 12), and
    # the shifted ones land closer to their displacement than doing nothing would (measured:
    # median error 0.14 px against median displacements of 0.3-0.5 px). The floor is the
    # shading misfit a shift partly stands in for: on the true poses the fitted shifts are
    # -0.04 to -0.09 px in rows (v04 -0.3 px). 0.2 px and half the displacement leave room for
    # it and still fail an alignment that does not track the turns.
    assert shifted >= 6, record["test"]
    assert np.median(errors) < min(0.2, 0.5 * np.median(moved)), (errors, moved)
    scores = scoring.score(out, truth_path)
    targets = {k: v for k, v in scoring.targets_for(scores).items() if k.endswith("_rel_pct")}
    assert scoring.failures(scores, targets) == [], (errors, scores)
