"""The reflected light field as the fits use it: samples.npz (docs/DESIGN.md) read,
checked and subsampled.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import CaptureError

from .forward import NearField, Visibility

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
    pixel: np.ndarray | None = None
    """(N, 2) int (row, column) of each sample in its photo's linear image, None when unknown."""

    def __len__(self) -> int:
        return len(self.normal)

    def subset(self, index: np.ndarray) -> "SampleSet":
        return SampleSet(self.normal[index], self.view[index], self.radiance[index], self.variance[index],
                         self.weight[index], self.photo[index], self.uv[index],
                         None if self.vis is None else self.vis.subset(index),
                         None if self.pixel is None else self.pixel[index])

    def fit_weights(self, variance_floor: float = 1e-12) -> np.ndarray:
        """(N, 3) least-squares weights: sample weight / noise variance (floored)."""
        return self.weight[:, None] / np.maximum(self.variance, variance_floor)


@dataclass(frozen=True)
class NoiseModel:
    """The photos' noise as a linear function of the radiance, per photo and channel:
    variance = coef @ [max(r, 0), max(g, 0), max(b, 0), 1] (Poisson-Gaussian noise through
    a colour matrix is exactly that), fitted to the samples' own variances.

    Why: linearize computes each pixel's variance from its *measured* value, so a pixel
    whose noise came out high gets a large variance and a small weight. Weighted least
    squares with those weights is biased low by about the relative variance, a few per
    cent at low SNR (bench/README.md, "estimate", measures it). Evaluating the same noise model at
    the fit's *prediction* (iteratively reweighted, as for a Poisson likelihood) removes
    the correlation between noise and weight. The linear fit is of the variance's mean
    given the radiance: a pixel's variance comes from its raw sites before demosaicing
    and the colour matrix, so it scatters widely about the line while its mean is the
    line. A photo and channel with too few samples or a non-positive fit, and any sample
    where the model is not positive, keep the measured variances."""

    coef: np.ndarray
    """(P, 3, 4) per photo index and channel."""
    ok: np.ndarray
    """(P, 3) bool: the linear model explains that photo's variances."""

    @classmethod
    def fit(cls, samples: "SampleSet", min_samples: int = 20) -> "NoiseModel":
        p = int(samples.photo.max()) + 1 if len(samples) else 0
        coef = np.zeros((p, 3, 4))
        ok = np.zeros((p, 3), bool)
        x_all = np.concatenate([np.maximum(samples.radiance, 0.0), np.ones((len(samples), 1))], axis=1)
        for i in range(p):
            rows = samples.photo == i
            if rows.sum() < min_samples:
                continue
            x = x_all[rows]
            for c in range(3):
                beta = np.linalg.lstsq(x, samples.variance[rows, c], rcond=None)[0]
                coef[i, c] = beta
                ok[i, c] = bool(np.median(x @ beta) > 0)
        return cls(coef, ok)

    def variance(self, samples: "SampleSet", radiance: np.ndarray) -> np.ndarray:
        """(N, 3) the model's variance at `radiance` (N, 3) for the samples' photos; the
        measured variance where the model is not `ok`."""
        x = np.concatenate([np.maximum(radiance, 0.0), np.ones((len(radiance), 1))], axis=1)
        model = np.einsum("ncj,nj->nc", self.coef[samples.photo], x)
        good = self.ok[samples.photo] & (model > 0)
        return np.where(good, model, samples.variance)

    def fit_weights(self, samples: "SampleSet", radiance: np.ndarray, variance_floor: float = 1e-12) -> np.ndarray:
        """(N, 3) least-squares weights at `radiance`: as SampleSet.fit_weights, with the model's variance."""
        return samples.weight[:, None] / np.maximum(self.variance(samples, radiance), variance_floor)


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


