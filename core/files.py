"""File I/O shared by every stage: atomic writes, JSON, and float EXR images.

Every output is written under a temporary name in the same folder and renamed when
complete, so a killed run never leaves a file that looks finished.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from .errors import CaptureError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` on success.

    The temporary name keeps the suffix, so libraries that pick a format from the
    extension (OpenImageIO, numpy) still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes the file 0600; outputs get the permissions a plain open() would give.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write `data` as indented JSON, atomically. numpy arrays and scalars are converted."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=2, default=_json_default, allow_nan=True) + "\n")
    return path


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing or malformed file is a `CaptureError` naming it."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CaptureError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{path}: not valid JSON ({exc}); fix or regenerate it") from None


EXR_COMPRESSIONS = ("zip", "zips", "piz", "rle", "none")


def write_exr(
    path: str | os.PathLike,
    image: np.ndarray,
    channels: Sequence[str] | None = None,
    metadata: Mapping[str, Any] | None = None,
    half: bool = False,
    compression: str = "zip",
) -> Path:
    """Write an (H, W, C) float image as OpenEXR with OpenImageIO, atomically.

    `channels` names the C channels (default R, G, B[, A]); `metadata` values are
    stored as EXR attributes (str, int, float; other values as JSON strings).
    `compression` is an OpenEXR method ("zip", "zips", "piz", "rle", "none"): zip is
    small but is most of linearize's time on large photos; "rle"/"none" trade size for speed.
    All of these are lossless.
    """
    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"EXR compression {compression!r} is not one of {', '.join(EXR_COMPRESSIONS)}")
    import OpenImageIO as oiio

    # OpenImageIO needs C-contiguous pixels (a fancy-indexed slice is not).
    image = np.ascontiguousarray(image, dtype=np.float32)
    if image.ndim == 2:
        image = image[:, :, None]
    h, w, c = image.shape
    if channels is None:
        channels = ["Y"] if c == 1 else ["R", "G", "B", "A"][:c] if c <= 4 else [f"c{i}" for i in range(c)]
    if len(channels) != c:
        raise ValueError(f"{len(channels)} channel names for {c} channels")
    spec = oiio.ImageSpec(w, h, c, oiio.HALF if half else oiio.FLOAT)
    spec.channelnames = tuple(channels)
    spec.attribute("compression", compression)
    for key, value in (metadata or {}).items():
        if isinstance(value, (bool, np.bool_)):
            spec.attribute(key, int(value))
        elif isinstance(value, (int, np.integer)):
            spec.attribute(key, int(value))
        elif isinstance(value, (float, np.floating)):
            spec.attribute(key, float(value))
        elif isinstance(value, str):
            spec.attribute(key, value)
        else:
            spec.attribute(key, json.dumps(value, default=_json_default))
    path = Path(path)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec):
            raise OSError(f"{path}: cannot write EXR ({oiio.geterror()})")
        ok = out.write_image(image)
        out.close()
        if not ok:
            raise OSError(f"{path}: cannot write EXR ({oiio.geterror()})")
    return path


@contextlib.contextmanager
def _open_exr(path: str | os.PathLike):
    """An OpenImageIO ImageInput of `path`, closed after the block; a CaptureError naming the
    file when it is missing or not an image."""
    import OpenImageIO as oiio

    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: file not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise CaptureError(f"{path}: cannot read as an image ({oiio.geterror()}); is it a valid EXR/TIFF?")
    try:
        yield inp
    finally:
        inp.close()


def read_exr_header(path: str | os.PathLike) -> tuple[int, int, dict[str, Any]]:
    """An EXR's width, height and metadata (as read_exr gives it), without its pixels."""
    with _open_exr(path) as inp:
        spec = inp.spec()
        return spec.width, spec.height, {a.name: a.value for a in spec.extra_attribs}


def read_exr(path: str | os.PathLike, channels: tuple[str, ...] | None = None,
             rows: slice | Sequence[int] | None = None) -> tuple[np.ndarray, list[str], dict[str, Any]]:
    """Read a float image with OpenImageIO: (H, W, C) float32, channel names, metadata.

    With `channels`, only the file's contiguous run of channels from the first of them it
    has to the last is read (C and the names are that run's; every channel when it has
    none of them), so a reader that needs a few of many channels does not decode the rest;
    the caller checks that what it needs came. With `rows` (a slice of the image's rows, or
    their indices, increasing) only those rows are read, in that order (an uncompressed
    scanline file reads each run of rows alone: a fraction of the file). A missing or
    unreadable file is a `CaptureError` naming it.
    """
    import OpenImageIO as oiio

    with _open_exr(path) as inp:
        spec = inp.spec()
        names = list(spec.channelnames)
        begin, end = 0, spec.nchannels
        idx = [names.index(c) for c in channels or () if c in names]
        if idx:
            begin, end = min(idx), max(idx) + 1
        if rows is None:
            pixels = inp.read_image(0, 0, begin, end, oiio.FLOAT)
        else:
            pixels = _read_rows(inp, rows, begin, end, path)
        if pixels is None:
            raise CaptureError(f"{path}: truncated or corrupt image ({inp.geterror()})")
        image = np.asarray(pixels, dtype=np.float32).reshape(-1, spec.width, end - begin)
        meta = {a.name: a.value for a in spec.extra_attribs}
        return image, names[begin:end], meta


def _read_rows(inp, rows: slice | Sequence[int], begin: int, end: int, path) -> np.ndarray | None:
    """Channels [begin, end) of `rows` (read_exr's) of an open image, one read per run of
    consecutive rows; None when a read fails."""
    import OpenImageIO as oiio

    spec = inp.spec()
    wanted = np.arange(spec.height)[rows] if isinstance(rows, slice) else np.asarray(rows, np.int64)
    if len(wanted) and (wanted.min() < 0 or wanted.max() >= spec.height or np.any(np.diff(wanted) <= 0)):
        raise ValueError(f"{path}: rows must increase within 0..{spec.height - 1}")
    starts = np.flatnonzero(np.diff(wanted, prepend=-2) != 1)
    ends = np.append(starts[1:], len(wanted))
    runs = [inp.read_scanlines(0, 0, spec.y + int(wanted[a]), spec.y + int(wanted[b - 1]) + 1, 0, begin, end,
                               oiio.FLOAT) for a, b in zip(starts, ends)]
    if any(r is None for r in runs):
        return None
    return np.concatenate(runs, axis=0) if runs else np.zeros((0, spec.width, end - begin), np.float32)
