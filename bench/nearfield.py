"""Near-field light (issue 19): the material's errors under the distant-only model
(occluded directions dark, estimate.near_field = false) against the near-field model, and
the re-renderings' residual in the lower half of the object (which faces the cards, the
pedestal or, in a bowl, the object itself), from the true cameras.

    python -m bench.nearfield [CAPTURE:TRUTH ...] [--work DIR] [--markdown]

Without arguments: the committed glossy spheres over cards (default, its direct-light
diagnostic default_direct, glossy_known). `CAPTURE:TRUTH` adds other captures, e.g. those
of `python -m fixtures.scenes 29 5` (a bowl on a pedestal, a sphere on a pedestal). Each
capture is copied with its true cameras (fixtures.posed), run once to the end (linearize,
gather, estimate, report), and its estimate run again with near_field = false on the same
gather. Residuals: per object pixel whose world z is below the object's mid-height, of
every view, the photo minus the re-rendering; `lower_rel_rms` is the RMS over the photo's
RMS, `lower_z_rms` the RMS of residual / sqrt(linearize's variance) (1 at the sensor's
noise; the fixtures' render noise adds about 1.6x in variance, fixtures/README.md), and
`lower_mean_rel` the mean residual over the mean photo (the sign of the bias: > 0 the
photos are brighter than the model).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CASES = ("default", "default_direct", "glossy_known")


def _run(args: list[str], log: Path) -> None:
    with open(log, "a") as f:
        done = subprocess.run([sys.executable, "-m", "pipeline", *args], stdout=f, stderr=subprocess.STDOUT,
                              cwd=ROOT)
    if done.returncode:
        raise RuntimeError(f"pipeline {' '.join(args)} failed (exit {done.returncode}); see {log}")


def lower_half_residual(out: Path) -> dict:
    """Residual statistics of the re-renderings on the lower half of the object (module
    docstring), and upper_z_rms, the same z RMS over the upper half (the level the lower half
    reaches when the light from below is modelled)."""
    from core.files import read_exr
    from core.linear import read_linear
    from core.viewmap import map_stride, photo_size, read_view_map, to_photo, view_maps

    # Each map read once: its valid pixels and their height, over the photo's pixels.
    per_map = []
    for m in view_maps(out / "gather" / "maps"):
        with read_view_map(m) as z:
            t, size = map_stride(z), photo_size(z)
            valid = to_photo(np.asarray(z["valid"]), t, size)
            height = to_photo(np.asarray(z["position"])[..., 2], t, size)
            on_object = np.asarray(z["position"])[np.asarray(z["object"])][:, 2]
        per_map.append((m.stem, valid, height, on_object))
    z_all = np.concatenate([z for *_, z in per_map])
    mid = 0.5 * (float(z_all.min()) + float(z_all.max()))
    parts = {"lower": ([], [], []), "upper": ([], [], [])}
    for name, valid, height, _ in per_map:
        lin = read_linear(out / "linear" / f"{name}.exr")
        render = read_exr(out / "estimate" / "render" / f"{name}.exr")[0][..., :3]
        low = height < mid
        for half, sel in (("lower", valid & low & lin.mask), ("upper", valid & ~low & lin.mask)):
            res, var, photo = parts[half]
            res.append((lin.rgb - render)[sel])
            var.append(lin.variance[sel])
            photo.append(lin.rgb[sel])
    r, v, p = (np.concatenate(x) for x in parts["lower"])
    ru, vu, _ = (np.concatenate(x) for x in parts["upper"])
    return {"lower_rel_rms": float(np.sqrt(np.mean(r ** 2)) / np.sqrt(np.mean(p ** 2))),
            "lower_z_rms": float(np.sqrt(np.mean(r ** 2 / np.maximum(v, 1e-30)))),
            "lower_mean_rel": float(r.mean() / p.mean()), "lower_pixels": int(len(r)),
            "upper_z_rms": float(np.sqrt(np.mean(ru ** 2 / np.maximum(vu, 1e-30))))}


def bench_capture(capture: Path, truth: Path, work: Path) -> list[dict]:
    """Rows (model distant / near) for one capture."""
    from fixtures.posed import posed_copy
    from pipeline.score import score

    name = capture.name if capture.name != "capture" else capture.parent.name
    base = work / name
    if base.exists():
        shutil.rmtree(base)
    cap = posed_copy(capture, base / "capture", truth=truth)
    log = base / "log.txt"
    near_out, far_out = base / "near", base / "distant"
    _run(["run", str(cap), "--out", str(near_out)], log)
    far_out.mkdir(parents=True)
    for part in ("cameras.json", "linear", "gather"):
        src = near_out / part
        (shutil.copytree if src.is_dir() else shutil.copy)(src, far_out / part)
    t0 = time.perf_counter()
    _run(["estimate", str(cap), "--out", str(far_out), "--set", "estimate.near_field=false"], log)
    seconds_far = time.perf_counter() - t0
    truth_data = json.loads(truth.read_text())
    rows = []
    for model, out, secs in (("distant", far_out, seconds_far), ("near", near_out, None)):
        sc = score(out, truth)
        mat = sc.get("material", {})
        est = json.loads((out / "estimate" / "estimate.json").read_text())
        timings = est.get("timings", {})
        depth = truth_data.get("max_depth")
        if depth is None:  # fixtures/scenes.py names it in the generator string only
            found = re.search(r"max_depth (\d+)", truth_data.get("generator", ""))
            depth = int(found.group(1)) if found else 2
        row = {"capture": name, "max_depth": depth, "model": model,
               "kd_pct": mat.get("kd_rel_pct"), "ks_pct": mat.get("ks_rel_pct"),
               "roughness_pct": mat.get("roughness_rel_pct"), "ior_pct": mat.get("ior_rel_pct"),
               "lighting_l2": sc.get("lighting", {}).get("rel_l2"),
               "estimate_s": timings.get("total"), **lower_half_residual(out)}
        material = json.loads((out / "material.json").read_text())
        row["not_identified"] = [k for k, v in material.get("identifiable", {}).items() if not v]
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    cols = ["capture", "max_depth", "model", "kd_pct", "ks_pct", "roughness_pct", "ior_pct", "lower_rel_rms",
            "lower_z_rms", "lower_mean_rel", "estimate_s", "not_identified"]
    fmt = lambda v: "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else  # noqa: E731
                                           ", ".join(v) if isinstance(v, list) else str(v))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def run(quick: bool = False, extra: list[tuple[Path, Path]] = (), work: Path | None = None) -> list[dict]:
    cases = [(ROOT / "fixtures" / "captures" / c, ROOT / "fixtures" / "truth" / f"{c}.json")
             for c in (DEFAULT_CASES[:1] if quick else DEFAULT_CASES)]
    cases = [c for c in cases if c[0].is_dir() and c[1].is_file()] + list(extra)
    work = work or Path("/tmp") / "bench-nearfield"
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for capture, truth in cases:
        rows += bench_capture(capture, truth, work)
        print(markdown(rows[-2:]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.nearfield", description=__doc__.split("\n\n")[0])
    parser.add_argument("captures", nargs="*", help="CAPTURE:TRUTH pairs (capture dir, truth json)")
    parser.add_argument("--no-fixtures", action="store_true", help="only the captures given")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench-nearfield"))
    parser.add_argument("--json", type=Path, help="write the rows here")
    args = parser.parse_args(argv)
    extra = [(Path(a.split(":")[0]), Path(a.split(":")[1])) for a in args.captures]
    if args.no_fixtures:
        args.work.mkdir(parents=True, exist_ok=True)
        rows = [r for c, t in extra for r in bench_capture(c, t, args.work)]
    else:
        rows = run(extra=extra, work=args.work)
    print(markdown(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
