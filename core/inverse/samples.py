"""The reflected light field as the fits use it (gather/samples.npz, read by
core.samplefile), its weights and noise model, and its stratified subsample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


from .forward import Visibility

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


