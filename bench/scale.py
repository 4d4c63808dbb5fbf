"""Benchmark at real camera sizes (issue 20): time and peak memory of each stage on
captures of 12, 25 and 50 photos of 6 MP and 24 MP, the exponent of each stage's cost
in photos and in pixels, and the end-to-end total.

The captures are synthetic and **upsampled**: fixtures.cases' "default" scene rendered
by Mitsuba at 600 x 400 with 50 views (8 spp), each view linearized, upsampled by an
integer factor (5: 3000 x 2000, 6 MP; 10: 6000 x 4000, 24 MP; fixtures.upsample, which
scales the intrinsics exactly) and simulated again as a DNG (fixtures.rawsim, fresh
noise). They have a real capture's size, exposure and noise but not its detail (the
scene is blurred at 600 x 400), which flatters SIFT's feature count and nothing else
timed here. The 12- and 25-photo captures are the first photos of the 50.

Each stage runs as its own `python -m pipeline <stage> --force -q` child process (the
report as `python -m pipeline report OUT`, what `pipeline run` writes last); the
peak memory is the largest sum of resident memory over that process and its children
(linearize's worker processes), sampled every 0.2 s. A stage that fails or passes its
timeout ends the row (the later stages need its outputs): the row says so.

    python -m bench scale [--quick]                     every row, smallest first
    python -m bench.scale --size 24MP --photos 50       one row, appended to rows.jsonl
    python -m bench.scale --table                       the markdown table of rows.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench.stability import SCRATCH, synthetic_capture
from bench.stages import power_law_fit
from fixtures.cases import CASES

ROOT = Path(__file__).resolve().parents[1]
WORK = SCRATCH / "scale"
ROWS = WORK / "rows.jsonl"
RENDER = (400, 600)
"""(height, width) of the Mitsuba render that is upsampled."""
VIEWS = 50
SIZES = {"6MP": 5, "24MP": 10}
"""Name -> integer upsampling factor of the 600 x 400 render."""
COUNTS = (12, 25, 50)
QUICK_SIZES = {"0.24MP": 1, "0.96MP": 2}
QUICK_COUNTS = (6, 12)
STAGES = ("linearize", "pose", "register", "gather", "estimate", "report")
"""In `pipeline run`'s order; report is the HTML report that run writes last."""
RECORDS = {"linearize": "linear/linearize.json", "pose": "pose/pose.json", "register": "register/register.json",
           "gather": "gather/gather.json", "estimate": "estimate/estimate.json"}


def source_capture() -> tuple[Path, Path]:
    """The 600 x 400 render of VIEWS views (cached under WORK/rendered)."""
    case = dataclasses.replace(CASES["default"], name=f"scale_{RENDER[1]}x{RENDER[0]}_{VIEWS}", views=VIEWS, spp=8,
                               image_size=RENDER, background_spp=8)
    return synthetic_capture(case, WORK / "rendered", given_poses=False)


def upsampled_capture(size: str, factor: int, count: int | None = None) -> Path:
    """The first `count` (all VIEWS when None) photos upsampled by `factor`, made once
    (photos already there are kept, so an interrupted generation resumes)."""
    from fixtures.upsample import copy_capture_layout, upsample_capture_raw

    src, _ = source_capture()
    dst = WORK / "captures" / f"{size}_all"
    photos = sorted((src / "photos").glob("*.dng"))
    if not (dst / "capture.toml").is_file():
        copy_capture_layout(src, dst, factor)
    missing = [p for p in photos[:count] if not (dst / "photos" / p.name).is_file()]
    for p in missing:
        # One photo at a time into a temporary folder, moved when written.
        tmp = WORK / "captures" / f".{size}_tmp"
        upsample_capture_raw(src, tmp, factor, photos=[p], seed=photos.index(p))
        os.replace(tmp / "photos" / p.name, dst / "photos" / p.name)
        shutil.rmtree(tmp)
    return dst


def subset(size: str, factor: int, count: int) -> Path:
    """The first `count` photos of the upsampled capture (hard links), with its layout."""
    full = upsampled_capture(size, factor, count)
    dst = WORK / "captures" / f"{size}_{count}"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(full, dst, ignore=shutil.ignore_patterns("photos"))
    (dst / "photos").mkdir()
    for p in sorted((full / "photos").glob("*.dng"))[:count]:
        os.link(p, dst / "photos" / p.name)
    return dst


def _tree_rss(proc) -> int:
    import psutil

    try:
        procs = [proc] + proc.children(recursive=True)
    except psutil.NoSuchProcess:
        return 0
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total


