"""gather/maps/<view>.npz: one view's per-pixel geometry (gather's trace_view), its masks and,
when gather casts it, its visibility. The one writer (gather) and the one reader (the
estimate's re-renders, photo alignment, texture footprints and normal step)."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from core.errors import CaptureError
from core.files import atomic_path

GEOMETRY_KEYS = ("position", "normal", "view", "uv", "face", "hit", "object", "edge")
"""What a map keeps of trace_view's output (with clipped, grazing, valid, downscale)."""


def write_view_map(path: Path, geometry: dict[str, np.ndarray], visibility: dict[str, np.ndarray],
                   clipped: np.ndarray, grazing: np.ndarray, valid: np.ndarray, downscale: float) -> Path:
    """maps/<view>.npz, compressed and atomically: `geometry`'s GEOMETRY_KEYS, the `visibility`
    keys (vis_dirs, visibility, vis_index; none when gather casts no map visibility), the
    (H, W) masks and the linear photo's downscale factor."""
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, **{k: geometry[k] for k in GEOMETRY_KEYS}, **visibility,
                            clipped=clipped, grazing=grazing, valid=valid, downscale=np.float64(downscale))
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


def view_maps(maps_dir: Path) -> list[Path]:
    """The maps of a run's views, in name order."""
    return sorted(Path(maps_dir).glob("*.npz"))
