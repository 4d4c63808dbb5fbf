"""The capture directory of ../shared/CAPTURE.md: `capture.toml` parsed into frozen
dataclasses, with every key checked and every path held inside DATA.

An unknown key, a wrong type or a path that escapes the capture is a `CaptureError`
naming capture.toml and the key.
"""

from __future__ import annotations

import dataclasses
import enum
import glob as globlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .errors import CaptureError

RAW_SUFFIXES = (
    ".dng", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".raf", ".orf",
    ".rw2", ".pef", ".srw", ".x3f", ".3fr", ".fff", ".iiq", ".mef", ".mos", ".erf", ".kdc",
    ".dcr", ".mrw", ".rwl", ".raw",
)
LINEAR_SUFFIXES = (".exr", ".tif", ".tiff")
PHOTO_SUFFIXES = RAW_SUFFIXES + LINEAR_SUFFIXES
# Picked up by the photo glob so that linearize can refuse them with a clear message,
# rather than silently ignoring a folder of JPEGs.
REFUSED_PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".heic", ".heif", ".webp", ".bmp", ".gif")
# Everything else (XMP sidecars, notes, thumbnails) is not a photo and is skipped.


@dataclass(frozen=True)
class ObjectConf:
    mesh: str = "object.ply"
    """The scanned mesh being measured (PLY or OBJ), relative to DATA."""
    context: tuple[str, ...] = ()
    """Other known surfaces (markers, supports): used for registration and occlusion, never measured."""


@dataclass(frozen=True)
class PhotosConf:
    glob: str = "photos/**/*"
    """RAW files, relative to DATA; a sub-folder per view means an exposure bracket."""


@dataclass(frozen=True)
class CameraConf:
    model: str | None = None
    """COLMAP camera model name; absent: calib/charuco if present, else self-calibrated by COLMAP."""
    params: tuple[float, ...] | None = None
    """The model's parameters, in pixels of the full sensor image."""
    refine: bool = False
    """Let COLMAP refine given intrinsics (default: hold them fixed)."""


@dataclass(frozen=True)
class PosesConf:
    path: str | None = None
    """A cameras.json (same schema as the output) that skips pose and register."""


@dataclass(frozen=True)
class LightingConf:
    envmap: str | None = None
    """Measured distant lighting, lat-long EXR in photo units."""
    probe: str | None = None
    """A calib/probe folder whose mirror ball gives the known lighting."""
    scale: float = 1.0
    """Multiplies the map into photo units."""
    rotation_deg: float = 0.0
    """Turns the map's content about +Z, counter-clockwise seen from above."""


MATERIAL_MODELS = ("auto", "lambert", "lambert+beckmann")


@dataclass(frozen=True)
class MaterialConf:
    model: str = "auto"
    """auto | lambert | lambert+beckmann."""
    textured: str = "auto"
    """auto | true | false."""
    known: str | None = None
    """Extension of CAPTURE.md: a material.json (its format; homogeneous) of this object,
    measured elsewhere. The lighting is then estimated from it (known BRDF -> lighting), in
    the material's units, so its scale is known; not with a given [lighting]."""


KNOWN_MATERIAL_MODELS = ("lambert", "lambert+beckmann")


