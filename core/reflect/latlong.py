"""Latitude-longitude (equirectangular) lighting maps in CAPTURE.md's convention.

An H x W map, row 0 at the top. The centre of pixel (row i, column j) looks along
theta = pi (i + 0.5) / H (polar angle from +Z) and phi = 2 pi (j + 0.5) / W (azimuth
from +X towards +Y), direction (sin theta cos phi, sin theta sin phi, cos theta).
A pixel value is the mean radiance over the pixel's footprint, whose solid angle is
exactly dphi (cos theta_top - cos theta_bottom).

Float pixel coordinates (direction_to_latlong, latlong_lookup) are index
coordinates: the centre of pixel (i, j) is at (row, col) = (i, j), its edges at
i -/+ 0.5 (unlike camera.py's COLMAP convention, where the centre is at +0.5), so
the value at integer coordinates is the pixel itself.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import CaptureError
from ..files import read_exr


def _check_size(height: int, width: int) -> tuple[int, int]:
    if int(height) != height or int(width) != width or height < 1 or width < 1:
        raise ValueError(f"lat-long size must be positive integers, got {height} x {width}")
    return int(height), int(width)


def latlong_directions(height: int, width: int) -> np.ndarray:
    """Unit directions (H, W, 3) float64 of the pixel centres."""
    height, width = _check_size(height, width)
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(
        np.broadcast_arrays(st * np.cos(phi)[None, :], st * np.sin(phi)[None, :], ct), axis=-1
    )


def latlong_solid_angles(height: int, width: int) -> np.ndarray:
    """Exact solid angle (H, W) float64 of each pixel, in steradians; sums to 4 pi."""
    height, width = _check_size(height, width)
    edges = np.cos(np.pi * np.arange(height + 1) / height)
    row = (2.0 * np.pi / width) * (edges[:-1] - edges[1:])
    return np.repeat(row[:, None], width, axis=1)


def direction_to_latlong(dirs: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Float index coordinates (row, col), each (...,), of directions (..., 3).

    Directions need not be unit length (non-zero). col is in [-0.5, W - 0.5).
    """
    height, width = _check_size(height, width)
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {dirs.shape}")
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    theta = np.arctan2(np.hypot(x, y), z)
    phi = np.mod(np.arctan2(y, x), 2.0 * np.pi)
    row = theta * height / np.pi - 0.5
    col = np.mod(phi * width / (2.0 * np.pi), width) - 0.5
    return row, col


