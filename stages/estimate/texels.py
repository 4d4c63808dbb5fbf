"""The texture pass: a textured fit's texels solved again from more of the gathered samples,
the specular parameters held, at the kd.exr resolution held-out photos choose."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from core.errors import CaptureError
from core.inverse import forward, texture
from core.inverse.brdf_fit import BrdfProblem
from core.inverse.uncertainty import combine_larger
from core.viewmap import map_stride, object_mask, read_view_map

from .conf import Conf


def pixel_jacobians(maps_dir: Path, names: list[str], samples) -> np.ndarray | None:
    """(N, 2, 2) d uv / d (column, row) at every sample's pixel, from its view's uv map in
    gather's maps (texture.uv_jacobian); None without pixels or maps (the texels are then
    looked up at the samples' uvs alone)."""
    if samples.pixel is None:
        return None
    jac = np.zeros((len(samples), 2, 2))
    for p, name in enumerate(names):
        sel = np.flatnonzero(samples.photo == p)
        path = Path(maps_dir) / f"{name}.npz"
        if not len(sel):
            continue
        if not path.is_file():
            return None
        with read_view_map(path) as m:
            uv = np.asarray(m["uv"], np.float64)
            on = object_mask(m) & np.all(np.isfinite(uv), -1)
            t = map_stride(m)
        # The samples sit on the grid's nodes; a grid step is t pixels.
        jac[sel] = texture.uv_jacobian(uv, on, samples.pixel[sel] // t) / t
    return jac


def texture_pass(conf: Conf, env: forward.Environment, samples_all, problem: BrdfProblem, fit, unc,
                  maps_dir: Path | None = None, photo_names: list[str] | None = None):
    """The texels' albedos again from up to conf.texture_samples_per_texel of all samples each
    (per texel of the joint fit's grid), with the joint fit's specular parameters held
    (texture.texel_albedos), over each sample's pixel footprint given gather's `maps_dir` (the
    views' uv maps, `photo_names` in the samples' photo order: `pixel_jacobians` of the pass's
    samples) and conf.texture_footprint. kd.exr's resolution is the one of conf.texture_sizes
    whose box albedos (what kd.exr holds: one value per texel) predict held-out photos best
    (texture.held_out_rss, common weights); at that resolution the in-texel model of
    conf.texture_models that predicts them best gives the texels' values (the affine model's
    slopes are not written, only its intercept, the texel's area average), and then
    footprints or the pixel centres' uvs, whichever predicts them better; each candidate's
    texel matrix is built once. Returns the fit and the uncertainty with its kd and kd_se, the
    texels' sample counts, the chosen size and the evidence."""
    unknown = sorted(set(conf.texture_models) - set(texture.TEXEL_MODELS))
    if unknown or not conf.texture_models:
        raise CaptureError(f"[estimate] texture_models = {list(conf.texture_models)}: "
                           f"{'unknown ' + ', '.join(unknown) if unknown else 'empty'}; valid: "
                           f"{', '.join(texture.TEXEL_MODELS)}")
    texel_base = texture.texel_index(samples_all.uv, conf.texture_size)
    idx = texture.per_texel_subset(texel_base, conf.texture_samples_per_texel, conf.seed)
    tex_samples = samples_all.subset(idx)
    jac = (pixel_jacobians(maps_dir, photo_names, tex_samples)
           if conf.texture_footprint and maps_dir is not None and photo_names is not None else None)
    footprint = jac is not None
    matrices: dict[tuple[int, str, bool], texture.TexelMatrix] = {}

    def matrix(key: tuple[int, str, bool]) -> texture.TexelMatrix:
        if key not in matrices:
            matrices[key] = texture.texel_matrix(tex_samples.uv, key[0], key[1], jac if key[2] else None)
        return matrices[key]

    tex_problem = BrdfProblem(env, tex_samples, texel_base[idx], problem.n_texels, conf.forward, problem.noise)
    cov = unc.shared_cov if unc.jackknife_cov is None else combine_larger([unc.shared_cov, unc.jackknife_cov])
    base_key = (conf.texture_size, "box", footprint)
    base = texture.texel_albedos(tex_problem, fit, cov, conf.fit.robust_k, matrix=matrix(base_key))
    weights = base[3]
    ep = tex_problem.e / math.pi
    _, target = texture.specular_removed(tex_problem, fit)
    results, held_out = {base_key: base}, {}

    def candidate(size: int, model: str, fp: bool) -> None:
        if (size, model, fp) not in held_out:
            held_out[size, model, fp] = texture.held_out_rss(ep, target, weights, tex_samples.photo,
                                                             matrix((size, model, fp)))

    choice = (conf.texture_size, "box", footprint)
    if len(np.unique(tex_samples.photo)) >= 3:
        for size in sorted(set(conf.texture_sizes) | {conf.texture_size}):
            candidate(size, "box", footprint)
        size = min((k for k in held_out if k[1] == "box"), key=held_out.get)[0]
        for model in conf.texture_models:
            candidate(size, model, footprint)
        choice = min((k for k in held_out if k[0] == size and k[1] in conf.texture_models), key=held_out.get)
        if footprint:  # and the footprints against the pixel centres' uvs, for that model
            candidate(choice[0], choice[1], False)
            choice = min((choice, (choice[0], choice[1], False)), key=held_out.get)
    if choice not in results:  # only the chosen candidate's albedos and standard errors
        results[choice] = texture.texel_albedos(tex_problem, fit, cov, conf.fit.robust_k, choice[0], choice[1],
                                                matrix=matrix(choice))
    kd, kd_se, counts, _ = results[choice]
    evidence = {"criterion": "held-out photos: each sample predicted by its texel's albedo fitted without "
                             "its photo (specular parameters held), weighted RSS with common weights; the "
                             "resolution by the box model's, then the in-texel model at it, then pixel "
                             "footprints against the pixel centres' uvs",
                "chosen_size": choice[0], "chosen_model": choice[1], "chosen_footprint": choice[2],
                "held_out_rss": {candidate_name(k): v for k, v in held_out.items()},
                "samples": len(tex_samples)}
    return dataclasses.replace(fit, kd=kd), dataclasses.replace(unc, kd_se=kd_se), counts, choice[0], evidence


def candidate_name(key: tuple[int, str, bool]) -> str:
    """The texture pass's name of a (size, model, footprint) candidate, e.g. "32 box footprint"."""
    return f"{key[0]} {key[1]} {'footprint' if key[2] else 'centre'}"
