"""`python -m pipeline batch` on Dask distributed (pipeline/batch.py, pipeline/library.py).

One batch of five captures on a LocalCluster of 2 workers, shared by the tests (module
fixture): three fixture captures with their true poses (few_views, and three views each of
default and glossy_known, at cheap settings), few_views without poses (COLMAP refuses its
three photos: a StageError in pose) and a capture whose capture.toml is not TOML. During the
batch the test kills, by its process id, a worker that is running an estimate task. The
three good captures are also run one after another with `run_pipeline` (the sequential
reference), and the batch is started again on the same library.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.batch import read_catalog, run_batch
from core.errors import CaptureError
from core.files import read_exr
from pipeline.run import STAGES, Options, parse_sets, run_pipeline

TESTS = Path(__file__).resolve().parent
CAPTURES = TESTS.parent / "fixtures" / "captures"
TRUTH = TESTS.parent / "fixtures" / "truth"

SUBSETS = {"few_views": ("few_views", ("v00", "v01", "v02")),
           "default3": ("default", ("v00", "v04", "v08")),
           "glossy3": ("glossy_known", ("v00", "v04", "v08"))}
"""The good captures: name -> (fixture, views), each with the truth's poses (no COLMAP)."""
PRESET = "fast"
SETS = ["gather.stride=3", "estimate.max_fit_samples=1000", "estimate.map_height=32",
        "estimate.render_lobe=[2,4]", "estimate.forward.max_lights=16"]
"""Cheap settings (those of test_run's end-to-end test): the comparison is of the batch
against sequential runs, not of the results against the truth."""
TOL = {
    # Waiting for a batch of five small captures on 2 shared cores; a generous bound only
    # so that a hung scheduler fails the test instead of the suite.
    "batch_s": 600,
    "poll_s": 0.02,
}


def _posed_subset(name: str, fixture: str, views: tuple[str, ...], root: Path) -> Path:
    from fixtures.posed import posed_views

    return posed_views(fixture, views, root / name)


def _catalog(root: Path) -> Path:
    sets = ", ".join(json.dumps(s) for s in SETS)
    lines = [f'[defaults]\npreset = "{PRESET}"\nexport = false\nset = [{sets}]\n']
    for name in (*SUBSETS, "unposed", "broken"):
        lines.append(f'[[capture]]\npath = "captures/{name}"\n')
    path = root / "catalog.toml"
    path.write_text("\n".join(lines))
    return path


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _results(out: Path) -> dict[str, object]:
    """Every result of a run directory that does not hold a time: the CAPTURE.md JSON files,
    every EXR's pixels and channels, every npz array."""
    found: dict[str, object] = {}
    for name in ("material.json", "lighting.json", "cameras.json"):
        found[name] = json.loads((out / name).read_text())
    for p in sorted(out.rglob("*.exr")):
        image, channels, _ = read_exr(p)
        found[str(p.relative_to(out))] = (channels, image)
    for p in sorted(out.rglob("*.npz")):
        with np.load(p) as z:
            found[str(p.relative_to(out))] = {k: z[k] for k in z.files}
    return found


def _same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        nan = a.dtype.kind in "fc"
        return (isinstance(b, np.ndarray) and a.dtype == b.dtype
                and np.array_equal(a, b, equal_nan=nan))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_same, a, b))
    return a == b


def test_same_detects_a_difference():
    """The comparison helper fails on a changed pixel, a changed key and a NaN moved."""
    x = {"a": ([1, 2], np.zeros((2, 2), np.float32))}
    y = {"a": ([1, 2], np.zeros((2, 2), np.float32))}
    assert _same(x, y)
    y["a"][1][0, 1] = 1e-7
    assert not _same(x, y)
    assert not _same({"a": 1}, {"b": 1})
    assert not _same(np.array([np.nan, 1.0]), np.array([1.0, np.nan]))


