"""Run orchestration with small fake stages (the DESIGN.md interface, injected into
sys.modules): skipping, --force, option layers, run.json, peak memory, a run killed
with SIGKILL at every stage and resumed, and nothing written outside OUT."""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from pipeline import run as run_mod
from core.errors import CaptureError, StageError
from core.files import atomic_path
from pipeline.run import (
    STAGES, Measure, Options, check_options, dependency_versions, parse_sets, parse_value, run_pipeline,
    run_single_stage,
)
from core.stage import StageResult, fingerprint, up_to_date, write_record

TOL = {
    # A 256 MiB array written in full is resident: the stage's peak is at least its
    # size above the starting RSS, less nothing, plus at most interpreter noise.
    "peak_alloc_mb": 256.0,
    "peak_noise_mb": 64.0,
    # Polling interval and patience of the SIGKILL test (each fake stage sleeps 0.25 s).
    "poll_s": 0.01,
    "wait_s": 60.0,
}

TESTS = Path(__file__).resolve().parent


# ---------------------------------------------------------------------------
# Fake stages: each reads the previous stage's number, writes conf.gain * x + passes


def make_stage(name: str, prev: str | None, delay: float = 0.0) -> types.ModuleType:
    """A stage module with the DESIGN.md interface whose output is a number in
    OUT/<name>/<name>.txt: (previous number, or the photo count) * gain + passes."""

    @dataclass(frozen=True)
    class Conf:
        gain: float = 1.0
        """Multiplies the previous stage's number."""
        passes: int = 1
        """Added after the gain."""
        mode: Literal["ok", "warn", "user_error", "stage_error", "bug", "interrupt"] = "ok"
        """What the fake stage does besides its sum."""
        tags: tuple[str, ...] = ()
        """Free labels, to test list options."""

    def run(conf: Conf, capture, out_dir: Path, force: bool = False) -> StageResult:
        out_dir = Path(out_dir)
        inputs = [out_dir / prev / f"{prev}.txt"] if prev else [f for v in capture.views for f in v.files]
        if prev and not inputs[0].is_file():
            raise CaptureError(f"{inputs[0]}: missing; run the {prev} stage first")
        record = out_dir / name / f"{name}.json"
        fp = fingerprint(conf, inputs)
        if not force and (done := up_to_date(record, fp, out_dir)) is not None:
            return done
        (out_dir / name).mkdir(parents=True, exist_ok=True)
        with open(out_dir / "calls.log", "a") as f:
            f.write(name + "\n")
        if conf.mode == "user_error":
            raise CaptureError(f"{capture.root / 'capture.toml'}: fake user error in {name}")
        if conf.mode == "stage_error":
            raise StageError(f"{name}: residual 3.2 px exceeds 1 px")
        if conf.mode == "bug":
            raise RuntimeError(f"fake bug in {name}")
        if conf.mode == "interrupt":
            raise KeyboardInterrupt
        x = float(inputs[0].read_text()) if prev else float(len(capture.views))
        value = x * conf.gain + conf.passes
        if delay:
            (out_dir / f"{name}.started").write_text("")
            time.sleep(delay)
        with atomic_path(out_dir / name / f"{name}.txt") as tmp:
            tmp.write_text(repr(value))
        result = StageResult(name, outputs={"value": f"{name}/{name}.txt"}, counts={"value": value},
                             metrics={"x": x},
                             warnings=[f"{name} warns <b>{conf.tags}</b>"] if conf.mode == "warn" else [])
        write_record(record, fp, result)
        return result

    module = types.ModuleType(f"stages.{name}")
    module.Conf, module.run = Conf, run
    module.PRESETS = {"default": Conf(), "fast": Conf(passes=2)} if name != "pose" else {"default": Conf()}
    return module


def install_fake_stages(modules_dict: dict, delay: float = 0.0) -> None:
    """Put fake stages into `modules_dict` (sys.modules, or monkeypatch.setitem's target)."""
    for i, name in enumerate(STAGES):
        modules_dict[f"stages.{name}"] = make_stage(name, STAGES[i - 1] if i else None, delay)


