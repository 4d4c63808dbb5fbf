"""Chaining the stages: stage options, the run loop, run.json and the summary table.

hloc's shape (STYLE.md): a whole run is plain Python calling each stage's
`run(conf, capture, out_dir, force)` in order. Each stage skips itself when its record
matches (core.stage.up_to_date), so a run killed at any moment and started again
redoes only the stage that was interrupted; this module adds nothing that could go
stale: run.json is rewritten (atomically) after every stage from what the stages return.

Stage options come in layers, later ones winning:
  1. the stage's `Conf()` defaults;
  2. capture.toml `[stages.<stage>]` tables;
  3. a named preset (`--preset NAME`): the fields where `PRESETS[NAME]` differs from
     the defaults, for every stage that defines that preset;
  4. flags: `--set <stage>.<key>=<value>` (and, for one-stage commands, `--<key> <value>`).
Every layer is checked against the Conf dataclass's field types on its own, so an
unknown key or a wrong type is an error naming the layer (capture.toml table, preset
or flag) and the key.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import enum
import fcntl
import functools
import importlib
import importlib.metadata
import logging
import os
import platform
import re
import resource
import time
import tomllib
import traceback
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from threadpoolctl import threadpool_limits

from . import __version__
from core.capture import Capture, check_options, load_capture
from core.errors import CaptureError, StageError
from core.files import read_json, write_json
from core.stage import StageResult, fingerprint, remembered_digests, up_to_date, write_record
from core.validate import validate_capture

log = logging.getLogger("pipeline.run")

STAGES = ("linearize", "pose", "register", "gather", "estimate")
"""The stages of a run, in order; each is the module stages.<name>."""

CALIB_KINDS = ("intrinsics", "colour", "flatfield", "probe")
"""The calibrations, each the module calib.<kind> with `calibrate(...)`, in the order a run
does them: the probe's photos are linearized with the colour.json and flatfield.exr that
the earlier ones wrote beside its output."""

PROJECT = "brdf-pipeline"


class StageMissing(Exception):
    """A stage module is absent or lacks the DESIGN.md interface: an installation fault
    (exit 1), reported with the module's name rather than an import traceback."""


# ---------------------------------------------------------------------------
# Stage modules


def stage_module(name: str) -> types.ModuleType:
    """Import stages.<name> lazily (so `--help` stays fast) and check its interface."""
    if name not in STAGES:
        raise CaptureError(f"unknown stage {name!r}; the stages are {', '.join(STAGES)}")
    try:
        module = importlib.import_module(f"stages.{name}")
    except ModuleNotFoundError as exc:
        if exc.name in ("stages", f"stages.{name}"):
            raise StageMissing(
                f"stage {name!r} is not installed: stages/{name}.py is missing from this checkout (nor is there a "
                f"package stages/{name}/) "
                f"(reinstall with `make setup`, or run the stages that exist one by one)"
            ) from None
        raise
    missing = [a for a in ("Conf", "PRESETS", "run") if not hasattr(module, a)]
    if missing:
        raise StageMissing(
            f"stages.{name} lacks {', '.join(missing)}: every stage needs a Conf dataclass, "
            f"a PRESETS dict and run(conf, capture, out_dir, force) (docs/DESIGN.md)"
        )
    return module


# ---------------------------------------------------------------------------
# Option values checked against a dataclass's field types