def latlong_lookup(image: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, C) (or (H, W)) map at directions (..., 3).

    Wraps in azimuth; clamps in polar angle (the half-row next to each pole takes
    the first/last row). Returns (..., C) (or (...,)) in the map's dtype promoted to
    at least float32.
    """
    image = np.asarray(image)
    flat = image.ndim == 2
    if flat:
        image = image[:, :, None]
    if image.ndim != 3:
        raise ValueError(f"lat-long image must be (H, W) or (H, W, C), got shape {image.shape}")
    height, width, _ = image.shape
    row, col = direction_to_latlong(dirs, height, width)
    row = np.clip(row, 0.0, height - 1.0)
    r0 = np.minimum(np.floor(row).astype(np.int64), height - 1)
    r1 = np.minimum(r0 + 1, height - 1)
    fr = (row - r0)[..., None]
    c0f = np.floor(col)
    fc = (col - c0f)[..., None]
    c0 = np.mod(c0f.astype(np.int64), width)
    c1 = np.mod(c0 + 1, width)
    top = image[r0, c0] * (1.0 - fc) + image[r0, c1] * fc
    bottom = image[r1, c0] * (1.0 - fc) + image[r1, c1] * fc
    out = top * (1.0 - fr) + bottom * fr
    return out[..., 0] if flat else out


def rotate_latlong(image: np.ndarray, degrees: float) -> np.ndarray:
    """Turn the map's content counter-clockwise about +Z (seen from above) by `degrees`.

    A feature at map azimuth phi ends at phi + degrees (CAPTURE.md lighting.rotation_deg),
    i.e. new(phi) = old(phi - degrees). Shifts that are a whole number of columns are
    exact (np.roll); otherwise the fractional part is linear interpolation between
    neighbouring columns, which conserves each row's total but blurs by < 1 pixel.
    """
    image = np.asarray(image)
    width = image.shape[1]
    shift = float(degrees) / 360.0 * width
    whole = int(np.floor(shift))
    frac = shift - whole
    if abs(frac) < 1e-9 or abs(frac - 1.0) < 1e-9:
        return np.roll(image, int(round(shift)), axis=1)
    a = np.roll(image, whole, axis=1)
    b = np.roll(image, whole + 1, axis=1)
    return (1.0 - frac) * a + frac * b


def _overlap_matrix(src_edges: np.ndarray, dst_edges: np.ndarray) -> np.ndarray:
    """(n_dst, n_src) measure of the overlap of increasing 1-D cells [e_k, e_k+1]."""
    lo = np.maximum(dst_edges[:-1, None], src_edges[None, :-1])
    hi = np.minimum(dst_edges[1:, None], src_edges[None, 1:])
    return np.maximum(hi - lo, 0.0)


def upsample_latlong(image: np.ndarray, height: int) -> np.ndarray:
    """An (h, w, C) map repeated to the largest integer multiple of its height up to
    `height` (each pixel a block of f x f: the same piecewise-constant radiance; at least
    the map itself)."""
    f = max(1, height // image.shape[0])
    return np.repeat(np.repeat(image, f, axis=0), f, axis=1)


def downsample_latlong(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resample an (H, W, C) map to (height, width) by exact solid-angle overlap.

    Each output pixel is the solid-angle-weighted mean of the input pixels it overlaps,
    treating input pixels as constant over their footprints; so the total power
    sum(image * solid angle) is preserved exactly, at any (also non-integer) ratio.
    Returns float64, (height, width, C) (or (height, width) for a 2-D input).
    """
    height, width = _check_size(height, width)
    image = np.asarray(image, dtype=np.float64)
    flat = image.ndim == 2
    if flat:
        image = image[:, :, None]
    src_h, src_w, _ = image.shape
    # Rows overlap in the measure -cos(theta) (solid angle per unit azimuth), columns in phi.
    rows = _overlap_matrix(-np.cos(np.pi * np.arange(src_h + 1) / src_h),
                           -np.cos(np.pi * np.arange(height + 1) / height))
    cols = _overlap_matrix(np.arange(src_w + 1) / src_w, np.arange(width + 1) / width)
    # Two matrix products (rows, then columns): milliseconds, where one three-operand
    # einsum took minutes on a 1024 x 512 map.
    by_rows = (rows @ image.reshape(src_h, -1)).reshape(height, src_w, -1)
    out = np.matmul(cols, by_rows)
    out /= rows.sum(axis=1)[:, None, None] * cols.sum(axis=1)[None, :, None]
    return out[..., 0] if flat else out


def load_envmap(path: str | os.PathLike, scale: float = 1.0, rotation_deg: float = 0.0) -> np.ndarray:
    """Read a lat-long lighting map: (H, W, 3) float32 RGB, world frame, photo units, >= 0.

    Reads with OpenImageIO (core.files.read_exr), takes the R, G, B channels by
    name (else the first three; a one-channel map is grey), clamps the small negative
    values of lossy compression to 0, multiplies by `scale` and applies
    `rotation_deg` (rotate_latlong). A map that is not 2:1, has non-finite values or
    has fewer than 1 channel is a CaptureError naming the file.
    """
    image, channels, _ = read_exr(path)
    if not np.isfinite(scale) or scale <= 0:
        raise CaptureError(f"{path}: lighting scale must be a positive number, got {scale}")
    height, width, count = image.shape
    if width != 2 * height:
        raise CaptureError(
            f"{path}: a lat-long map is 2:1 (width = 2 x height), this one is {width} x {height}; "
            "resample it to equirectangular"
        )
    names = [c.upper() for c in channels]
    if all(c in names for c in ("R", "G", "B")):
        rgb = image[:, :, [names.index("R"), names.index("G"), names.index("B")]]
    elif count >= 3:
        rgb = image[:, :, :3]
    else:
        rgb = np.repeat(image[:, :, :1], 3, axis=2)
    if not np.all(np.isfinite(rgb)):
        bad = int(np.sum(~np.isfinite(rgb)))
        raise CaptureError(f"{path}: {bad} NaN or infinite values; re-export the map with finite radiance")
    rgb = np.maximum(rgb, 0.0) * np.float32(scale)
    if rotation_deg:
        rgb = rotate_latlong(rgb, rotation_deg)
    return rgb.astype(np.float32)
