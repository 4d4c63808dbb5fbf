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
one *recover*; rendering under a sun needs the exact integral: SH to order 2 leaves
several per cent per normal, bench/README.md "estimate" measures both.)

The specular term integrates the remainder in angular space with a deterministic
quadrature of the Beckmann lobe: in xi = 1 - exp(-u), u = tan^2(theta_h) / alpha^2, the
density of D(h) cos(theta_h) d omega_h is uniform, and along each of the uniform azimuths
the lobe is visible (n.wi > 0) exactly for tan(theta_h) below a closed-form bound; so the
radial nodes are Gauss-Legendre on [0, xi_max(azimuth)], which integrates the horizon cut
exactly (fixed nodes in u across it lose accuracy at large alpha: bench/README.md,
"estimate", measures it against brute force). The estimator of S is
F G (wo.h) / (n.wo n.h) L(wi) per node, weighted by the node's share of the lobe (Walter
et al. 2007, eq. 38-40, with the sampling made deterministic).

Each node stands for a cell of incident directions, not a point: its solid angle is
d omega_i = 4 (wo.h) d omega_h with d omega_h = alpha^2 cos^3(theta_h) / 2 du dphi. A
point lookup would alias the map's detail finer than the cells (the node pattern scales
with alpha, so S(alpha) becomes a staircase and the roughness derivative noise:
bench/README.md, "estimate", measures it against brute force). So every
node looks the remainder up in a mip pyramid of it (solid-angle box averages, halving the
rows per level) at the level whose pixel covers 1 / `lobe_footprint_pixels` of the node's
cell, blending the two nearest levels (filtered importance sampling: Krivanek & Colbert
2008, "Real-time shading with filtered importance sampling", EGSR; here deterministic).

Visibility (samples.npz `visibility` over `vis_dirs`): a direction is occluded when
its nearest visibility direction is; occluded point lights and lobe nodes contribute
nothing of the distant map, and the irradiance loses the remainder power of every
occluded visibility cell (power-weighted cell centroid, clamped cosine).

