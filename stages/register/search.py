"""Steps 1 and 2 of the stage: the similarity from the sparse points to the meshes
with no initial guess. Hypotheses from an exhaustive rotation search on a distance grid
and from FPFH features matched by RANSAC (Rusu et al., ICRA 2009; open3d), each refined
by ICP; then the symmetric turns of the best one that fit as well."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import StageError

from .conf import Conf
from .model import SfmViews
from .similarity import Fit, Similarity, fit_residuals, rotation_angle_deg, similarity_icp
from .surfaces import DistanceGrid, Surfaces, robust_radius


@dataclass(frozen=True)
class Alternative:
    """A symmetric turn of the best registration that fits about as well (`symmetric_alternatives`)."""

    axis: list[float]
    """The unit axis of the turn, mesh frame."""
    turn_deg: float
    """The turn tried about it (a multiple of 360 / n, n in SYMMETRY_ORDERS)."""
    rotation_from_best_deg: float
    """How far the refined turn's rotation ends from the best one's."""
    inlier_fraction: float
    rms: float
    similarity: Similarity
    """The turned registration, refined by ICP."""
    fit: Fit
    """Its residuals on the points it was refined on."""

    def to_json(self) -> dict:
        """The record in register.json (the similarity and residuals left out)."""
        return {"axis": self.axis, "turn_deg": self.turn_deg, "rotation_from_best_deg": self.rotation_from_best_deg,
                "inlier_fraction": self.inlier_fraction, "rms": self.rms}


@dataclass(frozen=True)
class Registration:
    """Steps 1 and 2's result (`register_points`)."""

    similarity: Similarity
    """The best similarity, SfM -> mesh frame."""
    fit: Fit
    """Its residuals over all the sparse points."""
    hypotheses: list[dict]
    """Every hypothesis tried, as register.json records it: initial and final scale,
    inlier fraction, RMS and ICP iterations."""
    alternatives: list[Alternative]
    """The symmetric turns that fit as well (empty: the geometry decides)."""
    object_in_view: float = 1.0
    """The fraction of the posed photos that see the object under `similarity`
    (`SfmViews.object_in_view`; 1 when the photos were not given)."""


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
        threads = o3d.utility.get_max_threads()
        o3d.utility.set_max_threads(conf.ransac_threads)
        try:
            result = reg.registration_ransac_based_on_feature_matching(
                source, target, source_f, target_f, True, 1.5 * voxel,
                reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                 reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
                reg.RANSACConvergenceCriteria(conf.ransac_iterations, 0.999),
            )
        finally:
            o3d.utility.set_max_threads(threads)
        T = np.asarray(result.transformation)
        # x_mesh = T_R (s0 (x - c_src) + c_tgt) + T_t
        R = T[:3, :3]
        t = R @ (tgt_centre - s0 * src_centre) + T[:3, 3]
        hypotheses.append(Similarity(s0, R, t))
    return hypotheses


