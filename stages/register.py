"""Stage register: the similarity (scale, rotation, translation) that takes the COLMAP
model of stage pose into the scanned mesh's frame, found with no initial guess.

1. Global alignment: the sparse points and uniform samples of the object and context
   surfaces are brought to a common size (a robust radius ratio, over a grid of scale
   factors), matched by FPFH features with RANSAC (Rusu et al., ICRA 2009; open3d),
   and each hypothesis is refined by step 2.
2. Scaled point-to-plane ICP against the mesh surfaces themselves (open3d
   RaycastingScene closest points), trimmed and robust, with the residual measured in
   SfM units so that shrinking the points onto one surface patch is never rewarded.
3. Pose refinement: the sparse points that fit are snapped onto the surface and held
   fixed in a bundle adjustment of the camera poses (pycolmap), so that every camera
   agrees with the mesh and not only with the SfM cloud.

The best hypothesis is chosen by its inlier fraction. A fit whose residuals are too
large, or whose object region does not lie on the object mesh (a wrong mesh), raises
StageError with the numbers. Given poses (capture.toml [poses] path) skip all of this:
they are validated and copied to OUT/cameras.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Camera, check_model, load_cameras, save_cameras
from pipeline.capture import Capture, load_capture
from pipeline.errors import CaptureError, StageError
from pipeline.files import read_json, write_json
from pipeline.stage import StageResult, fingerprint, up_to_date, write_record

log = logging.getLogger("pipeline.register")


@dataclass(frozen=True)
class Conf:
    """Options of the register stage."""

    scale_factors: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    """Multiples of the robust radius ratio tried as initial scales: the sparse points
    cover only the textured, visible parts of the surfaces, so their radius is a biased
    guess of the mesh's."""
    target_samples: int = 20000
    """Uniform area samples of the object and context surfaces for the global step."""
    voxel_fraction: float = 0.03
    """FPFH voxel size, as a fraction of the scene's (object and context) bounding-box diagonal."""
    ransac_iterations: int = 200000
    """RANSAC trials per scale hypothesis (open3d stops earlier at 0.999 confidence)."""
    icp_iterations: int = 60
    """Gauss-Newton iterations of the scaled ICP per hypothesis."""
    inlier_fraction_of_size: float = 0.01
    """A point is an inlier within this distance of a surface, as a fraction of the object size."""
    min_inlier_fraction: float = 0.5
    """Refuse the registration below this fraction of sparse points on a surface."""
    max_rms_fraction: float = 0.004
    """Refuse the registration when the inliers' RMS distance exceeds this fraction of the object size."""
    min_object_points: int = 30
    """Check the object mesh on its own only when at least this many points lie in its region."""
    min_object_inlier_fraction: float = 0.5
    """Refuse when fewer of the points in the object's region (not on the context) lie on the object."""
    object_margin_fraction: float = 0.1
    """The object's region: its bounding box grown by this fraction of the object size."""
    refine_poses: bool = True
    """Step 3: bundle-adjust the camera poses with the surface-snapped points held fixed."""
    seed: int = 0
    """Seed of the surface sampling and of RANSAC (deterministic runs)."""


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(scale_factors=(0.71, 1.0, 1.41), target_samples=10000, ransac_iterations=50000),
    "no_refine": Conf(refine_poses=False),
}


# ---------------------------------------------------------------------------------------
# Surfaces
# ---------------------------------------------------------------------------------------


