"""Export a finished run's material and lighting into the formats people render with.

`python -m pipeline export RUN --to mitsuba|gltf|merl|blender|all [--out DIR]`, and
`make run` into OUT/export/. This package only reads a run directory (`load_run`) and
sequences the writers, one module per on-disk format:

    mitsuba.py   Mitsuba 3 scene XML: meshes, every registered camera, the envmap, the BSDF
    gltf.py      glTF 2.0 with KHR_materials_ior / KHR_materials_specular (fit in
                 core.reflect.gltf_brdf)
    merl.py      the MERL 90 x 90 x 180 half-angle BRDF table
    envmap.py    the lat-long lighting in Blender's Environment Texture orientation

The output folder (default RUN/export) holds mitsuba/, gltf/, merl/, blender/ and
export.json (what was written, the glTF mapping's mismatch, warnings); an export whose
inputs and targets are unchanged is skipped, like a stage.

Scale. When the lighting was estimated (material.json scale_known false), material and
lighting share one unknown scale per channel; the formats here want albedos <= 1, so when
max kd + max ks exceeds 1 the material is divided by one factor and the lighting multiplied
by it (renders unchanged), and export.json says so.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from core.camera import Camera, load_cameras
from core.capture import PHOTO_SUFFIXES, REFUSED_PHOTO_SUFFIXES, inside, load_capture_conf
from core.errors import CaptureError
from core.files import read_exr, read_json, write_exr
from core.reflect.microfacet import Material
from core.stage import StageResult, fingerprint, up_to_date, write_record

log = logging.getLogger("pipeline.export")

TARGETS = ("mitsuba", "gltf", "merl", "blender")
"""What `--to` accepts (and `all`, every one of them)."""
EXPORT_DIR = "export"
"""The default output folder inside the run directory."""
RECORD = "export.json"
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")


@dataclass(frozen=True)
class RunInputs:
    """What the exporters read from a finished run directory."""

    run_dir: Path
    capture_root: Path
    mesh: Path
    context: tuple[Path, ...]
    material: Material
    material_record: dict
    kd_texture: np.ndarray | None
    """(H, W, 4) kd.exr (RGB albedo, A = 1 where measured), row 0 at OBJ v = 1; None if homogeneous."""
    lighting: np.ndarray
    """(H, W, 3) lighting.exr: world frame, photo units (CAPTURE.md lat-long)."""
    cameras: tuple[Camera, ...]
    files: tuple[Path, ...]
    """Every file read, for the fingerprint."""


def parse_targets(text: str | Sequence[str]) -> tuple[str, ...]:
    """`--to` value(s) -> targets in TARGETS order; comma-separated names or `all`."""
    names = [t.strip() for part in ([text] if isinstance(text, str) else text) for t in part.split(",") if t.strip()]
    if not names:
        raise CaptureError(f"--to: name a target: {', '.join(TARGETS)} or all")
    if "all" in names:
        return TARGETS
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        raise CaptureError(f"--to {', '.join(unknown)}: unknown target; the targets are {', '.join(TARGETS)} or all")
    return tuple(t for t in TARGETS if t in names)


def load_run(run_dir: str | Path, data: str | Path | None = None, require_complete: bool = True) -> RunInputs:
    """Read a run directory for export. An unfinished or failed run, or a missing output, is a
    CaptureError that names what is missing and how to get it. `data` overrides the capture
    directory that run.json names (where the meshes are)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CaptureError(f"{run_dir}: not a run directory (give the OUT of `make run` / `python -m pipeline run`)")
    run_json = run_dir / "run.json"
    run = read_json(run_json) if run_json.is_file() else None
    if require_complete:
        if run is None:
            raise CaptureError(f"{run_json}: missing, so {run_dir} is not a finished run; run "
                               f"`python -m pipeline run DATA --out {run_dir}` first")
        status = run.get("status")
        if status not in ("complete", "partial"):
            failed = [e for e in run.get("errors", []) if isinstance(e, dict)]
            why = f": stage {failed[-1].get('stage')} failed: {failed[-1].get('message')}" if failed else ""
            raise CaptureError(f"{run_json}: the run's status is {status!r}, not complete{why}; finish it with "
                               f"`python -m pipeline run {run.get('capture', 'DATA')} --out {run_dir}` "
                               "before exporting")
    needed = ["material.json", "lighting.json", "lighting.exr", "cameras.json"]
    missing = [n for n in needed if not (run_dir / n).is_file()]
    if missing:
        raise CaptureError(f"{run_dir}: missing {', '.join(missing)} (written by "
                           f"{'estimate' if missing != ['cameras.json'] else 'register'}); the run did not finish: "
                           f"run `python -m pipeline run DATA --out {run_dir}`")
    m = read_json(run_dir / "material.json")
    for key in ("model", "kd"):
        if key not in m:
            raise CaptureError(f"{run_dir / 'material.json'}: no {key!r}; it is not a CAPTURE.md material.json")
    try:
        material = Material(kd=tuple(m["kd"]), ks=tuple(m.get("ks", (0.0, 0.0, 0.0))),
                            roughness=float(m.get("roughness") or 0.2), ior=float(m.get("ior") or 1.5),
                            model=m["model"])
    except (TypeError, ValueError) as exc:
        raise CaptureError(f"{run_dir / 'material.json'}: {exc}") from None
    files = [run_dir / n for n in needed]
    kd_texture = None
    if m.get("kd_texture"):
        tex_path = run_dir / m["kd_texture"]
        kd_texture, _, _ = read_exr(tex_path)
        files.append(tex_path)
    lighting, _, _ = read_exr(run_dir / "lighting.exr")
    if lighting.ndim != 3 or lighting.shape[2] < 3 or lighting.shape[1] != 2 * lighting.shape[0]:
        raise CaptureError(f"{run_dir / 'lighting.exr'}: expected a 2:1 RGB lat-long map, got {lighting.shape}")
    cameras = tuple(c for c in load_cameras(run_dir / "cameras.json") if c.registered)
    if data is None:
        if run is None or not run.get("capture"):
            raise CaptureError(f"{run_json}: does not name the capture directory; give it with --data DATA")
        data = run["capture"]
    root = Path(data)
    if not (root / "capture.toml").is_file():
        raise CaptureError(f"{root}: the capture directory of this run is not there (the meshes are read from it); "
                           f"give it with --data DATA")
    conf = load_capture_conf(root)
    mesh = inside(root, conf.object.mesh, "[object] mesh")
    context = tuple(inside(root, c, "[object] context") for c in conf.object.context)
    for p in (mesh, *context):
        if not p.is_file():
            raise CaptureError(f"{p}: a mesh named in {root / 'capture.toml'} is missing")
    files.extend([mesh, *context])
    return RunInputs(run_dir, root.resolve(), mesh, context, material, m, kd_texture,
                     np.ascontiguousarray(lighting[..., :3], dtype=np.float32), cameras, tuple(files))


