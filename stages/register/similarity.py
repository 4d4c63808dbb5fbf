"""The similarity x_mesh = s R x_sfm + t, its scaled point-to-plane ICP onto the
mesh surfaces, the residuals of a fit and the checks that refuse one."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from core.errors import StageError

from .conf import Conf
from .surfaces import Surfaces

log = logging.getLogger("pipeline.register")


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


@dataclass(frozen=True)
class IcpInfo:
    """How one `similarity_icp` run ended."""

    iterations: int
    """Gauss-Newton steps taken."""
    converged: bool
    """The step became negligible, or no halving of it lowered the cost."""
    step_halvings: int
    """Halvings of the steps, over all iterations."""
    final_gate: float
    """The last gate tau (mesh units): points farther from a surface were left out."""
    diverged: bool = False
    """A step would have taken the scale out of its range; the state before it is returned."""


@dataclass(frozen=True)
class Fit:
    """Residuals of aligned points against the surfaces (`fit_residuals`), mesh units."""

    distances: np.ndarray
    """(N,) each point's distance to its closest surface point."""
    front: np.ndarray
    """(N,) whether that surface faces the point's cameras (all True without view directions)."""
    inlier: np.ndarray
    """(N,) within the inlier distance of a surface facing its cameras."""
    inlier_fraction: float
    rms: float
    """The inliers' RMS distance (inf without inliers)."""
    median: float
    """The median distance of all points (inf without points)."""
    object_region_points: int
    """Points in the object's region that the object check counts (see `fit_residuals`)."""
    object_inlier_fraction: float
    """The fraction of those on the object's surface (nan without any)."""
    object_points: int
    """Inliers on the object."""
    inside_object_points: int
    """Points in the object's region inside the object (left out of the check)."""
    context_plane_points: int
    """Points in the object's region on a context face's plane past the face (left out)."""
    context_points: int
    """Inliers on the context."""
    back_facing_points: int
    """Points within the inlier distance of a face turned away from their cameras."""


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the rotation taking Rb to Ra, degrees."""
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def similarity_icp(points: np.ndarray, surfaces: Surfaces, init: Similarity, iterations: int,
                   inlier_distance: float, max_distance: float, max_scale_change: float = 1.5,
                   views: np.ndarray | None = None) -> tuple[Similarity, IcpInfo]:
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
    iteration (`IcpInfo.diverged`): the scale hypotheses cover that range already. With
    `views` (N, 3), the directions from each point towards its cameras, a point whose
    closest face turns its back to them is left out: it cannot lie on that face.
    A step is taken only if it lowers the Huber cost capped at the gate (else it is
    halved; when no halving lowers it, `IcpInfo.converged`): points crossing a card's edge
    change residual type, and undamped steps cycled there without converging.
    The linearised residual of the update x' = c + e^sigma Rot(omega)(x - c) + dt about
    the target centroid c is [n.(x - q) + sigma n.(q - c) + omega.((x - c) x n) + n.dt] / s.
    """
    from scipy.spatial.transform import Rotation

    s, R, t = float(init.scale), np.array(init.R, dtype=np.float64), np.array(init.t, dtype=np.float64)
    c = surfaces.samples.mean(axis=0)
    tau = max_distance
    steps, converged, halvings, diverged = 0, False, 0, False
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
        steps = it + 1
        # Step control: the linearisation holds only while no point crosses a card's edge
        # (where its residual switches from point-to-plane to point-to-edge), so a full
        # step can overshoot, and undamped steps then cycle without converging (yaw on flat
        # cards wanders: bench/README.md, "register's options"). A step is taken only if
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
            halvings += 1
        else:
            converged = True     # no step along the Gauss-Newton direction lowers the cost
            break
        if not 1 / max_scale_change < s1 / init.scale < max_scale_change:
            # Stop before the step that leaves the range: the last good state is returned.
            diverged = True
            break
        s, R, t = s1, R1, t1
        x, q, n, dist, front = trial
        step = abs(sigma) + np.linalg.norm(omega) + np.linalg.norm(dt) / max(surfaces.object_size, 1e-30)
        if step < 1e-7:
            converged = True
            break
    return Similarity(s, R, t), IcpInfo(steps, converged, halvings, tau, diverged)


