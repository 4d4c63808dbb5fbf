"""BRDF models of CAPTURE.md: lambert and lambert+beckmann.

    f(wi, wo) = kd / pi + ks F(mu, wi.h) D(h) G(wi, wo) / (4 (n.wi)(n.wo))

the modern form of the Torrance-Sparrow model used by Ramamoorthi and Hanrahan
(2001). D is Beckmann's distribution with RMS slope alpha (`roughness`), G the
separable Smith shadowing-masking term G1(wi) G1(wo) for Beckmann, F the
unpolarised Fresnel reflectance of a dielectric of relative index mu (`ior`).
References: Walter, Marschner, Li and Torrance, "Microfacet models for refraction
through rough surfaces", EGSR 2007 (eq. 20, 25, 27 and the exact Beckmann Smith
Lambda); Heitz, "Understanding the masking-shadowing function in microfacet-based
BRDFs", JCGT 3(2) 2014 (eq. 71).

All vectors are unit (..., 3) in the same frame and broadcast against each other;
wi points towards the light, wo towards the viewer, both away from the surface.
Values are in 1/sr (no cosine factor); they are 0 wherever n.wi <= 0 or n.wo <= 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.special import erfc

from ..errors import CaptureError

_SQRT_PI = math.sqrt(math.pi)


@dataclass(frozen=True)
class Material:
    """A homogeneous material in CAPTURE.md's material.json terms."""

    kd: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """Diffuse albedo per RGB channel (linear Rec.709), in [0, 1] for a passive surface."""
    ks: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Specular weight per RGB channel; the lobe's own albedo (F G) is below 1, so kd + ks <= 1 conserves energy."""
    roughness: float = 0.2
    """Beckmann RMS microfacet slope alpha (> 0); ~0.05 is glossy, ~0.5 is very rough."""
    ior: float = 1.5
    """Relative index of refraction mu of the dielectric coating (> 0; 1.5 for most plastics and paints)."""
    model: str = "lambert+beckmann"
    """Name in BRDF_MODELS: "lambert" (ks ignored) or "lambert+beckmann"."""

    def __post_init__(self) -> None:
        for name in ("kd", "ks"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise ValueError(f"Material.{name} must be 3 finite numbers (RGB), got {getattr(self, name)!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if not (np.isfinite(self.roughness) and self.roughness > 0):
            raise ValueError(f"Material.roughness must be > 0, got {self.roughness!r}")
        if not (np.isfinite(self.ior) and self.ior > 0):
            raise ValueError(f"Material.ior must be > 0, got {self.ior!r}")
        brdf_model(self.model)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(np.asarray(a, dtype=np.float64) * np.asarray(b, dtype=np.float64), axis=-1)


def beckmann_d(cos_h: np.ndarray, alpha: float) -> np.ndarray:
    """Beckmann normal distribution D(h) (1/sr), (...,), from cos(theta_h) = n.h.

    D = exp(-tan^2 theta_h / alpha^2) / (pi alpha^2 cos^4 theta_h) for cos_h > 0, else 0;
    normalized so that the integral of D cos(theta_h) over the hemisphere is 1
    (Walter et al. 2007, eq. 25).
    """
    c = np.asarray(cos_h, dtype=np.float64)
    up = c > 0
    c2 = np.where(up, c * c, 1.0)
    tan2 = (1.0 - c2) / c2
    d = np.exp(-tan2 / (alpha * alpha)) / (math.pi * alpha * alpha * c2 * c2)
    return np.where(up, d, 0.0)


def beckmann_lambda(cos_v: np.ndarray, alpha: float) -> np.ndarray:
    """Smith's Lambda for Beckmann, (...,), from cos(theta_v) = n.v (for n.v > 0).

    Lambda(a) = (erf(a) - 1) / 2 + exp(-a^2) / (2 a sqrt(pi)), a = 1 / (alpha tan theta_v)
    (Walter et al. 2007, eq. 27 and its exact form; Heitz 2014, eq. 71), written with
    erfc to keep precision when a is large; 0 at normal incidence.
    """
    c = np.clip(np.asarray(cos_v, dtype=np.float64), 1e-300, 1.0)
    sin = np.sqrt(np.maximum(0.0, 1.0 - c * c))
    with np.errstate(divide="ignore"):
        a = np.where(sin > 0, c / (alpha * np.where(sin > 0, sin, 1.0)), np.inf)
    finite = np.isfinite(a)
    af = np.where(finite, a, 1.0)
    lam = 0.5 * (np.exp(-af * af) / (af * _SQRT_PI) - erfc(af))
    return np.where(finite, np.maximum(lam, 0.0), 0.0)


def smith_g1(cos_v: np.ndarray, cos_hv: np.ndarray | None, alpha: float) -> np.ndarray:
    """Exact Smith masking G1(v, h) = chi+(v.h / v.n) / (1 + Lambda(v)) for Beckmann, (...,).

    cos_v = n.v, cos_hv = h.v (None: assume the same side, as for the half vector
    of two directions above the surface). Mitsuba 3's beckmann microfacet uses
    Walter's rational approximation of 1 / (1 + Lambda) instead, which differs from
    this exact form by < ~0.5%.
    """
    cos_v = np.asarray(cos_v, dtype=np.float64)
    g = 1.0 / (1.0 + beckmann_lambda(cos_v, alpha))
    side = cos_v > 0
    if cos_hv is not None:
        side = side & (np.asarray(cos_hv, dtype=np.float64) * cos_v > 0)
    return np.where(side, g, 0.0)


def fresnel_dielectric(cos_i: np.ndarray, ior: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a smooth dielectric interface, (...,).

    cos_i: cosine of the incidence angle (> 0 on the outside); ior: relative index
    mu = n_inside / n_outside. F = (r_s^2 + r_p^2) / 2 with
    r_s = (cos_i - mu cos_t) / (cos_i + mu cos_t), r_p = (mu cos_i - cos_t) / (mu cos_i + cos_t)
    (Born and Wolf, Principles of Optics, sec. 1.5.2); 1 under total internal
    reflection (mu < 1 beyond the critical angle). F(1) = ((mu - 1) / (mu + 1))^2.
    """
    c = np.clip(np.abs(np.asarray(cos_i, dtype=np.float64)), 0.0, 1.0)
    sin_t2 = (1.0 - c * c) / (ior * ior)
    total = sin_t2 >= 1.0
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin_t2))
    rs = (c - ior * cos_t) / np.maximum(c + ior * cos_t, 1e-300)
    rp = (ior * c - cos_t) / np.maximum(ior * c + cos_t, 1e-300)
    return np.where(total, 1.0, 0.5 * (rs * rs + rp * rp))


def specular_lobe(normal: np.ndarray, wi: np.ndarray, wo: np.ndarray, roughness: float, ior: float) -> np.ndarray:
    """F(mu, wi.h) D(h) G1(wi) G1(wo) / (4 (n.wi)(n.wo)) in 1/sr, (...,); ks excluded.

    0 where n.wi <= 0 or n.wo <= 0. Symmetric in wi, wo (reciprocal).
    """
    normal, wi, wo = (np.asarray(v, dtype=np.float64) for v in (normal, wi, wo))
    cos_i, cos_o = _dot(normal, wi), _dot(normal, wo)
    above = (cos_i > 0) & (cos_o > 0)
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    cos_h, cos_ih = _dot(normal, h), _dot(wi, h)
    g = smith_g1(cos_i, cos_ih, roughness) * smith_g1(cos_o, cos_ih, roughness)
    safe = np.where(above, 4.0 * cos_i * cos_o, 1.0)
    value = fresnel_dielectric(cos_ih, ior) * beckmann_d(cos_h, roughness) * g / safe
    return np.where(above, value, 0.0)


def _lambert(material: Material, normal: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    above = (_dot(normal, wi) > 0) & (_dot(normal, wo) > 0)
    return np.where(above[..., None], np.asarray(material.kd) / math.pi, 0.0)


def _lambert_beckmann(material: Material, normal: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    lobe = specular_lobe(normal, wi, wo, material.roughness, material.ior)
    return _lambert(material, normal, wi, wo) + np.asarray(material.ks) * lobe[..., None]


BRDF_MODELS: dict[str, Callable[[Material, np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "lambert": _lambert,
    "lambert+beckmann": _lambert_beckmann,
}


def brdf_model(name: str) -> Callable[[Material, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """The evaluator registered under `name`; an unknown name is a CaptureError listing the valid ones."""
    try:
        return BRDF_MODELS[name]
    except (KeyError, TypeError):
        raise CaptureError(
            f"material model {name!r} is not one of {', '.join(BRDF_MODELS)} "
            "(set [material] model in capture.toml)"
        ) from None


def brdf_eval(material: Material, normal: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """f(wi, wo) in 1/sr (no cosine), (..., 3) RGB, for the material's model."""
    return brdf_model(material.model)(material, normal, wi, wo)
