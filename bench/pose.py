"""Benchmark of stages pose and register on a fixture capture: seconds per stage and per
photo, against the rotation and camera-centre errors of the result (truth cameras of
fixtures/truth/<capture>.json), for each feature-matching choice of pose and each pose
refinement of register.

    python -m bench.pose [--capture default] [--quick]

`run(quick)` returns one row per (matcher, refinement): rot_mean_deg / rot_max_deg, the
angle between estimated and true world-to-camera rotations; centre_mean_pct /
centre_max_pct, the camera-centre distance in percent of the object size. A
registration the stage refuses is a row with its error message.

Then (not with --quick) the photo-spacing series: every 2nd and 3rd photo of the same
capture (default: 60 and 90 degrees apart instead of 30), exhaustive matching and the
default refinement. A pose refusal is a row with its reason, the points seen in three
photos (what COLMAP's mapper needs 15 of); `--every K` runs one spacing alone.

`--perturb`: the robustness series instead. Another machine's floating point (SIFT's
SIMD paths, BLAS kernels) changes the features slightly, and with them every later
step; small changes of pose's SIFT threshold and tone map stand in for that. One row
per perturbation (exhaustive matching, the default refinement): a registration must
come out each time, within the issue's 0.1 deg per photo. The project's CI once got
0.274 deg on one photo of default from such a difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from core.camera import load_cameras
from core.capture import load_capture
from core.errors import StageError
from core.files import read_json
from stages import linearize, pose, register

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
MATCHERS = ("exhaustive", "sequential")
REFINEMENTS = {
    "none": register.Conf(pose_refinement="none"),
    "surface_ba": register.Conf(pose_refinement="surface"),
    "edges": register.Conf(joint_adjustment=False),
    "edges+joint": register.Conf(),
}


def pose_errors(cameras_json: Path, truth: dict) -> dict:
    """Rotation (deg) and centre (% of the object size) errors of a cameras.json."""
    ref = {c["photo"]: c for c in truth["cameras"]}
    rot, centre = [], []
    for cam in load_cameras(cameras_json):
        t = ref[cam.photo]
        R = np.asarray(t["R"])
        c = np.clip((np.trace(cam.rotation @ R.T) - 1) / 2, -1, 1)
        rot.append(np.degrees(np.arccos(c)))
        centre.append(100 * np.linalg.norm(cam.centre + R.T @ np.asarray(t["t"])) / truth["object_size"])
    return {"rot_mean_deg": float(np.mean(rot)), "rot_max_deg": float(np.max(rot)),
            "centre_mean_pct": float(np.mean(centre)), "centre_max_pct": float(np.max(centre))}


PERTURBATIONS = (
    {}, {"sift_peak_threshold": 0.00097}, {"sift_peak_threshold": 0.00098}, {"sift_peak_threshold": 0.00099},
    {"sift_peak_threshold": 0.00101}, {"sift_peak_threshold": 0.00102}, {"sift_peak_threshold": 0.00103},
    {"tone_high_percentile": 98.8}, {"tone_high_percentile": 98.9}, {"tone_high_percentile": 99.1},
    {"tone_high_percentile": 99.2},
)
"""pose.Conf changes of the robustness series (--perturb); {} is the default."""

SPACINGS = (2, 3)
"""Photo subsets of the spacing series: every k-th photo of the capture."""


def run(quick: bool = False, capture_name: str = "default", every: int | None = None) -> list[dict]:
    if every is not None:
        return _rows(capture_name, every, MATCHERS[:1], {"edges+joint": REFINEMENTS["edges+joint"]})
    matchers = MATCHERS[:1] if quick else MATCHERS
    refinements = {"edges+joint": REFINEMENTS["edges+joint"]} if quick else REFINEMENTS
    rows = _rows(capture_name, 1, matchers, refinements)
    if not quick:
        for k in SPACINGS:
            rows += _rows(capture_name, k, MATCHERS[:1], {"edges+joint": REFINEMENTS["edges+joint"]})
    return rows


def perturbed(capture_name: str = "default", perturbations: Sequence[dict] = PERTURBATIONS) -> list[dict]:
    """The robustness series: pose (with each change of `perturbations`) and register."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-pose-") as tmp:
        capture, truth, base, _ = _linearized(capture_name, 1, Path(tmp))
        for k, change in enumerate(perturbations):
            out = _with_linear(base, Path(tmp) / f"p{k}")
            label = ", ".join(f"{key}={value}" for key, value in change.items()) or "(default)"
            row = {"capture": capture_name, "pose change": label}
            t0 = time.perf_counter()
            try:
                pres = pose.run(dataclasses.replace(pose.Conf(), **change), capture, out)
                rres = register.run(register.Conf(), capture, out)
            except StageError as exc:
                row.update(seconds=time.perf_counter() - t0, error=str(exc)[:120])
                rows.append(row)
                continue
            row.update(registered=f"{rres.counts['registered']} of {pres.counts['photos']}",
                       seconds=time.perf_counter() - t0, restarts_kept=rres.metrics.get("edge_restarts_kept"),
                       **pose_errors(out / "cameras.json", truth))
            rows.append(row)
            shutil.rmtree(out)
    return rows


