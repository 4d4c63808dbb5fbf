"""Textured objects: the texture pass's in-texel models (box, affine) against the truth, on
fixtures/textured and on off-grid versions of its texture seen through the same samples.

fixtures/textured from its true cameras through linearize and gather, the estimate stage's
joint fit, then `estimate.texels.texture_pass` on the 64-per-texel subset it draws, scored as
pipeline.score does (`_texture_error`: kd.exr against the truth's area average on kd.exr's
grid, median per-texel relative error over the measured texels), for

- **fixture**: the gathered radiance;
- **shift (du, dv)**: the same samples (uvs, irradiance, lobe, noise variances) with the
  radiance replaced by the truth texture shifted by (du, dv) texture pixels, blurred by a
  Gaussian of `BLUR_PX` texture pixels, averaged over each sample's pixel footprint
  (`footprint_mean`, the Jacobians of gather's uv maps; a box pixel), times E/pi, plus the
  fit's lobe and Gaussian noise of the samples' variances. The footprint and `BLUR_PX` are
  what best fits the fixture's own residuals against its truth (mean squared standardized
  residual over the pass's 44 k samples: footprint and Gaussian 0 / 0.5 / 1.0 / 1.25 px
  G 6.4 / 5.4 / 4.32 / 4.34; the Gaussian at the uv alone 11.1 / 8.7 / 6.0 / 5.7): the
  reconstruction filter and demosaicing beyond the pixel. (0, 0) keeps the fixture's patch
  edges on texel borders at 8-64 texels; the others put them inside texels, as a real
  texture has them. (Before 2026-12-18 the shifted cases were read at the uv alone with
  the Gaussian standing for the footprint too, which the footprint model then saw twice.)

Each case runs the pass with conf.texture_models ("box",) and ("box", "affine") (the
default: pixel footprints chosen against the pixel centres by held-out photos), and, not
--quick, ("box", "affine") at the pixel centres only (texture_footprint False: the pass
before footprints) and a fixed 32 x 32 with each model alone (--quick: the first two, on the
fixture and shift 5,3). Measured (2026-12-18), median per-texel error, default against
centres only: fixture 0.92 against 1.33 % (32 box), shift 0,0 0.74 against 1.20 % (32 box),
shift 5,3 1.15 either way (64 affine; held-out chose the centres), shift 11,6 1.13 against
0.95 % (64 affine; held-out chose the footprints, 1.093e7 against 1.104e7). Footprints
resolve edges on texel borders but couple the texels, which costs variance at 64 x 64
(~10 samples a texel): there the centres' affine is as good or better. The pass takes
3-4 s at the centres, 5-7 s with footprints at 32 x 32 and 13-16 s when the 64 x 64 affine
candidate is evaluated with footprints (30 sparse factorizations of 12 k unknowns for the
held-out photos).
`python -m bench texture_models [--quick]`; `run(quick)` returns the rows.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

BLUR_PX = 1.0
SHIFTS = ((0, 0), (5, 3), (11, 6))


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, C) `image` (H, W, C), OBJ convention (row 0 at v = 1), read bilinearly at uv (N, 2),
    texel centres at ((i + 1/2) / W, 1 - (j + 1/2) / H), clamped at the border."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x0 + 1]
            + (1 - fx) * fy * image[y0 + 1, x0] + fx * fy * image[y0 + 1, x0 + 1])


def footprint_mean(image: np.ndarray, uv: np.ndarray, jacobian: np.ndarray | None, nodes: int = 4) -> np.ndarray:
    """(N, C) `image` averaged over each sample's pixel footprint (uv + jacobian (N, 2, 2) (x, y),
    x, y in [-1/2, 1/2]: a box pixel, nodes x nodes points, u wrapped), read bilinearly; at uv
    alone without `jacobian`."""
    if jacobian is None:
        return bilinear(image, uv)
    o = (np.arange(nodes) + 0.5) / nodes - 0.5
    out = np.zeros((len(uv), image.shape[2]))
    for x in o:
        for y in o:
            at = uv + jacobian[:, :, 0] * x + jacobian[:, :, 1] * y
            at[:, 0] = np.mod(at[:, 0], 1.0)
            out += bilinear(image, at) / nodes ** 2
    return out


def _score(tmp: Path, kd_image: np.ndarray, truth: np.ndarray) -> float:
    from core.files import write_exr
    from pipeline.score import _texture_error

    write_exr(tmp / "kd.exr", np.ascontiguousarray(kd_image, dtype=np.float32))
    write_exr(tmp / "truth.exr", np.ascontiguousarray(truth, dtype=np.float32))
    return _texture_error(tmp, {"kd_texture": "kd.exr"}, tmp, {"kd_texture": "truth.exr"}, np.ones(3))


def run(quick: bool = False) -> list[dict]:
    import cv2

    from fixtures.posed import posed_copy
    from core.capture import load_capture
    from core.files import read_exr
    from core.inverse import forward, texture
    from core.inverse.brdf_fit import BrdfProblem
    from core.inverse.samples import stratified_subset
    from core.samplefile import load_samples
    from stages import estimate, gather, linearize, pose, register

    root = Path(__file__).resolve().parents[1] / "fixtures"
    truth = json.loads((root / "truth" / "textured.json").read_text())
    ref = read_exr(root / truth["material"]["kd_texture"])[0][:, :, :3].astype(np.float64)
    conf = estimate.PRESETS["default"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cap, out = posed_copy(root / "captures" / "textured", tmp / "cap", truth["cameras"]), tmp / "out"
        capture = load_capture(cap)
        for stage in (linearize, pose, register, gather):
            stage.run(stage.Conf(), capture, out)
        image, _ = estimate.inputs.read_known_lighting(capture, out)
        samples, photo_names = load_samples(out / "gather" / "samples.npz")
        sub = samples.subset(stratified_subset(samples, conf.max_fit_samples, conf.seed))
        env = forward.Environment.from_latlong(estimate.inputs.fit_height(image, conf.map_height), conf.forward)
        if sub.vis is not None:
            env = env.with_visibility(sub.vis)
        key, problem, fit, unc, _ = estimate.known_lighting.known_lighting_fit(conf, capture, env, sub, [])
        if not key[1]:
            raise RuntimeError("fixtures/textured: the homogeneous model was chosen, no texture pass to measure")
        tex_idx = texture.per_texel_subset(texture.texel_index(samples.uv, conf.texture_size),
                                           conf.texture_samples_per_texel, conf.seed)
        tex = samples.subset(tex_idx)
        tex_problem = BrdfProblem(env, tex, np.zeros(len(tex), int), 1, conf.forward, problem.noise)
        lobe, _ = texture.specular_removed(tex_problem, fit)
        jacobian = estimate.texels.pixel_jacobians(out / "gather" / "maps", photo_names, tex)  # for footprint_mean
        rng = np.random.default_rng(0)
        noise = rng.normal(size=tex.radiance.shape) * np.sqrt(tex.variance)
        cases = [("fixture", None)] + [(f"shift {du},{dv}", (du, dv)) for du, dv in (SHIFTS[1:2] if quick else SHIFTS)]
        runs = [("box", (("box",), conf.texture_sizes, True)),
                ("box,affine", (("box", "affine"), conf.texture_sizes, True))]
        if not quick:
            runs += [("box,affine centre uv", (("box", "affine"), conf.texture_sizes, False)),
                     ("box @32", (("box",), (32,), True)), ("affine @32", (("affine",), (32,), True))]
        for name, shift in cases:
            if shift is None:
                case_samples, case_truth = tex, ref
            else:
                case_truth = np.roll(ref, (shift[1], shift[0]), axis=(0, 1))
                seen = cv2.GaussianBlur(case_truth.astype(np.float32), (0, 0), BLUR_PX).astype(np.float64)
                radiance = footprint_mean(seen, tex.uv, jacobian) * tex_problem.e / np.pi + fit.ks * lobe + noise
                case_samples = dataclasses.replace(tex, radiance=radiance)
            for label, (models, sizes, footprint) in runs:
                c = dataclasses.replace(conf, texture_models=models, texture_sizes=sizes, texture_footprint=footprint)
                t0 = time.perf_counter()
                f2, u2, counts, size, evidence = estimate.texels.texture_pass(c, env, case_samples, problem, fit, unc,
                                                                       out / "gather" / "maps", photo_names)
                seconds = time.perf_counter() - t0
                kd_image, filled = texture.texture_image(f2.kd, counts, size, c.min_texel_samples, u2.kd_se,
                                                         c.max_rel_se)
                chosen = (size, evidence["chosen_model"], evidence["chosen_footprint"])
                rows.append({"case": name, "models": label, "size": size, "model": evidence["chosen_model"],
                             "footprint": evidence["chosen_footprint"],
                             "kd_texel_median_%": _score(tmp, kd_image, case_truth),
                             "measured_texels": size * size - filled,
                             "held_out_rss": evidence["held_out_rss"][estimate.texels.candidate_name(chosen)],
                             "seconds": seconds})
    return rows
