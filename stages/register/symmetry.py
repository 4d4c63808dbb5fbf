"""A symmetric layout's registrations that fit the sparse points equally well, told
apart by the object's silhouette in the photos and by the known lighting (shading
across the object, and how each surface point changes from photo to photo)."""

from __future__ import annotations

from typing import NamedTuple

import dataclasses
import logging
from pathlib import Path

import numpy as np

from core.camera import Camera, intrinsic_matrix
from core.capture import Capture
from core.errors import CaptureError, StageError

from .conf import Conf
from .edges import Photo, edge_offsets, edge_photos, edge_pixels, edge_samples, mesh_edges
from .search import Registration
from .similarity import Similarity, fit_residuals, similarity_icp
from .surfaces import Surfaces, read_mesh

log = logging.getLogger("pipeline.register")


def shading_fit(observed: np.ndarray, predictors: np.ndarray) -> float:
    """R^2 of the non-negative least-squares fit observed ~ predictors @ w + c, w >= 0:
    how much of the observed luminance's variation (N,) the predicted shading terms
    (N, P) explain. Their weights (an albedo, a specular share) and an offset c are
    free, so only the pattern of light across the pixels is compared (scipy nnls)."""
    from scipy.optimize import nnls

    y = observed - observed.mean()
    syy = float(y @ y)
    if syy <= 0:
        return 0.0
    X = predictors - predictors.mean(axis=0)
    scale = np.maximum(np.linalg.norm(X, axis=0), 1e-300)
    w, residual = nnls(X / scale, y)
    return float(1.0 - residual ** 2 / syy)


class ObjectPixels(NamedTuple):
    """The object's pixels in the registered photos, every `stride`-th one, in the
    reconstruction's (mesh) frame: unit face normals (N, 3) facing the camera, unit ray
    directions from the camera (N, 3), the surface points hit (N, 3), the linear
    luminance observed (N,), the photo index (N,) and the surface spacing between
    neighbouring samples (N,: depth x stride / focal length)."""

    normals: np.ndarray
    rays: np.ndarray
    points: np.ndarray
    luminance: np.ndarray
    photo: np.ndarray
    spacing: np.ndarray


def object_pixels(recon, surfaces: Surfaces, images: dict[str, Photo], stride: int) -> ObjectPixels:
    """`ObjectPixels` of every registered view where the first hit is the object.
    `images` maps COLMAP image names to the linear photos (`register_photos`); invalid
    (masked) pixels are left out."""
    import open3d as o3d

    parts = []
    for index, img in enumerate(recon.images.values()):
        if not img.has_pose or img.name not in images:
            continue
        cam = recon.cameras[img.camera_id]
        pose = img.cam_from_world()
        camera = Camera("", cam.model.name, cam.width, cam.height, list(cam.params),
                        pose.rotation.matrix().tolist(), np.asarray(pose.translation).tolist())
        lum, mask = images[img.name].luminance()
        if lum.shape != (cam.height, cam.width):
            raise CaptureError(f"{images[img.name].path}: {lum.shape[1]}x{lum.shape[0]} but COLMAP's camera is "
                               f"{cam.width}x{cam.height}; re-run pose after linearize")
        rows, cols = np.mgrid[0:cam.height:stride, 0:cam.width:stride]
        origin, dirs = camera.pixel_rays(np.stack([cols + 0.5, rows + 0.5], axis=-1).reshape(-1, 2))
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=-1).astype(np.float32)
        hit = surfaces.scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        on_object = np.isin(hit["geometry_ids"].numpy(), surfaces.object_ids) & np.isfinite(t)
        n = hit["primitive_normals"].numpy().astype(np.float64)
        r, c = rows.ravel(), cols.ravel()
        keep = on_object & mask[r, c]
        # Faces seen from behind (inward normals in the scan) would flip the shading.
        n = n * np.sign(-np.einsum("ij,ij->i", n, dirs))[:, None]
        focal = float(np.mean(np.diag(intrinsic_matrix(camera.model, camera.params))[:2]))
        t = t[keep]
        parts.append((n[keep], dirs[keep], origin + t[:, None] * dirs[keep], lum[r, c][keep],
                      np.full(len(t), index), t * stride / focal))
    if not parts:
        empty = np.zeros((0, 3))
        return ObjectPixels(empty, empty, empty, np.zeros(0), np.zeros(0, dtype=int), np.zeros(0))
    return ObjectPixels(*(np.concatenate(column) for column in zip(*parts)))


