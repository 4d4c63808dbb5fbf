"""glTF 2.0's dielectric BRDF and its fit to CAPTURE.md's lambert+beckmann.

glTF's metallic-roughness model with metallic = 0, KHR_materials_ior and
KHR_materials_specular (glTF 2.0 specification, Appendix B "BRDF Implementation";
the KHR_materials_specular and KHR_materials_ior extension specifications):

    f = (1 - s max_c(F)) c_base / pi + s F V D
    F = f0 + (1 - f0) (1 - |v.h|)^5,   f0 = min(((ior - 1) / (ior + 1))^2 c_spec, 1)   (per channel)
    D = a^2 / (pi ((n.h)^2 (a^2 - 1) + 1)^2)                                         (GGX, a = r^2)
    V = 0.5 / ((n.l) sqrt((n.v)^2 (1 - a^2) + a^2) + (n.v) sqrt((n.l)^2 (1 - a^2) + a^2))

with c_base = baseColorFactor (RGB), r = roughnessFactor, s = specularFactor,
c_spec = specularColorFactor (RGB, may exceed 1), ior = KHR_materials_ior's ior.

It cannot equal lambert+beckmann (CAPTURE.md): GGX has longer tails than Beckmann, Schlick's
F tends to 1 at grazing for every channel where ks F tends to ks, and glTF darkens the diffuse
by (1 - s max F) where lambert+beckmann adds. `fit_gltf` picks the glTF parameters that
minimise the cosine-weighted squared difference over all pairs of directions, and
`gltf_mismatch` measures what remains; the export records both and the README states them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .halfangle import halfangle_measure, halfdiff_to_directions
from .microfacet import Material, brdf_eval


@dataclass(frozen=True)
class GltfMaterial:
    """The glTF parameters of a dielectric (metallic = 0) material."""

    base_color: tuple[float, float, float]
    """pbrMetallicRoughness.baseColorFactor (RGB; alpha is 1), linear, in [0, 1]."""
    roughness: float
    """pbrMetallicRoughness.roughnessFactor r in [0, 1]; GGX alpha = r^2."""
    specular: float
    """KHR_materials_specular.specularFactor s in [0, 1]."""
    specular_color: tuple[float, float, float]
    """KHR_materials_specular.specularColorFactor (RGB, >= 0, may exceed 1)."""
    ior: float
    """KHR_materials_ior.ior (>= 1)."""


def gltf_f0(ior: float) -> float:
    """((ior - 1) / (ior + 1))^2, the normal-incidence reflectance glTF derives from ior."""
    return ((ior - 1.0) / (ior + 1.0)) ** 2


def gltf_brdf_eval(m: GltfMaterial, cos_i: np.ndarray, cos_o: np.ndarray, cos_h: np.ndarray,
                   cos_d: np.ndarray) -> np.ndarray:
    """glTF's dielectric BRDF (module docstring), (..., 3) in 1/sr, from n.l, n.v, n.h and
    v.h (each (...,)); 0 where n.l <= 0 or n.v <= 0."""
    cos_i, cos_o, cos_h, cos_d = (np.asarray(c, dtype=np.float64) for c in (cos_i, cos_o, cos_h, cos_d))
    above = (cos_i > 0) & (cos_o > 0)
    ci, co = np.clip(cos_i, 0.0, 1.0), np.clip(cos_o, 0.0, 1.0)
    a2 = (m.roughness ** 2) ** 2
    d = a2 / (math.pi * (cos_h ** 2 * (a2 - 1.0) + 1.0) ** 2)
    denom = ci * np.sqrt(co ** 2 * (1.0 - a2) + a2) + co * np.sqrt(ci ** 2 * (1.0 - a2) + a2)
    v = np.where(denom > 0, 0.5 / np.where(denom > 0, denom, 1.0), 0.0)
    f0 = np.minimum(gltf_f0(m.ior) * np.asarray(m.specular_color), 1.0)
    schlick = (1.0 - np.abs(cos_d)) ** 5
    fr = f0 + (1.0 - f0) * schlick[..., None]
    f = ((1.0 - m.specular * fr.max(axis=-1, keepdims=True)) * np.asarray(m.base_color) / math.pi
         + m.specular * fr * (v * d)[..., None])
    return np.where(above[..., None], f, 0.0)


@dataclass(frozen=True)
class HalfAngleGrid:
    """Quadrature over pairs of upper-hemisphere directions in half/difference angles:
    theta_h = (pi / 2) u^2 with u at n_h midpoints (fine near the specular peak), theta_d at
    n_d midpoints, phi_d at n_phi midpoints of [0, pi) (reciprocity gives the other half)."""

    cos_i: np.ndarray
    cos_o: np.ndarray
    cos_h: np.ndarray
    cos_d: np.ndarray
    weight: np.ndarray
    """d(wi) d(wo) of each node, times cos_i cos_o (the projected solid angles), 0 below the horizon."""
    wi: np.ndarray
    wo: np.ndarray


def halfangle_grid(n_h: int = 64, n_d: int = 32, n_phi: int = 16) -> HalfAngleGrid:
    """The quadrature nodes of HalfAngleGrid, flattened."""
    u = (np.arange(n_h) + 0.5) / n_h
    th = 0.5 * math.pi * u * u
    dth = math.pi * u / n_h  # d theta_h = pi u du
    td = (np.arange(n_d) + 0.5) * (0.5 * math.pi / n_d)
    pd = (np.arange(n_phi) + 0.5) * (math.pi / n_phi)
    TH, TD, PD = np.meshgrid(th, td, pd, indexing="ij")
    wi, wo = halfdiff_to_directions(TH, TD, PD)
    ci, co = wi[..., 2], wo[..., 2]
    above = (ci > 0) & (co > 0)
    w = (halfangle_measure(TH, TD) * dth[:, None, None] * (0.5 * math.pi / n_d) * (2.0 * math.pi / n_phi)
         * 2.0 * math.pi * np.where(above, ci * co, 0.0))
    flat = lambda a: a.reshape(-1, *a.shape[3:])  # noqa: E731
    return HalfAngleGrid(flat(ci), flat(co), flat(np.cos(TH)), flat(np.cos(TD)), flat(w), flat(wi), flat(wo))


def _reference(material: Material, grid: HalfAngleGrid) -> np.ndarray:
    return brdf_eval(material, np.array([0.0, 0.0, 1.0]), grid.wi, grid.wo)


@dataclass(frozen=True)
class GltfMismatch:
    """How far a glTF material is from a lambert+beckmann one, per RGB channel."""

    rms_rel: tuple[float, float, float]
    """sqrt(int (f_gltf - f)^2 cos_i cos_o / int f^2 cos_i cos_o) over all pairs of directions."""
    energy_rel: tuple[float, float, float]
    """int (f_gltf - f) cos_i cos_o / int f cos_i cos_o: the relative error of the total reflected energy
    under uniform light seen from everywhere."""
    peak_rel: tuple[float, float, float]
    """f_gltf / f - 1 at normal incidence, mirror direction (the specular peak's height)."""


def gltf_mismatch(material: Material, gm: GltfMaterial, grid: HalfAngleGrid | None = None) -> GltfMismatch:
    """GltfMismatch of `gm` against `material` on `grid` (default: a 128 x 64 x 32 grid,
    twice the fit's resolution in each angle, so the measure is not the fit's own nodes)."""
    grid = grid or halfangle_grid(128, 64, 32)
    f = _reference(material, grid)
    g = gltf_brdf_eval(gm, grid.cos_i, grid.cos_o, grid.cos_h, grid.cos_d)
    w = grid.weight[:, None]
    rms = np.sqrt(np.sum(w * (g - f) ** 2, 0) / np.maximum(np.sum(w * f * f, 0), 1e-300))
    energy = np.sum(w * (g - f), 0) / np.maximum(np.sum(w * f, 0), 1e-300)
    z = np.array([0.0, 0.0, 1.0])
    f_peak = brdf_eval(material, z, z, z)
    g_peak = gltf_brdf_eval(gm, np.ones(1), np.ones(1), np.ones(1), np.ones(1))[0]
    peak = g_peak / np.maximum(f_peak, 1e-300) - 1.0
    as3 = lambda a: tuple(float(x) for x in a)  # noqa: E731
    return GltfMismatch(as3(rms), as3(energy), as3(peak))


def fit_gltf(material: Material, grid: HalfAngleGrid | None = None) -> GltfMaterial:
    """The glTF dielectric closest to `material` (CAPTURE.md's lambert or lambert+beckmann).

    ior is carried over (glTF's Fresnel is Schlick's of the same f0; clamped to >= 1, glTF's
    range). A lambert material is exact: base color kd, specular 0. Otherwise base color,
    roughness, specular and specular color minimise sum_c int (f_gltf - f)^2 cos_i cos_o
    d(wi) d(wo) / int f^2 cos_i cos_o (each channel relative to its own size) on `grid`
    (default halfangle_grid()), by bounded least squares from the start
    s = max ks, c_spec = ks / s, r = sqrt(alpha), c_base = kd / (1 - s max f0).
    """
    from scipy.optimize import least_squares

    ior = max(float(material.ior), 1.0)
    kd, ks = np.asarray(material.kd), np.asarray(material.ks)
    if material.model == "lambert" or not np.any(ks > 0):
        return GltfMaterial(tuple(float(x) for x in np.clip(kd, 0.0, 1.0)), 1.0, 0.0, (1.0, 1.0, 1.0), ior)
    grid = grid or halfangle_grid()
    f = _reference(material, grid)
    w = np.sqrt(grid.weight)[:, None] / np.sqrt(np.maximum(np.sum(grid.weight[:, None] * f * f, 0), 1e-300))
    f0 = gltf_f0(ior)
    c_max = 1.0 / max(f0, 1e-6)

    def unpack(p):
        return GltfMaterial(tuple(p[0:3]), float(p[7]), float(p[3]), tuple(p[4:7]), ior)

    def residual(p):
        g = gltf_brdf_eval(unpack(p), grid.cos_i, grid.cos_o, grid.cos_h, grid.cos_d)
        return ((g - f) * w).ravel()

    s0 = float(np.clip(ks.max(), 1e-3, 1.0))
    c0 = np.clip(ks / s0, 0.0, c_max)
    base0 = np.clip(kd / (1.0 - s0 * min(f0 * c0.max(), 1.0)), 0.0, 1.0)
    r0 = float(np.clip(math.sqrt(material.roughness), 0.02, 1.0))
    p0 = np.concatenate([base0, [s0], c0, [r0]])
    lo = np.array([0, 0, 0, 0, 0, 0, 0, 0.02])
    hi = np.array([1, 1, 1, 1, c_max, c_max, c_max, 1.0])
    p0 = np.clip(p0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(residual, p0, bounds=(lo, hi), x_scale="jac", xtol=1e-10, ftol=1e-10)
    p = sol.x
    return GltfMaterial(tuple(float(x) for x in p[0:3]), float(p[7]), float(p[3]),
                        tuple(float(x) for x in p[4:7]), ior)
