"""gather on a grid against every pixel, at a size where it matters (issue 20).

The default fixture's 12 photos upsampled by FACTOR (fixtures.upsample: 2560 x 1920, 4.9 MP
at 8, fresh sensor noise) with the truth cameras scaled with them as given poses. linearize
and register run once; then gather and estimate twice on the same linear photos: tracing
every pixel, every second pixel (what the defaults give 4.9 MP photos) and every fourth
(gather.trace_max_pixels set to the grid's size, trace_oversample off); and
the same run on the capture at a quarter of the pixels (upsampled by FACTOR / 2), whose
material should agree with the full size's within their standard errors (issue 20's "same
answers": the largest z over kd, ks, roughness and ior, per channel).
Each stage is a `python -m pipeline <stage>` child (bench.scale.run_stage: wall time, peak
memory of its process tree); the material is scored against the truth (`pipeline.score`),
and the maps' size on disk is summed.

    python -m bench.gather_grid [--factor 8] [--markdown]   (`python -m bench --quick`: factor 4)
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from bench.scale import run_stage
from bench.stability import SCRATCH
from fixtures.posed import give_poses
from fixtures.upsample import scaled_cameras, upsample_capture_raw

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "fixtures" / "captures" / "default"
TRUTH = ROOT / "fixtures" / "truth" / "default.json"
WORK = SCRATCH / "gather_grid"
FIXTURE_SIZE = (240, 320)


def capture(factor: int) -> Path:
    """The upsampled copy with the truth cameras as given poses (cached under WORK)."""
    cap = WORK / f"default_x{factor}"
    if not (cap / "cameras.json").is_file():
        if cap.exists():
            shutil.rmtree(cap)
        upsample_capture_raw(FIXTURE, cap, factor, seed=1)
        give_poses(cap, scaled_cameras(json.loads(TRUTH.read_text())["cameras"], factor))
    return cap


def _measure(cap: Path, factor: int, mode: str, options: list[str], log) -> dict:
    """gather and estimate of one mode on the linear photos of `cap` (linearized once)."""
    from core.files import read_json
    from pipeline.score import score

    base = WORK / f"run_x{factor}"
    if not (base / "cameras.json").is_file():
        for stage in ("linearize", "register"):
            log(run_stage(stage, cap, base, 3600, []))
    out = WORK / f"run_x{factor}_{mode.replace(' ', '_')}"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / "linear").symlink_to(base / "linear")
    shutil.copy(base / "cameras.json", out / "cameras.json")
    gather = run_stage("gather", cap, out, 3600, options)
    estimate = run_stage("estimate", cap, out, 3600, options)
    views = read_json(out / "gather" / "gather.json")["views"]
    maps_mb = sum(p.stat().st_size for p in (out / "gather" / "maps").glob("*.npz")) / 2 ** 20
    ran = estimate["status"] == "ran"
    material = read_json(out / "material.json") if ran else {}
    return {"mode": mode, "size": f"{FIXTURE_SIZE[1] * factor} x {FIXTURE_SIZE[0] * factor}",
            "trace_stride": sorted({v["trace_stride"] for v in views}), "gather": gather, "estimate": estimate,
            "maps_mb": round(maps_mb), "scores": score(out, TRUTH).get("material", {}) if ran else {},
            "material": {k: material.get(k) for k in ("kd", "ks", "roughness", "ior", "uncertainty")}}


def max_z(a: dict, b: dict) -> float | None:
    """The largest |a - b| / sqrt(se_a^2 + se_b^2) over kd, ks, roughness and ior (per channel)."""
    import numpy as np

    zs = []
    for key in ("kd", "ks", "roughness", "ior"):
        sa, sb = a["uncertainty"].get(key), b["uncertainty"].get(key)
        if sa is None or sb is None:
            continue
        d = np.abs(np.asarray(a[key], float) - np.asarray(b[key], float))
        zs.append(float(np.max(d / np.hypot(np.asarray(sa, float), np.asarray(sb, float)))))
    return max(zs) if zs else None


def run(quick: bool = False, factor: int = 8, log=print) -> list[dict]:
    factor = 4 if quick else factor
    cap = capture(factor)
    def every(t: int) -> list[str]:
        pixels = -(-FIXTURE_SIZE[0] * factor // t) * -(-FIXTURE_SIZE[1] * factor // t)
        return ["--set", f"gather.trace_max_pixels={pixels}", "--set", "gather.trace_oversample=0"]

    rows = [_measure(cap, factor, "every pixel", every(1), log),
            _measure(cap, factor, "every 2nd pixel", every(2), log),
            _measure(cap, factor, "every 4th pixel", every(4), log),
            # The same capture at a quarter of the pixels (its own upsampled copy): the same answers?
            _measure(capture(factor // 2), factor // 2, "quarter size", [], log)]
    for row in rows:
        row["z_max"] = max_z(rows[0]["material"], row["material"]) if row["material"].get("kd") else None
        log({k: v for k, v in row.items() if k != "material"})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| photos | gather traces | stride | gather | maps on disk | estimate | kd % | ks % | roughness % | "
             "ior % | max z against the first row |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        s = r["scores"]
        cells = [f"{s[k]:.3g}" if isinstance(s.get(k), (int, float)) else str(s.get(k, "-"))
                 for k in ("kd_rel_pct", "ks_rel_pct", "roughness_rel_pct", "ior_rel_pct")]
        z = "-" if r["z_max"] is None else f"{r['z_max']:.2f}"
        lines.append(f"| {r['size']} | {r['mode']} | {r['trace_stride']} | {r['gather']['wall_s']:.0f} s, "
                     f"{r['gather']['peak_rss_mb'] / 1024:.1f} GB | {r['maps_mb']} MB | "
                     f"{r['estimate']['wall_s']:.0f} s, {r['estimate']['peak_rss_mb'] / 1024:.1f} GB | "
                     + " | ".join(cells) + f" | {z} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.gather_grid", description=__doc__.splitlines()[0])
    parser.add_argument("--factor", type=int, default=8, help="upsampling factor of the 320 x 240 fixture")
    parser.add_argument("--markdown", action="store_true", help="print the rows as a markdown table")
    args = parser.parse_args(argv)
    rows = run(factor=args.factor)
    (WORK / f"rows_x{args.factor}.json").write_text(json.dumps(rows, indent=1))
    if args.markdown:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
