"""Every view re-rendered through the fit's forward model from gather's maps, with the
near field the photos measured, for the report's residual images: estimate/render/<view>.exr
on the map's grid (every t-th pixel of the photo, metadata RENDER_STRIDE)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import CaptureError
from core.files import write_exr
from core.inverse import forward, texture
from core.samplefile import read_positions
from core.stage import progress
from core.viewmap import map_stride, object_mask, photo_size, read_view_map, view_maps

from .conf import Conf

RENDER_STRIDE = "pipeline:stride"
"""Metadata of estimate/render/<view>.exr: it is the re-render of every s-th pixel of the
photo (gather's map grid), in rows and columns from 0; absent: every pixel."""


@dataclass
class NearSource:
    """The near field for re-renders: each object pixel borrows the near field of the gathered
    sample nearest to it (positions within a sample spacing: a context point a unit away is
    seen from there along nearly the same line), its object entries filled from the material
    (one bounce) when the fit's environment is known."""

    tree: object
    vis: forward.Visibility
    material: dict
    env: forward.Environment | None
    fconf: forward.ForwardConf
    scale: np.ndarray | None = None
    """(3,) the measured near field's radiance into the lighting's gauge (unknown lighting), None: 1."""

    @classmethod
    def of(cls, samples_path: Path, samples, material: dict, env, conf: Conf,
           scale=None) -> "NearSource | None":
        if samples.vis is None or samples.vis.near is None:
            return None
        from scipy.spatial import cKDTree

        rows = read_positions(samples_path)
        if rows is None:
            return None
        position, near = rows
        vis = dataclasses.replace(samples.vis, bits=np.zeros((len(position), samples.vis.bits.shape[1]), np.uint8),
                                  near=near)
        return cls(cKDTree(position), vis, material, env, conf.forward,
                   None if scale is None else np.asarray(scale, np.float64))

    def for_points(self, points: np.ndarray, bits: np.ndarray) -> forward.NearField:
        _, nearest = self.tree.query(points)
        near = self.vis.near.subset(np.asarray(nearest, np.int64))
        if self.scale is not None:
            near = dataclasses.replace(near, radiance=(near.radiance * self.scale).astype(np.float32))
        if near.has_object and self.env is not None:
            m = self.material
            spec = m["model"] != "lambert"
            own = forward.Visibility(self.vis.dirs, bits, self.vis.table, near)
            values = forward.object_radiance(self.env, own, np.asarray(m["kd"]), np.asarray(m["ks"]),
                                             m["roughness"] if spec else None, m["ior"] if spec else None,
                                             self.fconf)
            near = near.with_object_radiance(values)
        return near


def render_views(conf: Conf, out_dir: Path, env, material: dict, kd_image, warnings: list[str],
                  near: "NearSource | None" = None) -> dict[str, str]:
    maps_dir = out_dir / "gather" / "maps"
    outputs = {}
    if not maps_dir.is_dir():
        warnings.append(f"{maps_dir}: missing, no re-renders written (run gather)")
        return outputs
    # The views render side by side (render_threads), each in one thread.
    rconf = dataclasses.replace(conf.forward, lobe_radial=conf.render_lobe[0], lobe_azimuth=conf.render_lobe[1],
                                threads=1 if conf.render_threads > 1 else conf.forward.threads)
    kd = np.asarray(material["kd"])
    ks = np.asarray(material["ks"])
    unoccluded = []
    tables: dict[bytes, forward.Visibility] = {}  # the nearest-direction table, per set of vis_dirs
    def render_one(path: Path) -> tuple[str, str]:
        with read_view_map(path) as m:
            return render_map(path, m)

    def render_map(path: Path, m) -> tuple[str, str]:
        normal = np.asarray(m["normal"], dtype=np.float64)
        h, w = normal.shape[:2]
        mask = object_mask(m) & np.all(np.isfinite(normal), -1)
        stride = max(1, math.ceil(math.sqrt(h * w / max(conf.render_max_pixels, 1))))
        block = np.zeros((h, w), bool)
        block[::stride, ::stride] = True
        idx = np.nonzero((mask & block).ravel())[0]
        img = np.zeros((h * w, 3), np.float32)
        if len(idx):
            n = normal.reshape(-1, 3)[idx]
            v = np.asarray(m["view"], dtype=np.float64).reshape(-1, 3)[idx]
            good = np.sum(n * v, axis=1) > 0
            vis, renv = map_visibility(path, m, idx, env, tables)
            if vis is None:
                unoccluded.append(path.stem)
            elif near is not None and len(vis.dirs) == len(near.vis.dirs):
                points = np.asarray(m["position"], np.float64).reshape(-1, 3)[idx]
                vis = dataclasses.replace(vis, near=near.for_points(points, vis.bits))
            kdp = kd
            if kd_image is not None:
                kdp = texture.sample_texture(kd_image, np.asarray(m["uv"], dtype=np.float64).reshape(-1, 2)[idx], kd)
            if material["model"] == "lambert":
                b = forward.render(renv, n, v, kdp, np.zeros(3), 0.5, 1.5, rconf, vis)
            else:
                b = forward.render(renv, n, v, kdp, ks, material["roughness"], material["ior"], rconf, vis)
            img[idx] = np.where(good[:, None], b, 0.0)
        img = img.reshape(h, w, 3)
        if stride > 1:
            # Each rendered pixel over its block, on the object only (a block whose corner pixel
            # is off the object stays 0: an edge band under `stride` pixels wide).
            img = np.repeat(np.repeat(img[::stride, ::stride], stride, 0), stride, 1)[:h, :w] * mask[..., None]
        # On the map's grid (every t-th pixel of the photo), as the report reads the photo: a
        # full-size EXR would spread each node over t x t pixels, to be read back and averaged.
        t = map_stride(m)
        out = out_dir / "estimate" / "render" / f"{path.stem}.exr"
        write_exr(out, np.ascontiguousarray(img, dtype=np.float32),
                  metadata=grid_metadata(t, photo_size(m)) if t > 1 else None)
        return f"render/{path.stem}", str(out.relative_to(out_dir))

    # The views are independent and mostly numpy, which releases the GIL in its loops.
    from concurrent.futures import ThreadPoolExecutor

    paths = view_maps(maps_dir)
    if conf.render_threads <= 1:
        outputs.update(progress(map(render_one, paths), "estimate: re-renders", len(paths), "view"))
    else:
        with ThreadPoolExecutor(conf.render_threads) as pool:
            outputs.update(progress(pool.map(render_one, paths), "estimate: re-renders", len(paths), "view"))
    if unoccluded:
        # Sorted: the views finish in any order on the threads.
        warnings.append(f"{maps_dir}: no per-pixel visibility in the maps of {', '.join(sorted(unoccluded))} "
                        f"(gather map_visibility_stride = 0, or an older gather); those re-renders ignore occlusion")
    return outputs


def grid_metadata(stride: int, size: tuple[int, int]) -> dict:
    """A re-render's metadata when it holds every `stride`-th pixel of a photo of `size` (H, W)
    in rows and columns from 0 (RENDER_STRIDE, and the photo's [width, height])."""
    return {RENDER_STRIDE: int(stride), "pipeline:photo_size": [int(size[1]), int(size[0])]}


def map_visibility(path: Path, m, idx: np.ndarray, env, tables: dict) -> tuple:
    """The maps' visibility of object pixels `idx` (flat) as a forward.Visibility, and the
    environment prepared for it; (None, env) when the maps carry none."""
    if not {"visibility", "vis_index", "vis_dirs"} <= set(m.files) or len(m["vis_dirs"]) == 0:
        return None, env
    dirs = np.asarray(m["vis_dirs"], dtype=np.float64)
    key = dirs.tobytes()
    if key not in tables:
        tables[key] = forward.Visibility.build(dirs, np.zeros((0, (len(dirs) + 7) // 8), np.uint8))
    rows = np.asarray(m["vis_index"]).ravel()[idx]
    if np.any(rows < 0):
        raise CaptureError(f"{path}: vis_index is -1 on object pixels; re-run gather with --force")
    vis = dataclasses.replace(tables[key], bits=np.asarray(m["visibility"], np.uint8)[rows])
    return vis, env.with_visibility(vis)