def fit_residuals(points: np.ndarray, surfaces: Surfaces, sim: Similarity, inlier_distance: float,
                  margin: float, views: np.ndarray | None = None) -> Fit:
    """Residuals of aligned points against the surfaces, in mesh units (`Fit`).

    The distances (N,), the inlier mask, the overall inlier fraction, the inliers'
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
      plane where no card is: under the object, hidden behind it, and between the cards,
      and would refuse the right mesh (bench/README.md, "register's options"). A wrong
      object mesh is still seen by the object's own points, which lie on the object, not
      on the context's plane.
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
    return Fit(
        distances=dist,
        front=front,
        inlier=inlier,
        inlier_fraction=float(inlier.mean()) if len(dist) else 0.0,
        rms=float(np.sqrt(np.mean(dist[inlier] ** 2))) if inlier.any() else float("inf"),
        median=float(np.median(dist)) if len(dist) else float("inf"),
        object_region_points=n_region,
        object_inlier_fraction=float(on_object[region].mean()) if n_region else float("nan"),
        object_points=int(on_object.sum()),
        inside_object_points=int((inside & near).sum()),
        context_plane_points=int(on_plane.sum()),
        context_points=int(on_context.sum()),
        back_facing_points=int(((dist < inlier_distance) & ~front).sum()),
    )


def fit_numbers(fit: Fit, size: float, tau: float) -> str:
    """The residuals of a fit, in words, for logs and errors: finite numbers only (an
    RMS over no inliers or a fraction of no points is said in words, with the median
    distance of all points, which always exists)."""
    count = len(fit.distances)
    median = (f"median point-to-surface distance {fit.median:.4g} mesh units "
              f"({100 * fit.median / size:.3f}% of the object size {size:.4g})")
    if fit.inlier.any():
        inliers = (f"RMS point-to-surface {fit.rms:.4g} mesh units ({100 * fit.rms / size:.3f}% of the "
                   f"object size) over the inliers, inlier fraction {fit.inlier_fraction:.3f} of {count} "
                   f"points within {tau:.4g}, {median}")
    else:
        inliers = (f"none of the {count} sparse points lies within {tau:.4g} of a surface facing its cameras, "
                   f"{median}")
    if fit.object_region_points:
        region = (f"object-region inliers {fit.object_inlier_fraction:.3f} of "
                  f"{fit.object_region_points} points")
    else:
        region = "no point in the object's region"
    if fit.context_plane_points:
        region += f" ({fit.context_plane_points} more on the context's planes beyond its faces, left out)"
    return f"{inliers}, {region}"


def verify_fit(fit: Fit, size: float, conf: Conf, where: str, object_in_view: float = 1.0) -> list[str]:
    """Refuse a registration that does not fit (StageError with the numbers): too few
    inliers, too large an RMS, fewer photos than conf.min_object_in_view seeing the
    object (`object_in_view`, `SfmViews.object_in_view`), or an object region whose
    points do not lie on the object mesh (a wrong mesh). Returns warnings for what could not be checked; too few points
    around the object to check it is the stage's to say (`run`: the silhouette check of
    the edge refinement may check it instead)."""
    numbers = fit_numbers(fit, size, conf.inlier_fraction_of_size * size)
    if fit.inlier_fraction < conf.min_inlier_fraction or fit.rms / size > conf.max_rms_fraction:
        raise StageError(
            f"{where} does not fit: {numbers} (need inlier fraction >= {conf.min_inlier_fraction} and RMS <= "
            f"{100 * conf.max_rms_fraction:.2f}% of the size). Check that the meshes are the ones photographed "
            f"and that pose registered enough photos. A glossy object's reflections, matched as features, can "
            f"also bend the SfM model itself, far beyond what a similarity can take onto the mesh: then give the "
            f"poses ([poses] path in capture.toml) or add textured markers around the object")
    if object_in_view < conf.min_object_in_view:
        raise StageError(
            f"{where} does not hold: the similarity that fits the sparse points best ({numbers}) leaves the object "
            f"out of {100 * (1 - object_in_view):.0f} % of the photos (need it in at least "
            f"{100 * conf.min_object_in_view:.0f} %), and no similarity under which the photos see it fits them. "
            f"The points lie on props that fit their meshes in many places (flat cards alone, a plane); add "
            f"props of distinct sizes and heights, texture on the object, or give the poses in capture.toml [poses]")
    if fit.object_region_points >= conf.min_object_points and \
            fit.object_inlier_fraction < conf.min_object_inlier_fraction:
        raise StageError(
            f"{where}: the sparse points around the object do not lie on the object mesh: {numbers} (need "
            f"object-region inliers >= {conf.min_object_inlier_fraction}). Is it the mesh of the object photographed?")
    warnings = []
    if fit.inside_object_points >= conf.min_object_points and fit.inside_object_points > fit.object_points:
        warnings.append(f"{fit.inside_object_points} sparse points lie inside the object mesh (and "
                        f"{fit.object_points} on it): reflections on a glossy surface, or a mesh larger than the "
                        f"object; they were left out of the shape check")
    if fit.context_plane_points >= conf.min_object_points:
        warnings.append(f"{fit.context_plane_points} sparse points near the object lie off every surface on the "
                        f"plane of the context (past its faces' edges): matches that fit the context plane's "
                        f"homography, not the object; they were left out of the shape check")
    return warnings


def object_check_warnings(object_points: int, contour_agreement: float, conf: Conf) -> list[str]:
    """A warning when neither the sparse points nor the silhouette checked the object's
    mesh. With fewer than conf.min_object_points sparse points around the object (a
    glossy or plain object gives SIFT nothing to hold) `verify_fit` could not check it;
    the edge refinement's silhouette check, which refuses a median `contour_agreement`
    under conf.min_contour_agreement, may have checked it instead (nan: it did not run)."""
    if object_points >= conf.min_object_points:
        return []
    if np.isfinite(contour_agreement):
        log.info("registration: %d sparse points on the object; its shape was checked by its silhouette "
                 "in the photos instead (median contour agreement %.2f)", object_points, contour_agreement)
        return []
    return [f"only {object_points} sparse points on or outside the object: the sparse points did "
            f"not check its shape, only the context's, and no silhouette check ran either"]
