"""Rusinkiewicz's half-angle / difference-angle parametrization of an isotropic BRDF.

A pair of directions (wi, wo) about the normal n = +Z is written as the half vector
h = (wi + wo) / |wi + wo| at polar angle theta_h (azimuth phi_h), and the "difference"
vector d, which is wi expressed in a frame where h is the pole:

    d = R_y(-theta_h) R_z(-phi_h) wi,   theta_d = acos(d.z),   phi_d = atan2(d.y, d.x)

(Rusinkiewicz, "A new change of variables for efficient BRDF representation", EGWR 1998,
sec. 3; the same rotations as the MERL database's reference reader, Matusik et al. 2003).
An isotropic BRDF does not depend on phi_h, and reciprocity makes it unchanged under
phi_d -> phi_d + pi. The MERL table (pipeline.export.merl) samples these coordinates, and
the glTF mapping fit (core.reflect.gltf_brdf) integrates over them, because the
specular lobe is a function of theta_h alone and needs fine steps only there.

Measure: d(wi) d(wo) = 4 cos(theta_d) sin(theta_h) sin(theta_d) dtheta_h dphi_h dtheta_d dphi_d
(the half-vector Jacobian d(wo) = 4 (wi.h) d(h) for fixed wi, Walter et al. EGSR 2007
eq. 14, applied to (h, d)); tests/test_export.py checks it by integrating 1 over pairs of
upper-hemisphere directions, which is (2 pi)^2.
"""

from __future__ import annotations

import numpy as np


def halfdiff_to_directions(theta_h: np.ndarray, theta_d: np.ndarray, phi_d: np.ndarray,
                           phi_h: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(wi, wo), each (..., 3) unit vectors about n = +Z, of half/difference angles (radians,
    broadcast against each other): wi = R_z(phi_h) R_y(theta_h) d, wo = 2 (wi.h) h - wi."""
    th, td, pd, ph = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in (theta_h, theta_d, phi_d, phi_h)))
    d = np.stack([np.sin(td) * np.cos(pd), np.sin(td) * np.sin(pd), np.cos(td)], axis=-1)
    ch, sh = np.cos(th), np.sin(th)
    # R_y(theta): (x, y, z) -> (x cos + z sin, y, -x sin + z cos), turning +Z towards +X.
    w = np.stack([d[..., 0] * ch + d[..., 2] * sh, d[..., 1], -d[..., 0] * sh + d[..., 2] * ch], axis=-1)
    cp, sp = np.cos(ph), np.sin(ph)
    wi = np.stack([w[..., 0] * cp - w[..., 1] * sp, w[..., 0] * sp + w[..., 1] * cp, w[..., 2]], axis=-1)
    h = np.stack([sh * cp, sh * sp, ch], axis=-1)
    wo = 2.0 * np.sum(wi * h, axis=-1, keepdims=True) * h - wi
    return wi, wo


def halfangle_measure(theta_h: np.ndarray, theta_d: np.ndarray) -> np.ndarray:
    """The density 4 cos(theta_d) sin(theta_h) sin(theta_d) of d(wi) d(wo) in
    (theta_h, phi_h, theta_d, phi_d) (module docstring), (...,)."""
    theta_h, theta_d = np.asarray(theta_h, dtype=np.float64), np.asarray(theta_d, dtype=np.float64)
    return 4.0 * np.cos(theta_d) * np.sin(theta_h) * np.sin(theta_d)
