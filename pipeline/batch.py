"""Many captures on Dask distributed: `python -m pipeline batch CATALOG --out LIBRARY`.

The catalog (TOML or CSV, `read_catalog`) lists capture directories, each with optional
options (a preset, `--set`-style overrides, skip_bad, export). Each capture's run directory
is LIBRARY/<name>/, the same files `python -m pipeline run` writes, and LIBRARY/library.json
and LIBRARY/index.html (pipeline.library) list them all.

One capture is a chain of Dask tasks: `prepare` (read every input, calibrate), one task per
stage, and `finish` (export, report.html, thumbnail). The tasks of one capture depend on
each other in that order; those of different captures are independent, so a cluster of N
workers runs N captures' stages at once. Per-photo work inside linearize and gather stays
inside its stage's task: on the fixtures a per-view split costs more in task start-up
(reading the capture, building the ray-casting scene) than it gains once the batch has a
capture per worker (bench/README.md, "batch").

Fault tolerance is the engine's and the stages': a worker that dies mid-task makes the
scheduler run the task again elsewhere (up to `distributed.scheduler.allowed-failures`
times), and the stage, run again, finds either its record (skipped, by its content hash)
or no output under its final name (every output is written under a temporary name and
renamed), so the retried task computes the same result. A capture whose input is bad or
whose stage refuses (CaptureError, StageError) or fails (a bug) is a returned failure, not
a raised one: its error is recorded in its run.json and the library, and the other
captures go on. A batch started again skips every stage that is done, by the same records.

On a real cluster (`--scheduler ADDRESS`) the workers need this package importable, and the
captures and LIBRARY at the same paths as the client (a shared file system).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import logging
import re
import time
import tomllib
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from core.errors import CaptureError, StageError
from core.files import read_json
from .run import (STAGES, Options, RunLog, _export, _measured, _report, check_preset,
                  load_capture_and_options, parse_sets, resolve_conf, run_calibrations,
                  run_json_path, run_lock, run_stage, stage_module, validate_inputs)

log = logging.getLogger("pipeline.batch")

ENTRY_KEYS = ("path", "name", "preset", "set", "skip_bad", "export")
"""The keys of a catalog entry (a TOML [[capture]] table or a CSV column)."""

BATCH_FLAGS = {"linearize": {"workers": 1}}
"""Stage options the batch gives every capture below the entry's own: the cluster's workers
are the parallelism, so linearize does not start a process pool of its own inside each
(the count changes nothing in its output, nor its fingerprint)."""

RESERVED_NAMES = ("library.json", "index.html")
"""LIBRARY's own files, which no capture's run directory may be named."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


# ---------------------------------------------------------------------------
# The catalog


@dataclass(frozen=True)
class Entry:
    """One capture of the catalog, with its options."""

    name: str
    """Its run directory's name in LIBRARY (default: the capture directory's name)."""
    data: Path
    """The capture directory (CAPTURE.md), absolute."""
    preset: str | None = None
    """A preset name (`--preset`)."""
    sets: tuple[str, ...] = ()
    """`--set stage.key=value` overrides, as written."""
    skip_bad: bool = False
    """`--skip-bad`: drop unusable photos with a warning."""
    export: bool = True
    """Write OUT/export/ after estimate (`--no-export` when false)."""
    where: str = ""
    """The catalog file and entry, for messages."""

    def options(self) -> Options:
        """The entry's stage options: its --set flags over the batch's own (BATCH_FLAGS)."""
        flags = {k: dict(v) for k, v in BATCH_FLAGS.items()}
        for stage, values in parse_sets(self.sets).items():
            flags.setdefault(stage, {}).update(values)
        if self.skip_bad:
            flags.setdefault("linearize", {})["skip_bad"] = True
        return Options(preset=self.preset, flags=flags)