Near field (samples.npz near_*, `NearField`): an occluded direction is not dark. It sees
a card, a support or the object itself, and that surface's radiance towards the sample
(measured by the photos for context, the fit's own for the object) replaces the distant
map over the direction's cell: in the irradiance as L max(0, n.w) 4 pi / D per occluded
cell, in the lobe as the radiance every occluded node reads. The distant map's SH stay
the lighting to recover; the near field is part of the scene, not of the lighting.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from . import basis


@dataclass(frozen=True)
class ForwardConf:
    """Resolution of the forward model (bench/estimate.py measures time against error)."""

    lobe_radial: int = 6
    """Gauss-Legendre nodes in the visible part of xi = 1 - exp(-tan^2(theta_h)/alpha^2) per azimuth."""
    lobe_azimuth: int = 8
    """Uniform azimuth nodes per radial node (lobe nodes = radial x azimuth)."""
    lights_height: int = 128
    """Rows of the map from which point lights are taken (pixel 180/rows degrees)."""
    max_lights: int = 48
    """At most this many brightest pixels become point lights."""
    light_fraction: float = 2e-3
    """A pixel becomes a point light when it holds at least this fraction of the total power."""
    remainder_height: int = 256
    """Rows of the finest level of the remainder map looked up by the lobe nodes (capped by the map's)."""
    lobe_footprint_pixels: float | None = 2.0
    """Pixels of the looked-up pyramid level per lobe node's cell (None: point lookups in the
    finest level, no prefiltering). Bilinear interpolation averages over about two pixels."""
    irradiance_height: int = 128
    """Rows of the normal grid on which E(n) is tabulated."""
    irradiance_source_height: int = 64
    """Rows of the remainder map summed (directly, per pixel) into the irradiance table."""
    threads: int = 2
    """Threads over which specular_terms spreads its samples (numpy releases the GIL in its
    loops; this machine has 2 cores); 1: the calling thread alone."""


def latlong_fractions(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 (theta / pi in [0, 1], phi / 2 pi in (-1/2, 1/2]), each (...,), of unit
    directions (..., 3): the lat-long position that MapPyramid and Visibility look up.
    float32 angles are good to 1e-7 rad, far below any level's pixel, at half the time of float64."""
    d32 = np.asarray(dirs, dtype=np.float32)
    theta = np.arccos(np.clip(d32[..., 2], -1.0, 1.0)) * np.float32(1.0 / math.pi)
    phi = np.arctan2(d32[..., 1], d32[..., 0]) * np.float32(1.0 / (2 * math.pi))
    return theta, phi


CELL_HEIGHT = 32
"""Rows of the lat-long grid over which visibility cells are integrated (Environment.with_visibility)."""

_CELLS: dict = {}


def _cell_pixels(vis: "Visibility") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixel directions (M, 3) and solid angles (M,) of the CELL_HEIGHT-row grid grouped by
    nearest visibility direction, and each direction's first and last pixel (D,), (D,)."""
    key = vis.dirs.tobytes()
    if key not in _CELLS:
        dirs = basis.latlong_directions(CELL_HEIGHT, 2 * CELL_HEIGHT).reshape(-1, 3)
        om = basis.latlong_solid_angles(CELL_HEIGHT, 2 * CELL_HEIGHT).ravel()
        cell = vis.nearest(dirs)
        order = np.argsort(cell, kind="stable")
        bounds = np.searchsorted(cell[order], np.arange(len(vis.dirs) + 1))
        _CELLS[key] = (dirs[order], om[order], bounds[:-1], bounds[1:])
    return _CELLS[key]


@dataclass(frozen=True)
class NearField:
    """The radiance that each sample's occluded visibility directions receive from the surface
    they hit (gather's near_* keys, core.nearfield): one entry per (sample, direction),
    grouped by sample. Context entries hold the radiance the photos measured there; object
    entries (concave parts) hold the object's own radiance towards the sample, 0 until
    `with_object_radiance` fills it from a fit (one bounce).

    In the forward model a visibility direction that is occluded receives its entry's
    radiance over its whole cell (the cell a direction stands for, 4 pi / D sr, and the
    cells the lobe nodes and point lights fall into by `Visibility.nearest`), instead of
    nothing. So the near field is known per sample before any fit (precomputed transfer,
    as in PRT): its irradiance (`irradiance`) is computed once, and the lobe reads it as
    one dense (samples x directions) gather per chunk."""

    ptr: np.ndarray
    """(N + 1,) int64: the entries of sample i are ptr[i]:ptr[i+1]."""
    dirs: np.ndarray
    """(K,) int64 visibility direction of each entry."""
    radiance: np.ndarray
    """(K, 3) float32 radiance towards the sample, photo units."""
    on_object: np.ndarray
    """(K,) bool: the entry's direction hits the object itself."""
    obj_position: np.ndarray
    """(K_o, 3) the object hits (on_object order): positions,"""
    obj_normal: np.ndarray
    """(K_o, 3) their shading normals,"""
    obj_bits: np.ndarray
    """(K_o, ceil(D/8)) uint8 and their own visibility over the same directions."""
    obj_sample: np.ndarray
    """(K_o,) int64 the sample row each object hit belongs to (view direction = -dir)."""

    @classmethod
    def build(cls, ptr, dirs, radiance, on_object, obj_position, obj_normal, obj_bits) -> "NearField":
        ptr = np.asarray(ptr, np.int64)
        on_object = np.asarray(on_object, bool)
        rad = np.nan_to_num(np.asarray(radiance, np.float32), nan=0.0)
        rad[on_object] = 0.0
        sample = np.repeat(np.arange(len(ptr) - 1), np.diff(ptr))
        return cls(ptr, np.asarray(dirs, np.int64), rad, on_object, np.asarray(obj_position, np.float64),
                   np.asarray(obj_normal, np.float64), np.asarray(obj_bits, np.uint8), sample[on_object])

    def __len__(self) -> int:
        return len(self.ptr) - 1

    def entry_rows(self) -> np.ndarray:
        """(K,) int64 the sample row of each entry."""
        return np.repeat(np.arange(len(self)), np.diff(self.ptr))

    def subset(self, index: np.ndarray) -> "NearField":
        index = np.asarray(index, np.int64)
        counts = self.ptr[index + 1] - self.ptr[index]
        ptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        # Entry positions of the kept samples, in their new order.
        take = np.repeat(self.ptr[index] - ptr[:-1], counts) + np.arange(ptr[-1])
        obj_index = np.cumsum(self.on_object) - 1  # entry -> its row in the obj_* arrays
        on = self.on_object[take]
        ot = obj_index[take[on]]
        new_rows = np.repeat(np.arange(len(index)), counts)
        return NearField(ptr, self.dirs[take], self.radiance[take], on, self.obj_position[ot],
                         self.obj_normal[ot], self.obj_bits[ot], new_rows[on])

    def dense(self, rows: np.ndarray, count: int) -> np.ndarray:
        """(len(rows), count, 3) float32: each row's entries at their directions, 0 elsewhere."""
        rows = np.asarray(rows, np.int64)
        out = np.zeros((len(rows), count, 3), np.float32)
        counts = self.ptr[rows + 1] - self.ptr[rows]
        take = np.repeat(self.ptr[rows] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) \
            + np.arange(int(counts.sum()))
        out[np.repeat(np.arange(len(rows)), counts), self.dirs[take]] = self.radiance[take]
        return out

    def entry_index(self, rows: np.ndarray, count: int) -> np.ndarray:
        """(len(rows), count) int64: the entry of each row at each direction, K (the zero row of
        `radiance_or_zero`) where it has none."""
        rows = np.asarray(rows, np.int64)
        out = np.full((len(rows), count), len(self.dirs), np.int64)
        counts = self.ptr[rows + 1] - self.ptr[rows]
        take = np.repeat(self.ptr[rows] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) \
            + np.arange(int(counts.sum()))
        out[np.repeat(np.arange(len(rows)), counts), self.dirs[take]] = take
        return out

    @functools.cached_property
    def radiance_or_zero(self) -> np.ndarray:
        """(K + 1, 3) float32: `radiance` and a zero row for the directions with no entry."""
        return np.concatenate([self.radiance, np.zeros((1, 3), np.float32)])

    def irradiance(self, normals: np.ndarray, vis: "Visibility", rows: np.ndarray | None = None,
                   bits: np.ndarray | None = None) -> np.ndarray:
        """(len(rows), 3) sum over a sample's entries of L_c sum_j Omega_j max(0, n.w_j), j the
        pixels of a `CELL_HEIGHT`-row lat-long grid whose nearest visibility direction is the
        entry's c: the same cells, at the same resolution, whose distant light
        `Environment.irradiance` removes (with_visibility's default), so that a near field
        equal to the map gives back the unoccluded irradiance. With `bits` (the rows' packed
        visibility, when it is not the one the near field was traced from: a re-render's pixel
        borrowing a nearby sample's near field), entries whose direction is open count nothing."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows, np.int64)
        counts = self.ptr[rows + 1] - self.ptr[rows]
        take = np.repeat(self.ptr[rows] - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) \
            + np.arange(int(counts.sum()))
        which = np.repeat(np.arange(len(rows)), counts)
        cell = self.dirs[take]
        pdirs, pom, first, last = _cell_pixels(vis)
        weight = np.zeros(len(take))
        order = np.argsort(cell, kind="stable")
        bounds = np.searchsorted(cell[order], np.arange(len(first) + 1))
        for c in range(len(first)):
            e = order[bounds[c]:bounds[c + 1]]
            if len(e) and last[c] > first[c]:
                a, b = first[c], last[c]
                weight[e] = np.maximum(normals[which[e]] @ pdirs[a:b].T, 0.0) @ pom[a:b]
        if bits is not None:
            d = self.dirs[take]
            weight *= ((bits[which, d >> 3] >> (7 - (d & 7))) & 1) == 0
        out = np.zeros((len(rows), 3))
        np.add.at(out, which, self.radiance[take] * weight[:, None])
        return out

    def with_object_radiance(self, values: np.ndarray) -> "NearField":
        """The same near field with the object entries' radiance (K_o, 3) set to `values`."""
        rad = self.radiance.copy()
        rad[self.on_object] = np.asarray(values, np.float32)
        return dataclasses.replace(self, radiance=rad)

    @property
    def has_object(self) -> bool:
        return bool(self.on_object.any())


@dataclass(frozen=True)
class Visibility:
    """Per-sample visibility bits over a set of directions (samples.npz schema), and the
    near field the occluded ones receive (None: they receive nothing)."""

    dirs: np.ndarray
    """(D, 3) unit directions."""
    bits: np.ndarray
    """(N, ceil(D/8)) uint8, np.packbits over D: 1 = unoccluded."""
    table: np.ndarray
    """(h, 2h) int: index of the nearest of `dirs` for each lat-long cell, for fast lookup."""
    near: NearField | None = None
    """What the occluded directions see (gather's near field), or None."""

    @classmethod
    def build(cls, dirs: np.ndarray, bits: np.ndarray, table_height: int = 64,
              near: NearField | None = None) -> "Visibility":
        dirs = np.asarray(dirs, dtype=np.float64)
        grid = basis.latlong_directions(table_height, 2 * table_height).reshape(-1, 3)
        nearest = np.empty(len(grid), dtype=np.int32)
        for s in range(0, len(grid), 4096):
            nearest[s:s + 4096] = np.argmax(grid[s:s + 4096] @ dirs.T, axis=1)
        return cls(dirs=dirs, bits=np.asarray(bits, dtype=np.uint8),
                   table=nearest.reshape(table_height, 2 * table_height), near=near)

    def subset(self, index: np.ndarray) -> "Visibility":
        return Visibility(self.dirs, self.bits[index], self.table,
                          None if self.near is None else self.near.subset(index))

    def without_near(self) -> "Visibility":
        """The same visibility, its occluded directions receiving nothing (the distant-only model)."""
        return dataclasses.replace(self, near=None)

    def near_irradiance(self, normals: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray | None:
        """(N, 3) irradiance of the near field at the samples' normals, None without one."""
        if self.near is None:
            return None
        rows = np.arange(len(normals)) if rows is None else rows
        return self.near.irradiance(normals, self, rows, self.bits[rows])

    def nearest(self, dirs: np.ndarray, fractions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(...,) index of the visibility direction nearest each of `dirs` (..., 3) (table
        resolution); `fractions`: their `latlong_fractions`, if already computed."""
        h, w = self.table.shape
        theta, phi = latlong_fractions(dirs) if fractions is None else fractions
        r = np.minimum((theta * np.float32(h)).astype(np.int64), h - 1)
        c = np.mod(np.floor(phi * np.float32(w)).astype(np.int64), w)
        return self.table[r, c]

    def visible(self, rows: np.ndarray, dir_index: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Bit of sample `rows` (broadcast against `dir_index`) for visibility direction `dir_index`.

        With `normals` (broadcastable to dir_index's shape + (3,)), a visibility direction
        below the sample's tangent plane counts as open: its bit records the surface itself,
        which says nothing about the query directions above the horizon that share its cell
        (the nearest-direction rule otherwise darkens every sample's horizon band;
        bench/README.md, "estimate", compares both against Mitsuba's renders).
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
class MapPyramid:
    """Mip levels of a lat-long map, level j at h0 / 2^j rows (down to 4), each a
    solid-angle box average of the previous one (power-preserving), flattened into one
    array so that every node of every level is one gather per corner."""

    flat: np.ndarray
    """(sum_j h_j 2 h_j, C) float32, the levels one after another."""
    offsets: np.ndarray
    """(J,) int64: index of each level's first pixel in `flat`."""
    heights: np.ndarray
    """(J,) int64: rows of each level."""

    @classmethod
    def build(cls, image: np.ndarray, min_height: int = 4) -> "MapPyramid":
        levels = [np.asarray(image, dtype=np.float64)]
        while levels[-1].shape[0] % 2 == 0 and levels[-1].shape[0] // 2 >= min_height:
            h = levels[-1].shape[0] // 2
            levels.append(basis.downsample_latlong(levels[-1], h, 2 * h))
        heights = np.array([lv.shape[0] for lv in levels], dtype=np.int64)
        sizes = 2 * heights * heights
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        flat = np.concatenate([lv.reshape(-1, lv.shape[-1]) for lv in levels]).astype(np.float32)
        return cls(flat, offsets, heights)

    def level_for(self, solid_angle: np.ndarray, pixels: float) -> np.ndarray:
        """Continuous level whose (equatorial, square) pixel (pi / h_j)^2 is `solid_angle` / `pixels`."""
        pix0 = (math.pi / self.heights[0]) ** 2
        lev = 0.5 * np.log2(np.maximum(solid_angle / (pixels * pix0), 1e-30))
        return np.clip(lev, 0.0, len(self.heights) - 1.0)

    def lookup(self, dirs: np.ndarray, level: np.ndarray | None = None,
               fractions: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Bilinear lookups (..., C) at directions (..., 3), blended linearly between the two
        levels around the continuous `level` (...,); None looks up level 0 only. `fractions`:
        the directions' `latlong_fractions`, if already computed."""
        idx, wts = self._taps(latlong_fractions(dirs) if fractions is None else fractions, level)
        # Channel by channel, a 1-D take of every tap and the weighted sum: faster than
        # gathering the (T, ..., C) rows of `flat` at once (bench/README.md, "estimate").
        return np.stack([(np.take(ch, idx) * wts).sum(axis=0) for ch in self._channels], axis=-1)

    @functools.cached_property
    def _channels(self) -> np.ndarray:
        """(C, len(flat)) float32: `flat` channel-major, for `lookup`'s gathers."""
        return np.ascontiguousarray(self.flat.T)

    def tap_matrix(self, dirs: np.ndarray, level: np.ndarray | None, weight: np.ndarray):
        """Sparse (N, len(flat)) matrix T with sum_k weight[n, k] lookup(dirs[n, k]) = T[n] @ flat,
        for dirs (N, K, 3): the same taps as `lookup`."""
        from scipy.sparse import csr_matrix

        idx, wts = self._taps(latlong_fractions(dirs), level)
        n = dirs.shape[0]
        # Every row holds the same number of taps: build the CSR arrays directly (taps of one
        # pixel repeated, unsorted, which sparse products and toarray sum), faster than from
        # (row, column) pairs, whose conversion sorts and merges them (bench/README.md, "estimate").
        vals = (wts * weight[None].astype(wts.dtype)).astype(np.float64).transpose(1, 0, 2).reshape(n, -1)
        cols = idx.transpose(1, 0, 2).reshape(n, -1)
        return csr_matrix((vals.ravel(), cols.ravel(), np.arange(0, vals.size + 1, max(vals.shape[1], 1))),
                          shape=(n, len(self.flat)))

    @functools.cached_property
    def expansion(self):
        """Sparse (sum_j pixels_j, pixels_0): level-j pixel = solid-angle mean of its block of level-0
        pixels; `tap_matrix` @ expansion maps level-0 pixels to the lookups (so a lighting basis
        and this forward model agree, lighting_fit._specular_design)."""
        from scipy.sparse import csr_matrix

        h0 = int(self.heights[0])
        r, c = np.divmod(np.arange(2 * h0 * h0), 2 * h0)
        om = -np.diff(np.cos(np.pi * np.arange(h0 + 1) / h0))  # per-row solid angle per unit azimuth
        rows, cols, vals = [], [], []
        for j, (off, h) in enumerate(zip(self.offsets, self.heights)):
            block = om.reshape(int(h), -1).sum(axis=1)  # rows of level j hold 2^j rows of level 0
            rows.append(off + (r >> j) * 2 * h + (c >> j))
            cols.append(np.arange(len(r)))
            vals.append(om[r] / (block[r >> j] * 2 ** j))
        return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(len(self.flat), len(r)))

    def _taps(self, fractions: tuple[np.ndarray, np.ndarray],
              level: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Indices into `flat` and weights, (T, ...) each: 4 bilinear taps on one level, or 8 on two."""
        theta, phi = fractions
        if level is None:
            return self._bilinear(theta, phi, np.zeros(theta.shape, np.int64))
        lo = np.minimum(level.astype(np.int64), len(self.heights) - 1)
        hi = np.minimum(lo + 1, len(self.heights) - 1)
        t = (level - lo).astype(self.flat.dtype)
        i0, w0 = self._bilinear(theta, phi, lo)
        i1, w1 = self._bilinear(theta, phi, hi)
        return np.concatenate([i0, i1]), np.concatenate([w0 * (1 - t), w1 * t])

    def _bilinear(self, theta: np.ndarray, phi: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # As core.reflect.latlong.latlong_lookup, per node on its level's grid.
        h = self.heights[level]
        w = 2 * h
        hf = h.astype(np.float32)
        # float32 coordinates and weights (the map's precision); integer indices in int64.
        row = np.clip(theta * hf - np.float32(0.5), np.float32(0.0), hf - np.float32(1.0))
        col = phi * (2 * hf) - np.float32(0.5)
        r0 = np.minimum(row.astype(np.int64), h - 1)
        r1 = np.minimum(r0 + 1, h - 1)
        fr = row - r0.astype(np.float32)
        c0f = np.floor(col)
        fc = col - c0f
        c0 = np.mod(c0f.astype(np.int64), w)
        c1 = np.mod(c0 + 1, w)
        off = self.offsets[level]
        a0, a1 = off + r0 * w, off + r1 * w
        idx = np.stack([a0 + c0, a0 + c1, a1 + c0, a1 + c1])
        wts = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
        return idx, wts


@dataclass(frozen=True)
class Environment:
    """Known distant lighting, prepared for the forward model (see module docstring)."""

    light_dirs: np.ndarray
    """(P, 3) directions of the point lights."""
    light_power: np.ndarray
    """(P, 3) their power, radiance x solid angle."""
    remainder: np.ndarray
    """(h, 2h, 3) radiance of the map without the point lights (the pyramid's finest level)."""
    pyramid: "MapPyramid"
    """The remainder's mip levels, for the lobe nodes' prefiltered lookups."""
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
        hr = min(conf.remainder_height, h0)
        hl = min(conf.lights_height, hr)
        hl = hl if hr % hl == 0 else hr
        fine = basis.downsample_latlong(image, hr, 2 * hr) if hr < h0 else image.copy()
        mid = basis.downsample_latlong(fine, hl, 2 * hl) if hl < hr else fine
        om = basis.latlong_solid_angles(hl, 2 * hl)
        power = mid * om[..., None]
        lum = power.mean(axis=-1).ravel()
        order = np.argsort(lum)[::-1][: conf.max_lights]
        order = order[lum[order] >= conf.light_fraction * max(lum.sum(), 1e-300)]
        dirs = basis.latlong_directions(hl, 2 * hl).reshape(-1, 3)
        light_dirs = dirs[order]
        light_power = power.reshape(-1, 3)[order]
        # Remove each light's pixel from the fine map: the block of fine pixels it averages
        # (downsampling is a solid-angle mean, so the block holds exactly the light's power).
        f = hr // hl
        rem = fine.reshape(hl, f, 2 * hl, f, 3).copy()
        r, c = np.divmod(order, 2 * hl)
        rem[r, :, c, :] = 0.0
        rem = rem.reshape(fine.shape)
        sh_ = min(conf.irradiance_source_height, hr)
        irr_src = basis.downsample_latlong(rem, sh_, 2 * sh_) if sh_ < hr else rem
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
        remainder = rem.astype(np.float32)
        return cls(light_dirs=light_dirs, light_power=light_power, remainder=remainder,
                   pyramid=MapPyramid.build(rem),
                   irradiance_table=table.reshape(gh, 2 * gh, 3).astype(np.float32))

    def with_visibility(self, vis: Visibility, height: int = CELL_HEIGHT) -> "Environment":
        """Assign each pixel of the remainder (at `height` rows) to its nearest visibility direction.

        An occluded sample then loses sum_j L_j Omega_j max(0, n.w_j) over the pixels j of its
        occluded cells: exact for the pixelized remainder, per sample O(pixels).
        """
        rem = downsample_if_larger(self.remainder, height)
        dirs = basis.latlong_directions(rem.shape[0], rem.shape[1]).reshape(-1, 3)
        power = (rem * basis.latlong_solid_angles(rem.shape[0], rem.shape[1])[..., None]).reshape(-1, 3)
        keep = power.max(axis=1) > 0
        cell = vis.nearest(dirs[keep])
        order = np.argsort(cell, kind="stable")  # grouped by cell, for `irradiance`
        return dataclasses.replace(self, occ_dirs=dirs[keep][order], occ_power=power[keep][order],
                                   occ_cell=cell[order])

    def irradiance(self, normals: np.ndarray, vis: Visibility | None = None,
                   rows: np.ndarray | None = None) -> np.ndarray:
        """E(n) (N, 3) for unit normals (N, 3); with `vis`, occluded light is removed
        (`rows` index vis.bits, default 0..N-1; call `with_visibility` first) and, when `vis`
        carries a near field, the light its occluded directions receive is added."""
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
            # Cell by cell (occ_dirs are grouped by cell): each occluded sample loses the light
            # of the directions in its occluded cells only, with no (samples x directions) mask.
            cells, first = np.unique(self.occ_cell, return_index=True)
            last = np.append(first[1:], len(self.occ_cell))
            for c, a, b in zip(cells, first, last):
                hit = idx[occ[idx, c] > 0]
                for s in range(0, len(hit), 65536):
                    sub = hit[s:s + 65536]
                    e[sub] -= np.maximum(normals[sub] @ self.occ_dirs[a:b].T, 0.0) @ self.occ_power[a:b]
            if len(self.light_dirs):
                li = vis.nearest(self.light_dirs)
                occ_l = 1 - vis.visible(rows[idx][:, None], li[None, :], normals[idx][:, None, :])
                e[idx] -= (np.maximum(normals[idx] @ self.light_dirs.T, 0.0) * occ_l) @ self.light_power
        e = np.maximum(e, 0.0)
        if vis.near is not None:
            e += vis.near_irradiance(normals, rows)
        return e


def downsample_if_larger(image: np.ndarray, height: int) -> np.ndarray:
    """The lat-long map at `height` rows if it has more (integer factor), else unchanged."""
    return basis.downsample_latlong(image, height, 2 * height) if image.shape[0] > height else image


def lobe_nodes(conf: ForwardConf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed quadrature of the unit square of (t, phi): (t (K,), phi (K,), weight (K,)), weights sum to 1.

    t in (0, 1) at Gauss-Legendre nodes (numpy.polynomial.legendre), mapped per sample and
    azimuth onto [0, xi_max] of xi = 1 - exp(-u) by `lobe_directions`; phi uniform and
    offset by half a step per radial ring to spread the nodes.
    """
    x, w = np.polynomial.legendre.leggauss(conf.lobe_radial)
    t, w = 0.5 * (x + 1.0), 0.5 * w
    na = conf.lobe_azimuth
    phi = 2 * math.pi * (np.arange(na)[None, :] + 0.5 * (np.arange(conf.lobe_radial)[:, None] % 2) + 0.5) / na
    tt = np.repeat(t[:, None], na, axis=1)
    ww = np.repeat(w[:, None], na, axis=1) / na
    return tt.ravel(), phi.ravel(), ww.ravel()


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


def _accumulate(cos_dh: np.ndarray, weight: np.ndarray, radiance: np.ndarray) -> np.ndarray:
    """(R, N, 3): sum_k phi_q(cos_dh) weight radiance over the node axis."""
    phi = fresnel_basis().phi_at(cos_dh) * weight.astype(np.float32)[None]  # (R, N, K)
    return np.matmul(phi.transpose(1, 0, 2), radiance).transpose(1, 0, 2)


def lobe_directions(normals: np.ndarray, wo: np.ndarray, alpha: float, conf: ForwardConf,
                    footprint: bool = False) -> tuple[np.ndarray, ...]:
    """Lobe-node incident directions and weights without Fresnel.

    Returns wi (N, K, 3) float32 (it only feeds lookups, see `latlong_fractions`), cos_dh =
    wo.h (N, K), weight (N, K) = w_k G1(n.wi) G1(n.wo) (wo.h)/(n.wo n.h), zero where wi is
    below the horizon; with `footprint`, also the solid angle (N, K) of incident directions
    each node's cell covers (module docstring).
    """
    tq, phi, w = lobe_nodes(conf)
    t, b = basis.tangent_frames(normals)
    cos_o = np.sum(normals * wo, axis=-1)
    # wo in the tangent frame, projected on each node's azimuth: a = wo.(cos phi t + sin phi b).
    cphi, sphi = np.cos(phi)[None], np.sin(phi)[None]
    a = np.einsum("nc,nc->n", wo, t)[:, None] * cphi + np.einsum("nc,nc->n", wo, b)[:, None] * sphi
    c = np.maximum(cos_o, 1e-6)[:, None]
    # n.wi = 2 (wo.h)(n.h) - n.wo > 0  <=>  tan(theta_h) < (a + sqrt(a^2 + c^2)) / c (which also
    # keeps wo.h > 0): the visible part of the lobe along each azimuth, integrated exactly in
    # xi = 1 - exp(-u), u = tan^2(theta_h) / alpha^2, whose density under D cos dw_h is uniform.
    tan_max = (a + np.sqrt(a * a + c * c)) / c
    xi_max = -np.expm1(-(tan_max / alpha) ** 2)
    xi = xi_max * tq[None]
    u = -np.log1p(-np.minimum(xi, 1.0 - 1e-16))
    tan_h = alpha * np.sqrt(u)
    cos_h = 1.0 / np.sqrt(1.0 + tan_h * tan_h)
    sin_h = tan_h * cos_h
    # In the frame (t, b, n): h = (sin_h cos phi, sin_h sin phi, cos_h), so wo.h = sin_h a + cos_h n.wo,
    # and wi = 2 (wo.h) h - wo has n.wi = 2 (wo.h) cos_h - n.wo.
    cos_dh = sin_h * a + cos_h * cos_o[:, None]
    two = 2.0 * cos_dh
    cos_i = two * cos_h - cos_o[:, None]
    ht, hb = (two * sin_h * cphi).astype(np.float32), (two * sin_h * sphi).astype(np.float32)
    hn = (two * cos_h).astype(np.float32)
    f32 = [x.astype(np.float32) for x in (t, b, normals, wo)]
    wi = np.stack([ht * f32[0][:, None, i] + hb * f32[1][:, None, i] + hn * f32[2][:, None, i] - f32[3][:, None, i]
                   for i in range(3)], axis=-1)
    g = basis.smith_g1_beckmann(cos_i, alpha) * basis.smith_g1_beckmann(cos_o, alpha)[:, None]
    wk = w[None, :] * xi_max
    weight = np.where((cos_i > 0) & (cos_dh > 0) & (cos_o[:, None] > 0), wk * g * cos_dh / (c * cos_h), 0.0)
    if not footprint:
        return wi, cos_dh, weight
    # dxi dphi = 2 pi wk, du = e^u dxi; d omega_i = 4 (wo.h) alpha^2 cos^3(theta_h) / 2 du dphi.
    cell = 4.0 * math.pi * alpha * alpha * cos_h ** 3 * np.exp(np.minimum(u, 700.0)) * wk
    return wi, cos_dh, weight, np.abs(cos_dh) * cell


def specular_terms(env: Environment, normals: np.ndarray, wo: np.ndarray, alpha: float,
                   conf: ForwardConf = ForwardConf(), vis: Visibility | None = None,
                   rows: np.ndarray | None = None, chunk: int = 16384) -> SpecularTerms:
    """SpecularTerms for samples (normals, wo: (N, 3)) under `env`, in chunks of at most
    `chunk` samples, spread over `conf.threads` threads."""
    normals = np.asarray(normals, dtype=np.float64)
    wo = np.asarray(wo, dtype=np.float64)
    n = len(normals)
    rows = np.arange(n) if rows is None else rows
    parts = np.empty((fresnel_basis().phi.shape[0], n, 3))

    def one(sl: slice) -> None:
        parts[:, sl] = _specular_chunk(env, normals[sl], wo[sl], rows[sl], alpha, conf, vis)

    threads = max(1, conf.threads)
    size = min(chunk, max(_MIN_THREAD_CHUNK, -(-n // threads)))
    slices = [slice(s, min(n, s + size)) for s in range(0, n, size)]
    if threads > 1 and len(slices) > 1:
        # numpy releases the GIL in its loops: the chunks run side by side on the cores.
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(threads, len(slices))) as pool:
            list(pool.map(one, slices))
    else:
        for sl in slices:
            one(sl)
    return SpecularTerms(alpha, parts)


_MIN_THREAD_CHUNK = 1024
"""Samples below which a chunk is not split further across threads (thread overhead)."""


def _specular_chunk(env: Environment, nn: np.ndarray, vv: np.ndarray, rr: np.ndarray, alpha: float,
                    conf: ForwardConf, vis: Visibility | None) -> np.ndarray:
    """(R, n, 3) SpecularTerms.parts of one chunk of samples (normals nn, views vv, sample rows rr)."""
    wi, cos_dh, weight, cell = lobe_directions(nn, vv, alpha, conf, footprint=True)
    frac = latlong_fractions(wi)
    near = None
    if vis is not None:
        cell_index = vis.nearest(wi, frac)
        bit = vis.visible(rr[:, None], cell_index, nn[:, None, :])
        if vis.near is not None:
            # An occluded node sees its cell's near-field radiance (NearField), not nothing.
            entry = np.take_along_axis(vis.near.entry_index(rr, len(vis.dirs)), cell_index, axis=1)
            near = vis.near.radiance_or_zero[np.where(bit > 0, len(vis.near.dirs), entry)]
        else:
            weight = weight * bit
    pixels = conf.lobe_footprint_pixels
    level = None if pixels is None else env.pyramid.level_for(cell, pixels)
    radiance = env.pyramid.lookup(wi, level, frac)
    if near is not None:
        radiance = np.where((bit > 0)[..., None], radiance, near)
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
    return acc


def object_radiance(env: Environment, vis: Visibility, kd: np.ndarray, ks: np.ndarray, roughness: float | None,
                    ior: float | None, conf: ForwardConf = ForwardConf()) -> np.ndarray:
    """(K_o, 3) the object's radiance at vis.near's object hits towards their samples (view
    -w of the entry's direction), lit by `env` through each hit's own visibility and no near
    field: one bounce of the object onto itself (NearField.with_object_radiance)."""
    near = vis.near
    if near is None or not near.has_object:
        return np.zeros((0, 3))
    wo = -vis.dirs[near.dirs[near.on_object]]
    own = Visibility(vis.dirs, near.obj_bits, vis.table)
    good = np.sum(near.obj_normal * wo, axis=1) > 1e-3
    out = np.zeros((len(wo), 3))
    if good.any():
        idx = np.nonzero(good)[0]
        sub = own.subset(idx)
        spec = roughness is not None and np.any(np.asarray(ks) > 0)
        out[idx] = render(env.with_visibility(sub), near.obj_normal[idx], wo[idx], kd,
                          ks if spec else np.zeros(3), roughness if spec else 0.5, ior if spec else 1.5, conf, sub)
    return out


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