def _build(cls: type, base: Any, values: Mapping[str, Any]) -> Any:
    """`base` (an instance of `cls`) with `values` replaced, nested tables recursively."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for k, v in values.items():
        if dataclasses.is_dataclass(hints[k]) and isinstance(v, dict):
            kwargs[k] = _build(hints[k], getattr(base, k), v)
        else:
            kwargs[k] = v
    return dataclasses.replace(base, **kwargs)


def _diff(default: Any, other: Any) -> dict[str, Any]:
    """The fields of dataclass `other` that differ from `default` (nested: per key)."""
    out = {}
    for f in dataclasses.fields(other):
        a, b = getattr(default, f.name), getattr(other, f.name)
        if dataclasses.is_dataclass(b) and type(a) is type(b):
            sub = _diff(a, b)
            if sub:
                out[f.name] = sub
        elif a != b:
            out[f.name] = b
    return out


def _merge(a: dict[str, Any], b: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def parse_value(text: str) -> Any:
    """A flag's value read as a TOML value (1e5, true, [1, 2], "x"); else the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_sets(items: Iterable[str]) -> dict[str, dict[str, Any]]:
    """`--set stage.key=value` flags -> {stage: {key: value}}; dotted keys nest."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise CaptureError(
                f"--set {item!r}: expected <stage>.<option>=<value>, e.g. --set gather.budget=100000"
            )
        if parts[0] not in STAGES:
            raise CaptureError(f"--set {item!r}: unknown stage {parts[0]!r}; the stages are {', '.join(STAGES)}")
        node = out.setdefault(parts[0], {})
        for p in parts[1:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = parse_value(text.strip())
    return out


@dataclass(frozen=True)
class Options:
    """Stage options from the command line, before they meet a stage's Conf."""

    preset: str | None = None
    """A preset name looked up in every stage's PRESETS (stages without it keep their defaults)."""
    flags: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """{stage: {option: value}} from --set and per-option flags; they win over everything."""


def resolve_conf(name: str, module: types.ModuleType, capture_options: Mapping[str, Any],
                 options: Options, where_toml: str = "capture.toml") -> tuple[Any, dict[str, str]]:
    """A stage's Conf from its layers (module docstring), and where each changed key came from."""
    cls = module.Conf
    default = cls()
    layers: list[tuple[str, dict[str, Any]]] = []
    if name in capture_options:
        layers.append((f"{where_toml} [stages.{name}]", capture_options[name]))
    if options.preset is not None and options.preset in module.PRESETS:
        layers.append((f"preset {options.preset!r}", _diff(default, module.PRESETS[options.preset])))
    if name in options.flags:
        layers.append((f"--set {name}", dict(options.flags[name])))
    merged: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for where, data in layers:
        checked = check_options(cls, data, where)
        merged = _merge(merged, checked)
        sources.update({k: where for k in checked})
    try:
        return _build(cls, default, merged), sources
    except (TypeError, ValueError) as exc:
        # A Conf may check ranges in __post_init__; its message is about the user's values.
        layers_named = "; ".join(w for w, _ in layers) or "defaults"
        raise CaptureError(f"options of stage {name} ({layers_named}): {exc}") from None


def check_preset(preset: str | None, modules: Mapping[str, types.ModuleType]) -> None:
    """A preset that no stage defines is a typo: refuse it, listing the presets that exist."""
    if preset is None:
        return
    if not any(preset in m.PRESETS for m in modules.values()):
        known = sorted({p for m in modules.values() for p in m.PRESETS})
        raise CaptureError(f"--preset {preset!r}: no stage defines it; presets are {', '.join(known) or 'none'}")


# ---------------------------------------------------------------------------
# The capture, with its [stages] option tables


def load_capture_and_options(data_dir: str | Path) -> tuple[Capture, dict[str, dict[str, Any]]]:
    """The validated capture and its capture.toml `[stages.<stage>]` option tables."""
    capture = load_capture(data_dir)
    path = Path(data_dir) / "capture.toml"
    tables = capture.conf.stages
    for key, table in tables.items():
        if key not in STAGES:
            raise CaptureError(f"{path} [stages.{key}]: unknown stage {key!r}; the stages are {', '.join(STAGES)}")
        if not isinstance(table, dict):
            raise CaptureError(f"{path} [stages.{key}]: expected a table of options, got {table!r}")
    return capture, {k: dict(v) for k, v in tables.items()}


# ---------------------------------------------------------------------------
# Measuring a stage: wall time and peak resident memory


_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _status_kb(key: str) -> int | None:
    try:
        m = re.search(rf"^{key}:\s+(\d+)\s+kB", _STATUS.read_text(), re.MULTILINE)
    except OSError:
        return None
    return int(m.group(1)) if m else None


