"""Benchmark of the stages: time, peak memory and throughput of each stage on a larger
synthetic capture, and how the total time grows with the number of photos and with the
pixels per photo (the exponent of a log-log least-squares fit).

The captures are fixtures.cases' "default" case rendered by fixtures.generate at other
photo sizes and view counts, cheaply (low spp: the timings do not depend on render
noise), into bench/out/stages/ (gitignored). Every run is the whole pipeline
(`python -m pipeline run`, in a child process so that each run's peak memory is its
own), COLMAP poses included; when pose or register fails on a capture (too few photos,
too few features), the row says so and the remaining stages run from the true cameras,
so that gather and estimate are still timed.

Throughput, per stage: linearize, pose and register in Mpixel/s of input photos;
gather in primary rays/s (one per pixel) and gathered samples/s, with the shadow rays/s
it reports; estimate in fit samples/s. Peak memory is run.json's per-stage peak resident
set (VmHWM after a reset at the stage's start, pipeline.run.Measure).

Series (quick / default / --full):
- photos: N photos of one size, N in PHOTO_COUNTS; the photos are the first N of one render;
- pixels: a fixed number of photos at each size of PIXEL_SIZES.
The exponent b of wall_s ~ a x^b is fitted over each series (`power_law_fit`), for the
total and for every stage (a stage's own fit uses only its runs that ran, not failed).

    python -m bench stages [--quick]          python -m bench.stages --full
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench.stability import SCRATCH, subset_capture, synthetic_capture
from fixtures.cases import CASES
from core.files import read_json

ROOT = Path(__file__).resolve().parents[1]

CONFIGS = {
    # name: (photo series (height, width), photo counts), (pixel series sizes, photos), spp
    "quick": {"photo_size": (240, 320), "photo_counts": (3, 6, 12),
              "pixel_sizes": ((240, 320), (360, 480), (480, 640)), "pixel_photos": 6, "spp": 8},
    "default": {"photo_size": (480, 640), "photo_counts": (6, 12, 24),
                "pixel_sizes": ((240, 320), (480, 640), (960, 1280)), "pixel_photos": 8, "spp": 8},
    "full": {"photo_size": (2000, 3000), "photo_counts": (12, 24, 48),
             "pixel_sizes": ((500, 750), (1000, 1500), (2000, 3000)), "pixel_photos": 12, "spp": 4},
}
"""Series per mode; "full" is issue 9's 48 photos of 6 MP."""
STAGES = ("linearize", "pose", "register", "gather", "estimate")


