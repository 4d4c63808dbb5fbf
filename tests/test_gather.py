"""Stage gather on synthetic scenes with analytic truth: a unit sphere (icosphere mesh with
exact vertex normals) above a context plane, cameras around it, linear EXRs written here.

References: the closed-form ray-sphere and ray-plane intersections; a brute-force
Moller-Trumbore loop over every triangle (independent of open3d); bisection for the
water-filling levels; Monte Carlo over uniform directions for the equal-area bins.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from core.camera import Camera, save_cameras
from core.capture import load_capture
from core.errors import CaptureError
from core.files import read_exr, write_exr
from core.raycast import TriMesh, build_scene, fibonacci_sphere, load_mesh, load_scene, visibility
from stages.gather import (Conf, SampleReservoir, bin_centres, budget_stride, boundary_pixels, normal_bin, run,
                           stratified_allocation, trace_stride, trace_view, water_fill)

TOL = {
    # Interpolated vertex normals of a sphere mesh are exactly p/|p| at the flat-triangle hit;
    # the analytic sphere hit lies along the ray within the sagitta (2e-4 at subdivision 5:
    # triangles of circumradius 0.02 rad) over n.v, i.e. an angle of 2e-4 tan(78.5 deg) =
    # 0.057 deg at n.v = 0.2 for average triangles (measured max 0.075 deg: midpoint
    # subdivision leaves some triangles 1.3x larger). The requirement is 0.1 deg.
    "normal_deg": 0.1,
    # Position vs the analytic sphere: sagitta / n.v = 2e-4 / 0.2 = 1e-3, plus float32 rays.
    "position": 1.2e-3,
    # open3d casts in float32 and we interpolate in float64: the brute-force float64 loop
    # agrees to float32 rounding of coordinates of size ~5.
    "loop_float32": 2e-5,
    # Monte Carlo bin counts: 2e6 uniform directions over 512 bins, 3906 expected per bin,
    # sigma = 62.5; 5 sigma over 512 bins is exceeded with probability < 1e-3.
    "bin_sigma": 5.0,
    # Fibonacci lattice: counts in a spherical cap match its area to within a few points
    # (discrepancy of the lattice, Gonzalez 2010): 1.5 % of D=2000 at worst for caps here.
    "fib_cap_fraction": 0.015,
    # n.v of the mesh vs the analytic sphere: the 0.057 deg normal error moves n.v by < 0.001.
    "cos_margin": 0.002,
    # Interpolated radial vertex normals vs the radial direction of the interpolated
    # position: identical in exact arithmetic; float32 storage (1e-7) is 1e-5 deg.
    "radial_deg": 1e-4,
    # Faceting bound sagitta * tan(theta) is first order in the sagitta: 10 % for its second
    # order and float32 rays, plus 0.002 deg for float32 positions near normal incidence.
    "facet_bound": 1.1,
    "facet_floor_deg": 0.002,
    # Water-filling level by bisection to 1e-10 of the largest count.
    "level": 1e-6,
    # Re-render EXR (float32) vs the same forward model evaluated here in float64: float32 rounding.
    "render_float32": 1e-5,
    # A pixel counts as shadowed when occlusion removes more than 1 % of its brightest channel
    # (the plane hides about half the sky of the sphere's bottom: tens of percent there).
    "occlusion_visible": 0.01,
    # A context point's radiance from the nearest pixel: the smooth test texture changes by
    # <= 0.3 per unit, a pixel covers ~0.025 units at these distances (0.75 %).
    "near_pixel": 0.01,
    # ... its worst point: a camera at 10-20 deg above the plane stretches the footprint 3-6x
    # (measured: median 0.09 %, 99th percentile 0.7 %, worst 1.6 %).
    "near_pixel_max": 0.03,
}
SPHERE_SUBDIV = 5
PLANE_Z, PLANE_HALF = -1.2, 3.0


def icosphere(subdiv: int, centre=(0.0, 0.0, 0.0), radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    mesh = o3d.geometry.TriangleMesh.create_icosahedron(1.0).subdivide_midpoint(subdiv)
    v = np.asarray(mesh.vertices)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return v * radius + np.asarray(centre), np.asarray(mesh.triangles).astype(np.int64)


def plane(z: float = PLANE_Z, half: float = PLANE_HALF) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def write_ply(path, vertices, faces, normals=None):
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    if normals is not None:
        mesh.vertex_normals = o3d.utility.Vector3dVector(normals)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert o3d.io.write_triangle_mesh(str(path), mesh, write_ascii=False)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) for a camera at `eye` looking at `target` (x right, y down, z forward)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def make_camera(eye, width=160, height=120, focal=200.0, distortion=(-0.05, 0.01, 0.0005, -0.0003), name="v"):
    R, t = look_at(eye)
    params = [focal, focal * 1.01, width / 2 + 1.3, height / 2 - 0.7, *distortion]
    return Camera(f"photos/{name}.dng", "OPENCV", width, height, params, R.tolist(), t.tolist())


def sphere_hit(origin, dirs, centre=np.zeros(3), radius=1.0):
    """Closed-form first intersection of rays with a sphere: t (N,) (nan: miss)."""
    oc = origin - centre
    b = dirs @ oc
    c = oc @ oc - radius ** 2
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, -b - np.sqrt(disc), np.nan)


def sphere_scene(subdiv=SPHERE_SUBDIV, with_plane=True):
    v, f = icosphere(subdiv)
    context = [TriMesh(*plane())] if with_plane else []
    return build_scene(TriMesh(v, f, v.copy()), context)


def write_capture(tmp_path, cameras, downscale=1, clip_fraction=0.05, seed=1):
    """A capture dir and an OUT dir with cameras.json and linear EXRs of known values."""
    data, out = tmp_path / "data", tmp_path / "out"
    (data / "photos").mkdir(parents=True)
    (data / "capture.toml").write_text('[object]\nmesh = "object.ply"\ncontext = ["context/plane.ply"]\n')
    v, f = icosphere(SPHERE_SUBDIV)
    write_ply(data / "object.ply", v, f, v)
    write_ply(data / "context" / "plane.ply", *plane())
    rng = np.random.default_rng(seed)
    truth = {}
    for cam in cameras:
        name = cam.photo.split("/")[-1][:-4]
        (data / "photos" / f"{name}.dng").write_bytes(b"")
        h, w = int(round(cam.height / downscale)), int(round(cam.width / downscale))
        rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
        rgb = np.stack([rows, cols, rows * w + cols], -1) + rng.uniform(0, 0.5, (h, w, 3)).astype(np.float32)
        var = rgb * 1e-3
        mask = (rng.random((h, w)) > clip_fraction).astype(np.float32)
        rgb[3, 5] = np.inf  # a non-finite value must be caught even where the mask says valid
        write_exr(out / "linear" / f"{name}.exr", np.concatenate([rgb, mask[..., None], var], -1),
                  ["R", "G", "B", "mask", "var.R", "var.G", "var.B"], {"pipeline:downscale": downscale})
        truth[name] = (rgb, mask > 0.5, var)
    save_cameras(out / "cameras.json", cameras)
    return load_capture(data), out, truth


def four_cameras(width=160, height=120, focal=200.0):
    eyes = [(4, 0, 0.5), (0, 4, 1.5), (-3, -2.5, -0.5), (0.3, 0.2, 4)]
    return [make_camera(e, width, height, focal, name=f"v{i}") for i, e in enumerate(eyes)]


def boundary_neighbourhood(mask):
    """Pixels within one pixel (8-neighbourhood) of a change in `mask` (h, w) bool."""
    pad = np.pad(mask, 1, mode="edge")
    h, w = mask.shape
    change = np.zeros_like(mask)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            change |= pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] != mask
    return change


def angle_deg(a, b):
    """Angle between direction arrays (..., 3), in float64 by atan2(|a x b|, a.b): arccos of
    a float32 dot product cannot resolve angles below 0.02 deg."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def test_reference_helpers_detect_misses_and_small_angles():
    """The references above must be able to fail: a miss is a miss, tiny angles resolve."""
    tri = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    t, k, (b1, b2) = moller_trumbore(np.array([0.2, 0.3, 1.0]), np.array([0.0, 0, -1]), tri)
    assert (k, round(t, 12), round(b1, 12), round(b2, 12)) == (0, 1.0, 0.2, 0.3)
    assert moller_trumbore(np.array([0.8, 0.3, 1.0]), np.array([0.0, 0, -1]), tri)[1] == -1
    assert moller_trumbore(np.array([0.2, 0.3, 1.0]), np.array([0.0, 0, 1]), tri)[1] == -1  # behind
    t = sphere_hit(np.array([0.0, 0, 5]), np.array([[0.0, 0, -1], [0.0, 0.6, -0.8], [1.0, 0, 0]]))
    assert t[0] == 4.0 and np.isnan(t[1:]).all()
    assert np.isclose(angle_deg([1, 0, 0], [np.cos(1e-6), np.sin(1e-6), 0]), np.degrees(1e-6), rtol=1e-6)
    mask = np.zeros((5, 5), bool)
    mask[2, 2] = True
    assert boundary_neighbourhood(mask).sum() == 9


