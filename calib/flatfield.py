"""Flat field: the lens's vignetting (and colour shading) as a smooth per-pixel gain,
from photos of a uniform target (calib/flatfield/*).

Each photo is linearized to white-balanced camera RGB, normalized by its median, and the
photos are averaged; each channel is then fitted by least squares with the radial model
of DNG's FixVignetteRadial opcode (DNG 1.4 spec, opcode 3): a polynomial in r^2 about a
fitted optical centre. (A 2-D Legendre polynomial misses cos^4 falloff in the corners,
which it must extrapolate: bench/README.md, "calib", measures it.) The gain is
that fit divided by its value at the image centre, so photo units are unchanged there.

stages.linearize divides camera RGB by the gain before white balance, which is why the
gain is measured in camera RGB (identity colour matrix): the colour matrix mixes channels.

Output: an EXR at full sensor size, channels R, G, B (the gain per camera channel), with
the model's parameters in its metadata so `load_gain` can evaluate it at any size.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import CaptureError, StageError
from core.files import read_exr, write_exr

from .photos import find_photos, linearize

log = logging.getLogger("pipeline.calib.flatfield")


def radial_basis(r2: np.ndarray, terms: int) -> np.ndarray:
    """(..., terms + 1) powers 1, r^2, r^4, ..., r^(2 terms) of squared radii r2 (...)."""
    r2 = np.asarray(r2, dtype=np.float64)
    return np.stack([r2 ** k for k in range(terms + 1)], axis=-1)


def radius2(u: np.ndarray, v: np.ndarray, centre: np.ndarray, height: int, width: int) -> np.ndarray:
    """Squared distance of pixel positions (u, v) (COLMAP pixels of an H x W image) from
    `centre` (2,), in units of the half-diagonal, as DNG's FixVignetteRadial normalizes r."""
    half_diag2 = (width ** 2 + height ** 2) / 4.0
    return ((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / half_diag2


def vignetting(params: np.ndarray, height: int, width: int) -> np.ndarray:
    """The vignetting gain (H, W) of `params` = (cx/W, cy/H, k_0 .. k_n) at the pixel
    centres of an H x W image of the full sensor: 1 / sum_k k_k r^(2k) with r from the
    optical centre (cx, cy). The polynomial is the correction that DNG 1.4's
    FixVignetteRadial (opcode 3) multiplies in; natural cos^4 falloff, 1 / (1 + a r^2)^2,
    is exactly its first three terms. The gain is divided by its value at the sensor's
    centre so that photo units are unchanged there."""
    params = np.asarray(params, dtype=np.float64)
    centre = np.array([params[0] * width, params[1] * height])
    u = (np.arange(width) + 0.5)[None, :]
    v = (np.arange(height) + 0.5)[:, None]
    k = params[2:]
    r2 = radius2(u, v, centre, height, width)  # broadcasts to (H, W)
    correction = np.full(r2.shape, k[-1])
    for coeff in k[-2::-1]:  # Horner: no (H, W, terms) array on large sensors
        correction = correction * r2 + coeff
    mid = radial_basis(radius2(np.array(width / 2), np.array(height / 2), centre, height, width), len(k) - 1) @ k
    return mid / correction


def tile_sums(image: np.ndarray, mask: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Sums of the valid values of (H, W[, C]) `image` over block x block tiles, (hb, wb[, C]),
    and the valid pixel count of each tile (hb, wb); a partial last row/column is dropped."""
    h, w = mask.shape
    hb, wb = h // block, w // block
    m = mask[:hb * block, :wb * block]
    img = np.asarray(image, dtype=np.float64)[:hb * block, :wb * block]
    img = np.where(m if img.ndim == 2 else m[..., None], img, 0.0)
    shape = (hb, block, wb, block) + img.shape[2:]
    return img.reshape(shape).sum(axis=(1, 3)), m.reshape(hb, block, wb, block).sum(axis=(1, 3))


def fit_tiles(tile: np.ndarray, use: np.ndarray, height: int, width: int, block: int,
              terms: int) -> tuple[np.ndarray, float]:
    """Least-squares fit of a radial vignetting gain to tile means of one channel.

    Args:
        tile: (hb, wb) mean of a uniform target's values over block x block tiles.
        use: (hb, wb) bool, tiles to fit (enough valid pixels).
        height, width: the full image's size in pixels.
        block: the tile size in pixels.
        terms: powers of r^2 beyond the constant (DNG's FixVignetteRadial has 5).

    Returns:
        params (2 + terms + 1,) for `vignetting`: the optical centre as fractions of the
        width and height, then the correction polynomial's coefficients (any scale); and
        the RMS relative residual over the tiles used.

    Variable projection (Golub and Pereyra 1973): for a trial centre the coefficients are
    a linear least-squares solution, so only the centre is searched (scipy least_squares).
    """
    from scipy.optimize import least_squares

    h, w = height, width
    if use.sum() < 4 * (terms + 3):
        raise CaptureError(f"flat field: only {int(use.sum())} usable {block}-pixel tiles for a "
                           f"{terms + 3}-parameter fit; the photos are mostly clipped or black, or too small")
    rows, cols = np.nonzero(use)
    u = cols * block + block / 2.0
    v = rows * block + block / 2.0
    values = tile[use]

    def solve(centre_frac):
        basis = radial_basis(radius2(u, v, centre_frac * np.array([w, h]), h, w), terms)
        # correction(r) * value = const, as a relative residual (the constant is absorbed
        # into k, fixed by the mean level): accuracy matters as a ratio, in the dark corners too.
        a = basis * (values / values.mean())[:, None]
        k, *_ = np.linalg.lstsq(a, np.ones(len(values)), rcond=None)
        return k, a @ k - 1.0

    fit = least_squares(lambda c: solve(c)[1], x0=np.array([0.5, 0.5]), bounds=([-0.5, -0.5], [1.5, 1.5]),
                        x_scale=0.05, xtol=1e-12, ftol=1e-12)
    k, resid = solve(fit.x)
    return np.concatenate([fit.x, k]), float(np.sqrt(np.mean(resid ** 2)))


def fit_gain(image: np.ndarray, mask: np.ndarray, terms: int, block: int) -> tuple[np.ndarray, float]:
    """fit_tiles on one (H, W) channel of a flat-field image with validity `mask` (H, W):
    tiles with fewer than half their pixels valid are left out."""
    sums, counts = tile_sums(image, mask, block)
    use = counts >= block * block / 2
    return fit_tiles(sums / np.maximum(counts, 1), use, mask.shape[0], mask.shape[1], block, terms)


@dataclass(frozen=True)
class Conf:
    """Options of the flat-field calibration."""

    terms: int = 5
    """Powers of r^2 in the radial gain (DNG FixVignetteRadial uses 5, up to r^10): enough
    for cos^4 falloff and mechanical vignetting, blind to dust and target texture."""
    tiles: int = 64
    """The image is averaged in square tiles, this many across its shorter side, before
    the fit (tiles small against the falloff keep the tile-mean bias negligible)."""
    max_residual: float = 0.03
    """An RMS relative residual above this means the target was not uniform (or the
    light not even): refused."""
    min_gain: float = 0.05
    """A fitted gain below this anywhere (an extrapolated or black corner) is refused."""


def validate(in_dir: Path) -> None:
    """Check the folder before any stage runs: at least one photo."""
    find_photos(Path(in_dir), "flat field")


def calibrate(in_dir: Path, out_path: Path, conf: Conf = Conf(), linearize_conf=None) -> dict:
    """Fit the flat-field gain of the photos in `in_dir` and write it to `out_path` (EXR,
    channels R, G, B, full sensor size). Returns a summary: residual, gain range, photos."""
    in_dir = Path(in_dir)
    files = find_photos(in_dir, "flat field", exclude=out_path)
    # Tile sums only: a full-resolution running mean of 24-Mpixel photos would need GBs.
    sums, counts, size, block = None, None, None, 1
    for f in files:
        image = linearize([f], linearize_conf, colour_matrix=np.eye(3))
        valid = image.mask & np.all(image.rgb > 0, axis=2)
        if valid.mean() < 0.5:
            raise CaptureError(f"{f}: only {100 * valid.mean():.0f} % of the pixels are valid (clipped or "
                               f"black); expose the uniform target at mid-grey")
        if size is None:
            size = valid.shape
            block = max(1, min(size) // conf.tiles)
        elif valid.shape != size:
            raise CaptureError(f"{f}: {valid.shape[1]}x{valid.shape[0]} pixels, but {files[0].name} is "
                               f"{size[1]}x{size[0]}; flat-field photos must share the sensor size")
        level = np.median(image.rgb[valid], axis=0)
        s_, c_ = tile_sums(image.rgb / level, valid, block)
        sums, counts = (s_, c_) if sums is None else (sums + s_, counts + c_)
    h, w = size
    use = counts >= len(files) * block * block / 2
    tile = sums / np.maximum(counts, 1)[..., None]
    coeffs, residuals = [], []
    for c in range(3):
        k, r = fit_tiles(tile[..., c], use, h, w, block, conf.terms)
        coeffs.append(k)
        residuals.append(r)
    coeffs = np.array(coeffs)
    gain = np.stack([vignetting(k, h, w) for k in coeffs], axis=-1)
    worst = float(max(residuals))
    if worst > conf.max_residual:
        raise StageError(f"{in_dir}: the flat-field photos depart from a smooth gain by {100 * worst:.1f} % RMS "
                         f"(> {100 * conf.max_residual:.0f} %); photograph a uniform, evenly lit target "
                         "filling the frame")
    if float(gain.min()) < conf.min_gain:
        raise StageError(f"{in_dir}: fitted gain falls to {gain.min():.3f} (< {conf.min_gain}); the corners are "
                         f"black or the fit extrapolates; lower terms or fill the frame with the target")
    metadata = {
        "pipeline:flatfield_model": "radial (cx/W, cy/H, k0..kn), r / half-diagonal",
        "pipeline:flatfield_params": json.dumps(coeffs.tolist()),
        "pipeline:flatfield_residual": worst,
        "pipeline:source": json.dumps([f.name for f in files]),
    }
    write_exr(out_path, gain.astype(np.float32), channels=["R", "G", "B"], metadata=metadata)
    summary = {
        "flatfield": str(out_path), "width": w, "height": h,
        "params": coeffs.tolist(),
        "residual_rms": residuals, "gain_min": gain.min(axis=(0, 1)).tolist(),
        "gain_max": gain.max(axis=(0, 1)).tolist(), "photos": [f.name for f in files], "warnings": [],
    }
    return summary


def load_gain(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """The (H, W, 3) gain of a flatfield.exr for an image of `shape` (H, W) covering the
    full sensor: the stored map when the sizes agree, else its polynomial evaluated at the
    smaller image's pixel centres (a downscaled linear image). Divide camera RGB by it."""
    image, channels, meta = read_exr(path)
    h, w = int(shape[0]), int(shape[1])
    if image.shape[:2] == (h, w) and all(c in channels for c in "RGB"):
        return image[:, :, [channels.index(c) for c in "RGB"]]
    try:
        params = np.asarray(json.loads(meta["pipeline:flatfield_params"]), dtype=np.float64).reshape(3, -1)
    except (KeyError, ValueError, TypeError):
        raise CaptureError(f"{path}: {image.shape[1]}x{image.shape[0]}, not {w}x{h}, and without the fit's "
                           f"coefficients; rerun `python -m pipeline calib flatfield`") from None
    full_h, full_w = image.shape[:2]
    if abs(full_w / full_h - w / h) > 0.02:
        raise CaptureError(f"{path}: the flat field is {full_w}x{full_h} but the image is {w}x{h}, a different "
                           f"aspect ratio; it belongs to another camera")
    return np.stack([vignetting(p, h, w) for p in params], axis=-1).astype(np.float32)
