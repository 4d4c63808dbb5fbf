"""Step 3 of the stage: the poses refined in the mesh frame, by the surface-held
bundle adjustment (pycolmap) or by the edge fits and the joint adjustment, each
refinement kept for a camera only where its own feature tracks agree, and the checks
that refuse the registration as a whole."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from core.camera import Camera, intrinsic_matrix
from core.capture import Capture
from core.errors import StageError
from core.stage import progress

from .conf import Conf
from .edge_fit import edge_fit_refusal, refine_camera_multistart, refine_camera_to_edges
from .edges import MeshEdges, Photo, edge_photos, mesh_edges
from .joint import PRINCIPAL_POINT, joint_edge_adjustment
from .model import camera_tracks, camera_tracks_of
from .similarity import rotation_angle_deg
from .surfaces import Surfaces, read_mesh
from .tracks import feature_outliers, held_out_track_px, track_px

log = logging.getLogger("pipeline.register")


def refine_poses(recon, surfaces: Surfaces, capture: Capture, pose: dict, photos: dict[str, Photo], conf: Conf,
                 inlier_distance: float) -> tuple[dict, list[str]]:
    """Step 3 on a reconstruction already in the mesh frame, as conf.pose_refinement says:
    `refine_with_edges` on `photos` (`register_photos`), `refine_with_surface`, or nothing.
    The shared intrinsics are refined too where pose.json says pose did not hold them.
    Returns the metrics and warnings; modifies `recon` in place."""
    refine_intrinsics = bool(pose.get("camera", {}).get("refine", False))
    if conf.pose_refinement == "surface":
        return refine_with_surface(recon, surfaces, inlier_distance, refine_intrinsics), []
    if conf.pose_refinement == "edges":
        return refine_with_edges(recon, surfaces, capture, photos, conf, refine_intrinsics)
    return {}, []


def refine_with_surface(reconstruction, surfaces: Surfaces, inlier_distance: float,
                        refine_intrinsics: bool) -> dict:
    """Bundle-adjust the camera poses of a reconstruction already in the mesh frame, with
    its inlier points moved to their closest surface points and held constant; the
    outliers stay free. Modifies `reconstruction` in place; returns the reprojection
    error before and after (px)."""
    import pycolmap

    ids = np.array(list(reconstruction.point3D_ids()), dtype=np.int64)
    xyz = np.array([reconstruction.point3D(int(i)).xyz for i in ids])
    q, _, _ = surfaces.closest(xyz)
    inlier = np.linalg.norm(xyz - q, axis=-1) < inlier_distance
    before = float(reconstruction.compute_mean_reprojection_error())
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    for cam_id in reconstruction.cameras:
        if not refine_intrinsics:
            config.set_constant_cam_intrinsics(cam_id)
    for pid, point, ok in zip(ids, q, inlier):
        if ok:
            reconstruction.point3D(int(pid)).xyz = point
            config.add_constant_point(int(pid))
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_intrinsics
    options.refine_principal_point = False
    options.refine_extra_params = refine_intrinsics
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, reconstruction)
    adjuster.solve()
    reconstruction.update_point_3d_errors()
    after = float(reconstruction.compute_mean_reprojection_error())
    return {"reprojection_px_before": before, "reprojection_px_after": after,
            "constant_points": int(inlier.sum())}


@dataclass
class CameraFit:
    """One registered camera through the edge refinement: its COLMAP image, its SfM pose
    in the mesh frame, its current pose, its photo for the edge searches, whether its
    edges count in the joint adjustment, its feature tracks' median at the SfM pose
    (pixels), and why its first edge fit was refused."""

    img: object
    sfm: Camera
    pose: Camera
    image: np.ndarray
    edges: bool
    sfm_px: float
    refused: str | None = None
    """Why its first edge fit was not used, if it was not."""


def refine_with_edges(recon, surfaces: Surfaces, capture: Capture, images: dict[str, Photo],
                      conf: Conf, refine_intrinsics: bool = False) -> tuple[dict, list[str]]:
    """`refine_camera_to_edges` for every registered image of a reconstruction already in
    the mesh frame, then the joint adjustment, each step kept for a camera only where
    the camera's own feature tracks (the SfM model: independent of the edges) agree.
    `images` maps COLMAP image names to photos (`register_photos`): linear/<view>.exr
    (linear luminance, where a pixel-integrated step has its steepest point on the edge
    itself; reduced to the model's pixels) or pose's 8-bit PNGs when linearize has not
    run; blurred by conf.edge_blur_px so the step search sees a smooth profile.

    - A camera whose edge fit fails or is refused (`edge_fit_refusal`) keeps its SfM
      pose and joins the joint adjustment with its feature tracks alone, with a warning.
    - After the joint adjustment a camera whose tracks disagree with its pose
      (`feature_outliers`) is fitted again from its SfM pose with a smoother coarse
      search; if it still disagrees, it is adjusted by its tracks alone; if even that
      disagrees, it is left unregistered, with a warning naming the photo and numbers.
    - Self-calibrated intrinsics are kept only when they move the principal point and
      focal length by at most conf.max_intrinsics_change of the image size and focal
      length and leave no camera in disagreement; else the adjustment is redone with the
      intrinsics fixed, with a warning.
    - When fewer than conf.min_edge_fraction of the cameras keep a pose fitted to the
      meshes' edges, the registration does not hold: StageError with the numbers, or
      with conf.on_failure = "similarity" the SfM poses under the similarity, warned.

    With `refine_intrinsics` (and conf.joint_intrinsics) the joint adjustment refines the
    shared camera too. Modifies `recon` in place."""
    import pycolmap

    edges = mesh_edges([read_mesh(capture.mesh)] + [read_mesh(p) for p in capture.context])
    tracks_of = camera_tracks(recon)
    fits: list[CameraFit] = []
    before, after, warnings, agreement, edge_turns = [], [], [], [], []
    restarted = 0
    posed = sorted((i for i in recon.images.values() if i.has_pose), key=lambda i: i.name)
    for img in progress(posed, "register: edge fits", unit="photo"):
        image, coarse = edge_photos(images[img.name], conf.edge_blur_px, conf.edge_coarse_blur_px)
        cam = recon.cameras[img.camera_id]
        pose = img.cam_from_world()
        camera = Camera(img.name, cam.model.name, cam.width, cam.height, list(cam.params),
                        pose.rotation.matrix().tolist(), np.asarray(pose.translation).tolist())
        sfm_px = track_px(camera, *tracks_of[img.image_id])
        new, info = refine_camera_multistart(camera, image, edges, surfaces, conf, coarse)
        restarted += info.restarted
        why = edge_fit_refusal(camera, new, info, sfm_px, track_px(new, *tracks_of[img.image_id]), conf)
        if why is None:
            if info.contour_agreement is not None:
                agreement.append(info.contour_agreement)
            before.append(info.rms_px_before)
            after.append(info.rms_px_after)
            edge_turns.append(rotation_angle_deg(new.rotation, camera.rotation))
        fits.append(CameraFit(img, camera, new if why is None else camera, image, why is None, sfm_px, why))
    if agreement and np.median(agreement) < conf.min_contour_agreement:
        raise StageError(
            f"registration: the object's silhouette in the photos does not match {capture.mesh}: after fitting "
            f"each camera to the meshes' edges, only a median {np.median(agreement):.2f} of the contour samples "
            f"find an intensity edge within {conf.edge_fine_px} px (need {conf.min_contour_agreement}; per photo "
            f"{np.round(agreement, 2).tolist()}). Is it the mesh of the object photographed?")
    joint = {}
    if conf.joint_adjustment and len(fits) >= 2 and any(f.edges for f in fits):
        joint, more = adjust_jointly(fits, recon, edges, surfaces, conf,
                                     refine_intrinsics and conf.joint_intrinsics)
        warnings += more
    for f in fits:
        if f.refused is not None and f.img.has_pose:
            then = ("fitted again from the pose its feature tracks give, and kept" if f.edges else
                    "it keeps the pose its feature tracks give (COLMAP's tracks alone: a few tenths of a degree)")
            warnings.append(f"edge fit of {f.img.name} not used: {f.refused}; {then}")
    check_edge_support(fits, recon, conf, warnings)
    moved_deg = []
    for f in fits:
        if f.img.has_pose:
            moved_deg.append(rotation_angle_deg(f.pose.rotation, f.sfm.rotation))
            f.img.frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(f.pose.rotation), f.pose.translation)
    metrics = {"edge_refined": sum(f.edges for f in fits), "edge_track_only": sum(not f.edges for f in fits),
               "edge_restarts_kept": restarted,
               "contour_agreement": float(np.median(agreement)) if agreement else float("nan"),
               "edge_rms_px_before": float(np.median(before)) if before else float("nan"),
               "edge_rms_px_after": float(np.median(after)) if after else float("nan"),
               "edge_rotation_change_deg_max": float(max(edge_turns)) if edge_turns else 0.0,
               "rotation_change_from_sfm_deg_max": float(max(moved_deg)) if moved_deg else 0.0,
               "sfm_feature_px_median": float(np.nanmedian([f.sfm_px for f in fits])) if fits else float("nan")}
    metrics.update({f"joint_{k}": v for k, v in joint.items()})
    return metrics, warnings


def adjust_jointly(fits: list[CameraFit], recon, edges: MeshEdges, surfaces: Surfaces, conf: Conf,
                   refine_intrinsics: bool) -> tuple[dict, list[str]]:
    """The joint adjustment of `refine_with_edges` (see there for the checks): updates each
    fit's pose and edge flag, deregisters the cameras that end in disagreement with their
    own tracks, and sets the shared intrinsics in `recon` when they were refined and kept.
    Returns the adjustment's record and warnings."""
    index = {f.img.image_id: k for k, f in enumerate(fits)}
    tracks = []
    for p in recon.points3D.values():
        els = [e for e in p.track.elements if e.image_id in index]
        if len(els) < 2 or p.error > conf.max_point_error_px:
            continue
        cams = np.array([index[e.image_id] for e in els])
        uv = np.array([recon.image(e.image_id).points2D[e.point2D_idx].xy for e in els])
        tracks.append((np.asarray(p.xyz), cams, uv))
    # Only tracks whose point lies on a mesh (within the registration's inlier distance)
    # tie the cameras: a glossy object's reflections and a homography-guided match off
    # every card triangulate where no surface is, and their tracks pull the poses
    # (bench/README.md, "pose").
    off_surface = 0
    if tracks:
        xyz = np.array([t[0] for t in tracks])
        q, _, _ = surfaces.closest(xyz)
        near = np.linalg.norm(xyz - q, axis=-1) < conf.inlier_fraction_of_size * surfaces.object_size
        off_surface = int(np.sum(~near))
        tracks = [t for t, k in zip(tracks, near) if k]
    names = [f.img.name for f in fits]
    sfm_px = [f.sfm_px for f in fits]
    warnings = []

    def adjust(starts, with_intrinsics):
        try:
            out, info = joint_edge_adjustment(starts, [f.image for f in fits], edges, surfaces, tracks,
                                              rounds=conf.joint_rounds, edge_sigma_px=conf.joint_edge_sigma_px,
                                              feature_sigma_px=conf.joint_feature_sigma_px,
                                              refine_intrinsics=with_intrinsics,
                                              edge_cameras=[f.edges for f in fits])
            info["held_out_px_per_camera"] = held_out_track_px(out, tracks)
            return out, info
        except (np.linalg.LinAlgError, ValueError) as exc:
            # A numerical failure of the adjustment is a refusal of its result, never a
            # traceback: the poses stay as they were, and the stage's checks decide.
            warnings.append(f"the joint adjustment failed ({type(exc).__name__}: {exc}); the per-camera poses "
                            f"are kept without it")
            return list(starts), {"failed": f"{type(exc).__name__}: {exc}"}

    adjusted, joint = adjust([f.pose for f in fits], refine_intrinsics)
    if refine_intrinsics and "intrinsics_after" in joint:
        why = intrinsics_refusal(joint, fits[0].sfm, conf) or (
            f"{len(feature_outliers(joint, sfm_px, conf))} camera(s) then disagree with their own feature tracks"
            if feature_outliers(joint, sfm_px, conf) else None)
        if why:
            warnings.append(f"the self-calibrated intrinsics refined against the mesh were not kept: {why}; "
                            f"the poses are adjusted with COLMAP's intrinsics")
            adjusted, joint = adjust([f.pose for f in fits], False)
            joint["intrinsics_refused"] = why
    intrinsics = "intrinsics_after" in joint
    size = surfaces.object_size
    sfm = [f.sfm for f in fits]

    def disagreeing(poses, joint):
        return sorted(set(feature_outliers(joint, sfm_px, conf)) | set(centre_outliers(poses, sfm, size, conf)))

    bad = disagreeing(adjusted, joint)
    if bad:
        # A camera whose own tracks disagree with its pose was fitted to the wrong edges:
        # it is held by its tracks alone from its SfM pose (and resected against the
        # points the other cameras place), then fitted to the edges again below. (The
        # joint adjustment alone, whose edge search reaches 2 px, hardly moves it.)
        log.info("registration: the poses of %s disagree with their feature tracks after the edge fits; "
                 "adjusting them by their tracks alone", ", ".join(names[k] for k in bad))
        starts = list(adjusted)
        for k in bad:
            starts[k], fits[k].edges = fits[k].sfm, False
        adjusted, joint = adjust(starts, intrinsics)
    disagreed = [names[k] for k in bad]
    retry = [k for k, f in enumerate(fits) if not f.edges]
    if retry and any(f.edges for f in fits):
        # The pose its tracks give a camera (within a few tenths of a degree: COLMAP's
        # tracks are biased at the half-pixel level) is a closer start for its edge fit than
        # its SfM pose: fitted again from there with the restarts' short search radius.
        starts, refitted = list(adjusted), []
        for k in retry:
            f = fits[k]
            new, info = refine_camera_to_edges(adjusted[k], f.image, edges, surfaces, conf.edge_iterations,
                                               conf.edge_restart_radius_px, conf.edge_fine_px)
            xyz, uv = camera_tracks_of(recon, f.img)
            if edge_fit_refusal(f.sfm, new, info, f.sfm_px, track_px(new, xyz, uv), conf) is None:
                starts[k], f.edges = new, True
                refitted.append(names[k])
        if refitted:
            adjusted, joint = adjust(starts, intrinsics)
            joint["refitted"] = refitted
            bad = disagreeing(adjusted, joint)
            if bad:
                for k in bad:
                    starts[k], fits[k].edges = fits[k].sfm, False
                adjusted, joint = adjust(starts, intrinsics)
                joint["refitted"] = [n for n in refitted if n not in {names[k] for k in bad}]
    bad = disagreeing(adjusted, joint)
    if disagreed:
        joint["disagreed"] = disagreed
    joint["tracks_off_surface"] = off_surface
    per_camera = joint.get("feature_px_median_per_camera", [float("nan")] * len(fits))
    for k in bad:
        warnings.append(
            f"{names[k]} left unregistered: its pose disagrees with its own feature tracks (median reprojection "
            f"{per_camera[k]:.2f} px, against {fits[k].sfm_px:.2f} px at its SfM pose and a median "
            f"{np.nanmedian(per_camera):.2f} px over the photos), fitted to the meshes' edges or held by its tracks "
            f"alone; it sees the edges of something else (or the mesh is wrong there)")
        recon.deregister_frame(fits[k].img.frame_id)
    for k, f in enumerate(fits):
        f.pose = adjusted[k]
    if "intrinsics_after" in joint:
        for cam_id in {f.img.camera_id for k, f in enumerate(fits) if k not in bad}:
            recon.cameras[cam_id].params = np.asarray(joint["intrinsics_after"], np.float64)
    return joint, warnings


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (scale, R (3, 3), t (3,)) of least squares dst ~ scale R src + t for
    points src, dst (N, 3), N >= 3 not collinear (Umeyama 1991, eqs. 40-42)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    var = float(np.mean(np.sum(a * a, axis=1)))
    scale = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    return scale, R, mu_d - scale * R @ mu_s


def centre_residuals(poses: list[Camera], sfm: list[Camera]) -> np.ndarray:
    """Per camera, how far (mesh units) its centre in `poses` lies from where the common
    similarity of all the cameras' moves carries its SfM centre. The refinements correct
    the SfM model's similarity onto the mesh, which moves every camera together; what one
    camera moves beyond that is its own. The similarity is fitted (Umeyama) to the cameras
    whose residual is within three times the median, twice, so that the cameras moved on
    their own do not bend it. With fewer than four cameras, or all on a line, the plain moves."""
    new = np.array([p.centre for p in poses], np.float64)
    old = np.array([q.centre for q in sfm], np.float64)
    moves = np.linalg.norm(new - old, axis=-1)
    if len(poses) < 4 or np.linalg.matrix_rank(old - old.mean(axis=0), tol=1e-9 * max(np.ptp(old), 1e-30)) < 2:
        return moves
    use = np.ones(len(poses), bool)
    for _ in range(3):
        scale, R, t = umeyama(old[use], new[use])
        residual = np.linalg.norm(scale * old @ R.T + t - new, axis=-1)
        keep = residual <= 3.0 * np.median(residual) + 1e-12 * np.max(np.abs(new))
        if keep.sum() < 4 or np.array_equal(keep, use):
            break
        use = keep
    return residual


def centre_outliers(poses: list[Camera], sfm: list[Camera], size: float, conf: Conf) -> list[int]:
    """Cameras (indices) that moved from their SfM centres on their own (`centre_residuals`,
    as a fraction of the object size `size`) further than the others allow: by more than
    conf.max_centre_move_ratio times the cameras' median and more than
    conf.min_centre_move_fraction, or by more than conf.max_centre_move_fraction whatever
    the others did. An SfM model fixes where its cameras stand far better than where they
    look (a turn about the object and the shift that keeps it in place trade off in one
    view), so a camera turned into a wrong basin of its edge fit about the object shows
    here first, where its tracks and edges do not tell (bench/README.md,
    "register: refusals")."""
    moves = centre_residuals(poses, sfm) / size
    if len(moves) == 0:
        return []
    limit = max(conf.max_centre_move_ratio * float(np.median(moves)), conf.min_centre_move_fraction)
    out = [int(k) for k in np.flatnonzero((moves > limit) | (moves > conf.max_centre_move_fraction))]
    log.debug("registration: centre moves beyond the common similarity (fraction of the object size): %s",
              np.round(moves, 4).tolist())
    return out


def intrinsics_refusal(joint: dict, camera: Camera, conf: Conf) -> str | None:
    """Why intrinsics refined by the joint adjustment may not be kept (None: they may): the
    principal point moved by more than conf.max_intrinsics_change of the image diagonal,
    or the focal length by more than that fraction of itself."""
    model, before, after = joint["model"], joint["intrinsics_before"], joint["intrinsics_after"]
    if not np.all(np.isfinite(after)):
        return "they are not finite"
    if model in PRINCIPAL_POINT:
        i, j = PRINCIPAL_POINT[model]
        shift = float(np.hypot(after[i] - before[i], after[j] - before[j]))
        diagonal = float(np.hypot(camera.width, camera.height))
        if shift > conf.max_intrinsics_change * diagonal:
            return (f"the principal point moved {shift:.1f} px ({100 * shift / diagonal:.1f} % of the image diagonal; "
                    f"at most {100 * conf.max_intrinsics_change:g} %)")
    f0, f1 = intrinsic_matrix(model, before)[0, 0], intrinsic_matrix(model, after)[0, 0]
    if abs(f1 - f0) > conf.max_intrinsics_change * f0:
        return f"the focal length moved from {f0:.1f} to {f1:.1f} px (at most {100 * conf.max_intrinsics_change:g} %)"
    return None


def check_edge_support(fits: list[CameraFit], recon, conf: Conf, warnings: list[str]) -> None:
    """The registration as a whole: when fewer than conf.min_edge_fraction of the posed
    cameras keep a pose fitted to the meshes' edges, the SfM poses under the similarity
    are all there is, which is not a registration to the mesh (StageError with the
    numbers), unless conf.on_failure = "similarity": then every camera gets its SfM pose
    back, with a warning."""
    posed = [f for f in fits if f.img.has_pose]
    supported = sum(f.edges for f in posed)
    if not posed or supported >= conf.min_edge_fraction * len(posed):
        return
    refused = [w for w in warnings if w.startswith("edge fit of")]
    numbers = (f"{supported} of {len(posed)} posed photos kept a pose fitted to the meshes' edges (need "
               f"{conf.min_edge_fraction:.0%})")
    if conf.on_failure == "similarity":
        for f in fits:
            f.pose, f.edges = f.sfm, False
        warnings.append(f"registration fell back to the SfM poses under the similarity alone: {numbers}. Their "
                        f"accuracy is the SfM model's, not the mesh's (typically a degree): check the results")
        return
    raise StageError(
        f"registration does not hold: {numbers}. The similarity from the SfM model to the mesh was found, but the "
        f"photos' edges do not confirm the poses. Likely causes: the context meshes ([object] context) are not where "
        f"the props were, or not the props photographed; or the photos are too blurred or too dark for their "
        f"outlines. First refusals: {'; '.join(refused[:3]) or 'none'}. To accept the SfM poses as they are, run "
        f"with --set register.on_failure=similarity")


def self_calibration_warning(metrics: dict) -> str:
    """What a self-calibrated camera costs the poses, with this capture's own numbers when
    the joint adjustment measured them (`joint_intrinsics_se`)."""
    text = ("the camera was self-calibrated (no calib/charuco and no [camera] intrinsics): its principal point "
            "trades off against a common pitch and yaw of every camera, which only the photos' perspective tells "
            "apart")
    after, se = metrics.get("joint_intrinsics_after"), metrics.get("joint_intrinsics_se")
    model = metrics.get("joint_model")
    if after and se and model in PRINCIPAL_POINT:
        i, j = PRINCIPAL_POINT[model]
        fx, fy = intrinsic_matrix(model, after)[[0, 1], [0, 1]]
        turn = float(np.degrees(np.hypot(se[i] / fx, se[j] / fy)))
        text += (f". The joint adjustment put it at ({after[i]:.1f}, {after[j]:.1f}) +- ({se[i]:.1f}, {se[j]:.1f}) "
                 f"px (standard errors with the photos as clusters), so every camera's turn carries a shared "
                 f"uncertainty of about {turn:.2f} deg (one SE), and the focal length {after[0]:.1f} +- {se[0]:.1f} "
                 f"px")
    return text + ". Calibrate the camera (calib/charuco) for better poses"
