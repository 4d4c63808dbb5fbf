"""Stage linearize: RAW photos to linear HDR radiance in photo units (issue 4).

Every step of the RAW development is explicit, none of rawpy's picture-making
defaults are used: per-channel black level (LibRaw applies a DNG
LinearizationTable while decoding), white level, white balance, a linear demosaic,
the camera colour matrix to linear Rec.709, and the exposure normalization of
../shared/CAPTURE.md, photo = ((raw - black) / (white - black)) / E with
E = t (ISO / 100) / N^2.
"""

from __future__ import annotations

import numpy as np

# CIE 1931 chromaticities of the Rec.709 / sRGB primaries and of the D65 white
# point (ITU-R BT.709-6 table 1; IEC 61966-2-1).
REC709_PRIMARIES_XY = ((0.640, 0.330), (0.300, 0.600), (0.150, 0.060))
D65_WHITE_XY = (0.3127, 0.3290)


def rgb_to_xyz_matrix(primaries_xy=REC709_PRIMARIES_XY, white_xy=D65_WHITE_XY) -> np.ndarray:
    """The 3x3 matrix taking linear RGB of the given primaries to CIE XYZ, with the
    white point (1, 1, 1) -> XYZ of `white_xy` at Y = 1.

    Closed form: the columns are the primaries' XYZ (x/y, 1, (1-x-y)/y), each scaled
    so that they sum to the white's XYZ (SMPTE RP 177-1993, section 3.3).
    """
    p = np.array([[x / y, 1.0, (1.0 - x - y) / y] for x, y in primaries_xy]).T
    wx, wy = white_xy
    white = np.array([wx / wy, 1.0, (1.0 - wx - wy) / wy])
    return p * np.linalg.solve(p, white)[None, :]


XYZ_FROM_REC709 = rgb_to_xyz_matrix()


def camera_to_rec709_matrix(xyz_to_camera: np.ndarray, neutral: np.ndarray | None = None) -> np.ndarray:
    """The 3x3 matrix M taking white-balanced camera RGB to linear Rec.709 (D65).

    Args:
        xyz_to_camera: (3, 3) the DNG ColorMatrix (XYZ -> camera native RGB); its
            overall scale is irrelevant.
        neutral: (3,) AsShotNeutral, the camera RGB of a neutral (white-balance
            divisor); None derives it from the matrix as the camera's response to D65
            white, `camera_neutral(xyz_to_camera)`.

    Returns:
        (3, 3) M with rgb709 = M @ (camera_rgb / neutral). Each row of its inverse is
        normalized to sum to 1, so a white-balanced neutral maps to Rec.709 neutral
        with unit gain and photo units are unchanged (dcraw's `cam_xyz_coeff`, which
        normalizes the rows of cam_rgb the same way). With a neutral that agrees with
        the matrix, the normalization only removes an overall scale.
    """
    cam = np.asarray(xyz_to_camera, dtype=np.float64)
    if cam.shape != (3, 3) or not np.all(np.isfinite(cam)):
        raise ValueError(f"colour matrix must be a finite 3x3 array, got {cam!r}")
    n = camera_neutral(cam) if neutral is None else np.asarray(neutral, dtype=np.float64)
    if n.shape != (3,) or not np.all(n > 0):
        raise ValueError(f"neutral must be 3 positive numbers, got {n!r}")
    # Rec.709 -> white-balanced camera RGB.
    wb_from_709 = (cam @ XYZ_FROM_REC709) / n[:, None]
    wb_from_709 = wb_from_709 / wb_from_709.sum(axis=1, keepdims=True)
    return np.linalg.inv(wb_from_709)


def camera_neutral(xyz_to_camera: np.ndarray) -> np.ndarray:
    """(3,) camera RGB of D65 white under ColorMatrix `xyz_to_camera`, scaled to max 1
    (the AsShotNeutral of a photo white-balanced for daylight)."""
    n = np.asarray(xyz_to_camera, dtype=np.float64) @ (XYZ_FROM_REC709 @ np.ones(3))
    return n / n.max()


def photo_exposure(time_s: float | None, f_number: float | None, iso: float | None) -> float | None:
    """E = t (ISO / 100) / N^2 of ../shared/CAPTURE.md (t in seconds); None when any
    of the three is missing or not positive."""
    values = (time_s, f_number, iso)
    if any(v is None or not np.isfinite(v) or v <= 0 for v in values):
        return None
    return float(time_s) * (float(iso) / 100.0) / float(f_number) ** 2