def read_catalog(path: str | Path) -> list[Entry]:
    """The entries of a TOML or CSV catalog; every mistake is a CaptureError naming the file.

    TOML: an optional `[defaults]` table and one `[[capture]]` table per capture, with the
    keys ENTRY_KEYS (`set` a list of strings). CSV: a header row naming columns among
    ENTRY_KEYS (`path` required), one row per capture, several `set` values separated by
    ";". Relative paths are relative to the catalog's folder.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: catalog not found; give a .toml or .csv file listing the "
                           f"capture directories (README.md, \"Batch\")")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CaptureError(f"{path}: cannot read the catalog ({exc})") from None
    suffix = path.suffix.lower()
    if suffix == ".toml":
        raw = _toml_rows(path, text)
    elif suffix == ".csv":
        raw = _csv_rows(path, text)
    else:
        raise CaptureError(f"{path}: a catalog is a .toml or .csv file (README.md, \"Batch\")")
    if not raw:
        raise CaptureError(f"{path}: the catalog lists no capture; add a [[capture]] table (TOML) "
                           f"or a row (CSV) with its path")
    entries = [_entry(path, where, row) for where, row in raw]
    seen: dict[str, str] = {}
    for e in entries:
        if e.name in seen:
            raise CaptureError(f"{e.where}: name {e.name!r} is also that of {seen[e.name]}; each "
                               f"capture needs its own run directory: give one of them another "
                               f"`name`")
        seen[e.name] = e.where
    return entries


def _toml_rows(path: Path, text: str) -> list[tuple[str, dict[str, Any]]]:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CaptureError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - {"defaults", "capture"}
    if unknown:
        raise CaptureError(f"{path}: unknown table(s) {', '.join(sorted(unknown))}; a catalog has "
                           f"[defaults] and [[capture]] tables")
    defaults = data.get("defaults", {})
    captures = data.get("capture", [])
    if not isinstance(defaults, dict) or "path" in defaults or "name" in defaults:
        raise CaptureError(f"{path} [defaults]: a table of options for every capture "
                           f"({', '.join(ENTRY_KEYS[2:])}), without path or name")
    if not isinstance(captures, list) or not all(isinstance(c, dict) for c in captures):
        raise CaptureError(f"{path}: `capture` must be an array of tables, [[capture]]")
    return [(f"{path} [[capture]] #{i + 1}", {**defaults, **c}) for i, c in enumerate(captures)]


def _csv_rows(path: Path, text: str) -> list[tuple[str, dict[str, Any]]]:
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if "path" not in header:
        raise CaptureError(f"{path}: the first row must name the columns, among them `path` "
                           f"(columns: {', '.join(ENTRY_KEYS)})")
    rows = []
    for i, row in enumerate(reader):
        if None in row:
            raise CaptureError(f"{path} line {i + 2}: more cells than the header's columns")
        cells = {k.strip(): (v or "").strip() for k, v in row.items()}
        if not any(cells.values()):
            continue
        out: dict[str, Any] = {k: v for k, v in cells.items() if v != ""}
        if "set" in out:
            out["set"] = [s.strip() for s in out["set"].split(";") if s.strip()]
        for key in ("skip_bad", "export"):
            if key in out:
                value = out[key].lower()
                if value not in ("true", "false"):
                    raise CaptureError(f"{path} line {i + 2}: {key} = {out[key]!r}: write true "
                                       f"or false")
                out[key] = value == "true"
        rows.append((f"{path} line {i + 2}", out))
    return rows


def _entry(catalog: Path, where: str, row: dict[str, Any]) -> Entry:
    unknown = set(row) - set(ENTRY_KEYS)
    if unknown:
        raise CaptureError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; the keys are "
                           f"{', '.join(ENTRY_KEYS)}")
    if not isinstance(row.get("path"), str) or not row["path"]:
        raise CaptureError(f"{where}: no `path`; give the capture directory")
    data = (catalog.parent / row["path"]).resolve()
    if not data.is_dir():
        raise CaptureError(f"{where}: capture directory {data} does not exist; fix the path "
                           f"(relative paths are relative to the catalog's folder)")
    name = row.get("name", data.name)
    if not isinstance(name, str) or not _NAME.match(name):
        raise CaptureError(f"{where}: name {name!r}: a run directory's name is letters, digits, "
                           f"'.', '_' and '-', not starting with a dot")
    if name in RESERVED_NAMES:
        raise CaptureError(f"{where}: name {name!r} is a file of the library itself; give the "
                           f"capture another `name`")
    sets = row.get("set", [])
    if isinstance(sets, str):
        sets = [sets]
    if not isinstance(sets, list) or not all(isinstance(s, str) for s in sets):
        raise CaptureError(f"{where}: `set` must be a list of \"stage.option=value\" strings")
    for key in ("skip_bad", "export"):
        if key in row and not isinstance(row[key], bool):
            raise CaptureError(f"{where}: {key} must be true or false")
    preset = row.get("preset")
    if preset is not None and not isinstance(preset, str):
        raise CaptureError(f"{where}: preset must be a name, e.g. \"fast\"")
    entry = Entry(name=name, data=data, preset=preset, sets=tuple(sets),
                  skip_bad=row.get("skip_bad", False), export=row.get("export", True), where=where)
    try:
        entry.options()
    except CaptureError as exc:
        raise CaptureError(f"{where}: {exc}") from None
    return entry


# ---------------------------------------------------------------------------
# The tasks of one capture (run on the workers)


@dataclass(frozen=True)
class Failure:
    """A capture's failure, passed down its chain of tasks so the later ones do nothing."""

    stage: str
    type: str
    message: str
    internal: bool
    """A bug (exit 1) rather than bad data or a refused result (exit 2)."""


