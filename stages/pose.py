"""Stage pose: camera poses of every photo from COLMAP (through pycolmap), in COLMAP's
arbitrary frame; stage register then takes them into the mesh's frame.

The linear photos (OUT/linear/<view>.exr) are tone-mapped to 8-bit grey PNGs with one
global map for every view (a display gamma, or log, of the luminance between
percentiles of all views together), so that a surface has the same grey level in
every photo and SIFT's matches do not depend on exposure. Photos whose long side
exceeds `Conf.max_image_size` are first reduced by the smallest integer factor f that
brings them under it (means of f x f blocks of linear luminance, COLMAP's own
`max_image_size` practice: SIFT's features and the poses they give need no more), one
photo at a time, so only the reduced copies are held; linearize writes such copies
(linear/reduced/<view>.exr, core.copies) while it holds each photo, and pose reads those
instead of the photos when their factor is the one max_image_size asks. Then: SIFT extraction, matching
(exhaustive up to `exhaustive_max` photos, ranked beyond: see below), incremental mapping.
The camera is one shared camera: from OUT/calib/intrinsics.json, else capture.toml
[camera], held fixed unless [camera] refine = true; otherwise self-calibrated by COLMAP.

Outputs: OUT/pose/images/<view>.png (the reduced copies), OUT/pose/luminance/<view>.exr
(where the photos were reduced: their linear luminance and valid blocks at the copies'
size, which register reads), OUT/pose/database.db (their features, in the copies'
pixels), OUT/pose/sparse/ (COLMAP binary model of the largest reconstruction) and
OUT/pose/pose.json (record, views with registered true/false, the intrinsics used at the
linear images' size).

Pixel scale. The sparse model is written in pixels of the images register reads: the
linear photos (OUT/linear/<view>.exr), or the PNG copies when linearize has not run.
With COLMAP's coordinates (origin at the image's top-left corner, pixel (i, j) centred
at (j + 0.5, i + 0.5)) a copy reduced by f x f blocks maps exactly as u_linear = f u_copy:
copy pixel j covers linear pixels [f j, f j + f), centred at f (j + 0.5). So the model is
taken to linear pixels by multiplying its focal lengths, principal point and every
feature's position by f (distortion acts on normalized coordinates: unchanged), with no
half-pixel shift; the camera's size becomes the linear photo's (trailing rows and
columns that fill no block are in the linear photo, not in the copy), and the points'
reprojection errors are recomputed in linear pixels. pose.json's camera gives f
(`colmap_scale`) and the copies' size. Given intrinsics go the other way, divided by
linearize's downscale times f. Pixel thresholds handed to COLMAP (abs_pose_max_error_px,
its matching and mapping errors) are in the copies' pixels.

Ranked matching. Exhaustive matching costs N (N - 1) / 2 pairs, each of them the more the
more features the photos hold; a capture's order is not guaranteed (a ring, an orbit at
several heights, photos renamed), so sequential pairs can miss neighbours. The ranked
matcher matches every pair on each photo's `rank_features` largest-scale features only
(the ones SIFT finds again at other distances and the ones COLMAP keeps first when
`max_features` truncates), in a scratch database, and ranks a photo's partners by their
verified inliers there; then the full features are matched on each photo's
`rank_partners` best partners (the union: a pair is matched once). The first pass is still
over all pairs, at a small fraction of a full pair's cost; the second grows as N.
"""

from __future__ import annotations

import itertools
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import Camera, check_model
from core.capture import Capture, View
from core.errors import CaptureError, StageError
from core.copies import (current_copy, read_reduced, reduce_view, reduced_header, reduction_factor,
                         rescale_reconstruction)
from core.files import read_json, write_exr
from core.linear import luminance, read_luminance
from core.stage import StageResult, fingerprint, progress, up_to_date, write_record

log = logging.getLogger("pipeline.pose")

LUMINANCE_CHANNELS = ("Y", "mask")
"""Channels of OUT/pose/luminance/<view>.exr: the linear luminance reduced to COLMAP's copies
(block means) and its valid blocks (1 or 0)."""

TONE_CURVES = ("gamma", "log")
"""Curves of the global tone map for COLMAP's 8-bit images."""

MATCHERS = ("auto", "exhaustive", "sequential", "ranked")
"""Feature matching choices: auto is exhaustive up to Conf.exhaustive_max photos, then ranked
(module docstring); sequential matches photos that follow each other in name order."""



