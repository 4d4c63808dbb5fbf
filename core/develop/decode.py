"""Decoding one file: its metadata (EXIF, DNG tags, LibRaw's identity and matrices) without
the pixels, then its pixels (LibRaw's raw values, explicit black and white levels, the
validity mask, the noise model), and the checks that a photo holds a measurement."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from core.capture import LINEAR_SUFFIXES
from core.errors import CaptureError

from .colour import colour_matrix_problem
from .conf import DevelopConf
from .demosaic import (DEMOSAIC_FOOTPRINT, DEMOSAIC_METHODS, demosaic_bilinear_fast, interpolation_variance,
                       interpolation_variance_fast, periodic_pattern)
from .merge import photo_exposure

@dataclass
class Shot:
    """One file's metadata, read without decoding the pixels."""

    path: Path
    kind: str
    """"raw" (LibRaw) or "linear" (TIFF/EXR already in linear units)."""
    width: int
    height: int
    make: str
    model: str
    time_s: float | None
    f_number: float | None
    iso: float | None
    xyz_to_camera: np.ndarray | None
    """(3, 3) ColorMatrix (XYZ -> camera) of the file, None when it has none."""
    noise_profile: tuple[float, float] | None
    """DNG NoiseProfile (S, O) for normalized values, None when absent."""
    warnings: list[str] = field(default_factory=list)
    rgb_cam: np.ndarray | None = None
    """(3, 3) LibRaw's camera -> sRGB matrix (libraw_identity), the fallback when the file
    has no usable ColorMatrix; None when LibRaw gave none."""
    matrix_source: str = "file ColorMatrix"
    """Where xyz_to_camera comes from: the file's DNG ColorMatrix or LibRaw's camera table."""

    @property
    def camera(self) -> str:
        return f"{self.make} {self.model}".strip()

    @property
    def exposure(self) -> float:
        e = photo_exposure(self.time_s, self.f_number, self.iso)
        return 1.0 if e is None else e


class BadFile(CaptureError):
    """A CaptureError about one photo; `path` lets --skip-bad drop just that file."""

    def __init__(self, path: Path, message: str):
        super().__init__(message)
        self.path = Path(path)

    def __reduce__(self):
        # Raised in a worker process, it crosses back by pickle with both arguments.
        return type(self), (self.path, str(self))


class BadView(CaptureError):
    """A CaptureError about a whole view (its merged photo yields nothing); `files` lets
    --skip-bad drop the view."""

    def __init__(self, files: Sequence[Path], message: str):
        super().__init__(message)
        self.files = [Path(f) for f in files]

    def __reduce__(self):
        return type(self), (self.files, str(self))


JPEG_SUFFIXES = (".jpg", ".jpeg", ".jpe", ".png", ".heic", ".heif", ".webp", ".gif", ".bmp")


def _exif_tags(path: Path) -> dict:
    import exifread

    try:
        with open(path, "rb") as f:
            return exifread.process_file(f, details=False, debug=False)
    except Exception:
        # Metadata is optional (E = 1 and a warning); LibRaw decides whether the file is readable.
        return {}


def _tag(tags: dict, *names: str):
    for name in names:
        if name in tags:
            return tags[name].values
    return None


def _tag_float(tags: dict, *names: str) -> float | None:
    values = _tag(tags, *names)
    if values is None or isinstance(values, str) or len(values) == 0:
        return None
    v = values[0]
    try:
        v = float(np.ravel(v)[0]) if isinstance(v, (list, tuple)) else float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if np.isfinite(v) and v > 0 else None


