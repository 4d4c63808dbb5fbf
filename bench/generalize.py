"""The generalization suite (issue 18): stages linearize, pose and register on captures
drawn at random by fixtures/scenes.py, scored against their true cameras.

    python -m bench.generalize [--seeds S ...] [--split tune|report|all] [--cache DIR]
                               [--json FILE] [--md FILE] [--fresh]
    python -m bench generalize              (the report split, into bench/results.json)

Tuning happens on TUNE_SEEDS, the table that counts is REPORT_SEEDS': designs the stage
was not tuned on. Each scene is rendered once (Mitsuba 3, in a subprocess) into
CACHE/<seed>/ (capture/, truth.json, renders/), reused while its design's hash is
unchanged; the stages run into CACHE/<seed>/run/, each as `python -m pipeline <stage>`
in its own process, so a traceback or a crash is a row, not the end of the bench.
linearize and pose are skipped when up to date (their records' fingerprints), register
always runs again (`--force`), `--fresh` redoes all three.

One row per scene: the design, registered N of M, rotation error mean / max (degrees)
and camera-centre error max (% of the object's bounding-box diagonal) against the truth
(pipeline.score.score_cameras), the stage's refusal (its StageError, shortened) or
traceback, the exit status and the times. `verdict` is WRONG when the stage exited 0
with a camera more than WRONG_DEG from the truth (the failure the issue is about),
miss when it is registered outside TARGET, refused / error / ok otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from fixtures.scenes import draw_design, scene_ready

TUNE_SEEDS = (0, 1, 2, 3)
"""Designs to look at while changing the stage."""
REPORT_SEEDS = tuple(range(101, 113))
"""Designs the stage is judged on: never tuned on."""
CACHE = Path.home() / ".cache" / "brdf-pipeline" / "generalize"
STAGES = ("linearize", "pose", "register")
TARGET = {"rot_mean_deg": 0.1, "centre_max_pct": 0.5}
"""Issue 18's target with known intrinsics: mean rotation error and the worst camera
centre's error in % of the object's size."""
WRONG_DEG = 0.5
"""A camera further than this from the truth must not be reported as registered."""
REGISTER_METRICS = ("edge_rotation_change_deg_max", "rotation_change_from_sfm_deg_max", "joint_feature_rms_px",
                    "sfm_feature_px_median", "edge_rms_px_after", "contour_agreement", "inlier_fraction",
                    "rms_fraction_of_size", "symmetric_alternatives", "edge_restarts_kept")
"""register.json metrics copied into each row (the ones that tell the failure modes apart)."""
ROOT = Path(__file__).resolve().parents[1]


def seeds_of(split: str) -> list[tuple[int, str]]:
    if split == "tune":
        return [(s, "tune") for s in TUNE_SEEDS]
    if split == "report":
        return [(s, "report") for s in REPORT_SEEDS]
    if split == "all":
        return seeds_of("tune") + seeds_of("report")
    raise ValueError(f"unknown split {split!r}; valid: tune, report, all")


def split_of(seed: int) -> str:
    return "tune" if seed in TUNE_SEEDS else "report" if seed in REPORT_SEEDS else "other"


def _python(args: Sequence[str], log: Path, timeout: float) -> tuple[int, float, str]:
    """Run `python args` from the repository root, stdout and stderr to `log`; (exit status,
    seconds, the last lines of stderr)."""
    env = dict(os.environ)
    env.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    t0 = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as fh:
        try:
            rc = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = -9
    seconds = time.perf_counter() - t0
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return rc, seconds, "\n".join(lines[-12:])


def _message(rc: int, tail: str) -> str:
    """The stage's refusal (exit 2: the CLI prints the StageError) or the traceback's
    last line (exit 1), up to 1000 characters (table_row shortens it)."""
    if rc == -9:
        return "timeout"
    lines = [ln for ln in tail.splitlines() if "WARN" not in ln and "INFO" not in ln] or tail.splitlines()
    if rc == 1:
        text = lines[-1] if lines else ""
    else:
        errors = [ln for ln in lines if "error" in ln.lower()]
        text = errors[-1] if errors else (lines[-1] if lines else "")
    return text.strip()[:1000]


def score_run(run: Path, truth: dict) -> dict:
    """Rotation and centre errors of run/cameras.json against the truth's cameras."""
    from pipeline.score import score_cameras

    cams = json.loads((run / "cameras.json").read_text())
    s = score_cameras(cams, truth["cameras"], float(truth["object_size"]), str(run / "cameras.json"))
    rot = [p["rotation_deg"] for p in s["per_photo"] if p["registered"]]
    cen = [p["centre_frac"] for p in s["per_photo"] if p["registered"]]
    out = {"registered": f"{s['registered']} of {s['total']}", "n_registered": s["registered"], "n_photos": s["total"]}
    if rot:
        out.update(rot_mean_deg=float(np.mean(rot)), rot_max_deg=float(np.max(rot)),
                   centre_max_pct=100.0 * float(np.max(cen)),
                   worst_photo=s["per_photo"][int(np.argmax([p.get("rotation_deg", -1)
                                                             for p in s["per_photo"]]))]["photo"])
    return out