def _normalised(inputs: RunInputs, warnings: list[str]) -> tuple[Material, np.ndarray | None, np.ndarray, float]:
    """The material (and kd texture) and lighting to export, and the factor the material was
    divided by (1 unless the scale is unknown and the albedos exceed 1; module docstring)."""
    mat, tex = inputs.material, inputs.kd_texture
    kd_max = float(np.max(tex[..., :3])) if tex is not None else max(mat.kd)
    total = kd_max + (max(mat.ks) if mat.model != "lambert" else 0.0)
    if total <= 1.0:
        return mat, tex, inputs.lighting, 1.0
    if inputs.material_record.get("scale_known", True):
        warnings.append(f"max kd + max ks = {total:.4g} exceeds 1 with a known scale (not energy conserving): "
                        f"exported as measured; Mitsuba evaluates reflectances above 1 as given, glTF clamps "
                        f"its base colour to 1")
        return mat, tex, inputs.lighting, 1.0
    c = total
    warnings.append(f"lighting estimated (scale_known false): material divided and lighting multiplied by "
                    f"{c:.6g} so that max kd + max ks = 1; the renders are unchanged")
    mat = Material(kd=tuple(np.asarray(mat.kd) / c), ks=tuple(np.asarray(mat.ks) / c), roughness=mat.roughness,
                   ior=mat.ior, model=mat.model)
    if tex is not None:
        tex = tex.copy()
        tex[..., :3] /= c
    return mat, tex, inputs.lighting * c, c


