"""Real spherical harmonics in the convention of Ramamoorthi and Hanrahan (2001).

Convention (CAPTURE.md): orthonormal on the unit sphere, no Condon-Shortley phase,
coefficient k of a list is (l, m) with k = l^2 + l + m, and

    Y_lm = sqrt(2) K_lm P_l^|m|(cos theta) cos(m phi)      m > 0
    Y_l0 =         K_l0 P_l^0(cos theta)
    Y_lm = sqrt(2) K_lm P_l^|m|(cos theta) sin(|m| phi)    m < 0

with K_lm = sqrt((2l+1)/(4 pi) (l-|m|)!/(l+|m|)!) and P_l^m the associated Legendre
function WITHOUT the (-1)^m phase. So Y00 = 0.282095, (Y1-1, Y10, Y11) = 0.488603
(y, z, x), (Y2-2, Y2-1, Y21) = 1.092548 (xy, yz, xz), Y20 = 0.315392 (3z^2 - 1),
Y22 = 0.546274 (x^2 - y^2).

Mapping to scipy.special.sph_harm_y(l, m, theta, phi) (complex, with the
Condon-Shortley phase, theta polar, phi azimuth):

    Y_lm = sqrt(2) (-1)^m Re sph_harm_y(l,  m, theta, phi)    m > 0
    Y_l0 =                Re sph_harm_y(l,  0, theta, phi)
    Y_lm = sqrt(2) (-1)^m Im sph_harm_y(l, |m|, theta, phi)   m < 0

Evaluation is by the standard stable recurrence for fully normalized associated
Legendre functions with the sin^m(theta) factor taken out (so nothing overflows or
underflows for any practical order), and the azimuthal factors
sin^m(theta) cos(m phi) = Re (x + i y)^m, sin^m(theta) sin(m phi) = Im (x + i y)^m
built by complex multiplication, so no angle is ever computed from a direction.
"""

from __future__ import annotations

import math

import numpy as np

from .latlong import latlong_solid_angles

# Rows per chunk when streaming a least-squares fit (bounds memory to ~ rows * K * 8 bytes).
_FIT_CHUNK = 32768
# Singular values below this fraction of the largest count as zero (rank, determined bands).
_RANK_RTOL = 1e-10


def sh_count(order: int) -> int:
    """Number of coefficients of bands 0..order: (order + 1)^2."""
    order = _check_order(order)
    return (order + 1) ** 2


def sh_index(l: int, m: int) -> int:
    """Position of (l, m) in a coefficient list: l^2 + l + m (CAPTURE.md)."""
    if l < 0 or abs(m) > l:
        raise ValueError(f"sh_index: need l >= 0 and |m| <= l, got l={l}, m={m}")
    return l * l + l + m


def sh_order_of(count: int) -> int:
    """Inverse of sh_count: the order L of a list of (L + 1)^2 coefficients."""
    order = math.isqrt(int(count)) - 1
    if order < 0 or (order + 1) ** 2 != count:
        raise ValueError(f"{count} SH coefficients is not (L + 1)^2 for any order L")
    return order


def sh_degrees(order: int) -> tuple[np.ndarray, np.ndarray]:
    """(l, m) of every coefficient of bands 0..order, each (K,) int."""
    order = _check_order(order)
    l = np.concatenate([np.full(2 * b + 1, b) for b in range(order + 1)])
    m = np.concatenate([np.arange(-b, b + 1) for b in range(order + 1)])
    return l, m


def _check_order(order: int) -> int:
    if int(order) != order or order < 0:
        raise ValueError(f"SH order must be a non-negative integer, got {order!r}")
    return int(order)


def _check_dirs(dirs: np.ndarray) -> np.ndarray:
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.ndim < 1 or dirs.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {dirs.shape}")
    return dirs


def _legendre_sinfree(z: np.ndarray, order: int) -> np.ndarray:
    """Normalized associated Legendre functions with sin^m(theta) divided out.

    z: (...,) cos(theta). Returns (..., K) whose entry k = (l, m) is
    K_l|m| P_l^|m|(z) / sin^|m|(theta) (same value for +m and -m), a polynomial in z.
    Recurrences (e.g. Schaeffer 2013, "Efficient spherical harmonic transforms aimed
    at pseudospectral numerical simulations", eq. 2-4, without the sin factor):
        N_mm     = sqrt((2m + 1) / (2m)) N_(m-1)(m-1),  N_00 = 1 / sqrt(4 pi)
        N_(m+1)m = sqrt(2m + 3) z N_mm
        N_lm     = a_lm (z N_(l-1)m - b_lm N_(l-2)m),
        a_lm = sqrt((4l^2 - 1) / (l^2 - m^2)), b_lm = sqrt(((l-1)^2 - m^2) / (4(l-1)^2 - 1)).
    """
    # Built with k leading, so each write is contiguous; returned as a (..., K) view.
    out = np.empty(((order + 1) ** 2,) + z.shape, dtype=np.float64)
    diag = np.full(z.shape, 1.0 / math.sqrt(4.0 * math.pi))
    for m in range(order + 1):
        if m > 0:
            diag = diag * math.sqrt((2 * m + 1) / (2 * m))
        prev2, prev = None, diag
        out[m * m + 2 * m] = prev
        out[m * m] = prev
        for l in range(m + 1, order + 1):
            if l == m + 1:
                cur = math.sqrt(2 * m + 3) * z * prev
            else:
                a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
                b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
                cur = a * (z * prev - b * prev2)
            out[l * l + l + m] = cur
            out[l * l + l - m] = cur
            prev2, prev = prev, cur
    return np.moveaxis(out, 0, -1)