def pixel_stride(pixels: int, budget: int) -> int:
    """The smallest stride s >= 2 whose grid of a photo of `pixels` pixels holds at most
    `budget` of them (about pixels / s^2)."""
    s = 2
    while pixels / (s * s) > budget:
        s += 1
    return s


def photometric_choice(candidates: list[Similarity], px: ObjectPixels, envmap: np.ndarray,
                       diffuse_order: int = 4, specular_order: int = 6) -> list[float]:
    """How well the known lighting explains the object's observed luminance, for each
    candidate registration: the R^2 of `shading_fit` with two shading terms, the
    irradiance E(n) (E_lm = A_l L_lm to `diffuse_order`, Ramamoorthi and Hanrahan 2001)
    and the radiance seen in the mirror direction through an SH low-pass of the map to
    `specular_order` (a glossy lobe about 180/6 = 30 degrees wide), both in Rec.709
    luminance. A glossy object can show mostly the bright ground it mirrors, which E
    alone would get backwards. It assumes one albedo over the object: an unknown texture
    is read as light (see `view_dependent_choice`).

    The object's pixels `px` are in the frame of candidates[0]; candidate k turns the world by
    G_k = R_k R_0^T, so its normals and mirror directions are G_k n and G_k r. Symmetric
    geometry gives every candidate the same pixels; only the light falls differently."""
    from core.reflect.irradiance import irradiance
    from core.reflect.sh import sh_evaluate, sh_project_latlong
    from core.linear import LUMA_709

    if len(px.luminance) < 100:
        return [0.0] * len(candidates)
    order = max(diffuse_order, specular_order)
    coeffs = (sh_project_latlong(envmap.astype(np.float64), order) @ LUMA_709)[:, None]
    mirror = px.rays - 2 * np.einsum("ij,ij->i", px.rays, px.normals)[:, None] * px.normals
    scores = []
    for cand in candidates:
        G = cand.R @ candidates[0].R.T
        diffuse = irradiance(coeffs[: (diffuse_order + 1) ** 2], px.normals @ G.T)[:, 0]
        specular = sh_evaluate(coeffs[: (specular_order + 1) ** 2], mirror @ G.T)[:, 0]
        scores.append(shading_fit(px.luminance, np.stack([diffuse, specular], axis=-1)))
    return scores


class ViewDependence(NamedTuple):
    """`view_dependent_choice`'s evidence: per candidate, the R^2 of the view-dependent
    light (`r2`) and the squared residual in each photo (`photo_rss`, candidates x
    photos); the SH order of the specular low-pass that explained most; the surface cells
    and photos used."""

    r2: list[float]
    photo_rss: np.ndarray
    specular_order: int
    cells: int
    photos: int