def _reset_peak() -> bool:
    """Reset the kernel's high-water mark VmHWM to the current RSS (Linux >= 4.0:
    writing 5 to /proc/self/clear_refs), so the next VmHWM is this stage's own peak."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


@dataclass
class Measure:
    """Wall time and peak RSS of a block of code.

    Peak memory is the process's resident high-water mark over the block: VmHWM from
    /proc/self/status after resetting it through /proc/self/clear_refs. tracemalloc
    is not used: it slows numpy-heavy code and misses memory allocated by C++
    libraries (COLMAP, Open3D, OpenImageIO). Where the reset is not allowed, the peak is
    getrusage's ru_maxrss, a lifetime maximum: then `peak_method` says so and a stage
    that stays below an earlier stage's peak reports that earlier peak.
    """

    wall_s: float = 0.0
    peak_rss_mb: float | None = None
    start_rss_mb: float | None = None
    peak_method: str = ""

    def __enter__(self) -> "Measure":
        self._reset = _reset_peak()
        rss = _status_kb("VmRSS")
        self.start_rss_mb = None if rss is None else rss / 1024
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.wall_s = time.perf_counter() - self._t0
        hwm = _status_kb("VmHWM") if self._reset else None
        if hwm is not None:
            self.peak_rss_mb, self.peak_method = hwm / 1024, "VmHWM after clear_refs reset"
        else:
            self.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            self.peak_method = "ru_maxrss (lifetime maximum of the process)"


# ---------------------------------------------------------------------------
# run.json


def dependency_versions() -> dict[str, str]:
    """Python and the installed version of every package this project depends on,
    directly or through its dependencies (importlib.metadata, extras included)."""
    return dict(_dependency_versions())


@functools.cache
def _dependency_versions() -> dict[str, str]:
    # Read once per process: parsing every package's metadata costs more than a skipped
    # stage, and a batch worker opens run.json once per stage of every capture.
    versions = {"python": platform.python_version(), PROJECT: __version__}
    seen: set[str] = set()
    todo = [PROJECT]
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen:
            continue
        seen.add(key)
        try:
            dist = importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            if name != PROJECT:
                versions[name] = "not installed"
            continue
        versions[dist.metadata["Name"]] = dist.version
        for req in dist.requires or []:
            m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req)
            # A requirement behind an extra of a third-party package is optional: skip it unless installed.
            optional = "extra ==" in req and name != PROJECT
            if m and (not optional or _installed(m.group(1))):
                todo.append(m.group(1))
    return dict(sorted(versions.items(), key=lambda kv: kv[0].lower()))


def _installed(name: str) -> bool:
    try:
        importlib.metadata.distribution(name)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _plain(obj: Any) -> Any:
    """Dataclasses, tuples, paths and enums as JSON-able values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    return obj


def run_json_path(out_dir: Path) -> Path:
    return Path(out_dir) / "run.json"


