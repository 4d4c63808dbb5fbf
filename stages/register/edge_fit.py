"""Step 3 per camera: one camera's pose fitted to the mesh edges in its photo
(Gauss-Newton, coarse to fine, with restarts about the weak axes), and the check that
refuses a fit its own evidence does not support."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from core.camera import Camera, project

from .conf import Conf
from .edges import MeshEdges, contour_sign, edge_offsets, edge_pixels, edge_samples, edge_weights
from .similarity import rotation_angle_deg
from .surfaces import Surfaces


@dataclass(frozen=True)
class EdgeFit:
    """How one camera's edge fit went (`refine_camera_to_edges`, `refine_camera_multistart`)."""

    failed: str | None = None
    """Why the fit is no evidence for its pose (None: it ran through)."""
    rms_px_before: float = float("nan")
    """The weighted RMS edge offset at the start (pixels)."""
    samples_before: int = 0
    """Edge samples with weight at the start."""
    rms_px_after: float = float("nan")
    """The weighted RMS edge offset at the last iteration (pixels)."""
    samples_after: int = 0
    iterations: int = 0
    contour_agreement: float | None = None
    """The fraction of the object's contour samples that kept weight (None: no contour in view)."""
    rim_bias_px: float = float("nan")
    """The last solve's shift of the whole silhouette along its outward normal (pixels)."""
    moved_px: float = float("nan")
    """RMS motion of the start's edge samples from the start pose to the fitted one (pixels)."""
    restart_costs: tuple[float, ...] = ()
    """`edge_cost` of the first fit and of each restart that ran through (multistart only)."""
    restarted: bool = False
    """A restart's pose was kept (multistart only)."""


def refine_camera_to_edges(camera: Camera, image: np.ndarray, edges: MeshEdges, surfaces: Surfaces,
                           iterations: int = 10, radius_px: float = 6.0, fine_px: float = 1.0,
                           coarse_image: np.ndarray | None = None) -> tuple[Camera, EdgeFit]:
    """One camera's pose refined so that the projected mesh edges (card outlines, the
    object's contour) fall on the strongest intensity steps of its photo: Gauss-Newton on
    the six pose parameters, x_cam' = Rot(omega) (R x + t) + dt, with the point-to-edge
    offsets along the image normal re-searched each iteration and Tukey weights (coarse
    to fine, see the loop). Intrinsics stay fixed. Returns the new
    camera and the fit's record (`EdgeFit`: RMS offset and sample counts before and after).

    Outlines are fitted as lines (`edge_weights`) while the pose moves; once a fine step
    moves the edges by less than fine_px / 2 (RMS), every sample keeps its own offset,
    Tukey-weighted. The line fit pulls a whole outline in from afar, but near the pose it
    extends a texture edge found on part of an outline (a card's border row that blends
    into the floor, the block edge 1.5 px inside) to the whole outline with full weight,
    where the per-sample Tukey cost still has its minimum at the truth
    (bench/README.md, "register's options").

    The object's contour gets one nuisance parameter per solve, a shift of the whole
    silhouette along its outward normal (`contour_sign`): at grazing angles a glossy
    rim mirrors its background, and the visible step sits a fraction of a pixel inside
    the true contour, the same all round. Without it that bias tilts the pose."""
    from scipy.spatial.transform import Rotation

    R, t = camera.rotation.copy(), camera.translation.copy()
    failed, contour_agreement = None, None
    rms_before, samples_before, rms_after, samples_after, done = float("nan"), 0, float("nan"), 0, 0
    rim_bias, moved = float("nan"), float("nan")
    settled = False
    for it in range(iterations):
        cam = Camera(camera.photo, camera.model, camera.width, camera.height, camera.params, R.tolist(), t.tolist())
        pts, direction, group, outward = edge_samples(edges, cam, surfaces, margin_px=radius_px + 2)
        if len(pts) < 30:
            failed = f"only {len(pts)} visible edge samples"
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
            contour_agreement = float(np.mean(w[contour] > 0))
        if it == 0:
            rms_before, samples_before = rms, int(np.sum(w > 0))
        rms_after, samples_after, done = rms, int(np.sum(w > 0)), it + 1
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
        try:
            delta = np.linalg.solve(A, J.T @ (w * r))
        except np.linalg.LinAlgError:
            delta = np.full(7, np.nan)
        if not np.all(np.isfinite(delta)):
            failed = (f"the edge system is singular at iteration {it + 1} ({int(np.sum(w > 0))} weighted "
                              f"samples): the edges found do not fix the pose")
            break
        # A step may move the edges no further than the search can see: offsets are searched
        # within `radius`, so a longer step follows no evidence (an ill-conditioned system
        # otherwise turns the camera by tens of degrees in one step).
        reach = float(np.sqrt(np.mean((J[:, :6] @ delta[:6]) ** 2)))
        if reach > max(radius, fine_px):
            delta *= max(radius, fine_px) / reach
        rim_bias = float(delta[6])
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
    if failed is None:
        # The whole fit's reach: the start's edge samples moved by more than the first
        # search radius were pulled by something the search could not have seen from the
        # start, so the fit is not evidence for its pose.
        pts, _, _, _ = edge_samples(edges, camera, surfaces, margin_px=radius_px + 2)
        moved = edge_motion_px(camera, out, pts)
        if moved > 1.5 * radius_px:
            failed = (f"the fit moved the edges by {moved:.1f} px (RMS), beyond its search radius "
                              f"{radius_px:g} px")
    return out, EdgeFit(failed, rms_before, samples_before, rms_after, samples_after, done, contour_agreement,
                        rim_bias, moved)


