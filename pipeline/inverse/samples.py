"""The reflected light field as the fits use it: samples.npz (docs/DESIGN.md) read,
checked and subsampled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import CaptureError

from .forward import Visibility

REQUIRED = ("normal", "view", "radiance", "variance", "photo")


@dataclass(frozen=True)
class SampleSet:
    """N samples of outgoing radiance with their geometry (float64 unless said)."""

    normal: np.ndarray
    """(N, 3) unit shading normals."""
    view: np.ndarray
    """(N, 3) unit directions towards the camera."""
    radiance: np.ndarray
    """(N, 3) linear Rec.709 radiance, photo units."""
    variance: np.ndarray
    """(N, 3) noise variance of `radiance`."""
    weight: np.ndarray
    """(N,) how many gathered samples each stands for."""
    photo: np.ndarray
    """(N,) int photo index."""
    uv: np.ndarray
    """(N, 2) texture coordinates, NaN without."""
    vis: Visibility | None = None
    """Visibility bits, or None when no occlusion was traced."""

    def __len__(self) -> int:
        return len(self.normal)

    def subset(self, index: np.ndarray) -> "SampleSet":
        return SampleSet(self.normal[index], self.view[index], self.radiance[index], self.variance[index],
                         self.weight[index], self.photo[index], self.uv[index],
                         None if self.vis is None else self.vis.subset(index))

    def fit_weights(self, variance_floor: float = 1e-12) -> np.ndarray:
        """(N, 3) least-squares weights: sample weight / noise variance (floored)."""
        return self.weight[:, None] / np.maximum(self.variance, variance_floor)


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
        vis = Visibility.build(data["vis_dirs"], data["visibility"])
    cos_o = np.sum(normal * view, axis=1)
    good = (np.all(np.isfinite(normal), 1) & np.all(np.isfinite(view), 1) & np.all(np.isfinite(radiance), 1)
            & np.all(np.isfinite(variance), 1) & (cos_o > 1e-3) & np.isfinite(weight) & (weight > 0))
    s = SampleSet(normal, view, radiance, variance, weight, photo, uv, vis)
    if not good.all():
        s = s.subset(np.nonzero(good)[0])
    if len(s) == 0:
        raise CaptureError(f"{path}: no usable samples (all non-finite or back-facing); check gather's masks")
    return s, names


def stratified_subset(samples: SampleSet, budget: int, seed: int = 0) -> np.ndarray:
    """Indices of at most `budget` samples, an equal share from each photo (deterministic).

    A photo with fewer samples than its share gives all of them and the rest is shared out.
    """
    n = len(samples)
    if n <= budget:
        return np.arange(n)
    rng = np.random.default_rng(seed)
    photos = np.unique(samples.photo)
    groups = [np.nonzero(samples.photo == p)[0] for p in photos]
    sizes = np.array([len(g) for g in groups])
    take = np.zeros_like(sizes)
    left = budget
    open_ = np.ones(len(groups), bool)
    while left > 0 and open_.any():
        share = max(1, left // open_.sum())
        for i in np.nonzero(open_)[0]:
            add = min(share, sizes[i] - take[i], left)
            take[i] += add
            left -= add
            if take[i] >= sizes[i]:
                open_[i] = False
            if left == 0:
                break
    out = [np.sort(rng.choice(g, size=k, replace=False)) for g, k in zip(groups, take) if k > 0]
    return np.sort(np.concatenate(out))


