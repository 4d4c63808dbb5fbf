"""Blender reads the export: run with a Python that has `bpy` (Blender as a module), not the
project's venv: bpy pins numpy < 2, the project needs numpy >= 2, so `make setup-blender`
makes a separate .venv-blender. This script imports only bpy, numpy and the standard library.

    .venv-blender/bin/python bench/blender_check.py EXPORT_DIR DIRECTIONS.json RESULT.json

1. Imports EXPORT_DIR/gltf/object.gltf with Blender's own glTF importer and records the
   imported mesh's world-space vertex positions (Blender is +Z up, like the capture) and the
   Principled BSDF's inputs.
2. Sets EXPORT_DIR/blender/lighting.exr as the world's Environment Texture (Closest
   interpolation, no rotation) and renders, with Cycles, a narrow camera looking along each
   direction of DIRECTIONS.json; records the colour each one sees.

tests/test_export.py (test_blender_reads_the_export) writes DIRECTIONS.json, runs this, and
compares RESULT.json with the capture-frame mesh and lighting map.
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path


def main(argv: list[str]) -> None:
    import bpy
    import numpy as np
    from mathutils import Vector

    export, dirs_path, result_path = Path(argv[0]), Path(argv[1]), Path(argv[2])
    directions = json.loads(dirs_path.read_text())
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result: dict = {"blender": bpy.app.version_string}

    bpy.ops.import_scene.gltf(filepath=str(export / "gltf" / "object.gltf"))
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    obj = meshes[0]
    world = np.array(obj.matrix_world)
    co = np.array([v.co[:] for v in obj.data.vertices])
    result["vertices"] = (co @ world[:3, :3].T + world[:3, 3]).tolist()
    mat = obj.active_material
    principled = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    inputs = {}
    for sock in principled.inputs:
        if sock.is_linked:
            inputs[sock.name] = "linked"
        elif hasattr(sock, "default_value"):
            v = sock.default_value
            inputs[sock.name] = (list(v) if hasattr(v, "__len__")
                                 else float(v) if isinstance(v, (int, float)) else str(v))
    result["principled"] = inputs
    for o in list(bpy.context.scene.objects):
        bpy.data.objects.remove(o, do_unlink=True)

    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = 4
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.view_settings.view_transform = "Standard"
    w = bpy.data.worlds.new("measured")
    scene.world = w
    w.use_nodes = True
    tex = w.node_tree.nodes.new("ShaderNodeTexEnvironment")
    tex.image = bpy.data.images.load(str(export / "blender" / "lighting.exr"))
    tex.image.colorspace_settings.name = "Non-Color"
    tex.interpolation = "Closest"
    w.node_tree.links.new(tex.outputs["Color"], w.node_tree.nodes["Background"].inputs["Color"])
    cam = bpy.data.cameras.new("probe")
    cam.angle = math.radians(0.05)
    cam_obj = bpy.data.objects.new("probe", cam)
    scene.collection.objects.link(cam_obj)
    scene.camera = cam_obj
    seen = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, d in enumerate(directions):
            cam_obj.rotation_euler = Vector(d).normalized().to_track_quat("-Z", "Y").to_euler()
            scene.render.filepath = str(Path(tmp) / f"r{i}.exr")
            bpy.ops.render.render(write_still=True)
            img = bpy.data.images.load(scene.render.filepath, check_existing=False)
            px = np.array(img.pixels[:], dtype=np.float64).reshape(4, 4, 4)
            seen.append(px[1:3, 1:3, :3].mean(axis=(0, 1)).tolist())
            bpy.data.images.remove(img)
    result["seen"] = seen
    result_path.write_text(json.dumps(result))


if __name__ == "__main__":
    main(sys.argv[1:])