def sfm_errors(run: Path, truth: dict) -> dict:
    """Errors of COLMAP's own poses (run/pose/sparse) after the similarity that best maps
    their centres onto the true ones: what the structure from motion alone gets, with the
    truth's help for the frame; the registration should be no worse."""
    import pycolmap

    sparse = run / "pose" / "sparse"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        return {}
    rec = pycolmap.Reconstruction(str(sparse))
    by_stem = {Path(c["photo"]).stem: c for c in truth["cameras"]}
    rs, cs, rt, ct = [], [], [], []
    for img in rec.images.values():
        cam = by_stem.get(Path(img.name).stem)
        if cam is None or not img.has_pose:
            continue
        pose = img.cam_from_world()
        R = np.asarray(pose.rotation.matrix())
        rs.append(R)
        cs.append(-R.T @ np.asarray(pose.translation))
        Rt = np.asarray(cam["R"])
        rt.append(Rt)
        ct.append(-Rt.T @ np.asarray(cam["t"]))
    if len(rs) < 3:
        return {}
    from stages.register import umeyama

    s, R, t = umeyama(np.asarray(cs), np.asarray(ct))
    from pipeline.score import rotation_error_deg

    rot = [rotation_error_deg(r_s @ R.T, r_t) for r_s, r_t in zip(rs, rt)]
    cen = np.linalg.norm(s * np.asarray(cs) @ R.T + t - np.asarray(ct), axis=1) / float(truth["object_size"])
    return {"sfm_posed": len(rs), "sfm_rot_mean_deg": float(np.mean(rot)), "sfm_rot_max_deg": float(np.max(rot)),
            "sfm_centre_max_pct": 100.0 * float(cen.max())}


def register_metrics(run: Path) -> dict:
    path = run / "register" / "register.json"
    if not path.is_file():
        return {}
    result = json.loads(path.read_text()).get("result", {})
    metrics = result.get("metrics", {})
    out = {k: metrics[k] for k in REGISTER_METRICS if k in metrics}
    out["warnings"] = len(result.get("warnings", []))
    return out


def verdict(row: dict) -> str:
    if row.get("exit") not in (0, None) and row.get("failed_stage") == "register" and row.get("exit") == 2:
        return "refused"
    if row.get("exit") not in (0, None):
        return "error" if row.get("exit") != 2 else f"refused ({row.get('failed_stage')})"
    if "rot_max_deg" not in row:
        return "none registered"
    if row["rot_max_deg"] > WRONG_DEG:
        return "WRONG"
    if row["rot_mean_deg"] > TARGET["rot_mean_deg"] or row["centre_max_pct"] > TARGET["centre_max_pct"]:
        return "miss"
    return "ok"