def _tag_floats(tags: dict, *names: str) -> np.ndarray | None:
    values = _tag(tags, *names)
    if values is None or isinstance(values, str):
        return None
    try:
        return np.array([float(np.ravel(v)[0]) if isinstance(v, (list, tuple)) else float(v) for v in values])
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def _dng_colour_matrix(tags: dict) -> np.ndarray | None:
    """The DNG ColorMatrix calibrated for D65 (illuminant 21) when there is one, else
    ColorMatrix2 (conventionally the daylight one), else ColorMatrix1."""
    matrices = {}
    for i, (cm, ill) in enumerate((("0xC621", "0xC65A"), ("0xC622", "0xC65B")), start=1):
        m = _tag_floats(tags, f"Image Tag {cm}", f"Image ColorMatrix{i}")
        if m is not None and m.size >= 9:
            illum = _tag_floats(tags, f"Image Tag {ill}", f"Image CalibrationIlluminant{i}")
            matrices[i] = (m[:9].reshape(3, 3), None if illum is None else int(illum[0]))
    for m, illum in matrices.values():
        if illum == 21:
            return m
    for i in (2, 1):
        if i in matrices:
            return matrices[i][0]
    return None


@dataclass(frozen=True)
class LibRawIdentity:
    """What LibRaw knows of a file that rawpy does not expose: the camera's make and model
    (CRW and other pre-TIFF formats carry them where EXIF readers do not look) and
    LibRaw's camera -> sRGB matrix rgb_cam (rawpy's `color_matrix` is LibRaw's cmatrix,
    filled for DNGs only; rgb_cam also holds the matrices some makers, e.g. Kodak, store
    in their own tags)."""

    make: str
    model: str
    rgb_cam: np.ndarray | None
    """(3, 3) white-balanced camera RGB -> linear sRGB, rows summing to 1; LibRaw's
    default, the identity, when it knows no matrix for the camera."""


def _libraw_c():
    """LibRaw's C API in the library rawpy ships (libraw_r), or None when it cannot be
    loaded or is older than 0.20 (whose libraw_iparams_t starts with make[64], not guard[4])."""
    import ctypes
    import glob as globlib

    import rawpy

    candidates = sorted(globlib.glob(os.path.join(os.path.dirname(rawpy.__file__), "libraw_r.so*")))
    for name in candidates + ["libraw_r.so"]:
        try:
            lib = ctypes.CDLL(name)
            break
        except OSError:
            continue
    else:
        return None
    lib.libraw_versionNumber.restype = ctypes.c_int
    if lib.libraw_versionNumber() < (0 << 16 | 20 << 8):
        return None
    lib.libraw_init.restype = ctypes.c_void_p
    lib.libraw_init.argtypes = [ctypes.c_uint]
    lib.libraw_open_file.restype = ctypes.c_int
    lib.libraw_open_file.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.libraw_get_iparams.restype = ctypes.c_void_p
    lib.libraw_get_iparams.argtypes = [ctypes.c_void_p]
    lib.libraw_get_rgb_cam.restype = ctypes.c_float
    lib.libraw_get_rgb_cam.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_int]
    lib.libraw_close.argtypes = [ctypes.c_void_p]
    return lib


_LIBRAW_C = None


def libraw_identity(path: Path) -> LibRawIdentity | None:
    """Make, model and rgb_cam of a RAW file from LibRaw (metadata only, no decoding);
    None when LibRaw's C API is unavailable or cannot open the file."""
    import ctypes

    global _LIBRAW_C
    if _LIBRAW_C is None:
        _LIBRAW_C = _libraw_c() or False
    lib = _LIBRAW_C
    if not lib:
        return None
    handle = lib.libraw_init(0)
    if not handle:
        return None
    try:
        if lib.libraw_open_file(handle, os.fsencode(str(path))) != 0:
            return None
        # libraw_iparams_t (LibRaw >= 0.20): char guard[4]; char make[64]; char model[64]; ...
        params = ctypes.string_at(lib.libraw_get_iparams(handle), 4 + 2 * 64)
        make, model = (params[4 + 64 * i:4 + 64 * (i + 1)].split(b"\0")[0].decode(errors="replace").strip()
                       for i in range(2))
        rgb_cam = np.array([[lib.libraw_get_rgb_cam(handle, i, j) for j in range(3)] for i in range(3)],
                           dtype=np.float64)
    finally:
        lib.libraw_close(handle)
    return LibRawIdentity(make, model, rgb_cam if np.all(np.isfinite(rgb_cam)) else None)