class RunLog:
    """run.json as it grows: rewritten atomically after every stage, so that it always
    describes the stages that have finished (and the one that failed, if any).

    Keys: pipeline, version, capture, out, command, started, finished, status
    (running | complete | failed | interrupted | partial: one stage re-run alone, later
    ones may be stale), total_wall_s, report_s; stages.<name> = {status (ran | skipped | failed),
    wall_s, peak_rss_mb, start_rss_mb, peak_method, outputs, counts, metrics, warnings,
    finished, computed (for a skipped stage: wall_s and peak of the run that computed
    it)}; warnings ("<stage>: <text>", every stage's); errors [{stage, type, message,
    internal, traceback (internal only)}]; config = {capture (capture.toml resolved),
    preset, flags, stages.<name> = {conf (every option), sources (option -> layer)}};
    versions (python and every installed dependency, importlib.metadata).
    """

    def __init__(self, out_dir: Path, capture: Capture, command: Sequence[str], keep: bool):
        self.path = run_json_path(out_dir)
        previous = {}
        if self.path.is_file():
            try:
                previous = read_json(self.path)
            except CaptureError:
                previous = {}
        self.data: dict[str, Any] = {
            "pipeline": PROJECT, "version": __version__,
            "capture": str(capture.root), "out": str(Path(out_dir).resolve()),
            "command": list(command), "started": _now(), "finished": None, "status": "running",
            "stages": previous.get("stages", {}) if keep else {},
            "warnings": [], "errors": [],
            "config": {"capture": _plain(capture.conf), "preset": None, "flags": {},
                       "stages": previous.get("config", {}).get("stages", {}) if keep else {}},
            "versions": dependency_versions(),
        }
        # A skipped stage costs nothing now; what it cost when it ran is kept beside.
        self._computed = {name: s.get("computed", s) for name, s in previous.get("stages", {}).items()
                          if s.get("status") == "ran" or "computed" in s}
        if keep:
            self.data["errors"] = list(previous.get("errors", []))

    def set_options(self, options: Options) -> None:
        self.data["config"]["preset"] = options.preset
        self.data["config"]["flags"] = _plain(options.flags)

    def stage_conf(self, name: str, conf: Any, sources: Mapping[str, str]) -> None:
        self.data["config"]["stages"][name] = {"conf": _plain(conf), "sources": dict(sources)}

    def stage_done(self, name: str, result: StageResult, measure: Measure) -> None:
        self.data["stages"][name] = {
            "status": "skipped" if result.skipped else "ran",
            "wall_s": round(measure.wall_s, 3),
            "peak_rss_mb": None if measure.peak_rss_mb is None else round(measure.peak_rss_mb, 1),
            "start_rss_mb": None if measure.start_rss_mb is None else round(measure.start_rss_mb, 1),
            "peak_method": measure.peak_method,
            "outputs": result.outputs, "counts": result.counts, "metrics": result.metrics,
            "warnings": list(result.warnings),
        }
        before = self._computed.get(name)
        if result.skipped and before is not None:
            self.data["stages"][name]["computed"] = {
                k: before.get(k) for k in ("wall_s", "peak_rss_mb", "peak_method", "finished") if k in before
            }
        elif not result.skipped:
            self.data["stages"][name]["finished"] = _now()
        self.data["errors"] = [e for e in self.data["errors"] if e.get("stage") != name]
        self.write()

    def stage_failed(self, name: str, exc: BaseException, measure: Measure, internal: bool) -> None:
        entry = {"stage": name, "type": type(exc).__name__, "message": str(exc), "internal": internal}
        if internal:
            entry["traceback"] = traceback.format_exception(exc)
        self.data["stages"][name] = {
            "status": "failed", "wall_s": round(measure.wall_s, 3),
            "peak_rss_mb": None if measure.peak_rss_mb is None else round(measure.peak_rss_mb, 1),
            "peak_method": measure.peak_method, "error": str(exc),
        }
        self.data["errors"] = [e for e in self.data["errors"] if e.get("stage") != name] + [entry]
        self.data["status"] = "failed"
        self.write()

    def finish(self, status: str) -> None:
        self.data["status"] = status
        self.data["finished"] = _now()
        self.write()

    def write(self) -> None:
        self.data["warnings"] = [
            f"{name}: {w}" for name, s in self.data["stages"].items() for w in s.get("warnings", [])
        ]
        self.data["total_wall_s"] = round(sum(s.get("wall_s", 0.0) for s in self.data["stages"].values()), 3)
        write_json(self.path, self.data)


# ---------------------------------------------------------------------------
# Calibration inside a run


CALIB_OUTPUTS = {"intrinsics": "intrinsics.json", "colour": "colour.json", "probe": "probe.exr",
                 "flatfield": "flatfield.exr"}
"""What `make run` writes under OUT/calib/ per calibration (CAPTURE.md, DESIGN.md)."""


def calib_module(kind: str) -> types.ModuleType:
    """Import calib.<kind> lazily and check it has calibrate()."""
    if kind not in CALIB_KINDS:
        raise CaptureError(f"unknown calibration {kind!r}; the calibrations are {', '.join(CALIB_KINDS)}")
    try:
        module = importlib.import_module(f"calib.{kind}")
    except ModuleNotFoundError as exc:
        if exc.name in ("calib", f"calib.{kind}"):
            raise StageMissing(f"calibration {kind!r} is not installed: calib/{kind}.py is missing") from None
        raise
    if not hasattr(module, "calibrate"):
        raise StageMissing(f"calib/{kind}.py lacks calibrate(input_dir, out_path)")
    return module


