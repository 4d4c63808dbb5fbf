"""Stage linearize: the capture's RAW photos to linear HDR radiance in photo units,
linear/<view>.exr, one view per camera position (a photo or an exposure bracket).

The development itself (decode, demosaic, merge, colour, downscale) is core.develop's
`linearize_view`; the stage finds the views, checks that they come from one camera at
one size, develops them in worker processes with bounded memory, applies calib's colour
matrix and flat field when the capture has them, drops bad photos with --skip-bad, and
writes each view atomically.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.capture import Capture
from core.develop import (BadFile, BadView, DevelopConf, Shot, check_consistent,
                          check_develop_conf, inspect_file, linearize_view)
from core.develop.decode import JPEG_SUFFIXES
from core.copies import reduction_factor, write_reduced
from core.errors import CaptureError
from core.files import EXR_COMPRESSIONS, read_json
from core.linear import write_linear
from core.stage import StageResult, fingerprint, progress, up_to_date, write_record

log = logging.getLogger("pipeline.linearize")


@dataclass(frozen=True)
class Conf(DevelopConf):
    """Options of the linearize stage: RAW development's (core.develop.DevelopConf) and the
    stage's own."""

    skip_bad: bool = False
    """Skip (and list) unreadable, empty or inconsistent photos instead of stopping with an error
    (`--skip-bad`)."""
    workers: int = 2
    """Views linearized concurrently: worker processes, each holding one view's bracket in
    memory (fewer when the free memory would not hold them, `_bounded_workers`)."""
    compression: str = "none"
    """OpenEXR compression of linear/<view>.exr (lossless, core.files.EXR_COMPRESSIONS).
    Noisy float32 photos shrink little while zip costs more than all of linearize's
    arithmetic (bench/README.md, "scale", measures both)."""

    reduced_size: int = 2000
    """Long side, at most, of each photo's reduced copy, linear/reduced/<view>.exr, written
    while the photo is in memory (core.copies; the smallest integer factor that fits; none
    when the photo fits already, or 0). pose uses the copies when its max_image_size gives
    the same factor (its default does), gather's near field always."""

    def __post_init__(self):
        _check_conf(self)


def _check_conf(conf: Conf) -> None:
    check_develop_conf(conf)
    if conf.reduced_size < 0:
        raise CaptureError(f"linearize reduced_size: {conf.reduced_size} must be >= 0 (0: no reduced copies)")
    if conf.compression not in EXR_COMPRESSIONS:
        raise CaptureError(f"linearize compression: {conf.compression!r} is not one of "
                           f"{', '.join(EXR_COMPRESSIONS)}")
    if conf.workers < 1:
        raise CaptureError("linearize: workers must be >= 1")


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(max_size=1024),
    "sharp": Conf(demosaic="malvar"),
}
"""Named option sets: "fast" writes linear/<view>.exr downscaled to <= 1024 px, "sharp" uses Malvar."""


# ---------------------------------------------------------------------------
# The stage

SIDECAR_SUFFIXES = (".xmp",)
"""Files beside the photos that hold edits, not pixels: ignored with a warning."""


def _view_files(capture: Capture, result: StageResult) -> list[tuple[str, list[Path]]]:
    """The capture's views with their photo files; sidecars dropped, empty bracket
    folders refused."""
    from core.capture import PHOTO_SUFFIXES

    base = capture.root / capture.conf.photos.glob.split("*", 1)[0].rstrip("/")
    if base.is_dir():
        for sub in sorted(p for p in base.rglob("*") if p.is_dir() and not p.name.startswith(".")):
            if not any(q.is_file() and not q.name.startswith(".") for q in sub.rglob("*")):
                raise CaptureError(f"{sub}: an empty folder among the photos; put the bracket's RAW files in it "
                                   f"or remove it")
    views = []
    for view in capture.views:
        files = []
        for f in view.files:
            if f.suffix.lower() in SIDECAR_SUFFIXES:
                result.warnings.append(f"{f.name}: sidecar file ignored")
            elif f.suffix.lower() in PHOTO_SUFFIXES or f.suffix.lower() in JPEG_SUFFIXES:
                files.append(f)
            else:
                raise CaptureError(f"{f}: not a photo ({f.suffix or 'no suffix'}); the photos folder holds RAW "
                                   f"files ({', '.join(PHOTO_SUFFIXES[:5])}, ...) or linear TIFF/EXR: move it out")
        views.append((view.name, files))
    return views


def _inspect_all(views, conf: Conf, skipped: list[dict]) -> tuple[list[tuple[str, list[Path]]], dict[Path, Shot]]:
    """Open every file once before any pixel is decoded, so that a bad file stops the
    stage before anything is written; with skip_bad, drop it (and photos from another
    camera or of another size than the majority)."""
    shots: dict[Path, Shot] = {}
    for name, files in views:
        for f in files:
            try:
                shots[f] = inspect_file(f)
            except BadFile as exc:
                if not conf.skip_bad:
                    raise
                skipped.append({"file": str(f), "reason": str(exc)})
    if not shots:
        raise CaptureError(f"no readable photos: {skipped[0]['reason'] if skipped else 'none given'}")
    ordered = list(shots.values())
    if conf.skip_bad:
        common = collections.Counter((s.camera, s.width, s.height) for s in ordered).most_common(1)[0][0]
        for s in ordered:
            if (s.camera, s.width, s.height) != common:
                skipped.append({"file": str(s.path), "reason": f"{s.camera!r} {s.width}x{s.height} differs from "
                                f"the other photos' {common[0]!r} {common[1]}x{common[2]}"})
                del shots[s.path]
    else:
        check_consistent(ordered, "all photos of a capture")
    kept = [(name, [f for f in files if f in shots]) for name, files in views]
    return [(name, files) for name, files in kept if files], shots