@dataclass
class Surfaces:
    """The object and context meshes as one ray-casting scene, with uniform samples."""

    scene: object
    """open3d.t.geometry.RaycastingScene over every mesh."""
    object_ids: tuple[int, ...]
    """Geometry ids of the object mesh in `scene` (the rest are context)."""
    samples: np.ndarray
    """(M, 3) uniform area samples of every surface, mesh units."""
    sample_normals: np.ndarray
    """(M, 3) unit face normals at the samples."""
    object_bounds: np.ndarray
    """(2, 3) min and max corner of the object mesh's bounding box."""

    @property
    def object_size(self) -> float:
        """The object's bounding-box diagonal (CAPTURE.md / truth `object_size`)."""
        return float(np.linalg.norm(self.object_bounds[1] - self.object_bounds[0]))

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (N, 3) -> closest surface points (N, 3), their unit face normals (N, 3)
        and geometry ids (N,)."""
        import open3d as o3d

        ans = self.scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        q = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
        return q, n, ans["geometry_ids"].numpy().astype(np.int64)


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A PLY/OBJ mesh -> vertices (V, 3) float64 and triangles (F, 3) int64; CaptureError
    when it cannot be read or has no triangles."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int64)
    if len(vertices) == 0 or len(triangles) == 0:
        raise CaptureError(f"{path}: no triangles could be read; give a triangle mesh (PLY or OBJ)")
    if not np.all(np.isfinite(vertices)):
        raise CaptureError(f"{path}: the mesh has non-finite vertex coordinates; fix the scan")
    return vertices, triangles


def sample_surface(vertices: np.ndarray, triangles: np.ndarray, count: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Uniform area samples of a triangle mesh: points (count, 3) and unit face normals (count, 3).

    Triangles are drawn with probability proportional to area, then a uniform point by
    the square-root barycentric map (Osada et al., "Shape distributions", 2002, eq. 1).
    """
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=-1)
    if area.sum() <= 0:
        raise ValueError("mesh has zero surface area")
    face = rng.choice(len(triangles), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s1 = np.sqrt(r1)
    w = np.stack([1 - s1, s1 * (1 - r2), s1 * r2], axis=-1)
    points = w[:, :1] * a[face] + w[:, 1:2] * b[face] + w[:, 2:] * c[face]
    normals = cross[face] / np.maximum(2 * area[face, None], 1e-30)
    return points, normals


def load_surfaces(object_mesh: Path, context: tuple[Path, ...] = (), samples: int = 20000,
                  seed: int = 0) -> Surfaces:
    """Build the ray-casting scene of the object and context meshes, and their samples."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    scene = o3d.t.geometry.RaycastingScene()
    meshes = [read_mesh(object_mesh)] + [read_mesh(p) for p in context]
    ids = []
    for vertices, triangles in meshes:
        ids.append(scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                       o3d.core.Tensor(triangles.astype(np.uint32))))
    areas = np.array([_area(v, f) for v, f in meshes])
    counts = np.maximum(1, np.round(samples * areas / areas.sum()).astype(int))
    pts, nrm = zip(*(sample_surface(v, f, int(n), rng) for (v, f), n in zip(meshes, counts)))
    obj_v = meshes[0][0]
    return Surfaces(scene, (int(ids[0]),), np.concatenate(pts), np.concatenate(nrm),
                    np.stack([obj_v.min(0), obj_v.max(0)]))


def _area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1).sum())


# ---------------------------------------------------------------------------------------
# Similarity transforms
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Similarity:
    """x_mesh = scale * R @ x_sfm + t."""

    scale: float
    R: np.ndarray
    """(3, 3) rotation."""
    t: np.ndarray
    """(3,) translation, mesh units."""

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) in the SfM frame -> mesh frame."""
        return self.scale * points @ self.R.T + self.t

    def camera(self, R_cam: np.ndarray, t_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """An SfM world-to-camera pose (R, t) -> the same camera's world-to-camera pose in
        the mesh frame. The camera frame is rescaled with the world, which leaves its
        projection unchanged: x_cam' = R_cam R^T x_mesh + (s t_cam - R_cam R^T t)."""
        R_new = R_cam @ self.R.T
        return R_new, self.scale * t_cam - R_new @ self.t

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.tolist(), "t": self.t.tolist()}


def similarity_icp(points: np.ndarray, surfaces: Surfaces, init: Similarity, iterations: int,
                   inlier_distance: float, max_distance: float) -> tuple[Similarity, dict]:
    """Scaled point-to-plane ICP of SfM points (N, 3) onto the surfaces, from `init`.

    Each Gauss-Newton step minimises sum_i w_i (n_i . (x_i - q_i) / s)^2, with x_i the
    transformed point, q_i its closest surface point and n_i the face normal there
    (point-to-plane: Chen and Medioni 1992; the scale as a seventh parameter with the
    residual in SfM units, so shrinking the cloud does not shrink the cost). Points
    farther than the gate tau are left out; tau falls from `max_distance` to three
    robust standard deviations of the distances, but not below `inlier_distance`.
    The linearised residual of the update x' = c + e^sigma Rot(omega)(x - c) + dt about
    the target centroid c is [n.(x - q) + sigma n.(q - c) + omega.((x - c) x n) + n.dt] / s.
    """
    from scipy.spatial.transform import Rotation

    s, R, t = float(init.scale), np.array(init.R, dtype=np.float64), np.array(init.t, dtype=np.float64)
    c = surfaces.samples.mean(axis=0)
    tau = max_distance
    info = {"iterations": 0, "converged": False}
    for it in range(iterations):
        x = s * points @ R.T + t
        q, n, _ = surfaces.closest(x)
        dist = np.linalg.norm(x - q, axis=-1)
        med = np.median(dist)
        tau = float(np.clip(3.0 * 1.4826 * med, inlier_distance, tau))
        keep = dist < tau
        if keep.sum() < 7:
            break
        xc, qc, nk = x[keep] - c, q[keep] - c, n[keep]
        r = np.einsum("ij,ij->i", nk, x[keep] - q[keep])
        J = np.concatenate([np.einsum("ij,ij->i", nk, qc)[:, None], np.cross(xc, nk), nk], axis=1)
        # Huber weights on the point-to-plane residual keep the last outliers inside tau mild.
        h = inlier_distance
        w = np.where(np.abs(r) <= h, 1.0, h / np.maximum(np.abs(r), 1e-300))
        A = J.T @ (J * w[:, None])
        A += 1e-9 * np.trace(A) / 7 * np.eye(7)
        delta = np.linalg.solve(A, -J.T @ (w * r))
        sigma, omega, dt = delta[0], delta[1:4], delta[4:]
        rot = Rotation.from_rotvec(omega).as_matrix()
        t = c + np.exp(sigma) * rot @ (t - c) + dt
        R = rot @ R
        s = s * np.exp(sigma)
        info["iterations"] = it + 1
        step = abs(sigma) + np.linalg.norm(omega) + np.linalg.norm(dt) / max(surfaces.object_size, 1e-30)
        if step < 1e-9:
            info["converged"] = True
            break
    info["final_gate"] = tau
    return Similarity(s, R, t), info


def fit_residuals(points: np.ndarray, surfaces: Surfaces, sim: Similarity, inlier_distance: float,
                  margin: float) -> dict:
    """Residuals of aligned points against the surfaces, in mesh units.

    Returns distances (N,), the inlier mask, the overall inlier fraction, the inliers'
    RMS distance, and the object check: among points inside the object's bounding box
    grown by `margin` and not lying on the context, the fraction lying on the object.
    """
    x = sim.apply(points)
    q, _, geom = surfaces.closest(x)
    dist = np.linalg.norm(x - q, axis=-1)
    inlier = dist < inlier_distance
    on_object = inlier & np.isin(geom, surfaces.object_ids)
    on_context = inlier & ~np.isin(geom, surfaces.object_ids)
    lo, hi = surfaces.object_bounds[0] - margin, surfaces.object_bounds[1] + margin
    region = np.all((x >= lo) & (x <= hi), axis=-1) & ~on_context
    n_region = int(region.sum())
    return {
        "distances": dist,
        "inlier": inlier,
        "inlier_fraction": float(inlier.mean()) if len(dist) else 0.0,
        "rms": float(np.sqrt(np.mean(dist[inlier] ** 2))) if inlier.any() else float("inf"),
        "median": float(np.median(dist)) if len(dist) else float("inf"),
        "object_region_points": n_region,
        "object_inlier_fraction": float(on_object[region].mean()) if n_region else float("nan"),
        "object_points": int(on_object.sum()),
        "context_points": int(on_context.sum()),
    }


def robust_radius(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The median point (3,) and the median distance to it: a size that half the points
    may contradict without moving it."""
    centre = np.median(points, axis=0)
    return centre, float(np.median(np.linalg.norm(points - centre, axis=-1)))


def global_hypotheses(points: np.ndarray, surfaces: Surfaces, conf: Conf) -> list[Similarity]:
    """Initial similarities from FPFH + RANSAC at each scale factor of `conf`.

    The SfM points are first centred and scaled by the ratio of robust radii, so that one
    voxel size serves both clouds; RANSAC (open3d) then finds the rotation and
    translation from feature correspondences, three at a time.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(conf.seed)
    scene_lo, scene_hi = surfaces.samples.min(0), surfaces.samples.max(0)
    voxel = conf.voxel_fraction * float(np.linalg.norm(scene_hi - scene_lo))

    def features(pts: np.ndarray, normals: np.ndarray | None):
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        if normals is not None:
            cloud.normals = o3d.utility.Vector3dVector(normals)
        cloud = cloud.voxel_down_sample(voxel)
        if normals is None:
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        fpfh = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return cloud, fpfh

    # open3d's "too few correspondences after mutual filter" is expected at wrong scales.
    quiet = o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)
    quiet.__enter__()
    try:
        return _ransac_hypotheses(points, surfaces, conf, voxel, features)
    finally:
        quiet.__exit__(None, None, None)


def _ransac_hypotheses(points, surfaces, conf, voxel, features) -> list[Similarity]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    target, target_f = features(surfaces.samples, surfaces.sample_normals)
    src_centre, src_radius = robust_radius(points)
    tgt_centre, tgt_radius = robust_radius(surfaces.samples)
    base = tgt_radius / max(src_radius, 1e-30)
    hypotheses = []
    for factor in conf.scale_factors:
        s0 = base * factor
        scaled = (points - src_centre) * s0 + tgt_centre
        source, source_f = features(scaled, None)
        if len(source.points) < 3:
            continue
        result = reg.registration_ransac_based_on_feature_matching(
            source, target, source_f, target_f, True, 1.5 * voxel,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(conf.ransac_iterations, 0.999),
        )
        T = np.asarray(result.transformation)
        # x_mesh = T_R (s0 (x - c_src) + c_tgt) + T_t
        R = T[:3, :3]
        t = R @ (tgt_centre - s0 * src_centre) + T[:3, 3]
        hypotheses.append(Similarity(s0, R, t))
    return hypotheses


def register_points(points: np.ndarray, surfaces: Surfaces, conf: Conf) -> tuple[Similarity, dict]:
    """Steps 1 and 2: the best similarity taking SfM points (N, 3) onto the surfaces, and
    its residual report (see `fit_residuals`) with every hypothesis tried."""
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    margin = conf.object_margin_fraction * size
    centre, radius = robust_radius(points)
    # Gross outliers (points triangulated on the distant background) would distort the radius.
    points_core = points[np.linalg.norm(points - centre, axis=-1) < 6 * radius]
    best, best_fit, tried = None, None, []
    for hyp in global_hypotheses(points_core, surfaces, conf):
        sim, info = similarity_icp(points_core, surfaces, hyp, conf.icp_iterations, tau, max_distance=0.1 * size)
        fit = fit_residuals(points, surfaces, sim, tau, margin)
        tried.append({"initial_scale": hyp.scale, "scale": sim.scale, "inlier_fraction": fit["inlier_fraction"],
                      "rms": fit["rms"], "icp_iterations": info["iterations"]})
        key = (round(fit["inlier_fraction"], 3), -fit["rms"])
        if best is None or key > (round(best_fit["inlier_fraction"], 3), -best_fit["rms"]):
            best, best_fit = sim, fit
    if best is None:
        raise StageError(f"registration: no hypothesis from {len(points)} sparse points; too few points to align")
    best_fit["hypotheses"] = tried
    return best, best_fit


# ---------------------------------------------------------------------------------------
# Step 3: poses refined with the points held on the surface
# ---------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------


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


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Register the pose stage's COLMAP model to the meshes; write OUT/cameras.json and
    OUT/register/register.json."""
    import pycolmap

    out_dir = Path(out_dir)
    if capture.poses is not None:
        return given_poses(capture, out_dir)
    pose_json = out_dir / "pose" / "pose.json"
    sparse = out_dir / "pose" / "sparse"
    if not pose_json.is_file() or not (sparse / "images.bin").is_file():
        raise CaptureError(f"{pose_json}: missing; run the pose stage first (python -m pipeline pose)")
    record = out_dir / "register" / "register.json"
    inputs = [pose_json, sparse, capture.mesh, *capture.context]
    fp = fingerprint(conf, inputs)
    if not force and (done := up_to_date(record, fp, out_dir)):
        return done
    t0 = time.perf_counter()
    pose = read_json(pose_json)
    recon = pycolmap.Reconstruction(str(sparse))
    ids = list(recon.point3D_ids())
    points = np.array([recon.point3D(i).xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    if len(points) < 10:
        raise StageError(f"{sparse}: only {len(points)} sparse points; too few to register to the mesh")
    surfaces = load_surfaces(capture.mesh, capture.context, conf.target_samples, conf.seed)
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    sim, fit = register_points(points, surfaces, conf)
    t_global = time.perf_counter() - t0
    metrics = {
        "scale": sim.scale,
        "rms": fit["rms"], "rms_fraction_of_size": fit["rms"] / size,
        "median_distance": fit["median"],
        "inlier_fraction": fit["inlier_fraction"], "inlier_distance": tau,
        "object_size": size,
        "object_region_points": fit["object_region_points"],
        "object_inlier_fraction": fit["object_inlier_fraction"],
    }
    numbers = (f"RMS point-to-surface {fit['rms']:.4g} mesh units ({100 * fit['rms'] / size:.3f}% of the object "
               f"size {size:.4g}), inlier fraction {fit['inlier_fraction']:.3f} within {tau:.4g}, "
               f"object-region inliers {fit['object_inlier_fraction']:.3f} of {fit['object_region_points']} points")
    if fit["inlier_fraction"] < conf.min_inlier_fraction or fit["rms"] / size > conf.max_rms_fraction:
        raise StageError(
            f"registration of {sparse} to {capture.mesh.name} does not fit: {numbers} (need inlier fraction >= "
            f"{conf.min_inlier_fraction} and RMS <= {100 * conf.max_rms_fraction:.2f}% of the size). Check that "
            f"the meshes are the ones photographed and that pose registered enough photos")
    warnings = []
    if fit["object_region_points"] >= conf.min_object_points:
        if fit["object_inlier_fraction"] < conf.min_object_inlier_fraction:
            raise StageError(
                f"registration: the sparse points around the object do not lie on {capture.mesh}: {numbers} "
                f"(need object-region inliers >= {conf.min_object_inlier_fraction}). Is it the mesh of the "
                f"object photographed?")
    else:
        warnings.append(f"only {fit['object_region_points']} sparse points near the object: its shape was not "
                        f"checked against the photos, only the context")
    recon.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    refine = {}
    if conf.refine_poses:
        refine = refine_with_surface(recon, surfaces, tau, bool(pose.get("camera", {}).get("refine", False)))
        metrics.update(refine)
    cameras = cameras_from_reconstruction(recon, pose, capture)
    save_cameras(out_dir / "cameras.json", cameras)
    registered = sum(c.registered for c in cameras)
    result = StageResult(
        "register", outputs={"cameras": "cameras.json", "record": "register/register.json"},
        counts={"photos": len(cameras), "registered": registered, "points": len(points),
                "hypotheses": len(fit["hypotheses"])},
        metrics={**metrics, "seconds": time.perf_counter() - t0, "seconds_global_and_icp": t_global},
        warnings=warnings,
    )
    log.info("registered to %s: %s", capture.mesh.name, numbers)
    write_record(record, fp, result, similarity=sim.to_json(), hypotheses=fit["hypotheses"], conf=dataclasses.asdict(conf))
    return result


def cameras_from_reconstruction(recon, pose: dict, capture: Capture) -> list[Camera]:
    """One cameras.json entry per capture view, in full-sensor pixels, from a
    reconstruction already in the mesh frame; views COLMAP did not register get
    registered: false (and the shared intrinsics)."""
    cam_info = pose["camera"]
    downscale = float(cam_info.get("downscale", 1.0))
    by_name = {img.name: img for img in recon.images.values()}
    views = {v["view"]: v for v in pose["views"]}
    out = []
    for view in capture.views:
        entry = views.get(view.name)
        img = by_name.get(entry["image"]) if entry else None
        if img is not None and img.has_pose:
            cam = recon.cameras[img.camera_id]
            model, params = cam.model.name, list(cam.params)
            pose_ = img.cam_from_world()
            R, t = pose_.rotation.matrix(), np.asarray(pose_.translation)
            registered = True
        else:
            model, params = cam_info["model"], list(cam_info["params"])
            R, t, registered = np.eye(3), np.zeros(3), False
        check_model(model, params, f"camera of {view.photo}")
        lin = Camera(view.photo, model, int(cam_info["width"]), int(cam_info["height"]), params,
                     np.asarray(R).tolist(), np.asarray(t).tolist(), registered)
        full = lin.scaled(1.0 / downscale) if downscale != 1.0 else lin
        full.width, full.height = int(cam_info["full_width"]), int(cam_info["full_height"])
        out.append(full)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Register the pose stage's COLMAP model to the meshes. "
                                     "Example: python -m stages.register fixtures/captures/default --out runs/default")
    parser.add_argument("data", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS))
    parser.add_argument("--force", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    result = run(PRESETS[args.preset], load_capture(args.data), args.out, force=args.force)
    print(result.metrics)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
