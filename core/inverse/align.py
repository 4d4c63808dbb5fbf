"""Sub-pixel alignment of each photo to the fitted model: the last step of registration.

Register's poses are good to a few tenths of a pixel (bench/README.md, "pose", measures
them), and that is enough to move the ks / ior split by several standard errors: the split rests on how bright the
highlights are from photo to photo, and a highlight read a fraction of a pixel off its
predicted place loses brightness in the fit. With a fit in hand the photos can be aligned
to it. Each photo's residual r = data - prediction is, to first order, grad I . d for a
shift d of where the photo is read (grad I the photo's own gradient at each sample, by a
3x3 Sobel): a weighted linear least squares of two parameters per photo, with the fit's
weights. The samples are then read again at pixel - d (bilinear) and the fit redone;
repeated while the shifts change. The image gradient is a noisy regressor (errors in
variables): it attenuates d towards 0, so the iteration converges from below.

A pure image shift stands for the small rotations about the camera's x and y axes that
dominate a registration's error; the roll about the optical axis and the centre's error
move the object's pixels by less (the object subtends a few degrees).

The shifts are nuisance parameters of the fit: `shift_columns` gives their Jacobian, which
uncertainty.brdf_uncertainty marginalizes out of the BRDF's covariance (Gauss-Newton and
the jackknife), so the error bars carry the registration's remaining uncertainty.

Memory: the photos are read one at a time and only a 7 x 7 patch around each fit sample
is kept (147 floats a sample); `resample` re-reads each photo once for all samples.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

PATCH = 3
"""Half-width of the patch kept around each sample: a bilinear lookup of the Sobel gradient
at shifts up to 1 px needs 1 + 1 + 1 pixels each side."""


def alignable(usable: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose 3 x 3 neighbourhood is all `usable` (on the object, not
    clipped, valid in the linear photo): what a bilinear read touches at shifts under 1 px,
    so that a sample beside a clipped highlight does not read the clipped value, which the
    model does not predict (the background is already 2 px away: gather leaves out pixels
    whose 3 x 3 crosses the silhouette). Widening it to the 5 x 5 neighbourhood the Sobel
    gradient touches leaves out the samples that place the shifts best (bench/README.md,
    "estimate", photometric alignment, measures it)."""
    import cv2

    return cv2.erode(usable.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0) > 0


@dataclass
class Patches:
    """(N, 7, 7, 3) float32 neighbourhoods of the samples in their linear photos (edge pixels
    replicated past the image), centred on each sample's pixel, and which samples may move."""

    values: np.ndarray
    ok: np.ndarray
    """(N,) bool: the sample's neighbourhood is alignable (`alignable`); the others keep
    their radiance and take no part in the shifts' fit."""

    @classmethod
    def read(cls, pixel: np.ndarray, photo: np.ndarray,
             load: Callable[..., tuple[np.ndarray, np.ndarray]]) -> "Patches":
        """pixel (N, 2) int (row, col), photo (N,) int; load(p, rows) -> ((H, W, 3) linear image
        of photo p, (H, W) bool usable pixels), read at least on `rows` (the patches' rows and
        the one beyond each, which `alignable` looks at)."""
        k = 2 * PATCH + 1
        out = np.zeros((len(pixel), k, k, 3), np.float32)
        ok = np.zeros(len(pixel), bool)
        off = np.arange(-PATCH, PATCH + 1)
        for p in np.unique(photo):
            m = np.flatnonzero(photo == p)
            img, usable = load(int(p), _rows_around(pixel[m, 0], PATCH + 1))
            img = np.asarray(img, dtype=np.float32)
            h, w = img.shape[:2]
            rows = np.clip(pixel[m, 0, None] + off[None], 0, h - 1)
            cols = np.clip(pixel[m, 1, None] + off[None], 0, w - 1)
            out[m] = img[rows[:, :, None], cols[:, None, :]]
            ok[m] = alignable(usable)[pixel[m, 0], pixel[m, 1]]
        return cls(out, ok)

    def _bilinear(self, grid: np.ndarray, d: np.ndarray, centre: int) -> np.ndarray:
        """(N, 3) bilinear lookup of grid (N, k, k, 3) at offset d (N, 2) (row, col) from `centre`."""
        y = centre + d[:, 0]
        x = centre + d[:, 1]
        y0 = np.clip(np.floor(y).astype(np.int64), 0, grid.shape[1] - 2)
        x0 = np.clip(np.floor(x).astype(np.int64), 0, grid.shape[2] - 2)
        fy, fx = (y - y0)[:, None], (x - x0)[:, None]
        i = np.arange(len(d))
        return ((1 - fy) * (1 - fx) * grid[i, y0, x0] + (1 - fy) * fx * grid[i, y0, x0 + 1]
                + fy * (1 - fx) * grid[i, y0 + 1, x0] + fy * fx * grid[i, y0 + 1, x0 + 1])

    def value(self, d: np.ndarray) -> np.ndarray:
        """(N, 3) the photo read at pixel + d (N, 2), |d| <= 1."""
        return self._bilinear(self.values, np.clip(d, -1.0, 1.0), PATCH)

    def gradient(self, d: np.ndarray) -> np.ndarray:
        """(N, 3, 2) d I / d (row, col) at pixel + d: the 3x3 Sobel (/8) of the patch, read bilinearly."""
        v = self.values
        dy = ((v[:, 2:, :-2] + 2 * v[:, 2:, 1:-1] + v[:, 2:, 2:])
              - (v[:, :-2, :-2] + 2 * v[:, :-2, 1:-1] + v[:, :-2, 2:])) / 8
        dx = ((v[:, :-2, 2:] + 2 * v[:, 1:-1, 2:] + v[:, 2:, 2:])
              - (v[:, :-2, :-2] + 2 * v[:, 1:-1, :-2] + v[:, 2:, :-2])) / 8
        d = np.clip(d, -1.0, 1.0)
        return np.stack([self._bilinear(dy, d, PATCH - 1), self._bilinear(dx, d, PATCH - 1)], axis=-1)


