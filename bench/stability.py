"""Benchmark of stability: the pipeline on hard cases, each with its error, the flags it
raised and the condition number of its fit.

Each hard case is one fixtures.cases.Case (the fixture generator's own description of a
capture), derived from the default capture by changing the one thing that makes it
hard, rendered by fixtures.generate.write_case (Mitsuba 3 + fixtures.rawsim) into
bench/out/stability/ (gitignored, never the committed fixtures). The capture is given
its true cameras (capture.toml [poses] path), so pose and register are skipped and
only linearize, gather and estimate run: the table isolates the measurement of the
material and lighting from the pose problem.

Columns: the scorer's errors (pipeline.score, against the case's truth file), the
parameters the run reported as not identifiable (material.json identifiable) beside
those the truth says cannot be identified, the warnings, the condition number and
reduced chi^2 of the fit (estimate.json), and which accuracy targets of the estimate
issue (pipeline.score.ACCURACY_TARGETS) the run misses.

    python -m bench stability [--quick]
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from fixtures.cases import CASES, Case
from fixtures.posed import give_poses
from core.errors import CaptureError, StageError
from core.files import read_json, write_json
from pipeline.run import Options, run_pipeline
from pipeline.score import ACCURACY_TARGETS, failures, score

HERE = Path(__file__).resolve().parent
SCRATCH = HERE / "out"
"""Scratch root for rendered captures and runs (bench/out/ is gitignored)."""
VARIANT = "llvm_ad_rgb"


def synthetic_capture(case: Case, root: Path, given_poses: bool = True) -> tuple[Path, Path]:
    """Render `case` into root/captures/<name> with its truth root/truth/<name>.json.

    The photo size and background samples are the case's (Case.image_size,
    Case.background_spp). given_poses writes the truth cameras as cameras.json and names
    it in capture.toml [poses] path. A capture whose stamp (the case and given_poses) is
    unchanged is not rendered again; Mitsuba's renders are also cached under root/cache.
    Returns (capture dir, truth file).
    """
    from fixtures import generate

    root = Path(root)
    captures, truth_dir = root / "captures", root / "truth"
    cap, truth_path = captures / case.name, truth_dir / f"{case.name}.json"
    stamp = {"case": dataclasses.asdict(case), "given_poses": given_poses}
    stamp_path = cap / "bench_stamp.json"
    if truth_path.is_file() and stamp_path.is_file() and read_json(stamp_path) == json.loads(json.dumps(stamp)):
        return cap, truth_path
    generate.write_case(case, captures, truth_dir, root / "cache", VARIANT)
    if given_poses:
        give_poses(cap, read_json(truth_path)["cameras"])
    write_json(stamp_path, stamp)
    return cap, truth_path


def subset_capture(src: Path, dst: Path, count: int | None, cameras: list[dict], given_poses: bool) -> Path:
    """Copy capture `src` (single-photo views photos/*.dng) to `dst` with its first `count`
    photos (None: all); `cameras` (truth cameras.json entries) are written for those photos,
    and named in capture.toml [poses] when given_poses."""
    photos = sorted((Path(src) / "photos").glob("*.dng"))[:count]
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("photos", "cameras.json", "bench_stamp.json"))
    (dst / "photos").mkdir()
    for p in photos:
        shutil.copy2(p, dst / "photos" / p.name)
    names = {f"photos/{p.name}" for p in photos}
    kept = [c for c in cameras if c["photo"] in names]
    if given_poses:
        give_poses(dst, kept)
    else:
        write_json(dst / "cameras.json", kept)
    return dst


@dataclass(frozen=True)
class HardCase:
    """A hard case of the stability table."""

    name: str
    """Row name (also the capture's folder name)."""
    why: str
    """What makes it hard, and what a good pipeline should do about it."""
    case: Case
    """The capture, as the fixture generator describes it."""


def hard_cases(quick: bool) -> list[HardCase]:
    """The cases of issue 9 section 5, each the default capture with one thing changed,
    after the unchanged default at the same views and spp (the baseline).

    Quick mode renders 4 views at low spp (a smoke run of the whole path); full mode 8
    views (3 for three_photos) at 256 spp, ~3 % render noise per pixel.
    """
    base = CASES["default"]
    views, spp = (4, 32) if quick else (8, 256)

    def case(name: str, **changes) -> Case:
        changes.setdefault("views", views)
        return dataclasses.replace(base, name=f"stability_{name}", spp=spp, **changes)

    return [
        HardCase("baseline", "the default case itself at the same views and spp: the errors the hard "
                 "cases are to be read against", case("baseline")),
        HardCase("matte_unknown_light", "kd only, lighting to order 2 up to a per-channel scale; "
                 "ks, roughness, ior must be flagged",
                 case("matte_unknown_light", lighting="forest", scale=25.0, rotation_deg=67.5,
                      lighting_known=False, kd=(0.7, 0.55, 0.45), ks=(0.0, 0.0, 0.0))),
        HardCase("near_mirror", "roughness 0.02: a lobe of ~1 deg against a 0.7 deg map pixel and "
                 "a 2.8 deg fit map (64 rows)", case("near_mirror", roughness=0.02)),
        HardCase("very_rough", "roughness 0.6: the lobe is nearly as wide as the diffuse term, "
                 "ks and roughness trade off", case("very_rough", roughness=0.6)),
        HardCase("soft_studio", "studio soft boxes: few sharp features to pin the lobe",
                 case("soft_studio", lighting="studio", scale=30.0, rotation_deg=67.5)),
        HardCase("grazing_only", "flat ellipsoid (z semi-axis 0.1) seen from 14-18 deg elevation: "
                 "the top face only at 72-76 deg from its normal",
                 case("grazing_only", shape="ellipsoid", semi_axes=(1.3, 1.3, 0.1), elevations_deg=(14.0, 18.0))),
        HardCase("three_photos", "3 photos over 90 deg of azimuth: one side of the object, few "
                 "half-vectors",
                 case("three_photos", views=3, azimuth_span_deg=90.0, elevations_deg=(25.0, 30.0, 20.0))),
        HardCase("low_snr", "ISO 6400 at 12 % of the raw range: shot and read noise dominate",
                 case("low_snr", iso=6400.0, highlight_level=0.12)),
        HardCase("clipped_highlights", "exposed so the 99.5th percentile sits at 2.5x the white "
                 "level, no bracket: the highlight peaks are clipped",
                 case("clipped_highlights", highlight_level=2.5)),
    ]


def _flags(run_dir: Path) -> dict:
    """What the run itself says about trust: non-identifiable parameters, warnings, condition."""
    out: dict = {}
    material = run_dir / "material.json"
    if material.is_file():
        m = read_json(material)
        out["model"] = m.get("model")
        out["not_identifiable"] = ",".join(k for k, v in m.get("identifiable", {}).items() if not v) or "-"
        out["warnings"] = len(m.get("warnings", []))
        out["warning_text"] = " | ".join(m.get("warnings", []))
    lighting = run_dir / "lighting.json"
    if lighting.is_file():
        out["lighting_identifiable_order"] = read_json(lighting).get("identifiable_order")
    record = run_dir / "estimate" / "estimate.json"
    if record.is_file():
        e = read_json(record)
        out["condition_number"] = e.get("condition_number")
        out["reduced_chi2"] = e.get("reduced_chi2")
    return out


def _errors(run_dir: Path, truth_path: Path) -> dict:
    s = score(run_dir, truth_path)
    m = s.get("material", {})
    out = {k: m.get(k) for k in ("kd_rel_pct", "ks_rel_pct", "roughness_rel_pct", "ior_rel_pct")}
    out["lighting_rel_l2"] = s.get("lighting", {}).get("rel_l2")
    truth_ident = s["identifiable"]
    out["truth_not_identifiable"] = ",".join(
        k for k in ("kd", "ks", "roughness", "ior") if not truth_ident.get(k, True)) or "-"
    out["identifiable_mismatch"] = ",".join(m.get("identifiable_mismatch", [])) or "-"
    # Error over the run's own standard error: ~1 when the error bar is honest.
    run_material = read_json(run_dir / "material.json")
    se = (run_material.get("uncertainty") or {}).get("roughness")
    if se and m.get("roughness") is not None:
        truth_alpha = read_json(truth_path)["material"]["roughness"]
        out["roughness_err_over_se"] = abs(m["roughness"] - truth_alpha) / se
    targets = ACCURACY_TARGETS["known_lighting" if truth_ident.get("scale_known", True) else "unknown_lighting"]
    # The cameras are the truth's here; only the material and lighting targets are judged.
    missed = failures(s, {k: v for k, v in targets.items() if k != "centre_frac_max"})
    out["targets_missed"] = "; ".join(missed) or "-"
    return out


def run_case(hard: HardCase, root: Path, preset: str | None, rerun: bool = True) -> dict:
    """Render (or reuse) one hard case, run linearize..estimate from the true cameras
    (rerun=False: score the run already in root/runs), score it."""
    row: dict = {"case": hard.name, "views": hard.case.views, "roughness_true": hard.case.roughness,
                 "lighting_known": hard.case.lighting_known}
    t0 = time.perf_counter()
    cap, truth_path = synthetic_capture(hard.case, root)
    row["render_s"] = time.perf_counter() - t0
    run_dir = root / "runs" / hard.case.name
    row["status"] = "ok"
    if rerun:
        t0 = time.perf_counter()
        try:
            run_pipeline(cap, run_dir, Options(preset=preset), force=True, report=False)
        except (CaptureError, StageError) as exc:
            # A refusal with the numbers is a legitimate outcome on a hard case: it is the flag.
            row["status"] = f"refused: {type(exc).__name__}: {exc}"
        row["pipeline_s"] = time.perf_counter() - t0
    if row["status"] == "ok":
        row.update(_errors(run_dir, truth_path))
    row.update(_flags(run_dir))
    row["why"] = hard.why
    return row


def run(quick: bool = False) -> list[dict]:
    """One row per hard case (see the module docstring); quick: 4 low-spp views, estimate preset fast."""
    root = SCRATCH / ("stability_quick" if quick else "stability")
    preset = "fast" if quick else None
    return [run_case(h, root, preset) for h in hard_cases(quick)]


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--case", action="append", help="run only these cases")
    parser.add_argument("--rescore", action="store_true", help="score the runs already in bench/out, run nothing")
    args = parser.parse_args()
    chosen = [h for h in hard_cases(args.quick) if not args.case or h.name in args.case]
    root = SCRATCH / ("stability_quick" if args.quick else "stability")
    for h in chosen:
        print(json.dumps(run_case(h, root, "fast" if args.quick else None, rerun=not args.rescore), default=str),
              flush=True)
