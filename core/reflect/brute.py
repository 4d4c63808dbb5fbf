"""Brute-force reference integrator: the seed's "hemispherical integral for each pixel".

Every lat-long pixel p is treated as a small source of radiance L_p over its exact
solid angle Omega_p, seen along the pixel-centre direction w_p, so

    E(n)      = sum_p L_p max(n.w_p, 0) Omega_p
    L_o(n, v) = sum_p L_p f(w_p, v) max(n.w_p, 0) V(w_p) Omega_p

summed over EVERY pixel in float64. This is the reference all fast paths (SH
irradiance, the estimate stage's forward model) are tested against, so it is kept
simple: no importance sampling, no truncation, only chunking over the shading points
to bound memory. Its own discretization error (pixel-centre directions) is
O(pixel size) at the horizon of each normal; tests/test_brute.py measures it.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from .latlong import latlong_directions, latlong_solid_angles
from .microfacet import Material, brdf_model, specular_lobe

# float64 bytes per (point, pixel) pair per temporary array; the specular lobe makes ~24 (n, P)
# equivalents (several (n, P, 3) temporaries).
_CHUNK_BYTES = 256 * 2**20


def _map_sources(envmap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel directions (P, 3) and radiance times solid angle (P, C), both float64."""
    envmap = np.asarray(envmap, dtype=np.float64)
    if envmap.ndim != 3:
        raise ValueError(f"envmap must be (H, W, C), got shape {envmap.shape}")
    height, width, channels = envmap.shape
    dirs = latlong_directions(height, width).reshape(-1, 3)
    power = (envmap * latlong_solid_angles(height, width)[:, :, None]).reshape(-1, channels)
    return dirs, power


def _chunk_rows(pixels: int, arrays: int) -> int:
    return max(1, int(_CHUNK_BYTES // (8 * pixels * arrays)))


def irradiance_brute(envmap: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance (..., C) at unit normals (..., 3) under an (H, W, C) lat-long map.

    Cost H W per normal: a 256 x 256 sphere under a 300 x 150 map is 3e9 pairs
    (bench/README.md, "irradiance", times it). Memory ~256 MB whatever the sizes.
    """
    dirs, power = _map_sources(envmap)
    normals = np.asarray(normals, dtype=np.float64)
    if normals.shape[-1] != 3:
        raise ValueError(f"normals must have shape (..., 3), got {normals.shape}")
    flat = normals.reshape(-1, 3)
    out = np.empty((flat.shape[0], power.shape[1]))
    step = _chunk_rows(dirs.shape[0], 2)
    for start in range(0, flat.shape[0], step):
        cos = flat[start:start + step] @ dirs.T
        np.maximum(cos, 0.0, out=cos)
        out[start:start + step] = cos @ power
    return out.reshape(normals.shape[:-1] + (power.shape[1],))


Visibility = np.ndarray | Callable[[np.ndarray, np.ndarray], np.ndarray]


def radiance_brute(
    envmap: np.ndarray,
    material: Material,
    normals: np.ndarray,
    wo: np.ndarray,
    visibility: Visibility | None = None,
) -> np.ndarray:
    """Outgoing radiance (..., 3) RGB at shading points under an (H, W, C) lat-long map.

    C is 3 (RGB) or 1 (a grey map lighting the RGB material).

    normals, wo: (..., 3) unit vectors (wo towards the viewer), broadcast together.
    visibility (1 = light arrives, fractions allowed), one of:
      None: no occlusion;
      an array (H, W), shared by every point, or (..., H, W), one mask per point;
      a callable vis(index, dirs) -> (len(index), H*W) for the flat point indices
        `index` and the (H*W, 3) pixel directions (for masks too big to hold).
    Units: the map's radiance units (the BRDF is in 1/sr, Omega in sr).
    """
    dirs, power = _map_sources(envmap)
    height, width = np.asarray(envmap).shape[:2]
    brdf_model(material.model)
    normals, wo = np.broadcast_arrays(np.asarray(normals, dtype=np.float64), np.asarray(wo, dtype=np.float64))
    if normals.shape[-1] != 3:
        raise ValueError(f"normals and wo must have shape (..., 3), got {normals.shape}")
    lead = normals.shape[:-1]
    n_flat, v_flat = normals.reshape(-1, 3), wo.reshape(-1, 3)
    count, pixels = n_flat.shape[0], dirs.shape[0]

    if visibility is None or callable(visibility):
        vis_fn = visibility
    else:
        vis = np.asarray(visibility, dtype=np.float64)
        if vis.shape == (height, width):
            shared = vis.reshape(1, pixels)
            vis_fn = lambda index, _dirs: shared  # noqa: E731 - broadcasts over the chunk
        elif vis.shape == lead + (height, width):
            per_point = vis.reshape(count, pixels)
            vis_fn = lambda index, _dirs: per_point[index]  # noqa: E731
        else:
            raise ValueError(f"visibility must be (H, W) = {(height, width)} or {lead + (height, width)}, "
                             f"got {vis.shape}")

    kd = np.asarray(material.kd)[None, :] / np.pi
    ks = np.asarray(material.ks)[None, :]
    specular = material.model != "lambert" and np.any(ks != 0)
    if power.shape[1] not in (1, 3):
        raise ValueError(f"radiance_brute: envmap must have 1 (grey) or 3 (RGB) channels, got {power.shape[1]}")
    # Black pixels add exactly nothing; dropping them makes small lights cheap.
    lit = np.flatnonzero(np.any(power != 0, axis=1))
    lit_dirs, lit_power = dirs[lit], power[lit]
    out = np.empty((count, 3))
    step = _chunk_rows(max(lit.size, 1), 24 if specular else 3)
    for start in range(0, count, step):
        index = np.arange(start, min(start + step, count))
        cos = n_flat[index] @ lit_dirs.T
        np.maximum(cos, 0.0, out=cos)
        # The BRDF is zero unless the viewer is above the surface too.
        cos *= (np.sum(n_flat[index] * v_flat[index], axis=-1) > 0)[:, None]
        if vis_fn is not None:
            cos = cos * np.broadcast_to(vis_fn(index, dirs), (index.size, pixels))[:, lit]
        result = kd * (cos @ lit_power)
        if specular:
            # The lobe only where light arrives (cos > 0): about half the pairs.
            rows, cols = np.nonzero(cos)
            lobe = np.zeros_like(cos)
            lobe[rows, cols] = specular_lobe(
                n_flat[index[rows]], lit_dirs[cols], v_flat[index[rows]], material.roughness, material.ior
            )
            result = result + ks * ((lobe * cos) @ lit_power)
        out[index] = result
    return out.reshape(lead + (3,))
