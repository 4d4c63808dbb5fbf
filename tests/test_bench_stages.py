"""Tests of the benchmarks' own numerics and case definitions (no rendering: the benches
themselves need Mitsuba and minutes; these run in well under a second).

- bench.stages.power_law_fit against a closed form (an exact power law) and against
  scipy.stats.linregress on log-log data with noise;
- bench.stability.hard_cases: each hard case differs from the default capture in the
  property the issue names;
- bench.peer_mitsuba.parameter_error against pipeline.score's definitions;
- bench.__main__.merge_results: concurrent merges into one results file keep every
  module's rows (two processes racing), and a merge waits while another holds the lock.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from bench.__main__ import _locked, merge_results
from bench.peer_mitsuba import parameter_error
from bench.stability import hard_cases
from bench.stages import exponent_rows, power_law_fit
from fixtures.cases import CASES

TOL = {
    "exact_exponent": 1e-12,   # an exact power law: only float64 rounding of log
    "exact_prefactor": 1e-10,  # exp of the intercept, relative
    "vs_scipy": 1e-10,         # two least-squares solvers on the same 20 points
    "error_pct": 1e-12,        # the same formula evaluated twice
}
MERGE = {
    "merges_per_process": 40,  # enough read-merge-write cycles that unlocked merges overlap and lose rows
    "blocked_wait_s": 0.3,     # a merge must still be waiting on the held lock after this long
    "join_timeout_s": 30.0,    # generous bound for the released merge to finish on 2 busy cores
}
REPO = Path(__file__).resolve().parents[1]


def test_power_law_fit_exact():
    x = np.array([3.0, 6.0, 12.0, 48.0])
    b, a = power_law_fit(x, 0.7 * x ** 1.6)
    assert abs(b - 1.6) < TOL["exact_exponent"]
    assert abs(a / 0.7 - 1.0) < TOL["exact_prefactor"]


def test_power_law_fit_matches_scipy_linregress():
    rng = np.random.default_rng(3)
    x = np.geomspace(1e5, 6e6, 20)
    y = 2e-6 * x ** 0.9 * np.exp(rng.normal(0.0, 0.2, x.shape))
    b, a = power_law_fit(x, y)
    ref = stats.linregress(np.log(x), np.log(y))
    assert abs(b - ref.slope) < TOL["vs_scipy"]
    assert abs(np.log(a) - ref.intercept) < TOL["vs_scipy"]


@pytest.mark.parametrize("x, y", [([1.0], [2.0]), ([1.0, 2.0], [1.0, -1.0]), ([2.0, 2.0], [1.0, 3.0]),
                                  ([1.0, 2.0], [1.0, 2.0, 3.0])])
def test_power_law_fit_refuses_bad_input(x, y):
    with pytest.raises(ValueError):
        power_law_fit(x, y)


def test_hard_cases_change_what_they_name():
    base = CASES["default"]
    cases = {h.name: h.case for h in hard_cases(quick=False)}
    assert len(cases) == 9
    assert len({c.name for c in cases.values()}) == 9
    assert dataclasses.replace(cases["baseline"], name=base.name, views=base.views, spp=base.spp) == base
    matte = cases["matte_unknown_light"]
    assert not matte.lighting_known and not any(matte.ks)
    assert cases["near_mirror"].roughness == 0.02
    assert cases["very_rough"].roughness == 0.6
    assert cases["soft_studio"].lighting == "studio" and base.lighting != "studio"
    grazing = cases["grazing_only"]
    assert grazing.shape == "ellipsoid" and grazing.semi_axes[2] < 0.2 and max(grazing.elevations_deg) < 20
    assert cases["three_photos"].views == 3
    assert cases["low_snr"].iso > base.iso and cases["low_snr"].highlight_level < base.highlight_level
    clipped = cases["clipped_highlights"]
    assert clipped.highlight_level > 1.0 and not clipped.bracket_stops


def test_parameter_error_is_the_scorers():
    truth = {"kd": [0.5, 0.4, 0.2], "ks": [0.2, 0.2, 0.2], "roughness": 0.2}
    kd, ks = np.array([0.51, 0.38, 0.2]), np.array([0.25, 0.2, 0.18])
    e = parameter_error(kd, ks, 0.23, truth)
    kd_ref = 100 * np.linalg.norm(kd - truth["kd"]) / np.linalg.norm(truth["kd"])
    ks_ref = 100 * np.linalg.norm(ks - truth["ks"]) / np.linalg.norm(truth["ks"])
    assert abs(e["kd_rel_pct"] - kd_ref) < TOL["error_pct"]
    assert abs(e["ks_rel_pct"] - ks_ref) < TOL["error_pct"]
    assert abs(e["roughness_rel_pct"] - 15.0) < TOL["error_pct"]
    assert e["error_pct"] == max(kd_ref, ks_ref, 15.0)


def test_exponent_rows_per_stage_and_total():
    rows = []
    for n in (3, 6, 12):
        rows.append({"series": "photos", "photos": n, "image": "320x240", "stage": "gather", "status": "ran",
                     "wall_s": 0.5 * n})
        rows.append({"series": "photos", "photos": n, "image": "320x240", "stage": "pose", "status": "ran",
                     "wall_s": 0.1 * n ** 2})
        rows.append({"series": "photos", "photos": n, "image": "320x240", "stage": "total", "status": "ok",
                     "wall_s": 0.5 * n + 0.1 * n ** 2})
    # A failed run must not enter its stage's fit.
    rows.append({"series": "photos", "photos": 24, "image": "320x240", "stage": "pose", "status": "failed",
                 "wall_s": 1.0})
    fits = {(r["series"], r["stage"]): r for r in exponent_rows(rows)}
    assert abs(fits["photos", "gather"]["exponent"] - 1.0) < TOL["exact_exponent"]
    assert abs(fits["photos", "pose"]["exponent"] - 2.0) < TOL["exact_exponent"]
    ref = stats.linregress(np.log([3, 6, 12]), np.log([0.5 * n + 0.1 * n ** 2 for n in (3, 6, 12)]))
    assert abs(fits["photos", "total"]["exponent"] - ref.slope) < TOL["vs_scipy"]
    assert "exponent" not in fits["pixels", "total"]


_MERGER = """
import sys
from pathlib import Path
from bench.__main__ import merge_results
out, tag, n = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
for k in range(n):
    merge_results(out, {f"{tag}_{k}": {"rows": [{"k": k}], "quick": True}})
