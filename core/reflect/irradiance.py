"""Irradiance from SH lighting: the clamped-cosine filter of Ramamoorthi and Hanrahan.

References: R. Ramamoorthi and P. Hanrahan, "An efficient representation for
irradiance environment maps", SIGGRAPH 2001 (eq. 7-9 for A_l, eq. 12-13 for the
quadratic form); "On the relationship between radiance and irradiance", JOSA A
18(10), 2001.
"""

from __future__ import annotations

import math

import numpy as np

from .sh import _check_coeffs, sh_degrees, sh_evaluate

_ROOT_PI = math.sqrt(math.pi)
# Quadratic-form constants in closed form (RH2001 eq. 12): products of A_l and the Y_lm
# normalizations. Rounded to 6 digits they are the paper's 0.429043, 0.511664,
# 0.743125, 0.886227, 0.247708 (tests/test_irradiance.py checks this).
C1 = (math.pi / 4.0) * 0.5 * math.sqrt(15.0 / (4.0 * math.pi))      # A2 * Y22 / (x^2 - y^2)
C2 = (2.0 * math.pi / 3.0) * 0.5 * math.sqrt(3.0 / (4.0 * math.pi))  # A1 * Y1m / x, halved
C3 = (math.pi / 4.0) * 3.0 * 0.25 * math.sqrt(5.0 / math.pi)         # A2 * Y20 z^2 term
C4 = math.pi * 0.5 / _ROOT_PI                                        # A0 * Y00
C5 = (math.pi / 4.0) * 0.25 * math.sqrt(5.0 / math.pi)               # A2 * Y20 constant term


def clamped_cosine_coeffs(lmax: int) -> np.ndarray:
    """A_l, l = 0..lmax (lmax + 1,): E_lm = A_l L_lm for the clamped cosine max(cos, 0).

    A_l = sqrt(4 pi / (2l + 1)) times the zonal coefficient of max(cos theta, 0):
    A0 = pi, A1 = 2 pi / 3, A_l = 0 for odd l > 1, and for even l
    A_l = 2 pi (-1)^(l/2 - 1) / ((l + 2)(l - 1)) * l! / (2^l ((l/2)!)^2)
    (RH2001 eq. 9, the seed's formula); the last factor is computed with lgamma so
    no factorial overflows at any l.
    """
    if int(lmax) != lmax or lmax < 0:
        raise ValueError(f"lmax must be a non-negative integer, got {lmax!r}")
    a = np.zeros(int(lmax) + 1)
    a[0] = math.pi
    if lmax >= 1:
        a[1] = 2.0 * math.pi / 3.0
    for l in range(2, int(lmax) + 1, 2):
        central = math.exp(math.lgamma(l + 1) - l * math.log(2.0) - 2.0 * math.lgamma(l // 2 + 1))
        a[l] = 2.0 * math.pi * (-1.0) ** (l // 2 - 1) / ((l + 2) * (l - 1)) * central
    return a


def irradiance_sh(lighting: np.ndarray) -> np.ndarray:
    """SH coefficients of irradiance, E_lm = A_l L_lm: (K, C) (or (K,)) like the input."""
    coeffs, order, flat = _check_coeffs(lighting)
    l, _ = sh_degrees(order)
    e = clamped_cosine_coeffs(order)[l][:, None] * coeffs
    return e[:, 0] if flat else e


def irradiance(lighting: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance E(n) = sum_lm A_l L_lm Y_lm(n) (W/m^2 per unit radiance), (..., C).

    lighting: (K, C) SH coefficients of the incident radiance (any order);
    normals: (..., 3) unit normals. Negative results (a truncated series can ring
    below zero) are returned as computed, not clamped: callers decide.
    """
    return sh_evaluate(irradiance_sh(lighting), normals)


def irradiance_quadratic(lighting9: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The 9-term quadratic form of RH2001 eq. 13, (..., C), from order-2 coefficients.

    E(n) = c1 L22 (x^2 - y^2) + c3 L20 z^2 + c4 L00 - c5 L20
           + 2 c1 (L2-2 xy + L21 xz + L2-1 yz) + 2 c2 (L11 x + L1-1 y + L10 z),
    with c1..c5 in closed form (module constants C1..C5). lighting9: (9, C) or (9,).
    Equal to irradiance(lighting9, normals) to rounding.
    """
    coeffs, order, flat = _check_coeffs(lighting9)
    if order != 2:
        raise ValueError(f"irradiance_quadratic takes 9 coefficients (order 2), got {coeffs.shape[0]}")
    n = np.asarray(normals, dtype=np.float64)
    x, y, z = (n[..., i, None] for i in range(3))
    L = coeffs
    e = (
        C1 * L[8] * (x * x - y * y)
        + C3 * L[6] * z * z
        + C4 * L[0]
        - C5 * L[6]
        + 2.0 * C1 * (L[4] * x * y + L[7] * x * z + L[5] * y * z)
        + 2.0 * C2 * (L[3] * x + L[1] * y + L[2] * z)
    )
    return e[..., 0] if flat else e
