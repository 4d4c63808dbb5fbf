"""What a solve starts from: the known lighting map (the capture's, or calib's probe), its
height for the fit, the candidate models the capture allows, the photos' noise model, and
the surface's normal step per pixel (from gather's maps), and the loader of the linear
photos that the alignment reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.capture import Capture
from core.errors import CaptureError
from core.inverse.basis import downsample_latlong
from core.inverse.samples import NoiseModel
from core.reflect.latlong import load_envmap
from core.viewmap import map_stride, photo_size, read_view_map, to_photo, view_maps

from .conf import Conf


def read_known_lighting(capture: Capture, out_dir: Path) -> tuple[np.ndarray | None, Path | None]:
    lc = capture.conf.lighting
    if capture.envmap is not None:
        return load_envmap(capture.envmap, lc.scale, lc.rotation_deg), capture.envmap
    if capture.probe is not None:
        probe = out_dir / "calib" / "probe.exr"
        if not probe.is_file():
            raise CaptureError(f"{probe}: missing; capture.toml names a probe, run `python -m pipeline calib probe` "
                               "(make run does) before estimate")
        return load_envmap(probe, lc.scale, lc.rotation_deg), probe
    return None, None


def fit_height(image: np.ndarray, height: int) -> np.ndarray:
    h = image.shape[0]
    while h > height and h % 2 == 0:
        h //= 2
    return downsample_latlong(image, h, 2 * h) if h < image.shape[0] else image


def candidates(capture: Capture, samples) -> tuple[list[str], list[bool]]:
    mc = capture.conf.material
    models = ["lambert", "lambert+beckmann"] if mc.model == "auto" else [mc.model]
    has_uv = float(np.mean(np.all(np.isfinite(samples.uv), axis=1))) > 0.9
    if mc.textured == "true" and not has_uv:
        raise CaptureError(f"{capture.root / 'capture.toml'} [material] textured = true, but the samples have no UVs; "
                           "give the mesh texture coordinates (OBJ vt) or set textured = \"auto\"")
    textured = [True] if mc.textured == "true" else [False] if mc.textured == "false" or not has_uv else [False, True]
    return models, textured


def pixel_normal_step(maps_dir: Path, stride: int = 2) -> float | None:
    """Median angle (rad) between the normals of horizontally or vertically adjacent object
    pixels of the photos over every view of gather/maps (every `stride`-th row and column of
    each map's grid), None without maps."""
    steps = []
    for path in view_maps(maps_dir):
        with read_view_map(path) as m:
            if "normal" not in m.files:
                continue
            n = np.asarray(m["normal"][::stride, ::stride], dtype=np.float64)
            ok = np.all(np.isfinite(n), axis=-1) & (np.asarray(m["object"][::stride, ::stride]) if "object" in m.files
                                                     else True)
            pixels = stride * map_stride(m)  # photo pixels between the compared normals
        for a, b, va, vb in ((n[:, :-1], n[:, 1:], ok[:, :-1], ok[:, 1:]), (n[:-1], n[1:], ok[:-1], ok[1:])):
            both = va & vb
            cos = np.clip(np.sum(a[both] * b[both], axis=-1), -1.0, 1.0)
            steps.append(np.arccos(cos) / pixels)
    if not steps or not sum(len(x) for x in steps):
        return None
    return float(np.median(np.concatenate(steps)))


def noise_model(conf: Conf, samples) -> NoiseModel | None:
    """The photos' noise model for the fit weights, when the SNR is low enough to need it (Conf.model_variance)."""
    rel = np.median(samples.variance / np.maximum(samples.radiance, 1e-12) ** 2)
    return NoiseModel.fit(samples) if conf.model_variance and rel > conf.model_variance_min_rel else None


def linear_loader(linear_dir: Path, names: list[str], maps_dir: Path | None = None):
    """load(p, rows=None) -> ((H, W, 3) linear image of photo index p (linear/<name>.exr), (H, W)
    bool usable pixels: the linear photo's valid mask, and where gather's maps/<name>.npz has
    them (a map of this photo's size), on the object and not clipped, each pixel as its grid
    node). With `rows` (row indices) only those rows are read: the others are 0 and unusable."""
    from core.linear import linear_header, read_rgb

    def load(p: int, rows: np.ndarray | None = None):
        path = Path(linear_dir) / f"{names[p]}.exr"
        if rows is None:
            rgb, usable, _ = read_rgb(path)
        else:
            width, height, _ = linear_header(path)
            rows = np.unique(np.clip(rows, 0, height - 1))
            rgb, usable = np.zeros((height, width, 3), np.float32), np.zeros((height, width), bool)
            rgb[rows], usable[rows], _ = read_rgb(path, rows=rows)
        path = None if maps_dir is None else Path(maps_dir) / f"{names[p]}.npz"
        if path is not None and path.is_file():
            with read_view_map(path) as m:
                if photo_size(m) == usable.shape:
                    t, size = map_stride(m), usable.shape
                    if "object" in m.files:
                        usable &= to_photo(np.asarray(m["object"], bool), t, size)
                    if "clipped" in m.files:
                        usable &= ~to_photo(np.asarray(m["clipped"], bool), t, size)
        return rgb, usable

    return load
