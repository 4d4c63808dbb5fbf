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

from typing import NamedTuple, Sequence

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Camera, check_model, intrinsic_matrix, load_cameras, project, save_cameras
from pipeline.capture import Capture
from pipeline.raycast import load_mesh
from pipeline.errors import CaptureError, StageError
from pipeline.files import read_json
from pipeline.stage import StageResult, fingerprint, up_to_date, write_record

log = logging.getLogger("pipeline.register")


@dataclass(frozen=True)
class Conf:
    """Options of the register stage."""

    min_track_length: int = 3
    """Register only sparse points seen in at least this many photos."""
    max_point_error_px: float = 1.5
    """Register only sparse points whose mean reprojection error is at most this (pixels)."""
    scale_factors: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    """Multiples of the robust radius ratio tried as initial scales: the sparse points
    cover only the textured, visible parts of the surfaces, so their radius is a biased
    guess of the mesh's. Steps of sqrt 2: with (0.5, 1, 2), default re-rendered with
    irregular card azimuths (true scale 1.37 times the guess) found no hypothesis
    within reach (inlier fraction 0.26, refused); with these steps it registers."""
    target_samples: int = 20000
    """Uniform area samples of the object and context surfaces for the global step."""
    voxel_fraction: float = 0.03
    """FPFH voxel size, as a fraction of the scene's (object and context) bounding-box diagonal."""
    ransac_iterations: int = 200000
    """RANSAC trials per scale hypothesis (open3d stops earlier at 0.999 confidence)."""
    grid_rotations: int = 2000
    """Rotations tried per scale factor by the exhaustive global search (random, about
    19 degrees apart for 2000)."""
    grid_steps: int = 4
    """Least-squares similarity steps (scale, turn and shift) of each start of the
    exhaustive search towards the nearest surface, before it is scored. With steps of
    scale and shift alone, a start within reach of the truth needed to be within a few
    degrees of it: on fixtures/captures/default with pose's sift_peak_threshold 0.00098
    no start of 2000 (19 degrees apart) reached it, and only open3d's FPFH RANSAC, which
    differs between runs, found the registration (10000 starts did, in 2.6 times the
    time). With the turn in the step, 2000 starts find it."""
    grid_max_turn_deg: float = 10.0
    """The largest turn of one such step."""
    grid_points: int = 150
    """Sparse points (a fixed random subset) scored per rotation in the exhaustive search."""
    grid_keep: int = 8
    """Best distinct hypotheses of the exhaustive search refined by ICP."""
    fpfh: bool = True
    """Also try FPFH + RANSAC hypotheses (better on dense clouds, weak on sparse ones)."""
    icp_iterations: int = 300
    """Gauss-Newton iterations of the scaled ICP per hypothesis at most (it stops when
    converged; sliding along a flat card to its edges is slow)."""
    icp_points: int = 500
    """Sparse points (a fixed random subset) used to score hypotheses and symmetric turns."""
    alternative_iterations: int = 60
    """ICP iterations for each symmetric turn: a true symmetry fits at once."""
    inlier_fraction_of_size: float = 0.01
    """A point is an inlier within this distance of a surface, as a fraction of the object size."""
    min_inlier_fraction: float = 0.5
    """Refuse the registration below this fraction of sparse points on a surface."""
    max_rms_fraction: float = 0.006
    """Refuse the registration when the inliers' RMS distance exceeds this fraction of the object size."""
    min_object_points: int = 30
    """Check the object mesh on its own only when at least this many points lie in its region."""
    min_object_inlier_fraction: float = 0.5
    """Refuse when fewer of the points in the object's region (not on the context) lie on the object."""
    object_margin_fraction: float = 0.1
    """The object's region: its bounding box grown by this fraction of the object size."""
    on_ambiguity: str = "warn"
    """What to do when symmetric registrations fit equally and no known lighting tells
    them apart: "warn" (keep one, say so in the warnings and register.json) or "error"."""
    silhouette_margin: float = 0.25
    """Symmetric alternatives whose silhouette agreement is within this of the best one's
    stay candidates (the object's own symmetry); the others are ruled out. Measured: an
    ellipsoid's wrong turns agree 0.45 less; a sphere's turns within 0.05 of each other."""
    silhouette_radius_px: float = 5.0
    """Search radius of the silhouette agreement (pixels): wider than the poses' error
    before the edge refinement, narrower than a wrong turn's silhouette shift."""
    min_photometric_margin: float = 0.2
    """The known lighting must explain this much more of the object's shading (R^2) for
    the chosen symmetric alternative than for the next one (default fixture: 0.96 against
    0.20; a textured object, whose unknown albedo pattern the shading fit cannot tell
    from light, gave 0.55 against 0.39 for a wrong turn)."""
    min_photometric_r2: float = 0.7
    """... and explain at least this much of it (R^2) at all."""
    max_view_sign_p: float = 0.02
    """The view-dependent test decides when its best candidate fits better than the next
    in so many photos that a one-sided sign test gives at most this p: 9 of 10 photos,
    10 of 12, 6 of 6 (textured fixture: 10 of 10 for the true turn; default: 12 of 12)."""
    min_view_r2: float = 0.05
    """... and explains at least this much of the view-dependent variation (textured 0.23,
    default 0.37): a matte object's photos vary with the view only by noise, exposure
    and registration errors, which a candidate could match consistently by chance."""
    ambiguity_margin: float = 0.1
    """A symmetric alternative within this relative margin of the best inlier fraction
    makes the registration ambiguous (StageError), as the geometry cannot tell them apart."""
    pose_refinement: str = "edges"
    """Step 3 (see POSE_REFINEMENTS): "edges" fits each camera to the mesh edges in its
    photo, "surface" bundle-adjusts the poses with the surface-snapped points held
    fixed, "none" keeps COLMAP's poses under the similarity."""
    edge_iterations: int = 12
    """Gauss-Newton iterations of the edge refinement per camera."""
    edge_blur_px: float = 0.6
    """Gaussian blur (sigma, pixels) of the linear photos before the edge searches. A
    wider blur merges each step with the texture and outlines beside it and moves its
    steepest point. Measured per camera, fitting each one's edges from its true pose
    (known intrinsics), mean / worst rotation error in deg, sigma 1.0 -> 0.6:
    textured 0.074 / 0.115 -> 0.051 / 0.085, default 0.056 / 0.104 -> 0.044 / 0.092,
    low_snr 0.079 / 0.141 -> 0.052 / 0.112, glossy_unknown 0.063 / 0.123 -> 0.047 /
    0.109; no blur or 0.4 is as good on the clean photos and worse on low_snr, 0.8
    already worse on textured. Through the stage: default 0.055 / 0.089 -> 0.044 /
    0.073 deg, textured with its true intrinsics 0.069 / 0.116 -> 0.046 / 0.088,
    self-calibrated 0.29 / 0.41 -> 0.20 / 0.27 (cy 118.5 -> 118.1 px, truth 117.0)."""
    max_feature_px_ratio: float = 3.0
    """A camera whose median feature reprojection after the joint adjustment exceeds this
    many times the cameras' median (and min_feature_outlier_px) is fitted again from
    COLMAP's pose with a smoother coarse search, and left unregistered if it still does
    (`feature_outliers`)."""
    min_feature_outlier_px: float = 1.5
    """... and exceeds this many pixels."""
    edge_coarse_blur_px: float = 1.0
    """The blur (sigma, pixels) of the photos for the coarse half of each camera's edge
    fit, which pulls the edges in from edge_radius_px: on the sharper photo the nearest
    texture step holds the search. With edge_blur_px for every iteration, default with
    pose's sift_peak_threshold 0.00097 left v08 8.9 deg off at a fine RMS (0.21 px
    median), unnoticed; coarse at 1.0 px it registers at 0.044 / 0.076 deg."""
    edge_radius_px: float = 10.0
    """Initial search radius of the edge refinement, pixels of the linear photos."""
    joint_adjustment: bool = True
    """After the per-camera edge fits, adjust all poses and sparse points together (edges
    and COLMAP's feature tracks; see joint_edge_adjustment)."""
    joint_intrinsics: bool = True
    """When the pose stage self-calibrated the camera (or [camera] refine = true), refine
    the shared intrinsics in the joint adjustment too, against the mesh; calibrated
    intrinsics held fixed by pose stay fixed. Measured on the textured case re-rendered
    with irregular card azimuths (self-calibrated SIMPLE_RADIAL): COLMAP's principal
    point, held at the frame's centre, is (4, 3) px off and its radial k = -0.058
    spurious; refined, k -> 0.000, cx to 1.3 px, cy stays 2.7 px off, rotations 0.64 ->
    0.43 deg mean. On flat-shaded synthetic photos it recovers the principal point to
    0.08 px (tests/test_register.py)."""
    joint_rounds: int = 8
    """Edge re-searches of the joint adjustment (bench/pose.py on default: the worst
    rotation error falls from 0.15 deg at 3 rounds to 0.11 at 8, no further at 12)."""
    joint_edge_sigma_px: float = 0.5
    """Noise of an edge offset in the joint adjustment (pixels): with the feature sigma,
    it sets how much the mesh's outlines count against COLMAP's tracks."""
    joint_feature_sigma_px: float = 1.0
    """Noise of a feature position in the joint adjustment (pixels): COLMAP's tracks on
    these small photos are biased at the half-pixel level, so weighting them more
    (0.2-0.5 px) makes the poses worse (bench/pose.py)."""
    edge_restart_deg: float = 0.3
    """After each camera's edge refinement, refine again from its pose turned by this
    much both ways about the image's two axes and keep the pose of least edge cost
    (`refine_camera_multistart`); 0: a single start."""
    edge_restart_radius_px: float = 3.0
    """Initial search radius of those restarts (pixels): they start near the pose."""
    edge_fine_px: float = 1.0
    """Tukey constant of the fine edge iterations (pixels): offsets beyond it are ignored."""
    min_contour_agreement: float = 0.5
    """Refuse the registration (wrong object mesh) when, in the median photo, fewer of the
    object's contour samples than this find an intensity edge within edge_fine_px."""
    max_edge_rms_px: float = 1.0
    """An edge refinement whose final RMS offset exceeds this is not used for that camera (warning)."""
    seed: int = 0
    """Seed of the surface sampling and of RANSAC (deterministic runs)."""


POSE_REFINEMENTS = ("edges", "surface", "none")
"""Choices of Conf.pose_refinement."""

ON_AMBIGUITY = ("warn", "error")
"""Choices of Conf.on_ambiguity."""

PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(scale_factors=(0.71, 1.0, 1.41), target_samples=10000, ransac_iterations=50000),
    "no_refine": Conf(pose_refinement="none"),
    "surface_ba": Conf(pose_refinement="surface"),
    "edges_only": Conf(joint_adjustment=False),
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
    context_scene: object | None = None
    """open3d.t.geometry.RaycastingScene over the context meshes alone (None: no context)."""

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

    def context_plane_distance(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 3) -> (N,) distance from each point to the plane of its closest
        context face, that plane extended beyond the face's edges (inf without context)."""
        import open3d as o3d

        if self.context_scene is None:
            return np.full(len(points), np.inf)
        ans = self.context_scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        q = ans["points"].numpy().astype(np.float64)
        n = ans["primitive_normals"].numpy().astype(np.float64)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
        return np.abs(np.einsum("ij,ij->i", n, np.asarray(points, dtype=np.float64) - q))


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A PLY/OBJ mesh -> vertices (V, 3) float64 and triangles (F, 3) int64, read and
    checked by pipeline.raycast.load_mesh (the loader gather uses too)."""
    mesh = load_mesh(path)
    return mesh.vertices, mesh.faces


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


def reliable_points(recon, min_track: int, max_error_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The sparse points (N, 3) seen in at least `min_track` photos with a mean
    reprojection error of at most `max_error_px` (on repetitive texture, bricks or
    tiles, wrong matches make short tracks with large errors, far from any surface),
    and the mean unit direction (N, 3) from each point towards the cameras that see it:
    a surface is seen from the side its outward normal points to."""
    centres = {im.image_id: np.asarray(im.projection_center()) for im in recon.images.values() if im.has_pose}
    pts, views = [], []
    for p in recon.points3D.values():
        if p.track.length() < min_track or p.error > max_error_px:
            continue
        rays = np.array([centres[e.image_id] for e in p.track.elements if e.image_id in centres]) - p.xyz
        v = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).sum(axis=0)
        pts.append(p.xyz)
        views.append(v / max(np.linalg.norm(v), 1e-30))
    return np.array(pts, dtype=np.float64).reshape(-1, 3), np.array(views, dtype=np.float64).reshape(-1, 3)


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
    context_scene = None
    if len(meshes) > 1:
        context_scene = o3d.t.geometry.RaycastingScene()
        for vertices, triangles in meshes[1:]:
            context_scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                        o3d.core.Tensor(triangles.astype(np.uint32)))
    obj_v = meshes[0][0]
    return Surfaces(scene, (int(ids[0]),), np.concatenate(pts), np.concatenate(nrm),
                    np.stack([obj_v.min(0), obj_v.max(0)]), context_scene)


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
                   inlier_distance: float, max_distance: float, max_scale_change: float = 1.5,
                   views: np.ndarray | None = None) -> tuple[Similarity, dict]:
    """Scaled point-to-plane ICP of SfM points (N, 3) onto the surfaces, from `init`.

    Each Gauss-Newton step minimises sum_i w_i (n_i . (x_i - q_i) / s)^2, with x_i the
    transformed point, q_i its closest surface point and n_i the unit direction from q_i
    to x_i (the face normal where q_i is inside a face: point-to-plane, Chen and Medioni
    1992; towards the edge where it is not), the scale as a seventh parameter with the
    residual in SfM units, so shrinking the cloud does not shrink the cost). Points
    farther than the gate tau are left out; tau is at most `max_distance`, at least three
    robust standard deviations of the distances (recomputed every step, so points
    left out early come back), but not below `inlier_distance`. A
    scale leaving [1/max_scale_change, max_scale_change] times the initial one stops the
    iteration (info["diverged"]): the scale hypotheses cover that range already. With
    `views` (N, 3), the directions from each point towards its cameras, a point whose
    closest face turns its back to them is left out: it cannot lie on that face.
    A step is taken only if it lowers the Huber cost capped at the gate (else it is
    halved; when no halving lowers it, info["converged"]): points crossing a card's edge
    change residual type, and undamped steps cycled there without converging.
    The linearised residual of the update x' = c + e^sigma Rot(omega)(x - c) + dt about
    the target centroid c is [n.(x - q) + sigma n.(q - c) + omega.((x - c) x n) + n.dt] / s.
    """
    from scipy.spatial.transform import Rotation

    s, R, t = float(init.scale), np.array(init.R, dtype=np.float64), np.array(init.t, dtype=np.float64)
    c = surfaces.samples.mean(axis=0)
    tau = max_distance
    info = {"iterations": 0, "converged": False, "step_halvings": 0}
    h = inlier_distance

    def state(s, R, t):
        x = s * points @ R.T + t
        q, n, _ = surfaces.closest(x)
        dist = np.linalg.norm(x - q, axis=-1)
        front = np.einsum("ij,ij->i", n, views @ R.T) > 0 if views is not None else np.ones(len(x), bool)
        return x, q, n, dist, front

    def cost(dist, front, ratio, tau):
        # The Huber loss of each distance in SfM units (expressed at the current scale:
        # `ratio` = current / trial scale), capped at the gate (a point beyond it, or on a
        # face turned from its cameras, costs the cap).
        d = np.where(front, np.minimum(dist * ratio, tau), tau)
        return float(np.sum(np.where(d <= h, 0.5 * d * d, h * (d - 0.5 * h))))

    x, q, n, dist, front = state(s, R, t)
    for it in range(iterations):
        # Off a face's boundary the closest point is on an edge and the face normal misses
        # the lateral offset (points slide off a flat card for free): use the direction to
        # the closest point, which equals +-n wherever the closest point is inside a face.
        off_face = dist > 1e-9 * max(surfaces.object_size, 1e-30)
        n = np.where(off_face[:, None], (x - q) / np.maximum(dist, 1e-300)[:, None], n)
        med = np.median(dist)
        tau = float(np.clip(3.0 * 1.4826 * med, inlier_distance, max_distance))
        keep = (dist < tau) & front
        if keep.sum() < 7:
            break
        xc, qc, nk = x[keep] - c, q[keep] - c, n[keep]
        r = np.einsum("ij,ij->i", nk, x[keep] - q[keep])
        J = np.concatenate([np.einsum("ij,ij->i", nk, qc)[:, None], np.cross(xc, nk), nk], axis=1)
        # Huber weights on the point-to-plane residual keep the last outliers inside tau mild.
        w = np.where(np.abs(r) <= h, 1.0, h / np.maximum(np.abs(r), 1e-300))
        A = J.T @ (J * w[:, None])
        A += 1e-9 * np.trace(A) / 7 * np.eye(7)
        delta = np.linalg.solve(A, -J.T @ (w * r))
        info["iterations"] = it + 1
        # Step control: the linearisation holds only while no point crosses a card's edge
        # (where its residual switches from point-to-plane to point-to-edge), so a full
        # step can overshoot, and undamped steps then cycle without converging (yaw on flat
        # cards wandered 0.05-0.24 deg over 300-3000 iterations). A step is taken only if
        # it lowers the capped Huber cost at this gate; else it is halved, up to 8 times.
        before = cost(dist, front, 1.0, tau)
        for _ in range(9):
            sigma, omega, dt = delta[0], delta[1:4], delta[4:]
            rot = Rotation.from_rotvec(omega).as_matrix()
            s1, R1, t1 = s * np.exp(sigma), rot @ R, c + np.exp(sigma) * rot @ (t - c) + dt
            trial = state(s1, R1, t1)
            if cost(trial[3], trial[4], s / s1, tau) <= before:
                break
            delta = 0.5 * delta
            info["step_halvings"] += 1
        else:
            info["converged"] = True     # no step along the Gauss-Newton direction lowers the cost
            break
        if not 1 / max_scale_change < s1 / init.scale < max_scale_change:
            # Stop before the step that leaves the range: the last good state is returned.
            info["diverged"] = True
            break
        s, R, t = s1, R1, t1
        x, q, n, dist, front = trial
        step = abs(sigma) + np.linalg.norm(omega) + np.linalg.norm(dt) / max(surfaces.object_size, 1e-30)
        if step < 1e-7:
            info["converged"] = True
            break
    info["final_gate"] = tau
    return Similarity(s, R, t), info


