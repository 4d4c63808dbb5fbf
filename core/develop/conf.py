"""The options of RAW development (linearize's, and calib's when it reads photos)."""

from __future__ import annotations

from dataclasses import dataclass

from core.errors import CaptureError

from .demosaic import DEMOSAIC_METHODS


@dataclass(frozen=True)
class DevelopConf:
    """Options of RAW development; the linearize stage's Conf extends them."""

    demosaic: str = "bilinear"
    """A key of DEMOSAIC_METHODS: "bilinear" (positive, 3x3) or "malvar" (sharper, 5x5, can overshoot)."""
    max_size: int = 0
    """Downscale by an integer factor, area averaging in linear space, until the longer side is
    at most this many pixels; 0 keeps the full sensor size."""
    clip_fraction: float = 0.98
    """A CFA site at or above black + clip_fraction (white - black) counts as clipped."""
    dead_sigma: float = 8.0
    """A CFA site this many read-noise sigmas below the black level is dead (LibRaw zeroes bad pixels)."""
    black_snr: float = 0.0
    """A pixel is masked as black when no channel exceeds black_snr times its noise sigma;
    0 masks only pixels that recorded no light at all. Higher values bias dark regions
    upward (the mask then selects on the noisy value itself)."""
    interpolation_variance: float = 1.0
    """Add this multiple of `interpolation_variance` (the bilinear / Malvar disagreement beyond
    noise) to the variance, so that edges and texture, where any demosaic errs by far more
    than the noise, are not over-trusted; 0 gives the shot-plus-read noise alone."""
    default_gain_e_per_dn: float = 1.0
    """Noise model when a file has no DNG NoiseProfile: electrons per DN at ISO 100 (scales as 100/ISO)."""
    default_read_noise_dn: float = 3.0
    """Noise model when a file has no DNG NoiseProfile: read noise sigma in DN."""
    min_valid_fraction: float = 0.01
    """A view with fewer valid pixels than this fraction (the rest clipped or black) is an
    error naming its files: a photo that yields nothing is not a measurement."""
    fast: bool = True
    """The vectorized path (`demosaic_bilinear_fast`, `interpolation_variance_fast`, per-phase
    levels, OpenCV colour transforms) wherever it applies: bilinear demosaic of an even-sized
    2x2 Bayer RAW. It gives the reference path's output to float32 rounding
    (tests/test_linearize_fast.py); False runs the reference everywhere."""

    def __post_init__(self):
        check_develop_conf(self)


def check_develop_conf(conf: DevelopConf) -> None:
    if conf.demosaic not in DEMOSAIC_METHODS:
        raise CaptureError(f"linearize demosaic: {conf.demosaic!r} is not one of {', '.join(DEMOSAIC_METHODS)}")
    if not 0.0 < conf.clip_fraction <= 1.0:
        raise CaptureError(f"linearize clip_fraction: {conf.clip_fraction} must be in (0, 1]")
    if conf.max_size < 0:
        raise CaptureError("linearize: max_size must be >= 0")
    if not 0.0 <= conf.min_valid_fraction < 1.0:
        raise CaptureError(f"linearize min_valid_fraction: {conf.min_valid_fraction} must be in [0, 1)")
    if conf.interpolation_variance < 0:
        raise CaptureError(f"linearize interpolation_variance: {conf.interpolation_variance} must be >= 0")
    if conf.default_gain_e_per_dn <= 0 or conf.default_read_noise_dn < 0:
        raise CaptureError("linearize: default_gain_e_per_dn must be > 0 and default_read_noise_dn >= 0")
