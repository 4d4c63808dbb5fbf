"""The seed's irradiance comparison: brute-force hemispherical integration against
9 (and more) SH coefficients, on the four real maps in ../shared/lighting.

For each map: downsample (area-weighted) to 300 x 150, then compute the irradiance
of a 256 x 256 image of a unit sphere seen head-on (viewer on +X, image right = +Y,
image up = +Z, so the visible hemisphere faces +X and sees sky and ground) in two
ways: brute force over every one of the 45 000 map pixels (reflect.brute), and from
the map's SH coefficients (reflect.irradiance, E_lm = A_l L_lm) projected from the
same 300 x 150 map. Errors are of Rec.709 luminance over the sphere's pixels:
rms_rel = sqrt(mean(((E_sh - E_brute) / E_brute)^2)) (the seed's "RMS error"),
rms_norm = RMS(E_sh - E_brute) / RMS(E_brute), max_rel = max |E_sh / E_brute - 1|.
The seed (Ramamoorthi and Hanrahan 2001) reports 25 %, 8 % and 1 % for orders 0,
1 and 2, in 2 hours (brute force, 300 x 300 map) against 1 second (SH).

`python -m bench irradiance [--quick]`; `run(quick)` returns the rows.
"""

from __future__ import annotations

import time

import numpy as np

from core.linear import LUMA_709
from core.reflect.brute import irradiance_brute
from core.reflect.irradiance import irradiance, irradiance_quadratic
from core.reflect.latlong import downsample_latlong, load_envmap
from core.reflect.sh import sh_count, sh_project_latlong
from fixtures import LIGHTING

MAPS = ("studio", "courtyard", "sunset", "forest")
ORDERS = (0, 1, 2, 4, 8)
SEED_RMS = {0: 0.25, 1: 0.08, 2: 0.01}  # the seed's figures (Grace Cathedral), for reading the table
REPEATS = 3  # the fast paths take milliseconds: best of a few runs, as the machine is shared


def _best_time(fn):
    """(result, seconds) of fn(), the fastest of REPEATS calls."""
    best, result = np.inf, None
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return result, best


def sphere_normals(size: int) -> np.ndarray:
    """Unit normals (M, 3) of the pixels of a size x size head-on image of a unit sphere."""
    c = (np.arange(size) + 0.5) / (size / 2) - 1.0
    u, v = np.meshgrid(c, -c)  # u: image right, v: image up
    inside = u * u + v * v < 1.0
    u, v = u[inside], v[inside]
    return np.stack([np.sqrt(1.0 - u * u - v * v), u, v], axis=1)


def _errors(approx: np.ndarray, truth: np.ndarray) -> dict:
    a, t = approx @ LUMA_709, truth @ LUMA_709
    rel = a / t - 1.0
    return {
        "rms_rel": float(np.sqrt(np.mean(rel * rel))),
        "rms_norm": float(np.sqrt(np.mean((a - t) ** 2)) / np.sqrt(np.mean(t * t))),
        "max_rel": float(np.max(np.abs(rel))),
    }


def run(quick: bool = False) -> list[dict]:
    """One row per (map, method): seconds, speed-up over brute force, errors against it."""
    size, (height, width) = (64, (75, 150)) if quick else (256, (150, 300))
    normals = sphere_normals(size)
    rows = []
    for name in MAPS:
        envmap = downsample_latlong(load_envmap(LIGHTING / f"{name}.exr"), height, width)
        t0 = time.perf_counter()
        truth = irradiance_brute(envmap, normals)
        brute_s = time.perf_counter() - t0
        rows.append({"map": name, "method": "brute", "order": "-", "terms": height * width,
                     "seconds": brute_s, "speedup": 1.0, "rms_rel": 0.0, "rms_norm": 0.0, "max_rel": 0.0,
                     "seed_rms": ""})
        for order in ORDERS:
            approx, seconds = _best_time(lambda: irradiance(sh_project_latlong(envmap, order), normals))
            rows.append({"map": name, "method": "sh", "order": order, "terms": sh_count(order),
                         "seconds": seconds, "speedup": brute_s / seconds, **_errors(approx, truth),
                         "seed_rms": SEED_RMS.get(order, "")})
            if order == 2:
                approx, seconds = _best_time(lambda: irradiance_quadratic(sh_project_latlong(envmap, 2), normals))
                rows.append({"map": name, "method": "quadratic", "order": 2, "terms": 9,
                             "seconds": seconds, "speedup": brute_s / seconds, **_errors(approx, truth),
                             "seed_rms": SEED_RMS[2]})
    rows.append({"map": f"sphere {size}x{size}: {normals.shape[0]} normals; map {width}x{height}"})
    return rows


if __name__ == "__main__":
    from bench.__main__ import print_table

    print_table("irradiance", run())
