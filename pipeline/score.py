"""The scorer: a run directory against a fixture's truth file, in physical units.

    python -m pipeline score RUN TRUTH        (or python -m pipeline.score RUN TRUTH)

Reported (see `score`):
- material: kd and ks relative error in % (norm over RGB, and per channel), roughness and
  ior relative %; for a textured truth, the median relative error of the kd texture. Where
  the truth marks ior not identifiable, only ks x F0(ior) is measured (the lobe's strength
  at normal incidence; ks and the Fresnel factor trade off), so ks_rel_pct compares ks x
  F0(ior) of the run with the truth's; ks_f0_rel_pct is that comparison in every case;
- lighting: relative L2 error of the SH coefficients up to order 2 (9 per channel);
- cameras: rotation error in degrees and camera-centre error as a fraction of the
  object's size (bounding-box diagonal), per photo, with median and max.

When the run estimated the lighting (lighting.json "estimated": true, or the truth's
lighting is unknown), material and lighting share an unknown scale per colour channel
(CAPTURE.md): the scorer first finds the per-channel scale s_c that best fits the run's
order-2 lighting to the truth's (least squares), scores the lighting as s_c L_c, and the
material as kd_c / s_c and ks_c / s_c (radiance is material x lighting, so the same
scale moves between them).

Estimated lighting lives in the run's frame, which a symmetric object and context may
leave turned against the truth's (register picks one of the equally good registrations and
says so: with unknown lighting nothing in the photos fixes the turn, a gauge freedom). So
before the scale, the run's order-2 lighting is turned into the truth's frame by the
rotation that best maps the run's cameras onto the truth's (`frame_rotation`, the chordal
mean of R_run^T R_truth; reflect.sh.sh_rotation turns the coefficients); for a
registration within its targets that turn is a fraction of a degree. The cameras are still scored as they are.

`failures(scores, targets)` lists the targets a score misses, counting only parameters
the truth marks identifiable; ACCURACY_TARGETS holds the estimate issue's targets.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from core.errors import CaptureError
from core.files import read_exr, read_json
from core.reflect.microfacet import fresnel_dielectric
from core.reflect.sh import sh_rotation

LIGHTING_ORDER = 2
"""Lighting is scored up to this SH order: what a Lambertian reflection determines (RH2001)."""

ACCURACY_TARGETS: dict[str, dict[str, float]] = {
    "known_lighting": {"kd_rel_pct": 1.0, "ks_rel_pct": 5.0, "roughness_rel_pct": 3.0, "ior_rel_pct": 5.0,
                       "centre_frac_max": 0.005},
    "unknown_lighting": {"kd_rel_pct": 2.0, "roughness_rel_pct": 5.0, "lighting_rel_l2": 0.05,
                         "centre_frac_max": 0.005},
}
"""The estimate issue's accuracy targets (relative % for material, relative L2 for lighting
up to order 2 after the per-channel scale) and the pose issue's camera-centre target."""

_METRIC_PARAMETER = {"kd_rel_pct": "kd", "ks_rel_pct": "ks", "roughness_rel_pct": "roughness",
                     "ior_rel_pct": "ior", "lighting_rel_l2": "lighting", "centre_frac_max": "cameras",
                     "rotation_deg_max": "cameras", "kd_texture_rel_pct_median": "kd"}