def run_scene(seed: int, split: str, cache: Path, fresh: bool = False, timeout: float = 3600.0) -> dict:
    """Render (if not cached) and run the stages on one design; its row."""
    design = draw_design(seed)
    out = cache / str(seed)
    row = {"seed": seed, "split": split, "design": design.summary(), "key": design.key()}
    t0 = time.perf_counter()
    if not scene_ready(design, out):
        rc, seconds, tail = _python(["-m", "fixtures.scenes", str(seed), "--out", str(cache)], out / "render.log",
                                    timeout)
        row["render_s"] = round(seconds, 1)
        if rc != 0 or not scene_ready(design, out):
            row.update(exit=rc, failed_stage="render", refused=_message(rc, tail), verdict="error")
            return row
    else:
        row["render_s"] = 0.0
    capture, run = out / "capture", out / "run"
    row["capture"] = str(capture)
    row["run"] = str(run)
    times = {}
    for stage in STAGES:
        args = ["-m", "pipeline", stage, str(capture), "--out", str(run), "-q"]
        if stage == "register":
            # A refused registration must not leave an earlier run's cameras to be scored.
            for stale in (run / "cameras.json", run / "register" / "register.json"):
                stale.unlink(missing_ok=True)
        if fresh or stage == "register":
            args.append("--force")
        rc, seconds, tail = _python(args, out / "logs" / f"{stage}.log", timeout)
        times[stage] = round(seconds, 1)
        if rc != 0:
            row.update(exit=rc, failed_stage=stage, refused=_message(rc, tail))
            break
    else:
        row["exit"] = 0
        row["refused"] = ""
    row["stage_s"] = times
    truth = json.loads((out / "truth.json").read_text())
    if row["exit"] == 0 and (run / "cameras.json").is_file():
        row.update(score_run(run, truth))
    else:
        row.update(registered=f"0 of {len(truth['cameras'])}", n_registered=0, n_photos=len(truth["cameras"]))
    row["register"] = register_metrics(run)
    try:
        row.update(sfm_errors(run, truth))
    except Exception as exc:  # a diagnostic column must not cost the row
        row["sfm_error"] = f"{type(exc).__name__}: {exc}"[:120]
    row["seconds"] = round(time.perf_counter() - t0, 1)
    row["verdict"] = verdict(row)
    return row


COLUMNS = ("seed", "split", "design", "registered", "rot_mean_deg", "rot_max_deg", "centre_max_pct", "verdict",
           "refused", "exit", "sfm_rot_mean_deg", "sfm_rot_max_deg", "sfm_centre_max_pct", "render_s", "stages_s")
"""Printed columns; sfm_*: COLMAP's poses after the best similarity onto the truth (sfm_errors)."""


SHORT = 120
"""Characters of a refusal in the table (the per-scene notes have it whole)."""


def table_row(row: dict) -> dict:
    """The printed columns of a row."""
    out = {}
    for c in COLUMNS:
        if c == "stages_s":
            out[c] = round(sum(row.get("stage_s", {}).values()), 1)
        elif c == "refused":
            out[c] = str(row.get(c, ""))[:SHORT]
        elif c == "verdict" and row.get("verdict") == "WRONG":
            out[c] = f"**WRONG > {WRONG_DEG} deg, said registered**"
        elif isinstance(row.get(c), float):
            out[c] = round(row[c], 3)
        else:
            out[c] = row.get(c, "")
    return out


def markdown(rows: list[dict], title: str, notes: str = "") -> str:
    lines = [f"# {title}", "",
             f"Written by `python -m bench.generalize` at {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}; "
             f"target: rotation mean <= {TARGET['rot_mean_deg']} deg and centre max <= {TARGET['centre_max_pct']} % "
             f"of the object size, or refused; WRONG = exit 0 with a camera > {WRONG_DEG} deg off.", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        cells = table_row(r)
        lines.append("| " + " | ".join(str(cells[c]).replace("|", "/") for c in COLUMNS) + " |")
    lines += ["", "## Per scene: register.json metrics, stage times, where to rerun", ""]
    for r in rows:
        metrics = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                            for k, v in r.get("register", {}).items())
        lines.append(f"- seed {r['seed']} ({r['split']}, {r['design']}): **{r.get('verdict')}**"
                     + (f", worst {r['worst_photo']}" if r.get("worst_photo") else "")
                     + f". register.json: {metrics or '(none)'}. stage s: {r.get('stage_s', {})}, "
                     f"render {r.get('render_s')} s. "
                     f"capture `{r.get('capture', '')}`, run `{r.get('run', '')}`"
                     + (f". message: `{r['refused']}`" if r.get("refused") else ""))
    if notes:
        lines += ["", notes.strip()]
    return "\n".join(lines) + "\n"


