"""Two runs of one capture, compared output by output: the check that a restructuring left
behaviour unchanged.

`python -m bench.identical RUN_A RUN_B` compares every JSON output key by key (wall times,
dates, paths, versions and other per-run bookkeeping left out), every EXR pixel by pixel and
every .npz array by array, exactly (bit for bit), and exits 1 listing what differs. Run the
same capture at two commits into two directories first (`python -m pipeline run DATA --out
A`, at each commit).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from core.files import read_exr

VOLATILE = {"timings", "seconds", "wall_s", "total_wall_s", "report_s", "started", "finished", "date",
            "versions", "command", "cpu_s", "peak_rss_mb", "peak_rss_gb", "pid", "host", "load",
            "fingerprint", "out", "data", "path", "root", "elapsed_s", "time_s"}
"""Keys whose values are per-run bookkeeping, not results."""
VOLATILE_SUFFIXES = ("_seconds", "_per_second", "_per_s", "_rss_mb", "_s")
"""Key endings of rates, times and memory (linearize's mpixel_per_s, gather's rays_per_second)."""


def _volatile(key: str) -> bool:
    return key in VOLATILE or key.startswith("seconds") or key.endswith(VOLATILE_SUFFIXES)


def _same_path(a: str, b: str) -> bool:
    """Two absolute paths to the same file in two checkouts (the capture read from each):
    equal in their last three parts."""
    return a.startswith("/") and b.startswith("/") and Path(a).parts[-3:] == Path(b).parts[-3:]


def _diff(a, b, where: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if _volatile(k):
                continue
            if k not in a or k not in b:
                out.append(f"{where}.{k}: only in {'B' if k not in a else 'A'}")
            else:
                _diff(a[k], b[k], f"{where}.{k}", out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} against {len(b)} items")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{where}[{i}]", out)
    elif isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return
    elif isinstance(a, str) and isinstance(b, str) and _same_path(a, b):
        return
    elif a != b:
        out.append(f"{where}: {a!r} against {b!r}")


def compare(run_a: Path, run_b: Path) -> tuple[list[str], int]:
    """(differences, number of files compared) between two run directories."""
    diffs: list[str] = []
    files = sorted(p.relative_to(run_a) for p in run_a.rglob("*")
                   if p.is_file() and p.suffix in (".json", ".exr", ".npz") and "export" not in p.parts)
    for rel in files:
        a, b = run_a / rel, run_b / rel
        if not b.is_file():
            diffs.append(f"{rel}: missing in B")
            continue
        if rel.suffix == ".json":
            _diff(json.loads(a.read_text()), json.loads(b.read_text()), str(rel), diffs)
        elif rel.suffix == ".exr":
            (ia, ca, _), (ib, cb, _) = read_exr(a), read_exr(b)
            if ca != cb or ia.shape != ib.shape or not np.array_equal(ia, ib, equal_nan=True):
                diffs.append(f"{rel}: pixels differ")
        else:
            with np.load(a, allow_pickle=False) as za, np.load(b, allow_pickle=False) as zb:
                for k in sorted(set(za.files) | set(zb.files)):
                    if k not in za.files or k not in zb.files:
                        diffs.append(f"{rel}[{k}]: only in one run")
                    elif not np.array_equal(za[k], zb[k], equal_nan=za[k].dtype.kind == "f"):
                        diffs.append(f"{rel}[{k}]: arrays differ")
    for p in run_b.rglob("*"):
        rel = p.relative_to(run_b)
        if p.is_file() and p.suffix in (".json", ".exr", ".npz") and "export" not in rel.parts \
                and not (run_a / rel).is_file():
            diffs.append(f"{rel}: missing in A")
    return diffs, len(files)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    args = parser.parse_args(argv)
    for run in (args.run_a, args.run_b):
        if not (run / "run.json").is_file():
            print(f"{run}: not a run directory (no run.json); give two `python -m pipeline run` outputs",
                  file=sys.stderr)
            return 2
    diffs, n = compare(args.run_a, args.run_b)
    for d in diffs:
        print(d)
    print(f"{n} files compared, {len(diffs)} differences")
    return 1 if diffs else 0


if __name__ == "__main__":
    raise SystemExit(main())