def _vector(value: Any, length: int, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: expected {length} numbers, got {value!r}") from None
    if arr.shape != (length,) or not np.all(np.isfinite(arr)):
        raise CaptureError(f"{where}: expected {length} finite numbers, got {value!r}")
    return arr


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise CaptureError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _sh(value: Any, where: str, min_count: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: expected a list of [r, g, b] SH coefficients") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.all(np.isfinite(arr)):
        raise CaptureError(f"{where}: expected a list of [r, g, b] SH coefficients, got shape {arr.shape}")
    if arr.shape[0] < min_count:
        raise CaptureError(f"{where}: {arr.shape[0]} SH coefficients, the scorer needs at least {min_count} "
                           f"(order {LIGHTING_ORDER}); write sh up to order >= {LIGHTING_ORDER}")
    return arr


def _table(data: Any, where: str) -> dict:
    if not isinstance(data, dict):
        raise CaptureError(f"{where}: expected a JSON object")
    return data


def _require(data: Mapping, key: str, where: str) -> Any:
    if key not in data:
        raise CaptureError(f"{where}: missing key {key!r}")
    return data[key]


def relative_pct(estimate: np.ndarray, truth: np.ndarray) -> float:
    """100 ||estimate - truth|| / ||truth|| (NaN when the truth is zero)."""
    norm = float(np.linalg.norm(truth))
    if norm == 0.0:
        return float("nan")
    return 100.0 * float(np.linalg.norm(np.asarray(estimate) - np.asarray(truth))) / norm


def best_channel_scale(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(C,) s minimizing ||s_c estimate[:, c] - truth[:, c]||^2 per channel, for (K, C) coefficient arrays."""
    num = np.sum(estimate * truth, axis=0)
    den = np.sum(estimate * estimate, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, num / den, np.nan)


def rotation_error_deg(r_est: np.ndarray, r_true: np.ndarray) -> float:
    """Angle (degrees) of the rotation Q = R_est R_true^T, as atan2(sin, cos) (accurate near 0,
    where arccos of the trace loses half the digits)."""
    q = r_est @ r_true.T
    sin = 0.5 * np.linalg.norm([q[2, 1] - q[1, 2], q[0, 2] - q[2, 0], q[1, 0] - q[0, 1]])
    cos = 0.5 * (np.trace(q) - 1.0)
    return float(np.degrees(np.arctan2(sin, cos)))


def frame_rotation(run_cameras: Sequence[Mapping], truth_cameras: Sequence[Mapping]) -> np.ndarray | None:
    """(3, 3) M with X_run = M X_truth for the world frames of two camera lists (matched by
    photo, registered ones): the chordal mean of R_run_i^T R_truth_i (x_cam = R X + t in
    both, so R_run = R_truth M^T). None with no photo in common."""
    truth_by = {_photo_key(c["photo"]): c for c in truth_cameras}
    acc = np.zeros((3, 3))
    for cam in run_cameras:
        if not isinstance(cam, Mapping) or not cam.get("registered", True) or "R" not in cam:
            continue
        truth = truth_by.get(_photo_key(str(cam.get("photo", ""))))
        if truth is None:
            continue
        acc += np.asarray(cam["R"], dtype=np.float64).T @ np.asarray(truth["R"], dtype=np.float64)
    if not np.any(acc):
        return None
    u, _, vt = np.linalg.svd(acc)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def _texture_lookup(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, C) texture at OBJ uvs (N, 2) (v = 0 at the bottom row), clamped."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * image[y0, x0] + fx * (1 - fy) * image[y0, x1]
            + (1 - fx) * fy * image[y1, x0] + fx * fy * image[y1, x1])


def _texture_error(run_dir: Path, run_material: dict, truth_root: Path, truth_material: dict,
                   scale: np.ndarray) -> float | None:
    """Median relative error (%) of the run's kd texture against the truth's, texel by texel.

    The estimate is one albedo per texel, the mean over the texel: so the truth is averaged
    over the same texels (cv2.resize INTER_AREA, both in OBJ uv with v = 0 at the bottom
    row), and only the texels the run measured count (alpha > 0 when the texture has an
    alpha channel; the stage writes 0 where a texel had too few samples and holds the mean).
    Point-sampling a piecewise texture bilinearly would instead score its edges."""
    import cv2

    if "kd_texture" not in truth_material or "kd_texture" not in run_material:
        return None
    est, _, _ = read_exr(run_dir / str(run_material["kd_texture"]))
    ref, _, _ = read_exr(truth_root / str(truth_material["kd_texture"]))
    if est.shape[2] < 3:
        raise CaptureError(f"{run_dir / run_material['kd_texture']}: the kd texture needs R, G, B channels")
    h, w = est.shape[:2]
    ref_t = cv2.resize(np.ascontiguousarray(ref[:, :, :3], dtype=np.float32), (w, h), interpolation=cv2.INTER_AREA)
    measured = est[:, :, 3] > 0 if est.shape[2] >= 4 else np.ones((h, w), bool)
    if not measured.any():
        return None
    a = est[:, :, :3].astype(np.float64)[measured] / scale
    b = ref_t.astype(np.float64)[measured]
    rel = np.linalg.norm(a - b, axis=1) / np.maximum(np.linalg.norm(b, axis=1), 1e-12)
    return 100.0 * float(np.median(rel))


def _photo_key(photo: str) -> str:
    return Path(str(photo)).with_suffix("").as_posix().lstrip("./")


def score_cameras(run_cameras: Sequence[Mapping], truth_cameras: Sequence[Mapping], object_size: float,
                  where: str) -> dict:
    """Per-photo rotation (degrees) and centre error (fraction of object size), matched by photo path."""
    by_photo = {}
    for i, cam in enumerate(run_cameras):
        cam = _table(cam, f"{where} entry {i}")
        by_photo[_photo_key(_require(cam, "photo", f"{where} entry {i}"))] = (i, cam)
    per_photo, rot, centre = [], [], []
    for truth in truth_cameras:
        key = _photo_key(truth["photo"])
        entry = {"photo": truth["photo"], "registered": False}
        if key in by_photo and by_photo[key][1].get("registered", True):
            i, cam = by_photo[key]
            r_est = np.asarray(_require(cam, "R", f"{where} entry {i}"), dtype=np.float64)
            t_est = _vector(_require(cam, "t", f"{where} entry {i}"), 3, f"{where} entry {i} t")
            if r_est.shape != (3, 3) or not np.all(np.isfinite(r_est)):
                raise CaptureError(f"{where} entry {i}: R must be a finite 3x3 rotation")
            r_true = np.asarray(truth["R"], dtype=np.float64)
            c_est = -r_est.T @ t_est
            c_true = -r_true.T @ np.asarray(truth["t"], dtype=np.float64)
            entry.update(registered=True, rotation_deg=rotation_error_deg(r_est, r_true),
                         centre_frac=float(np.linalg.norm(c_est - c_true)) / object_size)
            rot.append(entry["rotation_deg"])
            centre.append(entry["centre_frac"])
        per_photo.append(entry)
    out: dict[str, Any] = {"registered": len(rot), "total": len(truth_cameras), "per_photo": per_photo}
    if rot:
        out.update(rotation_deg_median=float(np.median(rot)), rotation_deg_max=float(np.max(rot)),
                   centre_frac_median=float(np.median(centre)), centre_frac_max=float(np.max(centre)))
    return out


def load_truth(truth_path: str | Path) -> dict:
    """Read and check a fixture truth file (fixtures/truth/<capture>.json)."""
    truth_path = Path(truth_path)
    truth = _table(read_json(truth_path), str(truth_path))
    for key in ("material", "lighting", "cameras", "object_size", "identifiable"):
        _require(truth, key, str(truth_path))
    material = _table(truth["material"], f"{truth_path} material")
    for key in ("kd", "ks", "roughness", "ior"):
        _require(material, key, f"{truth_path} material")
    _sh(_require(_table(truth["lighting"], f"{truth_path} lighting"), "sh", f"{truth_path} lighting"),
        f"{truth_path} lighting sh", (LIGHTING_ORDER + 1) ** 2)
    size = _number(truth["object_size"], f"{truth_path} object_size")
    if size <= 0:
        raise CaptureError(f"{truth_path} object_size: must be > 0, got {size}")
    return truth


def _f0(ior: float) -> float:
    """Fresnel reflectance at normal incidence of a dielectric of relative index `ior`."""
    return float(fresnel_dielectric(np.array(1.0), ior))


def score(run_dir: str | Path, truth_path: str | Path) -> dict:
    """Errors of a run directory (material.json, lighting.json, cameras.json) against a truth file.

    Parts of the run that are absent are listed under "missing" and not scored; a run
    with none of the three, a malformed file or a malformed truth is a CaptureError
    naming the file.
    """
    run_dir, truth_path = Path(run_dir), Path(truth_path)
    if not run_dir.is_dir():
        raise CaptureError(f"{run_dir}: not a run directory; run `make run DATA=...` first or give its OUT")
    truth = load_truth(truth_path)
    names = ("material.json", "lighting.json", "cameras.json")
    present = {n: run_dir / n for n in names if (run_dir / n).is_file()}
    if not present:
        raise CaptureError(f"{run_dir}: none of {', '.join(names)} found; is this a finished run directory?")
    out: dict[str, Any] = {"capture": truth.get("capture"), "run": str(run_dir), "truth": str(truth_path),
                           "missing": [n for n in names if n not in present],
                           "identifiable": truth["identifiable"]}
    n_coeffs = (LIGHTING_ORDER + 1) ** 2
    true_sh = np.asarray(truth["lighting"]["sh"], dtype=np.float64)[:n_coeffs]

    scale = np.ones(3)
    estimated = not truth["lighting"].get("known", True)
    if "lighting.json" in present:
        path = present["lighting.json"]
        lighting = _table(read_json(path), str(path))
        est_sh = _sh(_require(lighting, "sh", str(path)), f"{path} sh", n_coeffs)[:n_coeffs]
        estimated = bool(lighting.get("estimated", estimated))
        turn = None
        if estimated and "cameras.json" in present:
            cams = read_json(present["cameras.json"])
            turn = frame_rotation(cams, truth["cameras"]) if isinstance(cams, list) else None
            if turn is not None:
                # L_truth(d) = L_run(turn d): sh_rotation(R) turns coefficients of f(w) into f(R^T w).
                est_sh = sh_rotation(turn.T, LIGHTING_ORDER) @ est_sh
        if estimated:
            scale = best_channel_scale(est_sh, true_sh)
            bad = ~np.isfinite(scale) | (scale <= 0)
            if bad.any():
                # A zero or sign-flipped channel has no meaningful scale: score it unscaled
                # (its error is then >= 100%) and let failures() report it.
                out["scale_invalid"] = np.nonzero(bad)[0].tolist()
                scale = np.where(bad, 1.0, scale)
        scaled = est_sh * scale
        per_band = []
        for l in range(LIGHTING_ORDER + 1):
            band = slice(l * l, (l + 1) ** 2)
            per_band.append(relative_pct(scaled[band], true_sh[band]) / 100.0)
        out["lighting"] = {"rel_l2": relative_pct(scaled, true_sh) / 100.0, "per_band_rel_l2": per_band,
                           "estimated": estimated,
                           "frame_turn_deg": None if turn is None else float(np.degrees(np.arccos(
                               np.clip((np.trace(turn) - 1) / 2, -1, 1))))}
    out["scale"] = scale.tolist()
    out["scale_applied"] = bool(estimated)

    if "material.json" in present:
        path = present["material.json"]
        material = _table(read_json(path), str(path))
        tm = truth["material"]
        kd = _vector(_require(material, "kd", str(path)), 3, f"{path} kd") / scale
        ks = _vector(material.get("ks", [0.0, 0.0, 0.0]), 3, f"{path} ks") / scale
        true_kd, true_ks = np.asarray(tm["kd"], float), np.asarray(tm["ks"], float)
        res: dict[str, Any] = {
            "kd": kd.tolist(), "ks": ks.tolist(),
            "kd_rel_pct": relative_pct(kd, true_kd),
            "kd_rel_pct_per_channel": (100.0 * np.abs(kd - true_kd) / true_kd).tolist(),
            "ks_rel_pct": relative_pct(ks, true_ks),
            "ks_abs_max": float(np.max(np.abs(ks - true_ks))),
        }
        if material.get("ior") is not None and any(true_ks):
            ks_f0 = ks * _f0(_number(material["ior"], f"{path} ior"))
            true_ks_f0 = true_ks * _f0(float(tm["ior"]))
            res.update(ks_f0=ks_f0.tolist(), ks_f0_rel_pct=relative_pct(ks_f0, true_ks_f0))
            if not truth["identifiable"].get("ior", True):
                res["ks_rel_pct"] = res["ks_f0_rel_pct"]
        for key in ("roughness", "ior"):
            if material.get(key) is not None:
                value = _number(material[key], f"{path} {key}")
                res[key] = value
                res[f"{key}_rel_pct"] = 100.0 * abs(value - float(tm[key])) / float(tm[key])
        res["kd_texture_rel_pct_median"] = _texture_error(run_dir, material, truth_path.parent.parent,
                                                          tm, scale)
        if "kd_texture" in tm:
            # A textured truth's scalar kd is only the texture's maximum: score the texture.
            tex = res["kd_texture_rel_pct_median"]
            res["kd_rel_pct"] = float("nan") if tex is None else tex
        reported = material.get("identifiable", {})
        res["identifiable_mismatch"] = sorted(
            k for k in ("kd", "ks", "roughness", "ior")
            if k in reported and bool(reported[k]) != bool(truth["identifiable"].get(k, True)))
        out["material"] = res

    if "cameras.json" in present:
        path = present["cameras.json"]
        cams = read_json(path)
        if not isinstance(cams, list):
            raise CaptureError(f"{path}: expected a JSON list of cameras (CAPTURE.md cameras.json)")
        out["cameras"] = score_cameras(cams, truth["cameras"], float(truth["object_size"]), str(path))
    return out


def _metric(scores: Mapping, name: str) -> float | None:
    if name == "lighting_rel_l2":
        return scores.get("lighting", {}).get("rel_l2")
    if name in ("centre_frac_max", "rotation_deg_max"):
        return scores.get("cameras", {}).get(name)
    return scores.get("material", {}).get(name)


def failures(scores: Mapping, targets: Mapping[str, float]) -> list[str]:
    """The targets (metric -> maximum) that `scores` misses, for identifiable parameters only;
    a metric that could not be computed (missing output, NaN) counts as a failure."""
    ident = scores.get("identifiable", {})
    out = []
    if scores.get("scale_invalid"):
        out.append(f"lighting scale: channel(s) {scores['scale_invalid']} have no positive best scale")
    for name, limit in targets.items():
        parameter = _METRIC_PARAMETER.get(name)
        if parameter in ("kd", "ks", "roughness", "ior") and not ident.get(parameter, True):
            continue
        value = _metric(scores, name)
        if value is None or not np.isfinite(value):
            out.append(f"{name}: not measured")
        elif value > limit:
            out.append(f"{name}: {value:.4g} > {limit:g}")
    return out


def targets_for(scores: Mapping) -> dict[str, float]:
    """The ACCURACY_TARGETS that apply to a score: unknown-lighting targets when the
    lighting was estimated (the per-channel scale applied), else known-lighting ones."""
    return dict(ACCURACY_TARGETS["unknown_lighting" if scores.get("scale_applied") else "known_lighting"])


def summary_lines(scores: Mapping) -> list[str]:
    """Human-readable lines of a score dict."""
    lines = [f"capture {scores.get('capture')}: run {scores['run']}"]
    if scores.get("scale_applied"):
        lines.append("per-channel scale (lighting estimated): " + ", ".join(f"{s:.4g}" for s in scores["scale"]))
        turn = scores.get("lighting", {}).get("frame_turn_deg")
        if turn is not None and turn > 1.0:
            lines.append(f"lighting scored in the truth's frame: the run's frame is turned by {turn:.1f} deg "
                         f"(a symmetric registration, see register's warning)")
    m = scores.get("material")
    if m:
        ident = scores["identifiable"]
        for key in ("kd_rel_pct", "ks_rel_pct", "roughness_rel_pct", "ior_rel_pct", "kd_texture_rel_pct_median"):
            if m.get(key) is not None and np.isfinite(m[key]):
                flag = "" if ident.get(key.split("_")[0], True) else "  (not identifiable)"
                lines.append(f"{key:28s} {m[key]:9.3f}{flag}")
    if "lighting" in scores:
        lines.append(f"{'lighting_rel_l2 (order<=2)':28s} {scores['lighting']['rel_l2']:9.4f}")
    c = scores.get("cameras")
    if c:
        lines.append(f"{'cameras registered':28s} {c['registered']:5d} / {c['total']}")
        if c["registered"]:
            lines.append(f"{'rotation_deg median / max':28s} {c['rotation_deg_median']:9.4f} / "
                         f"{c['rotation_deg_max']:.4f}")
            lines.append(f"{'centre_frac median / max':28s} {c['centre_frac_median']:9.5f} / "
                         f"{c['centre_frac_max']:.5f}")
    if scores.get("missing"):
        lines.append("not in the run: " + ", ".join(scores["missing"]))
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m pipeline.score RUN TRUTH [--json FILE]`: print the scores (and write them as JSON)."""
    parser = argparse.ArgumentParser(prog="python -m pipeline.score", description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="run directory")
    parser.add_argument("truth", help="truth JSON (fixtures/truth/<capture>.json)")
    parser.add_argument("--json", type=Path, help="also write the scores to this JSON file")
    args = parser.parse_args(argv)
    scores = score(args.run, args.truth)
    print("\n".join(summary_lines(scores)))
    missed = failures(scores, targets_for(scores))
    print("accuracy targets: " + ("all met" if not missed else "missed: " + "; ".join(missed)))
    if args.json:
        from core.files import write_json

        write_json(args.json, scores)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except CaptureError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