def grid_hypotheses(points: np.ndarray, surfaces: Surfaces, conf: Conf,
                    views: np.ndarray | None = None) -> list[Similarity]:
    """Initial similarities from an exhaustive search: uniformly random rotations (a fixed
    seed; `grid_rotations` of them) at each scale factor,
    translations from the robust centres, then `grid_steps` least-squares similarity
    steps (scale, turn and shift) per start towards the nearest surface, scored by the
    truncated mean squared distance in SfM units (so that shrinking the cloud is not
    rewarded), looked up on a `DistanceGrid`. The `grid_keep` best, at least 20 degrees
    apart at a given scale, are returned for ICP. Unlike FPFH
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
                    views: np.ndarray | None = None, photos: SfmViews | None = None) -> Registration:
    """Steps 1 and 2: the best similarity taking SfM points (N, 3) onto the surfaces, its
    residuals (see `fit_residuals`), every hypothesis tried and the symmetric
    alternatives that fit as well. `views` (N, 3): the unit directions from
    each point towards its cameras (`reliable_points`), or None. `photos`: the posed
    photos; a similarity under which fewer than conf.min_object_in_view of them see the
    object ranks below every one under which they do, and is no alternative."""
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
    # flat card: ICP from a symmetric turn can shrink a planar ring of points until every
    # point lies within tau of the card plane, and then it fits better than the truth
    # (bench/README.md, "register's options").
    # The scale hypotheses span scale_factors times the radius ratio s_ref, and one ICP
    # may change a scale by 1.5 times: a registration outside that range came from ICP
    # runs chained through symmetric turns, and a flat cloud that fits inside one card
    # at any smaller scale is no evidence of one (the collapse above).
    s_ref = robust_radius(surfaces.samples)[1] / max(radius, 1e-30)
    s_lo, s_hi = s_ref * min(conf.scale_factors) / 1.5, s_ref * max(conf.scale_factors) * 1.5

    lo, hi = surfaces.object_bounds
    o_centre, o_radius = 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))

    def in_view(sim: Similarity) -> float:
        return photos.object_in_view(sim, o_centre, o_radius) if photos is not None else 1.0

    def rank(sim: Similarity, fit: Fit) -> tuple[bool, float, float]:
        if not s_lo <= sim.scale <= s_hi:
            return False, -1.0, -np.inf
        fair = (fit.distances * (s_ref / sim.scale) < tau) & fit.front
        d = fit.distances[fair] / sim.scale
        return (in_view(sim) >= conf.min_object_in_view, round(float(fair.mean()) if len(fair) else 0.0, 3),
                -(float(np.sqrt(np.mean(d * d))) if len(d) else np.inf))

    best, best_fit, best_rank, tried = None, None, None, []
    hypotheses = grid_hypotheses(pts, surfaces, conf, vws)
    if conf.fpfh:
        hypotheses += global_hypotheses(pts, surfaces, conf)
    for hyp in hypotheses:
        sim, info = similarity_icp(sub, surfaces, hyp, conf.icp_iterations, tau, 0.1 * size, views=sub_views)
        fit = fit_residuals(sub, surfaces, sim, tau, margin, sub_views)
        tried.append({"initial_scale": hyp.scale, "scale": sim.scale, "inlier_fraction": fit.inlier_fraction,
                      "rms": fit.rms, "icp_iterations": info.iterations, "object_in_view": in_view(sim)})
        key = rank(sim, fit)
        if best is None or key > best_rank:
            best, best_fit, best_rank = sim, fit, key
    if best is None:
        raise StageError(f"registration: no hypothesis from {len(points)} sparse points; too few points to align")
    alternatives = symmetric_alternatives(sub, surfaces, best, best_fit, conf, sub_views)
    for _ in range(3):
        ranked = [(rank(a.similarity, a.fit), i) for i, a in enumerate(alternatives)]
        better = [(key, i) for key, i in ranked if key[:2] > best_rank[:2]]
        if not better:
            break
        # The search missed a turn that fits better: take it and look around it instead.
        start = alternatives[max(better)[1]].similarity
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
    # A symmetric turn under which the photos do not see the object is not an alternative.
    alternatives = [a for a in alternatives if in_view(a.similarity) >= conf.min_object_in_view]
    return Registration(best, best_fit, tried, alternatives, in_view(best))


SYMMETRY_ORDERS = (2, 3, 4, 5, 6)
"""Rotational symmetries tried about each principal axis of the surfaces (C_n, n in these)."""


def symmetric_alternatives(points: np.ndarray, surfaces: Surfaces, best: Similarity, best_fit: Fit,
                           conf: Conf, views: np.ndarray | None = None) -> list[Alternative]:
    """Other registrations that fit about as well as `best`: the best one turned by
    2 pi k / n (n in SYMMETRY_ORDERS) about each principal axis of the surface samples
    and each axis of the mesh frame, through the samples' centroid (a symmetric
    layout's axes are principal axes through the centroid), each refined by ICP. Returns
    those with at least (1 - ambiguity_margin) of the best inlier fraction and a rotation
    more than 5 degrees away: when the list is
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
    need = (1 - conf.ambiguity_margin) * best_fit.inlier_fraction
    found = []
    for axis in axes.T:
        for angle in angles:
            G = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
            turned = Similarity(best.scale, G @ best.R, G @ (best.t - centre) + centre)
            # A cheap look first, at five times the inlier distance: the turned start is only
            # roughly right when the layout is nearly (not exactly) symmetric.
            if fit_residuals(points, surfaces, turned, 5 * tau, margin, views).inlier_fraction < 0.5 * need:
                continue
            sim, _ = similarity_icp(points, surfaces, turned, conf.alternative_iterations, tau, 0.1 * size,
                                    views=views)
            fit = fit_residuals(points, surfaces, sim, tau, margin, views)
            away = rotation_angle_deg(sim.R, best.R)
            # Within 5 degrees it is the best one again, not yet converged.
            if fit.inlier_fraction >= need and away > 5.0 and \
                    all(rotation_angle_deg(sim.R, f.similarity.R) > 5.0 for f in found):
                found.append(Alternative(axis.tolist(), angle, away, fit.inlier_fraction, fit.rms, sim, fit))
    return found
