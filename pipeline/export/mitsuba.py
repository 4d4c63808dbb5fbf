"""Mitsuba 3 scenes (XML) in CAPTURE.md's conventions: the writer.

The conversions are those fixtures/mitsuba_scene.py renders the fixtures with (derived and
proved there, against direct lookups of the map and Mitsuba's own renders); they are
repeated here, numpy only, because the product must not import the test fixtures and the
fixtures must stay an independent reference for it. tests/test_export.py checks that both
give the same numbers, and renders an exported scene back against a photo.

- Envmap: Mitsuba looks a lat-long map up at u = atan2(v.x, -v.z) / (2 pi),
  theta = acos(v.y) for v in the emitter's frame, row i at theta = pi i / (H - 1). The map
  is handed over mirrored in azimuth with the rotation ENVMAP_LOCAL_FROM_WORLD as to_world,
  and resampled to >= ENVMAP_MIN_ROWS rows so that Mitsuba sees CAPTURE.md's
  piecewise-constant pixels (row centres at pi (i + 0.5) / H) within 0.1 % of a row.
- Cameras: COLMAP's camera frame (x right, y down, z forward) is Mitsuba's (x left, y up)
  turned half a turn about z; fov along x from fx; principal point offsets are fractions of
  the film, positive towards image left/top; a box pixel filter (a pixel is the mean over
  its footprint, as a sensor integrates it).
- Material: CAPTURE.md's lambert+beckmann is a blendbsdf (1 - w) diffuse(R_d) +
  w roughconductor(beckmann, alpha, eta = ior, k = 0, R_s): kd = (1 - w) R_d, ks = w R_s
  (blend_weights). Mitsuba's Smith G1 is Walter's rational approximation, < 0.5 % from the
  exact form that core.reflect.microfacet evaluates.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from core.files import atomic_path

COLMAP_FROM_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0])
"""Mitsuba's camera axes in COLMAP's camera frame."""

ENVMAP_LOCAL_FROM_WORLD = np.array([[0.0, -1.0, 0.0],
                                    [0.0, 0.0, 1.0],
                                    [-1.0, 0.0, 0.0]])
"""v = (-y, z, -x): the emitter-frame direction of a world direction, for the mirrored map."""

ENVMAP_MIN_ROWS = 1024
"""Rows of the map handed to Mitsuba (mitsuba_envmap_array)."""

MITSUBA_XML_VERSION = "3.0.0"


def envmap_to_world() -> np.ndarray:
    """(4, 4) to_world of a Mitsuba envmap given `mitsuba_envmap_array(map)` of a world-frame map."""
    m = np.eye(4)
    m[:3, :3] = ENVMAP_LOCAL_FROM_WORLD.T
    return m


def mitsuba_envmap_array(latlong: np.ndarray, upsample: int | None = None) -> np.ndarray:
    """(H, W, 3) CAPTURE.md lat-long map -> the (k H, k W, 3) float32 map for Mitsuba's envmap:
    columns reversed (Mitsuba's azimuth runs the other way) and each Mitsuba row i' of the
    k-times finer grid the CAPTURE.md pixel whose footprint holds theta = pi i' / (k H - 1)
    (Mitsuba puts its first and last rows on the poles), each column repeated k times;
    k (`upsample`) defaults to the smallest factor giving ENVMAP_MIN_ROWS rows."""
    latlong = np.asarray(latlong)
    h = latlong.shape[0]
    k = int(upsample) if upsample else max(2, -(-ENVMAP_MIN_ROWS // h))
    theta = np.pi * np.arange(k * h) / (k * h - 1)
    src_row = np.minimum(np.floor(theta * h / np.pi).astype(np.int64), h - 1)
    fine = np.repeat(latlong[src_row, :, :3], k, axis=1)
    return np.ascontiguousarray(fine[:, ::-1], dtype=np.float32)


@dataclass(frozen=True)
class Perspective:
    """A Mitsuba perspective sensor's parameters for a pinhole camera."""

    fov_x_deg: float
    principal_point_offset_x: float
    principal_point_offset_y: float
    to_world: np.ndarray
    """(4, 4) camera-to-world in Mitsuba's camera axes."""


def perspective(R: np.ndarray, t: np.ndarray, width: int, height: int, fx: float, cx: float,
                cy: float) -> Perspective:
    """Mitsuba's perspective sensor for a COLMAP pinhole camera (world-to-camera R, t;
    focal length fx and principal point cx, cy in pixels, pixel centres at +0.5)."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = R.T @ COLMAP_FROM_MITSUBA_CAMERA
    m[:3, 3] = -R.T @ t
    fov = math.degrees(2.0 * math.atan(0.5 * width / fx))
    return Perspective(fov, (0.5 * width - cx) / width, (0.5 * height - cy) / height, m)


def blend_weights(kd: Sequence[float], ks: Sequence[float]) -> tuple[float, np.ndarray, np.ndarray]:
    """(w, R_d, R_s) of Mitsuba's blendbsdf for lambert+beckmann's kd, ks (RGB): kd = (1 - w) R_d,
    ks = w R_s, with w halfway between the bounds that keep R_d <= 1 and R_s <= 1
    (max ks <= w <= 1 - max kd). When max kd + max ks > 1 no w does; then w = max ks /
    (max kd + max ks) and R_d, R_s exceed 1 (Mitsuba evaluates them as given)."""
    kd = np.asarray(kd, dtype=np.float64)
    ks = np.asarray(ks, dtype=np.float64)
    if kd.shape != (3,) or ks.shape != (3,) or (kd < 0).any() or (ks < 0).any():
        raise ValueError(f"kd and ks must be non-negative RGB triples, got {kd}, {ks}")
    if ks.max() == 0:
        return 0.0, kd.copy(), np.zeros(3)
    lo, hi = float(ks.max()), 1.0 - float(kd.max())
    w = 0.5 * (lo + hi) if lo <= hi else lo / (lo + float(kd.max()))
    return w, kd / (1.0 - w), ks / w


@dataclass(frozen=True)
class MitsubaCamera:
    """One sensor of the scene."""

    name: str
    width: int
    height: int
    fx: float
    cx: float
    cy: float
    R: np.ndarray
    t: np.ndarray


@dataclass
class MitsubaScene:
    """What scene.xml holds; paths are relative to the XML file's folder."""

    object_mesh: str
    kd: tuple[float, float, float]
    ks: tuple[float, float, float]
    roughness: float
    ior: float
    envmap: str
    cameras: Sequence[MitsubaCamera]
    face_normals: bool = False
    """True when the mesh has no vertex normals: the pipeline then shades with geometric
    normals, while Mitsuba would otherwise interpolate its own smooth ones."""
    kd_texture: str | None = None
    """An RGB EXR holding kd / (1 - w) per texel (see mitsuba_kd_texture), row 0 at OBJ v = 1."""
    context_meshes: Sequence[str] = field(default_factory=tuple)
    near_clip: float = 0.01
    far_clip: float = 1000.0
    spp: int = 256
    max_depth: int = 2
    """Mitsuba's path length: 2 = direct light only, the pipeline's model (context surfaces
    occlude the light, nothing bounces)."""


def mitsuba_kd_texture(kd_texture: np.ndarray, w: float) -> np.ndarray:
    """(H, W, 3) float32 diffuse reflectance R_d = kd / (1 - w) of a kd texture for the blend weight w."""
    return np.ascontiguousarray(np.asarray(kd_texture)[..., :3] / (1.0 - w), dtype=np.float32)


def _add(parent: ET.Element, tag: str, **attrs) -> ET.Element:
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrs.items()})


