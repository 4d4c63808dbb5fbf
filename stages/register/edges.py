"""The meshes' edges that show in a photo (card outlines, the object's occluding
contour), sampled along their projection, and the search for the intensity step
beside each sample (moving edges, Bouthemy 1989)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import Camera, intrinsic_matrix
from core.errors import CaptureError

from .surfaces import Surfaces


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


EDGE_SPACING_PX = 1.5
"""Pixels between the edge samples along a projected edge, on photos up to
EDGE_SPACING_REFERENCE_PX on their long side (`edge_spacing_px`)."""

EDGE_SPACING_REFERENCE_PX = 480
"""Beyond this long side the spacing grows with the photo, so an edge gets as many samples
as on a photo this size: the edge fits' precision was measured on 320 x 240 photos, and on
a 2000 px copy samples 1.5 px apart gave the joint adjustment many times the samples for no
better poses (bench/README.md, "scale")."""


def edge_spacing_px(camera: Camera) -> float:
    """The pixels between edge samples on `camera`'s photo (EDGE_SPACING_PX, scaled beyond
    EDGE_SPACING_REFERENCE_PX)."""
    return EDGE_SPACING_PX * max(1.0, max(camera.width, camera.height) / EDGE_SPACING_REFERENCE_PX)


EDGE_CLEARANCE_PX = 3.0
"""Edge samples need this much room (pixels) from a parallel edge beside them
(`crowded_edges`). Two steps closer than a few blur widths (sigma about 1.1 px: the 1 px
blur and the renderer's pixel filter) merge, and the steepest point of each moves away
from the other (bench/README.md, "register's options")."""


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


def edge_samples(edges: MeshEdges, camera: Camera, surfaces: Surfaces, spacing_px: float | None = None,
                 margin_px: float = 4.0, clearance_px: float = EDGE_CLEARANCE_PX
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """3-D points (M, 3) along the edges that show in `camera`'s photo, at about
    `spacing_px` apart in the image (None: `edge_spacing_px`), visible (the first hit of
    the ray to the point is the point) and at least `margin_px` inside the frame, the unit direction (M, 3) of
    their edge in the world, and their group (M,): the index of their boundary edge (a
    straight outline, one line in the image), or -1 on the object's contour, and on the
    contour the sum of the two faces' normals (M, 3), pointing out of the silhouette
    (zero on outlines). Samples with another edge within clearance_px in the image are
    left out (`crowded_edges`)."""
    import open3d as o3d

    if spacing_px is None:
        spacing_px = edge_spacing_px(camera)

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
    frac = ((np.arange(n_steps.sum()) - np.repeat(np.cumsum(n_steps) - n_steps, n_steps) + 0.5)
            / np.repeat(n_steps, n_steps))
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
    at a corner do not count: leaving corners out too makes the poses worse
    (bench/README.md, "register's options")."""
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
    w = np.where((strength > 0.25 * np.median(strength)) & (strength > 0), 1.0, 0.0)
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
    # A step within float32 rounding of the interpolation is no step (a flat photo gives
    # such "steps" everywhere): strength 0, so that edge_weights gives it no weight.
    strength = grad[rows, j]
    floor = 1e-5 * float(np.max(np.abs(vals))) if vals.size else 0.0
    return offset, np.where(strength > floor, strength, 0.0)


@dataclass(frozen=True)
class Photo:
    """One photo as register reads it: linear/<view>.exr's luminance reduced by `factor`
    (f x f block means, core.copies.reduce_view: the model is in those pixels), pose's
    copy of that reduction (OUT/pose/luminance/<view>.exr, channels Y and mask: the same
    numbers, without reading the photo), or pose's 8-bit PNG copy (already at COLMAP's
    scale; factor 1)."""

    path: Path
    factor: int = 1
    reduced: bool = False
    """True for pose's reduced copy (channels Y and mask), which is read as it is."""

    def luminance(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) luminance (linear, or 8-bit grey as float) and (H, W) valid pixels."""
        import cv2

        from core.copies import reduce_view
        from core.files import read_exr
        from core.linear import read_luminance

        if self.reduced:
            image, names, _ = read_exr(self.path, channels=("Y", "mask"))
            if names != ["Y", "mask"]:
                raise CaptureError(f"{self.path}: channels {names}, not Y and mask; re-run the pose stage")
            return np.ascontiguousarray(image[:, :, 0]), image[:, :, 1] > 0.5
        if self.path.suffix == ".exr":
            lum, mask, _ = read_luminance(self.path)
            return reduce_view(lum, mask, self.factor)
        grey = cv2.imread(str(self.path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise CaptureError(f"{self.path}: missing; re-run the pose stage")
        return grey.astype(np.float32), np.ones(grey.shape, dtype=bool)


def register_photos(out_dir: Path, pose: dict, factor: int) -> tuple[dict[str, Photo], bool]:
    """COLMAP image name -> `Photo` of every view in pose.json, and whether they are the
    linear photos: linear/<view>.exr reduced by `factor` (pose's luminance copies of that
    where it wrote them), or pose's PNG copies when linearize has not run (the model is
    then in their pixels)."""
    linear = {v["image"]: Path(out_dir) / "linear" / f"{v['view']}.exr" for v in pose["views"]}
    if all(p.is_file() for p in linear.values()):
        copies = {v["image"]: Path(out_dir) / "pose" / "luminance" / f"{v['view']}.exr" for v in pose["views"]}
        if factor > 1 and all(p.is_file() for p in copies.values()):
            return {name: Photo(p, reduced=True) for name, p in copies.items()}, True
        return {name: Photo(p, factor) for name, p in linear.items()}, True
    return {v["image"]: Photo(Path(out_dir) / "pose" / "images" / v["image"]) for v in pose["views"]}, False


def edge_photos(photo: Photo, *blur_px: float) -> list[np.ndarray]:
    """A photo for the edge searches, read once and blurred by each of blur_px (Gaussian
    sigmas): its luminance (`Photo`), clipped or invalid pixels keeping their (capped)
    value (an edge is still an edge)."""
    import cv2

    grey = np.nan_to_num(photo.luminance()[0], nan=0.0).astype(np.float32)
    return [cv2.GaussianBlur(grey, (0, 0), sigma) for sigma in blur_px]