def inspect_file(path: Path) -> Shot:
    """Open one photo and read its metadata (not its pixels).

    Raises CaptureError naming the file for a JPEG (or other display-referred image), a
    file LibRaw cannot read (corrupt, truncated, not RAW) and an unreadable TIFF/EXR.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in JPEG_SUFFIXES:
        raise BadFile(
            path, f"{path}: a {suffix[1:].upper()} image is tone-mapped and gamma-encoded, not a measurement; "
            f"give the camera's RAW file (DNG, CR2, NEF, ...) or a linear 16-bit TIFF / float EXR"
        )
    tags = _exif_tags(path)
    make = str(tags.get("Image Make", "")).strip()
    model = str(tags.get("Image Model", "")).strip()
    time_s = _tag_float(tags, "EXIF ExposureTime", "Image ExposureTime")
    f_number = _tag_float(tags, "EXIF FNumber", "Image FNumber")
    iso = _tag_float(tags, "EXIF ISOSpeedRatings", "Image ISOSpeedRatings", "EXIF PhotographicSensitivity",
                     "Image PhotographicSensitivity")
    if suffix in LINEAR_SUFFIXES:
        import OpenImageIO as oiio

        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise BadFile(path, f"{path}: cannot read as a linear TIFF/EXR ({oiio.geterror()}); re-export it")
        spec = inp.spec()
        inp.close()
        time_s = time_s or _positive(spec.getattribute("ExposureTime"))
        f_number = f_number or _positive(spec.getattribute("FNumber"))
        iso = iso or _positive(spec.getattribute("Exif:PhotographicSensitivity")) \
            or _positive(spec.getattribute("Exif:ISOSpeedRatings"))
        shot = Shot(path, "linear", spec.width, spec.height, make or str(spec.getattribute("Make") or ""),
                    model or str(spec.getattribute("Model") or ""), time_s, f_number, iso, None, None)
    else:
        import rawpy

        try:
            with rawpy.imread(str(path)) as raw:
                sizes = raw.sizes
                other = raw.other
                cam_xyz = np.array(raw.rgb_xyz_matrix)[:3]
                if raw.num_colors != 3 or raw.raw_pattern is None or raw.raw_pattern.shape != (2, 2):
                    raise BadFile(
                        path, f"{path}: not a 2x2 Bayer RAW (LibRaw reports {raw.num_colors} colours, pattern "
                        f"{None if raw.raw_pattern is None else raw.raw_pattern.shape}); X-Trans, Foveon and "
                        f"linear DNGs are not supported: convert it to a linear 16-bit TIFF"
                    )
        except rawpy.LibRawError as exc:
            raise BadFile(
                path, f"{path}: LibRaw cannot read this file ({type(exc).__name__}: {exc}); it is corrupt, truncated "
                f"or not a RAW photo. Copy it again from the camera card, or remove it (--skip-bad skips it)"
            ) from None
        # LibRaw reads DNG exposure from the EXIF IFD only; EXIF tags in IFD0 come from exifread.
        time_s = time_s or _positive(other.shutter_speed)
        f_number = f_number or _positive(other.aperture)
        iso = iso or _positive(other.iso_speed)
        identity = libraw_identity(path)
        # EXIF readers find nothing in CRW (CIFF) files, for one: LibRaw parses them.
        if identity is not None:
            make, model = make or identity.make, model or identity.model
        notes = []
        matrix = _dng_colour_matrix(tags)
        if matrix is not None and (problem := colour_matrix_problem(matrix)):
            notes.append(f"{path.name}: the file's ColorMatrix is {problem}: not used")
            matrix = None
        source = "file ColorMatrix"
        if matrix is None and colour_matrix_problem(cam_xyz) is None:
            matrix, source = cam_xyz, "LibRaw camera table (XYZ -> camera)"
        profile = _tag_floats(tags, "Image Tag 0xC761", "Image NoiseProfile")
        noise = (float(profile[0]), float(profile[1])) if profile is not None and profile.size >= 2 else None
        shot = Shot(path, "raw", int(sizes.width), int(sizes.height), make, model, time_s, f_number, iso,
                    matrix, noise, notes, None if identity is None else identity.rgb_cam, source)
    if photo_exposure(shot.time_s, shot.f_number, shot.iso) is None:
        missing = [n for n, v in (("exposure time", shot.time_s), ("f-number", shot.f_number), ("ISO", shot.iso))
                   if v is None]
        shot.warnings.append(f"{path.name}: no {', '.join(missing)} in the metadata: exposure E = 1 "
                             f"(photo units are then relative to this file only)")
    return shot


def _positive(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if np.isfinite(v) and v > 0 else None


# ---------------------------------------------------------------------------
# One exposure -> camera RGB (normalized, before exposure, white balance and colour)


@dataclass
class CameraFrame:
    """One exposure demosaiced in camera space, normalized to [0, 1] of (white - black)."""

    camera: np.ndarray
    """(H, W, 3) float32 camera RGB, normalized raw units (not yet divided by E)."""
    variance: np.ndarray
    """(H, W, 3) float32 its noise variance, from the noise model at the measured value."""
    valid: np.ndarray
    """(H, W) bool: no clipped or dead CFA site within the demosaic's footprint."""
    clipped: np.ndarray
    """(H, W) bool: the part of ~valid due to clipping."""
    colours: np.ndarray | None
    """(H, W) CFA colour index (RAW only), to re-evaluate the noise at a better estimate."""
    noise: tuple[float, float]
    """(S, O): site variance S x + O for normalized value x."""
    neutral: np.ndarray
    """(3,) camera RGB of a neutral (white balance divisor), green = 1."""
    levels: dict
    """Black (per channel) and white levels, as read."""
    interpolation: np.ndarray | None = None
    """(H, W, 3) float32 demosaic interpolation variance (normalized units), RAW only."""


