"""The seed's bases and BRDF terms as the inverse problems need them: real spherical
harmonics, the clamped-cosine coefficients A_l, lat-long grids and lookups, and the
Beckmann / Smith / Fresnel factors of CAPTURE.md's lambert+beckmann model.

These are the estimate stage's private copies of what pipeline.reflect provides to
everyone (docs/DESIGN.md "reflect API"), kept here, vectorized for millions of samples,
until that package lands; tests/test_inverse_forward.py checks each against an
independent reference (scipy's spherical harmonics, quadrature, closed forms).

Conventions are CAPTURE.md's: directions are unit vectors (..., 3) in the world frame;
SH are Ramamoorthi & Hanrahan's (orthonormal, no Condon-Shortley phase, k = l^2+l+m);
lat-long pixel (i, j) looks along theta = pi (i+.5)/H, phi = 2 pi (j+.5)/W.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

# ---------------------------------------------------------------- spherical harmonics


def sh_count(order: int) -> int:
    """Number of real SH up to and including `order`: (order+1)^2."""
    return (order + 1) ** 2


def sh_orders(order: int) -> np.ndarray:
    """(K,) int: the degree l of each coefficient k = l^2 + l + m, k < (order+1)^2."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order + 1)])


def sh_eval(dirs: np.ndarray, order: int) -> np.ndarray:
    """Real SH Y_k(dirs) of CAPTURE.md (RH2001), all k up to `order`.

    dirs: (..., 3) unit vectors. Returns (..., (order+1)^2) in the dtype of `dirs`
    (float32 stays float32). Associated Legendre functions by the standard stable
    recurrence in z, azimuthal factors by the Chebyshev-like recurrence of
    (x + i y)^m, so no trigonometric function is evaluated (Sloan 2013,
    "Efficient spherical harmonic evaluation", JCGT 2(2)).
    """
    dirs = np.asarray(dirs)
    dtype = dirs.dtype if dirs.dtype in (np.float32, np.float64) else np.float64
    x, y, z = (dirs[..., i].astype(dtype) for i in range(3))
    out = np.empty(dirs.shape[:-1] + (sh_count(order),), dtype=dtype)
    # c_m + i s_m = (x + i y)^m, the sin^m(theta) e^{i m phi} factor.
    c, s = np.ones_like(x), np.zeros_like(x)
    p_mm = np.ones_like(x)  # P_m^m / sin^m(theta), without Condon-Shortley phase
    for m in range(order + 1):
        if m > 0:
            c, s = c * x - s * y, c * y + s * x
            p_mm = p_mm * (2 * m - 1)
        p_prev, p_cur = None, p_mm
        for l in range(m, order + 1):
            if l == m:
                p = p_mm
            elif l == m + 1:
                p = z * (2 * m + 1) * p_mm
            else:
                p = ((2 * l - 1) * z * p_cur - (l + m - 1) * p_prev) / (l - m)
            if l > m:
                p_prev, p_cur = p_cur, p
            norm = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
            if m == 0:
                out[..., l * l + l] = norm * p
            else:
                out[..., l * l + l + m] = math.sqrt(2.0) * norm * p * c
                out[..., l * l + l - m] = math.sqrt(2.0) * norm * p * s
    return out