def run_stage(stage: str, cap: Path, out: Path, timeout_s: float, options: list[str]) -> dict:
    """One stage in a child process: wall time, peak resident memory of its process tree,
    status (ran, failed: <last stderr line>, timeout) and the stage's record counts."""
    import psutil

    cmd = ([sys.executable, "-m", "pipeline", "report", str(out), "-q"] if stage == "report" else
           [sys.executable, "-m", "pipeline", stage, str(cap), "--out", str(out), "--force", "-q", *options])
    log = out / f"bench_{stage}.log"
    out.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as err:
        t0 = time.perf_counter()
        child = subprocess.Popen(cmd, cwd=ROOT, stdout=err, stderr=subprocess.STDOUT)
        watched = psutil.Process(child.pid)
        peak = [0]
        done = threading.Event()

        def sample():
            while not done.is_set():
                peak[0] = max(peak[0], _tree_rss(watched))
                done.wait(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            code = child.wait(timeout=timeout_s)
            status = "ran" if code == 0 else "failed"
        except subprocess.TimeoutExpired:
            for p in watched.children(recursive=True) + [watched]:
                try:
                    p.kill()
                except psutil.NoSuchProcess:
                    pass
            child.wait()
            status = f"timeout after {timeout_s:.0f} s"
        wall = time.perf_counter() - t0
        done.set()
        sampler.join()
    if status == "failed":
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        status = "failed: " + (lines[-1][:200] if lines else "no output")
    return {"stage": stage, "status": status, "wall_s": round(wall, 2), "peak_rss_mb": round(peak[0] / 2 ** 20)}


def measure_row(size: str, factor: int, count: int, timeout_s: float = 3600.0,
                stages: tuple[str, ...] = STAGES, keep: bool = False) -> list[dict]:
    """Every stage of one capture, in order, until one does not run."""
    cap = subset(size, factor, count)
    out = WORK / "runs" / f"{size}_{count}"
    if out.exists():
        shutil.rmtree(out)
    h, w = RENDER[0] * factor, RENDER[1] * factor
    rows = []
    for stage in stages:
        r = run_stage(stage, cap, out, timeout_s, [])
        r.update(size=size, image=f"{w}x{h}", photos=count, mpixel=round(count * w * h / 1e6, 1),
                 upsampled_from=f"{RENDER[1]}x{RENDER[0]}",
                 date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), commit=_commit())
        if stage in ("linearize", "pose") and r["status"] == "ran":
            r["mpixel_per_s"] = round(count * w * h / 1e6 / r["wall_s"], 3)
        if stage == "pose" and r["status"] == "ran":
            r["sfm_errors"] = sfm_errors(out / "pose" / "sparse", source_capture()[1])
        if stage == "register" and r["status"] == "ran":
            from bench.pose import pose_errors

            r["camera_errors"] = pose_errors(out / "cameras.json", json.loads(source_capture()[1].read_text()))
        if stage == "estimate" and r["status"] == "ran":
            from pipeline.score import score

            scored = score(out, source_capture()[1])
            r["material_errors"] = scored.get("material")
        record = out / RECORDS[stage] if stage in RECORDS else None  # the report keeps no record
        if record is not None and record.is_file():
            result = json.loads(record.read_text()).get("result", {})
            r["counts"] = result.get("counts", {})
            r["seconds"] = {k: round(v, 2) for k, v in result.get("metrics", {}).items()
                            if k.startswith("seconds") and isinstance(v, (int, float))}
        rows.append(r)
        print(json.dumps(r), flush=True)
        if r["status"] != "ran":
            break
    if not keep:
        # 24 MP linear photos are 0.7 GB each: the disk holds one run at a time.
        shutil.rmtree(out, ignore_errors=True)
    return rows


def sfm_errors(sparse: Path, truth_path: Path) -> dict:
    """COLMAP's model against the truth cameras, before register: per registered photo the
    rotation error (deg) after the one world rotation that fits all best (orthogonal
    Procrustes), and the camera-centre error (% of the object size) after the similarity
    that fits the centres best (Umeyama); RMS and largest of each."""
    import numpy as np
    import pycolmap

    truth = json.loads(Path(truth_path).read_text())
    ref = {Path(c["photo"]).stem: (np.asarray(c["R"]), np.asarray(c["t"]))
           for c in truth["cameras"]}
    rec = pycolmap.Reconstruction(str(sparse))
    est = {}
    for im in rec.images.values():
        if im.has_pose and Path(im.name).stem in ref:
            pose = im.cam_from_world()
            est[Path(im.name).stem] = (pose.rotation.matrix(), np.asarray(pose.translation))
    names = sorted(est)
    u, _, vt = np.linalg.svd(sum(est[n][0].T @ ref[n][0] for n in names))
    q = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    rot = [np.degrees(np.arccos(np.clip((np.trace((est[n][0] @ q).T @ ref[n][0]) - 1) / 2, -1, 1)))
           for n in names]
    a = np.array([-est[n][0].T @ est[n][1] for n in names])
    b = np.array([-ref[n][0].T @ ref[n][1] for n in names])
    am, bm = a - a.mean(0), b - b.mean(0)
    u, s, vt = np.linalg.svd(bm.T @ am)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / np.sum(am ** 2)
    centre = 100 * np.linalg.norm(scale * am @ r.T - bm, axis=1) / truth["object_size"]
    return {"registered": len(names),
            "rot_rms_deg": round(float(np.sqrt(np.mean(np.square(rot)))), 4),
            "rot_max_deg": round(float(np.max(rot)), 4),
            "centre_rms_pct": round(float(np.sqrt(np.mean(centre ** 2))), 4),
            "centre_max_pct": round(float(np.max(centre)), 4)}


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip()
    except OSError:
        return "?"