def _copy(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)
    return dst


def _export_mitsuba(inputs: RunInputs, mat: Material, tex, lighting, out: Path, warnings: list[str]) -> dict:
    from core.raycast import load_mesh
    from .mitsuba import MitsubaCamera, MitsubaScene, blend_weights, mitsuba_envmap_array, mitsuba_kd_texture, \
        write_scene_xml

    folder = out / "mitsuba"
    outputs = {}
    mesh_name = f"meshes/object{inputs.mesh.suffix.lower()}"
    _copy(inputs.mesh, folder / mesh_name)
    context = []
    for i, c in enumerate(inputs.context):
        name = f"meshes/context_{i}_{c.name}"
        _copy(c, folder / name)
        context.append(name)
    tri = load_mesh(inputs.mesh)
    cams = []
    for c in inputs.cameras:
        p = np.asarray(c.params, dtype=np.float64)
        fx, fy = (p[0], p[0]) if c.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else (p[0], p[1])
        cx, cy = (p[1], p[2]) if c.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else (p[2], p[3])
        if c.model not in PINHOLE_MODELS and np.any(p[3 if c.model in ("SIMPLE_RADIAL", "RADIAL") else 4:] != 0):
            warnings.append(f"mitsuba: camera {c.photo} ({c.model}) has lens distortion, which Mitsuba's "
                            f"perspective sensor cannot model: its render matches the undistorted photo")
        if abs(fx / fy - 1.0) > 1e-4:
            warnings.append(f"mitsuba: camera {c.photo} has fx {fx:.6g} != fy {fy:.6g}; Mitsuba's pixels are "
                            f"square, fx is used")
        # The view's name (linear/<view>.exr): a photo's stem, or a bracket folder's name.
        photo = Path(c.photo)
        is_file = photo.suffix.lower() in PHOTO_SUFFIXES + REFUSED_PHOTO_SUFFIXES
        cams.append(MitsubaCamera(photo.stem if is_file else photo.name,
                                  c.width, c.height, float(fx), float(cx), float(cy), c.rotation, c.translation))
    w, _, _ = blend_weights(mat.kd, mat.ks if mat.model != "lambert" else (0.0, 0.0, 0.0))
    kd_tex_name = None
    if tex is not None:
        kd_tex_name = "kd.exr"
        write_exr(folder / kd_tex_name, mitsuba_kd_texture(tex, w))
    write_exr(folder / "lighting.exr", mitsuba_envmap_array(lighting))
    centres = np.array([c.centre for c in inputs.cameras]) if inputs.cameras else np.zeros((1, 3))
    size = tri.diagonal
    reach = float(np.max(np.linalg.norm(centres - tri.vertices.mean(0), axis=1))) + size
    scene = MitsubaScene(object_mesh=mesh_name, kd=mat.kd, ks=mat.ks if mat.model != "lambert" else (0.0, 0.0, 0.0),
                         roughness=mat.roughness, ior=mat.ior, envmap="lighting.exr", cameras=cams,
                         face_normals=tri.vertex_normals is None, kd_texture=kd_tex_name,
                         context_meshes=context, near_clip=1e-3 * size, far_clip=10.0 * reach)
    write_scene_xml(folder / "scene.xml", scene)
    outputs["mitsuba"] = "mitsuba/scene.xml"
    return outputs


