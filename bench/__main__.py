"""Run every benchmark module and write bench/results.json.

    python -m bench [NAME ...] [--quick] [--out bench/results.json]

NAME restricts the run to bench/<NAME>.py modules; results of modules not run are
kept from the existing results file, so one benchmark can be refreshed alone. A
module that raises is reported (and the exit code is 1) without stopping the others.
Runs going on at once may share one results file: the merge holds an exclusive lock
(see merge_results), so none loses another's rows.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import importlib
import inspect
import json
import pkgutil
import platform
import sys
import time
import traceback
from pathlib import Path
from typing import Iterator

from core.files import write_json

HERE = Path(__file__).resolve().parent


def discover() -> list[str]:
    """Names of the bench modules: every bench/<name>.py with a `run` function."""
    names = []
    for info in pkgutil.iter_modules([str(HERE)]):
        if info.name.startswith("_"):
            continue
        names.append(info.name)
    return sorted(names)


def _format(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def print_table(name: str, rows: list[dict]) -> None:
    """Print rows as an aligned text table, columns in first-seen order."""
    print(f"\n== {name} ==")
    if not rows:
        print("(no rows)")
        return
    columns = list(dict.fromkeys(key for row in rows for key in row))
    cells = [[_format(row.get(c, "")) for c in columns] for row in rows]
    widths = [max(len(c), *(len(r[i]) for r in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    for r in cells:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths)))


def lock_path(out: Path) -> Path:
    """The lock file of results file `out`: a hidden file beside it (same folder, so
    every process writing `out` finds the same lock)."""
    return out.with_name(f".{out.name}.lock")


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold an exclusive flock on lock_path(out) (blocking) for the body. The lock file is
    never deleted: unlinking it while another process waits on it would let a third
    process lock a new file of the same name and merge at the same time."""
    path = lock_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _read_benchmarks(out: Path) -> dict:
    if not out.is_file():
        return {}
    try:
        benchmarks = json.loads(out.read_text()).get("benchmarks", {})
    except (json.JSONDecodeError, AttributeError):
        return {}
    return benchmarks if isinstance(benchmarks, dict) else {}


def merge_results(out: Path, updates: dict[str, dict]) -> dict[str, dict]:
    """Merge `updates` (module name -> result entry) into results file `out` and return
    all its benchmarks.

    Read, merge and write happen under an exclusive lock, so `python -m bench` processes
    finishing at once each keep the others' modules; the write itself is atomic
    (core.files.write_json), so readers never see a partial file. An unreadable
    results file counts as empty.
    """
    out = Path(out)
    with _locked(out):
        results = _read_benchmarks(out)
        results.update(updates)
        write_json(out, {"machine": platform.platform(), "python": platform.python_version(),
                         "benchmarks": results})
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n\n")[0])
    parser.add_argument("names", nargs="*", help="bench modules to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke run")
    parser.add_argument("--out", type=Path, default=HERE / "results.json", help="results file")
    args = parser.parse_args(argv)

    available = discover()
    unknown = [n for n in args.names if n not in available]
    if unknown:
        print(f"unknown bench module(s) {', '.join(unknown)}; available: {', '.join(available)}", file=sys.stderr)
        return 2
    names = args.names or available

    # Only this run's modules; the file is read and merged at the end, under its lock.
    results = {}
    failed = []
    for name in names:
        t0 = time.perf_counter()
        try:
            module = importlib.import_module(f"bench.{name}")
            if not callable(getattr(module, "run", None)):
                continue
            kwargs = {"quick": args.quick} if "quick" in inspect.signature(module.run).parameters else {}
            rows = module.run(**kwargs)
        except Exception:  # one broken benchmark must not hide the others' tables
            traceback.print_exc()
            failed.append(name)
            results[name] = {"error": traceback.format_exc(limit=3), "quick": args.quick}
            continue
        seconds = time.perf_counter() - t0
        print_table(name, rows)
        results[name] = {"rows": rows, "seconds": seconds, "quick": args.quick,
                         "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}
    merge_results(args.out, results)
    print(f"\nwrote {args.out}")
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
