"""The lobe's uncertainty under unknown lighting (issue 24): the roughness the profile
factorization finds on brute-force samples (core.inverse.synthetic, independent of the
forward model) against the truth, over maps and roughnesses, with the standard errors the
stage reports (the larger of the profile's curvature and its photo-group jackknife, both
with the lighting re-solved: core.inverse.factorize.profile_factorize's profile_se).

    python -m bench.unknown_lobe [--split tune|report|all] [--maps M,M] [--roughness A,A] [--markdown]
    python -m bench unknown_lobe            (the report split, into bench/results.json)

Every case is a sphere of 3000 samples, 1 % noise, 6 photos on a ring, kd (0.6, 0.45, 0.3),
ks 0.08, ior 1.6, under one of the committed maps at 32 rows (the lighting basis has 16).
TUNE_SEEDS are the seeds looked at while choosing the estimator; REPORT_SEEDS are not.
Per case: the error of log roughness, both standard errors and z = error / SE. Per split
and map: the RMS of the errors, the mean SE, RMS z (1 for an honest SE) and the fraction
of cases within 2 SE (issue 24's target: 90 %).
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from fixtures import LIGHTING
from core.inverse.basis import downsample_latlong
from core.inverse.brdf_fit import BrdfFitConf
from core.inverse.factorize import FactorizeConf, photo_group_jackknife, roughness_profile
from core.inverse.forward import ForwardConf
from core.inverse.synthetic import SyntheticScene, synthetic_samples
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material

TUNE_SEEDS = (2, 3)
REPORT_SEEDS = (4, 5)
MAPS = ("sunset", "courtyard", "forest", "studio")
ROUGHNESS = (0.3, 0.45, 0.6)
IOR = 1.5
"""The ior the profile is run at (the stage's: profile_factorize's default)."""


def one_case(light: str, roughness: float, seed: int) -> dict:
    env = downsample_latlong(load_envmap(str(LIGHTING / f"{light}.exr")), 32, 64)
    mat = Material(kd=(0.6, 0.45, 0.3), ks=(0.08, 0.08, 0.08), roughness=roughness, ior=1.6)
    s, _ = synthetic_samples(env, mat, SyntheticScene(n_samples=3000, map_height=32, noise=0.01, seed=seed))
    fconf, bconf, conf = ForwardConf(), BrdfFitConf(), FactorizeConf()
    t0 = time.perf_counter()
    best, _, _, curv = roughness_profile(s, fconf, bconf, conf, IOR)
    jk = photo_group_jackknife(s, fconf, bconf, conf, IOR)
    se = max(curv["rel_se"], jk["rel_se"] or 0.0)
    err = math.log(best.roughness / roughness)
    return {"map": light, "roughness": roughness, "seed": seed, "estimate": best.roughness, "log_error": err,
            "curvature_se": curv["rel_se"], "jackknife_se": jk["rel_se"], "se": se, "z": err / se,
            "reduced_chi2": curv["reduced_chi2"], "seconds": time.perf_counter() - t0}


def summarize(rows: list[dict]) -> list[dict]:
    out = []
    for light in sorted({r["map"] for r in rows}) + ["(all but studio)"]:
        sel = [r for r in rows if (r["map"] == light if light[0] != "(" else r["map"] != "studio")]
        if not sel:
            continue
        e = np.array([r["log_error"] for r in sel])
        z = np.array([r["z"] for r in sel])
        out.append({"map": light, "cases": len(sel), "rms_error": float(np.sqrt(np.mean(e ** 2))),
                    "mean_se": float(np.mean([r["se"] for r in sel])), "rms_z": float(np.sqrt(np.mean(z ** 2))),
                    "within_2se": float(np.mean(np.abs(z) < 2))})
    return out


def run(quick: bool = False, split: str = "report", maps=MAPS, roughness=ROUGHNESS, log=print) -> list[dict]:
    seeds = {"tune": TUNE_SEEDS, "report": REPORT_SEEDS, "all": TUNE_SEEDS + REPORT_SEEDS}[split]
    if quick:
        seeds, maps, roughness = seeds[:1], maps[:1], roughness[:1]
    rows = []
    for seed in seeds:
        for light in maps:
            for a in roughness:
                rows.append(one_case(light, a, seed))
                if log:
                    log(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in rows[-1].items()}))
    return [dict(r, split=split, kind="case") for r in rows] + [dict(r, split=split, kind="summary")
                                                               for r in summarize(rows)]


def markdown(rows: list[dict]) -> str:
    lines = ["| map | roughness | seed | error % | curvature SE % | jackknife SE % | z |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["kind"] == "case":
            lines.append(f"| {r['map']} | {r['roughness']:g} | {r['seed']} | {100 * r['log_error']:+.1f} | "
                         f"{100 * r['curvature_se']:.1f} | {100 * (r['jackknife_se'] or 0):.1f} | {r['z']:+.2f} |")
    lines += ["", "| map | cases | RMS error % | mean SE % | RMS z | within 2 SE |", "|---|---|---|---|---|---|"]
    for r in rows:
        if r["kind"] == "summary":
            lines.append(f"| {r['map']} | {r['cases']} | {100 * r['rms_error']:.1f} | {100 * r['mean_se']:.1f} | "
                         f"{r['rms_z']:.2f} | {100 * r['within_2se']:.0f} % |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.unknown_lobe", description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", choices=("tune", "report", "all"), default="report")
    parser.add_argument("--maps", default=",".join(MAPS))
    parser.add_argument("--roughness", default=",".join(str(a) for a in ROUGHNESS))
    parser.add_argument("--markdown", action="store_true", help="print the tables as markdown at the end")
    args = parser.parse_args()
    rows = run(split=args.split, maps=tuple(args.maps.split(",")),
               roughness=tuple(float(a) for a in args.roughness.split(",")))
    if args.markdown:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