def clamped_cosine_coeffs(lmax: int) -> np.ndarray:
    """(lmax+1,) A_l of RH2001 (JOSA A 18(10), eq. 19): E_lm = A_l L_lm.

    A_0 = pi, A_1 = 2 pi / 3, A_l = 0 for odd l > 1, and for even l
    A_l = 2 pi (-1)^(l/2 - 1) / ((l+2)(l-1)) * l! / (2^l ((l/2)!)^2).
    """
    a = np.zeros(lmax + 1)
    a[0] = math.pi
    if lmax >= 1:
        a[1] = 2 * math.pi / 3
    for l in range(2, lmax + 1, 2):
        a[l] = (2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1))
                * math.factorial(l) / (2 ** l * math.factorial(l // 2) ** 2))
    return a


# ---------------------------------------------------------------- lat-long grids


def latlong_directions(height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 pixel-centre directions of a lat-long map (CAPTURE.md)."""
    theta = math.pi * (np.arange(height) + 0.5) / height
    phi = 2 * math.pi * (np.arange(width) + 0.5) / width
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(np.broadcast_arrays(st * np.cos(phi)[None], st * np.sin(phi)[None], ct), axis=-1)


def latlong_solid_angles(height: int, width: int) -> np.ndarray:
    """(H, W) exact solid angle of each pixel, 2 pi / W (cos theta_top - cos theta_bottom); sums to 4 pi."""
    edges = np.cos(math.pi * np.arange(height + 1) / height)
    return np.repeat(((edges[:-1] - edges[1:]) * 2 * math.pi / width)[:, None], width, axis=1)


def downsample_latlong(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Area-weighted (solid-angle) downsampling of an (H, W, C) lat-long map by integer factors.

    H and W must be multiples of `height` and `width`; the total power sum(L * Omega) is kept.
    """
    h0, w0 = image.shape[:2]
    if h0 % height or w0 % width:
        raise ValueError(f"cannot downsample a {h0}x{w0} map to {height}x{width}: need integer factors")
    fh, fw = h0 // height, w0 // width
    om = latlong_solid_angles(h0, w0)[..., None]
    power = (image * om).reshape(height, fh, width, fw, -1).sum(axis=(1, 3))
    return power / latlong_solid_angles(height, width)[..., None]


def direction_to_latlong(dirs: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous pixel coordinates (row, col) of directions (..., 3); pixel centres at integer + 0.5."""
    z = np.clip(dirs[..., 2], -1.0, 1.0)
    theta = np.arccos(z)
    phi = np.mod(np.arctan2(dirs[..., 1], dirs[..., 0]), 2 * math.pi)
    return theta * (height / math.pi), phi * (width / (2 * math.pi))


def latlong_lookup(image: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H, W, C) lat-long map at directions (..., 3) -> (..., C).

    Wraps in azimuth, clamps in polar angle (a lookup beyond the first/last row's centre
    takes that row).
    """
    h, w = image.shape[:2]
    row, col = direction_to_latlong(dirs, h, w)
    r = np.clip(row - 0.5, 0.0, h - 1.0)
    c = col - 0.5
    r0 = np.minimum(np.floor(r).astype(np.int64), h - 2) if h > 1 else np.zeros(r.shape, np.int64)
    fr = (r - r0)[..., None] if h > 1 else np.zeros(r.shape + (1,))
    c0f = np.floor(c)
    fc = (c - c0f)[..., None]
    c0 = np.mod(c0f.astype(np.int64), w)
    c1 = np.mod(c0 + 1, w)
    r1 = np.minimum(r0 + 1, h - 1)
    return ((image[r0, c0] * (1 - fc) + image[r0, c1] * fc) * (1 - fr)
            + (image[r1, c0] * (1 - fc) + image[r1, c1] * fc) * fr)


def rotate_latlong_columns(image: np.ndarray, degrees: float) -> np.ndarray:
    """Turn a lat-long map's content about +Z by `degrees` (CAPTURE.md rotation_deg):
    the feature at map azimuth phi moves to phi + degrees. Fractional shifts are linear in azimuth."""
    w = image.shape[1]
    shift = degrees / 360.0 * w
    cols = np.arange(w) - shift
    c0 = np.floor(cols)
    f = (cols - c0)[None, :, None]
    c0 = np.mod(c0.astype(np.int64), w)
    return image[:, c0] * (1 - f) + image[:, np.mod(c0 + 1, w)] * f


# ---------------------------------------------------------------- microfacet terms


def beckmann_d(cos_h: np.ndarray, alpha: float) -> np.ndarray:
    """Beckmann NDF D(h) = exp(-tan^2 / alpha^2) / (pi alpha^2 cos^4), cos_h = n.h (1/sr); 0 for cos_h <= 0."""
    c2 = np.maximum(cos_h, 1e-12) ** 2
    tan2 = (1.0 - c2) / c2
    return np.where(cos_h > 0, np.exp(-tan2 / alpha ** 2) / (math.pi * alpha ** 2 * c2 * c2), 0.0)


def smith_g1_beckmann(cos_v: np.ndarray, alpha: float) -> np.ndarray:
    """Smith masking G1 for Beckmann (Walter et al. 2007, eq. 25, exact erf form).

    G1 = 2 / (1 + erf(a) + exp(-a^2) / (a sqrt(pi))), a = cos / (alpha sin); 1 at normal
    incidence, 0 for cos_v <= 0.
    """
    c = np.clip(cos_v, 0.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    # a -> infinity at normal incidence gives G1 = 1; clamping keeps the formula finite.
    a = np.clip(c / (alpha * np.maximum(s, 1e-12)), 1e-12, 1e6)
    g = 2.0 / (1.0 + erf(a) + np.exp(-a * a) / (a * math.sqrt(math.pi)))
    return np.where(cos_v > 0, g, 0.0)


def fresnel_dielectric(cos_i: np.ndarray, ior: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric of relative index `ior` > 1
    (Walter et al. 2007, eq. 22), cos_i = wi.h in [0, 1]."""
    c = np.clip(np.abs(cos_i), 0.0, 1.0)
    g = np.sqrt(ior * ior - 1.0 + c * c)
    a = (g - c) / (g + c)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + b * b)


def specular_lobe(normal: np.ndarray, wi: np.ndarray, wo: np.ndarray, roughness: float, ior: float) -> np.ndarray:
    """F D G / (4 n.wi n.wo) of CAPTURE.md (ks excluded), (...,) in 1/sr; 0 below either horizon."""
    cos_i = np.sum(normal * wi, axis=-1)
    cos_o = np.sum(normal * wo, axis=-1)
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    cos_h = np.sum(normal * h, axis=-1)
    cos_ih = np.sum(wi * h, axis=-1)
    value = (fresnel_dielectric(cos_ih, ior) * beckmann_d(cos_h, roughness)
             * smith_g1_beckmann(cos_i, roughness) * smith_g1_beckmann(cos_o, roughness)
             / (4.0 * np.maximum(cos_i, 1e-12) * np.maximum(cos_o, 1e-12)))
    return np.where((cos_i > 0) & (cos_o > 0), value, 0.0)


def tangent_frames(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t, b) with (t, b, n) right-handed orthonormal, branch-free
    (Duff et al. 2017, "Building an orthonormal basis, revisited", JCGT 6(1))."""
    x, y, z = normal[..., 0], normal[..., 1], normal[..., 2]
    sign = np.where(z >= 0, 1.0, -1.0)
    a = -1.0 / (sign + z)
    b = x * y * a
    t = np.stack([1.0 + sign * x * x * a, sign * b, -sign * x], axis=-1)
    bt = np.stack([b, sign + y * y * a, -y], axis=-1)
    return t, bt