def capture_calibrations(capture: Capture) -> dict[str, Path]:
    """The calibration folders a capture carries, by kind (CAPTURE.md calib/)."""
    found = {"intrinsics": capture.charuco, "colour": capture.colorchecker, "flatfield": capture.flatfield}
    probe = capture.probe if capture.probe is not None else capture.root / "calib" / "probe"
    found["probe"] = probe if probe.is_dir() else None
    return {k: v for k, v in found.items() if v is not None}


def validate_inputs(capture: Capture) -> None:
    """Read every input of the capture before any stage runs (core.validate: meshes,
    lighting map, poses file; each calib/ folder through calib.<kind>.validate)."""
    validate_capture(capture)
    for kind, folder in capture_calibrations(capture).items():
        check = getattr(calib_module(kind), "validate", None)
        if check is not None:
            check(folder)


def calibrate_one(kind: str, input_dir: Path, out_path: Path, linearize_conf: Any = None) -> dict[str, Any]:
    """Run calib.<kind>.calibrate(input_dir, out_path[, linearize_conf=...]); its summary dict (or {})."""
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    kwargs = {} if linearize_conf is None else {"linearize_conf": linearize_conf}
    result = calib_module(kind).calibrate(Path(input_dir), Path(out_path), **kwargs)
    return result if isinstance(result, dict) else {}


def _calib_metrics(kind: str, summary: Mapping[str, Any]) -> dict[str, Any]:
    """The numbers of a calibration a reader checks first (CAPTURE.md's calib outputs)."""
    out = {}
    if isinstance(summary.get("rms_px"), (int, float)):
        out[f"{kind}.rms_px"] = summary["rms_px"]
    de = summary.get("delta_e2000")
    if isinstance(de, list) and de and all(isinstance(v, (int, float)) for v in de):
        out[f"{kind}.delta_e2000_mean"] = sum(de) / len(de)
        out[f"{kind}.delta_e2000_max"] = max(de)
    return out


def run_calibrations(capture: Capture, out_dir: Path, force: bool = False,
                     linearize_conf: Any = None) -> StageResult | None:
    """OUT/calib/<kind>.* for every calibration folder the capture has; skipped when the
    folders' contents and the linearize options are unchanged (record OUT/calib/calib.json).
    None when the capture has no calibration folder."""
    found = capture_calibrations(capture)
    if not found:
        return None
    record = Path(out_dir) / "calib" / "calib.json"
    fp = fingerprint({"kinds": sorted(found), "linearize": _plain(linearize_conf)}, list(found.values()))
    if not force and (done := up_to_date(record, fp, out_dir)) is not None:
        return done
    result = StageResult(stage="calib")
    for kind in (k for k in CALIB_KINDS if k in found):
        folder = found[kind]
        target = Path(out_dir) / "calib" / CALIB_OUTPUTS[kind]
        log.info("calib %s: %s -> %s", kind, folder, target)
        summary = calibrate_one(kind, folder, target, linearize_conf)
        result.outputs[kind] = str(target.relative_to(out_dir))
        result.metrics.update(_calib_metrics(kind, summary))
        result.warnings.extend(f"{kind}: {w}" for w in summary.get("warnings", []))
    write_record(record, fp, result)
    return result


# ---------------------------------------------------------------------------
# Running stages


def _measured(name: str, runlog: RunLog, work: Callable[[], StageResult | None]) -> StageResult | None:
    """Run `work` under Measure and record its result, or its failure, in run.json."""
    measure = Measure()
    try:
        with measure:
            result = work()
    except (CaptureError, StageError) as exc:
        runlog.stage_failed(name, exc, measure, internal=False)
        raise
    except Exception as exc:
        runlog.stage_failed(name, exc, measure, internal=True)
        raise
    if result is None:
        return None
    if not isinstance(result, StageResult):
        exc = TypeError(f"{name}: run() returned {type(result).__name__}, not a StageResult")
        runlog.stage_failed(name, exc, measure, internal=True)
        raise exc
    runlog.stage_done(name, result, measure)
    for w in result.warnings:
        log.warning("%s: %s", name, w)
    log.info("%s: %s in %.1f s", name, "up to date" if result.skipped else "done", measure.wall_s)
    return result