@dataclass
class ShiftStep:
    shift: np.ndarray
    """(P, 2) the step (row, col) in pixels, per photo index."""
    se: np.ndarray
    """(P, 2) its standard error (reduced-chi^2 scaled)."""
    a: np.ndarray
    """(P, 2, 2) the normal equations' matrix sum w g g^T per photo."""
    b: np.ndarray
    """(P, 2) and right-hand side sum w g r: moving photo p by d changes its RSS by d.a.d - 2 b.d."""

    def rss_change(self, d: np.ndarray) -> np.ndarray:
        """(P,) the first-order change of each photo's weighted RSS when it is shifted by d (P, 2)."""
        return np.einsum("pi,pij,pj->p", d, self.a, d) - 2.0 * np.sum(self.b * d, axis=1)


def shift_step(resid: np.ndarray, w: np.ndarray, grad: np.ndarray, photo: np.ndarray, n_photos: int) -> ShiftStep:
    """Per photo, the shift d minimizing sum w (resid - grad d)^2 over its samples and channels.

    resid (N, 3), w (N, 3) weights, grad (N, 3, 2), photo (N,) in [0, n_photos). Photos with
    too little gradient information (a singular 2 x 2 system) get 0 with an infinite SE."""
    a = np.zeros((n_photos, 2, 2))
    b = np.zeros((n_photos, 2))
    for i in range(2):
        b[:, i] = np.bincount(photo, np.sum(w * grad[:, :, i] * resid, axis=1), n_photos)
        for j in range(2):
            a[:, i, j] = np.bincount(photo, np.sum(w * grad[:, :, i] * grad[:, :, j], axis=1), n_photos)
    rr = np.bincount(photo, np.sum(w * resid ** 2, axis=1), n_photos)
    counts = np.bincount(photo, minlength=n_photos)
    shift = np.zeros((n_photos, 2))
    se = np.full((n_photos, 2), np.inf)
    for p in range(n_photos):
        det = np.linalg.det(a[p])
        if counts[p] < 3 or not det > 1e-12 * max(np.trace(a[p]) ** 2, 1e-300):
            continue
        inv = np.linalg.inv(a[p])
        shift[p] = inv @ b[p]
        red = max(rr[p] - b[p] @ shift[p], 0.0) / max(3 * counts[p] - 2, 1)
        se[p] = np.sqrt(np.maximum(np.diag(inv) * red, 0.0))
    return ShiftStep(shift, se, a, b)


@dataclass
class ShiftTest:
    use: np.ndarray
    """(P,) bool: the photos to shift (significant, in a capture whose shifts predict)."""
    t: np.ndarray
    """(P,) the largest |shift| / SE of each photo's two coordinates (all samples)."""
    cv_gain: np.ndarray
    """(P,) the relative fall of each photo's weighted RSS on each half of the surface when
    shifted by the other half's shift, summed over both ways (> 0: the shift predicts; 0
    without both halves)."""
    predicts: bool
    """Whether the shifts predict across the surface over the capture (cv_gain summed > 0)."""
    step: ShiftStep
    """The shifts fitted on all samples (the first step of the alignment)."""


