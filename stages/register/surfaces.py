"""The object and context meshes as one ray-casting scene (open3d) with uniform
area samples, and the voxel distance grid the exhaustive rotation search looks up."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.raycast import load_mesh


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
    checked by core.raycast.load_mesh (the loader gather uses too)."""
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


def load_surfaces(object_mesh: Path, context: tuple[Path, ...], samples: int, seed: int) -> Surfaces:
    """Build the ray-casting scene of the object and context meshes, and `samples` points on
    them drawn with `seed` (register's Conf.target_samples and Conf.seed)."""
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


def robust_radius(points: np.ndarray) -> tuple[np.ndarray, float]:
    """The median point (3,) and the median distance to it: a size that half the points
    may contradict without moving it."""
    centre = np.median(points, axis=0)
    return centre, float(np.median(np.linalg.norm(points - centre, axis=-1)))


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