def fit_residuals(points: np.ndarray, surfaces: Surfaces, sim: Similarity, inlier_distance: float,
                  margin: float, views: np.ndarray | None = None) -> dict:
    """Residuals of aligned points against the surfaces, in mesh units.

    Returns distances (N,), the inlier mask, the overall inlier fraction, the inliers'
    RMS distance, and the object check: among the points inside the object's bounding
    box grown by `margin` whose closest surface is the object's (not the context's), the
    fraction on the object's surface. Two kinds of point in that box are left out of the
    check, and counted, because a right mesh produces them as readily as a wrong one:
    - points inside the object (behind its outward normals): on a glossy object they are
      the virtual images of reflections, which SfM triangulates behind the mirror;
    - points off every surface but within `inlier_distance` of the plane of their closest
      context face, that plane extended past the face's edges. On marker cards that all
      lie in one plane, COLMAP verifies most photo pairs by that plane's homography
      (PLANAR_OR_PANORAMIC) and its guided matching then accepts any pair of features
      that the homography maps onto each other, wherever they are in the frame: render
      noise on an untextured object, blocky background. Such tracks triangulate on the
      plane where no card is: under the object, hidden behind it, and between the cards.
      Measured on the default case at 24 photos of 640x480 (8 spp, bench/stages.py),
      aligned by the true cameras: 2135 of the 2150 reliable points lie within 0.03 of the
      card plane, 353 of them off every card; in 147 of the 239 verified pairs the
      geometry was planar, and the region points' matches are among those pairs' verified
      inliers but not among the raw matches (guided matching added them). The stage had
      refused the right mesh for them ("object-region inliers 0.000 of 108"); 107 of the
      108 lie on the plane. A wrong object mesh is still seen by the object's own points,
      which lie on the object, not on the context's plane.
    With `views` (N, 3, SfM frame, towards the cameras), a point on a face that turns its
    back to its cameras is no inlier: a flat card fits its points upside down too, with
    the cameras below it.
    """
    x = sim.apply(points)
    q, n, geom = surfaces.closest(x)
    dist = np.linalg.norm(x - q, axis=-1)
    front = np.einsum("ij,ij->i", n, views @ sim.R.T) > 0 if views is not None else np.ones(len(x), bool)
    inlier = (dist < inlier_distance) & front
    is_object = np.isin(geom, surfaces.object_ids)
    on_object = inlier & is_object
    on_context = inlier & ~is_object
    inside = is_object & ~inlier & (np.einsum("ij,ij->i", n, x - q) < 0)
    lo, hi = surfaces.object_bounds[0] - margin, surfaces.object_bounds[1] + margin
    near = np.all((x >= lo) & (x <= hi), axis=-1)
    candidates = near & is_object & ~inside
    on_plane = np.zeros(len(x), bool)
    if candidates.any():
        on_plane[candidates] = surfaces.context_plane_distance(x[candidates]) < inlier_distance
    on_plane &= ~inlier
    region = candidates & ~on_plane
    n_region = int(region.sum())
    return {
        "distances": dist,
        "front": front,
        "inlier": inlier,
        "inlier_fraction": float(inlier.mean()) if len(dist) else 0.0,
        "rms": float(np.sqrt(np.mean(dist[inlier] ** 2))) if inlier.any() else float("inf"),
        "median": float(np.median(dist)) if len(dist) else float("inf"),
        "object_region_points": n_region,
        "object_inlier_fraction": float(on_object[region].mean()) if n_region else float("nan"),
        "object_points": int(on_object.sum()),
        "inside_object_points": int((inside & near).sum()),
        "context_plane_points": int(on_plane.sum()),
        "context_points": int(on_context.sum()),
        "back_facing_points": int(((dist < inlier_distance) & ~front).sum()),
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


class DistanceGrid:
    """Nearest-surface lookups on a voxel grid: the surface samples are rasterised into
    cells, and the Euclidean distance transform (scipy.ndimage, exact on the grid) gives
    every cell its distance to, and offset towards, the nearest occupied cell. Coarse
    (about a cell, 1% of the scene), but 10^7 lookups per second, which is what an
    exhaustive rotation search needs."""

    def __init__(self, samples: np.ndarray, normals: np.ndarray | None = None, cells: int = 96, pad: float = 0.25):
        from scipy.ndimage import distance_transform_edt

        lo, hi = samples.min(0), samples.max(0)
        extent = float(np.max(hi - lo))
        self.lo = lo - pad * extent
        self.cell = (1 + 2 * pad) * extent / cells
        self.cells = cells
        occupied = np.ones((cells,) * 3, dtype=bool)
        i = np.clip(np.floor((samples - self.lo) / self.cell).astype(np.int64), 0, cells - 1)
        occupied[i[:, 0], i[:, 1], i[:, 2]] = False
        cell_normal = np.zeros((cells,) * 3 + (3,), dtype=np.float32)
        if normals is not None:
            cell_normal[i[:, 0], i[:, 1], i[:, 2]] = normals
        d, nearest = distance_transform_edt(occupied, return_indices=True)
        self.dist = (d * self.cell).astype(np.float32)
        here = np.indices((cells,) * 3)
        self.offset = (np.moveaxis(nearest - here, 0, -1) * self.cell).astype(np.float32)
        self.normal = cell_normal[nearest[0], nearest[1], nearest[2]]

    def lookup(self, x: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (..., 3) -> distance to the nearest surface sample (...), capped at
        `cap` (and `cap` outside the grid), the offset towards it (..., 3) and a face
        normal there (..., 3) (zero outside, or without normals)."""
        f = (x - self.lo) / self.cell
        i = np.floor(f).astype(np.int64)
        inside = np.all((i >= 0) & (i < self.cells), axis=-1)
        i = np.clip(i, 0, self.cells - 1)
        d = np.where(inside, self.dist[i[..., 0], i[..., 1], i[..., 2]], cap)
        centre = self.lo + self.cell * (i + 0.5)
        off = self.offset[i[..., 0], i[..., 1], i[..., 2]] + (centre - x)
        normal = self.normal[i[..., 0], i[..., 1], i[..., 2]]
        return np.minimum(d, cap), np.where(inside[..., None], off, 0.0), np.where(inside[..., None], normal, 0.0)


def grid_hypotheses(points: np.ndarray, surfaces: Surfaces, conf: Conf,
                    views: np.ndarray | None = None) -> list[Similarity]:
    """Initial similarities from an exhaustive search: uniformly random rotations (a fixed
    seed; `grid_rotations` of them) at each scale factor,
    translations from the robust centres, then `grid_steps` least-squares similarity
    steps (scale, turn and shift) per start towards the nearest surface, scored by the truncated mean squared distance in SfM units (so that
    shrinking the cloud is not rewarded), looked up on a `DistanceGrid`. The `grid_keep`
    best, at least 20 degrees apart at a given scale, are returned for ICP. Unlike FPFH
    it needs no local geometry around each point, so it works on the sparse, noisy
    clouds of small photos. With `views` (see `fit_residuals`) a point whose nearest
    surface turns its back to the point's cameras costs as much as a far one."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(conf.seed)
    pick = rng.choice(len(points), size=min(len(points), conf.grid_points), replace=False)
    sub = points[pick]
    grid = DistanceGrid(surfaces.samples, surfaces.sample_normals)
    scene_size = float(np.linalg.norm(surfaces.samples.max(0) - surfaces.samples.min(0)))
    rots = Rotation.random(conf.grid_rotations, random_state=conf.seed).as_matrix()
    src_centre, src_radius = robust_radius(points)
    tgt_centre, tgt_radius = robust_radius(surfaces.samples)
    base = tgt_radius / max(src_radius, 1e-30)
    cap_src = 0.05 * scene_size / base       # the truncation, in SfM units
    unit = sub - src_centre
    scored = []
    for factor in conf.scale_factors:
        s0 = base * factor
        cap = cap_src * s0
        x = s0 * np.einsum("rij,mj->rmi", rots, unit) + tgt_centre      # (K, M, 3)
        gain = np.ones(len(rots))
        turned = rots.copy()
        for _ in range(conf.grid_steps):
            # One weighted least-squares similarity step per start, towards the nearest
            # surface: y ~ a Q (x - x_mean) + y_mean (Umeyama 1991), the turn Q bounded to
            # grid_max_turn_deg a step and the scale change to [0.8, 1.25].
            d, off, _ = grid.lookup(x, 4 * cap)
            w = (d < 4 * cap)[..., None].astype(np.float64)
            wsum = np.maximum(w.sum(axis=1, keepdims=True), 1)
            xm = np.sum(w * x, axis=1, keepdims=True) / wsum
            y = x + off
            ym = np.sum(w * y, axis=1, keepdims=True) / wsum
            xc, yc = x - xm, y - ym
            H = np.einsum("kmi,kmj->kij", w * yc, xc)
            U, S, Vt = np.linalg.svd(H)
            D = np.ones((len(rots), 3))
            D[:, 2] = np.sign(np.linalg.det(U @ Vt))
            Q = np.einsum("kij,kj,kjl->kil", U, D, Vt)
            angle = np.arccos(np.clip((np.trace(Q, axis1=1, axis2=2) - 1) / 2, -1, 1))
            limit = np.radians(conf.grid_max_turn_deg)
            big = angle > limit
            if big.any():
                Q[big] = Rotation.from_rotvec(Rotation.from_matrix(Q[big]).as_rotvec()
                                              * (limit / angle[big])[:, None]).as_matrix()
            den = np.maximum(np.sum(w * xc ** 2, axis=(1, 2)), 1e-30)
            a = np.clip(np.einsum("kmi,kmi->k", w * yc, np.einsum("kij,kmj->kmi", Q, xc)) / den, 0.8, 1.25)
            gain *= a
            turned = np.einsum("kij,kjl->kil", Q, turned)
            x = ym + a[:, None, None] * np.einsum("kij,kmj->kmi", Q, xc)
        scale = s0 * gain
        d, _, normal = grid.lookup(x, cap)
        if views is not None:
            towards = np.einsum("rij,mj->rmi", turned, views[pick])
            d = np.where(np.einsum("rmi,rmi->rm", normal, towards) < 0, cap, d)
        cost = np.mean((np.minimum(d, cap) / scale[:, None]) ** 2, axis=1)
        # x = scale R unit + t
        t = x.mean(axis=1) - scale[:, None] * np.einsum("rij,j->ri", turned, unit.mean(axis=0))
        for k in np.argsort(cost)[: 4 * conf.grid_keep]:
            scored.append((cost[k], scale[k], turned[k], t[k]))
    scored.sort(key=lambda c: c[0])
    chosen: list[tuple] = []
    for cost, s0, R, t in scored:
        if any(abs(np.log(s0 / c[1])) < 0.1 and rotation_angle_deg(R, c[2]) < 20 for c in chosen):
            continue
        chosen.append((cost, s0, R, t))
        if len(chosen) == conf.grid_keep:
            break
    # x_mesh = s R (x - c_src) + t
    return [Similarity(s0, R, t - s0 * R @ src_centre) for _, s0, R, t in chosen]


def register_points(points: np.ndarray, surfaces: Surfaces, conf: Conf,
                    views: np.ndarray | None = None) -> tuple[Similarity, dict]:
    """Steps 1 and 2: the best similarity taking SfM points (N, 3) onto the surfaces, and
    its residual report (see `fit_residuals`) with every hypothesis tried and the
    symmetric alternatives that fit as well. `views` (N, 3): the unit directions from
    each point towards its cameras (`reliable_points`), or None."""
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    margin = conf.object_margin_fraction * size
    centre, radius = robust_radius(points)
    # Gross outliers (points triangulated on the distant background) would distort the radius.
    core = np.linalg.norm(points - centre, axis=-1) < 6 * radius
    pts, vws = points[core], (views[core] if views is not None else None)
    # Hypotheses and symmetric turns are scored on a fixed subset; the winner is refined on all.
    rng = np.random.default_rng(conf.seed)
    pick = rng.choice(len(pts), size=min(len(pts), conf.icp_points), replace=False)
    sub, sub_views = pts[pick], (vws[pick] if vws is not None else None)
    # Hypotheses are ranked by inliers and RMS in SfM units (the gate tau at the scale
    # of the radius ratio): in mesh units a shrunken cloud fits anywhere on a large
    # flat card. On fixtures/captures/default (a planar ring of cards, no point on the
    # object) ICP from a symmetric turn once shrank the cloud to a third of its true
    # scale, where every point lay within tau of the card plane: inlier fraction 1.0
    # against the true registration's 0.95, and the registration was refused as
    # 16-fold ambiguous.
    # The scale hypotheses span scale_factors times the radius ratio s_ref, and one ICP
    # may change a scale by 1.5 times: a registration outside that range came from ICP
    # runs chained through symmetric turns, and a flat cloud that fits inside one card
    # at any smaller scale is no evidence of one (the collapse above).
    s_ref = robust_radius(surfaces.samples)[1] / max(radius, 1e-30)
    s_lo, s_hi = s_ref * min(conf.scale_factors) / 1.5, s_ref * max(conf.scale_factors) * 1.5

    def rank(sim: Similarity, fit: dict) -> tuple[float, float]:
        if not s_lo <= sim.scale <= s_hi:
            return -1.0, -np.inf
        fair = (fit["distances"] * (s_ref / sim.scale) < tau) & fit["front"]
        d = fit["distances"][fair] / sim.scale
        return round(float(fair.mean()) if len(fair) else 0.0, 3), -(float(np.sqrt(np.mean(d * d))) if len(d) else np.inf)

    best, best_fit, best_rank, tried = None, None, None, []
    hypotheses = grid_hypotheses(pts, surfaces, conf, vws)
    if conf.fpfh:
        hypotheses += global_hypotheses(pts, surfaces, conf)
    for hyp in hypotheses:
        sim, info = similarity_icp(sub, surfaces, hyp, conf.icp_iterations, tau, 0.1 * size, views=sub_views)
        fit = fit_residuals(sub, surfaces, sim, tau, margin, sub_views)
        tried.append({"initial_scale": hyp.scale, "scale": sim.scale, "inlier_fraction": fit["inlier_fraction"],
                      "rms": fit["rms"], "icp_iterations": info["iterations"]})
        key = rank(sim, fit)
        if best is None or key > best_rank:
            best, best_fit, best_rank = sim, fit, key
    if best is None:
        raise StageError(f"registration: no hypothesis from {len(points)} sparse points; too few points to align")
    alternatives = symmetric_alternatives(sub, surfaces, best, best_fit, conf, sub_views)
    for _ in range(3):
        ranked = [(rank(a["similarity"], a["fit"]), i) for i, a in enumerate(alternatives)]
        better = [(key, i) for key, i in ranked if key[0] > best_rank[0]]
        if not better:
            break
        # The search missed a turn that fits better: take it and look around it instead.
        start = alternatives[max(better)[1]]["similarity"]
        cand, _ = similarity_icp(sub, surfaces, start, conf.icp_iterations, tau, 0.1 * size, views=sub_views)
        cand_fit = fit_residuals(sub, surfaces, cand, tau, margin, sub_views)
        if rank(cand, cand_fit) <= best_rank:
            break
        best, best_fit, best_rank = cand, cand_fit, rank(cand, cand_fit)
        alternatives = symmetric_alternatives(sub, surfaces, best, best_fit, conf, sub_views)
    refined, _ = similarity_icp(pts, surfaces, best, conf.icp_iterations, tau, 0.1 * size, views=vws)
    best_fit = fit_residuals(points, surfaces, best, tau, margin, views)
    refined_fit = fit_residuals(points, surfaces, refined, tau, margin, views)
    # The refinement on all points starts where the subset converged; it must not end
    # worse (it once left the scale range and returned a state with no inliers at all).
    if rank(refined, refined_fit) >= rank(best, best_fit):
        best, best_fit = refined, refined_fit
    best_fit["hypotheses"] = tried
    best_fit["alternatives"] = alternatives
    return best, best_fit


SYMMETRY_ORDERS = (2, 3, 4, 5, 6)
"""Rotational symmetries tried about each principal axis of the surfaces (C_n, n in these)."""


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the rotation taking Rb to Ra, degrees."""
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def symmetric_alternatives(points: np.ndarray, surfaces: Surfaces, best: Similarity, best_fit: dict,
                           conf: Conf, views: np.ndarray | None = None) -> list[dict]:
    """Other registrations that fit about as well as `best`: the best one turned by
    2 pi k / n (n in SYMMETRY_ORDERS) about each principal axis of the surface samples
    and each axis of the mesh frame, through the samples' centroid (a symmetric
    layout's axes are principal axes through the centroid), each refined by ICP. Returns those with at least (1 - ambiguity_margin)
    of the best inlier fraction and a rotation more than 5 degrees away: when the list is
    not empty the geometry cannot tell these poses apart."""
    from scipy.spatial.transform import Rotation

    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    margin = conf.object_margin_fraction * size
    centre = surfaces.samples.mean(axis=0)
    _, pca = np.linalg.eigh(np.cov((surfaces.samples - centre).T))
    # A nearly symmetric layout tilts its principal axes; scans are usually modelled
    # with an axis of the frame up, so the frame's axes are tried too.
    axes = []
    for axis in list(pca.T) + list(np.eye(3)):
        if all(abs(axis @ a) < np.cos(np.radians(2.0)) for a in axes):
            axes.append(axis)
    axes = np.array(axes).T
    angles = sorted({round(360.0 * k / n, 6) for n in SYMMETRY_ORDERS for k in range(1, n)})
    need = (1 - conf.ambiguity_margin) * best_fit["inlier_fraction"]
    found = []
    for axis in axes.T:
        for angle in angles:
            G = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
            turned = Similarity(best.scale, G @ best.R, G @ (best.t - centre) + centre)
            # A cheap look first, at five times the inlier distance: the turned start is only
            # roughly right when the layout is nearly (not exactly) symmetric.
            if fit_residuals(points, surfaces, turned, 5 * tau, margin, views)["inlier_fraction"] < 0.5 * need:
                continue
            sim, _ = similarity_icp(points, surfaces, turned, conf.alternative_iterations, tau, 0.1 * size,
                                    views=views)
            fit = fit_residuals(points, surfaces, sim, tau, margin, views)
            away = rotation_angle_deg(sim.R, best.R)
            # Within 5 degrees it is the best one again, not yet converged.
            if fit["inlier_fraction"] >= need and away > 5.0 and \
                    all(rotation_angle_deg(sim.R, f["similarity"].R) > 5.0 for f in found):
                found.append({"axis": axis.tolist(), "turn_deg": angle, "rotation_from_best_deg": away,
                              "inlier_fraction": fit["inlier_fraction"], "rms": fit["rms"], "similarity": sim,
                              "fit": fit})
    return found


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
# Step 3 (default): each camera refined against the meshes' edges in its photo
# ---------------------------------------------------------------------------------------


@dataclass
class MeshEdges:
    """The edges of the object and context meshes that can show in a photo as an
    intensity edge: every boundary edge (one adjacent face: a card's outline) and, per
    camera, the object's occluding contour (a front-facing face beside a back-facing one)."""

    a: np.ndarray
    """(E, 3) first end of each candidate edge, mesh units."""
    b: np.ndarray
    """(E, 3) second end."""
    n1: np.ndarray
    """(E, 3) normal of the first adjacent face."""
    n2: np.ndarray
    """(E, 3) normal of the second adjacent face; NaN for a boundary edge."""


EDGE_CLEARANCE_PX = 3.0
"""Edge samples need this much room (pixels) from a parallel edge beside them
(`crowded_edges`). Two steps closer than a few blur widths (sigma about 1.1 px: the 1 px
blur and the renderer's pixel filter) merge, and the steepest point of each moves away
from the other. Measured at the truth cameras, offsets towards the bright side (px): on
textured's card outlines (cards seen nearly edge-on) -0.35 mean / -0.48 median with
another edge within 2 px, -0.04 to -0.05 at 2-6 px, -0.03 beyond; on default -0.03 at
0-2 px and +0.03 beyond. Leaving them out, textured with its true intrinsics given
registers at 0.052 / 0.116 deg (median / max; 0.125 / 0.41 with them), self-calibrated
at 0.26 / 0.41 (0.33 / 0.47); default has no such pairs (cameras.json unchanged), and
glossy_unknown through COLMAP stays at 0.16 / 0.20."""


def mesh_edges(meshes: list[tuple[np.ndarray, np.ndarray]]) -> MeshEdges:
    """Boundary and interior edges of triangle meshes (vertices (V, 3), faces (F, 3)),
    with their adjacent face normals; an edge shared by more than two faces keeps two."""
    out_a, out_b, out_n1, out_n2 = [], [], [], []
    for v, f in meshes:
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        face = np.tile(np.arange(len(f)), 3)
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=-1, keepdims=True), 1e-300)
        key = np.sort(e, axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, face = key[order], face[order]
        start = np.r_[True, np.any(key[1:] != key[:-1], axis=1)]
        first = np.flatnonzero(start)
        count = np.diff(np.r_[first, len(key)])
        second = np.where(count > 1, first + 1, -1)
        out_a.append(v[key[first, 0]])
        out_b.append(v[key[first, 1]])
        out_n1.append(fn[face[first]])
        out_n2.append(np.where((second >= 0)[:, None], fn[face[np.maximum(second, 0)]], np.nan))
    return MeshEdges(np.concatenate(out_a), np.concatenate(out_b), np.concatenate(out_n1), np.concatenate(out_n2))


def edge_samples(edges: MeshEdges, camera: Camera, surfaces: Surfaces, spacing_px: float,
                 margin_px: float, clearance_px: float = EDGE_CLEARANCE_PX
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3-D points (M, 3) along the edges that show in `camera`'s photo, at about
    `spacing_px` apart in the image, visible (the first hit of the ray to the point is
    the point) and at least `margin_px` inside the frame, the unit direction (M, 3) of
    their edge in the world, and their group (M,): the index of their boundary edge (a
    straight outline, one line in the image), or -1 on the object's contour, and on the
    contour the sum of the two faces' normals (M, 3), pointing out of the silhouette
    (zero on outlines). Samples with another edge within clearance_px in the image are
    left out (`crowded_edges`)."""
    import open3d as o3d

    c = camera.centre
    mid = 0.5 * (edges.a + edges.b)
    to_cam = c - mid
    f1 = np.einsum("ij,ij->i", edges.n1, to_cam) > 0
    boundary = np.isnan(edges.n2[:, 0])
    f2 = np.einsum("ij,ij->i", np.nan_to_num(edges.n2), to_cam) > 0
    keep = boundary | (f1 != f2)
    a, b = edges.a[keep], edges.b[keep]
    group_of = np.where(boundary[keep], np.flatnonzero(keep), -1)
    outward_of = np.where(boundary[keep][:, None], 0.0, edges.n1[keep] + np.nan_to_num(edges.n2[keep]))
    fx = float(intrinsic_matrix(camera.model, camera.params)[0, 0])
    depth = np.maximum(np.linalg.norm(0.5 * (a + b) - c, axis=-1), 1e-9)
    n_steps = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=-1) * fx / depth / spacing_px)).astype(int)
    seg = np.repeat(np.arange(len(a)), n_steps)
    frac = (np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps) + 0.5) / np.repeat(n_steps, n_steps)
    pts = a[seg] + frac[:, None] * (b - a)[seg]
    direction = (b - a)[seg] / np.linalg.norm((b - a)[seg], axis=-1, keepdims=True)
    uv, z = camera.world_to_pixel(pts)
    inside = (z > 0) & np.all(uv >= margin_px, axis=-1) & (uv[:, 0] <= camera.width - margin_px) & \
        (uv[:, 1] <= camera.height - margin_px)
    pts, direction, group, outward = pts[inside], direction[inside], group_of[seg][inside], outward_of[seg][inside]
    ray = pts - c
    dist = np.linalg.norm(ray, axis=-1)
    rays = np.concatenate([np.broadcast_to(c, ray.shape), ray / dist[:, None]], axis=-1).astype(np.float32)
    t_hit = surfaces.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    # A contour point grazes its own faces: accept hits within half a percent of its depth.
    visible = t_hit >= dist * (1 - 5e-3)
    pts, direction, group, outward = pts[visible], direction[visible], group[visible], outward[visible]
    if clearance_px > 0 and len(pts):
        clear = ~crowded_edges(*edge_pixels(camera, pts, direction), clearance_px)
        pts, direction, group, outward = pts[clear], direction[clear], group[clear], outward[clear]
    return pts, direction, group, outward


def crowded_edges(uv: np.ndarray, tangent: np.ndarray, normal: np.ndarray, clearance_px: float) -> np.ndarray:
    """Which edge samples (pixels uv (M, 2), unit image tangents and normals (M, 2)) have
    a parallel edge beside them: another sample within clearance_px, turned by less than
    30 degrees and more than a quarter pixel off the sample's own line. Two parallel
    steps that close (a card seen nearly edge-on, a thin strip) merge in the blurred photo,
    and the steepest point of each is pushed away from the other. The collinear
    continuation of an outline, the next samples of a smooth contour and a crossing edge
    at a corner do not count: leaving out corners too cost default's worst camera 0.089
    -> 0.104 deg and changed nothing on textured."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(uv).query_pairs(clearance_px, output_type="ndarray")
    crowded = np.zeros(len(uv), dtype=bool)
    if len(pairs) == 0:
        return crowded
    i, j = pairs[:, 0], pairs[:, 1]
    apart = uv[j] - uv[i]
    parallel = np.abs(np.einsum("ij,ij->i", tangent[i], tangent[j])) > np.cos(np.radians(30.0))
    crowded[i[parallel & (np.abs(np.einsum("ij,ij->i", apart, normal[i])) > 0.25)]] = True
    crowded[j[parallel & (np.abs(np.einsum("ij,ij->i", apart, normal[j])) > 0.25)]] = True
    return crowded


def edge_pixels(camera: Camera, pts: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edge samples (M, 3) with their edges' world directions (M, 3) -> their pixels
    (M, 2), the unit image tangents of their edges (M, 2, by projecting a step along the
    edge) and the unit image normals (M, 2), the direction of the step search."""
    uv, _ = camera.world_to_pixel(pts)
    uv2, _ = camera.world_to_pixel(pts + 1e-3 * np.linalg.norm(pts - camera.centre, axis=-1, keepdims=True) * direction)
    tangent = (uv2 - uv) / np.maximum(np.linalg.norm(uv2 - uv, axis=-1, keepdims=True), 1e-12)
    return uv, tangent, np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)


def contour_sign(camera: Camera, pts: np.ndarray, outward: np.ndarray, uv: np.ndarray,
                 normal: np.ndarray) -> np.ndarray:
    """For contour samples (outward != 0): the cosine between the image normal of the
    search and the silhouette's outward direction in the image (projection of the
    surface normal), so that a uniform outward shift b of the contour moves each
    offset by b times it; zero for outlines."""
    length = np.linalg.norm(outward, axis=-1)
    on = length > 0
    out = np.zeros(len(pts))
    if not on.any():
        return out
    step = 1e-3 * np.linalg.norm(pts[on] - camera.centre, axis=-1, keepdims=True)
    uv_out, _ = camera.world_to_pixel(pts[on] + step * outward[on] / length[on, None])
    d = uv_out - uv[on]
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    out[on] = np.einsum("ij,ij->i", d, normal[on])
    return out


def edge_weights(offset: np.ndarray, strength: np.ndarray, group: np.ndarray, position: np.ndarray,
                 c: float) -> tuple[np.ndarray, np.ndarray]:
    """Targets and weights of edge samples. A straight outline (group >= 0) moves as one
    line in the image, so its offsets are fitted by a line along the edge (`position`,
    pixels; two Tukey-reweighted least-squares passes) and each sample's target becomes
    the line's value; an outline whose samples scatter about their line (texture edges
    beside a low-contrast outline) gets weight 1 / (1 + (scatter / 0.25 px)^2). Contour
    samples (group -1) keep their own offsets. All: Tukey weights with constant c, and
    steps weaker than a quarter of the median are left out. Returns (target offset,
    weight), each (M,)."""
    target = offset.copy()
    w = np.where(strength > 0.25 * np.median(strength), 1.0, 0.0)
    for g in np.unique(group[group >= 0]):
        idx = np.flatnonzero(group == g)
        if len(idx) < 6:
            w[idx] = 0.0
            continue
        A = np.stack([np.ones(len(idx)), position[idx] - position[idx].mean()], axis=-1)
        wi = w[idx].copy()
        for _ in range(2):
            coef = np.linalg.lstsq(A * wi[:, None], offset[idx] * wi, rcond=None)[0]
            res = offset[idx] - A @ coef
            wi = w[idx] * np.where(np.abs(res) < c, (1 - (res / c) ** 2) ** 2, 0.0)
        scatter = 1.4826 * np.median(np.abs(res[wi > 0])) if np.any(wi > 0) else np.inf
        target[idx] = A @ coef
        w[idx] = wi / (1 + (scatter / 0.25) ** 2)
    contour = group < 0
    w[contour] *= np.where(np.abs(offset[contour]) < c, (1 - (offset[contour] / c) ** 2) ** 2, 0.0)
    return target, w


def edge_offsets(image: np.ndarray, uv: np.ndarray, normal: np.ndarray, radius_px: float,
                 step_px: float = 0.5, nearest: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """For each image point uv (M, 2) and unit image normal (M, 2): the signed offset (M,)
    along the normal, within +-radius_px, of an intensity step of `image` (H, W, float,
    pixel centres at +0.5, bicubic: bilinear biases the peak towards the samples by up
    to 0.2 px), refined to sub-sample precision by a parabola
    through the peak of |dI/dn| (the moving-edges search of Bouthemy 1989, as in model-
    based trackers such as ViSP), and the step's strength (M,). The step is the
    strongest in the window, or with `nearest` the local maximum nearest to the
    prediction among those at least half as strong as the strongest: once close, a
    weaker outline is preferred to a stronger texture edge a pixel or two inside."""
    import cv2

    k = np.arange(-radius_px, radius_px + 1e-9, step_px)
    pos = uv[:, None, :] + k[None, :, None] * normal[:, None, :] - 0.5
    vals = cv2.remap(image.astype(np.float32), pos[..., 0].astype(np.float32), pos[..., 1].astype(np.float32),
                     cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    grad = np.abs(vals[:, 2:] - vals[:, :-2])
    if nearest:
        peak = np.zeros_like(grad, dtype=bool)
        peak[:, 1:-1] = (grad[:, 1:-1] >= grad[:, :-2]) & (grad[:, 1:-1] >= grad[:, 2:])
        peak &= grad >= 0.5 * grad.max(axis=1, keepdims=True)
        centre = (grad.shape[1] - 1) / 2
        dist = np.where(peak, np.abs(np.arange(grad.shape[1]) - centre)[None, :], np.inf)
        j = np.where(peak.any(axis=1), np.argmin(dist, axis=1), np.argmax(grad, axis=1))
    else:
        j = np.argmax(grad, axis=1)
    jc = np.clip(j, 1, grad.shape[1] - 2)
    rows = np.arange(len(uv))
    g0, g1, g2 = grad[rows, jc - 1], grad[rows, jc], grad[rows, jc + 1]
    denom = g0 - 2 * g1 + g2
    with np.errstate(divide="ignore", invalid="ignore"):
        sub = np.where(np.abs(denom) > 1e-12, 0.5 * (g0 - g2) / denom, 0.0)
    sub = np.where(j == jc, np.clip(sub, -1, 1), 0.0)
    offset = k[1:-1][j] + sub * step_px
    return offset, grad[rows, j]


def refine_camera_to_edges(camera: Camera, image: np.ndarray, edges: MeshEdges, surfaces: Surfaces,
                           iterations: int = 10, radius_px: float = 6.0, fine_px: float = 1.0,
                           coarse_image: np.ndarray | None = None) -> tuple[Camera, dict]:
    """One camera's pose refined so that the projected mesh edges (card outlines, the
    object's contour) fall on the strongest intensity steps of its photo: Gauss-Newton on
    the six pose parameters, x_cam' = Rot(omega) (R x + t) + dt, with the point-to-edge
    offsets along the image normal re-searched each iteration and Tukey weights (coarse
    to fine, see the loop). Intrinsics stay fixed. Returns the new
    camera and the RMS offset (px) and sample counts before and after.

    Outlines are fitted as lines (`edge_weights`) while the pose moves; once a fine step
    moves the edges by less than fine_px / 2 (RMS), every sample keeps its own offset,
    Tukey-weighted. The line fit pulls a whole outline in from afar, but near the pose it
    extends a texture edge found on part of an outline (a card's border row that blends
    into the floor, the block edge 1.5 px inside) to the whole outline with full weight:
    at the truth poses of fixtures/captures/default the Tukey cost of the per-sample
    offsets is lowest at the truth (views v03, v09 and, on the re-rendered ring, v11),
    while the line-target fit converged 0.11-0.35 deg away from it.

    The object's contour gets one nuisance parameter per solve, a shift of the whole
    silhouette along its outward normal (`contour_sign`): at grazing angles a glossy
    rim mirrors its background, and the visible step sits a fraction of a pixel inside
    the true contour, the same all round. Without it that bias tilts the pose."""
    from scipy.spatial.transform import Rotation

    R, t = camera.rotation.copy(), camera.translation.copy()
    info = {}
    settled = False
    for it in range(iterations):
        cam = Camera(camera.photo, camera.model, camera.width, camera.height, camera.params, R.tolist(), t.tolist())
        pts, direction, group, outward = edge_samples(edges, cam, surfaces, spacing_px=1.5, margin_px=radius_px + 2)
        if len(pts) < 30:
            info["failed"] = f"only {len(pts)} visible edge samples"
            break
        uv, tangent, normal = edge_pixels(cam, pts, direction)
        # Coarse to fine: the first half pulls in from radius_px, the second half searches
        # +-2 px and trusts only offsets within fine_px, so that texture edges next to an
        # outline (a marker card's blobs) stop pulling once the outline is found.
        coarse = it < iterations // 2
        radius = radius_px * (1 - it / max(iterations, 1)) if coarse else 2.0
        c = radius if coarse else fine_px
        searched = coarse_image if coarse and coarse_image is not None else image
        offset, strength = edge_offsets(searched, uv, normal, max(radius, 2.0), nearest=not coarse)
        r, w = edge_weights(offset, strength, group if (coarse or not settled) else np.full_like(group, -1),
                            np.einsum("ij,ij->i", uv, tangent), c)
        rim = contour_sign(cam, pts, outward, uv, normal)
        rms = float(np.sqrt(np.sum(w * r * r) / max(np.sum(w), 1e-12)))
        contour = group < 0
        if contour.any():
            info["contour_agreement"] = float(np.mean(w[contour] > 0))
        if it == 0:
            info.update(rms_px_before=rms, samples_before=int(np.sum(w > 0)))
        info.update(rms_px_after=rms, samples_after=int(np.sum(w > 0)), iterations=it + 1)
        # Jacobian of the normal offset (projected point moving along the image normal) by
        # central differences of the projection: six parameters, cheap and exact enough.
        J = np.zeros((len(pts), 7))
        J[:, 6] = rim
        h = 1e-6
        x_cam = pts @ R.T + t
        for k in range(6):
            d = np.zeros(6)
            d[k] = h
            rot = Rotation.from_rotvec(d[:3]).as_matrix()
            up = project(camera.model, camera.params, x_cam @ rot.T + d[3:])
            rot = Rotation.from_rotvec(-d[:3]).as_matrix()
            down = project(camera.model, camera.params, x_cam @ rot.T - d[3:])
            J[:, k] = np.einsum("ij,ij->i", (up - down) / (2 * h), normal)
        A = J.T @ (J * w[:, None])
        A += 1e-9 * np.trace(A) / 7 * np.eye(7)
        delta = np.linalg.solve(A, J.T @ (w * r))
        info["rim_bias_px"] = float(delta[6])
        # Once a fine step moves the edges by less than half the Tukey constant, each
        # sample keeps its own offset (no line fit; see refine_camera_to_edges' docstring).
        settled = settled or (not coarse and float(np.sqrt(np.mean((J[:, :6] @ delta[:6]) ** 2))) < 0.5 * fine_px)
        delta = delta[:6]
        rot = Rotation.from_rotvec(delta[:3]).as_matrix()
        R, t = rot @ R, rot @ t + delta[3:]
        if not coarse and np.linalg.norm(delta[:3]) < 1e-7 and np.linalg.norm(delta[3:]) < 1e-7 * np.linalg.norm(t):
            break
    out = Camera(camera.photo, camera.model, camera.width, camera.height, camera.params, R.tolist(), t.tolist(),
                 camera.registered)
    return out, info


def edge_cost(camera: Camera, image: np.ndarray, edges: MeshEdges, surfaces: Surfaces,
              fine_px: float = 1.0) -> float:
    """The robust edge cost of one pose, comparable between poses of one camera: the mean
    over every visible edge sample of Tukey's rho (c = fine_px) of its offset to the
    nearest intensity step within +-2 px, weak steps (under a quarter of the median)
    and misses counting the full rho, c^2 / 6. The per-camera refinement's own RMS is
    over the samples it keeps, so two poses that keep different samples cannot be
    ranked by it."""
    pts, direction, _, _ = edge_samples(edges, camera, surfaces, spacing_px=1.5, margin_px=4.0)
    if len(pts) < 30:
        return float("inf")
    uv, _, normal = edge_pixels(camera, pts, direction)
    offset, strength = edge_offsets(image, uv, normal, 2.0, nearest=True)
    c = fine_px
    rho = np.where(np.abs(offset) < c, c * c / 6 * (1 - (1 - (offset / c) ** 2) ** 3), c * c / 6)
    rho = np.where(strength > 0.25 * np.median(strength), rho, c * c / 6)
    return float(np.mean(rho))


def orbit(camera: Camera, centre: np.ndarray, rotvec: np.ndarray) -> Camera:
    """`camera` turned by `rotvec` (camera axes, radians) about the world point `centre`,
    which stays where it is in the camera's frame: the near-degenerate pair of one view
    (a turn and the translation that keeps the scene in place in the image)."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_rotvec(rotvec).as_matrix()
    c_cam = camera.rotation @ centre + camera.translation
    R = rot @ camera.rotation
    t = c_cam - R @ centre
    return Camera(camera.photo, camera.model, camera.width, camera.height, camera.params, R.tolist(), t.tolist(),
                  camera.registered)


def refine_camera_multistart(camera: Camera, image: np.ndarray, edges: MeshEdges, surfaces: Surfaces,
                             conf: "Conf", coarse_image: np.ndarray | None = None) -> tuple[Camera, dict]:
    """`refine_camera_to_edges`, then again from the result turned by +-conf.edge_restart_deg
    about the image's two axes (`orbit` about the object's centre), keeping the pose of
    least `edge_cost`. One view's edges fix the turn about an axis across the view only
    weakly (the translation that keeps the scene in place nearly compensates it), and
    the coarse-to-fine search can settle in a wrong basin there with as low an RMS:
    fixtures/captures/default with pose's sift_peak_threshold 0.00102 (register at
    ed490fa) left v02 0.354 deg off at RMS 0.244 px, where a start at the truth
    converges 0.060 deg off at 0.225 px, and the joint adjustment did not pull it out
    (0.252 deg; the project's CI failed on such a case). Every start is a full
    refinement (search radius conf.edge_restart_radius_px)."""
    new, info = refine_camera_to_edges(camera, image, edges, surfaces, conf.edge_iterations, conf.edge_radius_px,
                                       conf.edge_fine_px, coarse_image)
    if "failed" in info or conf.edge_restart_deg <= 0:
        return new, info
    centre = 0.5 * (surfaces.object_bounds[0] + surfaces.object_bounds[1])
    best_cost = edge_cost(new, image, edges, surfaces, conf.edge_fine_px)
    costs = [best_cost]
    d = np.radians(conf.edge_restart_deg)
    for rotvec in ((d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0)):
        start = orbit(new, centre, np.array(rotvec, np.float64))
        cand, cand_info = refine_camera_to_edges(start, image, edges, surfaces, conf.edge_iterations,
                                                 conf.edge_restart_radius_px, conf.edge_fine_px, coarse_image)
        if "failed" in cand_info:
            continue
        cost = edge_cost(cand, image, edges, surfaces, conf.edge_fine_px)
        costs.append(cost)
        if cost < best_cost:
            best_cost, new = cost, cand
            info = {**cand_info, "rms_px_before": info["rms_px_before"], "samples_before": info["samples_before"]}
    info["restart_costs"] = costs
    info["restarted"] = bool(best_cost < costs[0])
    return new, info


PRINCIPAL_POINT = {"SIMPLE_PINHOLE": (1, 2), "PINHOLE": (2, 3), "SIMPLE_RADIAL": (1, 2), "RADIAL": (1, 2),
                   "OPENCV": (2, 3)}
"""Indices of (cx, cy) in each camera model's parameters (COLMAP's order)."""


def outline_weights(outline: np.ndarray, offset: np.ndarray, sqrt_w: np.ndarray, n_edges: int,
                    min_outlines: int = 5) -> tuple[np.ndarray, dict]:
    """Tukey weights of whole straight outlines, from how far each one's line lies from
    where the current poses put it. `outline` (M,): camera index * n_edges + boundary
    edge index, -1 on the object's contour (left as it is); `offset` (M,): each sample's target
    offset (its outline's line value, pixels, see `edge_weights`); `sqrt_w` (M,): the
    samples' square-root weights. Returns the new square-root weights and a record.

    A card outline whose own border blends into the background (a dark border row on a
    dark floor) has no step of its own, and the search finds the straight edge of the
    texture block one row inside instead: a clean line, 1 to 1.5 px off, that the
    per-sample Tukey weights (c = fine_px) keep. Measured on fixtures/captures/default at
    the truth poses: 10 of 198 outlines 0.8-1.5 px off, and one card edge 0.4-1.5 px off
    in 8 of the 12 views (so the error does not average out over views); most outlines
    within 0.2 px. One such outline alone turned view v09 by 0.27 deg. Each outline is one measurement
    (its samples share one line); its weighted mean offset is its residual at the
    current poses, and outlines are weighted by Tukey's biweight (c = 4.685 robust
    standard deviations, 95 % efficiency for Gaussian residuals) of it, with the scale
    the MAD of that camera's outlines (at least `min_outlines` of them, else left as
    they are): a camera still far from its pose has every outline off, and keeps them
    all; no constant of the scene's size."""
    keys, inv = np.unique(outline, return_inverse=True)
    w = sqrt_w ** 2
    mean = np.bincount(inv, w * offset) / np.maximum(np.bincount(inv, w), 1e-300)
    line = keys >= 0
    camera = np.where(line, keys // max(n_edges, 1), -1)
    sigma = np.full(len(keys), np.inf)
    for k in np.unique(camera[line]):
        mine = camera == k
        if mine.sum() >= min_outlines:
            sigma[mine] = max(1.4826 * float(np.median(np.abs(mean[mine]))), 1e-3)
    c = 4.685 * sigma
    tukey = np.where(line & np.isfinite(c), np.where(np.abs(mean) < c, (1 - (mean / c) ** 2) ** 2, 0.0), 1.0)
    finite = np.isfinite(sigma) & line
    return sqrt_w * np.sqrt(tukey[inv]), {
        "outline_sigma_px": float(np.median(sigma[finite])) if finite.any() else float("nan"),
        "outlines": int(line.sum()), "outlines_rejected": int(np.sum(line & (tukey == 0)))}


MIN_SE_PHOTOS = 6
"""The fewest photos (clusters) for the photo-clustered SEs of self-calibrated
intrinsics (`cluster_covariance`): with fewer, the sandwich's spread is itself too
uncertain to report."""


def cluster_covariance(jac, fun: np.ndarray, cluster: np.ndarray, point_cols: tuple[int, int],
                       f_scale: float) -> np.ndarray:
    """Cluster-robust (sandwich) covariance of a robust least-squares solution, for every
    parameter but the sparse points, which are eliminated (their 3 x 3 blocks of the
    Gauss-Newton matrix, Schur complement). `jac` (N, P) sparse and `fun` (N,) at the
    solution; `cluster` (N,) integer labels of residuals whose errors may be correlated
    (joint_edge_adjustment: the rows of one photo); `point_cols` the column range of the
    points (3 per point); Huber's IRLS weights with constant f_scale. Returns the
    covariance of the other columns, in their order.

    Cov = H^-1 (sum_g s_g s_g^T) H^-1 G / (G - 1), s_g the cluster's score J_g^T w_g r_g
    and H = J^T W J: the residuals' size and their correlation within a cluster come
    from the data, not from the weights."""
    from scipy import sparse

    jac = sparse.csr_matrix(jac)
    n_par = jac.shape[1]
    a, b = point_cols
    u = np.abs(fun)
    w = np.where(u <= f_scale, 1.0, f_scale / np.maximum(u, 1e-300))
    H = (jac.T @ sparse.diags(w) @ jac).tocsc()
    labels, inv = np.unique(cluster, return_inverse=True)
    Z = sparse.csr_matrix((w * fun, (inv, np.arange(len(fun)))), shape=(len(labels), len(fun)))
    S = (Z @ jac).tocsc()  # (G, P) cluster scores
    keep = np.r_[np.arange(a), np.arange(b, n_par)]
    n_pts = (b - a) // 3
    Hcc = H[keep][:, keep].toarray()
    Sc = S[:, keep].toarray()
    if n_pts:
        Hpp = H[a:b][:, a:b].tocsr()
        blocks = np.zeros((n_pts, 3, 3))
        for j in range(3):
            for k in range(3):
                diag = Hpp.diagonal(k - j)
                blocks[:, j, k] = diag[3 * np.arange(n_pts) + min(j, k)]
        blocks += 1e-12 * np.trace(blocks, axis1=1, axis2=2)[:, None, None] * np.eye(3) + 1e-300 * np.eye(3)
        Hpp_inv = sparse.block_diag(list(np.linalg.inv(blocks)), format="csr")
        Hcp = H[keep][:, a:b].tocsr()
        K = (Hpp_inv @ Hcp.T).toarray()  # (3 n_pts, C): H_pp^-1 H_pc
        Hcc = Hcc - Hcp @ K
        Sc = Sc - S[:, a:b] @ K
    G = len(labels)
    Hinv = np.linalg.pinv(Hcc, rcond=1e-12, hermitian=True)
    return Hinv @ (Sc.T @ Sc) @ Hinv * (G / max(G - 1, 1))


def joint_edge_adjustment(cameras: list[Camera], images: list[np.ndarray], edges: MeshEdges,
                          surfaces: Surfaces, tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                          rounds: int = 3, edge_sigma_px: float = 0.25, feature_sigma_px: float = 0.7,
                          fine_px: float = 1.0, refine_intrinsics: bool = False) -> tuple[list[Camera], dict]:
    """All camera poses and the sparse points adjusted together (and with
    `refine_intrinsics` the shared intrinsics, every parameter of the model): the
    edge offsets of `refine_camera_to_edges` (searched +-2 px, Tukey c = fine_px, then
    held fixed for one solve) tie each camera to the mesh, and COLMAP's feature tracks
    (reprojection residuals) tie the cameras to each other, so that no camera is left
    with the rotation-translation trade-off of a single view. `tracks`: per sparse point
    its initial position (3,), the indices (T,) of the observing cameras and the
    observed pixels (T, 2). Solved with scipy least_squares (trf, Huber loss, sparse
    finite-difference Jacobian), `rounds` times re-searching the edges.

    The intrinsics are observable here, unlike in COLMAP's self-calibration: the mesh
    fixes the scene's 3-D shape, so a principal point offset cannot be traded for a
    turn of every camera with the structure moved to match (the near-degeneracy of an
    orbit around an object), and the straight card outlines pin the radial distortion.

    As in `refine_camera_to_edges`, outlines are fitted as lines until a round moves every
    camera's edges by less than fine_px / 2 (RMS), then each sample keeps its own offset;
    except while the intrinsics are refined, where the line targets stay (measured on the
    textured case re-rendered with an irregular ring: per-sample targets let cy run 4 px
    off, line targets keep it within 0.7 px)."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix
    from scipy.spatial.transform import Rotation

    n_cam = len(cameras)
    model, params0 = cameras[0].model, np.asarray(check_model(cameras[0].model, cameras[0].params), np.float64)
    n_par = len(params0) if refine_intrinsics else 0
    R0 = np.stack([c.rotation for c in cameras])
    t0 = np.stack([c.translation for c in cameras])
    X0 = np.array([t[0] for t in tracks]).reshape(-1, 3)
    obs_cam = np.concatenate([t[1] for t in tracks]).astype(np.int64) if tracks else np.zeros(0, np.int64)
    obs_pt = np.concatenate([np.full(len(t[1]), i) for i, t in enumerate(tracks)]) if tracks else np.zeros(0, np.int64)
    obs_uv = np.concatenate([t[2] for t in tracks]).reshape(-1, 2) if tracks else np.zeros((0, 2))
    # Parameters: 6 per camera, 3 per point, per camera the contour's rim bias, then the
    # shared intrinsics when refined.
    n_fixed = 6 * n_cam + 3 * len(X0) + n_cam
    x = np.zeros(n_fixed + n_par)
    x[6 * n_cam: 6 * n_cam + 3 * len(X0)] = X0.ravel()
    x[n_fixed:] = params0[:n_par]
    info = {"rounds": 0}
    settled = False

    def intrinsics(x):
        return x[n_fixed:] if n_par else params0

    def poses(x):
        rot = Rotation.from_rotvec(x[: 6 * n_cam].reshape(n_cam, 6)[:, :3]).as_matrix()
        dt = x[: 6 * n_cam].reshape(n_cam, 6)[:, 3:]
        if n_par:
            # A principal point moved by (a, b) px, every camera turned so that its optical
            # axis still lands on the same pixel: the near-degenerate valley of pose and
            # principal point becomes one parameter pair, which a Gauss-Newton step (and
            # scipy's damped LSMR) can follow instead of crawling along it.
            i, j = PRINCIPAL_POINT[model]
            fx, fy = intrinsic_matrix(model, x[n_fixed:])[[0, 1], [0, 1]]
            a, b = x[n_fixed + i] - params0[i], x[n_fixed + j] - params0[j]
            rot = rot @ Rotation.from_rotvec([b / fy, -a / fx, 0.0]).as_matrix()
        return np.einsum("kij,kjl->kil", rot, R0), np.einsum("kij,kj->ki", rot, t0) + dt

    for rnd in range(rounds):
        R, t = poses(x)
        params = intrinsics(x).tolist()
        e_cam, e_pts, e_normal, e_target, e_w, e_rim, e_outline, e_offset = [], [], [], [], [], [], [], []
        for k in range(n_cam):
            cam = Camera("", model, cameras[k].width, cameras[k].height, params, R[k].tolist(), t[k].tolist())
            pts, direction, group, outward = edge_samples(edges, cam, surfaces, spacing_px=1.5, margin_px=4.0)
            if len(pts) == 0:
                continue
            uv, tangent, normal = edge_pixels(cam, pts, direction)
            offset, strength = edge_offsets(images[k], uv, normal, 2.0, nearest=True)
            offset, w = edge_weights(offset, strength, group if not settled else np.full_like(group, -1),
                                     np.einsum("ij,ij->i", uv, tangent), fine_px)
            rim = contour_sign(cam, pts, outward, uv, normal)
            keep = w > 0
            e_outline.append(np.where(group[keep] >= 0, group[keep] + k * len(edges.a), -1))
            e_offset.append(offset[keep])
            e_rim.append(rim[keep])
            e_cam.append(np.full(keep.sum(), k))
            e_pts.append(pts[keep])
            e_normal.append(normal[keep])
            e_target.append(uv[keep] + offset[keep, None] * normal[keep])
            e_w.append(np.sqrt(w[keep]))
        e_cam, e_pts = np.concatenate(e_cam), np.concatenate(e_pts)
        e_normal, e_target, e_w = np.concatenate(e_normal), np.concatenate(e_target), np.concatenate(e_w)
        e_rim = np.concatenate(e_rim)
        e_w, outline_info = outline_weights(np.concatenate(e_outline), np.concatenate(e_offset), e_w, len(edges.a))
        info.update(outline_info)

        def residuals(x):
            R, t = poses(x)
            params = intrinsics(x)
            X = x[6 * n_cam: 6 * n_cam + 3 * len(X0)].reshape(-1, 3)
            ue = project(model, params, np.einsum("nij,nj->ni", R[e_cam], e_pts) + t[e_cam])
            bias = x[6 * n_cam + 3 * len(X0): n_fixed][e_cam] * e_rim
            re = e_w * (np.einsum("ij,ij->i", ue - e_target, e_normal) + bias) / edge_sigma_px
            uf = project(model, params, np.einsum("nij,nj->ni", R[obs_cam], X[obs_pt]) + t[obs_cam])
            return np.concatenate([re, ((uf - obs_uv) / feature_sigma_px).ravel()])

        n_e, n_o = len(e_cam), len(obs_cam)
        sparsity = lil_matrix((n_e + 2 * n_o, len(x)), dtype=np.int8)
        rows_f = n_e + 2 * np.arange(n_o)
        for j in range(6):
            sparsity[np.arange(n_e), 6 * e_cam + j] = 1
            sparsity[rows_f, 6 * obs_cam + j] = 1
            sparsity[rows_f + 1, 6 * obs_cam + j] = 1
        sparsity[np.arange(n_e), 6 * n_cam + 3 * len(X0) + e_cam] = 1
        for j in range(3):
            sparsity[rows_f, 6 * n_cam + 3 * obs_pt + j] = 1
            sparsity[rows_f + 1, 6 * n_cam + 3 * obs_pt + j] = 1
        if n_par:
            sparsity[:, n_fixed:] = 1
        r_start = residuals(x)
        # With the intrinsics refined, the trust-region steps are solved to 1e-12 (LSMR's
        # tolerances; scipy's default is loose): the principal point and the cameras'
        # common turn form a long, flat valley, which inexact steps crawl along. On
        # glossy_unknown through COLMAP every round used its 30 evaluations and left cy
        # 1.9 px off (119.9 against 118.1) with every camera pitched 0.3 deg; solved
        # tightly the rounds converge, to cx, cy = 157.8, 118.0 (truth 157.5, 118.1).
        # With the intrinsics held (fixtures/captures/default) the tight solve converges
        # too, to a lower cost but worse poses (worst photo 0.093 -> 0.137 deg): the
        # edge and track terms' own bias of about 0.1 deg, which the loose steps do not
        # reach; they are kept there until that bias is traced.
        tight = {"atol": 1e-12, "btol": 1e-12, "maxiter": 20000} if n_par else {}
        sol = least_squares(residuals, x, jac_sparsity=sparsity, method="trf", loss="huber", f_scale=2.0,
                            x_scale="jac", max_nfev=30, tr_options=tight)
        R_new, t_new = poses(sol.x)
        moved = project(model, intrinsics(sol.x), np.einsum("nij,nj->ni", R_new[e_cam], e_pts) + t_new[e_cam]) - \
            project(model, intrinsics(x), np.einsum("nij,nj->ni", R[e_cam], e_pts) + t[e_cam])
        moved = np.linalg.norm(moved, axis=-1)
        worst = max(float(np.sqrt(np.mean(moved[e_cam == k] ** 2))) for k in np.unique(e_cam))
        # Per-sample targets from the round after every camera's edges moved less than
        # fine_px / 2 (see refine_camera_to_edges), but not while the shared intrinsics are
        # refined: on the textured case
        # (self-calibrated), per-sample targets let the principal point run off (cy 121.3
        # px against the truth's 117.0; with line targets 117.7).
        settled = settled or (worst < 0.5 * fine_px and not n_par)
        if settled and "settled_round" not in info:
            info["settled_round"] = rnd + 1
        x = sol.x
        re = sol.fun[:n_e] * edge_sigma_px / np.maximum(e_w, 1e-12)
        info.update(rounds=rnd + 1, edge_samples=int(n_e), feature_observations=int(n_o),
                    edge_rms_px=float(np.sqrt(np.mean(re ** 2))) if n_e else float("nan"),
                    feature_rms_px=float(np.sqrt(np.mean((sol.fun[n_e:] * feature_sigma_px) ** 2))) if n_o else float("nan"),
                    cost_before=float(np.sum(r_start ** 2)), cost_after=float(np.sum(sol.fun ** 2)))
    R, t = poses(x)
    params = intrinsics(x).tolist()
    if n_par:
        info["intrinsics_before"], info["intrinsics_after"] = params0.tolist(), params
        info["model"] = model
        if n_cam >= MIN_SE_PHOTOS:
            # The shared intrinsics' SEs with the photos as clusters: an edge search's
            # biases are common to a whole photo (its texture, its shading, its blur),
            # and only their spread from photo to photo shows in the data. With the
            # samples as independent (Gauss-Newton) or clustered by outline, the SEs came
            # out 3-6 times narrower than textured's errors (cy 0.24 and 0.52 px against
            # 1.45 px); clustered by photo, 0.89 px.
            cluster = np.concatenate([e_cam, np.repeat(obs_cam, 2)])
            cov = cluster_covariance(sol.jac, sol.fun, cluster, (6 * n_cam, 6 * n_cam + 3 * len(X0)), 2.0)
            info["intrinsics_se"] = np.sqrt(np.maximum(np.diag(cov)[-n_par:], 0.0)).tolist()
    if n_o:
        err = np.linalg.norm(sol.fun[n_e: n_e + 2 * n_o].reshape(-1, 2), axis=-1) * feature_sigma_px
        info["feature_px_median_per_camera"] = [float(np.median(err[obs_cam == k])) if np.any(obs_cam == k)
                                                else float("nan") for k in range(n_cam)]
    out = [Camera(c.photo, c.model, c.width, c.height, params, R[k].tolist(), t[k].tolist(), c.registered)
           for k, c in enumerate(cameras)]
    return out, info


def feature_outliers(joint: dict, conf: Conf) -> list[int]:
    """Cameras of a joint adjustment (indices) whose own feature tracks disagree with their
    poses: median reprojection above conf.max_feature_px_ratio times the median over
    the cameras and above conf.min_feature_outlier_px. Measured: default with pose's
    sift_peak_threshold 0.00097 and a sharp coarse search left one camera 8.9 deg off,
    its median 2.75 px against 0.39-0.80 px for the others; the fixtures' cameras lie
    within 0.31-0.57 px (self-calibrated included)."""
    per_camera = np.asarray(joint.get("feature_px_median_per_camera", []), np.float64)
    if len(per_camera) < 3 or not np.any(np.isfinite(per_camera)):
        return []
    limit = max(conf.max_feature_px_ratio * float(np.nanmedian(per_camera)), conf.min_feature_outlier_px)
    return [int(k) for k in np.flatnonzero(np.nan_to_num(per_camera, nan=0.0) > limit)]


def edge_photos(path: Path, *blur_px: float) -> list[np.ndarray]:
    """A photo for the edge searches, read once and blurred by each of blur_px (Gaussian
    sigmas): linear/<view>.exr's luminance, clipped or invalid pixels keeping their (capped)
    value (an edge is still an edge), or pose's 8-bit PNG."""
    import cv2

    from stages.pose import read_linear_view

    if path.suffix == ".exr":
        grey = np.nan_to_num(read_linear_view(path)[0], nan=0.0)
    else:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise CaptureError(f"{path}: missing; re-run the pose stage")
    grey = grey.astype(np.float32)
    return [cv2.GaussianBlur(grey, (0, 0), sigma) for sigma in blur_px]


def refine_with_edges(recon, surfaces: Surfaces, capture: Capture, images: dict[str, Path],
                      conf: Conf, refine_intrinsics: bool = False) -> tuple[dict, list[str]]:
    """`refine_camera_to_edges` for every registered image of a reconstruction already in
    the mesh frame. `images` maps COLMAP image names to photos: linear/<view>.exr (linear
    luminance, where a pixel-integrated step has its steepest point on the edge itself)
    or pose's 8-bit PNGs when linearize has not run; blurred by conf.edge_blur_px so the
    step search sees a smooth profile. A camera whose refinement fails or ends above
    conf.max_edge_rms_px keeps its pose, with a warning. With `refine_intrinsics` (and
    conf.joint_intrinsics) the joint adjustment refines the shared camera too. Modifies
    `recon` in place."""
    import pycolmap

    edges = mesh_edges([read_mesh(capture.mesh)] + [read_mesh(p) for p in capture.context])
    before, after, moved_deg, warnings, refined, agreement = [], [], [], [], [], []
    restarted = 0
    for img in recon.images.values():
        if not img.has_pose:
            continue
        image, coarse = edge_photos(images[img.name], conf.edge_blur_px, conf.edge_coarse_blur_px)
        cam = recon.cameras[img.camera_id]
        pose = img.cam_from_world()
        camera = Camera(img.name, cam.model.name, cam.width, cam.height, list(cam.params),
                        pose.rotation.matrix().tolist(), np.asarray(pose.translation).tolist())
        new, info = refine_camera_multistart(camera, image, edges, surfaces, conf, coarse)
        restarted += bool(info.get("restarted"))
        if "contour_agreement" in info:
            agreement.append(info["contour_agreement"])
        if "failed" in info or info["rms_px_after"] > conf.max_edge_rms_px:
            why = info.get("failed") or f"RMS offset {info['rms_px_after']:.2f} px > {conf.max_edge_rms_px} px"
            warnings.append(f"edge refinement of {img.name} not used: {why}")
            continue
        before.append(info["rms_px_before"])
        after.append(info["rms_px_after"])
        refined.append((img, camera, new, image))
    if agreement and np.median(agreement) < conf.min_contour_agreement:
        raise StageError(
            f"registration: the object's silhouette in the photos does not match {capture.mesh}: after fitting "
            f"each camera to the meshes' edges, only a median {np.median(agreement):.2f} of the contour samples "
            f"find an intensity edge within {conf.edge_fine_px} px (need {conf.min_contour_agreement}; per photo "
            f"{np.round(agreement, 2).tolist()}). Is it the mesh of the object photographed?")
    joint = {}
    if conf.joint_adjustment and len(refined) >= 2:
        index = {img.image_id: k for k, (img, _, _, _) in enumerate(refined)}
        tracks = []
        for p in recon.points3D.values():
            els = [e for e in p.track.elements if e.image_id in index]
            if len(els) < 2 or p.error > conf.max_point_error_px:
                continue
            cams = np.array([index[e.image_id] for e in els])
            uv = np.array([recon.image(e.image_id).points2D[e.point2D_idx].xy for e in els])
            tracks.append((np.asarray(p.xyz), cams, uv))
        # Only tracks whose point lies on a mesh (within the registration's inlier distance)
        # tie the cameras: a glossy object's reflections and a homography-guided match
        # off every card triangulate where no surface is, and their tracks pull the poses.
        # Measured on fixtures/captures/default (85 of 500 tracks off the surfaces): the
        # joint adjustment started at the truth drifted to 0.133 deg (worst photo) over
        # 25 rounds with them and to 0.090 without; from the per-camera fits, at 8
        # rounds, worst 0.104 -> 0.093 deg, mean 0.061 -> 0.054.
        off_surface = 0
        if tracks:
            xyz = np.array([t[0] for t in tracks])
            q, _, _ = surfaces.closest(xyz)
            near = np.linalg.norm(xyz - q, axis=-1) < conf.inlier_fraction_of_size * surfaces.object_size
            off_surface = int(np.sum(~near))
            tracks = [t for t, k in zip(tracks, near) if k]
        def adjust(starts):
            return joint_edge_adjustment(starts, [r[3] for r in refined], edges, surfaces, tracks,
                                         rounds=conf.joint_rounds, edge_sigma_px=conf.joint_edge_sigma_px,
                                         feature_sigma_px=conf.joint_feature_sigma_px,
                                         refine_intrinsics=refine_intrinsics and conf.joint_intrinsics)

        adjusted, joint = adjust([r[2] for r in refined])
        names = [img.name for img, _, _, _ in refined]
        bad = feature_outliers(joint, conf)
        if bad:
            # A camera whose own feature tracks disagree with its pose was fitted to the
            # wrong edges: fit it again from COLMAP's pose with a smoother coarse search,
            # then adjust again. (Restarted at COLMAP's pose alone, the joint adjustment,
            # whose edge search reaches 2 px, hardly moves it: COLMAP's points agree with it.
            # Measured on default, a camera turned 8 deg: 1.52 -> 1.24 deg.)
            log.info("registration: the poses of %s disagree with their feature tracks after the edge fits; "
                     "fitting them again from COLMAP's poses", ", ".join(names[k] for k in bad))
            starts = list(adjusted)
            for k in bad:
                img, camera, _, image = refined[k]
                smoother, = edge_photos(images[img.name], 2 * conf.edge_coarse_blur_px)
                starts[k], _ = refine_camera_multistart(camera, image, edges, surfaces, conf, smoother)
            adjusted, joint = adjust(starts)
            joint["refitted"] = [names[k] for k in bad]
            bad = feature_outliers(joint, conf)
        joint["tracks_off_surface"] = off_surface
        for k in bad:
            img = refined[k][0]
            per_camera = joint["feature_px_median_per_camera"]
            warnings.append(
                f"{img.name} left unregistered: its pose disagrees with its own feature tracks (median reprojection "
                f"{per_camera[k]:.2f} px against a median {np.nanmedian(per_camera):.2f} px over the photos) "
                "after fitting the meshes' edges, twice; it sees the edges of something else (or the mesh is "
                "wrong there)")
            recon.deregister_frame(img.frame_id)
        refined = [(img, camera, new, image) for k, ((img, camera, _, image), new) in enumerate(zip(refined, adjusted))
                   if k not in bad]
        if "intrinsics_after" in joint:
            for cam_id in {img.camera_id for img, _, _, _ in refined}:
                recon.cameras[cam_id].params = np.asarray(joint["intrinsics_after"], np.float64)
    for img, camera, new, _ in refined:
        moved_deg.append(rotation_angle_deg(new.rotation, camera.rotation))
        img.frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(new.rotation), new.translation)
    metrics = {"edge_refined": len(refined), "edge_restarts_kept": restarted,
               "contour_agreement": float(np.median(agreement)) if agreement else float("nan"),
               "edge_rms_px_before": float(np.median(before)) if before else float("nan"),
               "edge_rms_px_after": float(np.median(after)) if after else float("nan"),
               "edge_rotation_change_deg_max": float(max(moved_deg)) if moved_deg else 0.0}
    metrics.update({f"joint_{k}": v for k, v in joint.items()})
    return metrics, warnings


# ---------------------------------------------------------------------------------------
# Symmetric layouts: the known lighting tells the alternatives apart
# ---------------------------------------------------------------------------------------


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


def object_pixels(recon, surfaces: Surfaces, images: dict[str, Path], stride: int) -> ObjectPixels:
    """`ObjectPixels` of every registered view where the first hit is the object.
    `images` maps COLMAP image names to linear/<view>.exr paths; invalid (masked)
    pixels are left out."""
    import open3d as o3d

    from stages.pose import read_linear_view

    parts = []
    for index, img in enumerate(recon.images.values()):
        if not img.has_pose or img.name not in images:
            continue
        cam = recon.cameras[img.camera_id]
        pose = img.cam_from_world()
        camera = Camera("", cam.model.name, cam.width, cam.height, list(cam.params),
                        pose.rotation.matrix().tolist(), np.asarray(pose.translation).tolist())
        lum, mask, _ = read_linear_view(images[img.name])
        if lum.shape != (cam.height, cam.width):
            raise CaptureError(f"{images[img.name]}: {lum.shape[1]}x{lum.shape[0]} but COLMAP's camera is "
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
    from pipeline.reflect.irradiance import irradiance
    from pipeline.reflect.sh import sh_evaluate, sh_project_latlong
    from stages.pose import LUMA_709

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
    changes the luminance far more than the light does (measured with cells of 1/80 of
    the object's size, the true turn's best R^2: textured 0.15 with them, 0.20 without;
    default 0.18 and 0.37; the wrong turns' stayed under 0.07). The trim depends on the
    photos alone, so it is the same for every candidate. Frames as in
    `photometric_choice`."""
    from pipeline.reflect.sh import sh_evaluate, sh_project_latlong
    from stages.pose import LUMA_709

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


def fit_numbers(fit: dict, size: float, tau: float) -> str:
    """The residuals of a fit, in words, for logs and errors: finite numbers only (an
    RMS over no inliers or a fraction of no points is said in words, with the median
    distance of all points, which always exists)."""
    count = len(fit["distances"])
    median = (f"median point-to-surface distance {fit['median']:.4g} mesh units "
              f"({100 * fit['median'] / size:.3f}% of the object size {size:.4g})")
    if fit["inlier"].any():
        inliers = (f"RMS point-to-surface {fit['rms']:.4g} mesh units ({100 * fit['rms'] / size:.3f}% of the "
                   f"object size) over the inliers, inlier fraction {fit['inlier_fraction']:.3f} of {count} "
                   f"points within {tau:.4g}, {median}")
    else:
        inliers = (f"none of the {count} sparse points lies within {tau:.4g} of a surface facing its cameras, "
                   f"{median}")
    if fit["object_region_points"]:
        region = (f"object-region inliers {fit['object_inlier_fraction']:.3f} of "
                  f"{fit['object_region_points']} points")
    else:
        region = "no point in the object's region"
    if fit["context_plane_points"]:
        region += f" ({fit['context_plane_points']} more on the context's planes beyond its faces, left out)"
    return f"{inliers}, {region}"


def verify_fit(fit: dict, size: float, conf: Conf, where: str) -> list[str]:
    """Refuse a registration that does not fit (StageError with the numbers): too few
    inliers, too large an RMS, or an object region whose points do not lie on the object
    mesh (a wrong mesh). Returns warnings for what could not be checked; too few points
    around the object to check it is the stage's to say (`run`: the silhouette check of
    the edge refinement may check it instead)."""
    numbers = fit_numbers(fit, size, conf.inlier_fraction_of_size * size)
    if fit["inlier_fraction"] < conf.min_inlier_fraction or fit["rms"] / size > conf.max_rms_fraction:
        raise StageError(
            f"{where} does not fit: {numbers} (need inlier fraction >= {conf.min_inlier_fraction} and RMS <= "
            f"{100 * conf.max_rms_fraction:.2f}% of the size). Check that the meshes are the ones photographed "
            f"and that pose registered enough photos. A glossy object's reflections, matched as features, can "
            f"also bend the SfM model itself (measured on a synthetic glossy sphere: COLMAP's camera centres "
            f"20-100 % of their distance off the truth's after the best similarity): then give the poses "
            f"([poses] path in capture.toml) or add textured markers around the object")
    if fit["object_region_points"] >= conf.min_object_points and \
            fit["object_inlier_fraction"] < conf.min_object_inlier_fraction:
        raise StageError(
            f"{where}: the sparse points around the object do not lie on the object mesh: {numbers} (need "
            f"object-region inliers >= {conf.min_object_inlier_fraction}). Is it the mesh of the object photographed?")
    warnings = []
    if fit["inside_object_points"] >= conf.min_object_points and fit["inside_object_points"] > fit["object_points"]:
        warnings.append(f"{fit['inside_object_points']} sparse points lie inside the object mesh (and "
                        f"{fit['object_points']} on it): reflections on a glossy surface, or a mesh larger than the "
                        f"object; they were left out of the shape check")
    if fit["context_plane_points"] >= conf.min_object_points:
        warnings.append(f"{fit['context_plane_points']} sparse points near the object lie off every surface on the "
                        f"plane of the context (past its faces' edges): matches that fit the context plane's "
                        f"homography, not the object; they were left out of the shape check")
    return warnings


def known_envmap(capture: Capture, out_dir: Path) -> np.ndarray | None:
    """The capture's known lighting in the world frame and photo units (capture.toml
    [lighting] envmap, or the calib probe's map when it has been made), else None."""
    from pipeline.reflect.latlong import load_envmap

    light = capture.conf.lighting
    if capture.envmap is not None:
        return load_envmap(capture.envmap, light.scale, light.rotation_deg)
    probe = Path(out_dir) / "calib" / "probe.exr"
    if capture.probe is not None and probe.is_file():
        return load_envmap(probe, light.scale, light.rotation_deg)
    return None


def silhouette_scores(candidates: list[Similarity], recon, surfaces: Surfaces, object_mesh: Path,
                      images: dict[str, Path], max_views: int = 6, radius_px: float = 3.0) -> list[float]:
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


def resolve_symmetry(sim: Similarity, fit: dict, recon, surfaces: Surfaces, pose: dict, capture: Capture,
                     out_dir: Path, conf: Conf, points: np.ndarray,
                     views: np.ndarray) -> tuple[Similarity, dict, dict, list[str]]:
    """When symmetric alternatives fit the sparse points as well as `sim`, pick one: first
    by the object's silhouette in the photos (`silhouette_scores`: those within
    conf.silhouette_margin of the best stay), then by the known lighting
    (`photometric_decision`); without known lighting (or linear photos), keep one and warn
    that the turn about the symmetry axis is not determined. Returns the chosen
    similarity, its fit, the ambiguity record and warnings; StageError when the lighting
    cannot separate the candidates either (or conf.on_ambiguity is "error")."""
    import pycolmap

    alts = fit["alternatives"]
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    # Every candidate refined alike on all points, so that none looks better for being
    # better converged (the best one was; its turns were only roughly).
    candidates = [sim] + [similarity_icp(points, surfaces, a["similarity"], conf.icp_iterations, tau, 0.1 * size,
                                         views=views)[0] for a in alts]
    turns = [0.0] + [a["rotation_from_best_deg"] for a in alts]
    margin_m = conf.object_margin_fraction * size
    inliers = [fit_residuals(points, surfaces, c, tau, margin_m, views)["inlier_fraction"] for c in candidates]
    record = {"candidates": len(candidates), "turns_deg": turns,
              "axes": [None] + [a["axis"] for a in alts], "inlier_fractions": inliers}
    what = (f"{len(candidates)} registrations related by turns of "
            f"{sorted({round(a['rotation_from_best_deg'], 1) for a in alts})} deg fit the sparse points equally "
            f"well (inlier fractions {np.round(record['inlier_fractions'], 3).tolist()}): the object and context "
            f"are symmetric")
    envmap = known_envmap(capture, out_dir)
    images = {v["image"]: Path(out_dir) / "linear" / f"{v['view']}.exr" for v in pose["views"]}
    have_linear = all(p.is_file() for p in images.values())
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
        px = object_pixels(view, surfaces, images, stride=2)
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
    new_fit["hypotheses"], new_fit["alternatives"] = fit["hypotheses"], alts
    return chosen, new_fit, record, warnings


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Register the pose stage's COLMAP model to the meshes; write OUT/cameras.json and
    OUT/register/register.json."""
    import pycolmap

    out_dir = Path(out_dir)
    if conf.pose_refinement not in POSE_REFINEMENTS:
        raise CaptureError(f"register option pose_refinement: {conf.pose_refinement!r} is not one of "
                           f"{', '.join(POSE_REFINEMENTS)}")
    if conf.on_ambiguity not in ON_AMBIGUITY:
        raise CaptureError(f"register option on_ambiguity: {conf.on_ambiguity!r} is not one of {', '.join(ON_AMBIGUITY)}")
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
    points, views = reliable_points(recon, conf.min_track_length, conf.max_point_error_px)
    if len(points) < 10:
        raise StageError(f"{sparse}: only {len(points)} sparse points; too few to register to the mesh")
    surfaces = load_surfaces(capture.mesh, capture.context, conf.target_samples, conf.seed)
    size = surfaces.object_size
    tau = conf.inlier_fraction_of_size * size
    sim, fit = register_points(points, surfaces, conf, views)
    t_global = time.perf_counter() - t0

    posed = sum(im.has_pose for im in recon.images.values())
    warnings = verify_fit(fit, size, conf, f"registration of {sparse} ({posed} of {len(capture.views)} photos posed, "
                                           f"{len(points)} of {len(recon.points3D)} sparse points seen in >= "
                                           f"{conf.min_track_length} photos within {conf.max_point_error_px} px) "
                                           f"to {capture.mesh.name}")
    object_points = fit["object_region_points"]
    ambiguity = None
    if fit["alternatives"]:
        sim, fit, ambiguity, more = resolve_symmetry(sim, fit, recon, surfaces, pose, capture, out_dir, conf,
                                                     points, views)
        warnings += more
    t_symmetry = time.perf_counter() - t0 - t_global
    metrics = {
        "scale": sim.scale,
        "rms": fit["rms"], "rms_fraction_of_size": fit["rms"] / size,
        "median_distance": fit["median"],
        "inlier_fraction": fit["inlier_fraction"], "inlier_distance": tau,
        "object_size": size,
        "object_region_points": fit["object_region_points"],
        "object_inlier_fraction": fit["object_inlier_fraction"],
        "inside_object_points": fit["inside_object_points"],
        "context_plane_points": fit["context_plane_points"],
        "symmetric_alternatives": len(fit["alternatives"]),
    }
    recon.transform(pycolmap.Sim3d(sim.scale, pycolmap.Rotation3d(sim.R), sim.t))
    if conf.pose_refinement == "surface":
        metrics.update(refine_with_surface(recon, surfaces, tau, bool(pose.get("camera", {}).get("refine", False))))
    elif conf.pose_refinement == "edges":
        linear = {v["image"]: out_dir / "linear" / f"{v['view']}.exr" for v in pose["views"]}
        if not all(p.is_file() for p in linear.values()):
            linear = {v["image"]: out_dir / "pose" / "images" / v["image"] for v in pose["views"]}
        edge_info, more = refine_with_edges(recon, surfaces, capture, linear, conf,
                                            bool(pose.get("camera", {}).get("refine", False)))
        metrics.update(edge_info)
        warnings += more
    if object_points < conf.min_object_points:
        # Too few sparse points around the object to check its mesh (a glossy or plain object
        # gives SIFT nothing to hold); the edge refinement's silhouette check, which refuses a
        # median contour agreement under conf.min_contour_agreement, may have checked it.
        agreement = metrics.get("contour_agreement", float("nan"))
        if np.isfinite(agreement):
            log.info("registration: %d sparse points on the object; its shape was checked by its silhouette "
                     "in the photos instead (median contour agreement %.2f)", object_points, agreement)
        else:
            warnings.append(f"only {object_points} sparse points on or outside the object: the sparse points did "
                            f"not check its shape, only the context's, and no silhouette check ran either")
    if pose.get("camera", {}).get("source") == "self-calibrated":
        warnings.append(self_calibration_warning(metrics))
    cameras = cameras_from_reconstruction(recon, pose, capture)
    save_cameras(out_dir / "cameras.json", cameras)
    registered = sum(c.registered for c in cameras)
    result = StageResult(
        "register", outputs={"cameras": "cameras.json", "record": "register/register.json"},
        counts={"photos": len(cameras), "registered": registered, "points": len(points),
                "hypotheses": len(fit["hypotheses"])},
        metrics={**metrics, "seconds": time.perf_counter() - t0, "seconds_global_and_icp": t_global,
                 "seconds_symmetry": t_symmetry},
        warnings=warnings,
    )
    log.info("registered to %s: %s", capture.mesh.name, fit_numbers(fit, size, tau))
    alternatives = [{k: v for k, v in a.items() if k not in ("similarity", "fit")} for a in fit["alternatives"]]
    write_record(record, fp, result, similarity=sim.to_json(), hypotheses=fit["hypotheses"],
                 alternatives=alternatives, ambiguity=ambiguity, conf=dataclasses.asdict(conf))
    return result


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
    return text + ("; measured on two fixtures of ten 320 x 240 photos, the worst camera turned 0.19 and 0.26 deg, "
                   "against 0.07-0.09 deg with known intrinsics. Calibrate the camera (calib/charuco) for better poses")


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


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m stages.register DATA --out OUT`: the same as `python -m pipeline register`
    (one command line for every stage: options, presets, exit codes)."""
    import sys

    from pipeline.__main__ import main as pipeline_main

    return pipeline_main(["register", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