@dataclass(frozen=True)
class Conf:
    """Options of the pose stage."""

    matcher: str = "auto"
    """auto | exhaustive | sequential | ranked (see MATCHERS)."""
    exhaustive_max: int = 20
    """With matcher auto, the largest photo count matched exhaustively (all pairs); beyond it,
    ranked. Up to here the ranked pairs (at most rank_partners per photo) are most of all
    pairs anyway, and the ranking on few features loses weak pairs that small captures need
    (bench/README.md "scale")."""
    rank_features: int = 1024
    """With ranked matching, the largest-scale features of each photo that rank its partners."""
    rank_partners: int = 8
    """With ranked matching, each photo is matched in full to this many best-ranked partners:
    a ring of 50 photos (7.2 degrees apart) has 8 within 30 degrees of each photo, about as far
    apart as photos still share features (see _ADVICE)."""
    sequential_overlap: int = 10
    """With sequential matching, each photo is matched to this many following ones (in name order)."""
    max_features: int = 4096
    """SIFT features COLMAP keeps per photo, the largest scales (each may carry two
    orientations, so a photo can hold up to twice as many descriptors). A pair's matching
    grows faster than the square of the features; the fixtures' small photos hold fewer, and
    SIFT's threshold fills it on copies of 1000 px and more (bench/README.md "scale")."""
    self_calibration_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model self-calibrated when neither calib/ nor capture.toml gives intrinsics."""
    tone_curve: str = "gamma"
    """gamma | log (see TONE_CURVES): the curve of the global tone map."""
    tone_low_percentile: float = 1.0
    """With the log curve, this percentile of all views' luminance maps to grey 0 (gamma: 0 does)."""
    tone_high_percentile: float = 99.0
    """This percentile of all views' luminance maps to grey 255."""
    sift_peak_threshold: float = 0.001
    """SIFT's difference-of-Gaussians threshold (COLMAP's 0.0067 finds too few features in small photos)."""
    affine_shape: bool = True
    """Estimate affine feature shapes and match guided by the two-view geometry: together they
    keep many more inlier matches between widely separated views (bench/README.md, "pose",
    measures it; bench/pose.py)."""
    init_min_inliers: int = 30
    """Inlier matches the mapper's initial pair needs (COLMAP's 100 suits 24 MP photos,
    not the few hundred features of a 320x240 one)."""
    abs_pose_min_inliers: int = 15
    """2D-3D inliers a photo needs to be registered (COLMAP default 30)."""
    abs_pose_max_error_px: float = 4.0
    """RANSAC threshold of a photo's absolute pose (pixels of the linear photos). COLMAP's
    12 px suits multi-megapixel photos; on a 320 px wide one it is 4 % of the frame and
    admits the mirrored pose of coplanar marker cards (the planar pose ambiguity), which a
    tighter threshold rejects (bench/README.md, "pose", measures it). 4 px is COLMAP's own
    init_max_error and filter_max_reproj_error."""
    min_registered: int = 3
    """Fewer registered photos than this is a StageError (no trustworthy model)."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapper (deterministic runs)."""
    threads: int = -1
    """Threads of COLMAP's feature extraction (-1: all cores). Each photo's features are the
    same on any number of threads; the database numbers the photos in the order their
    extraction finishes, so on more than one thread the database is renumbered in name
    order afterwards (`number_by_name`), and matching and mapping, which follow those
    numbers, see the same database as on one thread (bench/README.md, "pose", measures it)."""
    max_image_size: int = 2000
    """COLMAP works on copies whose longer side is at most this many pixels, reduced from the
    linear photos by the smallest integer factor that fits (block means; see the module
    docstring for the exact pixel scale back); 0 keeps the linear photos' size. COLMAP's own
    default (SiftExtraction.max_image_size 3200) and practice (1600-2000 px for SfM)."""
    match_threads: int = -1
    """Threads of COLMAP's matching and two-view verification (-1: all cores). The
    verification's RANSAC is seeded for each pair (`seed`), so a pair's matches and geometry
    do not depend on the threads or on the order of the pairs (bench/README.md, "pose",
    measures it)."""


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "exhaustive": Conf(matcher="exhaustive"),
    "sequential": Conf(matcher="sequential"),
    "fast": Conf(max_features=2048),
}


# ---------------------------------------------------------------------------------------
# Images for COLMAP
# ---------------------------------------------------------------------------------------


def tone_map_range(lums: list[np.ndarray], masks: list[np.ndarray], curve: str, low: float,
                   high: float) -> tuple[float, float]:
    """The global tone map of a set of views, (lo, hi) in the curve's domain, from the
    `low` and `high` percentiles over the valid pixels of every view together, so one
    surface gets one grey level in every photo. See `tone_map`."""
    if curve not in TONE_CURVES:
        raise CaptureError(f"pose option tone_curve: {curve!r} is not one of {', '.join(TONE_CURVES)}")
    vals = np.concatenate([y[m].ravel() for y, m in zip(lums, masks)])
    vals = vals[np.isfinite(vals)]
    pos = vals[vals > 0]
    if pos.size == 0:
        raise StageError("pose: every photo is black; nothing for SIFT to match (check exposure and linearize)")
    if curve == "log":
        lo, hi = np.percentile(np.log(pos), [low, high])
    else:
        lo, hi = 0.0, float(np.percentile(pos, high)) ** (1 / 2.2)
    if not hi > lo:
        raise StageError("pose: the photos have no contrast after tone mapping; nothing for SIFT to match")
    return float(lo), float(hi)