# --- geometry --------------------------------------------------------------------------------

def test_sphere_normals_match_analytic():
    scene = sphere_scene()
    cam = make_camera((3.0, -2.0, 1.5))
    tr = trace_view(cam, scene, Conf())
    rows, cols = np.meshgrid(tr["rows"], tr["cols"], indexing="ij")
    origin, dirs = cam.pixel_rays(np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2))
    t = sphere_hit(origin, dirs).reshape(rows.shape)
    p_true = origin + t[..., None] * dirs.reshape(*rows.shape, 3)
    cos_true = -np.sum(p_true * dirs.reshape(*rows.shape, 3), -1)
    judged = tr["object"] & (cos_true > 0.2)
    assert judged.sum() > 5000
    err = angle_deg(tr["normal"][judged].astype(float), p_true[judged])
    assert err.max() < TOL["normal_deg"], f"max normal error {err.max():.4f} deg"
    print(f"sphere normals: max {err.max():.4f} deg, median {np.median(err):.4f} deg over {judged.sum()} px")
    assert np.abs(tr["position"][judged] - p_true[judged]).max() < TOL["position"]
    # View directions are unit and point back along the ray.
    assert np.allclose(np.linalg.norm(tr["view"], axis=-1), 1, atol=1e-6)
    # The object mask differs from the analytic disc only at the silhouette (faceting).
    analytic = np.isfinite(t)
    assert not (tr["object"] & ~analytic).any()
    assert ((analytic & ~tr["object"]) & (cos_true > 0.05)).sum() == 0


def moller_trumbore(origin, d, tri):
    """Brute force over all triangles (T, 3, 3): nearest t, index and barycentrics (b1, b2)."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = origin - tri[:, 0]
        b1 = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        b2 = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
    ok = (np.abs(det) > 1e-12) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (t > 0)
    if not ok.any():
        return np.inf, -1, None
    i = np.flatnonzero(ok)[np.argmin(t[ok])]
    return t[i], i, (b1[i], b2[i])


def test_vectorized_equals_slow_loop():
    v, f = icosphere(2)
    pv, pf = plane()
    scene = build_scene(TriMesh(v, f, v.copy()), [TriMesh(pv, pf)])
    cam = make_camera((2.6, 1.1, 0.4), width=16, height=12, focal=16.0, distortion=(-0.2, 0.05, 0.002, -0.001))
    tr = trace_view(cam, scene, Conf())
    tris = np.concatenate([v[f], pv[pf]])
    checked = 0
    for i in range(cam.height):
        for j in range(cam.width):
            origin, d = cam.pixel_rays(np.array([j + 0.5, i + 0.5]))
            t, k, bary = moller_trumbore(origin, d, tris)
            on_object = 0 <= k < len(f)
            assert tr["object"][i, j] == on_object, (i, j)
            assert tr["hit"][i, j] == (k >= 0), (i, j)
            assert np.allclose(tr["view"][i, j], -d, atol=1e-6)
            if not on_object:
                assert tr["face"][i, j] == -1 and np.isnan(tr["normal"][i, j]).all()
                continue
            b1, b2 = bary
            corners = f[k]
            n = (1 - b1 - b2) * v[corners[0]] + b1 * v[corners[1]] + b2 * v[corners[2]]
            assert tr["face"][i, j] == k
            assert np.abs(tr["position"][i, j] - (origin + t * d)).max() < TOL["loop_float32"] * 5
            assert np.abs(tr["normal"][i, j] - n / np.linalg.norm(n)).max() < TOL["loop_float32"]
            g = np.cross(v[corners[1]] - v[corners[0]], v[corners[2]] - v[corners[0]])
            assert tr["front"][i, j] == (g @ -d > 0)
            assert abs(tr["depth"][i, j] - t) < TOL["loop_float32"] * 5
            checked += 1
    assert checked > 20


def test_geometric_normal_when_mesh_has_none_and_outward_orientation():
    v, f = icosphere(3)
    inward = build_scene(TriMesh(v, f[:, ::-1].copy(), -v))  # wound inward, normals inward
    assert any("winding was reversed" in n for n in inward.notes)
    assert any("vertex normals pointed inward" in n for n in inward.notes)
    plain = build_scene(TriMesh(v, f[:, ::-1].copy()))  # no vertex normals
    cam = make_camera((0.0, -3.0, 0.5))
    for scene in (inward, plain):
        tr = trace_view(cam, scene, Conf())
        on = tr["object"]
        assert (np.sum(tr["normal"][on] * tr["position"][on], -1) > 0).all()
    tr = trace_view(cam, plain, Conf())
    on = tr["object"]
    assert np.allclose(tr["normal"][on], plain.mesh.face_normals[tr["face"][on]], atol=1e-7)


def test_silhouette_edge_pixels():
    scene = sphere_scene()
    cam = make_camera((0.0, 3.5, 0.0), distortion=(0, 0, 0, 0))
    tr = trace_view(cam, scene, Conf())
    obj = tr["object"]
    # Every object pixel with a non-object 8-neighbour is an edge pixel (brute-force neighbourhood).
    h, w = obj.shape
    for i, j in zip(*np.nonzero(obj)):
        nb = obj[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
        if not nb.all():
            assert tr["edge"][i, j]
    # Pixels well inside the disc are not edges.
    centre = cam.world_to_pixel(np.zeros(3))[0]
    r_px = np.hypot(*np.meshgrid(tr["cols"] + 0.5 - centre[0], tr["rows"] + 0.5 - centre[1]))
    disc_px = cam.params[0] * np.tan(np.arcsin(1 / 3.5))
    assert not tr["edge"][r_px < 0.8 * disc_px].any()


def test_self_occlusion_depth_jump_is_an_edge():
    """A small sphere in front of a big one (one object mesh): where the small one's outline
    crosses the big one, both sides are object pixels, and the depth jump marks them."""
    va, fa = icosphere(4, (0, 0, 0), 1.0)
    vb, fb = icosphere(4, (0, -1.8, 0.3), 0.4)
    scene = build_scene(TriMesh(np.r_[va, vb], np.r_[fa, fb + len(va)], np.r_[va, (vb - [0, -1.8, 0.3]) / 0.4]))
    cam = make_camera((0.0, -4.0, 0.0), distortion=(0, 0, 0, 0))
    tr = trace_view(cam, scene, Conf())
    small = tr["object"] & (tr["face"] >= len(fa))
    big = tr["object"] & (tr["face"] < len(fa)) & (tr["face"] >= 0)
    # Brute force: an object pixel whose 8-neighbourhood holds pixels of both spheres.
    h, w = small.shape
    crossing = np.zeros_like(small)
    for i, j in zip(*np.nonzero(tr["object"])):
        win = (slice(max(i - 1, 0), i + 2), slice(max(j - 1, 0), j + 2))
        crossing[i, j] = small[win].any() and big[win].any()
    assert crossing.sum() > 20
    assert tr["edge"][crossing].all()
    # The depth test is what catches them: with an infinite allowed jump, some are missed.
    assert not boundary_pixels(tr["object"], tr["depth"], np.inf)[crossing].all()


def test_obj_uvs_are_interpolated(tmp_path):
    """On a flat OBJ grid whose uv is an affine function of position, barycentric
    interpolation reproduces that function exactly at every hit."""
    n = 6
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    verts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], -1)
    uv = np.stack([0.25 + 0.3 * verts[:, 0] - 0.1 * verts[:, 1], 0.5 + 0.2 * verts[:, 1]], -1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j
            faces += [(a, b, c), (a, c, d)]
    lines = [f"v {p[0]} {p[1]} {p[2]}" for p in verts] + [f"vt {u} {v}" for u, v in uv]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    (tmp_path / "grid.obj").write_text("\n".join(lines) + "\n")
    scene = load_scene(tmp_path / "grid.obj")
    cam = make_camera((0.3, 0.2, 3.0))
    tr = trace_view(cam, scene, Conf())
    on = tr["object"]
    p = tr["position"][on].astype(float)
    expect = np.stack([0.25 + 0.3 * p[:, 0] - 0.1 * p[:, 1], 0.5 + 0.2 * p[:, 1]], -1)
    assert on.sum() > 1000 and np.abs(tr["uv"][on] - expect).max() < TOL["loop_float32"]
    # No vertex normals in the file: geometric normals, facing the camera above the grid.
    assert np.allclose(tr["normal"][on], [0, 0, 1])


# --- visibility --------------------------------------------------------------------------------

def surface_point(scene, direction):
    """The mesh point and face normal hit by a ray from just outside the unit sphere towards
    its centre along -direction (starting above the plane, so that the plane is not hit)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    hits = scene.raycaster.cast_rays(o3d.core.Tensor(np.r_[1.05 * d, -d][None].astype(np.float32)))
    assert int(hits["geometry_ids"].numpy()[0]) == scene.object_id
    face = int(hits["primitive_ids"].numpy()[0])
    b1, b2 = hits["primitive_uvs"].numpy()[0].astype(float)
    tri = scene.mesh.vertices[scene.mesh.faces[face]]
    return (1 - b1 - b2) * tri[0] + b1 * tri[1] + b2 * tri[2], scene.mesh.face_normals[face]