def exponent_rows(rows: list[dict]) -> list[dict]:
    """Per stage (and the total of the stages that ran), the exponent b of wall_s ~ a x^b
    over photos (at each size) and over pixels per photo (at each photo count)."""
    out = []
    totals: dict[tuple[str, int], float] = {}
    ran: dict[tuple[str, int], set] = {}
    for r in rows:
        key = (r["size"], r["photos"])
        ran.setdefault(key, set())
        if r.get("status") == "ran":
            totals[key] = totals.get(key, 0.0) + r["wall_s"]
            ran[key].add(r["stage"])
    # A total is compared only with totals of the same stages.
    common = set(STAGES)
    for stages in ran.values():
        common &= stages
    totals = {k: v for k, v in totals.items() if ran[k] == common}
    for stage in STAGES + ("total",):
        pts = {}
        for r in rows:
            if stage == "total" or (r.get("stage") == stage and r.get("status") == "ran"):
                w, h = map(int, r["image"].split("x"))
                wall = totals.get((r["size"], r["photos"])) if stage == "total" else r["wall_s"]
                if wall:
                    pts[(r["size"], r["photos"])] = (w * h, r["photos"], wall)
        for label, group, x in (("photos", 0, 1), ("pixels", 1, 0)):
            series: dict = {}
            for key, p in pts.items():
                series.setdefault(key[group], []).append(p)
            for name, ps in sorted(series.items()):
                xs = [p[x] for p in ps]
                if len(set(xs)) < 2:
                    continue
                b, a = power_law_fit(xs, [p[2] for p in ps])
                out.append({"stage": stage, "over": label, "at": name, "exponent": round(b, 2),
                            "points": len(ps)})
    return out


def read_rows() -> list[dict]:
    """rows.jsonl, the latest row of each (size, photos, stage) when one was measured again."""
    if not ROWS.is_file():
        return []
    latest = {}
    for line in ROWS.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            latest[(r["size"], r["photos"], r["stage"])] = r
    return list(latest.values())


def markdown(rows: list[dict]) -> str:
    """The stage table (seconds, peak GB) and the exponents, as markdown."""
    lines = ["| capture (upsampled from 600x400) | " + " | ".join(STAGES) + " | total of stages that ran | commit |",
             "| --- |" + " --- |" * (len(STAGES) + 2)]
    by_capture: dict[tuple[str, int], dict] = {}
    for r in rows:
        by_capture.setdefault((r["image"], r["photos"]), {})[r["stage"]] = r
    for (image, photos), stages in sorted(by_capture.items(), key=lambda kv: (int(kv[0][0].split("x")[0]), kv[0][1])):
        cells, total = [], 0.0
        for s in STAGES:
            r = stages.get(s)
            if r is None:
                cells.append("-")
                continue
            cell = f"{r['wall_s']:.0f} s, {r['peak_rss_mb'] / 1024:.1f} GB"
            if r["status"] != "ran":
                cell += f" ({r['status'][:80]})"
            else:
                total += r["wall_s"]
            cells.append(cell)
        commits = sorted({r["commit"] for r in stages.values()})
        lines.append(f"| {photos} x {image} | " + " | ".join(cells) + f" | {total:.0f} s | {', '.join(commits)} |")
    exps = exponent_rows(rows)
    if exps:
        lines += ["", "| stage | over | at | exponent | points |", "| --- | --- | --- | --- | --- |"]
        lines += [f"| {e['stage']} | {e['over']} | {e['at']} | {e['exponent']:.2f} | {e['points']} |" for e in exps]
    return "\n".join(lines)


def run(quick: bool = False) -> list[dict]:
    """Every row, smallest first, then the exponent rows."""
    sizes, counts = (QUICK_SIZES, QUICK_COUNTS) if quick else (SIZES, COUNTS)
    rows = []
    for size, factor in sizes.items():
        for count in counts:
            rows += measure_row(size, factor, count)
    return rows + exponent_rows(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", choices=sorted({**SIZES, **QUICK_SIZES}))
    parser.add_argument("--photos", type=int)
    parser.add_argument("--stages", default=",".join(STAGES), help="comma-separated, in order")
    parser.add_argument("--timeout", type=float, default=3600.0, help="seconds per stage")
    parser.add_argument("--prepare", action="store_true", help="only make the capture of --size (--photos photos)")
    parser.add_argument("--table", action="store_true", help="print the markdown table of rows.jsonl")
    args = parser.parse_args(argv)
    if args.table:
        print(markdown(read_rows()))
        return 0
    factor = {**SIZES, **QUICK_SIZES}[args.size]
    if args.prepare:
        print(upsampled_capture(args.size, factor, args.photos))
        return 0
    rows = measure_row(args.size, factor, args.photos, args.timeout, tuple(args.stages.split(",")))
    WORK.mkdir(parents=True, exist_ok=True)
    with open(ROWS, "a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