def power_law_fit(x, y) -> tuple[float, float]:
    """Exponent b and prefactor a of y = a x^b by least squares on log y = log a + b log x.

    x, y: (n,) positive numbers, n >= 2, at least two distinct x. Returns (b, a).
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
        raise ValueError(f"power_law_fit needs two (n,) arrays with n >= 2, got {x.shape} and {y.shape}")
    if np.any(x <= 0) or np.any(y <= 0) or not np.all(np.isfinite(x) & np.isfinite(y)):
        raise ValueError("power_law_fit needs positive finite values")
    if np.ptp(x) == 0:
        raise ValueError("power_law_fit needs at least two distinct x")
    design = np.stack([np.ones_like(x), np.log(x)], axis=1)
    (log_a, b), *_ = np.linalg.lstsq(design, np.log(y), rcond=None)
    return float(b), float(np.exp(log_a))


def _render(size: tuple[int, int], views: int, spp: int, root: Path) -> tuple[Path, Path]:
    h, w = size
    case = dataclasses.replace(CASES["default"], name=f"stages_{w}x{h}_{views}", views=views, spp=spp,
                               image_size=size, background_spp=spp)
    return synthetic_capture(case, root / "rendered", given_poses=False)


def _pipeline(cap: Path, out: Path) -> dict:
    """`python -m pipeline run` in a child process: its run.json, with the return code."""
    cmd = [sys.executable, "-m", "pipeline", "run", "-q", str(cap), "--out", str(out), "--force", "--no-report"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    data = read_json(out / "run.json") if (out / "run.json").is_file() else {}
    data["returncode"] = proc.returncode
    data["stderr_tail"] = proc.stderr.strip().splitlines()[-1:] if proc.returncode else []
    return data


def measure_capture(cap: Path, out: Path) -> dict:
    """One whole run; when it fails at pose or register, the stages from the failed one
    on are taken from a second run from the true cameras (marked given_poses)."""
    data = _pipeline(cap, out)
    stages = dict(data.get("stages", {}))
    failed = next((n for n in STAGES if stages.get(n, {}).get("status") == "failed"), None)
    if failed is None and data["returncode"] == 0:
        return {"status": "ok", "stages": stages}
    message = (data.get("errors") or [{}])[-1].get("message") or " ".join(data["stderr_tail"])
    status = f"{failed or 'run'} failed: {message}"
    if failed not in ("pose", "register"):
        return {"status": status, "stages": stages}
    toml = (cap / "capture.toml").read_text()
    (cap / "capture.toml").write_text(toml + '\n[poses]\npath = "cameras.json"\n')
    try:
        rest = _pipeline(cap, out.with_name(out.name + "_given_poses"))
    finally:
        (cap / "capture.toml").write_text(toml)
    for name in STAGES[STAGES.index(failed) + 1:]:
        if name in rest.get("stages", {}):
            stages[name] = dict(rest["stages"][name], given_poses=True)
    return {"status": status, "stages": stages}


def _stage_rows(label: str, photos: int, size: tuple[int, int], measured: dict) -> list[dict]:
    h, w = size
    mpix = photos * w * h / 1e6
    rows = []
    for name in STAGES:
        s = measured["stages"].get(name)
        if s is None:
            continue
        wall = max(float(s.get("wall_s", 0.0)), 1e-9)
        row = {"series": label, "photos": photos, "image": f"{w}x{h}", "stage": name,
               "status": s.get("status"), "given_poses": bool(s.get("given_poses", False)),
               "wall_s": wall, "peak_rss_mb": s.get("peak_rss_mb")}
        counts, metrics = s.get("counts") or {}, s.get("metrics") or {}
        if name in ("linearize", "pose", "register"):
            row["mpixel_per_s"] = mpix / wall
        if name == "gather":
            row["rays_per_s"] = mpix * 1e6 / wall
            if "candidates" in counts:
                row["samples_per_s"] = counts["candidates"] / wall
            if "shadow_rays_per_second" in metrics:
                row["shadow_rays_per_s"] = metrics["shadow_rays_per_second"]
        if name == "estimate" and "fit_samples" in counts:
            row["samples_per_s"] = counts["fit_samples"] / wall
        rows.append(row)
    return rows


def _total(measured: dict) -> float:
    return float(sum(s.get("wall_s", 0.0) for s in measured["stages"].values()))


def run(quick: bool = False, mode: str | None = None) -> list[dict]:
    """Per-stage rows of every capture of both series, then the exponent rows (exponent_rows)."""
    mode = mode or ("quick" if quick else "default")
    conf = CONFIGS[mode]
    root = SCRATCH / f"stages_{mode}"
    rows: list[dict] = []
    photo_cap, photo_truth = _render(conf["photo_size"], max(conf["photo_counts"]), conf["spp"], root)
    truth_cams = read_json(photo_truth)["cameras"]
    for n in conf["photo_counts"]:
        cap = subset_capture(photo_cap, root / "captures" / f"photos_{n}", n, truth_cams, given_poses=False)
        measured = measure_capture(cap, root / "runs" / f"photos_{n}")
        rows += _stage_rows("photos", n, conf["photo_size"], measured)
        rows.append({"series": "photos", "photos": n, "image": "x".join(map(str, conf["photo_size"][::-1])),
                     "stage": "total", "status": measured["status"], "wall_s": _total(measured)})
    for size in conf["pixel_sizes"]:
        cap, truth = _render(size, conf["pixel_photos"], conf["spp"], root)
        cap = subset_capture(cap, root / "captures" / f"pixels_{size[1]}x{size[0]}", conf["pixel_photos"],
                             read_json(truth)["cameras"], given_poses=False)
        measured = measure_capture(cap, root / "runs" / f"pixels_{size[1]}x{size[0]}")
        rows += _stage_rows("pixels", conf["pixel_photos"], size, measured)
        rows.append({"series": "pixels", "photos": conf["pixel_photos"], "image": f"{size[1]}x{size[0]}",
                     "stage": "total", "status": measured["status"], "wall_s": _total(measured)})
    return rows + exponent_rows(rows)


def exponent_rows(rows: list[dict]) -> list[dict]:
    """Per series, the exponent b of wall_s ~ a x^b of the total and of every stage
    (x: photos for the photo series, pixels per photo for the pixel series)."""
    out = []
    for label in ("photos", "pixels"):
        for stage in ("total",) + STAGES:
            pts = []
            for r in rows:
                if r.get("series") != label or r.get("stage") != stage or "fit" in r or r.get("wall_s", 0) <= 0:
                    continue
                # A stage's own scaling only from its real runs: not failed, and not the
                # instant "given poses" copies of pose and register.
                if stage != "total" and (r.get("status") != "ran" or r.get("given_poses")
                                         and stage in ("pose", "register")):
                    continue
                w, h = map(int, r["image"].split("x"))
                pts.append((r["photos"] if label == "photos" else w * h, r["wall_s"]))
            if len({x for x, _ in pts}) < 2:
                out.append({"series": label, "stage": stage, "fit": "fewer than 2 runs finished: no exponent"})
                continue
            x, y = zip(*pts)
            b, a = power_law_fit(x, y)
            out.append({"series": label, "stage": stage, "fit": f"wall_s ~ {a:.3g} x^{b:.2f}", "exponent": b,
                        "x": list(x), "wall_s": list(y)})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--full", action="store_true", help="issue 9's size: up to 48 photos of 6 MP")
    args = parser.parse_args(argv)
    mode = "full" if args.full else ("quick" if args.quick else "default")
    for row in run(mode=mode):
        print(json.dumps(row, default=str), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