def _azimuth_factors(x: np.ndarray, y: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, S), each (..., order + 1): C_m = Re (x + iy)^m, S_m = Im (x + iy)^m.

    For a unit vector these are sin^m(theta) cos(m phi) and sin^m(theta) sin(m phi).
    """
    c = np.empty((order + 1,) + x.shape)
    s = np.empty((order + 1,) + x.shape)
    c[0], s[0] = 1.0, 0.0
    for m in range(1, order + 1):
        c[m] = x * c[m - 1] - y * s[m - 1]
        s[m] = x * s[m - 1] + y * c[m - 1]
    return np.moveaxis(c, 0, -1), np.moveaxis(s, 0, -1)


def sh_eval(dirs: np.ndarray, order: int) -> np.ndarray:
    """Real SH Y_k(w) of bands 0..order at unit directions.

    dirs: (..., 3) unit vectors (not renormalized: the polynomials are evaluated as
    given). Returns (..., (order + 1)^2) float64, k = l^2 + l + m.
    Reference: Ramamoorthi and Hanrahan 2001, "An efficient representation for
    irradiance environment maps", eq. 3 and its Y_lm table.
    """
    dirs = _check_dirs(dirs)
    order = _check_order(order)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = np.moveaxis(_legendre_sinfree(z, order), -1, 0)  # (K, ...) contiguous
    c, s = (np.moveaxis(a, -1, 0) for a in _azimuth_factors(x, y, order))
    root2 = math.sqrt(2.0)
    c[1:] *= root2
    s[1:] *= root2
    for l in range(1, order + 1):
        base = l * l + l
        out[base + 1:base + l + 1] *= c[1:l + 1]
        out[base - l:base] *= s[l:0:-1]
    return np.moveaxis(out, 0, -1)


def _check_coeffs(coeffs: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """Coefficients as (K, C) float64, their order, and whether the input was 1-D."""
    coeffs = np.asarray(coeffs, dtype=np.float64)
    flat = coeffs.ndim == 1
    if flat:
        coeffs = coeffs[:, None]
    if coeffs.ndim != 2:
        raise ValueError(f"SH coefficients must be (K,) or (K, C), got shape {coeffs.shape}")
    return coeffs, sh_order_of(coeffs.shape[0]), flat


def sh_evaluate(coeffs: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """The function sum_k coeffs[k] Y_k(w) at directions.

    coeffs: (K, C) (or (K,), giving (...,)); dirs: (..., 3) unit vectors.
    Returns (..., C) float64.
    """
    coeffs, order, flat = _check_coeffs(coeffs)
    dirs = _check_dirs(dirs)
    values = sh_eval(dirs, order) @ coeffs
    return values[..., 0] if flat else values


def _latlong_separable(height: int, width: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Y_k at lat-long pixel centres as Theta (H, K) and Phi (W, K): Y = Theta[i,k] Phi[j,k].

    Theta holds K_l|m| P_l^|m|(cos theta_i) (with its sin^m), Phi holds
    1, sqrt(2) cos(m phi_j), sqrt(2) sin(|m| phi_j) for m = 0, > 0, < 0.
    """
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    legendre = _legendre_sinfree(np.cos(theta), order)
    l, m = sh_degrees(order)
    theta_part = legendre * np.sin(theta)[:, None] ** np.abs(m)[None, :]
    am = np.abs(m)[None, :] * phi[:, None]
    phi_part = np.where(m > 0, math.sqrt(2.0) * np.cos(am), np.where(m < 0, math.sqrt(2.0) * np.sin(am), 1.0))
    return theta_part, phi_part