BYTES_PER_PIXEL_SHOT = 96
"""Peak working memory of linearize_view per pixel and exposure, with a margin over what
tracemalloc measures (bench/README.md, "stages"); bounds the concurrent views."""


def _bounded_workers(requested: int, views, shots: dict[Path, Shot]) -> int:
    """At most `requested` views at once, fewer when their brackets would not fit in half
    of the memory available now."""
    largest = max(sum(shots[f].width * shots[f].height for f in files) for _, files in views)
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return max(1, min(requested, len(views)))
    fit = int(0.5 * available // max(1, largest * BYTES_PER_PIXEL_SHOT))
    workers = max(1, min(requested, len(views), fit))
    if workers < min(requested, len(views)):
        log.info("linearize: %d view(s) at once (memory: %.1f GB free)", workers, available / 1e9)
    return workers


def _worker_init() -> None:
    """A linearize worker process computes on one thread: the pool's processes are the
    parallelism (one view each), and nested OpenCV or OpenEXR threads would only contend."""
    import cv2
    import OpenImageIO as oiio

    cv2.setNumThreads(1)
    oiio.attribute("threads", 1)
    oiio.attribute("exr_threads", 1)


WORKER_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(1 << 40)}
"""glibc malloc settings of the worker processes: freed blocks are kept for reuse instead of
returned to the system (no mmap for large blocks, no heap trimming). A view's arrays are
hundreds of MB each, above malloc's largest mmap threshold (32 MB), so by default every one
is fresh pages that the kernel zero-fills on first touch; on a 24 MP photo that was more
system time than the computation (bench/README.md, "scale"). A worker's resident memory then
stays at its largest view's peak, which bounds it anyway. Given by environment because
mallopt's trim threshold is an int, below one 24 MP view's heap. Ignored by other C libraries."""


@contextlib.contextmanager
def _environment(values: dict[str, str]):
    """os.environ updated by `values` for the body (processes spawned in it inherit them)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _linearize_task(name: str, files: list[Path], conf: Conf, colour_matrix, flatfield, staging: Path):
    """`_linearize_one` in a worker: (name, (summary or None, the files skip_bad dropped))."""
    skipped: list[dict] = []
    return name, (_linearize_one(name, files, conf, colour_matrix, flatfield, staging, skipped), skipped)


def _linearize_all(views, conf: Conf, colour_matrix, flatfield, staging: Path, workers: int):
    """Yield (name, (summary, skipped files)) per view as each finishes. With one worker in
    this process; otherwise in a pool of `workers` processes (spawned: the parent may hold
    threads), each holding one view at a time, so memory is bounded by the workers' count
    (`_bounded_workers`) and not by the views'."""
    if workers <= 1:
        for name, files in views:
            yield _linearize_task(name, files, conf, colour_matrix, flatfield, staging)
        return
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                                initializer=_worker_init) as pool:
        # The workers are spawned by the submits, with this environment.
        with _environment(WORKER_MALLOC_ENV):
            futures = [pool.submit(_linearize_task, name, files, conf, colour_matrix, flatfield, staging)
                       for name, files in views]
        try:
            for fut in concurrent.futures.as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _linearize_one(name: str, files: list[Path], conf: Conf, colour_matrix, flatfield, staging: Path,
                   skipped: list[dict]) -> dict | None:
    """Linearize one view into staging/<name>.exr; its summary for linearize.json, or None
    when skip_bad dropped all its files."""
    import time

    files = list(files)
    while True:
        start = time.perf_counter()
        try:
            image = linearize_view(files, conf, colour_matrix=colour_matrix, flatfield=flatfield)
            break
        except BadFile as exc:
            if not conf.skip_bad or exc.path not in files:
                raise
            skipped.append({"file": str(exc.path), "reason": str(exc)})
            files.remove(exc.path)
            if not files:
                return None
        except BadView as exc:
            if not conf.skip_bad:
                raise
            skipped.extend({"file": str(f), "reason": str(exc)} for f in files)
            return None
    write_linear(staging / f"{name}.exr", image, conf.compression)
    factor = reduction_factor(*image.rgb.shape[:2], conf.reduced_size)
    if factor > 1:
        (staging / "reduced").mkdir(exist_ok=True)
        # linearize_view's mask holds only finite pixels already.
        write_reduced(staging / "reduced" / f"{name}.exr", image.rgb, image.mask, image.downscale, factor)
    seconds = time.perf_counter() - start
    meta = image.meta
    w, h = meta["pipeline:sensor_size"]
    return {
        "files": [str(f) for f in files],
        "make": meta["pipeline:make"], "model": meta["pipeline:model"],
        "levels": meta["pipeline:levels"], "exposure": meta["pipeline:exposures"],
        "settings": meta["pipeline:settings"],
        "colour_matrix": meta["pipeline:colour_matrix"], "colour_source": meta["pipeline:colour_source"],
        "neutral": meta["pipeline:neutral"], "noise_profile": meta["pipeline:noise_profile"],
        "downscale": meta["pipeline:downscale"], "size": [image.rgb.shape[1], image.rgb.shape[0]],
        "reduction": factor,
        "dynamic_range_stops": meta["pipeline:dynamic_range_stops"],
        "valid_fraction": round(meta["pipeline:valid_fraction"], 6),
        "clipped_fraction": round(meta["pipeline:clipped_fraction"], 6),
        "seconds": round(seconds, 4), "mpixels": w * h * len(files) / 1e6,
        "warnings": meta["pipeline:warnings"],
    }


