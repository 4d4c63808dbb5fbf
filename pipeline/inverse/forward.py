"""The forward model on samples: B = kd/pi E(n) + ks S(n, wo; roughness, ior).

Known lighting is split (`Environment.from_latlong`) into
- a few compact bright sources (the brightest pixels of the map at `lights_height`
  rows), kept as point lights of power L Omega at their pixel centres, evaluated
  exactly in both terms, and
- the remainder map with those pixels removed, whose dynamic range is then low.

The irradiance E(n) is tabulated once on a lat-long grid of normals by direct angular
summation over the (downsampled) remainder plus the point lights, and looked up
bilinearly per sample; a cosine-convolved map is smooth, so the table is exact to
interpolation error. (Frequency space, SH to order 2, is what a Lambertian object lets
one *recover*; rendering to 0.5 % under a sun needs the exact integral, see issue 7.)

The specular term integrates the remainder in angular space with a fixed,
deterministic quadrature of the Beckmann lobe: half vectors at Gauss-Laguerre nodes of
u = tan^2(theta_h) / alpha^2 (whose density under D(h) cos(theta_h) d omega_h is
exactly e^-u) times uniform azimuths, so the quadrature weights sum to one and
the estimator of S is F G (wo.h) / (n.wo n.h) L(wi) per node (Walter et al. 2007,
eq. 38-40, with the sampling made deterministic).

Visibility (samples.npz `visibility` over `vis_dirs`): a direction is occluded when
its nearest visibility direction is; occluded point lights and lobe nodes contribute
nothing, and the irradiance loses the remainder power of every occluded visibility
cell (power-weighted cell centroid, clamped cosine).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import basis


@dataclass(frozen=True)
class ForwardConf:
    """Resolution of the forward model (bench/estimate.py measures time against error)."""

    lobe_radial: int = 6
    """Gauss-Laguerre nodes in tan^2(theta_h)/alpha^2 per lobe."""
    lobe_azimuth: int = 8
    """Uniform azimuth nodes per radial node (lobe nodes = radial x azimuth)."""
    lights_height: int = 128
    """Rows of the map from which point lights are taken (pixel 180/rows degrees)."""
    max_lights: int = 48
    """At most this many brightest pixels become point lights."""
    light_fraction: float = 2e-3
    """A pixel becomes a point light when it holds at least this fraction of the total power."""
    remainder_height: int = 64
    """Rows of the remainder map looked up by the lobe nodes."""
    irradiance_height: int = 128
    """Rows of the normal grid on which E(n) is tabulated."""
    irradiance_source_height: int = 64
    """Rows of the remainder map summed (directly, per pixel) into the irradiance table."""


@dataclass(frozen=True)
class Visibility:
    """Per-sample visibility bits over a set of directions (samples.npz schema)."""

    dirs: np.ndarray
    """(D, 3) unit directions."""
    bits: np.ndarray
    """(N, ceil(D/8)) uint8, np.packbits over D: 1 = unoccluded."""
    table: np.ndarray
    """(h, 2h) int: index of the nearest of `dirs` for each lat-long cell, for fast lookup."""

    @classmethod
    def build(cls, dirs: np.ndarray, bits: np.ndarray, table_height: int = 64) -> "Visibility":
        dirs = np.asarray(dirs, dtype=np.float64)
        grid = basis.latlong_directions(table_height, 2 * table_height).reshape(-1, 3)
        nearest = np.empty(len(grid), dtype=np.int32)
        for s in range(0, len(grid), 4096):
            nearest[s:s + 4096] = np.argmax(grid[s:s + 4096] @ dirs.T, axis=1)
        return cls(dirs=dirs, bits=np.asarray(bits, dtype=np.uint8),
                   table=nearest.reshape(table_height, 2 * table_height))

    def subset(self, index: np.ndarray) -> "Visibility":
        return Visibility(self.dirs, self.bits[index], self.table)

    def nearest(self, dirs: np.ndarray) -> np.ndarray:
        """(...,) index of the visibility direction nearest each of `dirs` (..., 3) (table resolution)."""
        r, c = basis.latlong_cell(dirs, *self.table.shape)
        return self.table[r, c]

    def visible(self, rows: np.ndarray, dir_index: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Bit of sample `rows` (broadcast against `dir_index`) for visibility direction `dir_index`.

        With `normals` (broadcastable to dir_index's shape + (3,)), a visibility direction
        below the sample's tangent plane counts as open: its bit records the surface itself,
        which says nothing about the query directions above the horizon that share its cell
        (the nearest-direction rule otherwise darkens every sample's horizon band: measured
        -0.8 % against the Mitsuba renders of fixtures/truth/default, +0.3 % with this rule).
        """
        byte = self.bits[rows, dir_index >> 3]
        bit = (byte >> (7 - (dir_index & 7))) & 1
        if normals is None:
            return bit
        below = np.einsum("...c,...c->...", self.dirs[dir_index], normals) <= 0.0
        return np.where(below, 1, bit)

    def occluded_matrix(self, rows: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """(len(rows), D) float32: 1 where the direction is occluded for that sample
        (with `normals` (len(rows), 3), only directions above the tangent plane, see `visible`)."""
        d = len(self.dirs)
        occ = 1.0 - np.unpackbits(self.bits[rows], axis=1, count=d).astype(np.float32)
        if normals is not None:
            occ *= (normals @ self.dirs.T > 0.0)
        return occ


@dataclass(frozen=True)
class Environment:
    """Known distant lighting, prepared for the forward model (see module docstring)."""

    light_dirs: np.ndarray
    """(P, 3) directions of the point lights."""
    light_power: np.ndarray
    """(P, 3) their power, radiance x solid angle."""
    remainder: np.ndarray
    """(h, 2h, 3) radiance of the map without the point lights."""
    irradiance_table: np.ndarray
    """(g, 2g, 3) irradiance E(n) of the whole lighting on a lat-long grid of normals."""
    occ_dirs: np.ndarray | None = None
    """(M, 3) remainder pixel directions for occlusion (set by `with_visibility`)."""
    occ_power: np.ndarray | None = None
    """(M, 3) their power L Omega."""
    occ_cell: np.ndarray | None = None
    """(M,) the visibility direction each belongs to."""

    @classmethod
    def from_latlong(cls, image: np.ndarray, conf: ForwardConf = ForwardConf()) -> "Environment":
        """Prepare a lat-long radiance map (H, W, 3), H a multiple of the conf's heights."""
        image = np.maximum(np.asarray(image, dtype=np.float64)[..., :3], 0.0)
        h0 = image.shape[0]
        hl = min(conf.lights_height, h0)
        mid = basis.downsample_latlong(image, hl, 2 * hl) if hl < h0 else image.copy()
        om = basis.latlong_solid_angles(hl, 2 * hl)
        power = mid * om[..., None]
        lum = power.mean(axis=-1).ravel()
        order = np.argsort(lum)[::-1][: conf.max_lights]
        order = order[lum[order] >= conf.light_fraction * max(lum.sum(), 1e-300)]
        dirs = basis.latlong_directions(hl, 2 * hl).reshape(-1, 3)
        light_dirs = dirs[order]
        light_power = power.reshape(-1, 3)[order]
        rem = mid.reshape(-1, 3).copy()
        rem[order] = 0.0
        rem = rem.reshape(mid.shape)
        rh = min(conf.remainder_height, hl)
        remainder = basis.downsample_latlong(rem, rh, 2 * rh) if rh < hl else rem
        sh_ = min(conf.irradiance_source_height, hl)
        irr_src = basis.downsample_latlong(rem, sh_, 2 * sh_) if sh_ < hl else rem
        src_dirs = np.concatenate([basis.latlong_directions(sh_, 2 * sh_).reshape(-1, 3), light_dirs])
        src_power = np.concatenate([(irr_src * basis.latlong_solid_angles(sh_, 2 * sh_)[..., None]).reshape(-1, 3),
                                    light_power])
        gh = conf.irradiance_height
        normals = basis.latlong_directions(gh, 2 * gh).reshape(-1, 3)
        table = np.empty((len(normals), 3))
        # float32 products (half the time); every term is non-negative, so the sum keeps ~1e-6 relative.
        nf, df, pf = normals.astype(np.float32), src_dirs.T.astype(np.float32), src_power.astype(np.float32)
        for s in range(0, len(normals), 2048):
            table[s:s + 2048] = np.maximum(nf[s:s + 2048] @ df, 0.0) @ pf
        return cls(light_dirs=light_dirs, light_power=light_power,
                   remainder=remainder.astype(np.float32),
                   irradiance_table=table.reshape(gh, 2 * gh, 3).astype(np.float32))

    def with_visibility(self, vis: Visibility, height: int = 32) -> "Environment":
        """Assign each pixel of the remainder (at `height` rows) to its nearest visibility direction.

        An occluded sample then loses sum_j L_j Omega_j max(0, n.w_j) over the pixels j of its
        occluded cells: exact for the pixelized remainder, per sample O(pixels).
        """
        rem = downsample_if_larger(self.remainder, height)
        dirs = basis.latlong_directions(rem.shape[0], rem.shape[1]).reshape(-1, 3)
        power = (rem * basis.latlong_solid_angles(rem.shape[0], rem.shape[1])[..., None]).reshape(-1, 3)
        keep = power.max(axis=1) > 0
        return dataclasses.replace(self, occ_dirs=dirs[keep], occ_power=power[keep],
                                   occ_cell=vis.nearest(dirs[keep]))

    def irradiance(self, normals: np.ndarray, vis: Visibility | None = None,
                   rows: np.ndarray | None = None) -> np.ndarray:
        """E(n) (N, 3) for unit normals (N, 3); with `vis`, occluded light is removed
        (`rows` index vis.bits, default 0..N-1; call `with_visibility` first)."""
        e = basis.latlong_lookup(self.irradiance_table, normals).astype(np.float64)
        if vis is None:
            return e
        if self.occ_dirs is None:
            raise ValueError("Environment.with_visibility(vis) must be called before an occluded irradiance")
        rows = np.arange(len(normals)) if rows is None else rows
        occ = vis.occluded_matrix(rows, normals)
        any_occ = occ.any(axis=1)
        if any_occ.any():
            idx = np.nonzero(any_occ)[0]
            for s in range(0, len(idx), 2048):
                sub = idx[s:s + 2048]
                cos = np.maximum(normals[sub] @ self.occ_dirs.T, 0.0) * occ[sub][:, self.occ_cell]
                e[sub] -= cos @ self.occ_power
            if len(self.light_dirs):
                li = vis.nearest(self.light_dirs)
                occ_l = 1 - vis.visible(rows[idx][:, None], li[None, :], normals[idx][:, None, :])
                e[idx] -= (np.maximum(normals[idx] @ self.light_dirs.T, 0.0) * occ_l) @ self.light_power
        return np.maximum(e, 0.0)


def downsample_if_larger(image: np.ndarray, height: int) -> np.ndarray:
    """The lat-long map at `height` rows if it has more (integer factor), else unchanged."""
    return basis.downsample_latlong(image, height, 2 * height) if image.shape[0] > height else image


def lobe_nodes(conf: ForwardConf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed quadrature of D(h) cos(theta_h) d omega_h: (u (K,), phi (K,), weight (K,)), weights sum to 1.

    u = tan^2(theta_h)/alpha^2 at Gauss-Laguerre nodes (numpy.polynomial.laguerre),
    phi uniform and offset by half a step per radial ring to spread the nodes.
    """
    u, w = np.polynomial.laguerre.laggauss(conf.lobe_radial)
    na = conf.lobe_azimuth
    phi = 2 * math.pi * (np.arange(na)[None, :] + 0.5 * (np.arange(conf.lobe_radial)[:, None] % 2) + 0.5) / na
    uu = np.repeat(u[:, None], na, axis=1)
    ww = np.repeat(w[:, None], na, axis=1) / na
    return uu.ravel(), phi.ravel(), ww.ravel()


@dataclass(frozen=True)
class FresnelBasis:
    """Low-rank separation F(c, mu) = F(1, mu) sum_q phi_q(c) psi_q(mu), so that S for
    any ior is a fixed combination of R precomputed integrals (the ior search then
    costs O(N R), not a new quadrature). The SVD of F/F0 on a 513 x 300 (c, log mu)
    grid, mu in [1.02, 4]; rank 8 is exact to 5e-5 relative (tests/test_inverse_forward.py)."""

    c_grid: np.ndarray
    phi: np.ndarray
    """(R, len(c_grid))."""
    log_mu: np.ndarray
    psi: np.ndarray
    """(R, len(log_mu))."""

    @classmethod
    def build(cls, rank: int = 8) -> "FresnelBasis":
        c = np.linspace(0.0, 1.0, 513)
        mu = np.geomspace(1.02, 4.0, 300)
        f = np.stack([basis.fresnel_dielectric(c, m) / basis.fresnel_dielectric(1.0, m) for m in mu], axis=1)
        u, sv, vt = np.linalg.svd(f, full_matrices=False)
        return cls(c, (u[:, :rank] * sv[:rank]).T.copy(), np.log(mu), vt[:rank].copy())

    def phi_at(self, cos: np.ndarray) -> np.ndarray:
        """(R, ...) float32 phi_q at cosines `cos` in [0, 1] (linear interpolation on the uniform grid;
        float32 halves the memory traffic of the millions of lobe nodes, 1e-7 against the basis's 5e-5)."""
        x = np.clip(cos, 0.0, 1.0) * (len(self.c_grid) - 1)
        i0 = np.minimum(x.astype(np.int64), len(self.c_grid) - 2)
        f = (x - i0).astype(np.float32)[None]
        phi = self._phi32()
        lo = phi[:, i0]
        return lo + (phi[:, i0 + 1] - lo) * f

    def _phi32(self) -> np.ndarray:
        cached = getattr(self, "_phi32_cache", None)
        if cached is None:
            cached = self.phi.astype(np.float32)
            object.__setattr__(self, "_phi32_cache", cached)
        return cached

    def psi_at(self, ior: float) -> np.ndarray:
        """(R,) F(1, mu) psi_q(mu)."""
        lm = math.log(ior)
        if not self.log_mu[0] <= lm <= self.log_mu[-1]:
            raise ValueError(f"ior {ior} outside the tabulated range [1.02, 4]")
        f0 = float(basis.fresnel_dielectric(np.array(1.0), ior))
        return f0 * np.array([np.interp(lm, self.log_mu, p) for p in self.psi])


_FRESNEL: list[FresnelBasis] = []


def fresnel_basis() -> FresnelBasis:
    if not _FRESNEL:
        _FRESNEL.append(FresnelBasis.build())
    return _FRESNEL[0]


@dataclass
class SpecularTerms:
    """S(n, wo; alpha, ior) for a fixed alpha and any ior: S = sum_q psi_q(ior) parts[q]."""

    alpha: float
    parts: np.ndarray
    """(R, N, 3) integrals of phi_q(wo.h) against the lobe (see FresnelBasis)."""

    def evaluate(self, ior: float) -> np.ndarray:
        """S (N, 3) for the given relative index."""
        return np.tensordot(fresnel_basis().psi_at(ior), self.parts, axes=1)

    def derivative_ior(self, ior: float, step: float = 1e-4) -> np.ndarray:
        """dS/d(ior) (N, 3) by central differences of the (smooth) Fresnel basis."""
        return (self.evaluate(ior + step) - self.evaluate(ior - step)) / (2 * step)


def _lookup(image: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Bilinear lat-long lookup, as pipeline.reflect.latlong.latlong_lookup, on flat
    indices (one gather per corner), for the millions of lobe nodes."""
    h, w = image.shape[:2]
    flat = image.reshape(h * w, -1)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    row = np.clip(np.arccos(np.clip(z, -1.0, 1.0)) * (h / math.pi) - 0.5, 0.0, h - 1.0)
    col = np.arctan2(y, x) * (w / (2 * math.pi)) - 0.5
    r0 = np.minimum(row.astype(np.int64), h - 1)
    r1 = np.minimum(r0 + 1, h - 1)
    # Blend in the map's precision (float32 for the remainder): the gathers dominate the cost.
    fr = (row - r0).astype(flat.dtype)[..., None]
    c0f = np.floor(col)
    fc = (col - c0f).astype(flat.dtype)[..., None]
    c0 = np.mod(c0f.astype(np.int64), w)
    c1 = np.mod(c0 + 1, w)
    a0, a1 = r0 * w, r1 * w
    top = flat[a0 + c0]
    top += (flat[a0 + c1] - top) * fc
    bottom = flat[a1 + c0]
    bottom += (flat[a1 + c1] - bottom) * fc
    return top + (bottom - top) * fr


def _accumulate(cos_dh: np.ndarray, weight: np.ndarray, radiance: np.ndarray) -> np.ndarray:
    """(R, N, 3): sum_k phi_q(cos_dh) weight radiance over the node axis."""
    phi = fresnel_basis().phi_at(cos_dh) * weight.astype(np.float32)[None]  # (R, N, K)
    return np.matmul(phi.transpose(1, 0, 2), radiance).transpose(1, 0, 2)


def lobe_directions(normals: np.ndarray, wo: np.ndarray, alpha: float, conf: ForwardConf
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lobe-node incident directions and weights without Fresnel.

    Returns wi (N, K, 3), cos_dh = wo.h (N, K), weight (N, K) = w_k G1(n.wi) G1(n.wo) (wo.h)/(n.wo n.h),
    zero where wi is below the horizon.
    """
    u, phi, w = lobe_nodes(conf)
    t, b = basis.tangent_frames(normals)
    tan_h = alpha * np.sqrt(u)
    cos_h = 1.0 / np.sqrt(1.0 + tan_h * tan_h)
    sin_h = tan_h * cos_h
    hl = np.stack([sin_h * np.cos(phi), sin_h * np.sin(phi), cos_h], axis=-1)  # (K, 3) local
    h = t[:, None, :] * hl[None, :, 0:1] + b[:, None, :] * hl[None, :, 1:2] + normals[:, None, :] * hl[None, :, 2:3]
    cos_dh = np.einsum("nkc,nc->nk", h, wo)
    wi = 2.0 * cos_dh[..., None] * h - wo[:, None, :]
    cos_i = np.einsum("nkc,nc->nk", wi, normals)
    cos_o = np.sum(normals * wo, axis=-1)
    g = basis.smith_g1_beckmann(cos_i, alpha) * basis.smith_g1_beckmann(cos_o, alpha)[:, None]
    weight = np.where((cos_i > 0) & (cos_dh > 0), w[None, :] * g * cos_dh / (np.maximum(cos_o, 1e-6)[:, None] * cos_h[None, :]), 0.0)
    return wi, cos_dh, weight


def specular_terms(env: Environment, normals: np.ndarray, wo: np.ndarray, alpha: float,
                   conf: ForwardConf = ForwardConf(), vis: Visibility | None = None,
                   rows: np.ndarray | None = None, chunk: int = 16384) -> SpecularTerms:
    """SpecularTerms for samples (normals, wo: (N, 3)) under `env`, in chunks of `chunk` samples."""
    normals = np.asarray(normals, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    n = len(normals)
    rows = np.arange(n) if rows is None else rows
    parts = np.empty((fresnel_basis().phi.shape[0], n, 3))
    rem = env.remainder
    for s in range(0, n, chunk):
        sl = slice(s, min(n, s + chunk))
        nn, vv, rr = normals[sl], wo[sl], rows[sl]
        wi, cos_dh, weight = lobe_directions(nn, vv, alpha, conf)
        if vis is not None:
            weight = weight * vis.visible(rr[:, None], vis.nearest(wi), nn[:, None, :])
        radiance = _lookup(rem, wi)
        acc = _accumulate(cos_dh, weight, radiance)
        if len(env.light_dirs):
            lw = env.light_dirs
            cos_i = nn @ lw.T  # (n, P)
            h = lw[None, :, :] + vv[:, None, :]
            h /= np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
            cos_h = np.einsum("npc,nc->np", h, nn)
            cos_dhl = np.einsum("npc,pc->np", h, lw)
            cos_o = np.sum(nn * vv, axis=-1)
            # f_s cos_i without Fresnel: D G / (4 n.wo), times the light's power below.
            wl = (basis.beckmann_d(cos_h, alpha) * basis.smith_g1_beckmann(cos_i, alpha)
                  * basis.smith_g1_beckmann(cos_o, alpha)[:, None] / (4.0 * np.maximum(cos_o, 1e-6)[:, None]))
            wl = np.where((cos_i > 0) & (cos_o[:, None] > 0), wl, 0.0)
            if vis is not None:
                wl = wl * vis.visible(rr[:, None], vis.nearest(lw)[None, :], nn[:, None, :])
            phi = fresnel_basis().phi_at(cos_dhl) * wl[None]
            acc += phi @ env.light_power
        parts[:, sl] = acc
    return SpecularTerms(alpha, parts)


def render(env: Environment, normals: np.ndarray, wo: np.ndarray, kd: np.ndarray, ks: np.ndarray,
           roughness: float, ior: float, conf: ForwardConf = ForwardConf(),
           vis: Visibility | None = None, chunk: int = 65536) -> np.ndarray:
    """Radiance B (N, 3) of lambert+beckmann under known lighting.

    kd: (3,) or (N, 3) albedo (per-sample for textured objects); ks: (3,). With `vis`
    call env.with_visibility(vis) first. Evaluated in chunks of `chunk` samples.
    """
    n = len(normals)
    kd = np.broadcast_to(np.asarray(kd, dtype=np.float64), (n, 3))
    ks = np.asarray(ks, dtype=np.float64)
    out = np.empty((n, 3))
    for s in range(0, n, chunk):
        rows = np.arange(s, min(n, s + chunk))
        e = env.irradiance(normals[rows], vis, rows)
        out[rows] = kd[rows] / math.pi * e
        if np.any(ks > 0):
            st = specular_terms(env, normals[rows], wo[rows], roughness, conf, vis, rows)
            out[rows] += ks * st.evaluate(ior)
    return out