def load_known_material(path: Path) -> dict:
    """A given material (MaterialConf.known) as {"model", "kd" (3,), "ks" (3,), "roughness",
    "ior"} (floats; roughness and ior None for lambert), validated; CaptureError naming the
    file and the field otherwise."""
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CaptureError(f"{path}: [material] known is not a readable material.json ({exc})") from None
    if not isinstance(raw, dict):
        raise CaptureError(f"{path}: [material] known must be a JSON object in material.json's format")
    model = raw.get("model")
    if model not in KNOWN_MATERIAL_MODELS:
        raise CaptureError(f"{path}: model {model!r} is not one of {', '.join(KNOWN_MATERIAL_MODELS)}")
    if raw.get("kd_texture"):
        raise CaptureError(f"{path}: a textured material (kd_texture) cannot be given as known; give one "
                           "albedo (kd), e.g. the texture's mean, or leave [material] known out")

    def triple(key: str) -> list[float]:
        v = raw.get(key)
        if (not isinstance(v, list) or len(v) != 3
                or not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in v)):
            raise CaptureError(f"{path}: {key} must be 3 finite non-negative numbers (r, g, b), got {v!r}")
        return [float(x) for x in v]

    out = {"model": model, "kd": triple("kd"), "ks": [0.0, 0.0, 0.0], "roughness": None, "ior": None}
    if model == "lambert+beckmann":
        out["ks"] = triple("ks")
        a, mu = raw.get("roughness"), raw.get("ior")
        if not isinstance(a, (int, float)) or not 0.0 < a <= 1.0:
            raise CaptureError(f"{path}: roughness must be a number in (0, 1], got {a!r}")
        if not isinstance(mu, (int, float)) or not 1.0 < mu < 4.0:
            raise CaptureError(f"{path}: ior must be a number in (1, 4), got {mu!r}")
        out["roughness"], out["ior"] = float(a), float(mu)
    if not any(out["kd"]) and not any(out["ks"]):
        raise CaptureError(f"{path}: kd and ks are all 0: a black material reflects no light to measure it by")
    return out


@dataclass(frozen=True)
class CaptureConf:
    object: ObjectConf = field(default_factory=ObjectConf)
    photos: PhotosConf = field(default_factory=PhotosConf)
    camera: CameraConf = field(default_factory=CameraConf)
    poses: PosesConf = field(default_factory=PosesConf)
    lighting: LightingConf = field(default_factory=LightingConf)
    material: MaterialConf = field(default_factory=MaterialConf)
    stages: dict[str, Any] = field(default_factory=dict)
    """Optional `[stages.<stage>]` tables of stage options (an extension of CAPTURE.md);
    pipeline/run.py checks each against that stage's Conf, below presets and flags."""


def _type_name(annotation: Any) -> str:
    return getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")