@dataclass(frozen=True)
class StageDone:
    """What one task of a capture returns: the stages done so far, or the failure."""

    stages: tuple[str, ...] = ()
    failure: Failure | None = None
    computed: tuple[str, ...] = ()
    """The stages whose outputs this batch changed (or wrote anew)."""
    was_complete: bool = False
    """run.json said complete before this batch: with nothing computed, its report stands."""


def _runlog(entry: Entry, out: Path, command: Sequence[str]):
    """The capture's run.json, kept from the chain's earlier tasks (each task is a new
    process's view of it): the stages done, their costs, the start time; and the file's
    content as it was."""
    capture, capture_options = load_capture_and_options(entry.data)
    previous: dict[str, Any] = {}
    if run_json_path(out).is_file():
        try:
            previous = read_json(run_json_path(out))
        except CaptureError:
            previous = {}
    runlog = RunLog(out, capture, command, keep=True)
    runlog.data["started"] = previous.get("started") or runlog.data["started"]
    runlog.set_options(entry.options())
    return capture, capture_options, runlog, previous


def _digest(out: Path, outputs: Any) -> str | None:
    """A hash of a stage's output files (StageResult.outputs, relative to OUT); None when
    one is missing."""
    h = hashlib.sha256()
    for rel in sorted(v for v in (outputs or {}).values() if isinstance(v, str)):
        path = out / rel
        if not path.is_file():
            return None
        h.update(rel.encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def _guarded(stage: str, work: Callable[[], None]) -> Failure | None:
    """Run `work`; a pipeline error or a bug is returned as a Failure, not raised, so the
    engine sees a finished task (a retry would only fail again) and the batch goes on."""
    try:
        work()
    except (CaptureError, StageError) as exc:
        return Failure(stage, type(exc).__name__, str(exc), internal=False)
    except Exception as exc:
        log.exception("%s: internal error", stage)
        return Failure(stage, type(exc).__name__, str(exc), internal=True)
    return None


def prepare_task(entry: Entry, library: Path, command: Sequence[str]) -> StageDone:
    """Read every input of the capture, check its options, open run.json, calibrate."""
    out = library / entry.name

    def work():
        capture, capture_options = load_capture_and_options(entry.data)
        validate_inputs(capture)
        options = entry.options()
        modules = {name: stage_module(name) for name in STAGES}
        check_preset(options.preset, modules)
        confs = {n: resolve_conf(n, m, capture_options, options)[0] for n, m in modules.items()}
        out.mkdir(parents=True, exist_ok=True)
        with run_lock(out):
            capture, _, runlog, previous = _runlog(entry, out, command)
            was_complete.append(previous.get("status") == "complete")
            runlog.data["status"], runlog.data["errors"] = "running", []
            runlog.write()
            _measured("calib", runlog,
                      lambda: run_calibrations(capture, out, False, confs["linearize"]))

    was_complete: list[bool] = []
    failure = _guarded("prepare", work)
    return StageDone((), failure, was_complete=bool(was_complete and was_complete[0]))


def stage_task(entry: Entry, library: Path, command: Sequence[str], stage: str,
               before: StageDone) -> StageDone:
    """One stage of the capture, after the ones in `before` (nothing when they failed)."""
    if before.failure is not None:
        return before
    out = library / entry.name
    changed: list[bool] = []

    def work():
        with run_lock(out):
            capture, capture_options, runlog, previous = _runlog(entry, out, command)
            earlier = _digest(out, previous.get("stages", {}).get(stage, {}).get("outputs"))
            result = run_stage(stage, capture, out, capture_options, entry.options(), False, runlog)
            # A stage that ran may have rewritten what it had (register copies given poses).
            changed.append(not result.skipped and (earlier is None
                                                   or _digest(out, result.outputs) != earlier))

    failure = _guarded(stage, work)
    if failure is not None:
        return dataclasses.replace(before, failure=failure)
    computed = before.computed + ((stage,) if changed[0] else ())
    return dataclasses.replace(before, stages=before.stages + (stage,), computed=computed)


def finish_task(entry: Entry, library: Path, command: Sequence[str],
                before: StageDone) -> dict[str, Any]:
    """Export (when estimate wrote a material), report.html, the thumbnail and run.json's
    final status; the library's row of the capture."""
    from .library import capture_row, write_thumbnail

    out = library / entry.name
    failure = before.failure
    if run_json_path(out).is_file():
        def work():
            with run_lock(out):
                capture, _, runlog, _ = _runlog(entry, out, command)
                ran = set(before.stages) | ({failure.stage} if failure else set())
                # Entries of stages this batch did not reach are an earlier run's, now stale.
                for name in [n for n in runlog.data["stages"] if n in STAGES and n not in ran]:
                    del runlog.data["stages"][name]
                if failure is None and entry.export and (out / "material.json").is_file():
                    _measured("export", runlog, lambda: _export(capture, out, False))
                runlog.finish("complete" if failure is None else "failed")
                unchanged = failure is None and before.was_complete and not before.computed
                if not (unchanged and (out / "report.html").is_file()):
                    _report(out, runlog)
                    write_thumbnail(out)

        late = _guarded("finish", work)
        failure = failure or late
    return capture_row(entry, out, failure)


def submit_capture(client, entry: Entry, library: Path, command: Sequence[str], token: str):
    """The capture's chain of tasks on `client`; the future of its library row."""
    def key(part: str) -> str:
        return f"{entry.name}-{part}-{token}"

    fut = client.submit(prepare_task, entry, library, command, key=key("prepare"))
    for stage in STAGES:
        fut = client.submit(stage_task, entry, library, command, stage, fut, key=key(stage))
    return client.submit(finish_task, entry, library, command, fut, key=key("finish"))


# ---------------------------------------------------------------------------
# The batch (the client side)


@dataclass
class BatchResult:
    """What a batch did: a library row per capture, in catalog order."""

    library: Path
    rows: list[dict[str, Any]] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["status"] != "complete"]

    @property
    def internal(self) -> bool:
        return any((r.get("error") or {}).get("internal") for r in self.rows)


