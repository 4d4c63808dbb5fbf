"""bench/identical.py, the check that a restructuring leaves a run's outputs unchanged, must
fail on a changed result and pass over bookkeeping (times, rates, the checkout's path)."""

from __future__ import annotations

import json

import numpy as np

from bench.identical import compare
from core.files import write_exr


def _run(root, kd, seconds, capture):
    root.mkdir()
    (root / "run.json").write_text(json.dumps({"capture": capture, "total_wall_s": seconds}))
    (root / "material.json").write_text(json.dumps({"kd": kd, "timings": {"fit": seconds}}))
    write_exr(root / "lighting.exr", np.full((4, 8, 3), kd[0], np.float32))
    np.savez(root / "samples.npz", radiance=np.array(kd))


def test_bookkeeping_is_not_a_difference(tmp_path):
    _run(tmp_path / "a", [0.5, 0.4, 0.3], 1.0, "/one/fixtures/captures/default")
    _run(tmp_path / "b", [0.5, 0.4, 0.3], 2.0, "/two/fixtures/captures/default")
    assert compare(tmp_path / "a", tmp_path / "b") == ([], 4)


def test_a_changed_result_is_found_in_json_exr_and_npz(tmp_path):
    _run(tmp_path / "a", [0.5, 0.4, 0.3], 1.0, "/x/c")
    _run(tmp_path / "b", [0.5, 0.4, 0.30000001], 1.0, "/x/c")
    diffs, _ = compare(tmp_path / "a", tmp_path / "b")
    assert any(d.startswith("material.json.kd[2]") for d in diffs)
    assert any(d.startswith("samples.npz[radiance]") for d in diffs)
    _run(tmp_path / "c", [0.6, 0.4, 0.3], 1.0, "/x/c")
    diffs, _ = compare(tmp_path / "a", tmp_path / "c")
    assert "lighting.exr: pixels differ" in diffs