def write_outputs(rows: list[dict], json_path: Path, md_path: Path, title: str, notes: str = "") -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(rows, indent=1))
    tmp.replace(json_path)
    tmp = md_path.with_name(md_path.name + ".tmp")
    tmp.write_text(markdown(rows, title, notes))
    tmp.replace(md_path)


def rescore(rows: list[dict]) -> list[dict]:
    """The rows again, their scores and register metrics re-read from the runs on disk
    (after a change of the scoring; the stages are not run)."""
    out = []
    for row in rows:
        row = dict(row)
        run_dir = Path(row["run"]) if row.get("run") else None
        if run_dir is not None and (run_dir.parent / "truth.json").is_file():
            truth = json.loads((run_dir.parent / "truth.json").read_text())
            if row.get("exit") == 0 and (run_dir / "cameras.json").is_file():
                row.update(score_run(run_dir, truth))
            row["register"] = register_metrics(run_dir)
            try:
                row.update(sfm_errors(run_dir, truth))
            except Exception as exc:  # a diagnostic column must not cost the row
                row["sfm_error"] = f"{type(exc).__name__}: {exc}"[:120]
            row["verdict"] = verdict(row)
        out.append(row)
    return out


def run(quick: bool = False, seeds: Sequence[tuple[int, str]] | None = None, cache: Path = CACHE,
        json_path: Path | None = None, md_path: Path | None = None, fresh: bool = False,
        notes: str = "") -> list[dict]:
    """Rows of the scenes `seeds` ((seed, split) pairs; default: the report split, its
    first two with `quick`), written after each scene to json_path and md_path (default
    CACHE/rows.json and CACHE/table.md)."""
    if seeds is None:
        seeds = seeds_of("report")[:2] if quick else seeds_of("report")
    json_path = json_path or cache / "rows.json"
    md_path = md_path or cache / "table.md"
    rows = []
    for seed, split in seeds:
        try:
            row = run_scene(seed, split, cache, fresh)
        except Exception as exc:  # the bench's own failure on one scene is that scene's row
            row = {"seed": seed, "split": split, "design": "?", "exit": "bench", "verdict": "error",
                   "refused": f"{type(exc).__name__}: {exc}"[:160]}
        rows.append(row)
        print(json.dumps(table_row(row)), flush=True)
        write_outputs(rows, json_path, md_path, "Generalization suite: linearize, pose, register", notes)
    return [table_row(r) for r in rows]


def main(argv: Sequence[str] | None = None) -> int:
    from bench.__main__ import print_table

    parser = argparse.ArgumentParser(prog="python -m bench.generalize", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", help="these seeds instead of a split")
    parser.add_argument("--split", default="report", choices=("tune", "report", "all"))
    parser.add_argument("--cache", type=Path, default=CACHE, help="renders, captures and runs, one folder per seed")
    parser.add_argument("--json", type=Path, help="rows as JSON (default CACHE/rows.json)")
    parser.add_argument("--md", type=Path, help="markdown table (default CACHE/table.md)")
    parser.add_argument("--fresh", action="store_true", help="rerun linearize and pose too")
    parser.add_argument("--notes", type=Path, help="a markdown file appended to the table (observations)")
    parser.add_argument("--rescore", type=Path, metavar="ROWS_JSON",
                        help="run nothing: re-read the runs of these rows, rewrite --json and --md")
    args = parser.parse_args(argv)
    notes = args.notes.read_text() if args.notes else ""
    if args.rescore:
        rows = rescore(json.loads(args.rescore.read_text()))
        write_outputs(rows, args.json or args.rescore, args.md or args.rescore.with_suffix(".md"),
                      "Generalization suite: linearize, pose, register", notes)
        print_table("generalize", [table_row(r) for r in rows])
        return 0
    seeds = [(s, split_of(s)) for s in args.seeds] if args.seeds else seeds_of(args.split)
    rows = run(seeds=seeds, cache=args.cache, json_path=args.json, md_path=args.md, fresh=args.fresh, notes=notes)
    print_table("generalize", rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
