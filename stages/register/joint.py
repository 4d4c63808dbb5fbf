"""Step 3 for all cameras together: poses, sparse points, the contour's rim bias and
(when self-calibrated) the shared intrinsics adjusted against the mesh edges and
COLMAP's feature tracks at once, with the intrinsics' photo-clustered standard errors."""

from __future__ import annotations

from typing import Sequence

from dataclasses import dataclass

import numpy as np

from core.camera import Camera, check_model, intrinsic_matrix, project

from .edges import MeshEdges, contour_sign, edge_offsets, edge_pixels, edge_samples, edge_weights
from .surfaces import Surfaces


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
    per-sample Tukey weights (c = fine_px) keep, and the same card edge is off in most
    views, so the error does not average out over them (bench/README.md, "register's
    options"). Each outline is one measurement (its samples share one line); its
    weighted mean offset is its residual at the current poses, and outlines are weighted
    by Tukey's biweight (c = 4.685 robust standard deviations, 95 % efficiency for
    Gaussian residuals) of it, with the scale the MAD of that camera's outlines (at least
    `min_outlines` of them, else left as they are): a camera still far from its pose has
    every outline off, and keeps them all; no constant of the scene's size."""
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


@dataclass(frozen=True)
class ParamLayout:
    """Where each unknown of the joint adjustment sits in its parameter vector, in this
    order: per camera a rotation vector and a translation increment (6), per sparse point
    its position (3), per camera the rim bias of the object's contour (1), then the
    shared intrinsics when they are refined (every parameter of the camera model)."""

    n_cameras: int
    n_points: int
    n_intrinsics: int = 0

    @property
    def poses(self) -> slice:
        """The pose increments, (n_cameras, 6) once reshaped."""
        return slice(0, 6 * self.n_cameras)

    @property
    def points(self) -> slice:
        """The sparse points' positions, (n_points, 3) once reshaped."""
        return slice(self.poses.stop, self.poses.stop + 3 * self.n_points)

    @property
    def rim(self) -> slice:
        """The cameras' rim biases (pixels along the contour's outward normal)."""
        return slice(self.points.stop, self.points.stop + self.n_cameras)

    @property
    def intrinsics(self) -> slice:
        """The shared intrinsics (empty when they are held)."""
        return slice(self.rim.stop, self.rim.stop + self.n_intrinsics)

    @property
    def size(self) -> int:
        return self.intrinsics.stop

    def pose_column(self, camera, k: int):
        """The column of pose parameter k (0-2 rotation, 3-5 translation) of camera(s) `camera`."""
        return 6 * camera + k

    def point_column(self, point, k: int):
        """The column of coordinate k of sparse point(s) `point`."""
        return self.points.start + 3 * point + k

    def rim_column(self, camera):
        """The column of camera(s) `camera`'s rim bias."""
        return self.rim.start + camera

    def intrinsic_column(self, i: int) -> int:
        """The column of the camera model's parameter i."""
        return self.intrinsics.start + i