def shift_test(resid: np.ndarray, w: np.ndarray, grad: np.ndarray, photo: np.ndarray, n_photos: int,
               half: np.ndarray, min_t: float) -> ShiftTest:
    """Which photos to shift. Whether the capture needs alignment at all is a model choice,
    made by two-fold cross-validation over the surface: each photo's shift is fitted on one
    half of the surface (`half` (N,) 0/1, e.g. alternate normal-direction regions) and scored
    on the other (first-order RSS change, `rss_change`), both ways; summed over the photos, the
    gain must be positive. A pose error moves the whole photo, so either half's shift predicts
    the other's; a shift that stands in for a local misfit of the model (a texture's detail
    finer than its texels) does not carry over. Then every photo whose shift exceeds `min_t`
    standard errors is shifted. Shifting every significant photo lets a textured object's
    shifts stand in for the texture's misfit, and its summed gain is negative, so it is left
    alone. Two per-photo rules are rejected: a chi^2 of the halves' shifts refuses real pose
    errors (the shifts' SEs are narrow from the demosaic's pixel correlation), and a per-photo
    gain > 0 flips on poses 1e-5 apart; the summed gain and the t's are stable there
    (bench/README.md, "estimate", photometric alignment, measures all three)."""
    full = shift_step(resid, w, grad, photo, n_photos)
    ha = shift_step(resid, w * (half == 0)[:, None], grad, photo, n_photos)
    hb = shift_step(resid, w * (half == 1)[:, None], grad, photo, n_photos)
    ok = np.all(np.isfinite(full.se), axis=1)
    t = np.where(ok, np.max(np.abs(full.shift) / np.where(ok[:, None], full.se, 1.0), axis=1), 0.0)
    both = np.all(np.isfinite(ha.se) & np.isfinite(hb.se), axis=1)
    rss = np.bincount(photo, np.sum(w * resid ** 2, axis=1), n_photos)
    gain = -(hb.rss_change(ha.shift) + ha.rss_change(hb.shift)) / np.maximum(rss, 1e-300)
    gain = np.where(both, gain, 0.0)
    predicts = bool(np.sum(gain) > 0)
    return ShiftTest(ok & (t > min_t) & predicts, t, gain, predicts, full)


def shift_columns(grad: np.ndarray, photo: np.ndarray, photos: np.ndarray) -> np.ndarray:
    """(N, 3, 2 len(photos)) d prediction / d shift: each photo's two columns hold its samples'
    gradient (the sign does not matter to a covariance), zero elsewhere."""
    cols = np.zeros((len(photo), 3, 2 * len(photos)))
    for k, p in enumerate(photos):
        m = photo == p
        cols[m, :, 2 * k:2 * k + 2] = grad[m]
    return cols


def shifted(samples, patches: Patches, base: np.ndarray, shift: np.ndarray):
    """`samples` with each radiance moved by the photo read at pixel - shift[photo] minus at the
    pixel (`base` (N, 3), patches.value at 0): whatever gather did to a pixel value is kept."""
    d = -shift[samples.photo] * patches.ok[:, None]
    return replace(samples, radiance=samples.radiance + (patches.value(d).astype(np.float64) - base))


def _rows_around(rows: np.ndarray, k: int) -> np.ndarray:
    """The sorted rows within k of any of `rows` (negative ones too: the loader clips)."""
    return np.unique((np.asarray(rows, np.int64)[:, None] + np.arange(-k, k + 1)[None]).ravel())


def resample(samples, shift: np.ndarray, load: Callable[..., tuple[np.ndarray, np.ndarray]]):
    """All of `samples` (with pixel) read again at pixel - shift[photo], bilinearly, one photo
    at a time (the radiance moves by the difference of the two reads, as `shifted`); samples
    whose neighbourhood is not `alignable` keep their radiance. load(p, rows) as Patches.read's."""
    import cv2

    rad = samples.radiance.copy()
    for p in np.unique(samples.photo):
        if not np.any(shift[p]):
            continue
        m = np.flatnonzero(samples.photo == p)
        # The bilinear read's two rows at pixel - shift (and one more each side: remap rounds
        # in float32), and the 3 x 3 of `alignable`.
        at = np.floor(samples.pixel[m, 0] - shift[p, 0]).astype(np.int64)
        img, usable = load(int(p), np.union1d(_rows_around(samples.pixel[m, 0], 1), _rows_around(at, 2)))
        img = np.ascontiguousarray(img, dtype=np.float32)
        m = m[alignable(usable)[samples.pixel[m, 0], samples.pixel[m, 1]]]
        rows, cols = samples.pixel[m, 0], samples.pixel[m, 1]
        r = (rows - shift[p, 0]).astype(np.float32)[:, None]
        c = (cols - shift[p, 1]).astype(np.float32)[:, None]
        new = np.stack([cv2.remap(img[..., ch], c, r, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[:, 0]
                        for ch in range(3)], -1)
        rad[m] += new.astype(np.float64) - img[rows, cols]
    return replace(samples, radiance=rad)