def _calibration(out_dir: Path):
    """The ColorChecker matrix and flat field written by calib into OUT/calib/, if any."""
    colour_json = out_dir / "calib" / "colour.json"
    flat = out_dir / "calib" / "flatfield.exr"
    matrix = None
    if colour_json.is_file():
        data = read_json(colour_json)
        if not isinstance(data, dict) or "matrix" not in data:
            raise CaptureError(f"{colour_json}: no 'matrix' key; re-run `python -m pipeline calib colour`")
        matrix = np.asarray(data["matrix"], dtype=np.float64)
    return matrix, (flat if flat.is_file() else None), [p for p in (colour_json, flat) if p.is_file()]


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Linearize every view of `capture` into OUT/linear/<view>.exr and linear/linearize.json.

    All files are opened before any is decoded, and the EXRs are written to a staging
    folder moved into place only when every view succeeded, so a bad file never leaves
    a half-written output.
    """
    import dataclasses
    import time

    _check_conf(conf)
    out_dir = Path(out_dir)
    lin_dir = out_dir / "linear"
    record = lin_dir / "linearize.json"
    result = StageResult(stage="linearize")
    views = _view_files(capture, result)
    colour_matrix, flatfield, calib_inputs = _calibration(out_dir)
    inputs = [f for _, files in views for f in files] + calib_inputs
    # Worker count changes nothing in the output.
    fp = fingerprint(dataclasses.replace(conf, workers=1), inputs,
                     extra={"views": [[n, [str(f) for f in files]] for n, files in views]})
    if not force and (done := up_to_date(record, fp, out_dir)) is not None:
        return done
    skipped: list[dict] = []
    names = [name for name, _ in views]
    views, shots = _inspect_all(views, conf, skipped)
    lin_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=lin_dir))
    summaries: dict[str, dict] = {}
    start = time.perf_counter()
    workers = _bounded_workers(conf.workers, views, shots)
    try:
        for name, (summary, dropped_files) in progress(
                _linearize_all(views, conf, colour_matrix, flatfield, staging, workers), desc="linearize",
                total=len(views), unit="view"):
            skipped.extend(dropped_files)
            if summary is not None:
                summaries[name] = summary
        if not summaries:
            raise CaptureError(f"no usable photos: every file was skipped; the first: {skipped[0]['reason']}")
        views = [(name, files) for name, files in views if name in summaries]
        for name, _ in views:
            os.replace(staging / f"{name}.exr", lin_dir / f"{name}.exr")
        # A previous run's copies go with it: they may be of other photos or another size.
        shutil.rmtree(lin_dir / "reduced", ignore_errors=True)
        if (staging / "reduced").is_dir():
            os.replace(staging / "reduced", lin_dir / "reduced")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    wall = time.perf_counter() - start
    dropped = sorted(set(names) - set(summaries))
    result.warnings.extend(f"view {name} dropped: none of its photos is usable" for name in dropped)
    for name, _ in views:
        result.outputs[name] = f"linear/{name}.exr"
        if summaries[name]["reduction"] > 1:
            result.outputs[f"reduced/{name}"] = f"linear/reduced/{name}.exr"
        result.warnings.extend(f"{name}: {w}" for w in summaries[name]["warnings"])
    result.warnings.extend(f"skipped {s['file']}: {s['reason']}" for s in skipped)
    mpix = sum(s["mpixels"] for s in summaries.values())
    result.counts.update(views=len(views), photos=sum(len(s["files"]) for s in summaries.values()),
                         skipped_files=len(skipped), dropped_views=len(dropped))
    result.metrics.update(
        dynamic_range_stops={n: s["dynamic_range_stops"] for n, s in sorted(summaries.items())},
        valid_fraction={n: s["valid_fraction"] for n, s in sorted(summaries.items())},
        mpixel_per_s=round(mpix / wall, 3) if wall > 0 else None,
    )
    views_info = {n: summaries[n] for n, _ in views}
    write_record(record, fp, result, views=views_info, skipped=skipped, dropped_views=dropped,
                 conf=dataclasses.asdict(conf))
    return result