def _matrix(parent: ET.Element, m: np.ndarray) -> None:
    tr = _add(parent, "transform", name="to_world")
    _add(tr, "matrix", value=" ".join(f"{x:.17g}" for x in np.asarray(m, dtype=np.float64).ravel()))


def _rgb(parent: ET.Element, name: str, v: Sequence[float]) -> None:
    _add(parent, "rgb", name=name, value=", ".join(f"{float(x):.9g}" for x in v))


def _shape(parent: ET.Element, path: str, face_normals: bool) -> ET.Element:
    kind = "obj" if path.lower().endswith(".obj") else "ply"
    shape = _add(parent, "shape", type=kind)
    _add(shape, "string", name="filename", value=path)
    if face_normals:
        _add(shape, "boolean", name="face_normals", value="true")
    return shape


def scene_xml(scene: MitsubaScene) -> ET.ElementTree:
    """The Mitsuba 3 XML document of `scene` (module docstring for the conversions)."""
    root = ET.Element("scene", version=MITSUBA_XML_VERSION)
    _add(root, "default", name="spp", value=int(scene.spp))
    _add(root, "default", name="max_depth", value=int(scene.max_depth))
    integ = _add(root, "integrator", type="path")
    _add(integ, "integer", name="max_depth", value="$max_depth")
    _add(integ, "boolean", name="hide_emitters", value="false")
    for cam in scene.cameras:
        p = perspective(cam.R, cam.t, cam.width, cam.height, cam.fx, cam.cx, cam.cy)
        s = _add(root, "sensor", type="perspective", id=cam.name)
        _add(s, "float", name="fov", value=f"{p.fov_x_deg:.17g}")
        _add(s, "string", name="fov_axis", value="x")
        _add(s, "float", name="principal_point_offset_x", value=f"{p.principal_point_offset_x:.17g}")
        _add(s, "float", name="principal_point_offset_y", value=f"{p.principal_point_offset_y:.17g}")
        _add(s, "float", name="near_clip", value=f"{scene.near_clip:.9g}")
        _add(s, "float", name="far_clip", value=f"{scene.far_clip:.9g}")
        _matrix(s, p.to_world)
        sampler = _add(s, "sampler", type="multijitter")
        _add(sampler, "integer", name="sample_count", value="$spp")
        film = _add(s, "film", type="hdrfilm")
        _add(film, "integer", name="width", value=int(cam.width))
        _add(film, "integer", name="height", value=int(cam.height))
        _add(film, "string", name="pixel_format", value="rgb")
        _add(film, "rfilter", type="box")
    em = _add(root, "emitter", type="envmap", id="lighting")
    _add(em, "string", name="filename", value=scene.envmap)
    _matrix(em, envmap_to_world())

    w, r_d, r_s = blend_weights(scene.kd, scene.ks)
    diffuse = ET.Element("bsdf", type="diffuse")
    if scene.kd_texture is not None:
        tex = _add(diffuse, "texture", type="bitmap", name="reflectance")
        _add(tex, "string", name="filename", value=scene.kd_texture)
        _add(tex, "boolean", name="raw", value="true")
        # kd.exr holds one albedo per texel (the estimate's box model): no blending between them.
        _add(tex, "string", name="filter_type", value="nearest")
    else:
        _rgb(diffuse, "reflectance", r_d)
    if w == 0.0:
        bsdf = diffuse
        bsdf.set("id", "material")
        root.append(bsdf)
    else:
        bsdf = _add(root, "bsdf", type="blendbsdf", id="material")
        _add(bsdf, "float", name="weight", value=f"{w:.17g}")
        bsdf.append(diffuse)
        cond = _add(bsdf, "bsdf", type="roughconductor")
        _add(cond, "string", name="distribution", value="beckmann")
        _add(cond, "float", name="alpha", value=f"{scene.roughness:.17g}")
        _add(cond, "float", name="eta", value=f"{scene.ior:.17g}")
        _add(cond, "float", name="k", value="0")
        _rgb(cond, "specular_reflectance", r_s)
    obj = _shape(root, scene.object_mesh, scene.face_normals)
    _add(obj, "ref", id="material")
    if scene.context_meshes:
        grey = _add(root, "bsdf", type="diffuse", id="context")
        _rgb(grey, "reflectance", (0.5, 0.5, 0.5))
    for path in scene.context_meshes:
        _add(_shape(root, path, False), "ref", id="context")
    tree = ET.ElementTree(root)
    ET.indent(tree)
    return tree


def write_scene_xml(path: str | os.PathLike, scene: MitsubaScene) -> Path:
    """Write scene.xml atomically, with a comment on what it reproduces."""
    tree = scene_xml(scene)
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(b'<?xml version="1.0" encoding="utf-8"?>\n')
            fh.write(b"<!-- brdf-pipeline export: the measured object, material, lighting and cameras in "
                     b"Mitsuba 3's conventions (pipeline/export/mitsuba.py). Context surfaces are a 50% grey "
                     b"diffuse: they were not measured. max_depth 2 is direct light only, as the estimate "
                     b"modelled the photos; render with -Dmax_depth=-1 for full global illumination. -->\n")
            tree.write(fh, encoding="utf-8")
    return path