def view_dependent_choice(candidates: list[Similarity], px: ObjectPixels, envmap: np.ndarray,
                          specular_orders: tuple[int, ...] = (3, 6, 10), cell_spacings: float = 1.5,
                          trim_quantile: float = 0.7) -> ViewDependence:
    """How well the known lighting explains how each surface point's luminance changes
    from photo to photo, for each candidate registration. Whatever the albedo at a point,
    textured or not, it is the same in every photo, and so is the diffuse light on it
    (B = kd/pi E(n) + S(n, wo)): only the specular term changes with the view. The
    object's pixels are pooled into surface cells (cubes `cell_spacings` times the
    median sample spacing wide), averaged per cell and photo, and each cell's mean over
    photos is taken out; what is left is fitted by one non-negative weight times the
    same deviation of the radiance seen in the mirror direction (an SH low-pass of the
    map to each of `specular_orders`, lobes about 180/l degrees wide; the order that
    explains most is kept for all candidates).

    Cells whose variation over photos is in the top 1 - trim_quantile are left out:
    there a pose error of a pixel or two moves a texture edge or the silhouette, which
    changes the luminance far more than the light does (bench/README.md, "register's
    options"). The trim depends on the photos alone, so it is the same for every
    candidate. Frames as in `photometric_choice`."""
    from core.reflect.sh import sh_evaluate, sh_project_latlong
    from core.linear import LUMA_709

    n_photos = int(px.photo.max()) + 1 if len(px.photo) else 0
    if len(px.luminance) < 100:
        return ViewDependence([0.0] * len(candidates), np.zeros((len(candidates), n_photos)), 0, 0, 0)
    width = cell_spacings * float(np.median(px.spacing))
    _, cell = np.unique(np.floor(px.points / width).astype(np.int64), axis=0, return_inverse=True)
    # One value per (cell, photo): the mean of that photo's samples in the cell.
    _, pair = np.unique(cell.ravel() * n_photos + px.photo, return_inverse=True)
    pair = pair.ravel()
    per_pair = np.bincount(pair)
    pair_cell = np.zeros(len(per_pair), dtype=np.int64)
    pair_cell[pair] = cell.ravel()
    pair_photo = np.zeros(len(per_pair), dtype=np.int64)
    pair_photo[pair] = px.photo
    photos_per_cell = np.bincount(pair_cell)

    def deviation(values: np.ndarray) -> np.ndarray:
        """Per (cell, photo) mean of `values`, less its cell's mean over photos."""
        mean = np.bincount(pair, values) / per_pair
        return mean - (np.bincount(pair_cell, mean) / photos_per_cell)[pair_cell]

    y = deviation(px.luminance)
    spread = np.bincount(pair_cell, y * y) / np.maximum(photos_per_cell - 1, 1)
    multi = photos_per_cell >= 2
    if multi.sum() < 10:
        return ViewDependence([0.0] * len(candidates), np.zeros((len(candidates), n_photos)), 0, 0, 0)
    used_cells = multi & (spread <= np.quantile(spread[multi], trim_quantile))
    use = used_cells[pair_cell]
    y = y[use]
    syy = float(y @ y)
    mirror = px.rays - 2 * np.einsum("ij,ij->i", px.rays, px.normals)[:, None] * px.normals
    best = None
    for order in specular_orders:
        coeffs = (sh_project_latlong(envmap.astype(np.float64), order) @ LUMA_709)[:, None]
        r2, rss = [], []
        for cand in candidates:
            G = cand.R @ candidates[0].R.T
            x = deviation(sh_evaluate(coeffs, mirror @ G.T)[:, 0])[use]
            w = max(float(x @ y) / max(float(x @ x), 1e-300), 0.0)
            residual = y - w * x
            r2.append(1.0 - float(residual @ residual) / syy if syy > 0 else 0.0)
            rss.append(np.bincount(pair_photo[use], residual * residual, minlength=n_photos))
        if best is None or max(r2) > max(best.r2):
            best = ViewDependence(r2, np.array(rss), order, int(used_cells.sum()),
                                  int(len(np.unique(pair_photo[use]))))
    return best


def sign_test_p(wins: int, trials: int) -> float:
    """One-sided sign test: the chance of at least `wins` of `trials` fair coin flips."""
    from scipy.stats import binom

    return float(binom.sf(wins - 1, trials, 0.5)) if trials else 1.0


def known_envmap(capture: Capture, out_dir: Path) -> np.ndarray | None:
    """The capture's known lighting in the world frame and photo units (capture.toml
    [lighting] envmap, or the calib probe's map when it has been made), else None."""
    from core.reflect.latlong import load_envmap

    light = capture.conf.lighting
    if capture.envmap is not None:
        return load_envmap(capture.envmap, light.scale, light.rotation_deg)
    probe = Path(out_dir) / "calib" / "probe.exr"
    if capture.probe is not None and probe.is_file():
        return load_envmap(probe, light.scale, light.rotation_deg)
    return None


