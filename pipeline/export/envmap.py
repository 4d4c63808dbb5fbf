"""CAPTURE.md's lat-long lighting map in the orientation of Blender's world Environment
Texture (equirectangular projection).

Blender (Cycles and EEVEE, world frame +Z up, the same right-handed frame as the mesh once a
glTF made by pipeline.export.gltf is imported, or a PLY/OBJ imported with +Z up) looks an
equirectangular image up at
    u = 0.5 - phi / (2 pi)  (mod 1),   v measured from the image's top row at +Z down to -Z,
phi = atan2(y, x) the azimuth from +X towards +Y, u = 0 the image's left edge: +X is at the
image's centre and azimuth grows towards the LEFT. CAPTURE.md has u = phi / (2 pi): +X at
the left edge, azimuth growing to the right. Rows agree (row 0 at +Z, pixel centres at
theta = pi (i + 0.5) / H; Blender's image lookup puts pixel centres at (i + 0.5) / H too).
So Blender's column j_b shows CAPTURE.md's column j = (W/2 - 1 - j_b) mod W: a mirror and a
half turn, exact pixel for pixel (W = 2H is even), no resampling.

Measured, not assumed: bench/blender_check.py renders CAPTURE.md pixel-centre directions
through Blender's own Environment Texture (Cycles, Closest interpolation) and reads back
the pixel each one shows (tests/test_export.py runs it where a Blender Python is set up).
"""

from __future__ import annotations

import numpy as np


def blender_columns(width: int) -> np.ndarray:
    """(W,) int: Blender's column j_b shows CAPTURE.md's column blender_columns(W)[j_b]."""
    width = int(width)
    if width < 2 or width % 2:
        raise ValueError(f"a lat-long map for Blender needs an even width, got {width}")
    return (width // 2 - 1 - np.arange(width)) % width


def latlong_to_blender(image: np.ndarray) -> np.ndarray:
    """(H, W, C) CAPTURE.md lat-long map -> the same lighting as Blender's Environment
    Texture reads it (module docstring); a permutation of columns, values unchanged."""
    image = np.asarray(image)
    if image.ndim != 3:
        raise ValueError(f"expected an (H, W, C) image, got shape {image.shape}")
    return np.ascontiguousarray(image[:, blender_columns(image.shape[1])])


def blender_pixel(dirs: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) int pixel of directions (..., 3) in an H x W map in Blender's orientation,
    from Blender's lookup u = 0.5 - atan2(y, x) / (2 pi), v from +Z (module docstring)."""
    dirs = np.asarray(dirs, dtype=np.float64)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    theta = np.arctan2(np.hypot(x, y), z)
    u = np.mod(0.5 - np.arctan2(y, x) / (2.0 * np.pi), 1.0)
    row = np.minimum((theta / np.pi * height).astype(np.int64), height - 1)
    col = np.minimum((u * width).astype(np.int64), width - 1)
    return row, col
