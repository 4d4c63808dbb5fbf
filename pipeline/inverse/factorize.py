"""Both unknown -> factorization of the reflected light field into BRDF and lighting.

Alternating least squares (RH2001 sec. 6 factor the light field the same way, up to a
global scale):
0. start: the diffuse fit's order-2 lighting (lighting_fit.fit_diffuse_lighting: the
   seed's DC bootstrapping, carried to the 9 terms a Lambertian object determines),
   rendered into the angular basis and clamped to be non-negative;
1. BRDF given lighting: brdf_fit.fit_brdf (variable projection) under that map;
2. lighting given BRDF: lighting_fit.fit_lighting (angular basis, GCV, NNLS);
3. the gauge, fixed explicitly after every round: per channel, the lighting's mean
   radiance is 1 and kd, ks carry the scale (CAPTURE.md scale_known false);
until the weighted residual changes by less than `rtol` between rounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .basis import latlong_directions, latlong_solid_angles, sh_eval
from .brdf_fit import BrdfFit, BrdfFitConf, BrdfProblem, fit_brdf
from .forward import Environment, ForwardConf
from .lighting_fit import AngularLightingFit, LightingFitConf, fit_diffuse_lighting, fit_lighting
from .samples import SampleSet


@dataclass(frozen=True)
class FactorizeConf:
    """Options of the alternating factorization."""

    max_rounds: int = 8
    """Upper bound on BRDF/lighting alternations."""
    rtol: float = 2e-3
    """Stop when the residual changes by less than this fraction between rounds."""
    env_height: int = 32
    """Rows of the map the BRDF step renders the current lighting at (nearest upsampling of the basis)."""
    lighting: LightingFitConf = field(default_factory=LightingFitConf)
    """The lighting step's options."""


@dataclass
class Factorization:
    brdf: BrdfFit
    lighting: AngularLightingFit
    env: Environment
    problem: BrdfProblem
    rounds: int
    history: list
    """Per round: rss of the BRDF step, roughness, ior."""
    converged: bool


def mean_radiance(radiance: np.ndarray) -> np.ndarray:
    """(3,) solid-angle-weighted mean of an (h, 2h, 3) lat-long map."""
    om = latlong_solid_angles(radiance.shape[0], radiance.shape[1])
    return (radiance * om[..., None]).sum((0, 1)) / (4 * math.pi)


def _upsample(radiance: np.ndarray, height: int) -> np.ndarray:
    f = max(1, height // radiance.shape[0])
    return np.repeat(np.repeat(radiance, f, axis=0), f, axis=1)


def factorize(samples: SampleSet, model: str, fconf: ForwardConf = ForwardConf(),
              bconf: BrdfFitConf = BrdfFitConf(), conf: FactorizeConf = FactorizeConf()) -> Factorization:
    """Alternate BRDF and lighting fits on homogeneous `samples` (see module docstring)."""
    h = conf.lighting.height
    diffuse = fit_diffuse_lighting(samples)
    pdirs = latlong_directions(h, 2 * h)
    radiance = np.maximum(sh_eval(pdirs, 2) @ diffuse.sh, 0.0)
    radiance /= mean_radiance(radiance)
    texel = np.zeros(len(samples), np.int64)
    history: list = []
    start = None
    prev = math.inf
    converged = False
    fit = light = env = problem = None
    for rnd in range(conf.max_rounds):
        env = Environment.from_latlong(_upsample(radiance, conf.env_height), fconf)
        if samples.vis is not None:
            env = env.with_visibility(samples.vis)
        problem = BrdfProblem(env, samples, texel, 1, fconf)
        fit = fit_brdf(problem, model, bconf, start=start)
        history.append({"round": rnd, "rss": fit.rss, "roughness": fit.roughness, "ior": fit.ior,
                        "kd": fit.kd[0].tolist(), "ks": fit.ks.tolist()})
        if abs(prev - fit.rss) <= conf.rtol * fit.rss:
            converged = True
            break
        prev = fit.rss
        kd = np.broadcast_to(fit.kd[0], (len(samples), 3))
        light = fit_lighting(samples, kd, fit.ks, None if model == "lambert" else fit.roughness,
                             None if model == "lambert" else fit.ior, fit.robust, conf.lighting, fconf)
        mean = mean_radiance(light.radiance)
        radiance = light.radiance / np.maximum(mean, 1e-300)
        if model != "lambert":
            start = (fit.roughness, fit.ior)
    if light is None:
        raise RuntimeError("factorization ran no lighting step")
    if not converged:
        # The last lighting step came after the last BRDF step: refit the BRDF under it.
        env = Environment.from_latlong(_upsample(radiance, conf.env_height), fconf)
        if samples.vis is not None:
            env = env.with_visibility(samples.vis)
        problem = BrdfProblem(env, samples, texel, 1, fconf)
        fit = fit_brdf(problem, model, bconf, start=start)
    # Gauge: the lighting used by the last BRDF step has mean radiance 1 per channel.
    light.radiance = radiance
    light.sh = (sh_eval(pdirs.reshape(-1, 3), conf.lighting.sh_order)
                * latlong_solid_angles(h, 2 * h).reshape(-1, 1)).T @ radiance.reshape(-1, 3)
    light.sh_se = light.sh_se / np.maximum(mean, 1e-300)
    return Factorization(fit, light, env, problem, len(history), history, converged)
