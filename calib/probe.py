"""Light probe: a photo (or bracket) of a mirror ball -> a lat-long environment map in
the world frame and photo units (../shared/CAPTURE.md, "Calibration inputs and outputs").

Geometry. Only the ratio of the ball's distance to its radius matters for the reflected
directions, so the ball is the unit sphere at distance D = 1 / sin(alpha) along the ray
through its centre, alpha being the half-angle of the cone of rays that graze it. That
cone is fitted to rays through the ball's outline (unprojected through the camera model,
so lens distortion and off-axis perspective are accounted for). For every map direction d
(camera frame), the mirror point whose normal n bisects the view ray w and d,
n = (d - w) / |d - w|, is found by bisection in the plane of the camera, the ball's
centre and d (a fixed-point iteration on n fails to converge towards the rim:
bench/README.md, "calib"), projected into the photo and
sampled bilinearly. The map is divided by the ball's reflectance.

Mask. The region behind the ball is seen at grazing incidence, squeezed into the rim of
the ball's image; directions whose incidence angle on the ball exceeds
`max_incidence_deg` (the blind spot, a cone of half-angle 180 - 2 max_incidence_deg
around the direction straight behind the ball) or whose sample lies within `rim_px` of
the outline, outside the photo or on an invalid pixel, get mask 0. Their RGB is filled
by inpainting (OpenCV Telea) so the map can serve as lighting; the mask says what was
measured.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.camera import check_model, project, unproject
from core.errors import CaptureError, StageError
from core.files import write_exr
from core.reflect.latlong import latlong_solid_angles

from .photos import find_photos, linearize, shrink_for_detection

log = logging.getLogger("pipeline.calib.probe")


@dataclass(frozen=True)
class ProbeSpec:
    """probe.toml (CAPTURE.md, plus the ball's `reflectance`)."""

    model: str
    """COLMAP camera model of the photo."""
    params: tuple[float, ...]
    """Its parameters, full-sensor pixels."""
    R: np.ndarray
    """(3, 3) world-to-camera rotation; identity when [pose] is absent (camera frame = world)."""
    t: np.ndarray
    """(3,) world-to-camera translation (unused for a distant map, kept for the record)."""
    center_px: tuple[float, float] | None
    """The ball's centre in COLMAP pixels, or None to detect it."""
    radius_px: float | None
    """The ball's radius in pixels, or None to detect it."""
    reflectance: float | None
    """The mirror's reflectance (chrome: 0.6-0.8); None when probe.toml does not say."""


def _numbers(value, shape, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaptureError(f"{where}: expected numbers, got {value!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        what = f"{' x '.join(map(str, shape))} finite numbers" if shape else "a finite number"
        raise CaptureError(f"{where}: expected {what}, got {value!r}")
    return arr


def load_probe_toml(path: Path) -> ProbeSpec:
    """Parse and validate probe.toml."""
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: missing. A probe folder needs probe.toml with [camera] model and "
                           f"params (see CAPTURE.md)")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaptureError(f"{path}: not valid TOML ({exc})") from None
    allowed = {"camera": {"model", "params"}, "pose": {"R", "t"}, "ball": {"center_px", "radius_px", "reflectance"}}
    for table, keys in data.items():
        if table not in allowed:
            raise CaptureError(f"{path}: unknown table [{table}]; valid tables are {', '.join(allowed)}")
        if not isinstance(keys, dict):
            raise CaptureError(f"{path}: {table} must be a table")
        unknown = sorted(set(keys) - allowed[table])
        if unknown:
            raise CaptureError(f"{path} [{table}]: unknown key(s) {', '.join(unknown)}; valid keys are "
                               f"{', '.join(sorted(allowed[table]))}")
    camera = data.get("camera", {})
    if "model" not in camera or "params" not in camera:
        raise CaptureError(f"{path} [camera]: give model and params (COLMAP model, full-sensor pixels)")
    params = check_model(camera["model"], camera["params"], f"{path} [camera]")
    pose = data.get("pose", {})
    R = _numbers(pose.get("R", np.eye(3).tolist()), (3, 3), f"{path} [pose] R")
    t = _numbers(pose.get("t", [0, 0, 0]), (3,), f"{path} [pose] t")
    if abs(np.linalg.det(R) - 1) > 1e-4 or np.abs(R @ R.T - np.eye(3)).max() > 1e-4:
        raise CaptureError(f"{path} [pose] R: not a rotation matrix (det {np.linalg.det(R):.6f})")
    ball = data.get("ball", {})
    if ("center_px" in ball) != ("radius_px" in ball):
        raise CaptureError(f"{path} [ball]: give both center_px and radius_px, or neither (to detect the ball)")
    center = tuple(_numbers(ball["center_px"], (2,), f"{path} [ball] center_px")) if "center_px" in ball else None
    radius = float(_numbers(ball["radius_px"], (), f"{path} [ball] radius_px")) if "radius_px" in ball else None
    if radius is not None and not radius > 0:
        raise CaptureError(f"{path} [ball] radius_px: must be positive, got {radius}")
    refl = ball.get("reflectance")
    if refl is not None:
        refl = float(_numbers(refl, (), f"{path} [ball] reflectance"))
        if not 0 < refl <= 1:
            raise CaptureError(f"{path} [ball] reflectance: must be in (0, 1], got {refl}")
    return ProbeSpec(camera["model"], tuple(params.tolist()), R, t, center, radius, refl)


# ----------------------------------------------------------------------------- kernels


def detect_ball(linear: np.ndarray, max_size: int = 2048) -> tuple[np.ndarray, float, np.ndarray]:
    """The mirror ball's outline in a linear grey image (H, W): centre (2,) in COLMAP
    pixels, radius in pixels, and the outline's edge points (M, 2) in COLMAP pixels.

    Everything works on the log image: the ball's rim mirrors the background just beside
    it, so the outline is a step by the ball's reflectance, the same in log everywhere,
    whereas in linear or tone-mapped values a bright sky beside the ball swamps it.
    OpenCV's HOUGH_GRADIENT_ALT circle transform on the log image (8-bit, 1st-99.5th
    percentile, area-averaged to at most `max_size` pixels for speed) finds the ball to a
    few pixels; the strongest radial log edge along 180
    rays then refines it to sub-pixel, first within 5 % of the radius, then within 4 px,
    with a circle fitted to the edge points (Kasa 1976).

    Raises CaptureError when no circle is found.
    """
    import cv2

    linear = np.nan_to_num(np.asarray(linear, dtype=np.float32), nan=0.0)
    floor = max(float(np.percentile(linear, 1)), 1e-12)
    log_image = np.log(np.maximum(linear, floor))
    lo, hi = np.percentile(log_image, [1, 99.5])
    log8 = (np.clip((log_image - lo) / max(hi - lo, 1e-6), 0, 1) * 255 + 0.5).astype(np.uint8)
    small, factor = shrink_for_detection(log8, max_size)
    sh, sw = small.shape
    circles = cv2.HoughCircles(cv2.GaussianBlur(small, (0, 0), 1.5), cv2.HOUGH_GRADIENT_ALT, dp=1.5,
                               minDist=min(sh, sw), param1=100, param2=0.8, minRadius=max(8, min(sh, sw) // 25),
                               maxRadius=min(sh, sw) // 2)
    if circles is None or len(circles) == 0:
        raise CaptureError("no mirror ball found by the Hough circle transform")
    x, y, r = (float(v) for v in np.asarray(circles).reshape(-1, 3)[0])
    x, y, r = (x + 0.5) * factor - 0.5, (y + 0.5) * factor - 0.5, r * factor
    smooth = cv2.GaussianBlur(log_image, (0, 0), 0.5).astype(np.float64)
    centre, radius, _ = refine_circle(smooth, np.array([x, y]), r, band_px=max(4.0, 0.05 * r, 3.0 * factor))
    centre, radius, edges = refine_circle(smooth, centre, radius, band_px=4.0)
    return centre + 0.5, radius, edges + 0.5  # OpenCV pixel centres are integers; COLMAP's at +0.5


def refine_circle(image: np.ndarray, centre_cv: np.ndarray, radius: float, rays: int = 180,
                  band_px: float = 4.0) -> tuple[np.ndarray, float, np.ndarray]:
    """Sub-pixel circle from the steepest radial edge near an initial circle.

    image: (H, W) float; centre_cv: (2,) in OpenCV pixels (centres at integers); the edge
    is searched within +-band_px of the circle along each of `rays` radial lines (the
    Hough circle is good to a few pixels; a wider band catches reflections inside the ball,
    whose rim has little contrast against the background it mirrors), located by a
    parabola through the gradient maximum, and a circle is fitted to the edge points by
    algebraic least squares (Kasa), twice, dropping points more than 3 MAD off.
    Returns the centre (2,) and radius, and the kept edge points (M, 2), OpenCV pixels.
    """
    import cv2

    angles = 2 * np.pi * np.arange(rays) / rays
    steps = np.arange(-band_px, band_px + 1e-9, 0.25)
    for _ in range(2):
        xs = centre_cv[0] + np.cos(angles)[:, None] * (radius + steps[None, :])
        ys = centre_cv[1] + np.sin(angles)[:, None] * (radius + steps[None, :])
        prof = cv2.remap(image.astype(np.float32), xs.astype(np.float32), ys.astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
        grad = np.abs(np.gradient(prof, axis=1))
        k = np.clip(np.argmax(grad, axis=1), 1, len(steps) - 2)
        g0, g1, g2 = (grad[np.arange(rays), k + o] for o in (-1, 0, 1))
        denom = g0 - 2 * g1 + g2
        safe = np.where(np.abs(denom) > 1e-12, denom, 1.0)
        offset = np.where(np.abs(denom) > 1e-12, np.clip(0.5 * (g0 - g2) / safe, -1, 1), 0.0)
        r_edge = radius + (steps[k] + offset * (steps[1] - steps[0]))
        px = centre_cv[0] + np.cos(angles) * r_edge
        py = centre_cv[1] + np.sin(angles) * r_edge
        keep = np.ones(rays, bool)
        for _ in range(2):
            a = np.stack([px[keep], py[keep], np.ones(keep.sum())], axis=1)
            b = px[keep] ** 2 + py[keep] ** 2
            (c0, c1, c2), *_ = np.linalg.lstsq(a, b, rcond=None)
            cx, cy = c0 / 2, c1 / 2
            rr = np.sqrt(c2 + cx * cx + cy * cy)
            dev = np.abs(np.hypot(px - cx, py - cy) - rr)
            mad = np.median(dev[keep]) + 1e-9
            keep = dev < 3 * 1.4826 * mad + 0.05
        centre_cv, radius = np.array([cx, cy]), float(rr)
    return centre_cv, radius, np.stack([px[keep], py[keep]], axis=-1)


def ball_cone(model: str, params, center_px, radius_px: float, samples: int = 72) -> tuple[np.ndarray, float]:
    """The cone of rays grazing the ball: unit axis (3,) (camera frame) and half-angle
    alpha (radians), fitted to the rays through `samples` points of its image outline
    (a circle of centre center_px, COLMAP pixels, and radius radius_px)."""
    ang = 2 * np.pi * np.arange(samples) / samples
    uv = np.stack([center_px[0] + radius_px * np.cos(ang), center_px[1] + radius_px * np.sin(ang)], axis=-1)
    return cone_from_outline(model, params, uv)


def cone_from_outline(model: str, params, outline_px: np.ndarray) -> tuple[np.ndarray, float]:
    """The cone (unit axis (3,), half-angle alpha) through the rays of outline points
    (M, 2), COLMAP pixels. Exact for any camera model: the unit rays grazing a sphere lie
    on the circle rays . axis = cos(alpha), so the axis is the normal of the plane fitted
    to the rays' tips (the image of the outline is an ellipse off the optical axis)."""
    rays = unproject(model, params, np.asarray(outline_px, dtype=np.float64))
    axis = rays.mean(axis=0)
    axis /= np.linalg.norm(axis)
    centred = rays - rays.mean(axis=0)
    normal = np.linalg.svd(centred)[2][-1]
    axis = normal if normal @ axis > 0 else -normal
    alpha = float(np.mean(np.arccos(np.clip(rays @ axis, -1, 1))))
    return axis, alpha


def mirror_points(dirs: np.ndarray, axis: np.ndarray, alpha: float, table: int = 4096, iterations: int = 32):
    """Points on a mirror ball that reflect the camera's view into directions `dirs`.

    The ball is the unit sphere centred at C = axis / sin(alpha), the camera at the origin.
    The camera, C and a direction d span a plane that holds the whole reflection; in it the
    normal is n(phi) = -cos(phi) axis + sin(phi) e (e the unit part of d across the axis),
    and as phi runs from 0 (facing the camera) to the rim, pi/2 - alpha, the reflected
    direction's angle from the axis falls monotonically from pi (back at the camera) to
    alpha (the grazing ray). That 1-D relation, the same for every azimuth about the axis,
    is tabulated at `table` values of phi, inverted by table lookup, and refined by
    `iterations` bisection steps inside the bracketing table interval (to ~1e-13 rad).

    Args:
        dirs: (..., 3) unit reflected directions, camera frame.
    Returns:
        points (..., 3) on the sphere, cos_incidence (...,) = -w . n (1 head-on, 0 at the
        rim), and visible (...,) bool: False in the blind cone behind the ball (d within
        alpha of the axis), which no point of the ball reflects towards the camera.
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64)
    dist = 1.0 / np.sin(alpha)
    along = dirs @ axis
    across = dirs - along[..., None] * axis
    sin_d = np.linalg.norm(across, axis=-1)
    e = across / np.maximum(sin_d, 1e-300)[..., None]
    # An arbitrary perpendicular where d is along the axis (its point is then unique).
    helper = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e = np.where((sin_d < 1e-12)[..., None], helper / np.linalg.norm(helper), e)
    target = np.arctan2(sin_d, along)  # angle of d from the axis, in [0, pi]

    def reflected(phi):
        """In-plane coordinates (along axis, along e): reflected angle, point, cos_i."""
        na, ne = -np.cos(phi), np.sin(phi)
        pa, pe = dist + na, ne
        norm = np.hypot(pa, pe)
        wa, we = pa / norm, pe / norm
        cos_i = -(wa * na + we * ne)
        ra, re = wa + 2 * cos_i * na, we + 2 * cos_i * ne
        return np.arctan2(re, ra), pa, pe, cos_i

    phis = np.linspace(0.0, np.pi / 2 - alpha, table)
    psis = reflected(phis)[0]
    # psis falls from pi to alpha: bracket each target between two table entries.
    k = np.clip(np.searchsorted(-psis, -target), 1, table - 1)
    lo, hi = phis[k - 1], phis[k]
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        above = reflected(mid)[0] > target
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    _, pa, pe, cos_i = reflected(0.5 * (lo + hi))
    points = pa[..., None] * axis + pe[..., None] * e
    visible = target > alpha
    return points, cos_i, visible


def subpixel_directions(height: int, width: int, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, s*s, 3) unit directions on an s x s grid inside each lat-long pixel (uniform
    in theta and phi) and their (H, s*s) weights sin(theta), normalized per row, so a
    weighted mean over the last axis approximates the mean over the pixel's solid angle."""
    off = (np.arange(supersample) + 0.5) / supersample
    theta = np.pi * (np.arange(height)[:, None] + off[None, :]) / height           # (H, s)
    phi = 2 * np.pi * (np.arange(width)[:, None] + off[None, :]) / width           # (W, s)
    st, ct = np.sin(theta)[:, None, :, None], np.cos(theta)[:, None, :, None]      # (H, 1, s, 1)
    cp, sp = np.cos(phi)[None, :, None, :], np.sin(phi)[None, :, None, :]          # (1, W, 1, s)
    d = np.stack(np.broadcast_arrays(st * cp, st * sp, ct), axis=-1)               # (H, W, s, s, 3)
    weights = np.repeat(np.sin(theta), supersample, axis=1)
    weights = weights / weights.sum(axis=1, keepdims=True)
    return d.reshape(height, width, supersample * supersample, 3), weights


def unwrap(rgb: np.ndarray, valid: np.ndarray, spec: ProbeSpec, centre: np.ndarray, radius: float,
           axis: np.ndarray, alpha: float, conf: "Conf") -> tuple[np.ndarray, np.ndarray]:
    """The lat-long map (H, 2H, 3) of a mirror-ball photo rgb (h, w, 3) with validity
    `valid` (h, w), before dividing by the reflectance, and its mask (H, 2H).

    Each map pixel is the solid-angle-weighted mean of conf.supersample^2 directions
    inside it (a lat-long pixel is the mean radiance over its footprint), each sampled
    bilinearly in the photo at its mirror point. A pixel is masked when any of its
    directions is in the blind spot, beyond max_incidence_deg, within rim_px of the
    outline, outside the photo or on an invalid photo pixel.
    """
    import cv2

    h, w = valid.shape
    height = conf.height
    dirs_world, weights = subpixel_directions(height, 2 * height, conf.supersample)
    points, cos_i, visible = mirror_points(dirs_world @ spec.R.T, axis, alpha)
    uv = project(spec.model, spec.params, points)
    ok = visible & (cos_i > np.cos(np.radians(conf.max_incidence_deg)))
    ok &= np.hypot(uv[..., 0] - centre[0], uv[..., 1] - centre[1]) < radius - conf.rim_px
    map_x = (uv[..., 0] - 0.5).astype(np.float32)
    map_y = (uv[..., 1] - 0.5).astype(np.float32)
    ok &= (map_x >= 0) & (map_y >= 0) & (map_x <= w - 1) & (map_y <= h - 1)
    map_x[~ok] = -10.0
    map_y[~ok] = -10.0
    k = map_x.shape[-1]
    flat_x, flat_y = map_x.reshape(height, -1), map_y.reshape(height, -1)
    samples = cv2.remap(rgb.astype(np.float32), flat_x, flat_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(height, 2 * height, k, 3)
    valid_px = cv2.remap(valid.astype(np.float32), flat_x, flat_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).reshape(height, 2 * height, k)
    ok &= valid_px > 0.999
    mask = np.all(ok, axis=-1)
    out = np.einsum("hwk,hwkc->hwc", np.broadcast_to(weights[:, None, :], ok.shape), samples)
    return np.where(mask[..., None], out, 0.0), mask


# ----------------------------------------------------------------------------- entry


@dataclass(frozen=True)
class Conf:
    """Options of the light-probe calibration."""

    height: int = 256
    """Rows of the output lat-long map (its width is twice this)."""
    max_incidence_deg: float = 75.0
    """Directions seen at a larger incidence angle on the ball are masked: near the rim
    one pixel spans many degrees and the ball's outline is uncertain. 75 masks a cone of
    30 deg half-angle behind the ball (the blind spot)."""
    rim_px: float = 2.0
    """Samples closer than this to the ball's outline are masked (anti-aliased rim)."""
    detection_max_size: int = 2048
    """The Hough transform runs on a copy at most this many pixels on its longer side."""
    supersample: int = 3
    """Each map pixel averages supersample^2 directions (its footprint on the ball)."""
    min_radius_px: float = 20.0
    """A ball smaller than this in the photo is refused: too few pixels to map the sphere."""


def validate(in_dir: Path) -> None:
    """Check the folder before any stage runs: probe.toml and a photo."""
    load_probe_toml(Path(in_dir) / "probe.toml")
    find_photos(Path(in_dir), "light probe")


def calibrate(in_dir: Path, out_path: Path, conf: Conf = Conf(), linearize_conf=None,
              colour_matrix: np.ndarray | None = None, flatfield: Path | None = None) -> dict:
    """Unwrap the mirror ball of the photo (or bracket) in `in_dir` (with probe.toml) into
    a lat-long map; write `out_path` (EXR, channels R, G, B, mask) and return a summary.

    The photos are linearized like the capture's own (so lighting and photos share one
    colour space and one set of photo units): with `colour_matrix` and `flatfield` when
    given, else with the colour.json and flatfield.exr beside `out_path` when present
    (OUT/calib/ of a run, where the colour and flat-field calibrations are written first).
    """
    import cv2

    in_dir = Path(in_dir)
    spec = load_probe_toml(in_dir / "probe.toml")
    files = find_photos(in_dir, "light probe", exclude=out_path)
    beside = Path(out_path).parent
    if colour_matrix is None and (beside / "colour.json").is_file():
        from .colour import load_matrix

        colour_matrix = load_matrix(beside / "colour.json")
    if flatfield is None and (beside / "flatfield.exr").is_file():
        flatfield = beside / "flatfield.exr"
    image = linearize(files, linearize_conf, colour_matrix=colour_matrix, flatfield=flatfield)
    warnings: list[str] = []
    if spec.center_px is None:
        try:
            # Unmasked: zeros at the masked sensor rim would make strong false edges.
            centre, radius, edges = detect_ball(image.rgb[:, :, 1], conf.detection_max_size)
        except CaptureError:
            raise CaptureError(
                f"{in_dir}: no mirror ball found in {files[0].name}; give it in {in_dir / 'probe.toml'} as "
                f"[ball] center_px = [u, v] and radius_px = r (pixels)"
            ) from None
        how = "detected (Hough + edge fit)"
    else:
        centre, radius, how = np.asarray(spec.center_px), float(spec.radius_px), "probe.toml"
    if radius < conf.min_radius_px:
        raise CaptureError(f"{in_dir}: the ball is {radius:.1f} px in radius (< {conf.min_radius_px}); "
                           f"photograph it larger")
    if spec.reflectance is None:
        reflectance = 1.0
        warnings.append("probe.toml gives no [ball] reflectance: 1.0 assumed; a chrome ball reflects "
                        "0.6-0.8, so the map is that much too dark")
    else:
        reflectance = spec.reflectance

    if spec.center_px is None:
        axis, alpha = cone_from_outline(spec.model, spec.params, edges)
    else:
        axis, alpha = ball_cone(spec.model, spec.params, centre, radius)
    rgb, mask = unwrap(image.rgb, image.mask, spec, centre, radius, axis, alpha, conf)
    if mask.mean() < 0.3:
        raise StageError(f"{in_dir}: only {100 * mask.mean():.0f} % of the sphere of directions was measured "
                         f"(ball at {np.round(centre, 1).tolist()}, radius {radius:.1f} px); is the ball in "
                         f"the photo, unclipped (bracket the exposure) and the camera right?")
    rgb = np.where(mask[..., None], rgb / reflectance, 0.0).astype(np.float32)
    filled = np.stack([cv2.inpaint(np.ascontiguousarray(rgb[..., c]), (~mask).astype(np.uint8), 3, cv2.INPAINT_TELEA)
                       for c in range(3)], axis=-1)
    out = np.concatenate([np.maximum(filled, 0.0), mask[..., None].astype(np.float32)], axis=-1)
    metadata = {
        "pipeline:ball_center_px": [float(centre[0]), float(centre[1])],
        "pipeline:ball_radius_px": float(radius),
        "pipeline:reflectance": float(reflectance),
        "pipeline:source": [f.name for f in files],
    }
    write_exr(out_path, out, channels=["R", "G", "B", "mask"], metadata=metadata)
    for msg in warnings:
        log.warning("%s: %s", in_dir, msg)
    return {
        "envmap": str(out_path), "height": conf.height, "width": 2 * conf.height,
        "ball": {"center_px": [float(centre[0]), float(centre[1])], "radius_px": float(radius), "found_by": how},
        "ball_half_angle_deg": float(np.degrees(alpha)), "ball_axis_camera": axis.tolist(), "reflectance": reflectance,
        "measured_fraction": float(np.sum(latlong_solid_angles(*mask.shape)[mask]) / (4 * np.pi)),
        "colour": image.meta.get("pipeline:colour_source"),
        "flatfield": str(flatfield) if flatfield is not None else None, "photos": [f.name for f in files],
        "warnings": warnings,
    }