def _default_noise(conf: DevelopConf, iso: float | None, scale: float) -> tuple[float, float]:
    gain = conf.default_gain_e_per_dn * 100.0 / (iso or 100.0)
    return 1.0 / (gain * scale), (conf.default_read_noise_dn / scale) ** 2


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    import cv2

    if radius == 0 or not mask.any():
        return mask
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


def decode_raw(shot: Shot, conf: DevelopConf, alone: bool = True) -> CameraFrame:
    """Decode and demosaic one RAW file explicitly (no LibRaw post-processing).

    A file whose raw values are all 0 (its image data cut off) or one constant is a
    BadFile before anything else is computed; so is one that recorded no light, or
    saturated every site, when it is `alone` (a single-photo view; a bracket's shortest
    or longest exposure may legitimately be nearly black or white, and the merged view is
    checked instead).

    The CFA is normalized per site, x = (raw - black_c) / (white - black_c), with the
    per-channel black levels of LibRaw (which has already mapped a DNG
    LinearizationTable); sites at or above `clip_fraction` of the range are clipped and
    spoil every pixel within the demosaic's footprint, as do dead sites; the outer rim
    of footprint width is masked too.
    """
    import rawpy

    path = shot.path
    try:
        with rawpy.imread(str(path)) as raw:
            visible = raw.raw_image_visible
            # Before any arithmetic on the pixels: a file whose image data is cut off
            # decodes (LibRaw pads it with zeros) but holds nothing.
            lo, hi = int(visible.min()), int(visible.max())
            if lo == hi and (alone or lo < raw.white_level):
                raise BadFile(path, _constant_message(path, lo, int(raw.white_level)))
            data = visible.astype(np.float32)
            colours = raw.raw_colors_visible.astype(np.int8)
            desc = raw.color_desc.decode(errors="replace")
            black_c = np.array(raw.black_level_per_channel, dtype=np.float32)
            white = float(raw.white_level)
            white_c = raw.camera_white_level_per_channel
            wb = np.array(raw.camera_whitebalance[:4], dtype=np.float64)
            day = np.array(raw.daylight_whitebalance[:3], dtype=np.float64)
    except rawpy.LibRawError as exc:
        raise BadFile(
            path, f"{path}: LibRaw cannot decode the pixels ({type(exc).__name__}: {exc}); the file is truncated or "
            f"corrupt. Copy it again from the camera card, or remove it (--skip-bad skips it)"
        ) from None
    warnings = []
    # LibRaw numbers the second green of RGBG as colour 3; both greens are G here.
    lut = np.array([{"R": 0, "G": 1, "B": 2}.get(ch, 1) for ch in desc[:4]], dtype=np.int8)
    # Some formats give a saturation level per channel (LibRaw's linear_max); it wins.
    whites = None
    if white_c is not None and len(white_c) >= 4 and all(v > 0 for v in white_c[:4]):
        whites = np.array(white_c[:4], dtype=np.float32)
        white = float(whites.max())
    raw_phases = periodic_pattern(colours) if conf.fast and conf.demosaic == "bilinear" else None
    phases = None
    if raw_phases is not None and set(lut[raw_phases].ravel().tolist()) == {0, 1, 2}:
        phases = lut[raw_phases]
    if phases is not None:
        # Levels per Bayer phase (four numbers each) instead of per-site arrays.
        channel = phases[np.newaxis, :, np.newaxis, :]
        h2, w2 = data.shape[0] // 2, data.shape[1] // 2
        black = black_c[raw_phases][np.newaxis, :, np.newaxis, :]
        white_site = (whites[raw_phases][np.newaxis, :, np.newaxis, :] if whites is not None else np.float32(white))
        scale = white_site - black
        if np.any(scale <= 0):
            raise BadFile(path, f"{path}: white level {white} is not above the black levels {black_c.tolist()}; "
                               f"the file's levels are wrong")
        blocks = data.reshape(h2, 2, w2, 2)
        cfa = ((blocks - black) / scale).reshape(data.shape)
        channel = np.broadcast_to(channel, (h2, 2, w2, 2)).reshape(data.shape)
    else:
        black = black_c[colours]
        channel = lut[colours]
        white_site = whites[colours] if whites is not None else np.float32(white)
        scale = white_site - black
        if np.any(scale <= 0):
            raise BadFile(path, f"{path}: white level {white} is not above the black levels {black_c.tolist()}; "
                               f"the file's levels are wrong")
        cfa = (data - black) / scale
    mean_scale = float(white - black_c[:3].mean())
    if shot.noise_profile is not None:
        s_noise, o_noise = shot.noise_profile
    else:
        s_noise, o_noise = _default_noise(conf, shot.iso, mean_scale)
        warnings.append(f"{path.name}: no DNG NoiseProfile: noise from the default model "
                        f"({conf.default_gain_e_per_dn} e-/DN at ISO 100, read noise {conf.default_read_noise_dn} DN)")
    # Rounding to integer DN adds 1/12 DN^2.
    o_noise = o_noise + 1.0 / (12.0 * mean_scale ** 2)
    read_sigma_dn = math.sqrt(o_noise) * mean_scale
    if alone:
        _check_light(path, cfa, math.sqrt(o_noise))
    if phases is not None:
        blocks = data.reshape(h2, 2, w2, 2)
        clipped_sites = (blocks >= black + conf.clip_fraction * scale).reshape(data.shape)
        dead_sites = ((black > 0) & (blocks <= black - conf.dead_sigma * read_sigma_dn)).reshape(data.shape)
    else:
        clipped_sites = data >= black + conf.clip_fraction * scale
        dead_sites = (black > 0) & (data <= black - conf.dead_sigma * read_sigma_dn)
    site_var = s_noise * np.maximum(cfa, 0) + o_noise
    if phases is not None:
        camera, variance = demosaic_bilinear_fast(cfa, channel, site_var, phases)
        interp = (interpolation_variance_fast(cfa, channel, site_var, pattern=phases)
                  if conf.interpolation_variance > 0 else None)
    else:
        camera, variance = DEMOSAIC_METHODS[conf.demosaic](cfa, channel, site_var)
        interp = interpolation_variance(cfa, channel, site_var) if conf.interpolation_variance > 0 else None
    radius = DEMOSAIC_FOOTPRINT[conf.demosaic]
    clipped = _dilate(clipped_sites, radius)
    valid = ~(clipped | _dilate(dead_sites, radius))
    # Where the demosaic's footprint leaves the image it extrapolates, which is biased
    # on gradients (bench/README.md, "linearize: the simulated sensor's noise model"): those
    # rim pixels are not measurements.
    valid[:radius] = valid[-radius:] = False
    valid[:, :radius] = valid[:, -radius:] = False
    g = wb[1] if wb[1] > 0 else 0.0
    if g > 0 and np.all(wb[:3] > 0):
        neutral = g / wb[:3]
    else:
        neutral = day[1] / day if np.all(day > 0) else np.ones(3)
        # dcraw's convention: cam_mul[0] = -1 marks a camera set to auto white balance
        # whose file does not keep the multipliers it chose (the Canon EOS D30, for one).
        why = ("the camera was set to auto white balance and the file does not keep its multipliers"
               if wb[0] == -1 else "none in the file")
        used = "the camera's daylight balance (LibRaw)" if np.all(day > 0) else "no balance (1, 1, 1)"
        warnings.append(f"{path.name}: no as-shot white balance ({why}): {used} used")
    shot.warnings.extend(warnings)
    levels = {"black": black_c.tolist(), "white": white, "channels": desc[:4]}
    return CameraFrame(camera, variance, valid, clipped, channel, (s_noise, o_noise), neutral, levels, interp)


