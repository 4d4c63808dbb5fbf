"""Colour: the Rec.709 and XYZ matrices, the camera-to-Rec.709 matrix from a DNG
ColorMatrix with white balance as shot, the checks of a colour matrix, and the choice of
a photo's matrix (calibrated, the file's, LibRaw's, or the identity with a warning)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from core.errors import CaptureError

if TYPE_CHECKING:
    from .decode import CameraFrame, Shot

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


def colour_matrix_problem(m: np.ndarray | None) -> str | None:
    """Why a 3x3 colour matrix cannot map camera RGB to Rec.709 (missing, not finite,
    all zeros, singular), or None when it can."""
    if m is None:
        return "missing"
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        return "not a finite 3x3 matrix"
    if not np.any(m):
        return "all zeros"
    # Relative to its size: a rank-deficient matrix maps some colour to black.
    if abs(np.linalg.det(m)) < 1e-6 * np.abs(m).max() ** 3:
        return "singular (rank < 3)"
    return None


def colour_transform(image: np.ndarray, matrix: np.ndarray, fast: bool) -> np.ndarray:
    """(H, W, 3) float32 -> image @ matrix.T (float32), by OpenCV's per-pixel transform when
    `fast` (the same products, summed in another order)."""
    if fast:
        import cv2

        return cv2.transform(np.ascontiguousarray(image, dtype=np.float32), matrix.astype(np.float32))
    return image @ matrix.T.astype(np.float32)


def colour_for(shot: Shot, frame: CameraFrame, colour_matrix) -> tuple[np.ndarray, str]:
    if shot.kind == "linear":
        return np.eye(3), "identity (linear Rec.709 input)"
    if colour_matrix is not None:
        m = np.asarray(colour_matrix, dtype=np.float64)
        if problem := colour_matrix_problem(m):
            raise CaptureError(f"colour matrix from calib is {problem} ({m.tolist()}); "
                               f"re-run `python -m pipeline calib colour`")
        return m, "calibrated (ColorChecker)"
    if shot.xyz_to_camera is not None:
        return camera_to_rec709_matrix(shot.xyz_to_camera, frame.neutral), shot.matrix_source
    rgb_cam = shot.rgb_cam
    problem = colour_matrix_problem(rgb_cam)
    if problem is None and not np.allclose(rgb_cam, np.eye(3)):
        shot.warnings.append(f"{shot.path.name}: no ColorMatrix in the file: LibRaw's camera matrix (rgb_cam) used")
        return np.asarray(rgb_cam, dtype=np.float64), "LibRaw rgb_cam"
    # LibRaw's rgb_cam is the identity when it knows no matrix for the camera.
    why = "LibRaw knows none for this camera" if problem is None else f"LibRaw's is {problem}"
    shot.warnings.append(
        f"{shot.path.name}: no colour matrix ({why}): camera RGB is taken as linear Rec.709 (identity matrix), "
        f"so colours are the camera's own; photograph a ColorChecker into calib/colorchecker to calibrate them")
    return np.eye(3), "identity (no colour matrix known)"