def joint_edge_adjustment(cameras: list[Camera], images: list[np.ndarray], edges: MeshEdges,
                          surfaces: Surfaces, tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                          rounds: int = 3, edge_sigma_px: float = 0.25, feature_sigma_px: float = 0.7,
                          fine_px: float = 1.0, refine_intrinsics: bool = False,
                          edge_cameras: Sequence[bool] | None = None) -> tuple[list[Camera], dict]:
    """All camera poses and the sparse points adjusted together (and with
    `refine_intrinsics` the shared intrinsics, every parameter of the model): the
    edge offsets of `refine_camera_to_edges` (searched +-2 px, Tukey c = fine_px, then
    held fixed for one solve) tie each camera to the mesh, and COLMAP's feature tracks
    (reprojection residuals) tie the cameras to each other, so that no camera is left
    with the rotation-translation trade-off of a single view. `tracks`: per sparse point
    its initial position (3,), the indices (T,) of the observing cameras and the
    observed pixels (T, 2). `edge_cameras` (N,): False for a camera held by its tracks
    alone (no edge terms). Solved with scipy least_squares (trf, Huber loss, sparse
    finite-difference Jacobian), `rounds` times re-searching the edges.

    The intrinsics are observable here, unlike in COLMAP's self-calibration: the mesh
    fixes the scene's 3-D shape, so a principal point offset cannot be traded for a
    turn of every camera with the structure moved to match (the near-degeneracy of an
    orbit around an object), and the straight card outlines pin the radial distortion.

    As in `refine_camera_to_edges`, outlines are fitted as lines until a round moves every
    camera's edges by less than fine_px / 2 (RMS), then each sample keeps its own offset;
    except while the intrinsics are refined, where the line targets stay: per-sample
    targets let the principal point run off (bench/README.md, "register's options")."""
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
    # A camera held by its tracks alone does not take part in placing the points: its
    # observations would hold the points it shares near its own SfM pose (the SfM model
    # agrees with itself). It is resected at the end against the points the others place.
    held = np.zeros(len(obs_cam), bool)
    if edge_cameras is not None:
        held = ~np.asarray(edge_cameras, bool)[obs_cam]
        seen = np.bincount(obs_pt[~held], minlength=len(X0))
        held |= seen[obs_pt] < 2
    held_cam, held_pt, held_uv = obs_cam[held], obs_pt[held], obs_uv[held]
    obs_cam, obs_pt, obs_uv = obs_cam[~held], obs_pt[~held], obs_uv[~held]
    layout = ParamLayout(n_cam, len(X0), n_par)
    x = np.zeros(layout.size)
    x[layout.points] = X0.ravel()
    x[layout.intrinsics] = params0[:n_par]
    info = {"rounds": 0}
    settled = False

    def intrinsics(x):
        return x[layout.intrinsics] if n_par else params0

    def poses(x):
        rot = Rotation.from_rotvec(x[layout.poses].reshape(n_cam, 6)[:, :3]).as_matrix()
        dt = x[layout.poses].reshape(n_cam, 6)[:, 3:]
        if n_par:
            # A principal point moved by (a, b) px, every camera turned so that its optical
            # axis still lands on the same pixel: the near-degenerate valley of pose and
            # principal point becomes one parameter pair, which a Gauss-Newton step (and
            # scipy's damped LSMR) can follow instead of crawling along it.
            i, j = PRINCIPAL_POINT[model]
            fx, fy = intrinsic_matrix(model, x[layout.intrinsics])[[0, 1], [0, 1]]
            a, b = x[layout.intrinsic_column(i)] - params0[i], x[layout.intrinsic_column(j)] - params0[j]
            rot = rot @ Rotation.from_rotvec([b / fy, -a / fx, 0.0]).as_matrix()
        return np.einsum("kij,kjl->kil", rot, R0), np.einsum("kij,kj->ki", rot, t0) + dt

    for rnd in range(rounds):
        R, t = poses(x)
        params = intrinsics(x).tolist()
        e_cam, e_pts, e_normal, e_target, e_w, e_rim, e_outline, e_offset = [], [], [], [], [], [], [], []
        for k in range(n_cam):
            if edge_cameras is not None and not edge_cameras[k]:
                continue
            cam = Camera("", model, cameras[k].width, cameras[k].height, params, R[k].tolist(), t[k].tolist())
            pts, direction, group, outward = edge_samples(edges, cam, surfaces, margin_px=4.0)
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
            X = x[layout.points].reshape(-1, 3)
            ue = project(model, params, np.einsum("nij,nj->ni", R[e_cam], e_pts) + t[e_cam])
            bias = x[layout.rim][e_cam] * e_rim
            re = e_w * (np.einsum("ij,ij->i", ue - e_target, e_normal) + bias) / edge_sigma_px
            uf = project(model, params, np.einsum("nij,nj->ni", R[obs_cam], X[obs_pt]) + t[obs_cam])
            return np.concatenate([re, ((uf - obs_uv) / feature_sigma_px).ravel()])

        n_e, n_o = len(e_cam), len(obs_cam)
        sparsity = lil_matrix((n_e + 2 * n_o, len(x)), dtype=np.int8)
        rows_f = n_e + 2 * np.arange(n_o)
        for j in range(6):
            sparsity[np.arange(n_e), layout.pose_column(e_cam, j)] = 1
            sparsity[rows_f, layout.pose_column(obs_cam, j)] = 1
            sparsity[rows_f + 1, layout.pose_column(obs_cam, j)] = 1
        sparsity[np.arange(n_e), layout.rim_column(e_cam)] = 1
        for j in range(3):
            sparsity[rows_f, layout.point_column(obs_pt, j)] = 1
            sparsity[rows_f + 1, layout.point_column(obs_pt, j)] = 1
        if n_par:
            sparsity[:, layout.intrinsics] = 1
        r_start = residuals(x)
        # With the intrinsics refined, the trust-region steps are solved to 1e-12 (LSMR's
        # tolerances; scipy's default is loose): the principal point and the cameras'
        # common turn form a long, flat valley, which inexact steps crawl along. With the
        # intrinsics held the tight solve converges too, to a lower cost but worse poses
        # (the edge and track terms' own bias, which the loose steps do not reach); the
        # loose steps are kept there until that bias is traced (bench/README.md,
        # "register's options").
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
        # refined: there per-sample targets let the principal point run off (bench/README.md,
        # "register's options", measures it).
        settled = settled or (worst < 0.5 * fine_px and not n_par)
        if settled and "settled_round" not in info:
            info["settled_round"] = rnd + 1
        x = sol.x
        re = sol.fun[:n_e] * edge_sigma_px / np.maximum(e_w, 1e-12)
        info.update(rounds=rnd + 1, edge_samples=int(n_e), feature_observations=int(n_o),
                    edge_rms_px=float(np.sqrt(np.mean(re ** 2))) if n_e else float("nan"),
                    feature_rms_px=(float(np.sqrt(np.mean((sol.fun[n_e:] * feature_sigma_px) ** 2)))
                                    if n_o else float("nan")),
                    cost_before=float(np.sum(r_start ** 2)), cost_after=float(np.sum(sol.fun ** 2)))
    R, t = poses(x)
    params = intrinsics(x).tolist()
    if n_par:
        info["intrinsics_before"], info["intrinsics_after"] = params0.tolist(), params
        info["model"] = model
        if n_cam >= MIN_SE_PHOTOS:
            # The shared intrinsics' SEs with the photos as clusters: an edge search's
            # biases are common to a whole photo (its texture, its shading, its blur),
            # and only their spread from photo to photo shows in the data; with the
            # samples as independent, or clustered by outline, the SEs are several times
            # narrower than the errors (bench/README.md, "register's options").
            cluster = np.concatenate([e_cam, np.repeat(obs_cam, 2)])
            cov = cluster_covariance(sol.jac, sol.fun, cluster, (layout.points.start, layout.points.stop), 2.0)
            info["intrinsics_se"] = np.sqrt(np.maximum(np.diag(cov)[-n_par:], 0.0)).tolist()
    if len(X0):
        X = x[layout.points].reshape(-1, 3)
        placed = np.bincount(obs_pt, minlength=len(X0)) >= 2
        for k in np.flatnonzero(~np.asarray(edge_cameras, bool)) if edge_cameras is not None else ():
            sel = (held_cam == k) & placed[held_pt]
            if np.sum(sel) >= 6:
                R[k], t[k] = resect(model, np.asarray(params), X[held_pt[sel]], held_uv[sel], R[k], t[k],
                                    feature_sigma_px)
        use = np.concatenate([np.ones(len(obs_cam), bool), placed[held_pt]])
        cam_all, pt_all = np.concatenate([obs_cam, held_cam])[use], np.concatenate([obs_pt, held_pt])[use]
        uf = project(model, params, np.einsum("nij,nj->ni", R[cam_all], X[pt_all]) + t[cam_all])
        err = np.linalg.norm(uf - np.concatenate([obs_uv, held_uv])[use], axis=-1)
        obs_cam = cam_all
        info["feature_px_median_per_camera"] = [float(np.median(err[obs_cam == k])) if np.any(obs_cam == k)
                                                else float("nan") for k in range(n_cam)]
    out = [Camera(c.photo, c.model, c.width, c.height, params, R[k].tolist(), t[k].tolist(), c.registered)
           for k, c in enumerate(cameras)]
    return out, info


def resect(model: str, params: np.ndarray, xyz: np.ndarray, uv: np.ndarray, R: np.ndarray, t: np.ndarray,
           sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """One camera's pose (R (3, 3), t (3,), world to camera) from points xyz (N, 3) held
    fixed and their pixels uv (N, 2), started at (R, t): robust least squares (scipy, Huber
    at 2 sigma_px) on a rotation vector and translation increment."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    def residuals(d):
        rot = Rotation.from_rotvec(d[:3]).as_matrix()
        x_cam = xyz @ (rot @ R).T + rot @ t + d[3:]
        return ((project(model, params, x_cam) - uv) / sigma_px).ravel()

    sol = least_squares(residuals, np.zeros(6), loss="huber", f_scale=2.0, x_scale="jac", max_nfev=200)
    rot = Rotation.from_rotvec(sol.x[:3]).as_matrix()
    return rot @ R, rot @ t + sol.x[3:]