def _linearized(capture_name: str, every: int, tmp: Path) -> tuple:
    """The fixture capture (every `every`-th photo), its truth, its photos linearized once
    into tmp/base, and the seconds that took."""
    capture = load_capture(FIXTURES / "captures" / capture_name)
    capture = dataclasses.replace(capture, views=capture.views[::every])
    truth = read_json(FIXTURES / "truth" / f"{capture_name}.json")
    base = tmp / "base"
    t0 = time.perf_counter()
    linearize.run(linearize.Conf(), capture, base)
    return capture, truth, base, time.perf_counter() - t0


def _with_linear(base: Path, out: Path) -> Path:
    """A fresh run directory `out` holding a copy of base's linear photos."""
    shutil.copytree(base / "linear", out / "linear")
    return out


def _rows(capture_name: str, every: int, matchers: Sequence[str], refinements: dict) -> list[dict]:
    """Rows of one photo subset (every `every`-th photo) for each matcher and refinement."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-pose-") as tmp:
        capture, truth, base, t_linear = _linearized(capture_name, every, Path(tmp))
        n = len(capture.views)
        for matcher in matchers:
            out = _with_linear(base, Path(tmp) / matcher)
            t0 = time.perf_counter()
            try:
                pres = pose.run(dataclasses.replace(pose.Conf(), matcher=matcher), capture, out)
            except StageError as exc:
                reason = re.search(r"here (.*?)\. Verified", str(exc))
                rows.append({"capture": capture_name, "every": every, "photos": n, "matcher": matcher,
                             "registered": 0, "linearize_s": t_linear, "pose_s": time.perf_counter() - t0,
                             "error": reason.group(1) if reason else str(exc)[:120]})
                continue
            t_pose = time.perf_counter() - t0
            for name, conf in refinements.items():
                t0 = time.perf_counter()
                row = {"capture": capture_name, "every": every, "photos": n, "matcher": matcher, "refinement": name,
                       "registered": pres.counts["registered"], "linearize_s": t_linear, "pose_s": t_pose,
                       "pose_s_per_photo": t_pose / n,
                       "extract_s": pres.metrics["seconds_extract"], "match_s": pres.metrics["seconds_match"],
                       "map_s": pres.metrics["seconds_map"]}
                try:
                    rres = register.run(conf, capture, out, force=True)
                except StageError as exc:
                    row.update(register_s=time.perf_counter() - t0, error=str(exc)[:120])
                    rows.append(row)
                    continue
                t_reg = time.perf_counter() - t0
                row.update(register_s=t_reg, register_s_per_photo=t_reg / n, total_s=t_pose + t_reg,
                           rms_pct_of_size=100 * rres.metrics["rms_fraction_of_size"],
                           inlier_fraction=rres.metrics["inlier_fraction"])
                row.update(pose_errors(out / "cameras.json", truth))
                rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--capture", default="default", help="fixture capture name (fixtures/captures/<name>)")
    parser.add_argument("--quick", action="store_true", help="one matcher and one refinement")
    parser.add_argument("--every", type=int, default=None, help="only every K-th photo (one row)")
    parser.add_argument("--perturb", action="store_true", help="the robustness series (see the module docstring)")
    args = parser.parse_args(argv)
    from bench.__main__ import print_table

    if args.perturb:
        print_table(f"pose robustness ({args.capture})", perturbed(args.capture))
        return 0
    print_table(f"pose ({args.capture})", run(args.quick, args.capture, args.every))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
