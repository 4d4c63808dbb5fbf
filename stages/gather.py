"""Stage gather: the reflected light field B(n, wo) as per-normal radiance samples.

For every registered photo, one ray per pixel goes through the camera model (with its
distortion, `Camera.pixel_rays`) into an open3d RaycastingScene holding the object mesh
and the context meshes (core.raycast). A pixel whose first hit is the object is seen
directly by the photo; it becomes a sample unless a mask rejects it:

- clipped: linearize's validity mask is 0 there, or its radiance/variance is not finite;
- grazing: the shading normal's n.v is below `Conf.min_cos_view`, or the hit triangle
  faces away from the camera (its geometric n.v <= 0);
- edge: the pixel's 3x3 neighbourhood crosses the object's boundary: a neighbour ray
  misses the object (it hits nothing or the context), or a neighbour's depth jumps by more
  than `Conf.edge_depth_jump` pixel footprints (self-occlusion).

Samples are organised by normal in an equal-area binning of the sphere and by photo, and
stratified to `Conf.budget` while streaming photo by photo (`SampleReservoir`), so
memory is bounded by one photo's maps plus the budget. Visibility (which of D Fibonacci
directions each kept sample sees unoccluded by the context or the object itself) is cast
last, for the kept samples only: it depends on the point, not on the photo.

Normal bins (equal-area latitude-longitude). With n_z = `Conf.normal_bands`, the sphere
is cut into n_z bands of equal height in z (band 0 at +Z) and each band into 2 n_z equal
sectors of azimuth phi = atan2(y, x) in [0, 2 pi) from +X towards +Y; by Archimedes'
hat-box theorem every cell has solid angle 4 pi / nbins, nbins = 2 n_z^2. Bin index =
band * 2 n_z + sector (`normal_bin`, `bin_centres`).

Stratification. Cell (b, p) holds the n_bp valid samples of normal bin b in photo p. The
budget is shared out by water-filling: first between normal bins (a bin with fewer
samples than the common level keeps them all), then within each bin between photos;
integer counts by largest remainder. Each cell keeps a uniform random subset (the k
smallest of i.i.d. uniform integer keys), and a kept sample's weight is n_bp / k_bp, so sums of
weight over any union of cells equal the gathered counts. When everything fits the budget
all samples are kept with weight 1.

Output OUT/gather/samples.npz (np.savez_compressed). N samples, P photos, D visibility
directions; float32 unless said; rows sorted by bin, then photo, then pixel:

    position   (N, 3)            world position of the hit (mesh units)
    normal     (N, 3)            unit shading normal (interpolated vertex normals, else geometric)
    view       (N, 3)            unit direction from the surface point towards the camera
    radiance   (N, 3)            linear Rec.709 radiance, photo units
    variance   (N, 3)            its noise variance (from linearize)
    uv         (N, 2)            texture coordinates as in the OBJ (v = 0 at the image bottom),
                                 NaN when the mesh has none
    photo      (N,) int32        index into `photos`
    pixel      (N, 2) int32      (row, col) in linear/<view>.exr
    face       (N,) int32        triangle index in the object mesh
    bin        (N,) int32        equal-area bin of the normal (`nbins` bins)
    weight     (N,)              how many gathered samples this one stands for
    vis_dirs   (D, 3)            unit directions (Fibonacci sphere) of the visibility test
    visibility (N, ceil(D/8)) uint8   np.packbits over D (bit order big): 1 = unoccluded;
                                 directions below the hit triangle's plane are not cast
                                 and are 1 (core.raycast.visibility)
    photos     (P,) str          view names
    nbins      () int            number of normal bins

Near field (`Conf.near_field`; core.nearfield): every direction occluded above the
hit triangle's plane, one entry per (sample, direction), grouped by sample (K entries):

    near_ptr       (N + 1,) int64   the entries of sample i are near_ptr[i]:near_ptr[i+1]
    near_dir       (K,) int16       index into vis_dirs
    near_object    (K,) bool        the direction hits the object itself (else context)
    near_radiance  (K, 3)           context: the radiance the photos measure over the cell (mean of
                                    near_rays_per_cell rays; on linearize's reduced copies,
                                    linear/reduced/, where it wrote them)
                                    (diffuse assumption, core.nearfield); object: NaN
    near_obj_position (K_o, 3)      the object hits (near_object order): position,
    near_obj_normal   (K_o, 3)      shading normal,
    near_obj_visibility (K_o, ceil(D/8)) uint8  and their own visibility, packed as above

OUT/gather/maps/<view>.npz (uncompressed; core.viewmap writes and reads it): per-pixel geometry of the
view on its traced grid (h, w), every t-th row and column of the linear photo (H, W) from 0
(`Conf.trace_max_pixels`, `Conf.trace_oversample`); stride () int64 t, size (2,) int64 (H, W);
on the grid: position, normal (h, w, 3) float32, NaN off the object; view (h, w, 3) float32,
unit, towards the camera, everywhere; uv (h, w, 2) float32, NaN off the object or without
UVs; face (h, w) int32, -1 off the object; bool masks hit (any mesh), object (the object is
the first hit), edge, clipped, grazing, valid (a sample candidate: object and none of the
three); downscale () float64, linear's factor. With `Conf.map_visibility_stride` s > 0 also
the per-pixel visibility for the re-renders: vis_dirs (D, 3) float32 (the same directions as
samples.npz), visibility (M, ceil(D/8)) uint8 packed as in samples.npz, and vis_index (h, w)
int32, the row of `visibility` of each object pixel (-1 off the object). Visibility is cast
once per anchor: the node of the grid's every s-th row and column (0, s, 2s, ...) nearest
the pixel when that node is on the object, else the pixel itself (the object's outline keeps
its own rays), so an object pixel's point is at most s/sqrt(2) grid steps from where its
visibility was cast; s = 0 writes none of the three keys.

OUT/gather/gather.json: the stage record with counts per mask (of the traced grid's pixels),
totals and per view (with its trace_stride).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from core.camera import Camera, intrinsic_matrix, load_cameras, unproject
from core.capture import Capture
from core.errors import CaptureError, StageError
from core.copies import current_copy, read_reduced
from core.nearfield import ContextRadiance, cell_rays, object_hit_attributes, trace_occluded
from core.raycast import Scene, cast_rays, fibonacci_sphere, load_scene, surface_attributes, visibility
from core.samplefile import write_samples
from core.viewmap import write_view_map
from core.stage import StageResult, fingerprint, log, progress, up_to_date, write_record
from core.linear import LinearImage, linear_header, read_linear, read_rgb

STAGE = "gather"


def check_conf(conf: "Conf") -> None:
    """Refuse options that cannot work, naming the option."""
    where = "gather options"
    if conf.stride < 1:
        raise CaptureError(f"{where}: stride must be >= 1, got {conf.stride}")
    if conf.trace_max_pixels < 1:
        raise CaptureError(f"{where}: trace_max_pixels must be >= 1, got {conf.trace_max_pixels}")
    if conf.trace_oversample < 0:
        raise CaptureError(f"{where}: trace_oversample must be >= 0 (0 = off), got {conf.trace_oversample}")
    if not -1.0 <= conf.min_cos_view < 1.0:
        raise CaptureError(f"{where}: min_cos_view must lie in [-1, 1), got {conf.min_cos_view}")
    if conf.edge_depth_jump <= 0:
        raise CaptureError(f"{where}: edge_depth_jump must be > 0, got {conf.edge_depth_jump}")
    if conf.visibility_dirs < 1:
        raise CaptureError(f"{where}: visibility_dirs must be >= 1, got {conf.visibility_dirs}")
    if conf.shadow_offset <= 0:
        raise CaptureError(f"{where}: shadow_offset must be > 0, got {conf.shadow_offset}")
    if conf.normal_bands < 1:
        raise CaptureError(f"{where}: normal_bands must be >= 1, got {conf.normal_bands}")
    if conf.budget < 2 * conf.normal_bands ** 2:
        raise CaptureError(f"{where}: budget {conf.budget} is below the number of normal bins "
                           f"{2 * conf.normal_bands ** 2}; raise it or lower normal_bands")
    if conf.ray_chunk < 1:
        raise CaptureError(f"{where}: ray_chunk must be >= 1, got {conf.ray_chunk}")
    if conf.near_rays_per_cell < 1:
        raise CaptureError(f"{where}: near_rays_per_cell must be >= 1, got {conf.near_rays_per_cell}")
    if conf.near_tolerance <= 0:
        raise CaptureError(f"{where}: near_tolerance must be > 0, got {conf.near_tolerance}")
    if conf.map_visibility_stride < 0:
        raise CaptureError(f"{where}: map_visibility_stride must be >= 0 (0 = off), got {conf.map_visibility_stride}")


@dataclass(frozen=True)
class Conf:
    """Options of the gather stage."""

    stride: int = 1
    """Take every stride-th pixel in rows and columns as a sample candidate (maps stay at the
    traced grid's size); on a view traced at stride t (trace_max_pixels), every ceil(stride / t)-th
    node of its grid."""
    trace_max_pixels: int = 4_000_000
    """A view of more pixels is traced on every t-th pixel in rows and columns, t the least
    integer bringing it to at most this many: its masks, sample candidates and maps are on that
    grid, and each sample keeps its full-resolution pixel and reads the photo there. The sample
    budget is met many times over at this size, and a 24 MP photo's per-pixel geometry at full
    size is over a gigabyte per view."""
    trace_oversample: float = 8.0
    """And a view is traced no finer than its share of the sample budget needs: t is raised
    to the largest stride at which the view still offers this many times budget / views
    object pixels (counted on a TRACE_PROBE-pixel grid first), so that the traced pixels
    follow the budget, not the photo's size (bench/README.md "gather_grid" measures the
    answers against the stride). 0: trace_max_pixels alone decides."""
    min_cos_view: float = 0.2
    """Grazing mask: samples with shading n.v below this (0.2 = 78.5 deg from the normal) are dropped."""
    edge_depth_jump: float = 8.0
    """Edge mask: a neighbour's depth differing by more than this many pixel footprints
    (depth / focal length) is a discontinuity; 8 footprints is a surface slope of 83 deg."""
    visibility_dirs: int = 128
    """D, the number of Fibonacci directions of the per-sample visibility test."""
    shadow_offset: float = 1e-4
    """Shadow rays start this far along the normal, as a fraction of the object's bounding-box diagonal."""
    normal_bands: int = 16
    """n_z of the equal-area normal binning: nbins = 2 n_z^2 (16 -> 512 bins of 0.0245 sr)."""
    budget: int = 200_000
    """Most samples kept, stratified by normal bin then photo; at least nbins."""
    seed: int = 0
    """Seed of the stratified subsample's random keys."""
    ray_chunk: int = 1 << 20
    """Rays cast per batch: bounds the temporary memory of a 24 MP photo."""
    near_field: bool = True
    """Trace the occluded directions of every sample to the surface they hit and measure the
    context surfaces' radiance in the photos (module docstring, core.nearfield), so that
    estimate lights the object by its surroundings too, not by the distant map alone."""
    near_rays_per_cell: int = 5
    """Rays over each occluded direction's cell whose measured context radiance is averaged
    (core.nearfield.cell_rays): one ray reads one point of a textured card, which a
    glossy lobe sees as blotches in the re-renders (bench/README.md "nearfield")."""
    near_tolerance: float = 2e-3
    """A context hit point counts as seen by a photo when the camera ray towards it first
    hits its mesh within this fraction of the object's bounding-box diagonal of it."""
    near_max_unseen: float = 0.5
    """Warn when more than this fraction of the context points the object sees is in no
    photo: those are given their mesh's mean radiance over the points photos do see, so
    beyond this fraction the near field is more assumed than read from the photos."""
    map_visibility_stride: int = 2
    """Per-pixel visibility in maps/<view>.npz (for occlusion-aware re-renders) is cast on
    the grid of every s-th pixel of the object (module docstring); 0 leaves it out. 2 keeps
    most of the re-renders' gain on occluded normals at a fraction of the shadow rays of
    every pixel (bench/README.md, "stages", measures both)."""

    def __post_init__(self) -> None:
        check_conf(self)


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(stride=2, visibility_dirs=64, budget=50_000, normal_bands=12),
    "full": Conf(visibility_dirs=256, budget=1_000_000, normal_bands=24),
}


