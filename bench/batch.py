"""Benchmark of `python -m pipeline batch` (pipeline/batch.py) on this machine.

Rows (the `measure` column):
- `throughput`: a catalog of small fixture captures with their true poses (few_views and
  three-view subsets of default, glossy_known and default_direct, at test_batch's cheap
  settings, export off) run one after another in this process with `run_pipeline` (the
  sequential baseline), then as a batch on a LocalCluster of 1 and of 2 workers:
  captures per hour, the cluster's start-up, and the batch started again on the finished
  library (every stage skipped): its wall time per task is the pipeline's own cost of a
  task (reading the capture, run.json, the stage's fingerprint).
- `noop`: the engine's scheduling overhead per task, on 2 workers: 200 independent
  no-op tasks, and a chain of 200 (each depending on the previous, as a capture's stages do).
- `split`: a 12-view capture's linearize as one whole-stage task against one task per
  view (the per-photo split: `linearize_view` and its EXR write per task, so a lower bound
  of a split stage's cost), on 2 workers; and gather's parts timed in one process: the
  scene's construction (which every per-view task would repeat) against one view's trace.

    python -m bench batch [--quick]          (quick: 4 captures; default: 8)
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from bench.stability import SCRATCH

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
OUT = SCRATCH / "batch"

SUBSETS = [("few_views", ("v00", "v01", "v02")), ("default", ("v00", "v04", "v08")),
           ("glossy_known", ("v00", "v04", "v08")), ("default_direct", ("v00", "v04", "v08")),
           ("default", ("v01", "v05", "v09")), ("glossy_known", ("v01", "v05", "v09")),
           ("default_direct", ("v01", "v05", "v09")), ("default", ("v02", "v06", "v10"))]
"""The catalog's captures, in order: (fixture, views); quick mode takes the first 4."""
PRESET = "fast"
SETS = ["gather.stride=3", "estimate.max_fit_samples=1000", "estimate.map_height=32",
        "estimate.render_lobe=[2,4]", "estimate.forward.max_lights=16"]
NOOP_TASKS = 200


def posed_subset(fixture: str, views: tuple[str, ...], dst: Path) -> Path:
    """Copy `views` of a fixture capture to `dst`, with the truth's cameras as given poses."""
    from fixtures.posed import posed_views

    return posed_views(fixture, views, dst)


def _catalog(root: Path, count: int) -> tuple[Path, list[Path]]:
    captures = []
    for fixture, views in SUBSETS[:count]:
        captures.append(posed_subset(fixture, views, root / "captures" / f"{fixture}_{views[0]}"))
    sets = ", ".join(json.dumps(s) for s in SETS)
    text = f'[defaults]\npreset = "{PRESET}"\nexport = false\nset = [{sets}]\n\n'
    text += "".join(f'[[capture]]\npath = "{c.relative_to(root)}"\n' for c in captures)
    (root / "catalog.toml").write_text(text)
    return root / "catalog.toml", captures


def _noop(*_):
    return None


def _throughput(root: Path, catalog: Path, captures: list[Path]) -> list[dict]:
    from pipeline.batch import cluster_client, run_batch
    from pipeline.run import STAGES, Options, parse_sets, run_pipeline

    rows = []
    t0 = time.perf_counter()
    for c in captures:
        run_pipeline(c, root / "sequential" / c.name,
                     Options(preset=PRESET, flags=parse_sets(SETS)), export=False)
    wall = time.perf_counter() - t0
    rows.append({"measure": "throughput", "mode": "sequential run", "workers": "-",
                 "captures": len(captures), "wall_s": round(wall, 1),
                 "captures_per_hour": round(3600 * len(captures) / wall)})
    tasks = len(captures) * (len(STAGES) + 2)
    for workers in (1, 2):
        library = root / f"library_{workers}"
        shutil.rmtree(library, ignore_errors=True)
        t0 = time.perf_counter()
        client, cluster = cluster_client(None, workers)
        start = time.perf_counter() - t0
        try:
            first = run_batch(catalog, library, client=client)
            again = run_batch(catalog, library, client=client)
        finally:
            client.close()
            cluster.close()
        assert not first.failed, [r["error"] for r in first.failed]
        rows.append({"measure": "throughput", "mode": "batch", "workers": workers,
                     "captures": len(captures), "wall_s": round(first.wall_s, 1),
                     "captures_per_hour": round(3600 * len(captures) / first.wall_s),
                     "cluster_start_s": round(start, 2), "restart_s": round(again.wall_s, 2),
                     "restart_ms_per_task": round(1000 * again.wall_s / tasks)})
    return rows