def _kill_a_worker_during_estimate(client, library: Path, done: threading.Event) -> dict:
    """Wait for a worker to run the estimate task of a good capture whose gather is done
    and whose estimate record is not written yet, then SIGKILL that worker's process.
    Returns what was killed, for the assertions."""
    deadline = time.monotonic() + TOL["batch_s"]
    while time.monotonic() < deadline and not done.is_set():
        for addr, keys in client.processing().items():
            for key in keys:
                name, _, rest = str(key).partition("-estimate-")
                out = library / name
                # A good capture's estimate at work: gather's record there, estimate's not yet.
                if (rest and name in SUBSETS and (out / "gather" / "gather.json").exists()
                        and not (out / "estimate" / "estimate.json").exists()):
                    pid = client.run(os.getpid, workers=[addr])[addr]
                    os.kill(pid, signal.SIGKILL)
                    return {"capture": name, "key": key, "pid": pid, "worker": addr}
        time.sleep(TOL["poll_s"])
    raise AssertionError("no estimate task was seen running: the worker could not be killed")


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    from pipeline.batch import cluster_client

    root = tmp_path_factory.mktemp("batch")
    captures = root / "captures"
    for name, (fixture, views) in SUBSETS.items():
        _posed_subset(name, fixture, views, captures)
    shutil.copytree(CAPTURES / "few_views", captures / "unposed")
    (captures / "broken").mkdir()
    (captures / "broken" / "capture.toml").write_text("[object\n")
    catalog = _catalog(root)
    inputs = _tree(captures)

    # The sequential reference: `run` on each good capture, with the options a user gives it.
    for name in SUBSETS:
        run_pipeline(captures / name, root / "sequential" / name,
                     Options(preset=PRESET, flags=parse_sets(SETS)), export=False, report=False)

    library = root / "library"
    client, cluster = cluster_client(None, 2)
    try:
        pids = set(client.run(os.getpid).values())
        outcome: dict = {}
        done = threading.Event()

        def work():
            try:
                # Through the scheduler's address, as `--scheduler ADDRESS` does.
                outcome["first"] = run_batch(catalog, library, scheduler=cluster.scheduler_address)
            except BaseException as exc:  # surfaced in the main thread below
                outcome["error"] = exc
            finally:
                done.set()

        thread = threading.Thread(target=work)
        thread.start()
        try:
            killed = _kill_a_worker_during_estimate(client, library, done)
        finally:
            thread.join(TOL["batch_s"])
        assert not thread.is_alive(), "the batch did not finish"
        if "error" in outcome:
            raise outcome["error"]
        first = outcome["first"]
        first_runs = {name: json.loads((library / name / "run.json").read_text())
                      for name in (*SUBSETS, "unposed")}
        client.wait_for_workers(2, timeout=TOL["batch_s"])
        after = set(client.run(os.getpid).values())
        second = run_batch(catalog, library, client=client)
    finally:
        client.close()
        cluster.close()
    return {"root": root, "catalog": catalog, "library": library, "first": first,
            "first_runs": first_runs,
            "second": second, "killed": killed, "pids": pids, "after": after,
            "inputs_before": inputs, "inputs_after": _tree(captures)}


def _row(result, name):
    return next(r for r in result.rows if r["name"] == name)


def test_batch_equals_sequential_runs(batch):
    """Every good capture's results are those of `python -m pipeline run`, bit for bit,
    although a worker was killed during one of their estimates."""
    for name in SUBSETS:
        assert _row(batch["first"], name)["status"] == "complete", _row(batch["first"], name)
        ours = _results(batch["library"] / name)
        ref = _results(batch["root"] / "sequential" / name)
        assert ours.keys() == ref.keys(), name
        assert _same(ours, ref), name


def test_killed_worker_is_survived(batch):
    """The killed worker's process is gone, the engine ran its estimate task again, and its
    capture completed with every output; the cluster is back to 2 workers."""
    killed = batch["killed"]
    assert killed["pid"] in batch["pids"] and killed["pid"] not in batch["after"]
    assert len(batch["after"]) == 2, "the nanny restarts the killed worker"
    out = batch["library"] / killed["capture"]
    run = batch["first_runs"][killed["capture"]]
    assert run["status"] == "complete"
    # The killed estimate ran again to its end; the finished tasks whose results the killed
    # worker held are run again too (the engine's lineage), and their stages find their
    # records: "skipped" or "ran", either is right.
    assert run["stages"]["estimate"]["status"] == "ran"
    assert {run["stages"][s]["status"] for s in STAGES} <= {"ran", "skipped"}
    for f in ("material.json", "lighting.json", "lighting.exr", "estimate/estimate.json",
              "report.html", "thumbnail.png"):
        assert (out / f).is_file(), f


