"""Stage register: the similarity (scale, rotation, translation) that takes the COLMAP
model of stage pose into the scanned mesh's frame, found with no initial guess, then
every camera refined against the mesh.

1. Global alignment (search.py): the sparse points and uniform samples of the object
   and context surfaces (surfaces.py) are brought to a common size, and hypotheses come
   from an exhaustive rotation search on a distance grid and from FPFH features matched
   by RANSAC (Rusu et al., ICRA 2009; open3d).
2. Scaled point-to-plane ICP of each hypothesis against the mesh surfaces themselves
   (similarity.py), trimmed and robust, with the residual measured in SfM units so that
   shrinking the points onto one surface patch is never rewarded; the best hypothesis
   is chosen by its inlier fraction, and a fit whose residuals are too large, or whose
   object region does not lie on the object mesh (a wrong mesh), raises StageError.
3. Symmetric turns that fit as well are told apart by the silhouette and the known
   lighting (symmetry.py).
4. Pose refinement (refine.py): each camera fitted to the mesh edges in its photo
   (edges.py, edge_fit.py), then all together with COLMAP's feature tracks (joint.py),
   each step kept for a camera only where its own tracks agree (tracks.py); or the
   poses bundle-adjusted with the surface-snapped points held fixed.
5. OUT/cameras.json (every view, full-sensor pixels) and OUT/register/register.json.

Register works at the scale of COLMAP's copies (pose's max_image_size): the photos are
reduced by pose's factor f (block means) and the model taken to those pixels exactly
(core.copies), and back to the linear photos' pixels for cameras.json; its pixel options
and register.json's pixel numbers are in the copies' pixels (the linear photos' when
f = 1, as on photos up to max_image_size).

Given poses (capture.toml [poses] path) skip all of this: they are validated and
copied to OUT/cameras.json. Reading the COLMAP model, and its cameras as cameras.json
entries, is model.py's; the options are conf.py's."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path

from core.camera import load_cameras, save_cameras
from core.copies import rescale_reconstruction
from core.capture import Capture
from core.errors import CaptureError, StageError
from core.files import read_json
from core.stage import StageResult, fingerprint, up_to_date, write_record

from .conf import PRESETS, Conf, check_choices  # noqa: F401 (PRESETS: the stage interface, docs/DESIGN.md)
from .edges import register_photos
from .model import SfmViews, cameras_from_reconstruction, copy_scale, reliable_points  # noqa: F401 (SfmViews: tests)
from .refine import refine_poses, self_calibration_warning
from .search import register_points
from .similarity import fit_numbers, object_check_warnings, verify_fit
from .surfaces import load_surfaces
from .symmetry import resolve_symmetry

# The parts' names that other code and the tests reach through the stage's module.
from core.camera import Camera  # noqa: F401
from .conf import ON_AMBIGUITY, ON_FAILURE, POSE_REFINEMENTS  # noqa: F401
from .edge_fit import EdgeFit, edge_fit_refusal, orbit, refine_camera_multistart, refine_camera_to_edges  # noqa: F401
from .edges import EDGE_CLEARANCE_PX, MeshEdges, crowded_edges, edge_offsets, mesh_edges  # noqa: F401
from .joint import ParamLayout, joint_edge_adjustment, outline_weights  # noqa: F401
from .refine import centre_outliers, centre_residuals, refine_with_edges, refine_with_surface, umeyama  # noqa: F401
from .search import Alternative, Registration  # noqa: F401
from .similarity import Fit, IcpInfo, Similarity, fit_residuals, rotation_angle_deg, similarity_icp  # noqa: F401
from .surfaces import DistanceGrid, Surfaces, read_mesh, sample_surface  # noqa: F401
from .symmetry import (ObjectPixels, ViewDependence, object_pixels, photometric_choice,  # noqa: F401
                       photometric_decision, shading_fit, sign_test_p, view_dependent_choice)

log = logging.getLogger("pipeline.register")


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Register the pose stage's COLMAP model to the meshes; write OUT/cameras.json and
    OUT/register/register.json. The steps are the module docstring's."""
    import pycolmap

    out_dir = Path(out_dir)
    check_choices(conf)
    if capture.poses is not None:
        return given_poses(capture, out_dir)
    pose_json = out_dir / "pose" / "pose.json"
    sparse = out_dir / "pose" / "sparse"
    if not pose_json.is_file() or not (sparse / "images.bin").is_file():
        raise CaptureError(f"{pose_json}: missing; run the pose stage first (python -m pipeline pose)")
    record = out_dir / "register" / "register.json"
    inputs = [pose_json, sparse, capture.mesh, *capture.context]
    if capture.envmap is not None:
        inputs.append(capture.envmap)
    fp = fingerprint(conf, inputs, extra=dataclasses.asdict(capture.conf.lighting))
    if not force and (done := up_to_date(record, fp, out_dir)):
        return done
    t0 = time.perf_counter()
    pose = read_json(pose_json)
    recon = pycolmap.Reconstruction(str(sparse))
    # Register works in the pixels of COLMAP's copies (core.copies): its pixel options and
    # the SfM points' errors then mean what they mean on photos of that size.
    scale = copy_scale(pose)
    if scale != 1:
        rescale_reconstruction(recon, 1.0 / scale, (pose["camera"]["colmap_width"], pose["camera"]["colmap_height"]))
    photos, have_linear = register_photos(out_dir, pose, scale)
    points, views = reliable_points(recon, conf.min_track_length, conf.max_point_error_px)
    if len(points) < 10:
        raise StageError(f"{sparse}: only {len(points)} sparse points; too few to register to the mesh")
    surfaces = load_surfaces(capture.mesh, capture.context, conf.target_samples, conf.seed)
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size

    # 1-2. The similarity, with no initial guess, and its check against the surfaces.
    reg = register_points(points, surfaces, conf, views, SfmViews.of(recon))
    t_global = time.perf_counter() - t0
    posed = sum(im.has_pose for im in recon.images.values())
    warnings = verify_fit(reg.fit, size, conf, f"registration of {sparse} ({posed} of {len(capture.views)} photos "
                                               f"posed, {len(points)} of {len(recon.points3D)} sparse points seen in "
                                               f">= {conf.min_track_length} photos within {conf.max_point_error_px} "
                                               f"px) to {capture.mesh.name}", reg.object_in_view)
    object_points = reg.fit.object_region_points

    # 3. Symmetric registrations told apart.
    ambiguity = None
    if reg.alternatives:
        reg, ambiguity, more = resolve_symmetry(reg, recon, surfaces, photos, have_linear, capture, out_dir, conf,
                                                points, views)
        warnings += more
    t_symmetry = time.perf_counter() - t0 - t_global
    sim, fit = reg.similarity, reg.fit
    metrics = {
        "scale": sim.scale,
        "rms": fit.rms, "rms_fraction_of_size": fit.rms / size,
        "median_distance": fit.median,
        "inlier_fraction": fit.inlier_fraction, "inlier_distance": tau,
        "object_size": size,
        "object_region_points": fit.object_region_points,
        "object_inlier_fraction": fit.object_inlier_fraction,
        "inside_object_points": fit.inside_object_points,
        "context_plane_points": fit.context_plane_points,
        "symmetric_alternatives": len(reg.alternatives),
    }

    # 4. The poses refined in the mesh frame, and what no step could check.
    recon.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    refined, more = refine_poses(recon, surfaces, capture, pose, photos, conf, tau)
    metrics.update(refined)
    warnings += more
    warnings += object_check_warnings(object_points, metrics.get("contour_agreement", float("nan")), conf)
    if pose.get("camera", {}).get("source") == "self-calibrated":
        warnings.append(self_calibration_warning(metrics))

    # 5. cameras.json and the record.
    if scale != 1:
        rescale_reconstruction(recon, scale, (pose["camera"]["width"], pose["camera"]["height"]))
    cameras = cameras_from_reconstruction(recon, pose, capture)
    save_cameras(out_dir / "cameras.json", cameras)
    registered = sum(c.registered for c in cameras)
    result = StageResult(
        "register", outputs={"cameras": "cameras.json", "record": "register/register.json"},
        counts={"photos": len(cameras), "registered": registered, "points": len(points),
                "hypotheses": len(reg.hypotheses), "photo_reduction": scale},
        metrics={**metrics, "seconds": time.perf_counter() - t0, "seconds_global_and_icp": t_global,
                 "seconds_symmetry": t_symmetry},
        warnings=warnings,
    )
    log.info("registered to %s: %s", capture.mesh.name, fit_numbers(fit, size, tau))
    write_record(record, fp, result, similarity=sim.to_json(), hypotheses=reg.hypotheses,
                 alternatives=[a.to_json() for a in reg.alternatives], ambiguity=ambiguity,
                 conf=dataclasses.asdict(conf))
    return result


def given_poses(capture: Capture, out_dir: Path) -> StageResult:
    """Validate the capture's [poses] cameras.json against its views and copy it to OUT."""
    cams = load_cameras(capture.poses)
    by_photo = {c.photo: c for c in cams}
    missing = [v.photo for v in capture.views if v.photo not in by_photo]
    if missing:
        raise CaptureError(
            f"{capture.poses}: no camera for photo(s) {', '.join(missing[:5])}"
            f"{' ...' if len(missing) > 5 else ''}; give one entry per photo, with \"photo\" as the path "
            f"relative to the capture directory")
    for c in cams:
        if c.width <= 0 or c.height <= 0:
            raise CaptureError(f"{capture.poses}: camera for {c.photo} has a non-positive image size")
    ordered = [by_photo[v.photo] for v in capture.views]
    save_cameras(Path(out_dir) / "cameras.json", ordered)
    return StageResult("register", outputs={"cameras": "cameras.json"},
                       counts={"photos": len(ordered), "registered": sum(c.registered for c in ordered)},
                       metrics={"given_poses": str(capture.poses)})