@pytest.mark.parametrize("polar_deg", [180.0, 150.0, 120.0, 60.0])
def test_visibility_plane_occludes_directions_towards_it(polar_deg):
    scene = sphere_scene(4)
    th = np.radians(polar_deg)
    p, n = surface_point(scene, [np.sin(th), 0.3 * np.sin(th), np.cos(th)])
    dirs = fibonacci_sphere(256)
    free = np.unpackbits(visibility(scene, p[None], n[None], dirs, 1e-5), axis=1, count=256)[0].astype(bool)
    above = dirs @ n > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (PLANE_Z - p[2]) / dirs[:, 2]
    q = p + t[:, None] * dirs
    onplane = (t > 0) & (np.abs(q[:, 0]) <= PLANE_HALF) & (np.abs(q[:, 1]) <= PLANE_HALF)
    # A convex object does not shadow itself from above its tangent plane; below it nothing is cast (1).
    truth = ~above | ~onplane
    clear = (np.abs(dirs @ n) > 0.03) & ~(np.isclose(np.abs(q[:, :2]), PLANE_HALF, atol=0.1).any(-1) & (t > 0))
    assert np.array_equal(free[clear], truth[clear])
    assert free[~above].all()  # not cast: the shading normal's clamped cosine decides (raycast.visibility)
    if polar_deg == 180.0:
        assert (~free[above]).mean() > 0.9  # the bottom sees mostly plane
    assert free[above & (dirs[:, 2] > 0)].all()  # nothing is above the sphere


def test_visibility_object_shadows_itself():
    va, fa = icosphere(3, (0, 0, 0), 1.0)
    vb, fb = icosphere(3, (2.5, 0, 0), 0.8)
    scene = build_scene(TriMesh(np.r_[va, vb], np.r_[fa, fb + len(va)]))
    p, n = surface_point(scene, [1.0, 0.05, 0.02])  # on sphere A, facing sphere B
    dirs = fibonacci_sphere(512)
    free = np.unpackbits(visibility(scene, p[None], n[None], dirs, 1e-5), axis=1, count=512)[0].astype(bool)
    t_b = sphere_hit(p, dirs, np.array([2.5, 0, 0]), 0.8)
    # Leave out directions grazing sphere B's outline, where faceting decides.
    oc = p - np.array([2.5, 0, 0])
    miss_margin = np.abs((dirs @ oc) ** 2 - (oc @ oc - 0.8 ** 2)) > 0.05
    above = dirs @ n > 0.03
    judged = above & miss_margin
    assert np.array_equal(free[judged], ~np.isfinite(t_b)[judged] | (t_b[judged] < 0))
    assert (~free[above & np.isfinite(t_b)]).sum() > 10


def test_convex_object_alone_darkens_nothing_in_the_forward_model():
    """Issue 19's seam: a thin dark arc in every re-rendering of a glossy sphere. On a faceted
    mesh the shading normal (interpolated) and the face normal (from which shadow rays are
    cast) differ by a degree or two, so for every visibility direction there is a band of
    points, along a great circle, where the direction is below the face's plane but above the
    shading normal's. Visibility marked those directions 0 and the forward model took them
    for occluders, removing their whole cell from the irradiance and the lobe. A convex
    object with no context occludes nothing: with its visibility, the forward model must
    give exactly what it gives without (float32 rounding of the lookups)."""
    from core.inverse import forward
    from core.raycast import cast_rays, surface_attributes
    from core.reflect.latlong import load_envmap
    from fixtures import LIGHTING

    v, f = icosphere(2)  # coarse: shading and face normals differ by up to ~4 deg
    scene = build_scene(TriMesh(v, f, v.copy()))
    rng = np.random.default_rng(4)
    toward = rng.normal(size=(4000, 3))
    toward /= np.linalg.norm(toward, axis=1, keepdims=True)
    hits = cast_rays(scene, 1.5 * toward, -toward)
    attrs = surface_attributes(scene.mesh, hits["face"], hits["bary"])
    normal = attrs["normal"]
    view = normal + rng.normal(scale=0.5, size=normal.shape)
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    keep = np.sum(view * normal, axis=1) > 0.2
    normal, view, pos, geo = normal[keep], view[keep], attrs["position"][keep], attrs["geometric"][keep]
    dirs = fibonacci_sphere(128)
    vis = forward.Visibility.build(dirs, visibility(scene, pos, geo, dirs, 1e-5))
    straddle = ((normal @ dirs.T > 0) & (geo @ dirs.T <= 0)).any(axis=1)
    assert straddle.mean() > 0.2  # the case the seam came from is common here, not a corner
    image = load_envmap(str(LIGHTING / "sunset.exr"))
    env = forward.Environment.from_latlong(forward.downsample_if_larger(image, 64))
    e_open = env.irradiance(normal)
    e_vis = env.with_visibility(vis).irradiance(normal, vis)
    np.testing.assert_allclose(e_vis, e_open, rtol=TOL["render_float32"], atol=0)
    s_open = forward.specular_terms(env, normal, view, 0.15).evaluate(1.5)
    s_vis = forward.specular_terms(env, normal, view, 0.15, vis=vis).evaluate(1.5)
    np.testing.assert_allclose(s_vis, s_open, rtol=TOL["render_float32"], atol=0)