def run_stage(name: str, capture: Capture, out_dir: Path, capture_options: Mapping[str, Any],
              options: Options, force: bool, runlog: RunLog,
              module: types.ModuleType | None = None) -> StageResult:
    """Resolve one stage's options, run it with measurement, and record it in run.json."""
    module = module or stage_module(name)
    conf, sources = resolve_conf(name, module, capture_options, options)
    runlog.stage_conf(name, conf, sources)
    log.debug("%s options: %s (set by: %s)", name, conf, sources or "defaults only")
    log.info("%s: %s", name, "forced" if force else "starting")

    def work():
        # OpenBLAS divides some sums among its threads, one per core, so on more than one
        # the last bits of a stage's results follow the machine's core count; the stages
        # run their own threads where those pay.
        with threadpool_limits(limits=1, user_api="blas"), remembered_digests(out_dir):
            return module.run(conf, capture, Path(out_dir), force=force)

    return _measured(name, runlog, work)


def _report(out: Path, runlog: RunLog) -> None:
    from .report import write_report

    measure = Measure()
    with measure:
        path = write_report(out)
    runlog.data["report_s"] = round(measure.wall_s, 3)
    runlog.write()
    log.info("report: %s in %.1f s", path, measure.wall_s)


def run_pipeline(data_dir: str | Path, out_dir: str | Path, options: Options = Options(),
                 force: bool = False, stages: Sequence[str] = STAGES, report: bool = True,
                 command: Sequence[str] = (), export: bool = True) -> dict[str, Any]:
    """Calibrate (when the capture carries calib/), run `stages` in order, export the
    material and lighting into OUT/export/ (pipeline.export, when estimate ran and `export`),
    write run.json and report.html into `out_dir`. Returns run.json's content.

    A failed run still gets its report (it shows the error and what was done), then the
    stage's exception propagates.
    """
    capture, capture_options = load_capture_and_options(data_dir)
    out = Path(out_dir)
    _refuse_out_inside_data(capture, out)
    # Every input read before the first stage: a bad lighting map costs seconds, not a pose run.
    validate_inputs(capture)
    modules = {name: stage_module(name) for name in stages}
    check_preset(options.preset, modules)
    # Check every stage's options before the first one runs: a typo in the last
    # stage's flag should not cost a whole run.
    confs = {name: resolve_conf(name, module, capture_options, options)[0] for name, module in modules.items()}
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        return _run_locked(capture, out, modules, confs, capture_options, options, force, report, command, export)


def _export(capture: Capture, out: Path, force: bool) -> StageResult:
    """OUT/export/: every target of pipeline.export, from the stages' outputs just written."""
    from .export import export_run

    return export_run(out, data=capture.root, require_complete=False, force=force)