# --- normal bins ---------------------------------------------------------------------------

def _bands(nbins: int) -> int:
    n_z = int(round(np.sqrt(nbins / 2)))
    if 2 * n_z * n_z != nbins:
        raise ValueError(f"nbins must be 2 n_z^2 for an integer n_z, got {nbins}")
    return n_z


def normal_bin(normals: np.ndarray, nbins: int) -> np.ndarray:
    """Equal-area bin of unit normals (..., 3) -> (...) int32 in [0, nbins) (module docstring)."""
    n_z = _bands(nbins)
    z = np.clip(normals[..., 2], -1.0, 1.0)
    band = np.minimum((0.5 * (1.0 - z) * n_z).astype(np.int64), n_z - 1)
    phi = np.mod(np.arctan2(normals[..., 1], normals[..., 0]), 2 * np.pi)
    sector = np.minimum((phi / (2 * np.pi) * 2 * n_z).astype(np.int64), 2 * n_z - 1)
    return (band * 2 * n_z + sector).astype(np.int32)


def bin_centres(nbins: int) -> np.ndarray:
    """(nbins, 3) unit directions at the middle of each bin (mid-z, mid-phi)."""
    n_z = _bands(nbins)
    z = 1.0 - (np.arange(n_z) + 0.5) * 2.0 / n_z
    phi = (np.arange(2 * n_z) + 0.5) * np.pi / n_z
    z, phi = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1).reshape(nbins, 3)


