"""RAW development: one view (a photo, or an exposure bracket) to a LinearImage in photo
units. `linearize_view` sequences the parts: decode (metadata, raw values, levels, mask,
noise), demosaic, merge (exposure normalization, the bracket's HDR merge), colour (white
balance, the colour matrix to linear Rec.709) and downscale. The linearize stage and
calib both develop photos with it.

Every step of the development is explicit, none of rawpy's picture-making defaults are
used:

1. per-channel black level (LibRaw has already mapped a DNG LinearizationTable, or a
   maker's compression curve, while decoding) and white level:
   x = (raw - black_c) / (white - black_c) per CFA site;
2. a linear demosaic of x (DEMOSAIC_METHODS: bilinear, Malvar-He-Cutler), so the
   result is exactly linear in radiance;
3. exposure normalization of ../shared/CAPTURE.md, divide by E = t (ISO / 100) / N^2
   (E = 1 and a warning when the metadata is missing);
4. white balance as shot (divide by AsShotNeutral, green = 1) and the colour matrix to
   linear Rec.709 (from the DNG ColorMatrix, LibRaw's camera table, or a ColorChecker
   calibration), mapping neutral to neutral with unit gain.

Per pixel it also gives a validity mask (clipped or dead CFA sites dilated by the
demosaic's footprint, the footprint-wide rim, black pixels) and a noise variance from
the shot-plus-read model var(x) = S x + O of the DNG NoiseProfile (or a documented
default), propagated exactly through the linear demosaic and, channel by channel
(covariances dropped), through white balance and the colour matrix, plus an estimate
of the demosaic's interpolation error at edges and texture (`interpolation_variance`).
Brackets merge by inverse variance without their clipped pixels.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from core.errors import CaptureError
from core.files import read_exr
from core.linear import LinearImage

from .colour import colour_for, colour_transform
from .conf import DevelopConf, check_develop_conf
from .decode import (BadFile, BadView, CameraFrame, Shot, check_consistent, check_usable, decode_raw,
                     inspect_file, read_linear_file, remosaic_variance)
from .demosaic import DEMOSAIC_FOOTPRINT, DEMOSAIC_METHODS
from .downscale import block_variance_factor, downscale_area, downscale_factor
from .merge import merge_exposures, photo_exposure

def _load_flatfield(flatfield, height: int, width: int) -> np.ndarray | None:
    if flatfield is None:
        return None
    if isinstance(flatfield, (str, os.PathLike)):
        image, channels, _ = read_exr(flatfield)
        names = [c for c in "RGB" if c in channels]
        ff = image[:, :, [channels.index(c) for c in names]] if len(names) == 3 else image[:, :, :1]
        where = str(flatfield)
    else:
        ff = np.asarray(flatfield, dtype=np.float32)
        ff = ff[:, :, None] if ff.ndim == 2 else ff
        where = "flat field"
    if ff.shape[:2] != (height, width):
        raise CaptureError(f"{where}: {ff.shape[1]}x{ff.shape[0]} but the photos are {width}x{height}; "
                           f"the flat field must be at full sensor size: re-run `python -m pipeline calib flatfield`")
    return ff.astype(np.float32)


def linearize_view(files: Sequence[Path], conf: DevelopConf = DevelopConf(), colour_matrix=None,
                   flatfield=None) -> LinearImage:
    """One view (a photo, or an exposure bracket of one camera position) -> LinearImage.

    Args:
        files: the view's RAW (or linear TIFF/EXR) files; more than one is a bracket.
        conf: options.
        colour_matrix: optional (3, 3) ColorChecker matrix (white-balanced camera RGB ->
            linear Rec.709, neutral -> neutral); replaces the file's colour matrix.
        flatfield: optional (H, W[, 3]) gain or path to an EXR, at full sensor size;
            camera RGB is divided by it before white balance.

    Returns:
        LinearImage in photo units, ((raw - black)/(white - black)) / E, white-balanced
        (as shot) and in linear Rec.709; the bracket's exposures merged by inverse
        variance with clipped pixels left out; downscaled when conf.max_size asks.
    """
    check_develop_conf(conf)
    files = [Path(f) for f in files]
    if not files:
        raise CaptureError("linearize: a view with no files; give at least one photo")
    shots = [inspect_file(f) for f in files]
    check_consistent(shots, "the photos of a bracket")
    frames = [read_linear_file(s, conf) if s.kind == "linear" else decode_raw(s, conf, alone=len(shots) == 1)
              for s in shots]
    exposures = [s.exposure for s in shots]
    ff = _load_flatfield(flatfield, shots[0].height, shots[0].width)
    values, variances = [], []
    for frame, e in zip(frames, exposures):
        v, var = frame.camera / e, frame.variance / e ** 2
        if ff is not None:
            with np.errstate(divide="ignore", invalid="ignore"):
                v, var = v / ff, var / ff ** 2
            frame.valid &= np.all(ff > 0, axis=2)
        values.append(v)
        variances.append(var)
        # Only the CFA colours and noise model are needed again (second pass); free the rest.
        frame.camera = frame.variance = None
    valid = [f.valid for f in frames]
    shortest = int(np.argmin(exposures))
    merged, merged_var, any_valid = merge_exposures(values, variances, valid, shortest)
    if len(frames) > 1:
        # Weights from each exposure's own noisy value favour its low outliers; weigh
        # again with every exposure's noise evaluated at the merged estimate.
        # (A linear input's variance is not a function of its value: it is kept.)
        second = []
        for frame, e, first in zip(frames, exposures, variances):
            if frame.colours is None:
                second.append(first)
                continue
            expected = merged * e if ff is None else merged * ff * e
            var = remosaic_variance(frame, expected, conf) / e ** 2
            second.append(var if ff is None else var / ff ** 2)
        merged, merged_var, any_valid = merge_exposures(values, second, valid, shortest)
        variances = second
    noise_var = merged_var
    if conf.interpolation_variance > 0 and any(f.interpolation is not None for f in frames):
        # Interpolation error is the same scene detail in every exposure, not independent
        # noise: the merge's weights average it, they do not reduce it.
        interps = []
        for frame, e in zip(frames, exposures):
            iv = np.zeros_like(values[0]) if frame.interpolation is None else frame.interpolation / e ** 2
            interps.append(iv if ff is None else iv / ff ** 2)
            frame.interpolation = None
        merged_interp, _, _ = merge_exposures(interps, variances, valid, shortest)
        merged_var = merged_var + np.float32(conf.interpolation_variance) * merged_interp
    neutral = frames[0].neutral
    m, colour_source = colour_for(shots[0], frames[0], colour_matrix)
    # White balance folded into the colour matrix: rgb = M diag(1 / neutral) camera.
    m_wb = m / neutral[None, :]
    fast = conf.fast
    # The colour matrix mixes channels; per-pixel covariances are dropped (diagonal
    # approximation, exact for bilinear whose channels share no sites):
    # var_i = sum_j (M_ij / n_j)^2 var_j.
    rgb = colour_transform(merged, m_wb, fast)
    variance = colour_transform(merged_var, m_wb ** 2, fast)
    sigma = np.sqrt(colour_transform(noise_var, m_wb ** 2, fast))
    if fast:
        # Or-ed over channel views: numpy's reductions over a last axis of 3 are slow.
        above = rgb > np.float32(conf.black_snr) * sigma
        black = ~(above[:, :, 0] | above[:, :, 1] | above[:, :, 2])
        finite = np.isfinite(rgb, out=above)
        mask = any_valid & ~black & finite[:, :, 0] & finite[:, :, 1] & finite[:, :, 2]
        del above, finite
    else:
        black = ~np.any(rgb > conf.black_snr * sigma, axis=2)
        mask = any_valid & ~black & np.all(np.isfinite(rgb), axis=2)
    del sigma
    clipped_all = frames[0].clipped if len(frames) == 1 else np.all(np.stack([f.clipped for f in frames]), axis=0)
    # Dynamic range: brightest valid green over the noise floor at zero signal of the
    # longest exposure (its read noise in photo units).
    longest = int(np.argmax(exposures))
    floor = math.sqrt(frames[longest].noise[1]) / exposures[longest] / float(neutral[1])
    peak = float(rgb[:, :, 1][mask].max()) if mask.any() else 0.0
    stops = math.log2(peak / floor) if peak > 0 and floor > 0 else 0.0
    check_usable(files, float(mask.mean()), float(clipped_all.mean()), float((black & any_valid).mean()), stops,
                  conf)
    factor = downscale_factor(rgb.shape[0], rgb.shape[1], conf.max_size)
    if factor > 1:
        # Block means in camera space, where the demosaic's correlation factor is known
        # per channel; the colour matrix commutes with the mean.
        kappa = (1.0, 1.0, 1.0) if shots[0].kind == "linear" else block_variance_factor(conf.demosaic, factor)
        merged, merged_var, mask = downscale_area(merged, merged_var, mask, factor, kappa)
        rgb = colour_transform(merged, m_wb, fast)
        variance = colour_transform(merged_var, m_wb ** 2, fast)
    # Neighbouring output pixels stay correlated: a mean over many of them has this
    # much more variance (per camera channel) than the independent-pixel formula.
    if shots[0].kind == "linear":
        correlation = [1.0, 1.0, 1.0]
    else:
        large = np.array(block_variance_factor(conf.demosaic, 24))
        correlation = (large / np.array(block_variance_factor(conf.demosaic, factor)) if factor > 1 else large)
        correlation = [round(float(c), 4) for c in correlation]
    warnings = []
    for s in shots:
        warnings.extend(s.warnings)
    meta = {
        "pipeline:noise_correlation": correlation,
        "pipeline:interpolation_variance": float(conf.interpolation_variance),
        "pipeline:exposure": float(exposures[longest]),
        "pipeline:exposures": [float(e) for e in exposures],
        "pipeline:downscale": int(factor),
        "pipeline:source": [str(f) for f in files],
        "pipeline:dynamic_range_stops": round(stops, 3),
        "pipeline:make": shots[0].make,
        "pipeline:model": shots[0].model,
        "pipeline:colour_matrix": np.round(m, 8).tolist(),
        "pipeline:colour_source": colour_source,
        "pipeline:neutral": np.round(neutral, 8).tolist(),
        "pipeline:levels": frames[0].levels,
        "pipeline:noise_profile": [list(f.noise) for f in frames],
        "pipeline:clipped_fraction": float(clipped_all.mean()),
        "pipeline:valid_fraction": float(mask.mean()),
        "pipeline:sensor_size": [shots[0].width, shots[0].height],
        "pipeline:settings": [{"file": s.path.name, "time_s": s.time_s, "f_number": s.f_number, "iso": s.iso}
                              for s in shots],
        "pipeline:warnings": warnings,
    }
    return LinearImage(rgb.astype(np.float32, copy=False), mask, variance.astype(np.float32, copy=False), meta)


__all__ = ["BadFile", "BadView", "CameraFrame", "DEMOSAIC_FOOTPRINT", "DEMOSAIC_METHODS", "DevelopConf",
           "Shot", "check_consistent", "check_develop_conf", "inspect_file", "linearize_view",
           "photo_exposure"]