def check_value(value: Any, annotation: Any, where: str) -> Any:
    """`value` checked against `annotation`; lists become tuples, integral floats ints.

    Supports the types a stage option uses: bool, int, float, str, Path, Literal,
    Optional/Union, tuple[T, ...], fixed tuples, list[T], dict, Enum and nested
    dataclasses (as tables, returned as checked dicts so that layers merge per key).
    """
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin is typing.Literal:
        if value not in args:
            raise CaptureError(f"{where}: {value!r} is not one of {', '.join(map(repr, args))}")
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return check_value(value, arg, where)
            except CaptureError as exc:
                errors.append(str(exc))
        raise CaptureError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise CaptureError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise CaptureError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
            items = [check_value(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item = args[0] if args else Any
            items = [check_value(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or annotation is dict:
        if not isinstance(value, dict):
            raise CaptureError(f"{where}: expected a table, got {value!r}")
        return dict(value)
    if dataclasses.is_dataclass(annotation):
        return check_options(annotation, value, where)
    if annotation is bool:
        if not isinstance(value, bool):
            raise CaptureError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise CaptureError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CaptureError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise CaptureError(f"{where}: expected a string, got {value!r}")
        return value
    if annotation is Path:
        if not isinstance(value, (str, Path)):
            raise CaptureError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        try:
            return value if isinstance(value, annotation) else annotation(value)
        except ValueError:
            valid = ", ".join(repr(m.value) for m in annotation)
            raise CaptureError(f"{where}: {value!r} is not one of {valid}") from None
    if isinstance(annotation, type) and isinstance(value, annotation):
        return value
    raise CaptureError(f"{where}: expected {_type_name(annotation)}, got {value!r}")


def check_options(cls: type, data: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Check a (possibly partial) table of options for dataclass `cls`.

    Returns the checked values (nested dataclasses as dicts). An unknown key names the
    valid ones (stage options; capture.toml sections go through dataclass_from_dict).
    """
    if not isinstance(data, dict):
        raise CaptureError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise CaptureError(
            f"{where}: unknown option(s) {', '.join(unknown)}; valid options are {', '.join(names)}"
        )
    return {k: check_value(v, hints[k], f"{where}.{k}") for k, v in data.items()}


def dataclass_from_dict(cls: type, data: dict[str, Any], where: str):
    """Build frozen dataclass `cls` from a dict, refusing unknown keys and wrong types.

    `where` prefixes every error (e.g. "capture.toml [camera]"). Nested dataclass
    fields take nested dicts (TOML tables).
    """
    if not isinstance(data, dict):
        raise CaptureError(f"{where}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise CaptureError(
            f"{where}: unknown key(s) {', '.join(unknown)}; valid keys are {', '.join(fields)}"
        )
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = dataclass_from_dict(hint, value, f"{where} [{name}]".replace("] [", "."))
        else:
            kwargs[name] = check_value(value, hint, f"{where} {name}")
    return cls(**kwargs)


def load_capture_conf(data_dir: Path) -> CaptureConf:
    """Parse DATA/capture.toml (every key has a default) and validate it."""
    path = Path(data_dir) / "capture.toml"
    if not path.is_file():
        raise CaptureError(
            f"{path}: missing. Every capture needs a capture.toml (it may be empty); see CAPTURE.md"
        )
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaptureError(f"{path}: not valid TOML ({exc})") from None
    conf = dataclass_from_dict(CaptureConf, raw, str(path))
    if conf.material.model not in MATERIAL_MODELS:
        raise CaptureError(
            f"{path} [material] model: {conf.material.model!r} is not one of {', '.join(MATERIAL_MODELS)}"
        )
    if conf.material.textured not in ("auto", "true", "false"):
        raise CaptureError(f"{path} [material] textured: {conf.material.textured!r} is not auto, true or false")
    if conf.lighting.envmap and conf.lighting.probe:
        raise CaptureError(f"{path} [lighting]: give envmap or probe, not both")
    if conf.material.known and conf.material.textured == "true":
        raise CaptureError(f"{path} [material]: a known material is homogeneous (one kd), but textured = \"true\"; "
                           "leave textured out (or \"false\") to measure the lighting with it")
    if conf.material.known and (conf.lighting.envmap or conf.lighting.probe):
        raise CaptureError(f"{path}: [material] known and a known [lighting] together leave nothing to estimate; "
                           "give the material to measure the lighting, or the lighting to measure the material")
    if (conf.camera.model is None) != (conf.camera.params is None):
        raise CaptureError(f"{path} [camera]: give both model and params, or neither")
    return conf


def inside(data_dir: Path, rel: str, what: str) -> Path:
    """Resolve `rel` against DATA and refuse anything that escapes it (../, absolute paths, symlinks out)."""
    root = Path(data_dir).resolve()
    path = (root / rel).resolve()
    if path != root and root not in path.parents:
        raise CaptureError(
            f"{Path(data_dir) / 'capture.toml'}: {what} = {rel!r} points outside the capture directory "
            f"{root}; every path must lie inside it"
        )
    return path


@dataclass(frozen=True)
class View:
    """One camera position: a single photo, or an exposure bracket (a sub-folder)."""

    name: str
    """The photo's file stem, or the bracket's folder name: names linear/<name>.exr."""
    files: tuple[Path, ...]
    """The RAW (or linear) files of this view, sorted."""
    photo: str
    """The path written to cameras.json, relative to DATA (the folder for a bracket)."""


@dataclass(frozen=True)
class Capture:
    """A validated capture directory: its configuration and resolved paths."""

    root: Path
    conf: CaptureConf
    mesh: Path
    context: tuple[Path, ...]
    views: tuple[View, ...]
    envmap: Path | None
    probe: Path | None
    poses: Path | None
    charuco: Path | None
    colorchecker: Path | None
    flatfield: Path | None
    known_material: Path | None = None
    """[material] known, resolved."""
    known_values: dict | None = None
    """Its contents, read and checked once (load_known_material)."""

    @property
    def name(self) -> str:
        return self.root.name


def find_views(root: Path, pattern: str) -> tuple[View, ...]:
    """Group the files matched by `pattern` (relative to the resolved DATA `root`) into
    views: a file directly in the glob's base folder is one view named after its stem; the
    files of a sub-folder form one exposure bracket named after the folder."""
    base = pattern.split("*", 1)[0].rstrip("/")
    base_dir = inside(root, base or ".", "[photos] glob")
    files = sorted(
        p.resolve() for p in (Path(s) for s in globlib.glob(str(root / pattern), recursive=True))
        if p.is_file() and not p.name.startswith(".")
        and p.suffix.lower() in PHOTO_SUFFIXES + REFUSED_PHOTO_SUFFIXES
    )
    groups: dict[str, tuple[Path, list[Path]]] = {}
    for p in files:
        inside(root, str(p), "[photos] glob")
        rel = p.relative_to(base_dir) if base_dir in p.parents else Path(p.name)
        if len(rel.parts) > 1:
            key, photo = rel.parts[0], base_dir / rel.parts[0]
        else:
            key, photo = p.stem, p
        if key in groups and groups[key][0] != photo:
            raise CaptureError(
                f"{photo}: two views are both named {key!r} (a photo and a bracket folder, or two "
                f"photos with the same stem); rename one"
            )
        groups.setdefault(key, (photo, []))[1].append(p)
    return tuple(
        View(name=key, files=tuple(group), photo=str(photo.relative_to(root)))
        for key, (photo, group) in sorted(groups.items())
    )


def load_capture(data_dir: str | Path) -> Capture:
    """Validate a capture directory per CAPTURE.md and resolve its paths."""
    root = Path(data_dir)
    if not root.is_dir():
        raise CaptureError(f"{root}: not a directory; give the capture directory (see CAPTURE.md)")
    conf = load_capture_conf(root)
    mesh = inside(root, conf.object.mesh, "[object] mesh")
    if not mesh.is_file():
        raise CaptureError(f"{mesh}: the object mesh is missing; set [object] mesh in capture.toml")
    if mesh.suffix.lower() not in (".ply", ".obj"):
        raise CaptureError(f"{mesh}: the object mesh must be PLY or OBJ")
    context = tuple(inside(root, c, "[object] context") for c in conf.object.context)
    for c in context:
        if not c.is_file():
            raise CaptureError(f"{c}: context mesh listed in capture.toml is missing")
    views = find_views(root.resolve(), conf.photos.glob)
    if not views:
        raise CaptureError(
            f"{root / conf.photos.glob}: no photos found; put RAW files in photos/ or set [photos] glob"
        )
    envmap = inside(root, conf.lighting.envmap, "[lighting] envmap") if conf.lighting.envmap else None
    if envmap is not None and not envmap.is_file():
        raise CaptureError(f"{envmap}: the lighting map named in capture.toml is missing")
    probe = inside(root, conf.lighting.probe, "[lighting] probe") if conf.lighting.probe else None
    if probe is not None and not probe.is_dir():
        raise CaptureError(f"{probe}: the probe folder named in capture.toml is missing")
    known = inside(root, conf.material.known, "[material] known") if conf.material.known else None
    if known is not None and not known.is_file():
        raise CaptureError(f"{known}: the known material named in capture.toml ([material] known) is missing")
    known_values = load_known_material(known) if known is not None else None
    poses = inside(root, conf.poses.path, "[poses] path") if conf.poses.path else None
    if poses is not None and not poses.is_file():
        raise CaptureError(f"{poses}: the poses file named in capture.toml is missing")

    def optional_dir(rel: str) -> Path | None:
        p = root.resolve() / rel
        return p if p.is_dir() else None

    return Capture(
        root=root.resolve(), conf=conf, mesh=mesh, context=context, views=views,
        envmap=envmap, probe=probe, poses=poses, known_material=known, known_values=known_values,
        charuco=optional_dir("calib/charuco"), colorchecker=optional_dir("calib/colorchecker"),
        flatfield=optional_dir("calib/flatfield"),
    )