@pytest.fixture
def fake_stages(monkeypatch):
    for i, name in enumerate(STAGES):
        monkeypatch.setitem(sys.modules, f"stages.{name}", make_stage(name, STAGES[i - 1] if i else None))


# A tetrahedron, wound outward: the smallest mesh that input validation accepts.
TETRAHEDRON_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
    "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")


def make_capture(root: Path, toml: str = "", photos=("photos/a.dng", "photos/b.dng")) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "capture.toml").write_text(toml)
    (root / "object.ply").write_text(TETRAHEDRON_PLY)
    for p in photos:
        (root / p).parent.mkdir(parents=True, exist_ok=True)
        (root / p).write_bytes(b"raw " + p.encode())
    return root


def calls(out: Path) -> list[str]:
    p = out / "calls.log"
    return p.read_text().split() if p.is_file() else []


def expected_values(n_photos: int, confs: dict[str, tuple[float, int]] | None = None) -> dict[str, float]:
    """The chain's numbers computed directly (the fake stages' arithmetic, by hand)."""
    x, out = float(n_photos), {}
    for name in STAGES:
        gain, passes = (confs or {}).get(name, (1.0, 1))
        x = x * gain + passes
        out[name] = x
    return out


def values(out: Path) -> dict[str, float]:
    return {n: float((out / n / f"{n}.txt").read_text()) for n in STAGES}


# ---------------------------------------------------------------------------
# Tests