# --- stratified allocation -------------------------------------------------------------------

def water_fill(counts: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Per row m, the level mu_m with sum_k min(counts[m, k], mu_m) = targets[m].

    counts (M, K) >= 0, targets (M,) with 0 <= target <= row sum. Returns (M,) float64.
    """
    c = np.sort(np.asarray(counts, dtype=np.float64), axis=1)
    m, k = c.shape
    targets = np.asarray(targets, dtype=np.float64)
    below = np.concatenate([np.zeros((m, 1)), np.cumsum(c, axis=1)[:, :-1]], axis=1)
    filled = below + (k - np.arange(k)) * c  # sum of min(counts, c[:, i]) for each i
    i = np.minimum((filled < targets[:, None]).sum(axis=1), k - 1)
    rows = np.arange(m)
    level = (targets - below[rows, i]) / (k - i)
    return np.maximum(level, c[rows, i - 1] * (i > 0))


def _largest_remainder(shares: np.ndarray, totals: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """Integers (M, K) near `shares` with row sums `totals`, none above `caps`."""
    base = np.floor(shares)
    deficit = np.maximum(totals - base.sum(axis=1), 0).astype(np.int64)
    frac = np.where(base < caps, shares - base, -1.0)
    order = np.argsort(-frac, axis=1, kind="stable")
    rank = np.empty_like(order)
    np.put_along_axis(rank, order, np.arange(shares.shape[1])[None, :].repeat(len(shares), 0), axis=1)
    extra = (rank < deficit[:, None]) & (base < caps)
    return (base + extra).astype(np.int64)


def stratified_allocation(counts: np.ndarray, budget: int) -> np.ndarray:
    """How many samples each (bin, photo) cell keeps: counts (nbins, P) int -> (nbins, P) int.

    Water-filling between bins, then between the photos of each bin (module docstring);
    the result sums to min(budget, counts.sum()) and never exceeds counts.
    """
    counts = np.asarray(counts, dtype=np.int64)
    if counts.sum() <= budget:
        return counts.copy()
    per_bin = counts.sum(axis=1)
    level = water_fill(per_bin[None, :], np.array([budget]))[0]
    bin_alloc = _largest_remainder(np.minimum(per_bin, level)[None, :], np.array([budget]), per_bin[None, :])[0]
    mu = water_fill(counts, bin_alloc)
    return _largest_remainder(np.minimum(counts, mu[:, None]), bin_alloc, counts)


KEY_BITS = 40
"""Random keys of the reservoirs are uniform integers below 2^40 (ties, broken by
arrival order, are about n^2 / 2^41: ~100 among 16 M candidates of one bin); cells
(bin * photos + photo) take the 23 bits above them."""


class SampleReservoir:
    """Bottom-k random-key reservoirs per (normal bin, photo) cell, bounded by the budget.

    After each photo the store is cut to the current allocation. An allocation below a
    cell's count can only shrink as more photos arrive (more samples lower every water
    level), so keeping the k smallest keys is exactly a uniform random subset of the
    final size; largest-remainder rounding may ask a cell for one more sample than it
    still holds, and the weight then uses the number actually kept.
    """

    def __init__(self, nbins: int, nphotos: int, budget: int, seed: int = 0):
        self.nbins, self.nphotos, self.budget = nbins, nphotos, budget
        self.counts = np.zeros((nbins, nphotos), dtype=np.int64)
        self.store: dict[str, np.ndarray] = {}
        self.rng = np.random.default_rng(seed)

    def add(self, photo: int, bins: np.ndarray, fetch: Callable[[np.ndarray], dict[str, np.ndarray]]) -> None:
        """Add one photo's candidates: their normal bins (n,) int, and `fetch(index)` giving
        the other per-sample arrays for the candidates at `index` (only the survivors are
        fetched, so a 24 MP photo never holds all its samples' attributes at once)."""
        bins = np.asarray(bins, dtype=np.int32)
        self.counts[:, photo] += np.bincount(bins, minlength=self.nbins)
        keep = stratified_allocation(self.counts, self.budget)
        keys = self.rng.integers(0, 1 << KEY_BITS, len(bins), dtype=np.int64)
        photos = np.full(len(bins), photo, dtype=np.int32)
        chosen = self._bottom_k(bins, photos, keys, keep)
        new = dict(fetch(chosen), bin=bins[chosen], photo=photos[chosen], key=keys[chosen])
        if self.store:
            new = {k: np.concatenate([self.store[k], new[k]]) for k in new}
            survivors = self._bottom_k(new["bin"], new["photo"], new["key"], keep)
            new = {k: v[survivors] for k, v in new.items()}
        self.store = new

    def _bottom_k(self, bins: np.ndarray, photos: np.ndarray, keys: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """Indices of the keep[bin, photo] smallest keys of every cell."""
        cell = bins.astype(np.int64) * self.nphotos + photos
        # One int64 sort on (cell, key) packed: lexsort's two passes cost GBs at 16 M candidates.
        order = np.argsort((cell << KEY_BITS) | keys, kind="stable")
        cell = cell[order]
        first = np.searchsorted(cell, np.arange(self.nbins * self.nphotos))
        rank = np.arange(len(order)) - first[cell]
        return np.sort(order[rank < keep.ravel()[cell]])

    def result(self) -> dict[str, np.ndarray]:
        """The kept samples with `weight` = cell count / cell samples kept."""
        if not self.store:
            return {}
        cell = self.store["bin"].astype(np.int64) * self.nphotos + self.store["photo"]
        kept = np.bincount(cell, minlength=self.nbins * self.nphotos)
        out = {k: v for k, v in self.store.items() if k != "key"}
        out["weight"] = (self.counts.ravel()[cell] / kept[cell]).astype(np.float32)
        return out


# --- tracing ---------------------------------------------------------------------------------

TRACE_PROBE = 16
"""The grid step (pixels) of the trace that counts a view's object pixels for trace_oversample."""


def trace_stride(height: int, width: int, max_pixels: int) -> int:
    """The least t >= 1 with ceil(height / t) * ceil(width / t) <= max_pixels."""
    t = max(1, int(np.ceil(np.sqrt(height * width / max_pixels))) - 1)
    while -(-height // t) * -(-width // t) > max_pixels:
        t += 1
    return t


def budget_stride(object_pixels: float, wanted: float) -> int:
    """The largest t >= 1 at which `object_pixels` (at stride 1) still number `wanted`:
    floor(sqrt(object_pixels / wanted)); 1 when wanted <= 0."""
    if wanted <= 0 or object_pixels <= wanted:
        return 1
    return max(1, int(np.floor(np.sqrt(object_pixels / wanted))))


def view_stride(camera: Camera, scene: Scene, conf: Conf, views: int) -> int:
    """The traced grid's step for one view: trace_max_pixels's, raised by trace_oversample's."""
    t = trace_stride(camera.height, camera.width, conf.trace_max_pixels)
    wanted = conf.trace_oversample * conf.budget / max(views, 1)
    if wanted <= 0 or camera.height * camera.width <= wanted:
        return t
    probe = trace_view(camera, scene, conf, TRACE_PROBE)
    return max(t, budget_stride(float(probe["object"].sum()) * TRACE_PROBE ** 2, wanted))


def camera_ray_grid(camera: Camera, stride: int = 1) -> np.ndarray:
    """Camera-frame unit ray directions (h, w, 3) float32 through the centres of every
    stride-th pixel (rows and columns from 0), through the camera model's distortion.

    Depends only on the intrinsics, so views sharing a camera share it: undistortion is
    the costliest part of tracing a view.
    """
    rows = np.arange(0, camera.height, stride)
    cols = np.arange(0, camera.width, stride)
    out = np.empty((len(rows), len(cols), 3), np.float32)
    rows_per_chunk = max(1, (1 << 20) // max(len(cols), 1))
    for r0 in range(0, len(rows), rows_per_chunk):
        u, v = np.meshgrid(cols + 0.5, rows[r0:r0 + rows_per_chunk] + 0.5)
        out[r0:r0 + rows_per_chunk] = unproject(camera.model, camera.params, np.stack([u, v], -1))
    return out


def trace_view(camera: Camera, scene: Scene, conf: Conf, stride: int = 1,
               ray_grid: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-pixel geometry of one view: one ray per pixel centre (every stride-th pixel).

    camera: its width/height/params must be those of the image the pixels index.
    ray_grid: `camera_ray_grid(camera, stride)`, when already computed for these intrinsics.
    Returns arrays over the (h, w) grid rows = arange(0, H, stride), cols likewise:
    position, normal (shading), view (h, w, 3) float32 (NaN off the object; view, towards
    the camera, everywhere), uv (h, w, 2) float32, face (h, w) int32 (-1), front (h, w)
    bool (the hit triangle's geometric normal faces the camera),
    depth (h, w) float32 (inf: no hit), bool hit, object, edge (module docstring), and
    rows (h,), cols (w,) int64: the pixel indices of the grid.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    rows = np.arange(0, camera.height, stride)
    cols = np.arange(0, camera.width, stride)
    h, w = len(rows), len(cols)
    out = {
        "position": np.full((h, w, 3), np.nan, np.float32),
        "normal": np.full((h, w, 3), np.nan, np.float32),
        "view": np.empty((h, w, 3), np.float32),
        "uv": np.full((h, w, 2), np.nan, np.float32),
        "face": np.full((h, w), -1, np.int32),
        "depth": np.full((h, w), np.inf, np.float32),
        "hit": np.zeros((h, w), bool),
        "object": np.zeros((h, w), bool),
        "front": np.zeros((h, w), bool),
    }
    if ray_grid is None:
        ray_grid = camera_ray_grid(camera, stride)
    if ray_grid.shape != (h, w, 3):
        raise ValueError(f"ray_grid has shape {ray_grid.shape}, expected {(h, w, 3)} for this camera and stride")
    origin, rotation = camera.centre, camera.rotation.astype(np.float32)
    rows_per_chunk = max(1, conf.ray_chunk // max(w, 1))
    for r0 in range(0, h, rows_per_chunk):
        rr = rows[r0:r0 + rows_per_chunk]
        # x_world = R^T x_cam, i.e. row vectors times R; einsum, as (N,3)@(3,3) is slow in numpy.
        dirs = np.einsum("ij,jk->ik", ray_grid[r0:r0 + len(rr)].reshape(-1, 3), rotation)
        hits = cast_rays(scene, origin, dirs)
        block = (slice(r0, r0 + len(rr)), slice(None))
        shape = (len(rr), w)
        out["view"][block] = (-dirs).reshape(*shape, 3)
        out["depth"][block] = hits["t"].reshape(shape)
        out["hit"][block] = (hits["geometry"] >= 0).reshape(shape)
        on = hits["geometry"] == scene.object_id
        out["object"][block] = on.reshape(shape)
        if not on.any():
            continue
        attrs = surface_attributes(scene.mesh, hits["face"][on], hits["bary"][on])
        sub_r, sub_c = np.nonzero(on.reshape(shape))
        sub_r = sub_r + r0
        for key in ("position", "normal", "uv"):
            out[key][sub_r, sub_c] = attrs[key]
        out["front"][sub_r, sub_c] = np.einsum("ij,ij->i", attrs["geometric"], -dirs[on]) > 0
        out["face"][sub_r, sub_c] = hits["face"][on]
    focal = float(np.mean(np.diag(intrinsic_matrix(camera.model, camera.params))[:2]))
    out["edge"] = boundary_pixels(out["object"], out["depth"], conf.edge_depth_jump * stride / focal)
    out["rows"], out["cols"] = rows, cols
    return out


def boundary_pixels(on_object: np.ndarray, depth: np.ndarray, relative_jump: float) -> np.ndarray:
    """Object pixels (h, w) whose 3x3 neighbourhood leaves the object or jumps in depth.

    on_object (h, w) bool; depth (h, w) ray length; a neighbour is a discontinuity when
    |depth_nb - depth| > relative_jump * depth. Outside the image counts as a copy of the
    border pixel (the footprint there is unknown, not known to cross the boundary).
    """
    obj = np.pad(on_object, 1, mode="edge")
    dep = np.pad(np.where(on_object, depth, np.inf), 1, mode="edge")
    h, w = on_object.shape
    edge = np.zeros((h, w), bool)
    centre = dep[1:-1, 1:-1]
    limit = relative_jump * centre
    with np.errstate(invalid="ignore"):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                nb_obj = obj[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
                nb_dep = dep[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
                edge |= ~nb_obj | (np.abs(nb_dep - centre) > limit)
    return edge & on_object


def visibility_anchors(on_object: np.ndarray, stride: int) -> np.ndarray:
    """Flat pixel index (h, w) int64 whose visibility each object pixel uses, -1 off the object.

    The nearest node (rows, cols multiples of `stride`, the last node of each axis for the
    pixels past it) when that node is on the object, else the pixel itself.
    """
    h, w = on_object.shape
    rows, cols = np.arange(h), np.arange(w)
    node_r = np.minimum((rows + stride // 2) // stride * stride, (h - 1) // stride * stride)
    node_c = np.minimum((cols + stride // 2) // stride * stride, (w - 1) // stride * stride)
    node = node_r[:, None] * w + node_c[None, :]
    own = rows[:, None] * w + cols[None, :]
    anchor = np.where(on_object.ravel()[node], node, own)
    return np.where(on_object, anchor, -1)


def map_visibility(scene: Scene, tr: dict[str, np.ndarray], dirs: np.ndarray, offset: float, stride: int,
                   chunk_rays: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Visibility of a view's object pixels over `dirs` (D, 3), cast at `visibility_anchors`.

    tr: trace_view's output (position, face, object), on its grid. offset: shadow-ray start
    along the geometric normal, mesh units. Returns packed bits (M, ceil(D/8)) uint8 (as
    `core.raycast.visibility`) for the M distinct anchors, and index (h, w) int32: each
    object pixel's row of them, -1 off the object.
    """
    anchors = visibility_anchors(tr["object"], stride)
    on = anchors >= 0
    unique, inverse = np.unique(anchors[on], return_inverse=True)
    points = tr["position"].reshape(-1, 3)[unique].astype(np.float64)
    geometric = scene.mesh.face_normals[tr["face"].ravel()[unique]]
    bits = visibility(scene, points, geometric, dirs, offset, chunk_rays)
    index = np.full(anchors.shape, -1, np.int32)
    index[on] = inverse.astype(np.int32)
    return bits, index


# --- inputs ------------------------------------------------------------------------------------

def match_views(capture: Capture, cameras: list[Camera]) -> tuple[list[tuple[str, Camera]], list[str]]:
    """Pair registered cameras with the capture's views (by photo path, else by name)."""
    by_photo = {v.photo: v.name for v in capture.views}
    names = {v.name for v in capture.views}
    pairs, warnings, seen = [], [], set()
    for cam in cameras:
        name = by_photo.get(cam.photo)
        if name is None:
            stem = Path(cam.photo)
            name = stem.stem if stem.stem in names else stem.name if stem.name in names else None
        if name is None:
            warnings.append(f"cameras.json: photo {cam.photo!r} is not a view of the capture; ignored")
            continue
        if not cam.registered:
            warnings.append(f"view {name}: not registered; not gathered")
            continue
        if name in seen:
            raise CaptureError(f"cameras.json: view {name!r} appears twice; keep one entry per photo")
        seen.add(name)
        pairs.append((name, cam))
    return pairs, warnings


# --- the stage ---------------------------------------------------------------------------------

_SAMPLE_KEYS = ("position", "normal", "view", "radiance", "variance", "uv", "photo", "pixel", "face", "bin",
                "weight")


def _view_masks(tr: dict[str, np.ndarray], lin: LinearImage, min_cos_view: float) -> dict[str, np.ndarray]:
    obj = tr["object"]
    finite = np.isfinite(lin.rgb).all(-1) & np.isfinite(lin.variance).all(-1)
    clipped = obj & ~(lin.mask & finite)
    with np.errstate(invalid="ignore"):
        cos_view = np.einsum("ijk,ijk->ij", tr["normal"], tr["view"])
    grazing = obj & ~((cos_view >= min_cos_view) & tr["front"])
    valid = obj & ~clipped & ~grazing & ~tr["edge"]
    return {"clipped": clipped, "grazing": grazing, "valid": valid, "backfacing": obj & ~tr["front"]}


def _on_grid(rows: LinearImage, t: int) -> LinearImage:
    """The photo at the traced grid's nodes (every t-th pixel; views, not copies) from its
    rows 0, t, 2t, ... (read_linear's rows)."""
    if t == 1:
        return rows
    return dataclasses.replace(rows, rgb=rows.rgb[:, ::t], mask=rows.mask[:, ::t], variance=rows.variance[:, ::t])


def _add_view(reservoir: SampleReservoir, photo: int, tr: dict[str, np.ndarray], lin: LinearImage,
              valid: np.ndarray, stride: int, nbins: int, chunk: int) -> int:
    """Offer one photo's valid grid nodes (every stride-th; `lin` and `valid` on trace_view's
    grid) to the reservoir, each with its full-resolution pixel; return how many."""
    candidates = valid.copy()
    if stride > 1:
        grid = np.zeros_like(candidates)
        grid[::stride, ::stride] = True
        candidates &= grid
    flat = np.flatnonzero(candidates)
    width = candidates.shape[1]
    rows, cols = tr["rows"], tr["cols"]

    def fetch(index: np.ndarray) -> dict[str, np.ndarray]:
        fi = flat[index]
        picked = {key: src.reshape(-1, src.shape[-1])[fi] for key, src in (
            ("position", tr["position"]), ("normal", tr["normal"]), ("view", tr["view"]),
            ("radiance", lin.rgb), ("variance", lin.variance), ("uv", tr["uv"]))}
        picked["face"] = tr["face"].ravel()[fi]
        picked["pixel"] = np.stack([rows[fi // width], cols[fi % width]], -1).astype(np.int32)
        return picked

    normals = tr["normal"].reshape(-1, 3)
    # Bins in chunks: float64 temporaries of 16 M candidates at once would take GBs.
    bins = np.concatenate([normal_bin(normals[flat[i:i + chunk]].astype(np.float64), nbins)
                           for i in range(0, len(flat), chunk)] or [np.zeros(0, np.int32)])
    reservoir.add(photo, bins, fetch)
    return int(len(flat))


def run(conf: Conf, capture: Capture, out_dir: Path, force: bool = False) -> StageResult:
    """Gather samples.npz, maps/<view>.npz and gather.json under out_dir/gather."""
    out_dir = Path(out_dir)
    gather_dir = out_dir / "gather"
    cameras_path = out_dir / "cameras.json"
    if not cameras_path.is_file():
        raise CaptureError(f"{cameras_path}: missing; run the pose and register stages first "
                           f"(or give [poses] path in capture.toml)")
    pairs, warnings = match_views(capture, load_cameras(cameras_path))
    if not pairs:
        raise StageError(f"{cameras_path}: no registered camera matches a view of {capture.root}; "
                         f"nothing to gather")
    linear_paths = [out_dir / "linear" / f"{name}.exr" for name, _ in pairs]
    if not any(path.is_file() for path in linear_paths):
        raise CaptureError(f"{out_dir / 'linear'}: no linear/<view>.exr for any registered view; "
                           f"run the linearize stage first")
    for (name, _), path in zip(pairs, linear_paths):
        if not path.is_file():  # linearize skips photos it cannot trust, and says why in its record
            warnings.append(f"{path}: missing (see linear/linearize.json); view {name} not gathered")
    pairs, linear_paths = zip(*[(pair, path) for pair, path in zip(pairs, linear_paths) if path.is_file()])
    # Decided once: the near field reads the very copies the fingerprint hashed.
    copies = [current_copy(path) for path in linear_paths]
    fp = fingerprint(conf, [cameras_path, capture.mesh, *capture.context, *linear_paths,
                            *(copy for copy in copies if copy is not None)])
    record = gather_dir / f"{STAGE}.json"
    if not force:
        done = up_to_date(record, fp, out_dir)
        if done is not None:
            return done

    scene = load_scene(capture.mesh, capture.context)
    warnings += scene.notes
    nbins = 2 * conf.normal_bands ** 2
    names = [name for name, _ in pairs]
    reservoir = SampleReservoir(nbins, len(pairs), conf.budget, conf.seed)
    totals = dict.fromkeys(("pixels", "object", "clipped", "grazing", "edge", "valid", "candidates",
                            "backfacing"), 0)
    per_view, outputs = [], {}
    trace_seconds = 0.0
    ray_grids: dict[tuple, np.ndarray] = {}  # per distinct intrinsics: the views of one camera share it
    dirs = fibonacci_sphere(conf.visibility_dirs)
    offset = conf.shadow_offset * scene.mesh.diagonal
    map_vis_seconds = 0.0
    for p, ((name, cam), path) in enumerate(progress(zip(pairs, linear_paths), "gather", len(pairs), "view")):
        width, height, downscale = linear_header(path)
        view_cam = cam if downscale == 1 else cam.scaled(downscale)
        if (view_cam.height, view_cam.width) != (height, width):
            raise CaptureError(
                f"{path}: image is {width}x{height} but cameras.json gives "
                f"{cam.width}x{cam.height} for {cam.photo} (downscale {downscale:g} -> "
                f"{view_cam.width}x{view_cam.height}); re-run linearize or fix cameras.json")
        t0 = time.perf_counter()
        t = view_stride(view_cam, scene, conf, len(pairs))
        intrinsics = (view_cam.model, tuple(view_cam.params), view_cam.width, view_cam.height, t)
        if intrinsics not in ray_grids:
            ray_grids = {intrinsics: camera_ray_grid(view_cam, t)}  # keep one: photos are usually sorted by camera
        tr = trace_view(view_cam, scene, conf, t, ray_grids[intrinsics])
        trace_seconds += time.perf_counter() - t0
        # Only the traced grid's rows are read: a t-th of the photo.
        grid_lin = _on_grid(read_linear(path, rows=slice(None, None, t)), t)
        masks = _view_masks(tr, grid_lin, conf.min_cos_view)
        n_candidates = _add_view(reservoir, p, tr, grid_lin, masks["valid"], -(-conf.stride // t), nbins,
                                 conf.ray_chunk)
        size = (height, width)
        del grid_lin
        vis_keys = {}
        if conf.map_visibility_stride > 0:
            t0 = time.perf_counter()
            bits, index = map_visibility(scene, tr, dirs, offset, conf.map_visibility_stride, conf.ray_chunk)
            map_vis_seconds += time.perf_counter() - t0
            vis_keys = {"vis_dirs": dirs.astype(np.float32), "visibility": bits, "vis_index": index}
        map_path = gather_dir / "maps" / f"{name}.npz"
        write_view_map(map_path, tr, vis_keys, masks["clipped"], masks["grazing"], masks["valid"], downscale,
                       stride=t, size=size)
        outputs[f"maps/{name}"] = str(map_path.relative_to(out_dir))
        counts = {"pixels": int(tr["object"].size), "object": int(tr["object"].sum()),
                  "clipped": int(masks["clipped"].sum()), "grazing": int(masks["grazing"].sum()),
                  "edge": int(tr["edge"].sum()), "valid": int(masks["valid"].sum()), "candidates": n_candidates,
                  "backfacing": int(masks["backfacing"].sum())}
        for k in totals:
            totals[k] += counts[k]
        per_view.append({"view": name, "photo": cam.photo, "downscale": downscale, "trace_stride": t, **counts})
        del tr, masks

    samples = reservoir.result()
    if not samples or len(samples["bin"]) == 0:
        raise StageError(f"gather: no valid samples in {len(pairs)} photo(s) (object pixels {totals['object']}, "
                         f"clipped {totals['clipped']}, grazing {totals['grazing']}, edge {totals['edge']}); "
                         f"check the poses (cameras.json) and linearize's masks")
    order = np.lexsort((samples["pixel"][:, 1], samples["pixel"][:, 0], samples["photo"], samples["bin"]))
    samples = {k: v[order] for k, v in samples.items()}
    t0 = time.perf_counter()
    geometric = scene.mesh.face_normals[samples["face"]]
    vis = visibility(scene, samples["position"].astype(np.float64), geometric, dirs, offset, conf.ray_chunk)
    vis_seconds = time.perf_counter() - t0
    n = len(samples["bin"])
    near_keys, near_metrics = {}, {}
    if conf.near_field:
        t0 = time.perf_counter()
        near_keys, near_metrics = _near_field(conf, scene, samples["position"].astype(np.float64), geometric,
                                              dirs, offset, vis, pairs, linear_paths, copies, warnings)
        near_metrics["near_field_seconds"] = time.perf_counter() - t0
    samples_path = gather_dir / "samples.npz"
    write_samples(samples_path, {k: samples[k] for k in _SAMPLE_KEYS}, vis_dirs=dirs.astype(np.float32),
                  visibility=vis, photos=np.array(names, dtype=str), nbins=np.array(nbins), **near_keys)
    outputs["samples"] = str(samples_path.relative_to(out_dir))

    free = np.unpackbits(vis, axis=1, count=conf.visibility_dirs).astype(bool)
    above = geometric @ dirs.T > 0  # as in visibility()
    occluded = (above & ~free).any(axis=1)
    bins_gathered = int((reservoir.counts.sum(1) > 0).sum())
    bins_kept = int(np.unique(samples["bin"]).size)
    if totals["object"] and totals["backfacing"] > 0.5 * totals["object"]:
        warnings.append(f"{capture.mesh}: {totals['backfacing']} of {totals['object']} object pixels see the back "
                        f"of their triangle; the mesh's winding looks inward (CAPTURE.md wants outward normals)")
    result = StageResult(
        stage=STAGE, outputs=outputs,
        counts={**totals, "photos": len(pairs), "samples": n, "occluded_samples": int(occluded.sum()),
                "normal_bins": nbins, "normal_bins_gathered": bins_gathered, "normal_bins_kept": bins_kept},
        metrics={"trace_seconds": trace_seconds, "rays_per_second": totals["pixels"] / max(trace_seconds, 1e-9),
                 "visibility_seconds": vis_seconds, "map_visibility_seconds": map_vis_seconds,
                 "shadow_rays_per_second": float(above.sum()) / max(vis_seconds, 1e-9),
                 "max_weight": float(samples["weight"].max()), "mean_weight": float(samples["weight"].mean()),
                 **near_metrics},
        warnings=warnings)
    if bins_kept < bins_gathered:
        raise StageError(f"gather: {bins_gathered - bins_kept} normal bins lost all their samples in the "
                         f"subsample; raise budget")
    write_record(record, fp, result, conf=dataclasses.asdict(conf), views=per_view)
    log.info("gather: %d samples from %d photos (%d valid of %d object pixels)", n, len(pairs),
             totals["valid"], totals["object"])
    return result


def _near_field(conf: Conf, scene: Scene, points: np.ndarray, geometric: np.ndarray, dirs: np.ndarray,
                offset: float, vis: np.ndarray, pairs, linear_paths, copies, warnings: list[str]
                ) -> tuple[dict, dict]:
    """samples.npz's near_* keys (module docstring) and gather.json's near-field metrics;
    `copies` per photo its reduced copy to read instead of it, or None."""
    hits = trace_occluded(scene, points, geometric, dirs, offset, vis, conf.ray_chunk)
    k = len(hits.dirs)
    radiance = np.full((k, 3), np.nan, np.float32)
    ctx = ~hits.on_object
    metrics = {"near_entries": int(k), "near_object_entries": int(hits.on_object.sum()),
               "near_context_entries": int(ctx.sum())}
    if ctx.any():
        # Each context entry is measured over near_rays_per_cell rays across its cell.
        entry = np.nonzero(ctx)[0]
        rows = np.repeat(np.arange(len(points)), np.diff(hits.ptr))[entry]
        rays = cell_rays(dirs, conf.near_rays_per_cell)[hits.dirs[entry]]  # (E, R, 3)
        nr = rays.shape[1]
        origins = np.repeat(points[rows] + offset * geometric[rows], nr, axis=0)
        sub = cast_rays(scene, origins, rays.reshape(-1, 3).astype(np.float64))
        sub_ctx = (sub["geometry"] >= 0) & (sub["geometry"] != scene.object_id) & np.isfinite(sub["t"])
        sub_ctx[::nr] = False  # the central ray is the entry's own hit
        sub_pos = origins[sub_ctx] + sub["t"][sub_ctx, None] * rays.reshape(-1, 3)[sub_ctx]
        owner = np.concatenate([np.arange(len(entry)), np.repeat(np.arange(len(entry)), nr)[sub_ctx]])
        meas = ContextRadiance(np.concatenate([hits.position[ctx], sub_pos]),
                               np.concatenate([hits.geometry[ctx], sub["geometry"][sub_ctx]]))
        tol = conf.near_tolerance * scene.mesh.diagonal
        for (name, cam), path, copy in progress(zip(pairs, linear_paths, copies), "gather: near field", len(pairs),
                                                "view"):
            # A pixel of linearize's reduced copy, where there is one: the near field is a mean
            # over a cell many pixels wide, and the copy is a fraction of the photo to read.
            rgb, mask, downscale = read_reduced(copy) if copy is not None else read_rgb(path)
            view_cam = cam if downscale == 1 else cam.scaled(downscale)
            meas.add_view(scene, view_cam, rgb, mask, tol, conf.ray_chunk)
            del rgb, mask
        filled, seen = meas.filled()
        total = np.zeros((len(entry), 3))
        np.add.at(total, owner, filled)
        radiance[ctx] = total / np.bincount(owner, minlength=len(entry))[:, None]
        metrics["near_context_rays"] = int(len(owner))
        spread = meas.spread()
        mean = meas.mean()
        with np.errstate(invalid="ignore", divide="ignore"):
            rel = (spread / np.maximum(mean, 1e-12)).mean(axis=1)
        rel = rel[np.isfinite(rel)]
        unseen = float(1.0 - seen.mean())
        metrics.update({"near_context_unseen_fraction": unseen,
                        "near_context_photos_median": float(np.median(meas.count)),
                        "near_context_view_spread_rel_median": float(np.median(rel)) if len(rel) else None})
        if unseen > conf.near_max_unseen:
            warnings.append(f"gather: {unseen:.0%} of the context points the object sees are in no photo; "
                            f"they are given their mesh's mean radiance over the points photos see")
    keys = {"near_ptr": hits.ptr, "near_dir": hits.dirs.astype(np.int16), "near_object": hits.on_object,
            "near_radiance": radiance}
    attrs = object_hit_attributes(scene, hits)
    obj_vis = (visibility(scene, attrs["position"], attrs["geometric"], dirs, offset, conf.ray_chunk)
               if hits.on_object.any() else np.zeros((0, (len(dirs) + 7) // 8), np.uint8))
    keys.update(near_obj_position=attrs["position"].astype(np.float32),
                near_obj_normal=attrs["normal"].astype(np.float32), near_obj_visibility=obj_vis)
    return keys, metrics