def _noop_overhead() -> list[dict]:
    from pipeline.batch import cluster_client

    client, cluster = cluster_client(None, 2)
    try:
        client.submit(_noop, key="warm").result()
        t0 = time.perf_counter()
        client.gather([client.submit(_noop, i, key=f"noop-{i}") for i in range(NOOP_TASKS)])
        independent = (time.perf_counter() - t0) / NOOP_TASKS
        t0 = time.perf_counter()
        fut = client.submit(_noop, key="chain-0")
        for i in range(1, NOOP_TASKS):
            fut = client.submit(_noop, fut, key=f"chain-{i}")
        fut.result()
        chained = (time.perf_counter() - t0) / NOOP_TASKS
    finally:
        client.close()
        cluster.close()
    return [{"measure": "noop", "mode": "independent", "workers": 2, "tasks": NOOP_TASKS,
             "ms_per_task": round(1000 * independent, 2)},
            {"measure": "noop", "mode": "chain", "workers": 2, "tasks": NOOP_TASKS,
             "ms_per_task": round(1000 * chained, 2)}]


def _linearize_whole(data: str, out: str, workers: int = 1) -> float:
    import dataclasses

    from core.capture import load_capture
    from stages import linearize

    t0 = time.perf_counter()
    linearize.run(dataclasses.replace(linearize.PRESETS["fast"], workers=workers),
                  load_capture(data), Path(out), force=True)
    return time.perf_counter() - t0


def _linearize_one_view(files: list[str], out: str) -> float:
    from core.linear import write_linear
    from stages import linearize

    t0 = time.perf_counter()
    image = linearize.linearize_view([Path(f) for f in files], linearize.PRESETS["fast"])
    write_linear(Path(out), image, linearize.PRESETS["fast"].compression)
    return time.perf_counter() - t0


def _split(root: Path) -> list[dict]:
    from pipeline.batch import cluster_client
    from core.capture import load_capture

    views = tuple(f"v{i:02d}" for i in range(12))
    data = posed_subset("default", views, root / "captures" / "default_12")
    capture = load_capture(data)
    client, cluster = cluster_client(None, 2)
    rows = []
    try:
        # Each worker imports the stage once before the timings.
        client.gather([client.submit(_linearize_whole, str(data), str(root / f"warm{i}"),
                                     key=f"warm-{i}", workers=[w])
                       for i, w in enumerate(client.scheduler_info()["workers"])])
        t0 = time.perf_counter()
        task_s = client.submit(_linearize_whole, str(data), str(root / "whole"),
                               key="whole").result()
        whole = time.perf_counter() - t0
        split_dir = root / "split"
        split_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        per_view = client.gather([
            client.submit(_linearize_one_view, [str(f) for f in v.files],
                          str(split_dir / f"{v.name}.exr"), key=f"view-{v.name}")
            for v in capture.views])
        split = time.perf_counter() - t0
    finally:
        client.close()
        cluster.close()
    # The stage's own pool of 2 processes (what `python -m pipeline run` does), no Dask.
    _linearize_whole(str(data), str(root / "pool"), workers=2)
    t0 = time.perf_counter()
    pool_s = _linearize_whole(str(data), str(root / "pool"), workers=2)
    pool = {"measure": "split", "mode": "linearize, its own 2 processes (run)",
            "workers": "-", "tasks": "-", "views": len(views),
            "wall_s": round(time.perf_counter() - t0, 2), "in_task_s": round(pool_s, 2)}
    rows.append({"measure": "split", "mode": "linearize, one task", "workers": 2, "tasks": 1,
                 "views": len(views), "wall_s": round(whole, 2), "in_task_s": round(task_s, 2)})
    rows.append({"measure": "split", "mode": "linearize, a task per view", "workers": 2,
                 "tasks": len(per_view), "views": len(views), "wall_s": round(split, 2),
                 "in_task_s": round(sum(per_view), 2)})
    rows.append(pool)
    rows.extend(_gather_parts(data, root / "whole"))
    return rows


def _gather_parts(data: Path, out: Path) -> list[dict]:
    """gather's scene construction against one view's trace, in this process."""
    from core.camera import load_cameras
    from core.capture import load_capture
    from core.raycast import load_scene
    from stages.gather import Conf, match_views, trace_view

    capture = load_capture(data)
    t0 = time.perf_counter()
    scene = load_scene(capture.mesh, capture.context)
    scene_s = time.perf_counter() - t0
    pairs, _ = match_views(capture, load_cameras(data / "cameras.json"))
    t0 = time.perf_counter()
    for _, cam in pairs:
        trace_view(cam, scene, Conf())
    trace_s = (time.perf_counter() - t0) / len(pairs)
    return [{"measure": "split", "mode": "gather: scene build (per task)", "workers": "-",
             "views": len(pairs), "wall_s": round(scene_s, 3)},
            {"measure": "split", "mode": "gather: one view's trace", "workers": "-",
             "views": len(pairs), "wall_s": round(trace_s, 3)}]


def run(quick: bool = False) -> list[dict]:
    root = OUT
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    catalog, captures = _catalog(root, 4 if quick else len(SUBSETS))
    rows = _throughput(root, catalog, captures)
    rows += _noop_overhead()
    rows += _split(root)
    return rows


if __name__ == "__main__":
    import sys

    from bench.__main__ import print_table

    print_table("batch", run(quick="--quick" in sys.argv))