def tone_map(lum: np.ndarray, curve: str, lo: float, hi: float) -> np.ndarray:
    """Luminance (H, W) -> 8-bit grey (H, W) uint8: 255 clip((c(Y) - lo) / (hi - lo), 0, 1)
    with c(Y) = Y^(1/2.2) ("gamma", the display curve SIFT's thresholds are tuned on) or
    log Y ("log", for scenes of very high dynamic range)."""
    y = np.maximum(np.nan_to_num(np.asarray(lum, dtype=np.float64), nan=0.0), 0)
    with np.errstate(divide="ignore"):
        c = np.log(y) if curve == "log" else y ** (1 / 2.2)
    return np.round(255 * np.clip((c - lo) / (hi - lo), 0, 1)).astype(np.uint8)


def read_raw_view(view: View) -> tuple[np.ndarray, np.ndarray, float]:
    """Fallback when linearize has not run: the middle exposure of a view's RAW files,
    demosaiced by LibRaw with a linear curve and no auto-brightness, as luminance
    (H, W) of the full sensor, in arbitrary units (SIFT only needs consistent contrast)."""
    import rawpy

    path = view.files[len(view.files) // 2]
    try:
        with rawpy.imread(str(path)) as raw:
            rgb = raw.postprocess(gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=True,
                                  output_color=rawpy.ColorSpace.sRGB)
    except (rawpy.LibRawError, OSError) as exc:
        raise CaptureError(f"{path}: cannot be decoded as RAW ({exc}); replace or remove the file") from None
    lum = luminance(rgb.astype(np.float64) / 65535.0)
    return lum, lum < 0.999, 1.0


# ---------------------------------------------------------------------------------------
# Camera
# ---------------------------------------------------------------------------------------


def camera_source(capture: Capture, out_dir: Path
                  ) -> tuple[str, str | None, list[float] | None, bool, tuple[int, int] | None]:
    """Where the intrinsics come from: (source, model, full-sensor params, refine, full size or None).

    calib (OUT/calib/intrinsics.json) wins over capture.toml [camera]; with neither, the
    camera is self-calibrated (model None)."""
    refine = bool(capture.conf.camera.refine)
    calib = out_dir / "calib" / "intrinsics.json"
    if calib.is_file():
        data = read_json(calib)
        for key in ("model", "params", "width", "height"):
            if key not in data:
                raise CaptureError(f"{calib}: missing key {key!r}; re-run calib intrinsics")
        params = check_model(data["model"], data["params"], str(calib)).tolist()
        return "calib", data["model"], params, refine, (int(data["width"]), int(data["height"]))
    if capture.conf.camera.model is not None:
        where = f"{capture.root / 'capture.toml'} [camera]"
        params = check_model(capture.conf.camera.model, capture.conf.camera.params, where).tolist()
        return "capture.toml", capture.conf.camera.model, params, refine, None
    return "self-calibrated", None, None, True, None


# ---------------------------------------------------------------------------------------
# The stage
# ---------------------------------------------------------------------------------------


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """COLMAP on the capture's photos; see the module docstring for the outputs."""
    import pycolmap

    if conf.matcher not in MATCHERS:
        raise CaptureError(f"pose option matcher: {conf.matcher!r} is not one of {', '.join(MATCHERS)}")
    out_dir = Path(out_dir)
    if capture.poses is not None:
        log.info("poses given in %s: pose skipped", capture.poses)
        return StageResult("pose", counts={"photos": len(capture.views)}, metrics={"given_poses": str(capture.poses)},
                           skipped=True)
    pose_dir = out_dir / "pose"
    linear = {v.name: out_dir / "linear" / f"{v.name}.exr" for v in capture.views}
    have_linear = all(p.is_file() for p in linear.values())
    copies = _linearize_copies(linear, conf.max_image_size) if have_linear else None
    source, model, params, refine, calib_size = camera_source(capture, out_dir)
    inputs = ([c[0] for c in copies.values()] if copies else list(linear.values()) if have_linear
              else [f for v in capture.views for f in v.files])
    if source == "calib":
        inputs.append(out_dir / "calib" / "intrinsics.json")
    fp = fingerprint(conf, inputs, extra={"camera": [source, model, params, refine],
                                          "views": [v.name for v in capture.views]})
    record = pose_dir / "pose.json"
    if not force and (done := up_to_date(record, fp, out_dir)):
        return done

    t0 = time.perf_counter()
    warnings: list[str] = []
    if not have_linear:
        warnings.append("linear photos missing (linearize not run): features from LibRaw's linear decode of "
                        "the RAW files")
    # One photo at a time: only the reduced copies stay in memory.
    lums, masks, scales, sizes = [], [], [], set()
    factor = None
    for view in progress(capture.views, "pose: reading", unit="photo"):
        if copies:
            # linearize's copy: the same block means of the same luminance (up to rounding).
            path, factor, (w, h) = copies[view.name]
            rgb, small_mask, ds = read_reduced(path)
            small, ds = luminance(rgb).astype(np.float32), ds / factor
            sizes.add((h, w))
        else:
            lum, mask, ds = read_luminance(linear[view.name]) if have_linear else read_raw_view(view)
            sizes.add(lum.shape)
            if factor is None:
                factor = reduction_factor(*lum.shape, conf.max_image_size)
            small, small_mask = reduce_view(lum, mask, factor)
            del lum, mask
        lums.append(small), masks.append(small_mask), scales.append(ds)
    if len(sizes) != 1 or len(set(scales)) != 1:
        raise CaptureError(f"{out_dir / 'linear'}: the photos differ in size or downscale ({sorted(sizes)}); "
                           f"one shared camera needs photos of one size")
    height, width = next(iter(sizes))
    downscale = scales[0]
    full_size = (int(round(width * downscale)), int(round(height * downscale)))
    if calib_size is not None and calib_size != full_size:
        raise CaptureError(f"{out_dir / 'calib' / 'intrinsics.json'}: calibrated for {calib_size[0]}x{calib_size[1]} "
                           f"but the photos are {full_size[0]}x{full_size[1]}; calibrate with this camera setting")
    copy_h, copy_w = lums[0].shape
    lo, hi = tone_map_range(lums, masks, conf.tone_curve, conf.tone_low_percentile, conf.tone_high_percentile)
    t_read = time.perf_counter() - t0
    # The model goes to the pixels of what register reads: the linear photos, else the PNGs.
    model_scale = factor if have_linear else 1

    import cv2

    pose_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".pose.", dir=pose_dir))
    try:
        images = work / "images"
        images.mkdir()
        names = []
        # The reduced linear luminance too, where the model goes to the linear photos' pixels
        # from copies of another size: register fits its edges on exactly these.
        keep_luminance = have_linear and factor > 1
        if keep_luminance:
            (work / "luminance").mkdir()
        for view, lum, mask in progress(list(zip(capture.views, lums, masks)), "pose: COLMAP's copies",
                                        unit="photo"):
            name = f"{view.name}.png"
            if not cv2.imwrite(str(images / name), tone_map(lum, conf.tone_curve, lo, hi)):
                raise OSError(f"{images / name}: cannot write PNG")
            names.append(name)
            if keep_luminance:
                write_exr(work / "luminance" / f"{view.name}.exr", np.stack([lum, mask.astype(np.float32)], axis=-1),
                          channels=LUMINANCE_CHANNELS, metadata={"pipeline:reduction": factor}, compression="none")
        del lums, masks
        result = _colmap(conf, work, names, model, params, refine, downscale * factor, (copy_w, copy_h), warnings,
                         model_scale, (width, height))
        rec, timings = result
        db = pycolmap.Database.open(str(work / "database.db"))
        try:
            matched_pairs = db.num_matched_image_pairs()
        finally:
            db.close()
        # Publish: images, database, sparse, then the record last.
        for sub in ("images", "sparse", "luminance"):
            if (pose_dir / sub).exists():
                shutil.rmtree(pose_dir / sub)
            if (work / sub).exists():
                os.replace(work / sub, pose_dir / sub)
        os.replace(work / "database.db", pose_dir / "database.db")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if not have_linear:
        # The model is in the PNG copies' pixels: register reads those.
        width, height, downscale = copy_w, copy_h, downscale * factor

    reg_names = {img.name for img in rec.images.values() if img.has_pose}
    views = [{"view": v.name, "photo": v.photo, "image": n, "registered": n in reg_names}
             for v, n in zip(capture.views, names)]
    n_reg, n_all = len(reg_names), len(views)
    log.info("registered %d of %d photos", n_reg, n_all)
    unregistered = [v["photo"] for v in views if not v["registered"]]
    if unregistered:
        warnings.append(f"COLMAP did not register {len(unregistered)} of {n_all} photos: {', '.join(unregistered)} "
                        f"(cameras.json lists them with registered: false)")
    cam = next(iter(rec.cameras.values()))
    camera = {"model": cam.model.name, "params": list(map(float, cam.params)), "width": width, "height": height,
              "downscale": downscale, "full_width": full_size[0], "full_height": full_size[1],
              "source": source, "refine": refine, "colmap_scale": factor, "colmap_width": copy_w,
              "colmap_height": copy_h}
    timings["read_and_tone_map"] = t_read
    total = time.perf_counter() - t0
    stage = StageResult(
        "pose",
        outputs={"database": "pose/database.db", "sparse": "pose/sparse", "images": "pose/images",
                 "record": "pose/pose.json", **({"luminance": "pose/luminance"} if keep_luminance else {})},
        counts={"photos": n_all, "registered": n_reg, "points": rec.num_points3D(), "colmap_scale": factor,
                "observations": rec.compute_num_observations(), "matched_pairs": matched_pairs},
        metrics={"reprojection_px": float(rec.compute_mean_reprojection_error()),
                 "mean_track_length": float(rec.compute_mean_track_length()),
                 "seconds": total, "seconds_per_photo": total / n_all,
                 **{f"seconds_{k}": v for k, v in timings.items()}},
        warnings=warnings,
    )
    write_record(record, fp, stage, views=views, camera=camera, tone_map={"curve": conf.tone_curve, "lo": lo, "hi": hi},
                 matcher=_matcher(conf, n_all))
    return stage