def check_cluster_args(scheduler: str | None, workers: int | None) -> None:
    if scheduler is not None and workers is not None:
        raise CaptureError("--workers sizes the local cluster; with --scheduler the cluster's "
                           "own workers run the batch: give one or the other")
    if workers is not None and workers < 1:
        raise CaptureError(f"--workers {workers}: give at least 1")


def cluster_client(scheduler: str | None, workers: int | None):
    """A Dask client of the scheduler at `scheduler`, else of a new LocalCluster of `workers`
    processes (default: one per core) of one thread each: a stage runs its own threads
    where those pay, and two stages in one process would share its memory peak."""
    import dask
    from distributed import Client, LocalCluster

    # The engine's own INFO lines (workers starting, clients connecting) only at -v.
    if not log.isEnabledFor(logging.DEBUG):
        logging.getLogger("distributed").setLevel(logging.WARNING)
    check_cluster_args(scheduler, workers)
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="30s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise CaptureError(f"--scheduler {scheduler}: cannot connect ({exc}); give the address "
                               f"a running `dask scheduler` prints, e.g. tcp://host:8786") from None
    # Worker processes that may start processes of their own (linearize's pool, when an
    # entry asks for one): not daemonic. Dask's default MALLOC_TRIM_THRESHOLD_ makes glibc
    # return freed memory at once, so the stages' large arrays come back as fresh,
    # zero-filled pages (linearize's WORKER_MALLOC_ENV says why that costs): estimate runs
    # markedly slower under it (bench/README.md, "batch"); the thread caps stay.
    environ = {k: v for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
               if k != "MALLOC_TRIM_THRESHOLD_"}
    with dask.config.set({"distributed.worker.daemon": False,
                          "distributed.nanny.pre-spawn-environ": environ}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0")
    return Client(cluster), cluster


def run_batch(catalog: str | Path, library: str | Path, scheduler: str | None = None,
              workers: int | None = None, command: Sequence[str] = (),
              client=None) -> BatchResult:
    """Run every capture of `catalog` into LIBRARY/<name>/ on Dask; write library.json and
    index.html after each capture finishes. `client` (a distributed.Client) replaces
    scheduler/workers. Returns the rows; a capture's failure is in its row, not raised."""
    from distributed import as_completed

    from .library import capture_row, pending_row, write_library

    t0 = time.perf_counter()
    entries = read_catalog(catalog)
    if client is None:
        check_cluster_args(scheduler, workers)
    library = Path(library).resolve()
    for e in entries:
        if e.data == library or e.data in library.parents:
            raise CaptureError(f"--out {library}: the library lies inside the capture {e.data} "
                               f"({e.where}); put it elsewhere")
    own_client, cluster = client is None, None
    if own_client:
        # Before LIBRARY is written: an unreachable scheduler leaves nothing behind.
        client, cluster = cluster_client(scheduler, workers)
    token = uuid.uuid4().hex[:8]
    try:
        library.mkdir(parents=True, exist_ok=True)
        rows = {e.name: pending_row(e, library / e.name) for e in entries}
        write_library(library, Path(catalog).resolve(), list(rows.values()))
        futures = {submit_capture(client, e, library, tuple(command), token): e for e in entries}
        for fut in as_completed(futures):
            entry = futures[fut]
            try:
                row = fut.result()
            except Exception as exc:
                # The engine gave up on a task (its workers died allowed-failures times).
                row = capture_row(entry, library / entry.name,
                                  Failure("batch", type(exc).__name__, str(exc), internal=False))
            rows[entry.name] = row
            write_library(library, Path(catalog).resolve(), list(rows.values()))
    finally:
        if own_client:
            client.close()
            if cluster is not None:
                cluster.close()
    return BatchResult(library, list(rows.values()), time.perf_counter() - t0)


def _vec(v: Any) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if isinstance(v, list) else str(v)


def summary_table(result: BatchResult) -> str:
    """The table printed at the end of `python -m pipeline batch`."""
    lines = [f"{'capture':<20} {'status':<9} {'time':>8}  material"]
    for r in result.rows:
        m = r.get("material") or {}
        error = (r.get("error") or {}).get("message") or ""
        text = f"{m.get('model')} kd={_vec(m.get('kd'))}" if m else error
        wall = r.get("wall_s")
        wall_text = "-" if wall is None else f"{wall:.1f} s"
        lines.append(f"{r['name']:<20} {r['status']:<9} {wall_text:>8}  {text[:90]}")
    lines.append(f"{len(result.rows) - len(result.failed)} of {len(result.rows)} complete in "
                 f"{result.wall_s:.1f} s; open {result.library / 'index.html'}")
    return "\n".join(lines)
