"""The seed's math as the inverse problems use it: core.reflect's SH, lat-long and
microfacet functions under one roof, plus the few pieces the inverse problems add
(per-coefficient SH degrees, tangent frames, a Smith G1 of the cosine alone).

Conventions are CAPTURE.md's: directions are unit vectors (..., 3) in the world frame;
SH are Ramamoorthi & Hanrahan's (orthonormal, no Condon-Shortley phase, k = l^2+l+m);
lat-long pixel (i, j) looks along theta = pi (i+.5)/H, phi = 2 pi (j+.5)/W.
"""

from __future__ import annotations

import numpy as np

from core.reflect.irradiance import clamped_cosine_coeffs  # noqa: F401 (re-exported)
from core.reflect.latlong import (  # noqa: F401
    direction_to_latlong, downsample_latlong, latlong_directions, latlong_lookup, latlong_solid_angles,
)
from core.reflect.microfacet import beckmann_d, fresnel_dielectric, smith_g1, specular_lobe  # noqa: F401
from core.reflect.sh import sh_count, sh_eval  # noqa: F401


def sh_orders(order: int) -> np.ndarray:
    """(K,) int: the degree l of each coefficient k = l^2 + l + m, k < (order+1)^2."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order + 1)])


def smith_g1_beckmann(cos_v: np.ndarray, alpha: float) -> np.ndarray:
    """Exact Smith G1 for Beckmann from n.v alone (core.reflect.microfacet.smith_g1); 0 for n.v <= 0."""
    return smith_g1(cos_v, None, alpha)


def tangent_frames(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t, b), each (..., 3), with (t, b, n) right-handed orthonormal,
    branch-free (Duff et al. 2017, "Building an orthonormal basis, revisited", JCGT 6(1))."""
    x, y, z = normal[..., 0], normal[..., 1], normal[..., 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    bt = np.stack([b, sign + y * y * a, -y], axis=-1)
    return t, bt