def _linearize_copies(linear: dict[str, Path], max_image_size: int
                      ) -> dict[str, tuple[Path, int, tuple[int, int]]] | None:
    """Per view its linear photo's reduced copy (core.copies), the copy's factor and the
    photo's (width, height), when linearize wrote a current copy of every photo at the factor
    `max_image_size` asks of it; else None (pose reduces the photos itself)."""
    paths = {name: current_copy(path) for name, path in linear.items()}
    if not all(paths.values()):
        return None
    copies = {}
    for name, path in paths.items():
        factor, (width, height) = reduced_header(path)
        if factor != reduction_factor(height, width, max_image_size):
            log.info("pose: %s is reduced %dx, max_image_size %d asks another factor: the photos are read",
                     path, factor, max_image_size)
            return None
        copies[name] = (path, factor, (width, height))
    return copies


def _matcher(conf: Conf, n: int) -> str:
    if conf.matcher == "auto":
        return "exhaustive" if n <= conf.exhaustive_max else "ranked"
    return conf.matcher


def _colmap(conf: Conf, work: Path, names: list[str], model: str | None, params: list[float] | None,
            refine: bool, downscale: float, size: tuple[int, int], warnings: list[str], model_scale: int = 1,
            model_size: tuple[int, int] | None = None):
    """Extraction, matching and mapping in `work` on images of `size` (width, height),
    `downscale` times smaller than the full sensor (given `params` are full-sensor);
    returns the largest reconstruction, rescaled by `model_scale` to images of
    `model_size` (`rescale_reconstruction`) and written to work/sparse, and the time of
    each step."""
    import pycolmap

    db = work / "database.db"
    timings = {}
    # What COLMAP is not given a seed for draws from the calling thread's generator:
    # seeded here, a run does not depend on what ran before it in the process.
    pycolmap.set_random_seed(conf.seed)
    reader = pycolmap.ImageReaderOptions()
    if model is not None:
        full = Camera("", model, int(round(size[0] * downscale)), int(round(size[1] * downscale)), params)
        lin = full.scaled(downscale) if downscale != 1.0 else full
        reader.camera_model = model
        reader.camera_params = ",".join(repr(float(p)) for p in lin.params)
    else:
        reader.camera_model = conf.self_calibration_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = conf.max_features
    extraction.sift.peak_threshold = conf.sift_peak_threshold
    extraction.sift.estimate_affine_shape = conf.affine_shape
    extraction.num_threads = conf.threads
    t = time.perf_counter()
    pycolmap.extract_features(db, work / "images", image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    if conf.threads != 1:
        number_by_name(db)
    timings["extract"] = time.perf_counter() - t

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.match_threads
    matching.guided_matching = conf.affine_shape
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf.seed
    t = time.perf_counter()
    matcher = _matcher(conf, len(names))
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    elif matcher == "ranked":
        pairs, alone = rank_pairs(db, work / "rank.db", conf, verification)
        timings["rank"] = time.perf_counter() - t
        if alone:
            warnings.append(f"ranked matching: {', '.join(alone)} matched no photo on its "
                            f"{conf.rank_features} largest features: not matched in full")
        (work / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = work / "pairs.txt"
        pycolmap.match_image_pairs(db, matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = conf.sequential_overlap
        pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    timings["match"] = time.perf_counter() - t

    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = conf.seed
    # The mapper is deterministic only on one thread; it takes well under a second here.
    options.num_threads = 1
    options.min_model_size = min(options.min_model_size, conf.min_registered)
    options.mapper.init_min_num_inliers = conf.init_min_inliers
    options.mapper.abs_pose_min_num_inliers = conf.abs_pose_min_inliers
    options.mapper.abs_pose_max_error = conf.abs_pose_max_error_px
    fixed = model is not None and not refine
    options.ba_refine_focal_length = not fixed
    options.ba_refine_extra_params = not fixed
    options.ba_refine_principal_point = False
    options.mapper.abs_pose_refine_focal_length = not fixed
    options.mapper.abs_pose_refine_extra_params = not fixed
    t = time.perf_counter()
    models_dir = work / "models"
    models_dir.mkdir()
    recs = pycolmap.incremental_mapping(db, work / "images", models_dir, options)
    timings["map"] = time.perf_counter() - t
    if not recs:
        raise StageError(f"pose: COLMAP registered none of {len(names)} photos. {_why_no_model(db, options)}")
    sizes = sorted(((r.num_reg_images(), k) for k, r in recs.items()), reverse=True)
    rec = recs[sizes[0][1]]
    if len(recs) > 1:
        warnings.append(f"COLMAP split the photos into {len(recs)} models of {[s for s, _ in sizes]} photos; "
                        f"the largest is kept")
    if rec.num_reg_images() < conf.min_registered:
        raise StageError(f"pose: COLMAP registered only {rec.num_reg_images()} of {len(names)} photos "
                         f"(need {conf.min_registered}). {_why_no_model(db, options)}")
    if model_scale != 1:
        rescale_reconstruction(rec, model_scale, model_size)
    (work / "sparse").mkdir()
    rec.write(work / "sparse")
    return rec, timings


def number_by_name(db_path: Path) -> None:
    """Renumber a database of extracted features (one camera, one image per frame) so its
    images, and their frames, are numbered 1, 2, ... in name order, as one extraction
    thread numbers them; the cameras, rigs, keypoints and descriptors are copied as they
    are. Replaces the file at `db_path` (a new database, then a rename)."""
    import pycolmap

    db_path = Path(db_path)
    tmp = db_path.with_name(f".{db_path.name}.renumbered")
    tmp.unlink(missing_ok=True)
    src, dst = pycolmap.Database.open(str(db_path)), pycolmap.Database.open(str(tmp))
    try:
        for camera in src.read_all_cameras():
            dst.write_camera(camera, use_camera_id=True)
        for rig in src.read_all_rigs():
            dst.write_rig(rig, use_rig_id=True)
        frames = {f.frame_id: f for f in src.read_all_frames()}
        for new_id, image in enumerate(sorted(src.read_all_images(), key=lambda im: im.name), start=1):
            old = frames[image.frame_id]
            if [d.id for d in old.data_ids] != [image.image_id]:
                raise StageError(f"pose: {db_path}: frame {old.frame_id} does not hold image {image.name} alone; "
                                 f"cannot renumber it (run pose with threads = 1)")
            frame = pycolmap.Frame()
            frame.frame_id, frame.rig_id = new_id, old.rig_id
            for d in old.data_ids:
                frame.add_data_id(pycolmap.data_t(d.sensor_id, new_id))
            copy = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=new_id)
            copy.frame_id = new_id
            dst.write_frame(frame, use_frame_id=True)
            dst.write_image(copy, use_image_id=True)
            dst.write_keypoints(new_id, src.read_keypoints(image.image_id))
            dst.write_descriptors(new_id, src.read_descriptors(image.image_id))
    finally:
        src.close(), dst.close()
    os.replace(tmp, db_path)


def largest_features(keypoints: np.ndarray, count: int) -> np.ndarray:
    """Indices (ascending) of the `count` largest-scale rows of COLMAP keypoints (M, 6)
    (x, y, a11, a12, a21, a22: scale sqrt |det A|) or (M, 4) (x, y, scale, orientation);
    all rows when there are no more. Ties go to the earlier row (a stable order)."""
    kp = np.asarray(keypoints, dtype=np.float64)
    if len(kp) <= count:
        return np.arange(len(kp))
    if kp.shape[1] >= 6:
        scale = np.sqrt(np.abs(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4]))
    else:
        scale = kp[:, 2]
    return np.sort(np.argsort(-scale, kind="stable")[:count])


def best_partners(n: int, scores: dict[tuple[int, int], tuple[float, ...]],
                  partners: int) -> list[tuple[int, int]]:
    """The pairs (i < j, sorted) of `n` photos (0 .. n-1) made of each photo's `partners`
    partners of highest score (`scores` of pairs (i, j), i < j, compared as tuples; a pair
    not in it, or whose score is all 0, is never chosen); ties go to the lower index."""
    if partners < 1:
        raise CaptureError(f"pose option rank_partners: {partners} must be at least 1")
    ranked: dict[int, list[tuple[float, int, int]]] = {i: [] for i in range(n)}
    for (i, j), s in scores.items():
        if any(v > 0 for v in s):
            key = tuple(-v for v in s)
            ranked[i].append((key, j))
            ranked[j].append((key, i))
    chosen = set()
    for i, cands in ranked.items():
        for _, j in sorted(cands)[:partners]:
            chosen.add((min(i, j), max(i, j)))
    return sorted(chosen)


def rank_pairs(db_path: Path, rank_db: Path, conf: Conf,
               verification) -> tuple[list[tuple[str, str]], list[str]]:
    """The photo pairs of ranked matching (module docstring), as image names, and the photos
    in none of them (no verified match on their largest features): a copy of the
    database at `rank_db` keeps each photo's conf.rank_features largest-scale features, is
    matched exhaustively (no guided matching: the ranking needs counts, not every match)
    and each photo's conf.rank_partners partners with the most verified inliers there are
    chosen (`best_partners`); among pairs of equal inliers (none, for a photo that verifies
    with no other on so few features), the one with more raw matches."""
    import pycolmap

    if conf.rank_features < 1:
        raise CaptureError(f"pose option rank_features: {conf.rank_features} must be at least 1")
    import sqlite3

    # SQLite's backup, not a file copy: it includes what is still in the write-ahead log.
    src, dst = sqlite3.connect(str(db_path)), sqlite3.connect(str(rank_db))
    try:
        src.backup(dst)
    finally:
        src.close(), dst.close()
    db = pycolmap.Database.open(str(rank_db))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        kept = {}
        for im in progress(images, "pose: ranking features", unit="photo"):
            kp = db.read_keypoints(im.image_id)
            desc = db.read_descriptors(im.image_id)
            keep = largest_features(kp, conf.rank_features)
            kept[im.image_id] = (kp[keep], pycolmap.FeatureDescriptors(desc.type, desc.data[keep]))
        db.clear_keypoints()
        db.clear_descriptors()
        for image_id, (kp, desc) in kept.items():
            db.write_keypoints(image_id, kp)
            db.write_descriptors(image_id, desc)
        del kept
    finally:
        db.close()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = conf.match_threads
    pycolmap.match_exhaustive(rank_db, matching_options=matching, verification_options=verification,
                              device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(str(rank_db))
    try:
        counts = [dict(zip(*db.read_two_view_geometry_num_inliers())), dict(zip(*db.read_num_matches()))]
    finally:
        db.close()
    index = {im.image_id: k for k, im in enumerate(images)}
    scores = {}
    for pair_id in counts[1]:
        a, b = (index[int(i)] for i in pycolmap.pair_id_to_image_pair(pair_id))
        scores[(min(a, b), max(a, b))] = tuple(float(c.get(pair_id, 0)) for c in counts)
    pairs = best_partners(len(images), scores, conf.rank_partners)
    paired = {i for pair in pairs for i in pair}
    alone = [images[i].name for i in range(len(images)) if i not in paired]
    return [(images[i].name, images[j].name) for i, j in pairs], alone


def tracks_in_three_photos(matches: dict[tuple[int, int], np.ndarray]) -> tuple[dict, dict]:
    """Feature tracks of the verified matches, counted where they join three or more photos.

    `matches` maps a photo pair (id1, id2) to its verified matches (M, 2) (feature indices
    in photo id1 and id2). Tracks are the connected components of the features under
    these matches (COLMAP's transitive correspondences). Returns (pairs, triples): for each
    photo pair, the number of tracks through both photos and at least one more; for each
    photo triple (sorted ids), the number of tracks through all three. These are what
    COLMAP's incremental mapper needs: the initial pair's triangulation skips two-view
    tracks (IncrementalTriangulator ignore_two_view_tracks) and a pair with fewer than
    abs_pose_min_num_inliers points left is a bad initial pair; a photo added later needs as
    many points of the model seen in it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ends = [np.asarray(m, dtype=np.int64).reshape(-1, 2) for m in matches.values()]
    if not ends or not sum(len(e) for e in ends):
        return {}, {}
    # Nodes are (photo, feature); a verified match is an edge between two of them.
    a = np.concatenate([np.stack([np.full(len(e), i), e[:, 0]], 1) for (i, _), e in zip(matches, ends)])
    b = np.concatenate([np.stack([np.full(len(e), j), e[:, 1]], 1) for (_, j), e in zip(matches, ends)])
    nodes, index = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    index = index.ravel()
    n = len(nodes)
    graph = coo_matrix((np.ones(len(a)), (index[:len(a)], index[len(a):])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    photos: dict[int, set[int]] = {}
    for lab, photo in np.unique(np.stack([label, nodes[:, 0]], 1), axis=0):
        photos.setdefault(int(lab), set()).add(int(photo))
    pairs: dict[tuple[int, int], int] = {}
    triples: dict[tuple[int, int, int], int] = {}
    for ids in photos.values():
        if len(ids) < 3:
            continue
        ids = sorted(ids)
        for pair in itertools.combinations(ids, 2):
            pairs[pair] = pairs.get(pair, 0) + 1
        for triple in itertools.combinations(ids, 3):
            triples[triple] = triples.get(triple, 0) + 1
    return pairs, triples


_ADVICE = ("The photos are too far apart, or too plain, for their features to match across three views: take "
           "more photos, with under ~30 degrees between neighbours (fixtures/captures/default: 12 photos 30 degrees "
           "apart, all registered; its every other photo, 60 degrees apart, is refused with 2 points in three "
           "photos), add textured markers, or give the poses in capture.toml ([poses] path = \"cameras.json\").")
"""The end of a refusal for want of points seen in three photos: what to do."""


def _why_no_model(db_path: Path, options) -> str:
    """Why the mapper made no model of three or more photos, with the numbers, from
    COLMAP's database: the points that join three photos (what the mapper needs), the
    verified pairs, the photos that match no other, and COLMAP's initial-pair test on the
    best pair, repeated as the mapper runs it (IncrementalMapperImpl::
    EstimateInitialTwoViewGeometry: RANSAC at init_max_error, 30 trials at least)."""
    import pycolmap

    need = options.mapper.abs_pose_min_num_inliers
    db = pycolmap.Database.open(str(db_path))
    try:
        images = {im.image_id: im for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        matches = {}
        for pair_id, geometry in zip(pair_ids, geometries):
            if len(geometry.inlier_matches):
                matches[tuple(int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))] = geometry.inlier_matches
        init = _initial_pair_test(db, images, matches, options) if matches else ""
    finally:
        db.close()
    name = {i: im.name for i, im in images.items()}
    n_pairs = len(images) * (len(images) - 1) // 2
    if not matches:
        return (f"No pair of the {len(images)} photos has geometrically verified matches (COLMAP's min_num_inliers, "
                f"{pycolmap.TwoViewGeometryOptions().min_num_inliers}). {_ADVICE}")
    pairs, triples = tracks_in_three_photos(matches)
    ranked = sorted(matches.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    listed = ", ".join(f"{name[i]}-{name[j]} {len(m)}" for (i, j), m in ranked[:4])
    listed += ", ..." if len(ranked) > 4 else ""
    matched = {i for ij in matches for i in ij}
    alone = [name[i] for i in sorted(images) if i not in matched]
    alone = f"; {', '.join(alone)} match{'es' if len(alone) == 1 else ''} no other photo" if alone else ""
    if triples:
        best, n3 = min(triples.items(), key=lambda kv: (-kv[1], kv[0]))
        three = (f"at most {n3} points are seen in three photos ({', '.join(name[i] for i in best)}), and no pair "
                 f"has more than {max(pairs.values())} of its matches seen in a third photo")
    else:
        three = "no point is seen in three photos"
    return (f"An SfM model needs points seen in three or more photos: the initial pair needs {need} of its matches "
            f"also seen in a third photo, and each photo added {need} points of the model seen in it "
            f"(abs_pose_min_inliers); here {three}. Verified matches join {len(matches)} of {n_pairs} photo pairs "
            f"({listed}){alone}. {init}{_ADVICE}")


def _initial_pair_test(db, images: dict, matches: dict, options) -> str:
    """COLMAP's initial-pair test on the pair with the most verified matches, as a
    sentence with its numbers and the thresholds it misses (empty when it passes)."""
    import pycolmap

    mapper = options.mapper
    (i, j), m = min(matches.items(), key=lambda kv: (-len(kv[1]), kv[0]))
    cam_i, cam_j = db.read_camera(images[i].camera_id), db.read_camera(images[j].camera_id)
    pts_i = db.read_keypoints(i)[:, :2].astype(np.float64)
    pts_j = db.read_keypoints(j)[:, :2].astype(np.float64)
    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.ransac.min_num_trials = 30
    two_view.ransac.max_error = mapper.init_max_error
    two_view.ransac.random_seed = options.random_seed
    geometry = pycolmap.estimate_calibrated_two_view_geometry(cam_i, pts_i, cam_j, pts_j, m, two_view)
    pair = f"{images[i].name} and {images[j].name}"
    if not pycolmap.estimate_two_view_geometry_pose(cam_i, pts_i, cam_j, pts_j, geometry):
        return f"The best pair, {pair}, gives no relative pose. "
    config = pycolmap.TwoViewGeometryConfiguration(int(geometry.config)).name.lower()
    n_in = len(geometry.inlier_matches)
    angle = float(np.degrees(geometry.tri_angle))
    t = np.asarray(geometry.cam2_from_cam1.translation, dtype=np.float64)
    misses = []
    if n_in < mapper.init_min_num_inliers:
        misses.append(f"{n_in} inliers < {mapper.init_min_num_inliers}")
    if angle <= mapper.init_min_tri_angle:
        misses.append(f"triangulation angle {angle:.1f} <= {mapper.init_min_tri_angle:g} degrees")
    if abs(t[2]) >= mapper.init_max_forward_motion:
        why = (" (a planar pair's translation from the homography is in units of the plane's distance, not 1: "
               f"as a unit vector {abs(t[2]) / np.linalg.norm(t):.2f})") if "planar" in config else ""
        misses.append(f"forward motion {abs(t[2]):.2f} >= {mapper.init_max_forward_motion:g}{why}")
    verdict = ("fails the mapper's initial-pair test: " + "; ".join(misses)) if misses else \
        "passes the mapper's initial-pair test, but too few of its matches are seen in a third photo"
    return (f"The best pair, {pair} ({config}, {n_in} inliers at {mapper.init_max_error:g} px, triangulation "
            f"angle {angle:.1f} degrees), {verdict}. ")
