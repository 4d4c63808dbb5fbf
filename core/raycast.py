"""Ray casting against the object and context meshes, with open3d's RaycastingScene.

The object mesh is the one being measured: hits on it carry a face index and
barycentric coordinates, from which positions, shading normals and UVs are
interpolated in float64. Context meshes (markers, supports, a turntable) only occlude.

Barycentric convention (open3d's `primitive_uvs`, checked against a hand-made triangle):
a hit with coordinates (b1, b2) on face (v0, v1, v2) is at (1 - b1 - b2) v0 + b1 v1 + b2 v2.

Orientation. CAPTURE.md promises outward normals; `orient_outward` enforces it: a closed
(every edge shared by exactly two faces) mesh with negative signed volume has its winding
reversed, and a vertex normal that points against the area-weighted normals of its faces
is flipped, each with a note for the stage's warnings.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Sequence

import numpy as np

from .errors import CaptureError

INVALID = np.iinfo(np.uint32).max  # open3d's INVALID_ID for a ray that hits nothing


@dataclass(frozen=True)
class TriMesh:
    """A triangle mesh in float64, as the ray caster and the interpolation need it."""

    vertices: np.ndarray
    """(V, 3) float64 positions, mesh units."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices, counter-clockwise seen from outside."""
    vertex_normals: np.ndarray | None = None
    """(V, 3) float64 unit normals, or None when the file has none (then geometric normals are used)."""
    corner_uvs: np.ndarray | None = None
    """(F, 3, 2) float64 texture coordinates per face corner (OBJ `vt`), or None."""

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit geometric normals from the winding (right-hand rule), computed once."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(length > 0, n / length, 0.0)

    @property
    def diagonal(self) -> float:
        """Length of the bounding box's diagonal, the object's size."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def load_mesh(path: str | Path) -> TriMesh:
    """Read a PLY or OBJ mesh (vertex normals and OBJ UVs when present) with open3d."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: mesh file not found; check [object] mesh/context in capture.toml")
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.triangles, dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise CaptureError(f"{path}: no triangles could be read; export the mesh as a triangulated PLY or OBJ")
    if not np.all(np.isfinite(vertices)):
        raise CaptureError(f"{path}: vertex positions contain NaN or infinity; repair the mesh")
    normals = None
    if mesh.has_vertex_normals():
        normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
        length = np.linalg.norm(normals, axis=-1, keepdims=True)
        if not np.all(np.isfinite(normals)) or np.any(length < 1e-12):
            raise CaptureError(f"{path}: some vertex normals are zero or not finite; re-export the normals "
                               f"or remove them so that geometric normals are used")
        normals = normals / length
    uvs = None
    if mesh.has_triangle_uvs():
        uvs = np.asarray(mesh.triangle_uvs, dtype=np.float64).reshape(len(faces), 3, 2)
    return TriMesh(vertices, faces, normals, uvs)


