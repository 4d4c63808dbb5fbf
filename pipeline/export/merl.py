"""The MERL BRDF database's binary format (Matusik, Pfister, Brand and McMillan, "A
data-driven reflectance model", SIGGRAPH 2003): the writer.

Layout (the database's reference reader, BRDFRead.cpp): three little-endian int32 dimensions
(90, 90, 180), then 3 x 90 x 90 x 180 float64: all red values, then all green, then all blue.
The value at (i_h, i_d, i_p) is at index i_p + 180 (i_d + 90 i_h) of its channel and
stores f / scale, with scale = (1/1500, 1.15/1500, 1.66/1500) for (R, G, B): a reader
multiplies by scale to get the BRDF f in 1/sr (no cosine). The indices are Rusinkiewicz's
angles (core.reflect.halfangle), with the reader's lookup
    i_h = floor(90 sqrt(theta_h / (pi/2))),  i_d = floor(90 theta_d / (pi/2)),
    i_p = floor(180 phi_d / pi) after phi_d -> phi_d + pi for phi_d < 0 (reciprocity),
each clamped to its range. This writer stores f at the centre of each of those bins in index
space (i + 0.5), so the reader's nearest-bin lookup returns the value of the bin a pair of
directions falls in. Directions below the horizon (the table covers theta_h + theta_d up to
pi) hold 0: lambert+beckmann reflects nothing there.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from core.files import atomic_path
from core.reflect.halfangle import halfdiff_to_directions
from core.reflect.microfacet import Material, brdf_eval

MERL_DIMS = (90, 90, 180)
"""(theta_h, theta_d, phi_d) bins of the table."""
MERL_SCALE = (1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0)
"""What a reader multiplies the stored (R, G, B) values by (BRDFRead.cpp RED/GREEN/BLUE_SCALE)."""


def merl_bin_centres() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta_h (90,), theta_d (90,), phi_d (180,)) in radians at the centres of the
    reader's bins in index space (module docstring)."""
    n_h, n_d, n_p = MERL_DIMS
    theta_h = 0.5 * math.pi * ((np.arange(n_h) + 0.5) / n_h) ** 2
    theta_d = 0.5 * math.pi * (np.arange(n_d) + 0.5) / n_d
    phi_d = math.pi * (np.arange(n_p) + 0.5) / n_p
    return theta_h, theta_d, phi_d


def merl_table(material: Material) -> np.ndarray:
    """(3, 90, 90, 180) float64: the material's BRDF f (1/sr) per channel at the bin centres."""
    th, td, pd = merl_bin_centres()
    wi, wo = halfdiff_to_directions(th[:, None, None], td[None, :, None], pd[None, None, :])
    f = brdf_eval(material, np.array([0.0, 0.0, 1.0]), wi, wo)  # (90, 90, 180, 3)
    return np.ascontiguousarray(np.moveaxis(f, -1, 0))


def write_merl(path: str | os.PathLike, table: np.ndarray) -> Path:
    """Write a (3, 90, 90, 180) table of f (1/sr) as a MERL .binary file, atomically."""
    table = np.asarray(table, dtype=np.float64)
    if table.shape != (3, *MERL_DIMS):
        raise ValueError(f"a MERL table is (3, {', '.join(map(str, MERL_DIMS))}), got {table.shape}")
    if not np.all(np.isfinite(table)):
        raise ValueError("the MERL table has non-finite values")
    stored = table / np.asarray(MERL_SCALE)[:, None, None, None]
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(np.asarray(MERL_DIMS, dtype="<i4").tobytes())
            fh.write(stored.astype("<f8").tobytes())
    return path