def _constant_message(path: Path, value: int, white: int) -> str:
    if value == 0:
        cause = ("the image data is missing: the file was cut off (copied or downloaded incompletely) or holds "
                 "only metadata")
    elif value >= white:
        cause = "every sensor site is saturated: grossly overexposed"
    else:
        cause = "the sensor data is one constant value: a damaged file, or not a photo at all (a wrong file)"
    return (f"{path}: every raw value is {value}; {cause}. Copy it again from the camera card, or remove it "
            f"(--skip-bad skips it)")


NO_LIGHT_SIGMAS = 5.0
"""A RAW photo whose 99.9th percentile CFA value is within this many read-noise sigmas of
the black level recorded no light (lens cap, shutter closed)."""


def _check_light(path: Path, cfa: np.ndarray, read_sigma: float) -> None:
    """BadFile when the CFA (normalized, black subtracted) holds no light above the noise.
    A subsample is enough: the percentile of a 1/16 sample of millions of sites."""
    sample = cfa[::4, ::4]
    top = float(np.percentile(sample, 99.9)) if sample.size else 0.0
    if top <= NO_LIGHT_SIGMAS * read_sigma:
        raise BadFile(
            path, f"{path}: no light recorded: 99.9 % of the sensor sites are within {NO_LIGHT_SIGMAS:g} noise sigmas "
            f"of the black level (brightest 0.1 % at {top:.2e} of full scale). Was the lens cap on, or the exposure "
            f"far too short? Reshoot it, or remove it (--skip-bad skips it)")


