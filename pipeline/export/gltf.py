"""glTF 2.0 (.gltf JSON + .bin + PNG texture): the writer.

The object mesh with one material: pbrMetallicRoughness (metallic 0) with
KHR_materials_ior and KHR_materials_specular, whose values come from
core.reflect.gltf_brdf.fit_gltf (the mapping and its measured mismatch are in the
README and in the material's `extras`).

Frames: glTF is +Y up (glTF 2.0 spec, 3.4 "Coordinate system and units"); CAPTURE.md's
world is +Z up. Positions and normals are written as (x, z, -y), a rotation, so that an
importer that converts glTF's +Y up to its own +Z up (Blender's does) gets the mesh back
in the capture's frame. One mesh unit is written as one glTF unit (glTF says metres).
UVs: glTF's texture coordinate t runs down from the image's top row; OBJ's v runs up, so
t = 1 - v. The kd texture is sampled NEAREST: kd.exr holds one albedo per texel.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from core.files import atomic_path
from core.raycast import TriMesh
from core.reflect.gltf_brdf import GltfMaterial, GltfMismatch

GLTF_FROM_WORLD = np.array([[1.0, 0.0, 0.0],
                            [0.0, 0.0, 1.0],
                            [0.0, -1.0, 0.0]])
"""(x, y, z) +Z up -> (x, z, -y) +Y up."""

ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
FLOAT, UNSIGNED_INT = 5126, 5125
NEAREST, CLAMP_TO_EDGE = 9728, 33071


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1]."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def gltf_vertices(mesh: TriMesh) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray]:
    """glTF attribute arrays of a mesh: positions (V', 3), normals (V', 3) or None, texture
    coordinates (V', 2) in glTF's (s, t) or None, and triangle indices (F, 3), in the mesh's own
    frame. A vertex used with several UVs (a seam) is split, as glTF attributes are per vertex."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if mesh.corner_uvs is None:
        return mesh.vertices, mesh.vertex_normals, None, faces
    keys = np.concatenate([faces.reshape(-1, 1).astype(np.float64), mesh.corner_uvs.reshape(-1, 2)], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    src = uniq[:, 0].astype(np.int64)
    normals = None if mesh.vertex_normals is None else mesh.vertex_normals[src]
    st = np.stack([uniq[:, 1], 1.0 - uniq[:, 2]], axis=1)
    return mesh.vertices[src], normals, st, inverse.reshape(-1, 3)


def gltf_document(mesh: TriMesh, material: GltfMaterial, bin_name: str, texture_name: str | None,
                  extras: dict) -> tuple[dict, bytes]:
    """The glTF JSON document and its binary buffer for `mesh` with `material`."""
    pos, nrm, st, idx = gltf_vertices(mesh)
    pos = (np.asarray(pos) @ GLTF_FROM_WORLD.T).astype("<f4")
    blobs: list[bytes] = []
    views, accessors = [], []

    def add(array: np.ndarray, target: int, component: int, kind: str, minmax: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        offset = sum(len(b) for b in blobs)
        blobs.append(data + b"\0" * (-len(data) % 4))
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(data), "target": target})
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": int(len(array)), "type": kind}
        if minmax:
            acc["min"] = [float(v) for v in array.min(0)]
            acc["max"] = [float(v) for v in array.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    attributes = {"POSITION": add(pos, ARRAY_BUFFER, FLOAT, "VEC3", minmax=True)}
    if nrm is not None:
        attributes["NORMAL"] = add((np.asarray(nrm) @ GLTF_FROM_WORLD.T).astype("<f4"), ARRAY_BUFFER, FLOAT, "VEC3")
    if st is not None:
        attributes["TEXCOORD_0"] = add(np.asarray(st, dtype="<f4"), ARRAY_BUFFER, FLOAT, "VEC2")
    indices = add(np.asarray(idx, dtype="<u4").ravel(), ELEMENT_ARRAY_BUFFER, UNSIGNED_INT, "SCALAR")
    binary = b"".join(blobs)

    pbr = {"baseColorFactor": [*map(float, material.base_color), 1.0], "metallicFactor": 0.0,
           "roughnessFactor": float(material.roughness)}
    doc: dict = {
        "asset": {"version": "2.0", "generator": "brdf-pipeline export (pipeline/export/gltf.py)"},
        "extensionsUsed": ["KHR_materials_ior", "KHR_materials_specular"],
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "object", "mesh": 0}],
        "meshes": [{"name": "object", "primitives": [{"attributes": attributes, "indices": indices, "material": 0,
                                                      "mode": 4}]}],
        "materials": [{
            "name": "measured",
            "pbrMetallicRoughness": pbr,
            "extensions": {
                "KHR_materials_ior": {"ior": float(material.ior)},
                "KHR_materials_specular": {"specularFactor": float(material.specular),
                                           "specularColorFactor": [float(v) for v in material.specular_color]},
            },
            "extras": extras,
        }],
        "buffers": [{"uri": bin_name, "byteLength": len(binary)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    if texture_name is not None:
        if st is None:
            raise ValueError("a kd texture needs a mesh with texture coordinates (OBJ vt)")
        pbr["baseColorTexture"] = {"index": 0, "texCoord": 0}
        doc["textures"] = [{"sampler": 0, "source": 0}]
        doc["samplers"] = [{"magFilter": NEAREST, "minFilter": NEAREST, "wrapS": CLAMP_TO_EDGE,
                            "wrapT": CLAMP_TO_EDGE}]
        doc["images"] = [{"uri": texture_name, "mimeType": "image/png"}]
    return doc, binary


def write_gltf(folder: str | os.PathLike, name: str, mesh: TriMesh, material: GltfMaterial,
               mismatch: GltfMismatch | None, source: dict, base_texture: np.ndarray | None = None) -> dict[str, Path]:
    """Write `<name>.gltf`, `<name>.bin` and (given `base_texture`, (H, W, 3) linear base
    colour, row 0 at the top = OBJ v = 1) `<name>_basecolor.png` (8-bit sRGB) into `folder`.
    `source` (the lambert+beckmann values) and the mismatch go into the material's extras."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {"gltf": folder / f"{name}.gltf", "bin": folder / f"{name}.bin"}
    tex_name = None
    if base_texture is not None:
        tex_name = f"{name}_basecolor.png"
        paths["texture"] = folder / tex_name
        png = np.round(srgb_encode(base_texture[..., :3]) * 255.0).astype(np.uint8)
        with atomic_path(paths["texture"]) as tmp:
            if not cv2.imwrite(str(tmp), np.ascontiguousarray(png[..., ::-1])):
                raise OSError(f"{paths['texture']}: cannot write PNG")
    extras = {"lambert+beckmann": source, "gltf_mismatch": None if mismatch is None else asdict(mismatch),
              "mapping": "core.reflect.gltf_brdf.fit_gltf; see README 'Use the material in a glTF viewer'"}
    doc, binary = gltf_document(mesh, material, paths["bin"].name, tex_name, extras)
    with atomic_path(paths["bin"]) as tmp:
        tmp.write_bytes(binary)
    with atomic_path(paths["gltf"]) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    return paths

