"""gather/samples.npz (docs/DESIGN.md "samples.npz"): its one writer (gather's) and its one
reader, checked, into the fits' SampleSet, with the near field when gather wrote one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import CaptureError
from core.files import atomic_path
from core.inverse.forward import NearField, Visibility
from core.inverse.samples import SampleSet

REQUIRED = ("normal", "view", "radiance", "variance", "photo")
"""The keys every samples.npz holds."""


def write_samples(path: Path, columns: dict[str, np.ndarray], **extra: np.ndarray) -> Path:
    """samples.npz, compressed and atomically: the per-sample `columns` (floating point stored
    as float32, integers as int32) and the `extra` arrays as given (vis_dirs, visibility,
    photos, nbins, the near field's near_* keys)."""
    with atomic_path(path) as tmp:
        np.savez_compressed(
            tmp, **{k: v.astype(np.float32) if v.dtype.kind == "f" else v.astype(np.int32) for k, v in columns.items()},
            **extra)
    return Path(path)


def load_samples(path: Path) -> tuple[SampleSet, list[str]]:
    """Read gather's samples.npz; returns the samples and the photo names.

    Samples with non-finite values or normals/views facing away are dropped (counted
    in the caller's report by comparing lengths).
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: missing; run the gather stage first (python -m pipeline gather ...)")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # a truncated or foreign file
        raise CaptureError(f"{path}: not a readable samples.npz ({exc}); re-run gather") from None
    missing = [k for k in REQUIRED if k not in data.files]
    if missing:
        raise CaptureError(f"{path}: lacks {', '.join(missing)}; re-run gather (docs/DESIGN.md samples.npz)")
    n = len(data["normal"])
    get = lambda k, default: np.asarray(data[k], dtype=np.float64) if k in data.files else default  # noqa: E731
    normal, view = get("normal", None), get("view", None)
    radiance, variance = get("radiance", None), get("variance", None)
    for k, a, shape in (("normal", normal, 3), ("view", view, 3), ("radiance", radiance, 3), ("variance", variance, 3)):
        if a.shape != (n, shape):
            raise CaptureError(f"{path}: {k} has shape {a.shape}, expected ({n}, {shape}); re-run gather")
    weight = get("weight", np.ones(n))
    uv = get("uv", np.full((n, 2), np.nan))
    photo = np.asarray(data["photo"], dtype=np.int64)
    names = [str(s) for s in data["photos"]] if "photos" in data.files else [str(i) for i in range(photo.max() + 1)]
    vis = None
    if "visibility" in data.files and "vis_dirs" in data.files and len(data["vis_dirs"]):
        vis = Visibility.build(data["vis_dirs"], data["visibility"], near=read_near_field(data, n, path))
    cos_o = np.sum(normal * view, axis=1)
    good = (np.all(np.isfinite(normal), 1) & np.all(np.isfinite(view), 1) & np.all(np.isfinite(radiance), 1)
            & np.all(np.isfinite(variance), 1) & (cos_o > 1e-3) & np.isfinite(weight) & (weight > 0))
    pixel = (np.asarray(data["pixel"], dtype=np.int64)
             if "pixel" in data.files and data["pixel"].shape == (n, 2) else None)
    s = SampleSet(normal, view, radiance, variance, weight, photo, uv, vis, pixel)
    if not good.all():
        s = s.subset(np.nonzero(good)[0])
    if len(s) == 0:
        raise CaptureError(f"{path}: no usable samples (all non-finite or back-facing); check gather's masks")
    return s, names


NEAR_KEYS = ("near_ptr", "near_dir", "near_object", "near_radiance", "near_obj_position", "near_obj_normal",
             "near_obj_visibility")


def read_near_field(data, n: int, path: Path) -> NearField | None:
    """gather's near field (stages/gather.py near_*) of `n` samples, None when gather wrote none."""
    if "near_ptr" not in data.files:
        return None
    missing = [k for k in NEAR_KEYS if k not in data.files]
    if missing:
        raise CaptureError(f"{path}: has near_ptr but lacks {', '.join(missing)}; re-run gather")
    ptr = np.asarray(data["near_ptr"], np.int64)
    if ptr.shape != (n + 1,) or ptr[0] != 0 or np.any(np.diff(ptr) < 0) or ptr[-1] != len(data["near_dir"]):
        raise CaptureError(f"{path}: near_ptr is not a valid index of {n} samples' near field; re-run gather")
    return NearField.build(ptr, data["near_dir"], data["near_radiance"], data["near_object"],
                           data["near_obj_position"], data["near_obj_normal"], data["near_obj_visibility"])


def read_positions(path: Path) -> tuple[np.ndarray, NearField | None] | None:
    """Every gathered row's position (N, 3) and near field as written (load_samples drops the
    rows the fits cannot use; the re-renders look up their nearest neighbour among all), None
    when samples.npz holds no positions."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as data:
        if "position" not in data.files:
            return None
        position = np.asarray(data["position"], np.float64)
        return position, read_near_field(data, len(position), path)