def check_usable(files: Sequence[Path], valid_fraction: float, clipped: float, black: float, stops: float,
                  conf: DevelopConf) -> None:
    """BadView when the view yields (almost) no valid pixel or no dynamic range."""
    names = ", ".join(str(f) for f in files)
    if valid_fraction < conf.min_valid_fraction or stops <= 0:
        if clipped >= black and clipped > 0:
            cause = (f"{clipped:.1%} of the pixels are clipped: overexposed (a shorter exposure, or a bracket, "
                     f"records them)")
        elif black > 0:
            cause = f"{black:.1%} of the pixels recorded no light: underexposed, or the lens cap was on"
        else:
            cause = "the colour matrix or the file's levels leave no valid pixel: a wrong or damaged file"
        what = (f"{valid_fraction:.2%} of the pixels are valid (minimum {conf.min_valid_fraction:.0%}, "
                f"linearize.min_valid_fraction)" if valid_fraction < conf.min_valid_fraction
                else f"no dynamic range ({stops:.2f} stops above the noise floor)")
        raise BadView(files, f"{names}: this photo yields nothing: {what}; {cause}. Reshoot it, or remove it "
                             f"(--skip-bad skips it)")


def read_linear_file(shot: Shot, conf: DevelopConf) -> CameraFrame:
    """A linear TIFF or EXR, taken as linear Rec.709 already white-balanced (neutral 1)."""
    import OpenImageIO as oiio

    path = shot.path
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadFile(path, f"{path}: cannot read as a linear TIFF/EXR ({oiio.geterror()}); re-export it")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        fmt = str(spec.format)
    finally:
        inp.close()
    if pixels is None:
        raise BadFile(path, f"{path}: truncated or corrupt image; re-export it")
    image = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    names = list(spec.channelnames)
    if all(c in names for c in "RGB"):
        rgb = image[:, :, [names.index(c) for c in "RGB"]]
    elif spec.nchannels >= 3:
        rgb = image[:, :, :3]
    else:
        raise BadFile(path, f"{path}: {spec.nchannels} channel(s) ({', '.join(names)}); a photo needs R, G, B")
    integer = fmt in ("uint16", "uint8")
    if fmt == "uint8":
        raise BadFile(path, f"{path}: an 8-bit image is display-encoded, not linear; give the RAW file "
                           f"or a 16-bit linear TIFF")
    levels = 65535.0 if integer else 1.0
    valid = np.all(np.isfinite(rgb), axis=2)
    rgb = np.where(valid[:, :, None], rgb, 0)
    clipped = np.any(rgb >= conf.clip_fraction, axis=2) if integer else np.zeros(valid.shape, bool)
    if "mask" in names:
        valid &= image[:, :, names.index("mask")] > 0.5
    valid &= ~clipped
    s_noise, o_noise = _default_noise(conf, shot.iso, levels if integer else 16383.0)
    if integer:
        o_noise += 1.0 / (12.0 * levels ** 2)
    if all(f"var.{c}" in names for c in "RGB"):
        variance = image[:, :, [names.index(f"var.{c}") for c in "RGB"]].astype(np.float32)
    else:
        variance = (s_noise * np.maximum(rgb, 0) + o_noise).astype(np.float32)
        shot.warnings.append(f"{path.name}: linear input without variance: noise from the default model")
    shot.warnings.append(f"{path.name}: linear input taken as white-balanced linear Rec.709")
    return CameraFrame(rgb.astype(np.float32), variance, valid, clipped, None, (s_noise, o_noise), np.ones(3),
                       {"black": [0.0], "white": levels, "channels": "RGB"})


