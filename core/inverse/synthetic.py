"""Synthetic reflected light fields with known truth, for tests and bench/estimate.py.

Radiance comes from core.reflect.brute.radiance_brute, the brute-force sum over
every pixel of the lighting map: independent of the forward model in forward.py that
the fits use. Geometry is a sphere seen by cameras on a ring (distant, orthographic
views), so normals cover the visible hemisphere of each camera; noise is Gaussian with
a variance proportional to the signal plus a floor (shot + read noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.reflect.brute import radiance_brute
from core.reflect.microfacet import Material

from .basis import downsample_latlong
from .samples import SampleSet


@dataclass(frozen=True)
class SyntheticScene:
    """What the synthetic capture looks like."""

    n_samples: int = 3000
    """Samples in total (shared out over the photos)."""
    n_photos: int = 6
    """Cameras on a ring around +Z."""
    elevation_deg: float = 20.0
    """Camera elevation above the equator."""
    map_height: int = 32
    """Rows of the lighting map the truth is summed over (downsampled from the input)."""
    noise: float = 0.01
    """Relative noise standard deviation (shot-noise-like, per channel)."""
    noise_floor: float = 1e-4
    """Absolute noise standard deviation added in quadrature."""
    seed: int = 0
    """Random seed for geometry and noise."""


def camera_directions(scene: SyntheticScene) -> np.ndarray:
    """(P, 3) unit directions from the object towards each camera."""
    az = 2 * math.pi * np.arange(scene.n_photos) / scene.n_photos
    el = math.radians(scene.elevation_deg) * np.where(np.arange(scene.n_photos) % 2 == 0, 1.0, -0.5)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def synthetic_samples(envmap: np.ndarray, material: Material, scene: SyntheticScene = SyntheticScene(),
                      texture=None) -> tuple[SampleSet, np.ndarray]:
    """Samples of a sphere under `envmap` (H, W, 3), and the noiseless truth radiance (N, 3).

    `texture`: optional callable uv (N, 2) -> kd (N, 3) for a textured sphere (uv from
    the sphere's longitude/latitude); `material.kd` is then ignored.
    """
    rng = np.random.default_rng(scene.seed)
    env = downsample_latlong(np.asarray(envmap, dtype=np.float64), scene.map_height, 2 * scene.map_height)
    cams = camera_directions(scene)
    per = scene.n_samples // scene.n_photos
    normals, views, photos = [], [], []
    for p, c in enumerate(cams):
        # Uniform over the visible cap of the sphere (n.c > 0.05), by rejection.
        got = []
        while sum(len(g) for g in got) < per:
            n = rng.normal(size=(4 * per, 3))
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            got.append(n[n @ c > 0.05])
        n = np.concatenate(got)[:per]
        normals.append(n)
        views.append(np.broadcast_to(c, n.shape))
        photos.append(np.full(per, p))
    normal = np.concatenate(normals)
    view = np.concatenate(views).copy()
    photo = np.concatenate(photos)
    u = (np.arctan2(normal[:, 1], normal[:, 0]) / (2 * math.pi)) % 1.0
    v = 1.0 - np.arccos(np.clip(normal[:, 2], -1, 1)) / math.pi
    uv = np.stack([u, v], axis=1)
    if texture is None:
        truth = radiance_brute(env, material, normal, view)
    else:
        kd = texture(uv)
        spec = radiance_brute(env, Material(kd=(0.0, 0.0, 0.0), ks=material.ks, roughness=material.roughness,
                                            ior=material.ior, model=material.model), normal, view)
        diff = radiance_brute(env, Material(kd=(1.0, 1.0, 1.0), ks=(0.0, 0.0, 0.0), roughness=material.roughness,
                                            ior=material.ior, model="lambert"), normal, view)
        truth = kd * diff + spec
    var = (scene.noise * truth) ** 2 + scene.noise_floor ** 2
    radiance = truth + rng.normal(size=truth.shape) * np.sqrt(var)
    samples = SampleSet(normal, view, radiance, var, np.ones(len(normal)), photo, uv, None)
    return samples, truth
