"""gather/maps/<view>.npz: one view's per-pixel geometry (gather's trace_view), its masks and,
when gather casts it, its visibility, on the grid of every `stride`-th pixel of the linear
photo (stages/gather.py's docstring lists the keys). The one writer (gather) and the one
reader (the estimate's re-renders, photo alignment, texture footprints and normal step), with
the grid's conversions to and from the photo's pixels."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from core.errors import CaptureError
from core.files import atomic_path

GEOMETRY_KEYS = ("position", "normal", "view", "uv", "face", "hit", "object", "edge")
"""What a map keeps of trace_view's output (with clipped, grazing, valid, downscale)."""


def write_view_map(path: Path, geometry: dict[str, np.ndarray], visibility: dict[str, np.ndarray],
                   clipped: np.ndarray, grazing: np.ndarray, valid: np.ndarray, downscale: float, *,
                   stride: int, size: tuple[int, int]) -> Path:
    """maps/<view>.npz, atomically and uncompressed (zlib took more of gather's time than
    tracing, for a file a few % of the size of its linear photo): `geometry`'s GEOMETRY_KEYS, the `visibility`
    keys (vis_dirs, visibility, vis_index; none when gather casts no map visibility), the
    masks, all on the grid of every `stride`-th pixel of the linear photo of `size` (H, W),
    and the linear photo's downscale factor."""
    h, w = -(-size[0] // stride), -(-size[1] // stride)
    if geometry["object"].shape != (h, w):
        raise ValueError(f"{path}: a map of {geometry['object'].shape} is not the stride-{stride} grid of {size}")
    with atomic_path(path) as tmp:
        np.savez(tmp, **{k: geometry[k] for k in GEOMETRY_KEYS}, **visibility,
                 clipped=clipped, grazing=grazing, valid=valid, downscale=np.float64(downscale),
                 stride=np.int64(stride), size=np.asarray(size, np.int64))
    return Path(path)


def read_view_map(path: Path):
    """The map at `path`, opened lazily (each key is read when it is asked for: a full-size map
    holds a dozen arrays of the photo's size); use it in a `with` block."""
    try:
        return np.load(Path(path), allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise CaptureError(f"{path}: not a readable view map ({exc}); re-run gather with --force") from None


def object_mask(m) -> np.ndarray:
    """(H, W) bool: the pixels on the object (a map from before the object key: every hit)."""
    return np.asarray(m["object"] if "object" in m.files else m["hit"], bool)


def map_stride(m) -> int:
    """The grid's step in the photo's pixels (a map from before the stride key: 1)."""
    return int(m["stride"]) if "stride" in m.files else 1


def photo_size(m) -> tuple[int, int]:
    """(H, W) of the linear photo the map's grid samples."""
    if "size" in m.files:
        return tuple(int(x) for x in m["size"])
    return tuple(int(x) for x in m["object"].shape)


def to_photo(grid: np.ndarray, stride: int, size: tuple[int, int]) -> np.ndarray:
    """A grid array (h, w, ...) over the photo's pixels (H, W, ...): each pixel takes its
    grid node's value, the node at or before it in rows and columns."""
    if stride == 1:
        return grid
    return np.repeat(np.repeat(grid, stride, 0), stride, 1)[:size[0], :size[1]]


def view_maps(maps_dir: Path) -> list[Path]:
    """The maps of a run's views, in name order."""
    return sorted(Path(maps_dir).glob("*.npz"))