def fejer_weights(height: int) -> np.ndarray:
    """Fejer's first quadrature rule on the lat-long row centres, in cos(theta).

    Nodes are x_i = cos(pi (i + 0.5) / H), exactly the row centres of CAPTURE.md's
    lat-long map; the weights (H,) integrate polynomials of degree < H in x over
    [-1, 1] exactly (Fejer 1933; Waldvogel 2006, "Fast construction of the Fejer and
    Clenshaw-Curtis quadrature rules", eq. 2.5). They sum to 2.
    """
    theta = np.pi * (np.arange(height) + 0.5) / height
    j = np.arange(1, height // 2 + 1)
    series = (np.cos(2.0 * j[None, :] * theta[:, None]) / (4.0 * j[None, :] ** 2 - 1.0)).sum(axis=1)
    return (2.0 / height) * (1.0 - 2.0 * series)


def sh_project_latlong(image: np.ndarray, order: int, rule: str = "area") -> np.ndarray:
    """SH coefficients (K, C) of a lat-long map (H, W, C) (or (H, W) -> (K,)).

    rule="area" (default): coefficient = sum over pixels of image * Y(pixel centre) *
      the pixel's exact solid angle dphi (cos theta_top - cos theta_bottom) (the seed's
      "weighted sum of pixels"). The weights integrate a constant exactly; for smooth
      content the error is O(dtheta^2) (about 1e-5 relative for order 2 at 512 rows).
    rule="fejer": Fejer's first rule in cos(theta) per row, the uniform rule in phi. For
      a map sampled at pixel centres from a function of bands <= B, it returns the exact
      coefficients (to rounding) whenever H > order + B and W > order + B, because
      after the exact azimuthal sum only (1 - z^2)^m-times-polynomial terms remain.
    Both are separable (cost H W (2 order + 1)), so projecting 1024 x 512 to order 8
    takes milliseconds.
    """
    image = np.asarray(image, dtype=np.float64)
    flat = image.ndim == 2
    if flat:
        image = image[:, :, None]
    if image.ndim != 3:
        raise ValueError(f"lat-long image must be (H, W) or (H, W, C), got shape {image.shape}")
    order = _check_order(order)
    height, width, _ = image.shape
    theta_part, phi_part = _latlong_separable(height, width, order)
    if rule == "area":
        row_weight = latlong_solid_angles(height, 1)[:, 0]  # 2 pi (cos top - cos bottom)
    elif rule == "fejer":
        row_weight = 2.0 * np.pi * fejer_weights(height)
    else:
        raise ValueError(f"sh_project_latlong: rule {rule!r} is not one of 'area', 'fejer'")
    # Azimuthal sums first: (H, K, C) = sum_j Phi[j, k] image[i, j, c] / W.
    azimuthal = np.einsum("jk,ijc->ikc", phi_part, image, optimize=True) / width
    coeffs = np.einsum("i,ik,ikc->kc", row_weight, theta_part, azimuthal, optimize=True)
    return coeffs[:, 0] if flat else coeffs


def sh_render_latlong(coeffs: np.ndarray, height: int, width: int) -> np.ndarray:
    """The SH function sampled at lat-long pixel centres: (H, W, C) (or (H, W) for (K,))."""
    coeffs, order, flat = _check_coeffs(coeffs)
    theta_part, phi_part = _latlong_separable(int(height), int(width), order)
    image = np.einsum("ik,jk,kc->ijc", theta_part, phi_part, coeffs, optimize=True)
    return image[..., 0] if flat else image


def sh_fit(
    dirs: np.ndarray,
    values: np.ndarray,
    order: int,
    weights: np.ndarray | None = None,
    ridge: float = 0.0,
) -> tuple[np.ndarray, dict]:
    """Least-squares SH coefficients from scattered samples, with a conditioning report.

    Minimizes sum_n w_n |Y(d_n) c - v_n|^2 + ridge |c|^2 per channel.
    dirs: (N, 3) unit vectors; values: (N, C) or (N,); weights: (N,) >= 0 (e.g. inverse
    noise variance), default 1; ridge >= 0 (in the units of w v^2 per coefficient^2).
    Streams a QR factorization of [sqrt(w) Y | sqrt(w) v] in chunks, so memory stays
    ~ 32768 * K * 8 bytes for any N and accuracy is that of an SVD of the full design
    matrix (no squared condition number from normal equations).

    Returns coeffs (K, C) (or (K,)) and info:
      "cond": largest / smallest singular value of sqrt(w) Y (inf if rank-deficient),
      "rank": numerical rank (singular values > 1e-10 of the largest),
      "singular_values": (K,), descending,
      "band_determined": list of bool per band l: every coefficient of the band is
          orthogonal to the null space (within 1e-6), so data fix it without the ridge,
      "determined_order": largest l with all bands 0..l determined (-1 if none),
      "covariance": (K, K) coefficient covariance per unit residual variance
          (exact for weights = 1 / noise variance; includes the ridge's shrinkage),
      "residual_rms": (C,) weighted RMS residual sqrt(sum w r^2 / sum w),
      "samples": N.
    """
    order = _check_order(order)
    dirs = _check_dirs(dirs).reshape(-1, 3)
    values = np.asarray(values, dtype=np.float64)
    flat = values.ndim == 1
    values = values.reshape(values.shape[0], -1)
    n = dirs.shape[0]
    if values.shape[0] != n:
        raise ValueError(f"sh_fit: {n} directions but {values.shape[0]} values")
    if weights is None:
        weights = np.ones(n)
    weights = np.asarray(weights, dtype=np.float64).reshape(-1)
    if weights.shape[0] != n or np.any(weights < 0) or not np.all(np.isfinite(weights)):
        raise ValueError("sh_fit: weights must be N finite non-negative numbers")
    if not np.all(np.isfinite(values)):
        raise ValueError("sh_fit: values contain NaN or inf; mask those samples out first")
    if ridge < 0:
        raise ValueError(f"sh_fit: ridge must be >= 0, got {ridge}")
    k = sh_count(order)
    channels = values.shape[1]
    r = np.zeros((0, k + channels))
    for start in range(0, n, _FIT_CHUNK):
        sl = slice(start, start + _FIT_CHUNK)
        sw = np.sqrt(weights[sl])[:, None]
        block = np.hstack([sh_eval(dirs[sl], order) * sw, values[sl] * sw])
        r = np.linalg.qr(np.vstack([r, block]), mode="r")
    if r.shape[0] < k + channels:
        r = np.vstack([r, np.zeros((k + channels - r.shape[0], k + channels))])
    r11, r12, r22 = r[:k, :k], r[:k, k:], r[k:, k:]
    u, s, vt = np.linalg.svd(r11)
    gain = s / (s * s + ridge) if ridge > 0 else np.where(s > _RANK_RTOL * s[0], 1.0 / np.where(s > 0, s, 1.0), 0.0)
    coeffs = vt.T @ (gain[:, None] * (u.T @ r12))
    resid2 = np.sum((r12 - r11 @ coeffs) ** 2, axis=0) + np.sum(r22 ** 2, axis=0)
    rank = int(np.sum(s > _RANK_RTOL * s[0])) if s[0] > 0 else 0
    null = vt[rank:]
    leak = np.sqrt(np.sum(null ** 2, axis=0)) if rank < k else np.zeros(k)
    l_of, _ = sh_degrees(order)
    band_det = [bool(np.all(leak[l_of == b] < 1e-6)) for b in range(order + 1)]
    det_order = -1
    for b, ok in enumerate(band_det):
        if not ok:
            break
        det_order = b
    covariance = (vt.T * (gain ** 2)) @ vt
    info = {
        "cond": float(s[0] / s[-1]) if s[-1] > _RANK_RTOL * s[0] else float("inf"),
        "rank": rank,
        "singular_values": s,
        "band_determined": band_det,
        "determined_order": det_order,
        "covariance": covariance,
        "residual_rms": np.sqrt(resid2 / max(weights.sum(), np.finfo(float).tiny)),
        "samples": n,
    }
    return (coeffs[:, 0] if flat else coeffs), info


def fibonacci_sphere(count: int) -> np.ndarray:
    """count (>= 1) nearly uniform unit directions (N, 3) on a Fibonacci spiral."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + math.sqrt(5.0)) * i
    rho = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=-1)


def sh_rotation(rotation: np.ndarray, order: int) -> np.ndarray:
    """Block-diagonal (K, K) matrix M with coeffs of f(R^T w) = M @ coeffs of f(w).

    So if f is lighting in frame A and R takes A-vectors to B-vectors, M @ coeffs is
    the same lighting in frame B. Each band l is rotated within itself: the
    (2l+1)-dimensional space of band-l functions is closed under rotation, so for
    sample directions W, Y_l(R^T W) = Y_l(W) B_l holds exactly, and B_l is found by
    least squares on 4 (2 order + 1) + 16 Fibonacci directions (well conditioned for
    every band; exact to rounding, about 1e-13 at order 40).
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape != (3, 3):
        raise ValueError(f"sh_rotation: R must be 3x3, got {rotation.shape}")
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(rotation) < 0:
        raise ValueError("sh_rotation: R must be a proper rotation (R R^T = I, det R = +1)")
    order = _check_order(order)
    points = fibonacci_sphere(4 * (2 * order + 1) + 16)
    y = sh_eval(points, order)
    # Rows w^T R are (R^T w)^T: the rotated function sampled at the same points.
    y_rot = sh_eval(points @ rotation, order)
    m = np.zeros((sh_count(order), sh_count(order)))
    for l in range(order + 1):
        band = slice(l * l, (l + 1) * (l + 1))
        # Y_l(R^T w) = Y_l(w) B_l, so f(R^T w) = sum_k c_k Y_k(R^T w) has coefficients B_l c_l.
        m[band, band] = np.linalg.lstsq(y[:, band], y_rot[:, band], rcond=None)[0]
    return m

