"""Benchmark of the error bars: the reported standard errors against the spread of the
estimates over repeats of one capture with fresh noise.

Each repeat is the same fixtures.cases.Case (geometry, cameras, marker cards, lighting,
exposure) with its own Case.noise_seed, which changes only Mitsuba's sample seeds and
the sensor noise (fixtures.generate.render_seed, sensor_noise_rng). It is rendered into
bench/out/calibration/ with the true cameras given (bench.stability.synthetic_capture),
and linearize, gather and estimate run on it. The spread of an estimate over repeats
is then what its standard error claims to be.

The capture is a small version of fixtures/default (glossy sphere, courtyard, known
lighting; fewer and smaller photos, fewer samples: see `variants`), so that K repeats fit
in the benchmark's time. Per parameter (kd and ks per channel, roughness, ior; under
unknown lighting also the order <= 2 lighting coefficients, in the estimate's gauge):

| column | meaning |
| --- | --- |
| truth | the case's value (unknown lighting: in the estimate's gauge, see `gauge_truth`) |
| mean | mean estimate over the repeats |
| std | sample standard deviation of the estimates over the repeats (ddof 1) |
| se | mean reported standard error (material.json uncertainty / lighting.json sh_se) |
| ratio | std / se: 1 when the error bar is the scatter; below 1 too wide, above too narrow |
| bias_se | (mean - truth) / se |
| coverage | fraction of repeats with abs(estimate - truth) < 1.96 se (95 % if honest and unbiased) |
| gn_se, stat_se | mean Gauss-Newton SE (reduced-chi^2 scaled) alone; the larger of it and the jackknife's |
| | (core.inverse.uncertainty); both before the stage's additions |
| ratio_gn, ratio_stat | std / gn_se, std / stat_se |
| floor | mean radiometric floor (estimate Conf.radiometric_rel_se x value; kd, ks under known lighting) |
| quad | mean dense-quadrature difference (estimate.json quadrature_systematic) |

With K repeats the sample std itself scatters by about 1 / sqrt(2 (K - 1)) (18 % at
K = 16, 27 % at K = 8), so a ratio between 0.7 and 1.4 is consistent with 1 at K = 16
(0.6-1.5 at K = 8); a coverage of k/K has a binomial spread of sqrt(0.95 x 0.05 / K)
(5 % at K = 16).

    python -m bench calibration [--quick]
    python -m bench.calibration [--quick] [--repeats K] [--variant known|unknown]
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from fixtures.cases import CASES, Case
from core.files import read_json
from pipeline.run import Options, run_pipeline

from bench.stability import SCRATCH, synthetic_capture

Z95 = 1.959964
"""Two-sided 95 % normal quantile (coverage)."""


def variants(quick: bool) -> dict[str, Case]:
    """The captures repeated: fixtures/default at 160 x 120 (the object ~67 px across),
    8 views, 512 samples per object pixel; quick: 4 views of 160 x 120 at 64 spp.

    "unknown" is the same capture with the lighting left to be estimated."""
    base = CASES["default"]
    views, spp = (4, 64) if quick else (8, 512)
    known = dataclasses.replace(base, name="calibration_known", image_size=(120, 160), views=views, spp=spp,
                                background_spp=8, truth_views=(0,))
    unknown = dataclasses.replace(known, name="calibration_unknown", lighting_known=False)
    return {"known": known, "unknown": unknown}


@contextlib.contextmanager
def recording_uncertainty() -> Iterator[list]:
    """Record every FitUncertainty the estimate stage computes (its brdf_uncertainty calls,
    with the fit's model and texel count), so the table can show the Gauss-Newton and
    jackknife standard errors before the stage adds its floors and checks."""
    import stages.estimate as est

    calls: list = []
    original = est.known_lighting.brdf_uncertainty
    users = [m for m in vars(est).values() if getattr(m, "brdf_uncertainty", None) is original]

    def wrapper(problem, fit, *args, **kwargs):
        unc = original(problem, fit, *args, **kwargs)
        calls.append((fit.model, problem.n_texels, unc))
        return unc

    for module in users:
        module.brdf_uncertainty = wrapper
    try:
        yield calls
    finally:
        for module in users:
            module.brdf_uncertainty = original


def gauge_truth(truth: dict, case: Case) -> dict:
    """Truth in the unknown-lighting gauge (mean lighting radiance 1 per channel, CAPTURE.md
    scale_known false): lighting SH divided by the map's mean radiance m_c = L00_c / (2 sqrt(pi)),
    kd and ks multiplied by it; roughness and ior are scale-free."""
    sh = np.asarray(truth["lighting"]["sh"], dtype=np.float64)
    mean = sh[0] / (2.0 * math.sqrt(math.pi))
    return {"kd": np.asarray(case.kd) * mean, "ks": np.asarray(case.ks) * mean, "roughness": case.roughness,
            "ior": case.ior, "sh": sh[:9] / mean}


def one_repeat(case: Case, root: Path, preset: str | None) -> dict:
    """Render (or reuse) one repeat, run linearize..estimate on it, and collect per parameter
    the estimate, the reported SE and its components."""
    t0 = time.perf_counter()
    cap, truth_path = synthetic_capture(case, root)
    render_s = time.perf_counter() - t0
    run_dir = root / "runs" / case.name
    t0 = time.perf_counter()
    with recording_uncertainty() as calls:
        run_pipeline(cap, run_dir, Options(preset=preset), force=True, report=False)
    pipeline_s = time.perf_counter() - t0
    material = read_json(run_dir / "material.json")
    record = read_json(run_dir / "estimate" / "estimate.json")
    truth = read_json(truth_path)
    from stages.estimate import Conf

    floor_rel = Conf().radiometric_rel_se if material.get("scale_known", True) else 0.0
    unc = material.get("uncertainty") or {}
    chosen = [u for model, t, u in calls if model == material["model"] and t == 1]
    fit_unc = chosen[-1] if chosen else None
    quad = record.get("quadrature_systematic") or {}
    params: dict[str, dict] = {}

    def put(name: str, value, se, gn=None, stat=None, floor=None, q=None):
        params[name] = {"est": value, "se": se, "gn_se": gn, "stat_se": stat, "floor": floor, "quad": q}

    kd, ks = np.asarray(material["kd"]), np.asarray(material["ks"])
    kd_se = unc.get("kd")
    ks_se = unc.get("ks")
    shared_gn = shared_stat = None
    if fit_unc is not None and fit_unc.shared_names:
        shared_gn = np.sqrt(np.maximum(np.diag(fit_unc.shared_cov), 0.0))
        shared_stat = fit_unc.shared_se()
    for c, ch in enumerate("rgb"):
        put(f"kd_{ch}", float(kd[c]), None if kd_se is None else float(kd_se[c]),
            None if fit_unc is None else float(fit_unc.kd_se[0, c]),
            None if fit_unc is None else float(fit_unc.kd_combined_se()[0, c]),
            floor_rel * float(kd[c]), float(quad["kd"][c]) if "kd" in quad else None)
    if material["model"] != "lambert":
        for c, ch in enumerate("rgb"):
            put(f"ks_{ch}", float(ks[c]), None if ks_se is None else float(ks_se[c]),
                None if shared_gn is None else float(shared_gn[c]),
                None if shared_stat is None else float(shared_stat[c]),
                floor_rel * float(ks[c]), float(quad["ks"][c]) if "ks" in quad else None)
        for j, name in ((3, "roughness"), (4, "ior")):
            put(name, float(material[name]), unc.get(name),
                None if shared_gn is None else float(shared_gn[j]),
                None if shared_stat is None else float(shared_stat[j]),
                None, float(quad[name]) if name in quad else None)
    if not material.get("scale_known", True):
        lighting = read_json(run_dir / "lighting.json")
        sh = np.asarray(lighting["sh"], dtype=np.float64)
        sh_se = lighting.get("sh_se")
        for i in range(min(9, len(sh))):
            for c, ch in enumerate("rgb"):
                se = None if sh_se is None or sh_se[i][c] is None else float(sh_se[i][c])
                put(f"sh{i}_{ch}", float(sh[i, c]), se)
    exposure = truth["noise"]["exposures"]["v00"][0]["exposure_time_s"]
    return {"case": case.name, "noise_seed": case.noise_seed, "render_s": render_s, "pipeline_s": pipeline_s,
            "model": material["model"], "exposure_time_s": exposure,
            "identifiable": material.get("identifiable"), "reduced_chi2": record.get("reduced_chi2"),
            "params": params, "truth": truth}


def truth_values(case: Case, truth: dict) -> dict[str, float]:
    """Per parameter name of one_repeat, the true value (unknown lighting: in the estimate's gauge)."""
    if case.lighting_known:
        kd, ks, sh = np.asarray(case.kd), np.asarray(case.ks), None
    else:
        g = gauge_truth(truth, case)
        kd, ks, sh = g["kd"], g["ks"], g["sh"]
    out = {f"kd_{ch}": float(kd[c]) for c, ch in enumerate("rgb")}
    out.update({f"ks_{ch}": float(ks[c]) for c, ch in enumerate("rgb")})
    out.update(roughness=case.roughness, ior=case.ior)
    if sh is not None:
        out.update({f"sh{i}_{ch}": float(sh[i, c]) for i in range(9) for c, ch in enumerate("rgb")})
    return out


def _mean(values: list) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarize(variant: str, case: Case, repeats: list[dict]) -> list[dict]:
    """One row per parameter over the repeats (columns in the module docstring)."""
    truth = truth_values(case, repeats[0]["truth"])
    rows = []
    names = list(dict.fromkeys(n for r in repeats for n in r["params"]))
    for name in names:
        entries = [r["params"][name] for r in repeats if name in r["params"]]
        est = np.array([e["est"] for e in entries])
        se = [e["se"] for e in entries]
        std = float(np.std(est, ddof=1)) if len(est) > 1 else float("nan")
        mse = _mean(se)
        t = truth.get(name)
        row = {"variant": variant, "parameter": name, "repeats": len(est), "truth": t, "mean": float(np.mean(est)),
               "std": std, "se": mse, "ratio": std / mse if mse else None,
               "bias_se": (float(np.mean(est)) - t) / mse if mse and t is not None else None,
               "coverage": (float(np.mean([abs(e["est"] - t) < Z95 * e["se"] for e in entries if e["se"]]))
                            if t is not None and all(e["se"] for e in entries) else None),
               "reported": sum(1 for s in se if s is not None)}
        for key in ("gn_se", "stat_se", "floor", "quad"):
            row[key] = _mean([e[key] for e in entries])
        row["ratio_gn"] = std / row["gn_se"] if row["gn_se"] else None
        row["ratio_stat"] = std / row["stat_se"] if row["stat_se"] else None
        rows.append(row)
    return rows


def run_variant(variant: str, repeats: int, quick: bool, log=None) -> tuple[list[dict], list[dict]]:
    """Render and estimate `repeats` fresh-noise repeats of variants(quick)[variant]; (summary rows,
    per-repeat records)."""
    base = variants(quick)[variant]
    root = SCRATCH / ("calibration_quick" if quick else "calibration")
    preset = "fast" if quick else None
    records = []
    for k in range(repeats):
        case = dataclasses.replace(base, name=f"{base.name}_n{k}", noise_seed=k)
        rec = one_repeat(case, root, preset)
        records.append(rec)
        if log is not None:
            log({key: v for key, v in rec.items() if key not in ("truth",)})
    return summarize(variant, base, records), records


REPEATS = {"known": 16, "unknown": 8}
"""Repeats per variant (quick: 3): one known-lighting repeat renders in ~55 s and estimates
in ~25 s on the shared 2 cores."""


def run(quick: bool = False, repeats: int | None = None, which: tuple[str, ...] = ("known", "unknown")) -> list[dict]:
    """Rows per variant and parameter (module docstring); quick: 3 repeats of 4 low-spp views, preset fast."""
    rows = []
    for variant in which:
        k = repeats or (3 if quick else REPEATS[variant])
        summary, records = run_variant(variant, k, quick)
        rows += summary
        times = [r["render_s"] + r["pipeline_s"] for r in records]
        exposures = sorted({r["exposure_time_s"] for r in records})
        rows.append({"variant": variant, "parameter": "(repeats)", "repeats": len(records),
                     "seconds_per_repeat": float(np.mean(times)), "exposure_time_s": exposures,
                     "reduced_chi2": _mean([r["reduced_chi2"] for r in records]),
                     "models": sorted({r["model"] for r in records})})
    return rows


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int)
    parser.add_argument("--variant", action="append", choices=("known", "unknown"))
    args = parser.parse_args()
    for variant in args.variant or ("known", "unknown"):
        k = args.repeats or (3 if args.quick else REPEATS[variant])
        summary, _ = run_variant(variant, k, args.quick,
                                 log=lambda r: print(json.dumps(r, default=str), flush=True))
        for row in summary:
            print(json.dumps(row, default=str), flush=True)