def test_run_then_skip_then_force(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    first = run_pipeline(data, out, report=False)
    assert calls(out) == list(STAGES)
    assert values(out) == expected_values(2)
    assert first["status"] == "complete" and all(first["stages"][s]["status"] == "ran" for s in STAGES)
    second = run_pipeline(data, out, report=False)
    assert calls(out) == list(STAGES), "an unchanged run must recompute nothing"
    assert all(second["stages"][s]["status"] == "skipped" for s in STAGES)
    # What a skipped stage cost when it ran is kept beside its (near zero) skip time.
    assert all("wall_s" in second["stages"][s]["computed"] for s in STAGES)
    run_pipeline(data, out, force=True, report=False)
    assert calls(out) == list(STAGES) * 2


def test_changed_option_reruns_downstream_only(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    run_pipeline(data, out, report=False)
    run_pipeline(data, out, Options(flags={"gather": {"gain": 3.0}}), report=False)
    assert calls(out)[len(STAGES):] == ["gather", "estimate"]
    assert values(out) == expected_values(2, {"gather": (3.0, 1)})


def test_changed_photo_reruns_everything(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    run_pipeline(data, out, report=False)
    (data / "photos" / "c.dng").write_bytes(b"raw c")
    run_pipeline(data, out, report=False)
    assert calls(out) == list(STAGES) * 2
    assert values(out) == expected_values(3)


def test_option_layers(tmp_path, fake_stages):
    """capture.toml < preset < flag, each key separately."""
    toml = "[stages.gather]\ngain = 2\npasses = 5\ntags = ['from-toml']\n[stages.estimate]\ngain = 0.5\n"
    data, out = make_capture(tmp_path / "cap", toml), tmp_path / "out"
    opts = Options(preset="fast", flags=parse_sets(["gather.gain=4", "estimate.tags=['x', 'y']"]))
    run = run_pipeline(data, out, opts, report=False)
    conf = {s: run["config"]["stages"][s]["conf"] for s in STAGES}
    assert conf["gather"] == {"gain": 4.0, "passes": 2, "mode": "ok", "tags": ["from-toml"]}
    assert conf["estimate"] == {"gain": 0.5, "passes": 2, "mode": "ok", "tags": ["x", "y"]}
    assert conf["pose"]["passes"] == 1  # pose has no "fast" preset: defaults
    sources = run["config"]["stages"]["gather"]["sources"]
    assert sources["gain"] == "--set gather" and sources["passes"] == "preset 'fast'"
    assert sources["tags"].endswith("[stages.gather]")
    confs = {"gather": (4.0, 2), "estimate": (0.5, 2), "linearize": (1.0, 2), "register": (1.0, 2)}
    assert values(out) == expected_values(2, confs)


@pytest.mark.parametrize("toml,flags,preset,match", [
    ("[stages.gather]\ngian = 2\n", [], None,
     r"capture.toml \[stages.gather\]: unknown option\(s\) gian; valid options are gain"),
    ("[stages.gather]\npasses = 2.5\n", [], None, r"\[stages.gather\].passes: expected an integer, got 2.5"),
    ("[stages.gatherer]\ngain = 2\n", [], None, r"\[stages.gatherer\]: unknown stage 'gatherer'"),
    ("[stages]\ngather = 3\n", [], None, r"\[stages.gather\]: expected a table"),
    ("", ["gather.gain=lots"], None, r"--set gather.gain: expected a number, got 'lots'"),
    ("", ["gather.mode=fast"], None, r"--set gather.mode: 'fast' is not one of 'ok', 'warn'"),
    ("", ["gather.passes=true"], None, r"--set gather.passes: expected an integer, got True"),
    ("", ["gather.tags=3"], None, r"--set gather.tags: expected a list"),
    ("", [], "fastest", r"--preset 'fastest': no stage defines it; presets are default, fast"),
])
def test_bad_options_name_the_key(tmp_path, fake_stages, toml, flags, preset, match):
    data, out = make_capture(tmp_path / "cap", toml), tmp_path / "out"
    with pytest.raises(CaptureError, match=match):
        run_pipeline(data, out, Options(preset=preset, flags=parse_sets(flags)), report=False)
    assert calls(out) == [], "options are checked before the first stage runs"


def test_parse_sets_and_values():
    assert parse_value("1e5") == 100000.0 and parse_value("true") is True and parse_value("[1, 2]") == [1, 2]
    assert parse_value("AHD") == "AHD" and parse_value('"quoted"') == "quoted"
    assert parse_sets(["estimate.a.b=2", "gather.x=y"]) == {"estimate": {"a": {"b": 2}}, "gather": {"x": "y"}}
    for bad, match in (("gather", "expected <stage>.<option>=<value>"), ("gatherx.a=1", "unknown stage"),
                       ("gather.=1", "expected <stage>")):
        with pytest.raises(CaptureError, match=match):
            parse_sets([bad])


@dataclass(frozen=True)
class Inner:
    n: int = 1
    """a count"""


@dataclass(frozen=True)
class C:
    budget: int = 10
    """samples"""
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """a point"""
    maybe: float | None = None
    """optional"""
    inner: Inner = dataclasses.field(default_factory=Inner)
    """nested"""


def test_check_options_types():
    out = check_options(C, {"budget": 1e5, "xyz": [1, 2, 3], "maybe": None, "inner": {"n": 3}}, "w")
    assert out == {"budget": 100000, "xyz": (1.0, 2.0, 3.0), "maybe": None, "inner": {"n": 3}}
    assert type(out["budget"]) is int
    for data, match in (({"budget": 1.5}, "w.budget: expected an integer"),
                        ({"xyz": [1, 2]}, "expected 3 values"),
                        ({"inner": {"m": 1}}, r"w.inner: unknown option\(s\) m"),
                        ({"maybe": "x"}, "expected a number")):
        with pytest.raises(CaptureError, match=match):
            check_options(C, data, "w")
    # Nested tables merge per key across layers.
    assert run_mod._build(C, C(), {"inner": {"n": 5}}).inner.n == 5


def test_run_json_contents(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    run_pipeline(data, out, Options(flags={"register": {"mode": "warn", "tags": ["t"]}}), report=False)
    run = json.loads((out / "run.json").read_text())
    for s in STAGES:
        entry = run["stages"][s]
        assert entry["wall_s"] >= 0 and entry["peak_rss_mb"] > 0 and entry["peak_method"]
        assert entry["counts"]["value"] == expected_values(2)[s]
    assert run["warnings"] == ["register: register warns <b>('t',)</b>"]
    assert run["errors"] == [] and run["status"] == "complete" and run["finished"]
    assert run["config"]["capture"]["material"]["model"] == "auto"
    # Versions are those importlib.metadata reports, for the direct dependencies at least.
    for dist in ("numpy", "scipy", "tqdm", "matplotlib", "OpenImageIO"):
        assert run["versions"][importlib.metadata.distribution(dist).metadata["Name"]] == \
            importlib.metadata.version(dist)
    assert run["versions"]["python"] == ".".join(map(str, sys.version_info[:3]))


def test_dependency_versions_transitive():
    versions = dependency_versions()
    # matplotlib depends on pyparsing (its own requirement, not ours): reached transitively.
    assert versions.get("pyparsing") == importlib.metadata.version("pyparsing")


def test_failed_stage_is_recorded(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    with pytest.raises(StageError, match="residual 3.2 px"):
        run_pipeline(data, out, Options(flags={"gather": {"mode": "stage_error"}}))
    assert "gather: residual 3.2 px exceeds 1 px" in (out / "report.html").read_text(), "a failed run is reported"
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "failed" and run["stages"]["gather"]["status"] == "failed"
    assert run["errors"] == [{"stage": "gather", "type": "StageError",
                              "message": "gather: residual 3.2 px exceeds 1 px", "internal": False}]
    assert "estimate" not in run["stages"]
    with pytest.raises(RuntimeError):
        run_pipeline(data, out, Options(flags={"gather": {"mode": "bug"}}), report=False)
    run = json.loads((out / "run.json").read_text())
    assert run["errors"][0]["internal"] and "RuntimeError: fake bug" in "".join(run["errors"][0]["traceback"])


def test_single_stage_uses_previous_outputs(tmp_path, fake_stages):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    with pytest.raises(CaptureError, match="run the register stage first"):
        run_single_stage("gather", data, out)
    run_pipeline(data, out, report=False)
    run = run_single_stage("gather", data, out, Options(flags={"gather": {"gain": 2.0}}))
    assert calls(out)[len(STAGES):] == ["gather"]
    assert run["stages"]["gather"]["status"] == "ran" and run["stages"]["pose"]["status"] == "ran"
    assert run["config"]["stages"]["gather"]["conf"]["gain"] == 2.0
    # estimate now lags behind its input: the single-stage run says so by status.
    assert run["status"] == "partial"
    run = run_single_stage("estimate", data, out)
    assert values(out)["estimate"] == expected_values(2, {"gather": (2.0, 1)})["estimate"]


def test_missing_stage_is_a_clear_error(tmp_path, monkeypatch, fake_stages):
    monkeypatch.setitem(sys.modules, "stages.gather", None)  # import of stages.gather now fails
    with pytest.raises(run_mod.StageMissing, match="stages/gather.py is missing"):
        run_pipeline(make_capture(tmp_path / "cap"), tmp_path / "out", report=False)
    monkeypatch.setitem(sys.modules, "stages.gather", types.ModuleType("stages.gather"))
    with pytest.raises(run_mod.StageMissing, match="lacks Conf, PRESETS, run"):
        run_mod.stage_module("gather")


def test_measure_peak_memory():
    """The peak of a block that fills a 256 MiB array is its size above the start
    (reference: the array's nbytes); a later block that allocates nothing reports no
    such peak, which shows that the high-water mark was reset between blocks."""
    with Measure() as big:
        a = np.ones(int(TOL["peak_alloc_mb"] * 2**20 / 8))
        nbytes = a.nbytes
        del a
    with Measure() as small:
        b = np.ones(1000)
        del b
    assert big.peak_method.startswith("VmHWM"), "this Linux allows the clear_refs reset"
    grew = big.peak_rss_mb - big.start_rss_mb
    assert nbytes / 2**20 <= grew + 1 < nbytes / 2**20 + TOL["peak_noise_mb"]
    assert small.peak_rss_mb - small.start_rss_mb < TOL["peak_noise_mb"]


def test_calibrations_run_into_out_calib(tmp_path, fake_stages, monkeypatch):
    data = make_capture(tmp_path / "cap")
    for folder in ("charuco", "colorchecker", "flatfield", "probe"):
        (data / "calib" / folder).mkdir(parents=True)
        (data / "calib" / folder / "x.dng").write_bytes(b"raw")
    seen = []

    def calibrate(input_dir, out_path, linearize_conf=None):
        seen.append((Path(input_dir).name, Path(out_path).relative_to(out), linearize_conf.gain))
        Path(out_path).write_text("{}")
        return {"rms_px": 0.3} if Path(input_dir).name == "charuco" else {"delta_e2000": [1.0, 3.0]}

    monkeypatch.setattr(run_mod, "calib_module", lambda kind: types.SimpleNamespace(calibrate=calibrate))
    out = tmp_path / "out"
    run = run_pipeline(data, out, Options(flags={"linearize": {"gain": 2.0}}), report=False)
    # colour and flat field come before the probe, whose photos are linearized with them.
    assert seen == [("charuco", Path("calib/intrinsics.json"), 2.0), ("colorchecker", Path("calib/colour.json"), 2.0),
                    ("flatfield", Path("calib/flatfield.exr"), 2.0), ("probe", Path("calib/probe.exr"), 2.0)]
    metrics = run["stages"]["calib"]["metrics"]
    assert metrics["intrinsics.rms_px"] == 0.3 and metrics["colour.delta_e2000_mean"] == 2.0
    assert metrics["colour.delta_e2000_max"] == 3.0
    run = run_pipeline(data, out, Options(flags={"linearize": {"gain": 2.0}}), report=False)
    assert len(seen) == 4 and run["stages"]["calib"]["status"] == "skipped"
    (data / "calib" / "probe" / "y.dng").write_bytes(b"raw 2")
    run_pipeline(data, out, Options(flags={"linearize": {"gain": 2.0}}), report=False)
    assert len(seen) == 8, "a changed calibration folder redoes the calibrations"


def _tree(root: Path, skip: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_mtime_ns, p.stat().st_size)
            for p in root.rglob("*") if skip not in (p, *p.parents)}


def test_nothing_written_outside_out(tmp_path, fake_stages, monkeypatch):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    monkeypatch.chdir(tmp_path)
    before = _tree(tmp_path, out)
    run_pipeline(data, out, Options(flags={"gather": {"mode": "warn"}}))
    assert _tree(tmp_path, out) == before
    assert (out / "report.html").is_file() and (out / "run.json").is_file()
    assert not [p for p in out.rglob(".*") if p.is_file()], "no temporary file left behind"


def test_second_run_on_the_same_out_is_refused(tmp_path, fake_stages):
    import fcntl

    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a concurrent run holds it
        with pytest.raises(CaptureError, match="another pipeline run is writing this run directory"):
            run_pipeline(data, out, report=False)
        with pytest.raises(CaptureError, match="another pipeline run"):
            run_single_stage("linearize", data, out)
        assert calls(out) == []
    finally:
        os.close(fd)
    run_pipeline(data, out, report=False)  # released: the run goes ahead
    assert calls(out) == list(STAGES)


def test_out_inside_data_is_refused(tmp_path, fake_stages):
    data = make_capture(tmp_path / "cap")
    with pytest.raises(CaptureError, match="lies inside the capture"):
        run_pipeline(data, data / "runs" / "x", report=False)


DRIVER = textwrap.dedent("""\
    import sys
    sys.path.insert(0, {tests!r})
    import test_run
    test_run.install_fake_stages(sys.modules, delay={delay})
    from pipeline.__main__ import main
    sys.exit(main(sys.argv[1:]))
""")


def _driver(tmp_path: Path, delay: float) -> Path:
    path = tmp_path / "driver.py"
    path.write_text(DRIVER.format(tests=str(TESTS), delay=delay))
    return path


def test_sigkill_at_every_stage_then_resume(tmp_path):
    """Kill a real `python -m pipeline run` process (fake stages, each sleeping in the
    middle of its work) with SIGKILL while each stage runs, then run it again: it
    completes, recomputes only from the interrupted stage on, and its numbers are
    those of an uninterrupted run."""
    data = make_capture(tmp_path / "cap")
    driver = _driver(tmp_path, delay=0.25)
    for k, stage in enumerate(STAGES):
        out = tmp_path / f"out{k}"
        cmd = [sys.executable, str(driver), "run", str(data), "--out", str(out), "--no-report", "-q"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + TOL["wait_s"]
        while not (out / f"{stage}.started").exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the run never reached " + stage
            time.sleep(TOL["poll_s"])
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        assert not (out / stage / f"{stage}.txt").exists(), "killed mid-stage: no finished-looking output"
        assert calls(out) == list(STAGES[: k + 1])
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=TOL["wait_s"])
        assert done.returncode == 0, done.stderr
        assert calls(out) == list(STAGES[: k + 1]) + list(STAGES[k:])
        assert values(out) == expected_values(2)
        run = json.loads((out / "run.json").read_text())
        assert run["status"] == "complete"
        assert [run["stages"][s]["status"] for s in STAGES] == ["skipped"] * k + ["ran"] * (len(STAGES) - k)


# ---------------------------------------------------------------------------
# The real stages on the committed default fixture

FIXTURE = TESTS.parent / "fixtures" / "captures" / "default"
TRUTH = TESTS.parent / "fixtures" / "truth" / "default.json"
E2E_VIEWS = ("v00", "v04", "v08")
# Cheap settings (measured: the whole run takes ~15 s on one core here, estimate ~9 s of it).
E2E_FLAGS = ["--preset", "fast", "--set", "gather.stride=3", "--set", "estimate.max_fit_samples=1000",
             "--set", "estimate.map_height=32", "--set", "estimate.render_lobe=[2,4]",
             "--set", "estimate.forward.max_lights=16"]
E2E_TOL = {
    # kd relative error against the generator's truth: measured 1.2-1.4% with these
    # settings (3 views, every 3rd pixel, fast forward model); the margin covers
    # stage tuning that moves the fit without being wrong.
    "kd_rel": 0.04,
    # roughness: measured 7% low with the cheap lobe quadrature.
    "roughness_rel": 0.15,
}


def _subset_capture(root: Path) -> Path:
    """Three views of the default fixture with their true poses ([poses] path), so that
    the test exercises every stage's files without COLMAP's cost."""
    import shutil

    from fixtures.posed import give_poses

    root.mkdir(parents=True)
    for name in ("object.ply", "context", "lighting"):
        src = FIXTURE / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, root / name)
    (root / "photos").mkdir()
    for v in E2E_VIEWS:
        shutil.copy(FIXTURE / "photos" / f"{v}.dng", root / "photos" / f"{v}.dng")
    truth = json.loads(TRUTH.read_text())
    cams = [c for c in truth["cameras"] if Path(c["photo"]).stem in E2E_VIEWS]
    (root / "capture.toml").write_text((FIXTURE / "capture.toml").read_text())
    return give_poses(root, cams)


@pytest.mark.slow
def test_real_stages_killed_during_estimate_then_resumed(tmp_path):
    """`python -m pipeline run` on the default fixture (real stages), SIGKILLed while
    estimate runs, then run again: it completes without redoing the finished stages,
    nothing is written outside OUT, and kd matches the fixture's truth."""
    data, out = _subset_capture(tmp_path / "cap"), tmp_path / "out"
    before = _tree(tmp_path, out)
    cmd = [sys.executable, "-m", "pipeline", "run", str(data), "--out", str(out), "-q", *E2E_FLAGS]
    env = {**os.environ, "PYTHONPATH": str(TESTS.parent)}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path, env=env)
    deadline = time.monotonic() + 10 * TOL["wait_s"]
    while True:
        assert proc.poll() is None, "the run ended before estimate: " + proc.stderr.read().decode()[-3000:]
        assert time.monotonic() < deadline, "estimate never started"
        try:
            stages = json.loads((out / "run.json").read_text())["stages"]
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            stages = {}
        if stages.get("gather", {}).get("status") == "ran":
            break
        time.sleep(0.05)
    # Just after gather finished: estimate has begun (it takes over a second here even
    # at these cheap settings: loading samples, tabulating the forward model).
    time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    assert not (out / "material.json").exists() and not (out / "estimate" / "estimate.json").exists()

    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=10 * TOL["wait_s"])
    assert done.returncode == 0, done.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete"
    status = {s: run["stages"][s]["status"] for s in STAGES}
    # register copies given poses afresh on every run (milliseconds); gather, which reads
    # that cameras.json, is still skipped: its fingerprint is of contents, not times.
    assert status.pop("register") in ("ran", "skipped")
    assert status == {"linearize": "skipped", "pose": "skipped", "gather": "skipped", "estimate": "ran"}
    assert _tree(tmp_path, out) == before, "nothing written outside OUT"
    assert not [p for p in out.rglob(".*") if p.is_file()], "no temporary file left behind"
    for f in ("cameras.json", "material.json", "lighting.json", "lighting.exr", "report.html",
              *(f"linear/{v}.exr" for v in E2E_VIEWS), *(f"estimate/render/{v}.exr" for v in E2E_VIEWS)):
        assert (out / f).is_file(), f
    truth = json.loads(TRUTH.read_text())["material"]
    material = json.loads((out / "material.json").read_text())
    kd_err = np.abs(np.array(material["kd"]) / np.array(truth["kd"]) - 1)
    assert kd_err.max() < E2E_TOL["kd_rel"], kd_err
    assert abs(material["roughness"] / truth["roughness"] - 1) < E2E_TOL["roughness_rel"]
    assert "Traceback" not in done.stderr
    # `python -m pipeline score` reaches pipeline.score and agrees with the errors above.
    from pipeline.__main__ import main

    assert main(["score", str(out), str(TRUTH), "--json", str(tmp_path / "score.json")]) == 0
    scores = json.loads((tmp_path / "score.json").read_text())["material"]
    assert np.allclose(scores["kd_rel_pct_per_channel"], 100 * kd_err, rtol=1e-9)


def _relative(capture) -> str:
    return json.dumps(dataclasses.asdict(capture), default=str, sort_keys=True).replace(str(capture.root), "<root>")


def test_stage_tables_leave_the_capture_unchanged(tmp_path):
    """A capture.toml with [stages.*] tables gives the same capture as without them
    (apart from the tables), and the same errors."""
    import shutil

    from core.capture import load_capture
    from pipeline.run import load_capture_and_options

    body = ("[object]\ncontext = ['context/m.ply']\n[lighting]\nenvmap = 'lighting/env.exr'\nscale = 2.0\n"
            "[poses]\npath = 'cams.json'\n[material]\nmodel = 'lambert'\n")
    plain = make_capture(tmp_path / "plain", body, photos=("photos/a.dng", "photos/b/1.dng", "photos/b/2.dng"))
    for p in ("context/m.ply", "lighting/env.exr", "cams.json", "calib/charuco/board.toml"):
        (plain / p).parent.mkdir(parents=True, exist_ok=True)
        (plain / p).write_text("x")
    staged = tmp_path / "staged"
    shutil.copytree(plain, staged)
    (staged / "capture.toml").write_text(body + "[stages.gather]\nbudget = 5\n")
    capture, options = load_capture_and_options(staged)
    reference = load_capture(plain)
    assert options == {"gather": {"budget": 5}}
    # The two captures live in different folders: compare with each root replaced by a token.
    assert _relative(dataclasses.replace(capture, conf=dataclasses.replace(capture.conf, stages={}))) \
        == _relative(reference)
    assert len(capture.views) == 2 and capture.charuco is not None and capture.poses is not None
    for bad, match in (("[material]\nmodel = 'phong'\n", "not one of auto"),
                       ("[object]\nmesh = '../x.ply'\n", "outside the capture"),
                       ("[camera]\nmodel = 'PINHOLE'\n", "both model and params"),
                       ("[lighting]\nenvmap = 'lighting/env.exr'\nprobe = 'calib/probe'\n", "not both")):
        (staged / "capture.toml").write_text(bad + "[stages.gather]\nbudget = 5\n")
        (plain / "capture.toml").write_text(bad)
        with pytest.raises(CaptureError, match=match):
            load_capture_and_options(staged)
        with pytest.raises(CaptureError, match=match):
            load_capture(plain)


def test_fingerprint_follows_file_contents(tmp_path):
    # The stages of one run fingerprint the same large files, so a settled file's digest is
    # remembered by its size and mtime; a file changed since is hashed again, and a file
    # modified within the file clock's tick (same size and mtime) is never remembered.
    settled, fresh = tmp_path / "settled.bin", tmp_path / "fresh.bin"
    settled.write_bytes(b"a" * 64)
    old = time.time_ns() - 10 * 10 ** 9
    os.utime(settled, ns=(old, old))
    first = fingerprint({}, [settled])
    assert fingerprint({}, [settled]) == first
    settled.write_bytes(b"b" * 64)
    assert fingerprint({}, [settled]) != first
    fresh.write_bytes(b"c" * 64)
    before, mtime = fingerprint({}, [fresh]), fresh.stat().st_mtime_ns
    fresh.write_bytes(b"d" * 64)
    os.utime(fresh, ns=(mtime, mtime))
    assert fingerprint({}, [fresh]) != before


def test_digests_are_kept_across_processes_in_the_run_directory(tmp_path, monkeypatch):
    # A stage run on its own (one process per command) finds the digests the last one kept
    # in OUT/.cache/digests.json and does not hash those files again; a file changed since
    # has another key and is hashed; entries of files gone are dropped.
    from core import stage

    out, photo, other = tmp_path / "out", tmp_path / "a.exr", tmp_path / "b.exr"
    out.mkdir()
    old = time.time_ns() - 10 * 10 ** 9
    for path, data in ((photo, b"a" * 64), (other, b"b" * 64)):
        path.write_bytes(data)
        os.utime(path, ns=(old, old))
    monkeypatch.setattr(stage, "_DIGESTS", {})
    with stage.remembered_digests(out):
        first = fingerprint({}, [photo, other])
    kept = json.loads((out / stage.DIGESTS_FILE).read_text())
    assert sorted(Path(k[0]).name for k in kept) == ["a.exr", "b.exr"]
    monkeypatch.setattr(stage, "_DIGESTS", {})  # a new process
    hashed = []
    real = stage.hashlib.sha256  # a file's digest (the fingerprint itself is BLAKE2b)
    monkeypatch.setattr(stage.hashlib, "sha256", lambda *a: hashed.append(1) or real(*a))
    other.unlink()
    with stage.remembered_digests(out):
        assert fingerprint({}, [photo]) == fingerprint({}, [photo])
        assert len(hashed) == 0  # the file's digest was kept
        photo.write_bytes(b"c" * 64)
        os.utime(photo, ns=(old + 10 ** 9, old + 10 ** 9))
        assert fingerprint({}, [photo, other]) != first
        assert len(hashed) == 1  # the changed file's
    assert [Path(k[0]).name for k in json.loads((out / stage.DIGESTS_FILE).read_text())] == ["a.exr"]