"""


def test_concurrent_merges_keep_every_module(tmp_path):
    out = tmp_path / "results.json"
    merge_results(out, {"earlier": {"rows": [{"x": 1}], "quick": False}})
    n = MERGE["merges_per_process"]
    procs = [subprocess.Popen([sys.executable, "-c", _MERGER, str(out), tag, str(n)], cwd=REPO)
             for tag in ("a", "b")]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    benchmarks = json.loads(out.read_text())["benchmarks"]
    expected = {"earlier"} | {f"{tag}_{k}" for tag in ("a", "b") for k in range(n)}
    assert set(benchmarks) == expected, sorted(expected - set(benchmarks))
    assert benchmarks["a_7"]["rows"] == [{"k": 7}]


def test_merge_waits_for_the_lock(tmp_path):
    out = tmp_path / "results.json"
    merge_results(out, {"first": {"rows": [], "quick": True}})
    with _locked(out):
        worker = threading.Thread(target=merge_results, args=(out, {"second": {"rows": [], "quick": True}}))
        worker.start()
        worker.join(MERGE["blocked_wait_s"])
        assert worker.is_alive(), "merge_results wrote while another holder had the lock"
        assert set(json.loads(out.read_text())["benchmarks"]) == {"first"}
    worker.join(MERGE["join_timeout_s"])
    assert not worker.is_alive()
    assert set(json.loads(out.read_text())["benchmarks"]) == {"first", "second"}
