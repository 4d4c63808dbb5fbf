"""The command line: help with examples, exit codes (0, 2 user error without traceback,
1 internal error), flags over presets over capture.toml, -v/-q, lazy stage imports,
and capture paths that escape DATA refused end to end in a real process."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.__main__ import field_docs, main
from pipeline.run import STAGES
from test_run import calls, expected_values, install_fake_stages, make_capture, values

TOL = {
    # `python -m pipeline --help` in a fresh process: interpreter start plus numpy (which
    # core.files imports); an import of open3d/pycolmap/matplotlib would add seconds.
    "help_s": 5.0,
}

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def fake_stages(monkeypatch):
    install_fake_stages(_Setter(monkeypatch))


class _Setter(dict):
    """A dict whose item assignment goes through monkeypatch (undone after the test)."""

    def __init__(self, monkeypatch):
        super().__init__()
        self.mp = monkeypatch

    def __setitem__(self, key, value):
        self.mp.setitem(sys.modules, key, value)


def _python(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, timeout=timeout, env=env)


@pytest.mark.parametrize("argv", [[], ["run"], *[[s] for s in STAGES], ["report"], ["calib"],
                                  ["calib", "intrinsics"], ["calib", "probe"], ["score"]])
def test_help_has_an_example(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "example" in text and "python -m pipeline" in text


def test_help_is_fast_and_imports_no_stage(tmp_path):
    code = ("import sys, time; t = time.perf_counter()\n"
            "from pipeline.__main__ import build_parser\n"
            "build_parser(['run'])\n"
            "heavy = [m for m in ('stages', 'open3d', 'pycolmap', 'matplotlib', 'cv2', 'OpenImageIO')"
            " if m in sys.modules]\n"
            "print(heavy, time.perf_counter() - t)")
    proc = _python("-c", code, cwd=tmp_path)
    heavy, seconds = proc.stdout.rsplit(" ", 1)
    assert heavy == "[]", proc.stdout + proc.stderr
    assert float(seconds) < TOL["help_s"]


def test_stage_help_lists_conf_fields(fake_stages, capsys):
    with pytest.raises(SystemExit):
        main(["gather", "--help"])
    text = capsys.readouterr().out
    assert "--gain VALUE" in text and "Multiplies the previous stage's number." in text
    assert "presets: default, fast" in text


def test_field_docs_reads_attribute_docstrings():
    from test_run import C

    assert field_docs(C) == {"budget": "samples", "xyz": "a point", "maybe": "optional", "inner": "nested"}


def test_run_success_prints_summary(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    for s in STAGES:
        assert s in printed
    assert "status complete" in printed and str(out / "report.html") in printed
    assert values(out) == expected_values(2)


def test_default_out_is_runs_name_of_data(tmp_path, fake_stages, monkeypatch):
    data = make_capture(tmp_path / "mycap")
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(data), "--no-report", "-q"]) == 0
    assert (tmp_path / "runs" / "mycap" / "run.json").is_file()


def test_user_error_exit_2_without_traceback(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap", "[stages.register]\nmode = 'user_error'\n"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q"]) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert "error:" in err and "fake user error in register" in err and "Traceback" not in err
    # The summary still says what was done before the failure.
    assert "pose       ran" in captured.out and "register   failed" in captured.out
    assert main(["run", str(data), "--out", str(out), "-q", "--set", "register.mode=stage_error"]) == 2
    assert "residual 3.2 px" in capsys.readouterr().err


def test_internal_error_exit_1_with_traceback(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q", "--set", "pose.mode=bug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "RuntimeError: fake bug in pose" in err and "internal error" in err


def test_interrupt_exit_130_and_recorded(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q", "--set", "gather.mode=interrupt"]) == 130
    assert "run the same command again to resume" in capsys.readouterr().err
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "interrupted" and run["stages"]["register"]["status"] == "ran"
    assert not (out / "report.html").exists(), "an interrupt stops at once, without a report"


def test_missing_stage_exit_1_with_message(tmp_path, fake_stages, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "stages.estimate", None)
    assert main(["run", str(make_capture(tmp_path / "cap")), "--out", str(tmp_path / "o"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "stages/estimate.py is missing" in err and "Traceback" not in err


def test_bad_flags_exit_2(tmp_path, fake_stages, capsys):
    data = make_capture(tmp_path / "cap")
    out = str(tmp_path / "out")
    assert main(["run", str(data), "--out", out, "--set", "gather.gain=lots"]) == 2
    assert "--set gather.gain: expected a number, got 'lots'" in capsys.readouterr().err
    assert main(["gather", str(data), "--out", out, "--passes", "1.5"]) == 2
    assert "--set gather.passes: expected an integer, got 1.5" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse's own errors are user errors too
        main(["gather", str(data), "--out", out, "--no-such-flag", "1"])
    assert exc.value.code == 2


def test_flag_over_preset_over_capture_toml(tmp_path, fake_stages):
    data = make_capture(tmp_path / "cap", "[stages.gather]\ngain = 2\npasses = 7\nmode = 'warn'\n")
    out = tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q", "--preset", "fast", "--set", "gather.gain=5"]) == 0
    conf = json.loads((out / "run.json").read_text())["config"]["stages"]["gather"]["conf"]
    assert conf == {"gain": 5.0, "passes": 2, "mode": "warn", "tags": []}
    # One-stage command: a per-option flag and an unprefixed --set both reach the stage.
    assert main(["gather", str(data), "--out", str(out), "-q", "--gain", "3", "--set", "passes=4"]) == 0
    conf = json.loads((out / "run.json").read_text())["config"]["stages"]["gather"]["conf"]
    assert conf["gain"] == 3.0 and conf["passes"] == 4
    assert calls(out)[-1] == "gather"


def test_verbosity(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "--no-report", "-q"]) == 0
    assert "INFO" not in capsys.readouterr().err
    assert main(["run", str(data), "--out", str(out), "--no-report"]) == 0
    assert "INFO    pipeline.run: gather: up to date" in capsys.readouterr().err
    assert main(["run", str(data), "--out", str(out), "--no-report", "-v"]) == 0
    assert "DEBUG   pipeline.run: gather options: " in capsys.readouterr().err
    assert main(["run", str(data), "--out", str(out), "--no-report", "-q", "--set", "gather.mode=warn", "--force"]) == 0
    assert "WARNING pipeline.run: gather: gather warns" in capsys.readouterr().err


def test_report_command(tmp_path, fake_stages, capsys):
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "--no-report", "-q"]) == 0
    capsys.readouterr()
    assert main(["report", str(out)]) == 0
    assert (out / "report.html").is_file() and str(out / "report.html") in capsys.readouterr().out
    assert main(["report", str(tmp_path / "nothing")]) == 2


@pytest.mark.parametrize("toml,setup,match", [
    ("[object]\nmesh = '../outside.ply'\n", None, "points outside the capture directory"),
    ("[lighting]\nenvmap = '/etc/hostname'\n", None, "points outside the capture directory"),
    ("[object]\ncontext = ['context/../../x.ply']\n", None, "points outside the capture directory"),
    ("[poses]\npath = '../cams.json'\n", None, "points outside the capture directory"),
    ("[photos]\nglob = '../**/*.dng'\n", None, "points outside the capture directory"),
    ("", "symlink", "points outside the capture directory"),
])
def test_paths_escaping_data_refused_end_to_end(tmp_path, toml, setup, match):
    """A real `python -m pipeline run` process (real stages, which never start)."""
    data = make_capture(tmp_path / "cap", toml)
    (tmp_path / "outside.ply").write_text("ply\n")
    if setup == "symlink":
        (tmp_path / "secret.dng").write_bytes(b"raw")
        (data / "photos" / "c.dng").symlink_to(tmp_path / "secret.dng")
    proc = _python("-m", "pipeline", "run", str(data), "--out", str(tmp_path / "out"), cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert match in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists(), "nothing is written before the capture is validated"


def test_calib_and_score_dispatch(tmp_path, monkeypatch, capsys):
    import types

    from pipeline import run as run_mod

    got = {}

    def calibrate(in_dir, out_path):
        got["args"] = (in_dir, out_path)
        return {"rms_px": 0.25}

    monkeypatch.setattr(run_mod, "calib_module", lambda kind: types.SimpleNamespace(calibrate=calibrate))
    assert main(["calib", "intrinsics", str(tmp_path / "charuco"), "--out", str(tmp_path / "i.json")]) == 0
    assert got["args"] == (tmp_path / "charuco", tmp_path / "i.json")
    assert "rms_px: 0.25" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["calib", "colours", "x", "--out", "y"])
    assert exc.value.code == 2


@pytest.mark.parametrize("kind,match", [
    ("intrinsics", "board.toml: missing"),
    ("colour", "no photos found for the ColorChecker calibration"),
])
def test_real_calib_modules_refuse_an_empty_folder(tmp_path, kind, match, capsys):
    """The real calib.<kind>.calibrate is reached, and its CaptureError is exit 2."""
    (tmp_path / "empty").mkdir()
    assert main(["calib", kind, str(tmp_path / "empty"), "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert match in err and "Traceback" not in err
    assert not (tmp_path / "x.json").exists()


def test_help_examples_name_real_options():
    """Every `--set stage.option` in the help text is an option of the real stage."""
    import re

    from pipeline.run import check_options, stage_module

    found = re.findall(r"--set (\w+)\.(\w+)=(\S+)", build_help_text())
    assert len(found) >= 2
    for stage, option, value in found:
        check_options(stage_module(stage).Conf, {option: int(value)}, "help example")


def build_help_text() -> str:
    from pipeline.__main__ import build_parser

    parser = build_parser(["run"])
    subparsers = parser._subparsers._group_actions[0].choices
    return parser.format_help() + "".join(p.format_help() for p in subparsers.values())


def test_closed_output_pipe_is_not_an_internal_error(tmp_path, fake_stages, monkeypatch, capsys):
    # `python -m pipeline ... | head -1`: the reader goes away and the next print raises
    # BrokenPipeError; that is the shell's business, not a bug to report with a traceback.
    class ClosedPipe(io.TextIOBase):
        def __init__(self, fd):
            self.fd = fd

        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

        def fileno(self):
            return self.fd

    sink = open(tmp_path / "sink", "w")
    data, out = make_capture(tmp_path / "cap"), tmp_path / "out"
    monkeypatch.setattr(sys, "stdout", ClosedPipe(sink.fileno()))
    assert main(["run", str(data), "--out", str(out)]) == 0
    sink.close()
    assert "internal error" not in capsys.readouterr().err