def test_failing_captures_are_reported_and_the_others_go_on(batch):
    first = batch["first"]
    unposed, broken = _row(first, "unposed"), _row(first, "broken")
    assert unposed["status"] == "failed" and broken["status"] == "failed"
    assert unposed["error"]["stage"] == "pose" and unposed["error"]["type"] == "StageError"
    assert "COLMAP registered" in unposed["error"]["message"]
    assert not unposed["error"]["internal"]
    run = batch["first_runs"]["unposed"]
    assert run["status"] == "failed" and run["errors"][0]["stage"] == "pose"
    assert set(run["stages"]) == {"linearize", "pose"}, "no stage after the refused one"
    assert (batch["library"] / "unposed" / "report.html").is_file(), "a failed run has its report"
    assert broken["error"]["stage"] == "prepare" and broken["error"]["type"] == "CaptureError"
    assert "capture.toml: not valid TOML" in broken["error"]["message"]
    assert [r["name"] for r in first.failed] == ["unposed", "broken"]
    assert not first.internal


def test_library_rows(batch):
    """library.json: one row per capture in catalog order, the material with its errors and
    flags; index.html: a row per capture with its thumbnail, status and report link."""
    library = batch["library"]
    data = json.loads((library / "library.json").read_text())
    rows = data["captures"]
    assert [r["name"] for r in rows] == [*SUBSETS, "unposed", "broken"]
    assert data["counts"] == {"complete": 3, "failed": 2, "pending": 0}
    page = (library / "index.html").read_text()
    for r in rows:
        assert r == _row(batch["second"], r["name"])
        assert f"<b>{r['name']}</b>" in page
    for name in SUBSETS:
        r = next(r for r in rows if r["name"] == name)
        material = json.loads((library / name / "material.json").read_text())
        assert r["material"]["kd"] == material["kd"]
        assert r["material"]["uncertainty"] == material["uncertainty"]
        assert r["material"]["identifiable"] == material["identifiable"]
        assert (library / r["thumbnail"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f'href="{name}/report.html"' in page and f'src="{name}/thumbnail.png"' in page
        assert r["wall_s"] is not None and r["computed_wall_s"] > 0
    assert "COLMAP registered none" in page


def test_second_batch_skips_what_is_done(batch):
    """Started again, the batch redoes no stage of a finished capture and gives the same rows."""
    for name in SUBSETS:
        run = json.loads((batch["library"] / name / "run.json").read_text())
        assert run["status"] == "complete"
        status = {s: run["stages"][s]["status"] for s in STAGES}
        # register copies given poses afresh on every run (test_run's resumed run says so);
        # gather, which reads its cameras.json, is skipped: its fingerprint is of contents.
        assert status.pop("register") in ("ran", "skipped")
        assert set(status.values()) == {"skipped"}, (name, status)
    assert [r["status"] for r in batch["second"].rows] == [r["status"] for r in batch["first"].rows]


def test_inputs_unchanged(batch):
    assert batch["inputs_after"] == batch["inputs_before"]
    assert not list(batch["root"].glob("captures/*/runs")), "nothing written inside a capture"


# ---------------------------------------------------------------------------
# The catalog and the command line (no cluster: the catalog is read before one starts)


def test_csv_catalog_equals_toml(tmp_path):
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    (tmp_path / "c.toml").write_text('[defaults]\npreset = "fast"\n[[capture]]\npath = "a"\n'
                                     '[[capture]]\npath = "b"\nname = "bee"\nexport = false\n'
                                     'set = ["gather.stride=3", "estimate.map_height=32"]\n')
    (tmp_path / "c.csv").write_text("path,name,preset,set,export\na,,fast,,\n"
                                    "b,bee,fast,gather.stride=3; estimate.map_height=32,false\n")
    toml = [dataclasses.replace(e, where="") for e in read_catalog(tmp_path / "c.toml")]
    assert toml == [dataclasses.replace(e, where="") for e in read_catalog(tmp_path / "c.csv")]
    assert toml[1].name == "bee" and toml[1].data == (tmp_path / "b").resolve()
    assert toml[1].options().flags["gather"] == {"stride": 3}
    assert toml[1].options().flags["linearize"] == {"workers": 1}


@pytest.mark.parametrize("text,suffix,match", [
    (None, ".toml", r"c\.toml: catalog not found; give a \.toml or \.csv"),
    ("[[capture]\n", ".toml", r"c\.toml: not valid TOML"),
    ("", ".toml", r"the catalog lists no capture"),
    ('[[capture]]\npath = "nowhere"\n', ".toml", r"#1: capture directory .*nowhere does not exist"),
    ('[[capture]]\npath = "a"\nspeed = 3\n', ".toml", r"#1: unknown key\(s\) speed"),
    ('[[capture]]\npath = "a"\n[[capture]]\npath = "a"\n', ".toml", r"#2: name 'a' is also"),
    ('[[capture]]\npath = "a"\nset = ["gather"]\n', ".toml", r"#1: --set 'gather': expected"),
    ('[[capture]]\npath = "a"\nname = "index.html"\n', ".toml", r"a file of the library itself"),
    ('[[capture]]\npath = "a"\nname = "../x"\n', ".toml", r"name '../x': a run directory's"),
    ("name\nx\n", ".csv", r"c\.csv: the first row must name the columns, among them `path`"),
    ("path\nnowhere\n", ".csv", r"c\.csv line 2: capture directory .*nowhere does not exist"),
    ("path,export\na,maybe\n", ".csv", r"line 2: export = 'maybe': write true or false"),
])
def test_bad_catalog_is_a_clear_error(tmp_path, text, suffix, match):
    (tmp_path / "a").mkdir()
    path = tmp_path / f"c{suffix}"
    if text is not None:
        path.write_text(text)
    with pytest.raises(CaptureError, match=match):
        read_catalog(path)


def test_cli_bad_catalog_exit_2(tmp_path, capsys):
    from pipeline.__main__ import main

    (tmp_path / "c.toml").write_text('[[capture]]\npath = "missing"\n')
    assert main(["batch", str(tmp_path / "c.toml"), "--out", str(tmp_path / "lib")]) == 2
    err = capsys.readouterr().err
    assert "c.toml [[capture]] #1: capture directory" in err and "Traceback" not in err
    (tmp_path / "missing").mkdir()
    assert main(["batch", str(tmp_path / "c.toml"), "--out", str(tmp_path / "lib"),
                 "--workers", "0"]) == 2
    assert "--workers 0: give at least 1" in capsys.readouterr().err
    assert main(["batch", str(tmp_path / "none.csv"), "--out", str(tmp_path / "lib")]) == 2
    assert "none.csv: catalog not found" in capsys.readouterr().err
    assert not (tmp_path / "lib").exists(), "nothing written for a bad catalog"


def test_cli_failed_capture_exit_2(tmp_path, capsys):
    """A batch whose only capture fails exits 2 naming it, with the library written."""
    from pipeline.__main__ import main

    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "capture.toml").write_text("[object\n")
    (tmp_path / "c.csv").write_text("path\nbroken\n")
    assert main(["batch", str(tmp_path / "c.csv"), "--out", str(tmp_path / "lib"), "--workers", "1",
                 "-q"]) == 2
    captured = capsys.readouterr()
    assert "error: 1 capture(s) failed: broken" in captured.err and "Traceback" not in captured.err
    assert "0 of 1 complete" in captured.out
    rows = json.loads((tmp_path / "lib" / "library.json").read_text())["captures"]
    assert rows[0]["status"] == "failed"