def silhouette_scores(candidates: list[Similarity], recon, surfaces: Surfaces, object_mesh: Path,
                      images: dict[str, Photo], max_views: int = 6, radius_px: float = 3.0) -> list[float]:
    """For each candidate registration, the fraction of the object's contour samples
    (`edge_samples`) that find a clear intensity step within radius_px of where the
    candidate puts them, over up to `max_views` registered photos (linear luminance,
    blurred by sigma = 1 px). An object that is not itself symmetric (an ellipsoid among
    six equal cards) shows its silhouette where one turn puts it and not the others."""
    import pycolmap

    edges = mesh_edges([read_mesh(object_mesh)])
    chosen = [img for img in recon.images.values() if img.has_pose and img.name in images]
    chosen = chosen[:: max(1, len(chosen) // max_views)][:max_views]
    photos = {img.name: edge_photos(images[img.name], 1.0)[0] for img in chosen}
    scores = []
    for cand in candidates:
        turned = pycolmap.Reconstruction(recon)
        turned.transform(pycolmap.Sim3d(cand.scale, pycolmap.Rotation3d(cand.R), cand.t))
        found, total = 0, 0
        for img in chosen:
            im = turned.image(img.image_id)
            cam = turned.cameras[im.camera_id]
            p = im.cam_from_world()
            camera = Camera("", cam.model.name, cam.width, cam.height, list(cam.params),
                            p.rotation.matrix().tolist(), np.asarray(p.translation).tolist())
            pts, direction, _, _ = edge_samples(edges, camera, surfaces, spacing_px=2.0, margin_px=radius_px + 2)
            if len(pts) == 0:
                continue
            uv, _, normal = edge_pixels(camera, pts, direction)
            offset, strength = edge_offsets(photos[img.name], uv, normal, radius_px + 1)
            ok = (np.abs(offset) <= radius_px) & (strength > 0.25 * np.median(strength))
            found += int(ok.sum())
            total += len(ok)
        scores.append(found / total if total else 0.0)
    return scores


def photometric_decision(candidates: list[Similarity], keep: list[int], px: ObjectPixels, envmap: np.ndarray,
                         capture: Capture, conf: Conf) -> tuple[int | None, dict]:
    """Which of the candidates `keep` (indices) the known lighting picks, by two tests.
    The shading test (`photometric_choice`) compares the light across the object; it
    assumes one albedo, so a declared texture ([material] textured = "true") skips it.
    The view test (`view_dependent_choice`) compares how each surface point changes from
    photo to photo, which no albedo pattern can imitate; it needs a glossy object.
    Each test alone is decisive or not:
    - shading: the best R^2 >= conf.min_photometric_r2 and ahead by conf.min_photometric_margin;
    - view: the best candidate leaves less residual than the next in so many photos that
      a one-sided sign test gives p <= conf.max_view_sign_p, and explains at least
      conf.min_view_r2 of the variation.
    Returns the chosen index (None when neither test decides, or when both decide and
    disagree) and the evidence for register.json, with a sentence `why`."""
    evidence: dict = {}
    picks, reasons = [], []
    if capture.conf.material.textured != "true":
        scores = photometric_choice(candidates, px, envmap)
        order = sorted(keep, key=lambda k: -scores[k])
        margin = scores[order[0]] - scores[order[1]]
        evidence.update(photometric_r2=[float(x) for x in scores], margin=float(margin))
        decisive = margin >= conf.min_photometric_margin and scores[order[0]] >= conf.min_photometric_r2
        if decisive:
            picks.append(order[0])
        reasons.append(f"shading R^2 {np.round(scores, 4).tolist()}, best margin {margin:.4f}"
                       + ("" if decisive else f"; needs a margin of {conf.min_photometric_margin} and "
                                              f"R^2 >= {conf.min_photometric_r2}"))
    else:
        reasons.append("the shading test is skipped for a declared texture")
    dep = view_dependent_choice(candidates, px, envmap)
    order = sorted(keep, key=lambda k: -dep.r2[k])
    first, second = dep.photo_rss[order[0]], dep.photo_rss[order[1]]
    seen = (first + second) > 0
    wins, trials = int((first < second)[seen].sum()), int(seen.sum())
    p = sign_test_p(wins, trials)
    evidence.update(view_dependent_r2=[float(x) for x in dep.r2], view_wins=wins, view_photos=trials,
                    view_sign_p=p, view_specular_order=dep.specular_order, view_cells=dep.cells)
    decisive = p <= conf.max_view_sign_p and dep.r2[order[0]] >= conf.min_view_r2
    if decisive:
        picks.append(order[0])
    reasons.append(f"view-dependent R^2 {np.round(dep.r2, 4).tolist()}, the best ahead in {wins} of {trials} "
                   f"photos, sign test p {p:.3g}" + ("" if decisive else f"; needs p <= {conf.max_view_sign_p} "
                                                                        f"and R^2 >= {conf.min_view_r2}"))
    why = "; ".join(reasons)
    evidence["why"] = why
    if not picks or len(set(picks)) > 1:
        if len(set(picks)) > 1:
            evidence["why"] = why + "; the two tests pick different turns"
        return None, evidence
    return picks[0], evidence


def resolve_symmetry(reg: Registration, recon, surfaces: Surfaces, images: dict[str, Photo], have_linear: bool,
                     capture: Capture, out_dir: Path, conf: Conf, points: np.ndarray,
                     views: np.ndarray) -> tuple[Registration, dict, list[str]]:
    """When symmetric alternatives fit the sparse points as well as `reg`'s similarity, pick one: first
    by the object's silhouette in the photos (`silhouette_scores`: those within
    conf.silhouette_margin of the best stay), then by the known lighting
    (`photometric_decision`); without known lighting (or linear photos), keep one and warn
    that the turn about the symmetry axis is not determined. `images` are
    `register_photos`'s (`have_linear`: the linear photos). Returns the registration
    with the chosen similarity and its fit, the ambiguity record and warnings; StageError when the lighting
    cannot separate the candidates either (or conf.on_ambiguity is "error")."""
    import pycolmap

    sim, alts = reg.similarity, reg.alternatives
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    # Every candidate refined alike on all points, so that none looks better for being
    # better converged (the best one was; its turns were only roughly).
    candidates = [sim] + [similarity_icp(points, surfaces, a.similarity, conf.icp_iterations, tau, 0.1 * size,
                                         views=views)[0] for a in alts]
    turns = [0.0] + [a.rotation_from_best_deg for a in alts]
    margin_m = conf.object_margin_fraction * size
    inliers = [fit_residuals(points, surfaces, c, tau, margin_m, views).inlier_fraction for c in candidates]
    record = {"candidates": len(candidates), "turns_deg": turns,
              "axes": [None] + [a.axis for a in alts], "inlier_fractions": inliers}
    what = (f"{len(candidates)} registrations related by turns of "
            f"{sorted({round(a.rotation_from_best_deg, 1) for a in alts})} deg fit the sparse points equally "
            f"well (inlier fractions {np.round(record['inlier_fractions'], 3).tolist()}): the object and context "
            f"are symmetric")
    envmap = known_envmap(capture, out_dir)
    # Refined alike, the candidates may no longer fit equally: those clearly worse go.
    keep = [k for k in range(len(candidates)) if inliers[k] >= (1 - conf.ambiguity_margin) * max(inliers)]
    if have_linear and len(keep) > 1:
        sil = silhouette_scores(candidates, recon, surfaces, capture.mesh, images, radius_px=conf.silhouette_radius_px)
        record["silhouette_agreement"] = [float(x) for x in sil]
        best_sil = max(sil[k] for k in keep)
        keep = [k for k in keep if sil[k] >= best_sil - conf.silhouette_margin]
        if len(keep) < len(candidates):
            log.info("registration: %s; the object's silhouette keeps %d of them (agreement %s)", what, len(keep),
                     np.round(sil, 3).tolist())
    if len(keep) == 1 or envmap is None or not have_linear:
        chosen_k = keep[0]
        record.update(chosen=int(chosen_k), resolved=len(keep) == 1)
        warnings = []
        if len(keep) > 1:
            why = "no known lighting" if envmap is None else "no linear photos"
            if conf.on_ambiguity == "error":
                raise StageError(f"registration is ambiguous: {what}, and {why} to tell them apart. Add context "
                                 f"geometry that breaks the symmetry, or give the poses in capture.toml [poses]")
            warnings.append(
                f"registration: {what}; {len(keep)} of them (turns {np.round([turns[k] for k in keep], 1).tolist()} "
                f"deg) also show the same silhouette, and with {why} the photos do not determine the turn (a gauge "
                f"freedom: estimated lighting is reported in this frame, turned by an unknown multiple of the "
                f"symmetry angle). One was picked; add asymmetric markers to fix it")
    else:
        view = pycolmap.Reconstruction(recon)
        view.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
        # Both tests read the same pixels: every photo read and ray-cast once.
        cam = next(iter(view.cameras.values()))
        px = object_pixels(view, surfaces, images, stride=pixel_stride(cam.width * cam.height,
                                                                        conf.photometric_pixels))
        chosen_k, evidence = photometric_decision(candidates, keep, px, envmap, capture, conf)
        record.update(evidence)
        if chosen_k is None:
            raise StageError(
                f"registration is ambiguous: {what}, and the known lighting does not separate them either "
                f"({evidence['why']}). Add context geometry that breaks the symmetry, or give the poses in "
                f"capture.toml [poses]")
        record.update(resolved=True, chosen=int(chosen_k))
        warnings = []
        log.info("registration: %s; the known lighting picks the turn of %.1f deg (%s)", what, turns[chosen_k],
                 evidence["why"])
    chosen = candidates[chosen_k]
    size = surfaces.object_size
    new_fit = fit_residuals(points, surfaces, chosen, conf.inlier_fraction_of_size * size,
                            conf.object_margin_fraction * size, views)
    return dataclasses.replace(reg, similarity=chosen, fit=new_fit), record, warnings
