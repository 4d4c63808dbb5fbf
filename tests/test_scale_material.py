"""The same capture at two sizes gives the same material, through the whole run.

fixtures/captures/few_views (3 photos of 320 x 240, known lighting) and its copy upsampled
2x (fixtures.upsample: 640 x 480, four times the pixels, the intrinsics doubled exactly in
COLMAP's pixel convention, simulated again as DNGs with fresh sensor noise) are each run end
to end (`python -m pipeline run`) from the truth cameras, scaled with the photos (pose is
skipped; stages.pose's reduced copies are compared with the full size in test_pose_scale).
The large copy is run twice: gather tracing every pixel, and tracing every second pixel
(gather.trace_max_pixels, as it does for photos of more than 4 MP), each against the small.

Tolerances, with reasons:
- Z_MAX: kd and ks x F0(ior) (per channel; the lobe's height, determined whether or not
  the ior is) of the two runs differ by less than 3 of their combined standard errors
  sqrt(se_small^2 + se_large^2); so do ks, roughness and ior where both runs determine them
  (report a standard error: a flagged value has none). The large copy
  carries the small photos' noise (upsampled) and its own, so the two errors are correlated
  and the bound is loose; a change of scale that is wrong (a camera off by the factor, the
  samples read at the wrong pixels) moves the fit by many standard errors.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fixtures.posed import give_poses, posed_copy
from fixtures.upsample import scaled_cameras, upsample_capture_raw

ROOT = Path(__file__).resolve().parents[1]
FEW_VIEWS = ROOT / "fixtures" / "captures" / "few_views"
TRUTH = ROOT / "fixtures" / "truth" / "few_views.json"
FACTOR = 2
Z_MAX = 3.0


def test_scaled_cameras_doubles_the_pixels_only():
    cam = {"photo": "photos/a.dng", "model": "PINHOLE", "width": 320, "height": 240,
           "params": [330.0, 331.0, 160.5, 120.25], "R": np.eye(3).tolist(), "t": [0, 0, 5]}
    (big,) = scaled_cameras([cam], 2)
    assert (big["width"], big["height"]) == (640, 480)
    assert big["params"] == [660.0, 662.0, 321.0, 240.5]
    assert big["R"] == cam["R"] and big["t"] == cam["t"]
    with pytest.raises(ValueError):
        scaled_cameras([{**cam, "model": "OPENCV"}], 2)


def _run(cap: Path, out: Path, *options: str) -> dict:
    done = subprocess.run([sys.executable, "-m", "pipeline", "run", str(cap), "--out", str(out), *options],
                          cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads((out / "material.json").read_text())


def _agree(small: dict, big: dict) -> list[str]:
    """The keys compared (module docstring: within Z_MAX combined standard errors)."""
    assert small["model"] == big["model"] == "lambert+beckmann"
    compared = []
    for key in ("kd", "ks_f0", "ks", "roughness", "ior"):
        se_small, se_big = small["uncertainty"].get(key), big["uncertainty"].get(key)
        if key not in ("kd", "ks_f0") and (se_small is None or se_big is None):
            continue
        a, b = np.asarray(small[key], float), np.asarray(big[key], float)
        se = np.hypot(np.asarray(se_small, float), np.asarray(se_big, float))
        assert np.all(np.abs(a - b) < Z_MAX * se), (key, a, b, se)
        compared.append(key)
    return compared


def test_full_size_and_quarter_size_give_the_same_material(tmp_path):
    cameras = json.loads(TRUTH.read_text())["cameras"]
    small_cap = posed_copy(FEW_VIEWS, tmp_path / "small_cap", cameras=cameras)
    big_cap = upsample_capture_raw(FEW_VIEWS, tmp_path / "big_cap", FACTOR, seed=1)
    give_poses(big_cap, scaled_cameras(cameras, FACTOR))
    small, big = _run(small_cap, tmp_path / "small"), _run(big_cap, tmp_path / "big")
    assert _agree(small, big)[:2] == ["kd", "ks_f0"]
    # The large copy again, gather tracing it on every second pixel (gather.trace_max_pixels):
    # its geometry, masks and samples on the 320 x 240 grid, the photos read at full size.
    grid = _run(big_cap, tmp_path / "grid", f"--set=gather.trace_max_pixels={320 * 240}")
    views = json.loads((tmp_path / "grid" / "gather" / "gather.json").read_text())["views"]
    assert {v["trace_stride"] for v in views} == {2}
    assert _agree(small, grid)[:2] == ["kd", "ks_f0"]