def is_closed(faces: np.ndarray) -> bool:
    """True when every undirected edge of `faces` (F, 3) is shared by exactly two faces."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh, positive when its winding is outward (divergence theorem)."""
    v = vertices[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def orient_outward(mesh: TriMesh, name: str = "mesh") -> tuple[TriMesh, list[str]]:
    """Make the winding and the vertex normals point outward; return the mesh and notes."""
    notes = []
    faces, uvs = mesh.faces, mesh.corner_uvs
    if is_closed(faces) and signed_volume(mesh.vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
        uvs = None if uvs is None else uvs[:, ::-1].copy()
        notes.append(f"{name}: closed mesh wound inward (negative volume); its winding was reversed")
    normals = mesh.vertex_normals
    if normals is not None:
        v = mesh.vertices[faces]
        area_normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # length = 2 area
        accumulated = np.zeros_like(mesh.vertices)
        for corner in range(3):
            np.add.at(accumulated, faces[:, corner], area_normals)
        against = np.einsum("ij,ij->i", normals, accumulated) < 0
        if against.any():
            normals = np.where(against[:, None], -normals, normals)
            notes.append(f"{name}: {int(against.sum())} of {len(normals)} vertex normals pointed inward "
                         f"against their faces and were flipped")
    return TriMesh(mesh.vertices, faces, normals, uvs), notes


@dataclass
class Scene:
    """The object mesh and its occluders in one open3d RaycastingScene."""

    mesh: TriMesh
    """The object being measured (oriented outward)."""
    raycaster: object
    """open3d.t.geometry.RaycastingScene holding the object and every context mesh."""
    object_id: int
    """open3d geometry id of the object mesh; other ids are context."""
    notes: list[str]
    """What `orient_outward` changed, for the stage's warnings."""


def build_scene(mesh: TriMesh, context: Sequence[TriMesh] = (), name: str = "object mesh") -> Scene:
    """Orient the object mesh outward and put it and the context meshes in one ray caster."""
    import open3d as o3d

    mesh, notes = orient_outward(mesh, name)
    raycaster = o3d.t.geometry.RaycastingScene()

    def add(m: TriMesh) -> int:
        return raycaster.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                                       o3d.core.Tensor(m.faces.astype(np.uint32)))

    object_id = add(mesh)
    for c in context:
        add(c)
    return Scene(mesh, raycaster, int(object_id), notes)


def load_scene(mesh_path: str | Path, context_paths: Sequence[str | Path] = ()) -> Scene:
    """`build_scene` from mesh files (PLY or OBJ)."""
    return build_scene(load_mesh(mesh_path), [load_mesh(p) for p in context_paths], name=str(mesh_path))


def cast_rays(scene: Scene, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
    """First hits of rays (N, 3) origins (broadcastable) and unit directions (N, 3).

    Returns t (N,) float64 distance (inf: no hit), geometry (N,) int64 (-1: no hit),
    face (N,) int64 (-1: no hit), bary (N, 2) float64 (see the module docstring).
    """
    import open3d as o3d

    directions = np.asarray(directions)
    origins = np.broadcast_to(origins, directions.shape)
    rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
    hits = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    geometry = hits["geometry_ids"].numpy().astype(np.int64)
    none = geometry == INVALID
    geometry[none] = -1
    face = hits["primitive_ids"].numpy().astype(np.int64)
    face[none] = -1
    return {"t": hits["t_hit"].numpy().astype(np.float64), "geometry": geometry, "face": face,
            "bary": hits["primitive_uvs"].numpy().astype(np.float64)}


def interpolate(corner_values: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-corner values (F, 3, C) at faces (N,) and bary (N, 2) -> (N, C)."""
    b1, b2 = bary[:, 0:1], bary[:, 1:2]
    c = corner_values[face]
    return (1.0 - b1 - b2) * c[:, 0] + b1 * c[:, 1] + b2 * c[:, 2]


def interpolate_vertices(values: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex values (V, C) on triangles faces (F, 3) at
    faces (N,) and bary (N, 2) -> (N, C); gathers only the N hit triangles' corners."""
    corners = faces[face]
    b1, b2 = bary[:, 0:1], bary[:, 1:2]
    return (1.0 - b1 - b2) * values[corners[:, 0]] + b1 * values[corners[:, 1]] + b2 * values[corners[:, 2]]


def surface_attributes(mesh: TriMesh, face: np.ndarray, bary: np.ndarray) -> dict[str, np.ndarray]:
    """Position, shading normal, geometric normal and UV at hits on `mesh`.

    face (N,) int64 (all valid), bary (N, 2). Returns float64 arrays: position (N, 3),
    normal (N, 3) unit (interpolated vertex normals, geometric where the mesh has none),
    geometric (N, 3) unit, uv (N, 2) (NaN when the mesh has no UVs).
    """
    position = interpolate_vertices(mesh.vertices, mesh.faces, face, bary)
    geometric = mesh.face_normals[face]
    if mesh.vertex_normals is not None:
        normal = interpolate_vertices(mesh.vertex_normals, mesh.faces, face, bary)
        length = np.linalg.norm(normal, axis=-1, keepdims=True)
        # Opposite vertex normals across a crease can cancel; the face normal is then the only answer.
        normal = np.where(length > 1e-9, normal / np.maximum(length, 1e-300), geometric)
    else:
        normal = geometric
    if mesh.corner_uvs is not None:
        uv = interpolate(mesh.corner_uvs, face, bary)
    else:
        uv = np.full((len(face), 2), np.nan)
    return {"position": position, "normal": normal, "geometric": geometric, "uv": uv}


def fibonacci_sphere(count: int) -> np.ndarray:
    """`count` near-uniform unit directions (count, 3): the spherical Fibonacci lattice,
    z_i = 1 - (2i + 1)/count, phi_i = 2 pi i / golden ratio (Gonzalez 2010, "Measurement
    of areas on a sphere using Fibonacci and latitude-longitude lattices", eq. 2). Each point
    stands for an equal solid angle 4 pi / count."""
    if count < 1:
        raise ValueError(f"fibonacci_sphere needs count >= 1, got {count}")
    i = np.arange(count, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / count
    phi = 2.0 * np.pi * i / ((1.0 + np.sqrt(5.0)) / 2.0)
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def visibility(scene: Scene, points: np.ndarray, normals: np.ndarray, directions: np.ndarray,
               offset: float, chunk_rays: int = 1 << 21) -> np.ndarray:
    """Which of D directions each surface point sees unoccluded, packed.

    points (N, 3), normals (N, 3) unit geometric normals, directions (D, 3) unit,
    offset: distance (mesh units) along the normal from which shadow rays start, so that
    they do not hit their own triangle. Directions below the triangle's plane (d . n <= 0)
    are not cast and are marked 1: a bit records what a cast ray met, and whether light
    from below the tangent plane counts is the reflection model's clamped cosine about the
    *shading* normal. (Marked 0, they read as occluders wherever the interpolated shading
    normal and the face normal straddle a direction's horizon: a thin band along a great
    circle of every faceted sphere lost that direction's whole visibility cell: a dark arc
    across the re-renderings.) Everything in the scene (the object and the context) occludes. Returns
    (N, ceil(D / 8)) uint8, np.packbits over D (bit order 'big'), 1 = unoccluded.
    """
    import open3d as o3d

    n, d = len(points), len(directions)
    packed = np.zeros((n, (d + 7) // 8), dtype=np.uint8)
    per_chunk = max(1, chunk_rays // max(d, 1))
    dirs32 = directions.astype(np.float32)
    for s in range(0, n, per_chunk):
        p = points[s:s + per_chunk]
        nrm = normals[s:s + per_chunk]
        above = nrm @ directions.T > 0  # (n, D)
        idx_point, idx_dir = np.nonzero(above)  # row-major, the order of above's True entries
        rays = np.empty((len(idx_point), 6), np.float32)
        rays[:, :3] = (p + offset * nrm).astype(np.float32)[idx_point]
        rays[:, 3:] = dirs32[idx_dir]
        occluded = scene.raycaster.test_occlusions(o3d.core.Tensor.from_numpy(rays)).numpy()
        free = np.ones_like(above)
        free[above] = ~occluded.astype(bool)
        packed[s:s + per_chunk] = np.packbits(free, axis=1)
    return packed