def _export_gltf(inputs: RunInputs, mat: Material, tex, out: Path, info: dict) -> dict:
    from core.raycast import load_mesh, orient_outward
    from core.reflect.gltf_brdf import GltfMaterial, fit_gltf, gltf_mismatch
    from .gltf import write_gltf

    gm = fit_gltf(mat)
    mismatch = gltf_mismatch(mat, gm)
    mesh, _ = orient_outward(load_mesh(inputs.mesh), str(inputs.mesh))
    base_tex = None
    if tex is not None:
        if mesh.corner_uvs is None:
            raise CaptureError(f"{inputs.mesh}: the run has a kd texture but the mesh has no texture coordinates")
        gain = np.asarray(gm.base_color) / np.maximum(np.asarray(mat.kd), 1e-12)
        base_tex = np.clip(tex[..., :3] * gain, 0.0, 1.0)
        gm = GltfMaterial((1.0, 1.0, 1.0), gm.roughness, gm.specular, gm.specular_color, gm.ior)
    source = {"model": mat.model, "kd": list(mat.kd), "ks": list(mat.ks), "roughness": mat.roughness, "ior": mat.ior}
    paths = write_gltf(out / "gltf", "object", mesh, gm, mismatch, source, base_tex)
    info["gltf"] = {"material": asdict(gm), "mismatch": asdict(mismatch), "texture": base_tex is not None}
    return {"gltf" if k == "gltf" else f"gltf_{k}": str(p.relative_to(out)) for k, p in paths.items()}


def _export_merl(mat: Material, out: Path, info: dict) -> dict:
    from .merl import merl_table, write_merl

    write_merl(out / "merl" / "material.binary", merl_table(mat))
    info["merl"] = {"colour_space": "linear Rec.709", "units": "1/sr (a reader multiplies by MERL_SCALE)"}
    return {"merl": "merl/material.binary"}


def _export_blender(lighting: np.ndarray, out: Path, info: dict) -> dict:
    from .envmap import latlong_to_blender

    write_exr(out / "blender" / "lighting.exr", latlong_to_blender(lighting))
    info["blender"] = {"lighting": "CAPTURE.md lat-long with column j_b = (W/2 - 1 - j) mod W "
                                   "(pipeline/export/envmap.py): Environment Texture, no rotation needed"}
    return {"blender_lighting": "blender/lighting.exr"}


def export_run(run_dir: str | Path, targets: Sequence[str] = TARGETS, out_dir: str | Path | None = None,
               data: str | Path | None = None, require_complete: bool = True, force: bool = False) -> StageResult:
    """Export `targets` of the run in `run_dir` into `out_dir` (default RUN/export); returns
    what was written (paths relative to `out_dir`). `require_complete` False lets `make run`
    export before it marks the run complete."""
    targets = parse_targets(list(targets))
    inputs = load_run(run_dir, data, require_complete)
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / EXPORT_DIR
    out.mkdir(parents=True, exist_ok=True)
    record = out / RECORD
    from . import envmap, gltf, merl, mitsuba  # noqa: F401  (their source is part of the fingerprint)
    from core.reflect import gltf_brdf, halfangle

    sources = [Path(m.__file__) for m in (envmap, gltf, merl, mitsuba, gltf_brdf, halfangle)] + [Path(__file__)]
    fp = fingerprint({"targets": list(targets)}, [*inputs.files, *sources], {"data": str(inputs.capture_root)})
    if not force and (done := up_to_date(record, fp, out)) is not None:
        return done
    warnings: list[str] = []
    info: dict = {"run": str(Path(run_dir).resolve()), "capture": str(inputs.capture_root), "targets": list(targets)}
    mat, tex, lighting, factor = _normalised(inputs, warnings)
    info["scale_divided_by"] = factor
    outputs: dict[str, str] = {}
    if "mitsuba" in targets:
        outputs.update(_export_mitsuba(inputs, mat, tex, lighting, out, warnings))
    if "gltf" in targets:
        outputs.update(_export_gltf(inputs, mat, tex, out, info))
    if "merl" in targets:
        if tex is not None:
            warnings.append("merl: a MERL table is one homogeneous BRDF; the textured material is written "
                            "with its kd from material.json")
        outputs.update(_export_merl(mat, out, info))
    if "blender" in targets:
        outputs.update(_export_blender(lighting, out, info))
    metrics = {}
    if "gltf" in info:
        metrics["gltf_rms_rel_max"] = max(info["gltf"]["mismatch"]["rms_rel"])
    result = StageResult(stage="export", outputs=outputs, counts={"cameras": len(inputs.cameras)},
                         metrics=metrics, warnings=warnings)
    write_record(record, fp, result, **info)
    for w in warnings:
        log.warning("export: %s", w)
    return result


__all__ = ["EXPORT_DIR", "TARGETS", "RunInputs", "export_run", "load_run", "parse_targets"]