def edge_motion_px(a: Camera, b: Camera, pts: np.ndarray) -> float:
    """RMS image motion (pixels) of world points `pts` (N, 3) between poses `a` and `b`
    of one camera; infinite when a point is behind either camera or there are none."""
    if len(pts) == 0:
        return float("inf")
    xa, xb = pts @ a.rotation.T + a.translation, pts @ b.rotation.T + b.translation
    if np.any(xa[:, 2] <= 0) or np.any(xb[:, 2] <= 0):
        return float("inf")
    d = project(a.model, a.params, xb) - project(a.model, a.params, xa)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))


def edge_cost(camera: Camera, image: np.ndarray, edges: MeshEdges, surfaces: Surfaces,
              fine_px: float = 1.0) -> float:
    """The robust edge cost of one pose, comparable between poses of one camera: the mean
    over every visible edge sample of Tukey's rho (c = fine_px) of its offset to the
    nearest intensity step within +-2 px, weak steps (under a quarter of the median)
    and misses counting the full rho, c^2 / 6. The per-camera refinement's own RMS is
    over the samples it keeps, so two poses that keep different samples cannot be
    ranked by it."""
    pts, direction, _, _ = edge_samples(edges, camera, surfaces, margin_px=4.0)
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
                             conf: Conf, coarse_image: np.ndarray | None = None) -> tuple[Camera, EdgeFit]:
    """`refine_camera_to_edges`, then again from the result turned by +-conf.edge_restart_deg
    about the image's two axes (`orbit` about the object's centre), keeping the pose of
    least `edge_cost`. One view's edges fix the turn about an axis across the view only
    weakly (the translation that keeps the scene in place nearly compensates it), and
    the coarse-to-fine search can settle in a wrong basin there with as low an RMS, which
    the joint adjustment does not pull it out of (bench/README.md, "register's options").
    Every start is a full refinement (search radius conf.edge_restart_radius_px)."""
    new, info = refine_camera_to_edges(camera, image, edges, surfaces, conf.edge_iterations, conf.edge_radius_px,
                                       conf.edge_fine_px, coarse_image)
    if info.failed is not None or conf.edge_restart_deg <= 0:
        return new, info
    centre = 0.5 * (surfaces.object_bounds[0] + surfaces.object_bounds[1])
    best_cost = edge_cost(new, image, edges, surfaces, conf.edge_fine_px)
    costs = [best_cost]
    d = np.radians(conf.edge_restart_deg)
    for rotvec in ((d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0)):
        start = orbit(new, centre, np.array(rotvec, np.float64))
        cand, cand_info = refine_camera_to_edges(start, image, edges, surfaces, conf.edge_iterations,
                                                 conf.edge_restart_radius_px, conf.edge_fine_px, coarse_image)
        if cand_info.failed is not None:
            continue
        cost = edge_cost(cand, image, edges, surfaces, conf.edge_fine_px)
        costs.append(cost)
        if cost < best_cost:
            best_cost, new = cost, cand
            info = dataclasses.replace(cand_info, rms_px_before=info.rms_px_before,
                                       samples_before=info.samples_before)
    return new, dataclasses.replace(info, restart_costs=tuple(costs), restarted=bool(best_cost < costs[0]))


def edge_fit_refusal(sfm: Camera, new: Camera, info: EdgeFit, sfm_px: float, new_px: float,
                     conf: Conf) -> str | None:
    """Why a camera's edge fit may not be kept (None: it may): the fit failed or ended
    above conf.max_edge_rms_px, it turned the camera further from its SfM pose than
    conf.max_edge_turn_deg, or the camera's own feature tracks (the SfM points, which
    fitted the SfM pose at `sfm_px`) end more than conf.max_track_growth_px further off
    at the new pose (`new_px`)."""
    if info.failed is not None:
        return info.failed
    if not info.rms_px_after <= conf.max_edge_rms_px:
        return f"its edges' RMS offset {info.rms_px_after:.2f} px > {conf.max_edge_rms_px} px"
    turn = rotation_angle_deg(new.rotation, sfm.rotation)
    if not turn <= conf.max_edge_turn_deg:
        return (f"it turned the camera {turn:.2f} deg from its SfM pose (at most {conf.max_edge_turn_deg} deg; "
                f"its feature tracks: median {sfm_px:.2f} px at the SfM pose, {new_px:.1f} px at the fitted one)")
    if np.isfinite(sfm_px) and not new_px <= sfm_px + conf.max_track_growth_px:
        return (f"its own feature tracks, at a median {sfm_px:.2f} px from the SfM pose, end {new_px:.1f} px from "
                f"the fitted one (at most {conf.max_track_growth_px} px more)")
    return None
