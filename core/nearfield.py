"""Near-field light: what a surface point receives from the scene's own geometry.

A sample's visibility test (core.raycast.visibility) tells which of D directions
reach the distant lighting. A direction that does not is blocked by a surface, and that
surface sends light: a marker card, a support, a turntable, or the object itself (a
concave part). `trace_occluded` finds, for every blocked direction above a point's tangent
plane, the surface it hits.

Context surfaces (capture.toml [object] context) are seen by the photos, so their radiance
is measured, not modelled: `ContextRadiance` projects each hit point into every photo that
sees it (its camera ray's first hit is that point) and averages the linear radiance there.

Assumption: a context surface reflects diffusely, so the radiance a photo sees from a
point is the radiance that point sends towards the sample. Marker cards, matte supports
and turntables are close to that; a glossy support is not, and the photos' spread over
views (`ContextRadiance.spread`, in gather.json) says how far a capture is from it: for
a diffuse surface it is the photos' noise alone.

Hits on the object itself are not measured: the object's radiance towards the sample is
view-dependent and depends on the material being estimated, so estimate fills it in from
its own fit (one bounce, core.inverse.forward.NearField.with_object_radiance); gather
records where they are (position, shading normal, and the hit point's own visibility).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera, unproject
from .raycast import Scene, cast_rays, surface_attributes


@dataclass(frozen=True)
class OccludedHits:
    """The first surface hit along each occluded direction of N points, one entry per
    (point, direction), grouped by point (CSR: the entries of point i are ptr[i]:ptr[i+1])."""

    ptr: np.ndarray
    """(N + 1,) int64."""
    dirs: np.ndarray
    """(K,) int64 index of the direction."""
    position: np.ndarray
    """(K, 3) float64 world position of the hit."""
    on_object: np.ndarray
    """(K,) bool: the hit is on the object mesh (else on a context mesh)."""
    geometry: np.ndarray
    """(K,) int64 open3d geometry id of the hit mesh."""
    face: np.ndarray
    """(K,) int64 hit triangle in its mesh."""
    bary: np.ndarray
    """(K, 2) float64 barycentric coordinates (core.raycast)."""


def trace_occluded(scene: Scene, points: np.ndarray, normals: np.ndarray, directions: np.ndarray,
                   offset: float, bits: np.ndarray, chunk_rays: int = 1 << 20) -> OccludedHits:
    """First hits of the directions that `bits` (core.raycast.visibility's output for the
    same points, normals, directions, offset) mark occluded above the tangent plane.

    A ray that the occlusion test found blocked but the hit query misses (float32 rays at a
    triangle's edge) gets no entry: it keeps the distant model's zero."""
    n, d = len(points), len(directions)
    free = np.unpackbits(bits, axis=1, count=d).astype(bool)
    occluded = (normals @ directions.T > 0) & ~free
    idx_p, idx_d = np.nonzero(occluded)  # row-major: grouped by point
    t = np.empty(len(idx_p))
    geometry = np.empty(len(idx_p), np.int64)
    face = np.empty(len(idx_p), np.int64)
    bary = np.empty((len(idx_p), 2))
    origins = points + offset * normals
    for s in range(0, len(idx_p), chunk_rays):
        sl = slice(s, s + chunk_rays)
        hits = cast_rays(scene, origins[idx_p[sl]], directions[idx_d[sl]])
        t[sl], geometry[sl], face[sl], bary[sl] = hits["t"], hits["geometry"], hits["face"], hits["bary"]
    keep = (geometry >= 0) & np.isfinite(t)
    idx_p, idx_d, t, geometry, face, bary = idx_p[keep], idx_d[keep], t[keep], geometry[keep], face[keep], bary[keep]
    position = origins[idx_p] + t[:, None] * directions[idx_d]
    ptr = np.concatenate([[0], np.cumsum(np.bincount(idx_p, minlength=n))]).astype(np.int64)
    return OccludedHits(ptr, idx_d.astype(np.int64), position, geometry == scene.object_id, geometry, face, bary)


def cell_rays(directions: np.ndarray, count: int) -> np.ndarray:
    """(len(directions), count, 3) unit directions spread over each direction's cell of a
    D-direction Fibonacci set (solid angle 4 pi / D, radius r = sqrt(4 / D) rad): the
    direction itself and count - 1 around it at 0.6 r, evenly in azimuth. A cell's near
    radiance is then the mean over these rays, not one ray's point of a textured card (the
    lobe of a glossy object reads a cell's value as its mean)."""
    d = np.asarray(directions, np.float64)
    if count <= 1:
        return d[:, None, :]
    r = 0.6 * np.sqrt(4.0 / len(d))
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(d, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(d, t1)
    ang = 2 * np.pi * np.arange(count - 1) / (count - 1)
    off = r * (np.cos(ang)[None, :, None] * t1[:, None] + np.sin(ang)[None, :, None] * t2[:, None])
    out = np.concatenate([d[:, None], d[:, None] + off], axis=1)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def object_hit_attributes(scene: Scene, hits: OccludedHits) -> dict[str, np.ndarray]:
    """Position, shading and geometric normal of the hits on the object (hits.on_object order)."""
    on = hits.on_object
    return surface_attributes(scene.mesh, hits.face[on], hits.bary[on])


class ContextRadiance:
    """Radiance of context points measured by the photos: per point the mean over the photos
    whose camera ray first hits it, on pixels linearize marks valid (module docstring)."""

    depth_jump = 0.05
    """Relative depth change between a point and its pixel's centre that marks an outline: a
    surface seen at 10 deg grazing changes depth by ~6 pixel footprints per pixel, 3 % at the
    fixtures' 0.025-unit footprints 5 units away; an outline jumps to another surface."""

    def __init__(self, points: np.ndarray, geometry: np.ndarray):
        self.points = np.asarray(points, dtype=np.float64)
        self.geometry = np.asarray(geometry, dtype=np.int64)
        self.sum = np.zeros((len(points), 3))
        self.sum_sq = np.zeros((len(points), 3))
        self.count = np.zeros(len(points), np.int64)
        self._rays: dict[tuple, np.ndarray] = {}

    def add_view(self, scene: Scene, camera: Camera, rgb: np.ndarray, mask: np.ndarray,
                 tolerance: float, chunk_rays: int = 1 << 20) -> int:
        """Add one photo (camera at the image's resolution, rgb (H, W, 3), mask (H, W) valid).
        A point counts as seen when the camera ray towards it first hits the same mesh within
        `tolerance` (mesh units) of it, and the ray through the centre of the pixel it falls in
        hits that mesh at a depth within `depth_jump` of the point's (not across an outline:
        a card's edge, the object's silhouette).
        Returns how many points this photo measured."""
        h, w = rgb.shape[:2]
        seen_total = 0
        centre = camera.centre
        for s in range(0, len(self.points), chunk_rays):
            p = self.points[s:s + chunk_rays]
            uv, z = camera.world_to_pixel(p)
            # Points behind the camera (or projecting to infinity) go off the image.
            uv = np.where(np.isfinite(uv).all(axis=1, keepdims=True) & (z[:, None] > 0), uv, -1.0)
            col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
            idx = np.nonzero(inside)[0]
            if not len(idx):
                continue
            ray = p[idx] - centre
            dist = np.linalg.norm(ray, axis=1)
            hits = cast_rays(scene, centre[None], ray / dist[:, None])
            seen = (hits["geometry"] == self.geometry[s + idx]) & (np.abs(hits["t"] - dist) < tolerance)
            idx, dist = idx[seen], dist[seen]
            r, c = row[idx], col[idx]
            # The pixel must show the point's surface at its centre too: next to an outline (a
            # card's edge, the object's silhouette) the pixel holding a point can show another.
            rays = np.einsum("ji,...j->...i", camera.rotation, self._centre_rays(camera, h, w)[r, c])
            centre_hits = cast_rays(scene, centre[None], rays)
            same = ((centre_hits["geometry"] == self.geometry[s + idx])
                    & (np.abs(centre_hits["t"] - dist) < self.depth_jump * dist + tolerance))
            idx, r, c = idx[same], r[same], c[same]
            good = mask[r, c] & np.all(np.isfinite(rgb[r, c]), axis=1)
            idx, r, c = idx[good], r[good], c[good]
            val = rgb[r, c].astype(np.float64)
            # A photo sees a point once: the indices are distinct, so plain indexing adds.
            self.sum[s + idx] += val
            self.sum_sq[s + idx] += val * val
            self.count[s + idx] += 1
            seen_total += len(idx)
        return seen_total

    def _centre_rays(self, camera: Camera, h: int, w: int) -> np.ndarray:
        """(h, w, 3) float64 camera-frame unit rays through the centres of an image's pixels,
        kept for the next photo of the same intrinsics (undistortion is a ray's costly part)."""
        key = (camera.model, tuple(camera.params), h, w)
        if key not in self._rays:
            u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            self._rays = {key: unproject(camera.model, camera.params, np.stack([u, v], axis=-1))}
        return self._rays[key]

    def mean(self) -> np.ndarray:
        """(K, 3) mean radiance; NaN where no photo saw the point."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.count[:, None] > 0, self.sum / self.count[:, None], np.nan)

    def spread(self) -> np.ndarray:
        """(K, 3) sample standard deviation over the photos (NaN below 2 photos): the photos'
        noise for a diffuse surface, more where the surface is glossy or the hit is misplaced."""
        with np.errstate(invalid="ignore", divide="ignore"):
            m = self.sum / self.count[:, None]
            var = (self.sum_sq - self.count[:, None] * m * m) / (self.count[:, None] - 1)
            return np.where(self.count[:, None] > 1, np.sqrt(np.maximum(var, 0.0)), np.nan)

    def filled(self) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) radiance with the points no photo sees given the mean of the seen points of
        their own mesh (0 when none was seen), and (K,) bool: seen. Unseen points are mostly
        the parts of a card under the object, which no camera sees; their mesh's mean is
        the nearest value a card offers (brighter than the object's shadow on it, so it
        over-lights a little: gather.json counts them)."""
        mean = self.mean()
        seen = self.count > 0
        out = mean.copy()
        for g in np.unique(self.geometry[~seen]):
            on = self.geometry == g
            out[on & ~seen] = mean[on & seen].mean(axis=0) if np.any(on & seen) else 0.0
        return out, seen