def test_fibonacci_sphere_is_uniform():
    d = fibonacci_sphere(2000)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for axis in axes:
        for cos_a in (0.9, 0.5, 0.0, -0.4):
            frac = np.mean(d @ axis > cos_a)
            assert abs(frac - (1 - cos_a) / 2) < TOL["fib_cap_fraction"]  # cap area / 4 pi


# --- bins and stratification ---------------------------------------------------------------------

def test_normal_bins_are_equal_area():
    rng = np.random.default_rng(4)
    d = rng.normal(size=(2_000_000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    counts = np.bincount(normal_bin(d, 512), minlength=512)
    expected = len(d) / 512
    assert np.abs(counts - expected).max() < TOL["bin_sigma"] * np.sqrt(expected)
    assert np.array_equal(normal_bin(bin_centres(512), 512), np.arange(512))
    with pytest.raises(ValueError):
        normal_bin(d[:3], 100)


def test_water_fill_matches_bisection():
    rng = np.random.default_rng(5)
    counts = rng.integers(0, 50, (30, 7)) * (rng.random((30, 7)) > 0.3)
    targets = rng.random(30) * counts.sum(1)
    level = water_fill(counts, targets)
    for c, target, mu in zip(counts, targets, level):
        lo, hi = 0.0, float(c.max()) + 1
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np.minimum(c, mid).sum() < target else (lo, mid)
        assert abs(np.minimum(c, mu).sum() - target) < TOL["level"]
        assert abs(mu - hi) < TOL["level"] or np.minimum(c, hi).sum() == np.minimum(c, mu).sum()


def test_stratified_allocation():
    rng = np.random.default_rng(6)
    counts = rng.integers(0, 400, (50, 6)) * (rng.random((50, 6)) > 0.4)
    counts[0] = [5000, 0, 0, 0, 0, 1]  # a crowded bin must not crowd out others
    k = stratified_allocation(counts, 3000)
    assert k.sum() == 3000 and (k <= counts).all()
    assert ((k.sum(1) > 0) == (counts.sum(1) > 0)).all()  # every bin keeps samples
    assert k[0, 5] == 1  # a photo's lone sample in a bin is kept when the bin is not starved
    assert np.array_equal(stratified_allocation(counts, counts.sum() + 5), counts)


def test_reservoir_streams_exactly():
    """Streaming cut-after-every-photo keeps, per cell, the smallest keys of all its samples."""
    rng = np.random.default_rng(7)
    nbins, nphotos, budget, seed = 8, 5, 300, 11
    photos = [rng.integers(0, nbins, rng.integers(50, 400)).astype(np.int32) for _ in range(nphotos)]
    res = SampleReservoir(nbins, nphotos, budget, seed)
    ids = []
    start = 0
    for p, bins in enumerate(photos):
        ident = np.arange(start, start + len(bins))
        start += len(bins)
        ids.append(ident)
        res.add(p, bins, lambda index, ident=ident: {"id": ident[index]})
    out = res.result()
    keys_rng = np.random.default_rng(seed)
    keys = np.concatenate([keys_rng.integers(0, 1 << 40, len(b), dtype=np.int64) for b in photos])
    all_bins, all_photos = np.concatenate(photos), np.concatenate([np.full(len(b), p) for p, b in enumerate(photos)])
    counts = np.zeros((nbins, nphotos), int)
    np.add.at(counts, (all_bins, all_photos), 1)
    final = stratified_allocation(counts, budget)
    assert len(out["bin"]) <= budget
    for b in range(nbins):
        for p in range(nphotos):
            cell = (all_bins == b) & (all_photos == p)
            got = np.sort(out["id"][(out["bin"] == b) & (out["photo"] == p)])
            if counts[b, p] == 0:
                assert got.size == 0
                continue
            assert final[b, p] - 1 <= got.size <= final[b, p] + 1
            smallest = np.flatnonzero(cell)[np.argsort(keys[cell], kind="stable")][:got.size]
            assert np.array_equal(got, np.sort(smallest))
            w = out["weight"][(out["bin"] == b) & (out["photo"] == p)]
            assert np.isclose(w.sum(), counts[b, p], rtol=1e-6)


# --- the stage ------------------------------------------------------------------------------------

SCHEMA = {  # key: (dtype kind/name, shape builder from N, D, P)
    "position": ("float32", lambda n, d, p: (n, 3)), "normal": ("float32", lambda n, d, p: (n, 3)),
    "view": ("float32", lambda n, d, p: (n, 3)), "radiance": ("float32", lambda n, d, p: (n, 3)),
    "variance": ("float32", lambda n, d, p: (n, 3)), "uv": ("float32", lambda n, d, p: (n, 2)),
    "photo": ("int32", lambda n, d, p: (n,)), "pixel": ("int32", lambda n, d, p: (n, 2)),
    "face": ("int32", lambda n, d, p: (n,)), "bin": ("int32", lambda n, d, p: (n,)),
    "weight": ("float32", lambda n, d, p: (n,)), "vis_dirs": ("float32", lambda n, d, p: (d, 3)),
    "visibility": ("uint8", lambda n, d, p: (n, (d + 7) // 8)), "photos": ("U", lambda n, d, p: (p,)),
    "nbins": ("int", lambda n, d, p: ()),
    # The near field (one entry per occluded direction, K of them; the plane is context, so no
    # object entries): shapes checked against near_ptr in test_stage_near_field_*.
    "near_ptr": ("int64", lambda n, d, p: (n + 1,)), "near_dir": ("int16", None),
    "near_object": ("bool", None), "near_radiance": ("float32", None),
    "near_obj_position": ("float32", None), "near_obj_normal": ("float32", None),
    "near_obj_visibility": ("uint8", None),
}


def test_stage_samples_schema_radiance_and_masks(tmp_path):
    cams = four_cameras(width=320, height=240, focal=400.0)  # full sensor; linear is downscaled by 2
    capture, out, truth = write_capture(tmp_path, cams, downscale=2)
    conf = Conf(visibility_dirs=60, budget=10**6, normal_bands=8)
    result = run(conf, capture, out)
    with np.load(out / "gather" / "samples.npz", allow_pickle=False) as z:
        s = {k: z[k] for k in z.files}
    n, d, p = len(s["bin"]), 60, len(cams)
    assert set(s) == set(SCHEMA)
    k = int(s["near_ptr"][-1])
    assert s["near_dir"].shape == s["near_object"].shape == (k,) and s["near_radiance"].shape == (k, 3)
    assert s["near_obj_position"].shape[0] == s["near_obj_visibility"].shape[0] == int(s["near_object"].sum())
    for key, (dtype, shape) in SCHEMA.items():
        if shape is not None:
            assert s[key].shape == shape(n, d, p), key
        assert (s[key].dtype.kind == "U") if dtype == "U" else (s[key].dtype.kind == "i") if dtype == "int" \
            else s[key].dtype == dtype, key
    assert list(s["photos"]) == ["v0", "v1", "v2", "v3"] and int(s["nbins"]) == 128
    assert np.all(s["weight"] == 1)  # everything fits the budget
    record = json.loads((out / "gather" / "gather.json").read_text())
    maps = {name: dict(np.load(out / "gather" / "maps" / f"{name}.npz")) for name in s["photos"]}
    total = {"clipped": 0, "grazing": 0, "valid": 0}
    for i, name in enumerate(s["photos"]):
        rgb, mask, var = truth[name]
        m = maps[name]
        assert m["object"].shape == rgb.shape[:2] and float(m["downscale"]) == 2
        sel = s["photo"] == i
        r, c = s["pixel"][sel, 0], s["pixel"][sel, 1]
        # A sample's radiance and variance are the linearized photo's at that pixel, bit for bit.
        assert np.array_equal(s["radiance"][sel], rgb[r, c]) and np.array_equal(s["variance"][sel], var[r, c])
        assert np.array_equal(s["normal"][sel], m["normal"][r, c])
        # Every clipped or non-finite object pixel is masked and never a sample.
        bad = m["object"] & (~mask | ~np.isfinite(rgb).all(-1))
        assert np.array_equal(m["clipped"], bad) and not (m["valid"] & bad).any()
        # Every grazing pixel (analytic sphere n.v below the threshold) is masked.
        cam = cams[i].scaled(2)
        rows, cols = np.mgrid[0:cam.height, 0:cam.width]
        origin, dirs = cam.pixel_rays(np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2))
        t = sphere_hit(origin, dirs)
        cos_true = (-np.sum((origin + t[:, None] * dirs) * dirs, -1)).reshape(rows.shape)
        grazing_true = m["object"] & (cos_true < conf.min_cos_view - TOL["cos_margin"])
        assert grazing_true.any() and m["grazing"][grazing_true].all() and not m["valid"][grazing_true].any()
        assert (np.sum(s["normal"][sel] * s["view"][sel], -1) >= conf.min_cos_view).all()
        # With stride 1 and a budget that fits everything, the samples are exactly the valid pixels.
        valid_r, valid_c = np.nonzero(m["valid"])
        assert np.array_equal(np.sort(r * rgb.shape[1] + c), valid_r * rgb.shape[1] + valid_c)
        for k in total:
            total[k] += int(m[k].sum())
    for k, v in total.items():
        assert record["result"]["counts"][k] == v == result.counts[k]
    assert result.counts["samples"] == n == total["valid"]
    assert np.array_equal(s["bin"], normal_bin(s["normal"].astype(float), 128))
    assert np.all(np.diff(s["bin"]) >= 0)
    # Samples near the bottom of the sphere see the plane in some of their upper directions.
    free = np.unpackbits(s["visibility"], axis=1, count=d).astype(bool)
    low = s["normal"][:, 2] < -0.5
    assert low.any() and (~free[low] & (s["normal"][low] @ s["vis_dirs"].T > 0.1)).any(axis=1).all()
    # A second run is skipped; force recomputes.
    assert run(conf, capture, out).skipped and not run(conf, capture, out, force=True).skipped


def test_near_field_reads_linearizes_copies_and_the_samples_the_photos(tmp_path):
    # Photos of one constant radiance, and reduced copies (core.copies, as linearize writes
    # them) of twice it: the near field measures the copies' value, every other key of
    # samples.npz is the photos' own, and the copies are part of gather's fingerprint.
    from core.copies import reduced_path, write_reduced

    cams = four_cameras(width=320, height=240, focal=400.0)
    capture, out, _ = write_capture(tmp_path, cams)
    for path in sorted((out / "linear").glob("*.exr")):
        image, names, meta = read_exr(path)
        image[..., :3] = 0.5
        write_exr(path, image, names, meta)
    conf = Conf(visibility_dirs=60, budget=10**5, normal_bands=8)
    run(conf, capture, out)
    with np.load(out / "gather" / "samples.npz") as z:
        photos = {k: z[k] for k in z.files}
    for path in sorted((out / "linear").glob("*.exr")):
        image, names, _ = read_exr(path)
        write_reduced(reduced_path(path), np.ones_like(image[..., :3]), image[..., names.index("mask")] > 0.5,
                      1.0, 2)
    assert not run(conf, capture, out).skipped
    with np.load(out / "gather" / "samples.npz") as z:
        copies = {k: z[k] for k in z.files}
    context = ~photos["near_object"]
    assert context.sum() > 1000
    np.testing.assert_array_equal(photos["near_radiance"][context], 0.5)
    np.testing.assert_array_equal(copies["near_radiance"][context], 1.0)
    for key in set(photos) - {"near_radiance"}:
        np.testing.assert_array_equal(copies[key], photos[key], err_msg=key)


def test_stage_stratifies_to_budget(tmp_path):
    capture, out, _ = write_capture(tmp_path, four_cameras(), clip_fraction=0.0)
    full = run(Conf(visibility_dirs=8, budget=10**6, normal_bands=6), capture, out)
    budget = 2000
    result = run(Conf(visibility_dirs=8, budget=budget, normal_bands=6), capture, out)
    with np.load(out / "gather" / "samples.npz") as z:
        bins, weight = z["bin"], z["weight"]
    assert full.counts["samples"] > 3 * budget
    assert len(bins) == budget == result.counts["samples"]
    assert result.counts["normal_bins_kept"] == result.counts["normal_bins_gathered"]
    assert np.isclose(weight.sum(), full.counts["samples"], rtol=1e-5)
    strided = run(Conf(stride=2, visibility_dirs=8, budget=10**6, normal_bands=6), capture, out)
    with np.load(out / "gather" / "samples.npz") as z:
        assert (z["pixel"] % 2 == 0).all() and np.all(z["weight"] == 1)
    assert strided.counts["valid"] == full.counts["valid"]
    assert abs(strided.counts["samples"] / full.counts["samples"] - 0.25) < 0.02  # one pixel in four


def test_trace_stride_is_the_least_that_fits():
    assert trace_stride(240, 320, 4_000_000) == 1 and trace_stride(240, 320, 240 * 320) == 1
    assert trace_stride(240, 320, 240 * 320 - 1) == 2
    assert trace_stride(4000, 6000, 4_000_000) == 3  # 24 MP: 1334 x 2000 nodes (2 gives 6 M)
    for h, w, m in ((4000, 6000, 4_000_000), (120, 160, 2160), (1333, 2000, 10_000), (7, 5, 1)):
        t = trace_stride(h, w, m)
        assert -(-h // t) * -(-w // t) <= m and (t == 1 or -(-h // (t - 1)) * -(-w // (t - 1)) > m)


def test_a_large_view_is_traced_on_a_grid_with_its_samples_at_full_resolution(tmp_path):
    """A view over trace_max_pixels: its maps are on every t-th pixel (t = 3 does not divide
    160 x 120: the last partial row and column are kept), equal to the full trace at those
    nodes; its samples sit on the nodes and read the photo at their full-resolution pixels;
    the estimate's readers give the photo's size back."""
    from core.viewmap import map_stride, photo_size, read_view_map, to_photo
    from stages.estimate.inputs import linear_loader, pixel_normal_step

    capture, out, truth = write_capture(tmp_path, four_cameras(), clip_fraction=0.02)
    base = Conf(visibility_dirs=16, budget=10**6, normal_bands=6, near_field=False)
    run(base, capture, out)
    full = {n: dict(np.load(out / "gather" / "maps" / f"{n}.npz")) for n in truth}
    step_full = pixel_normal_step(out / "gather" / "maps", stride=3)
    result = run(dataclasses.replace(base, trace_max_pixels=54 * 40), capture, out)
    with np.load(out / "gather" / "samples.npz") as z:
        s = {k: z[k] for k in z.files}
    record = json.loads((out / "gather" / "gather.json").read_text())
    assert [v["trace_stride"] for v in record["views"]] == [3] * 4
    for i, name in enumerate(s["photos"]):
        rgb, mask, var = truth[name]
        with read_view_map(out / "gather" / "maps" / f"{name}.npz") as m:
            grid = {k: m[k] for k in m.files}
            assert map_stride(m) == 3 and photo_size(m) == (120, 160)
        assert grid["object"].shape == (40, 54)
        assert np.array_equal(grid["object"], full[name]["object"][::3, ::3])
        on = grid["object"]
        for key in ("position", "normal", "uv"):
            np.testing.assert_allclose(grid[key][on], full[name][key][::3, ::3][on], atol=1e-6)
        np.testing.assert_array_equal(grid["clipped"], full[name]["clipped"][::3, ::3])
        sel = s["photo"] == i
        r, c = s["pixel"][sel, 0], s["pixel"][sel, 1]
        assert np.all(r % 3 == 0) and np.all(c % 3 == 0)
        assert np.array_equal(s["radiance"][sel], rgb[r, c]) and np.array_equal(s["variance"][sel], var[r, c])
        valid_r, valid_c = np.nonzero(grid["valid"])  # a budget that fits all: every valid node
        assert np.array_equal(np.sort(r * 160 + c), np.sort(valid_r * 3 * 160 + valid_c * 3))
        image, usable = linear_loader(out / "linear", list(s["photos"]), out / "gather" / "maps")(i)
        assert usable.shape == image.shape[:2] == (120, 160)
        assert np.array_equal(usable, mask & to_photo(grid["object"] & ~grid["clipped"], 3, (120, 160)))
    assert result.counts["samples"] == len(s["bin"])
    # The normals' step per photo pixel: the grid's step over its 3 pixels (a sphere's is smooth).
    step = pixel_normal_step(out / "gather" / "maps", stride=1)
    assert abs(step / step_full - 1) < 0.05, (step, step_full)


def test_budget_stride_is_the_largest_that_keeps_the_wanted_pixels():
    assert budget_stride(7850, 400) == 4 and budget_stride(100, 400) == 1 and budget_stride(5e6, 0) == 1
    for pixels, wanted in ((7850.0, 400.0), (4.4e6, 32e3), (1e6, 1.33e5)):
        t = budget_stride(pixels, wanted)
        assert pixels / t ** 2 >= wanted > pixels / (t + 1) ** 2


def test_a_small_budget_traces_a_coarser_grid(tmp_path):
    """trace_oversample: four views of a sphere ~100 px across, a budget of 200 samples: each
    view is traced on the coarsest grid that still offers 8 x 200 / 4 object pixels."""
    capture, out, _ = write_capture(tmp_path, four_cameras(), clip_fraction=0.0)
    result = run(Conf(visibility_dirs=8, budget=200, normal_bands=6, near_field=False), capture, out)
    views = json.loads((out / "gather" / "gather.json").read_text())["views"]
    strides = [v["trace_stride"] for v in views]
    assert min(strides) >= 2, strides
    for v in views:
        assert v["object"] >= 8 * 200 / 4 * 0.8  # the probe's count is good to its 16-pixel grid
    assert result.counts["samples"] == 200
    every = run(Conf(visibility_dirs=8, budget=200, normal_bands=6, near_field=False, trace_oversample=0),
                capture, out)
    assert [v["trace_stride"] for v in json.loads((out / "gather" / "gather.json").read_text())["views"]] == [1] * 4
    assert every.counts["object"] > 3 * result.counts["object"]


def test_to_photo_repeats_each_node_over_its_pixels():
    from core.viewmap import to_photo

    grid = np.arange(6).reshape(2, 3)
    assert np.array_equal(to_photo(grid, 3, (5, 7)), np.repeat(np.repeat(grid, 3, 0), 3, 1)[:5, :7])
    assert to_photo(grid, 3, (5, 7))[4, 6] == 5 and to_photo(grid, 1, (2, 3)) is grid


def test_stage_refuses_bad_inputs(tmp_path):
    cams = four_cameras()
    capture, out, _ = write_capture(tmp_path, cams)
    (out / "linear" / "v2.exr").unlink()  # a photo linearize skipped is left out, with a warning
    result = run(Conf(visibility_dirs=8, normal_bands=4), capture, out)
    assert result.counts["photos"] == 3 and any("v2.exr: missing" in w for w in result.warnings)
    with np.load(out / "gather" / "samples.npz") as z:
        assert list(z["photos"]) == ["v0", "v1", "v3"]
    for name in ("v0", "v1", "v3"):
        (out / "linear" / f"{name}.exr").unlink()
    with pytest.raises(CaptureError, match=r"linear: no linear/<view>.exr for any registered view"):
        run(Conf(), capture, out)
    wrong = [Camera(c.photo, c.model, 100, 100, c.params, c.R, c.t) for c in cams]
    capture, out, _ = write_capture(tmp_path / "b", cams)
    save_cameras(out / "cameras.json", wrong)
    with pytest.raises(CaptureError, match=r"v0\.exr: image is 160x120 but cameras.json gives 100x100"):
        run(Conf(), capture, out)
    with pytest.raises(CaptureError, match="budget 10 is below the number of normal bins 512"):
        Conf(budget=10)


# --- the committed fixture ----------------------------------------------------------------------

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def test_fixture_default_normals_radiance_and_object_mask(tmp_path):
    """fixtures/captures/default (unit icosphere, subdivision 4, PINHOLE 320x240) with its
    true cameras and noise-free truth radiance as the linear photos: normals against the
    analytic sphere, radiance against the truth EXR, object mask against the generator's
    own ray-cast mask (truth channel "object")."""
    truth_path = FIXTURES / "truth" / "default.json"
    if not truth_path.is_file():
        pytest.skip("fixtures/truth/default.json not generated (make fixtures)")
    truth = json.loads(truth_path.read_text())
    capture = load_capture(FIXTURES / "captures" / "default")
    out = tmp_path / "out"
    names = sorted(truth["radiance"])
    cams = [c for c in (Camera(**{k: c[k] for k in ("photo", "model", "width", "height", "params", "R", "t")})
                        for c in truth["cameras"]) if Path(c.photo).stem in names]
    save_cameras(out / "cameras.json", cams)
    images = {}
    for name in names:
        image, channels, _ = read_exr(FIXTURES / truth["radiance"][name])
        rgb = np.ascontiguousarray(image[..., [channels.index(c) for c in "RGB"]])
        images[name] = (rgb, image[..., channels.index("object")] > 0.5)
        write_exr(out / "linear" / f"{name}.exr",
                  np.ascontiguousarray(np.concatenate([rgb, np.ones_like(rgb[..., :1]), 1e-4 * rgb], -1)),
                  ["R", "G", "B", "mask", "var.R", "var.G", "var.B"], {"pipeline:downscale": 1})
    result = run(Conf(visibility_dirs=64, budget=10**6, normal_bands=8), capture, out)
    with np.load(out / "gather" / "samples.npz") as z:
        s = {k: z[k] for k in z.files}
    mesh = load_mesh(capture.mesh)
    sagitta = 1 - np.abs(np.sum(mesh.face_normals * mesh.vertices[mesh.faces[:, 0]], -1)).min()
    assert result.counts["photos"] == len(names) and len(s["bin"]) == result.counts["valid"]
    for i, (name, cam) in enumerate(zip(s["photos"], cams)):
        rgb, truth_object = images[name]
        m = dict(np.load(out / "gather" / "maps" / f"{name}.npz"))
        # The generator's mask is open3d's too but cast by its own code: they may differ
        # only on pixels whose ray grazes the silhouette (our edge pixels).
        differ = m["object"] != truth_object
        assert not (differ & ~boundary_neighbourhood(m["object"] | truth_object)).any()
        sel = s["photo"] == i
        r, c = s["pixel"][sel].T
        assert np.array_equal(s["radiance"][sel], rgb[r, c])
        # Normals: the sphere's analytic normal at the hit point is radial; the vertex
        # normals are radial, so interpolation must reproduce it.
        n = s["normal"][sel].astype(float)
        radial = s["position"][sel] / np.linalg.norm(s["position"][sel], axis=1, keepdims=True)
        assert angle_deg(n, radial).max() < TOL["radial_deg"]
        # Against the analytic sphere hit along the same ray, faceting moves the hit by
        # at most sagitta * tan(view angle) radians (sagitta = 1 - nearest face plane).
        origin, dirs = cam.pixel_rays(np.stack([c + 0.5, r + 0.5], -1).astype(float))
        p_true = origin + sphere_hit(origin, dirs)[:, None] * dirs
        cos_v = np.clip(np.sum(p_true * -dirs, -1), 1e-6, 1)
        bound = np.degrees(sagitta * np.sqrt(1 - cos_v ** 2) / cos_v) * TOL["facet_bound"] + TOL["facet_floor_deg"]
        assert (angle_deg(n, p_true) <= bound).all()


def test_rerender_uses_the_per_pixel_visibility_of_the_maps(tmp_path):
    """estimate's re-render of a view equals the forward model (core.inverse.forward.render,
    the fit's path) evaluated with each pixel's visibility, cast independently here by
    raycast.visibility at the anchor a slow loop picks (the nearest node of the stride-2 grid
    when on the object, else the pixel); the plane under the sphere darkens its bottom, so
    the unoccluded render must differ there. With map_visibility_stride = 0 the maps carry
    no visibility and the re-render is the unoccluded one, with a warning."""
    from core.inverse import forward
    from stages import estimate
    from fixtures import LIGHTING
    from core.reflect.latlong import load_envmap

    cams = four_cameras()
    capture, out, _ = write_capture(tmp_path, cams)
    stride, d = 2, 64
    run(Conf(visibility_dirs=d, budget=10**6, normal_bands=8, map_visibility_stride=stride), capture, out)
    econf = estimate.Conf()
    env = forward.Environment.from_latlong(estimate.inputs.fit_height(load_envmap(str(LIGHTING / "sunset.exr")),
                                                                econf.map_height), econf.forward)
    material = {"model": "lambert+beckmann", "kd": [0.5, 0.4, 0.3], "ks": [0.2, 0.2, 0.2],
                "roughness": 0.3, "ior": 1.5}
    warnings: list[str] = []
    estimate.render.render_views(econf, out, env, material, None, warnings)
    assert warnings == []

    name = "v2"  # from below the equator: the sphere's bottom, which faces the plane, is in view
    with np.load(out / "gather" / "maps" / f"{name}.npz") as z:
        m = {k: z[k] for k in z.files}
    obj = m["object"]
    h, w = obj.shape
    anchor_pixels = []
    for r, c in zip(*np.nonzero(obj)):
        nr = min((r + stride // 2) // stride * stride, (h - 1) // stride * stride)
        nc = min((c + stride // 2) // stride * stride, (w - 1) // stride * stride)
        anchor_pixels.append((nr, nc) if obj[nr, nc] else (r, c))
    ar, ac = np.array(anchor_pixels).T
    scene = load_scene(capture.mesh, capture.context)
    bits = visibility(scene, m["position"][ar, ac].astype(np.float64), scene.mesh.face_normals[m["face"][ar, ac]],
                      fibonacci_sphere(d), Conf().shadow_offset * scene.mesh.diagonal)
    vis = forward.Visibility.build(fibonacci_sphere(d), bits)
    n = m["normal"][obj].astype(np.float64)
    v = m["view"][obj].astype(np.float64)
    rconf = dataclasses.replace(econf.forward, lobe_radial=econf.render_lobe[0], lobe_azimuth=econf.render_lobe[1])
    args = (n, v, np.array(material["kd"]), np.array(material["ks"]), material["roughness"], material["ior"], rconf)
    good = (np.sum(n * v, axis=1) > 0)[:, None]
    occluded = np.where(good, forward.render(env.with_visibility(vis), *args, vis), 0.0)
    unoccluded = np.where(good, forward.render(env, *args), 0.0)
    rendered = read_exr(out / "estimate" / "render" / f"{name}.exr")[0][obj]
    np.testing.assert_allclose(rendered, occluded, rtol=TOL["render_float32"], atol=1e-6 * occluded.max())
    shadowed = np.abs(unoccluded - occluded).max(axis=1) > TOL["occlusion_visible"] * unoccluded.max(axis=1)
    assert shadowed.sum() > 0.1 * obj.sum()  # a real part of the view is occluded, not a few pixels
    assert np.all(occluded <= unoccluded * (1 + TOL["render_float32"]) + 1e-6)  # occlusion only removes light

    run(Conf(visibility_dirs=d, budget=10**6, normal_bands=8, map_visibility_stride=0), capture, out, force=True)
    with np.load(out / "gather" / "maps" / f"{name}.npz") as z:
        assert not {"visibility", "vis_index", "vis_dirs"} & set(z.files)
    warnings = []
    estimate.render.render_views(econf, out, env, material, None, warnings)
    assert any("ignore occlusion" in text for text in warnings)
    np.testing.assert_allclose(read_exr(out / "estimate" / "render" / f"{name}.exr")[0][obj], unoccluded,
                               rtol=TOL["render_float32"], atol=1e-6 * unoccluded.max())

    # A view over render_max_pixels is rendered on every 2nd pixel, each value held over its
    # 2 x 2 block on the object (the report shows views shrunk; 6 MP views took minutes each).
    full = read_exr(out / "estimate" / "render" / f"{name}.exr")[0]
    estimate.render.render_views(dataclasses.replace(econf, render_max_pixels=-(-h * w // 4)), out, env, material,
                           None, [])
    coarse = read_exr(out / "estimate" / "render" / f"{name}.exr")[0]
    np.testing.assert_array_equal(coarse[::2, ::2], full[::2, ::2] * obj[::2, ::2, None])
    np.testing.assert_array_equal(coarse, np.repeat(np.repeat(coarse[::2, ::2], 2, 0), 2, 1)[:h, :w] * obj[..., None])


def test_visibility_anchors_match_a_slow_loop():
    """visibility_anchors vs a per-pixel loop, on a random blob mask, strides 1 to 3."""
    from stages.gather import visibility_anchors

    rng = np.random.default_rng(3)
    mask = cv2.GaussianBlur(rng.random((23, 31)), (0, 0), 2.0) > 0.5
    for stride in (1, 2, 3):
        got = visibility_anchors(mask, stride)
        h, w = mask.shape
        for r in range(h):
            for c in range(w):
                if not mask[r, c]:
                    assert got[r, c] == -1
                    continue
                # Nearest node, ties towards the larger index, clipped to the last node.
                nr = min(int(np.floor(r / stride + 0.5)) * stride, (h - 1) // stride * stride)
                nc = min(int(np.floor(c / stride + 0.5)) * stride, (w - 1) // stride * stride)
                want = nr * w + nc if mask[nr, nc] else r * w + c
                assert got[r, c] == want, (stride, r, c)
        if stride == 1:
            assert np.array_equal(got[mask], np.flatnonzero(mask))


# --- near field ---------------------------------------------------------------------------------

def plane_radiance(q):
    """A smooth Lambertian texture on the plane (radiance at world points q (N, 3)), RGB."""
    f = 1.0 + 0.3 * np.sin(q[:, 0]) * np.cos(q[:, 1])
    return f[:, None] * np.array([1.0, 0.8, 0.6])


def photo_of_plane(scene, cam, view_gain=0.0):
    """A linear image of `scene` in which plane pixels carry plane_radiance (times
    1 + view_gain * (viewing direction . +x): not diffuse unless view_gain is 0) and
    object pixels a constant; the mask everywhere valid."""
    from core.raycast import cast_rays
    rows, cols = np.mgrid[0:cam.height, 0:cam.width]
    origin, dirs = cam.pixel_rays(np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2).astype(float))
    hits = cast_rays(scene, origin, dirs)
    rgb = np.zeros((len(dirs), 3))
    on_plane = (hits["geometry"] >= 0) & (hits["geometry"] != scene.object_id)
    q = origin + hits["t"][:, None] * dirs
    rgb[on_plane] = plane_radiance(q[on_plane]) * (1.0 + view_gain * dirs[on_plane, :1])
    rgb[hits["geometry"] == scene.object_id] = 0.3
    return rgb.reshape(cam.height, cam.width, 3), np.ones((cam.height, cam.width), bool)


def test_context_radiance_is_measured_where_the_photos_see_it():
    """core.nearfield on a sphere over a plane whose (diffuse) radiance is known: the plane
    points that the sphere's occluded directions hit are measured in the photos to within the
    texture's change over a pixel (gradient <= 0.3 per unit, footprint ~0.025 units: 0.75 %),
    by exactly the cameras whose line of sight to them the analytic sphere leaves open; their
    spread over photos is at the noise level (0: no noise) for the diffuse plane and large
    for one whose radiance depends on the viewing direction, which is how a capture shows
    that the diffuse assumption fails."""
    from core.nearfield import ContextRadiance, trace_occluded

    scene = sphere_scene()
    cams = four_cameras(width=320, height=240, focal=400.0)
    rng = np.random.default_rng(3)
    toward = rng.normal(size=(300, 3))
    toward[:, 2] = -np.abs(toward[:, 2]) - 0.5  # the sphere's lower half, facing the plane
    toward /= np.linalg.norm(toward, axis=1, keepdims=True)
    pn = [surface_point(scene, d) for d in toward]
    p, n = np.array([a for a, _ in pn]), np.array([b for _, b in pn])
    dirs = fibonacci_sphere(64)
    bits = visibility(scene, p, n, dirs, 1e-5)
    hits = trace_occluded(scene, p, n, dirs, 1e-5, bits)
    assert len(hits.dirs) > 1000 and not hits.on_object.any()
    # Every entry is an occluded direction above the plane of its point, and lies on the plane.
    free = np.unpackbits(bits, axis=1, count=64).astype(bool)
    rows = np.repeat(np.arange(len(p)), np.diff(hits.ptr))
    assert not free[rows, hits.dirs].any() and (np.einsum("kc,kc->k", n[rows], dirs[hits.dirs]) > 0).all()
    np.testing.assert_allclose(hits.position[:, 2], PLANE_Z, atol=1e-5)

    for gain, diffuse in ((0.0, True), (0.5, False)):
        meas = ContextRadiance(hits.position, hits.geometry)
        for cam in cams:
            rgb, mask = photo_of_plane(scene, cam, gain)
            meas.add_view(scene, cam, rgb, mask, 1e-3 * scene.mesh.diagonal)
        expected = np.zeros(len(hits.position), int)
        for cam in cams:
            uv, z = cam.world_to_pixel(hits.position)
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            ray = hits.position - cam.centre
            dist = np.linalg.norm(ray, axis=1)
            t = sphere_hit(cam.centre, ray / dist[:, None])
            expected += inside & ~(np.isfinite(t) & (t < dist))
        assert (expected == 0).any() and (expected >= 2).any()  # some are seen by none, some by several
        # Lines of sight grazing the faceted sphere's outline may go either way, and a pixel
        # next to an outline is refused (its centre shows the other side).
        assert np.mean(meas.count == expected) > 0.95 and np.mean(meas.count <= expected) > 0.995
        mean = meas.mean()
        seen = meas.count > 0
        rel = np.abs(mean[seen] / plane_radiance(hits.position[seen]) - 1)
        spread = np.nanmedian((meas.spread() / mean).mean(axis=1))
        if diffuse:
            assert np.median(rel) < TOL["near_pixel"] and rel.max() < TOL["near_pixel_max"]
            assert spread < TOL["near_pixel"]
            filled, measured = meas.filled()
            assert np.array_equal(measured, seen)
            np.testing.assert_allclose(filled[~seen], mean[seen].mean(axis=0)[None].repeat((~seen).sum(), 0))
        else:
            assert spread > 10 * TOL["near_pixel"]


def test_occluded_directions_that_hit_the_object_are_its_own_points():
    """Self-hits (a concave object, here two spheres in one mesh): the entries of directions
    that hit the object are on sphere B where the closed-form ray-sphere intersection puts
    them (to the facets' sagitta), with B's outward normals; they are the object's, not
    context, so no photo measures them (estimate fills them with its own fit)."""
    from core.nearfield import object_hit_attributes, trace_occluded

    va, fa = icosphere(3, (0, 0, 0), 1.0)
    vb, fb = icosphere(3, (2.5, 0, 0), 0.8)
    scene = build_scene(TriMesh(np.r_[va, vb], np.r_[fa, fb + len(va)], np.r_[va, (vb - [2.5, 0, 0]) / 0.8]))
    p, n = surface_point(scene, [1.0, 0.05, 0.02])
    dirs = fibonacci_sphere(512)
    bits = visibility(scene, p[None], n[None], dirs, 1e-5)
    hits = trace_occluded(scene, p[None], n[None], dirs, 1e-5, bits)
    assert hits.on_object.all() and len(hits.dirs) > 10
    attrs = object_hit_attributes(scene, hits)
    np.testing.assert_allclose(np.linalg.norm(attrs["position"] - [2.5, 0, 0], axis=1), 0.8, atol=5e-3)
    t_b = sphere_hit(p, dirs[hits.dirs], np.array([2.5, 0, 0]), 0.8)
    # Rays grazing B's outline meet a facet up to sagitta / cos further along: compare the others.
    true_hit = p + t_b[:, None] * dirs[hits.dirs]
    facing = np.sum((true_hit - [2.5, 0, 0]) / 0.8 * -dirs[hits.dirs], axis=1) > 0.3
    assert facing.mean() > 0.8
    np.testing.assert_allclose(attrs["position"][facing], true_hit[facing], atol=1e-2)
    assert (np.sum(attrs["normal"] * -dirs[hits.dirs], axis=1) > 0).all()  # B's side facing A