def remosaic_variance(frame: CameraFrame, expected: np.ndarray, conf: DevelopConf) -> np.ndarray:
    """Variance of RAW `frame` if its camera values were `expected` (H, W, 3): the noise
    model at each CFA site's expected value, through the demosaic's squared weights."""
    s_noise, o_noise = frame.noise
    x = np.take_along_axis(expected, frame.colours[:, :, None].astype(np.intp), axis=2)[:, :, 0]
    site_var = s_noise * np.maximum(x, 0) + o_noise
    _, var = DEMOSAIC_METHODS[conf.demosaic](np.zeros_like(x), frame.colours, site_var)
    return var


def check_consistent(shots: Sequence[Shot], what: str) -> None:
    first = shots[0]
    for s in shots[1:]:
        if s.camera != first.camera:
            raise BadFile(
                s.path, f"{s.path}: taken with {s.camera or 'an unknown camera'!r} but {first.path} with "
                f"{first.camera or 'an unknown camera'!r}; {what} must come from one camera "
                f"(one set of intrinsics and one colour response): remove the odd photos (--skip-bad skips them)"
            )
        if (s.width, s.height) != (first.width, first.height):
            raise BadFile(
                s.path, f"{s.path}: {s.width}x{s.height} pixels but {first.path} is {first.width}x{first.height}; "
                f"{what} must all have the sensor's full size (no crops or resized copies): "
                f"remove the odd photos (--skip-bad skips them)"
            )