def _run_locked(capture: Capture, out: Path, modules: Mapping[str, types.ModuleType], confs: Mapping[str, Any],
                capture_options: Mapping[str, Any], options: Options, force: bool, report: bool,
                command: Sequence[str], export: bool = True) -> dict[str, Any]:
    runlog = RunLog(out, capture, command, keep=False)
    runlog.set_options(options)
    runlog.write()
    failure: BaseException | None = None
    try:
        _measured("calib", runlog, lambda: run_calibrations(capture, out, force, confs.get("linearize")))
        results = {}
        for name, module in modules.items():
            results[name] = run_stage(name, capture, out, capture_options, options, force, runlog, module)
        # Only what estimate wrote is exported (a run without the estimate stage has no material).
        if export and "material" in getattr(results.get("estimate"), "outputs", {}):
            _measured("export", runlog, lambda: _export(capture, out, force))
    except BaseException as exc:
        runlog.finish("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
        failure = exc
    else:
        runlog.finish("complete")
    if report and not isinstance(failure, KeyboardInterrupt):
        try:
            _report(out, runlog)
        except Exception as exc:
            if failure is None:
                runlog.stage_failed("report", exc, Measure(), internal=not isinstance(exc, CaptureError))
                raise
            log.error("report.html of the failed run could not be written either: %s", exc)
    if failure is not None:
        raise failure
    return runlog.data


def run_single_stage(name: str, data_dir: str | Path, out_dir: str | Path, options: Options = Options(),
                     force: bool = False, command: Sequence[str] = ()) -> dict[str, Any]:
    """One stage on the previous stages' outputs in `out_dir`; run.json is updated in place."""
    capture, capture_options = load_capture_and_options(data_dir)
    out = Path(out_dir)
    _refuse_out_inside_data(capture, out)
    validate_inputs(capture)
    module = stage_module(name)
    check_preset(options.preset, {name: module})
    resolve_conf(name, module, capture_options, options)
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        runlog = RunLog(out, capture, command, keep=True)
        runlog.set_options(options)
        try:
            run_stage(name, capture, out, capture_options, options, force, runlog, module)
        except BaseException as exc:
            runlog.finish("interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
            raise
        # The later stages have not seen this stage's new outputs: only `run` makes a run complete.
        runlog.finish("partial")
        return runlog.data


@contextlib.contextmanager
def run_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on the run directory for the duration of a run.

    Two runs writing one OUT would interleave their records. The lock is flock(2) on
    the directory itself (no lock file to leave behind), and the kernel drops it when
    the process dies, so a run killed with SIGKILL never leaves OUT locked.
    """
    fd = os.open(out, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CaptureError(
                f"{out}: another pipeline run is writing this run directory; wait for it to finish "
                f"or give another --out"
            ) from None
        yield
    finally:
        os.close(fd)


def _refuse_out_inside_data(capture: Capture, out: Path) -> None:
    """OUT inside DATA would make the run change its own inputs (photos/**/* globs it)."""
    out_r, root = out.resolve(), capture.root
    if out_r == root or root in out_r.parents:
        raise CaptureError(
            f"--out {out}: the run directory lies inside the capture {root}; put it elsewhere "
            f"(default: runs/{capture.name})"
        )


# ---------------------------------------------------------------------------
# The summary table


def _fmt_vec(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt_num(x) for x in v) + "]"
    return _fmt_num(v)


def _fmt_num(x: Any) -> str:
    if isinstance(x, bool) or x is None:
        return str(x)
    if isinstance(x, (int, float)):
        return f"{x:.4g}"
    return str(x)


def summary_table(run: Mapping[str, Any], out_dir: Path) -> str:
    """The table printed at the end of `make run`: per stage, status, time, peak memory,
    counts and warnings; then the material and where the outputs are."""
    rows = [("stage", "status", "time", "peak RSS", "warn", "counts")]
    for name, s in run.get("stages", {}).items():
        counts = ", ".join(f"{k}={_fmt_num(v)}" for k, v in (s.get("counts") or {}).items()
                           if isinstance(v, (int, float, str, bool)))
        peak = s.get("peak_rss_mb")
        rows.append((name, s.get("status", "?"), f"{s.get('wall_s', 0.0):.1f} s",
                     "-" if peak is None else f"{peak:.0f} MB", str(len(s.get("warnings", []))),
                     counts[:70]))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.append(f"total {run.get('total_wall_s', 0.0):.1f} s, status {run.get('status')}")
    material = Path(out_dir) / "material.json"
    if material.is_file():
        try:
            m = read_json(material)
            unc = m.get("uncertainty", {})
            parts = [f"material {m.get('model')}"]
            for key in ("kd", "ks", "roughness", "ior"):
                if key in m:
                    flag = "" if m.get("identifiable", {}).get(key, True) else " (not identifiable)"
                    err = f" +- {_fmt_vec(unc[key])}" if unc.get(key) is not None else ""
                    parts.append(f"  {key} = {_fmt_vec(m[key])}{err}{flag}")
            if m.get("scale_known") is False:
                parts.append("  (lighting estimated: one scale per channel is shared with the lighting)")
            lines.extend(parts)
        except CaptureError as exc:
            lines.append(f"material.json unreadable: {exc}")
    n_warn = len(run.get("warnings", []))
    if n_warn:
        lines.append(f"{n_warn} warning(s), listed in run.json and report.html")
    for e in run.get("errors", []):
        lines.append(f"error in {e.get('stage')}: {e.get('message')}")
    report = Path(out_dir) / "report.html"
    lines.append(f"outputs in {out_dir}" + (f"; open {report}" if report.is_file() else ""))
    return "\n".join(lines)
