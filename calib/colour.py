"""Colour calibration from a photo of an X-Rite ColorChecker 24 (../shared/CAPTURE.md,
"Calibration inputs and outputs").

The photo is linearized with an identity colour matrix, so its pixels are white-balanced
camera RGB. OpenCV's mcc module finds the chart (or its four corners are given in
`colorchecker.toml`); each patch's mean camera RGB is then fitted, by linear least squares,
to the chart's published reference colours in linear Rec.709 with a 3x3 matrix that maps
neutral, (1, 1, 1), to neutral with unit gain, so photo units are unchanged (when the
chart shows that the file's white balance was off, the camera's true neutral instead, with
a warning). The fit is
reported as the CIEDE2000 colour difference of every patch.

Reference values: X-Rite, "ColorChecker Classic, new formulation (after November 2014)",
CIE L*a*b*, D50 illuminant, 2 degree observer (X-Rite 2016; the same numbers as
colour-science's "ColorChecker24 - After November 2014"). They are converted to XYZ with
the ICC D50 white, adapted to D65 with the Bradford transform, and taken to linear Rec.709
with the IEC 61966-2-1 matrix.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import CaptureError, StageError
from core.files import read_json, write_json

from .photos import find_photos, linearize, shrink_for_detection, tone_map_bgr8

log = logging.getLogger("pipeline.calib.colour")

PATCH_NAMES = (
    "dark skin", "light skin", "blue sky", "foliage", "blue flower", "bluish green",
    "orange", "purplish blue", "moderate red", "purple", "yellow green", "orange yellow",
    "blue", "green", "red", "yellow", "magenta", "cyan",
    "white 9.5", "neutral 8", "neutral 6.5", "neutral 5", "neutral 3.5", "black 2",
)
"""The 24 patches in reading order, dark skin at the top left, black at the bottom right."""

NEUTRAL_PATCHES = tuple(range(18, 24))
"""Indices of the six grey patches (the bottom row)."""

REFERENCE = (
    "X-Rite ColorChecker Classic, after November 2014: CIE L*a*b* (D50, 2 deg) "
    "from X-Rite (2016), Bradford-adapted to D65, linear Rec.709"
)

COLORCHECKER24_LAB_D50 = np.array([
    [37.54, 14.37, 14.92], [64.66, 19.27, 17.50], [49.32, -3.82, -22.54],
    [43.46, -12.74, 22.72], [54.94, 9.61, -24.79], [70.48, -32.26, -0.37],
    [62.73, 35.83, 56.50], [39.43, 10.75, -45.17], [50.57, 48.64, 16.67],
    [30.10, 22.54, -20.87], [71.77, -24.13, 58.19], [71.51, 18.24, 67.37],
    [28.37, 15.42, -49.80], [54.38, -39.72, 32.27], [42.43, 51.05, 28.62],
    [81.80, 2.67, 80.41], [50.63, 51.28, -14.12], [49.57, -29.71, -28.32],
    [95.19, -1.03, 2.93], [81.29, -0.57, 0.44], [66.89, -0.75, -0.06],
    [50.76, -0.13, 0.14], [35.63, -0.46, -0.48], [20.64, 0.07, -0.46],
])
"""(24, 3) X-Rite's CIE L*a*b* (D50) of the post-November-2014 ColorChecker Classic."""

# White points as XYZ with Y = 1. ICC D50 is the white of the chart's L*a*b* values
# (ICC.1:2010, 0.9642, 1, 0.8249); D65 is the Rec.709 white (x, y) = (0.3127, 0.3290).
WHITE_D50_ICC = np.array([0.9642, 1.0, 0.8249])
WHITE_D65 = np.array([0.3127 / 0.3290, 1.0, (1.0 - 0.3127 - 0.3290) / 0.3290])

# Bradford cone response matrix (Lam 1985; Lindbloom's "Chromatic Adaptation").
BRADFORD = np.array([
    [0.8951, 0.2664, -0.1614],
    [-0.7502, 1.7135, 0.0367],
    [0.0389, -0.0685, 1.0296],
])


def _xyz_from_rec709() -> np.ndarray:
    from core.develop.colour import XYZ_FROM_REC709

    return XYZ_FROM_REC709


# ----------------------------------------------------------------------------- kernels


def bradford_matrix(src_white: np.ndarray, dst_white: np.ndarray) -> np.ndarray:
    """(3, 3) von Kries adaptation in Bradford cone space: XYZ under `src_white` ->
    corresponding XYZ under `dst_white` (both (3,) XYZ, Y = 1). Lindbloom, eq. for
    [M] = [M_A]^-1 diag(rho_d/rho_s, ...) [M_A]."""
    src = BRADFORD @ np.asarray(src_white, dtype=np.float64)
    dst = BRADFORD @ np.asarray(dst_white, dtype=np.float64)
    return np.linalg.inv(BRADFORD) @ np.diag(dst / src) @ BRADFORD


def _lab_f(t: np.ndarray) -> np.ndarray:
    delta = 6.0 / 29.0
    return np.where(t > delta**3, np.cbrt(t), t / (3 * delta**2) + 4.0 / 29.0)


def xyz_to_lab(xyz: np.ndarray, white: np.ndarray) -> np.ndarray:
    """CIE XYZ (..., 3) -> CIE 1976 L*a*b* (..., 3) relative to `white` (3,) (CIE 15:2004
    eq. 8.1-8.3, with the linear segment below (6/29)^3)."""
    f = _lab_f(np.asarray(xyz, dtype=np.float64) / np.asarray(white, dtype=np.float64))
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def lab_to_xyz(lab: np.ndarray, white: np.ndarray) -> np.ndarray:
    """CIE L*a*b* (..., 3) -> XYZ (..., 3) relative to `white` (3,), the inverse of xyz_to_lab."""
    lab = np.asarray(lab, dtype=np.float64)
    fy = (lab[..., 0] + 16) / 116
    f = np.stack([fy + lab[..., 1] / 500, fy, fy - lab[..., 2] / 200], axis=-1)
    delta = 6.0 / 29.0
    t = np.where(f > delta, f**3, 3 * delta**2 * (f - 4.0 / 29.0))
    return t * np.asarray(white, dtype=np.float64)


def rec709_to_lab(rgb: np.ndarray) -> np.ndarray:
    """Linear Rec.709 (..., 3), white (1, 1, 1) -> L*a*b* (..., 3) relative to D65."""
    return xyz_to_lab(np.asarray(rgb, dtype=np.float64) @ _xyz_from_rec709().T, WHITE_D65)


def reference_rec709() -> np.ndarray:
    """(24, 3) the chart's reference reflectances in linear Rec.709 under D65 (a perfect
    white reflector is (1, 1, 1)): L*a*b* D50 -> XYZ -> Bradford to D65 -> Rec.709."""
    xyz50 = lab_to_xyz(COLORCHECKER24_LAB_D50, WHITE_D50_ICC)
    xyz65 = xyz50 @ bradford_matrix(WHITE_D50_ICC, WHITE_D65).T
    return xyz65 @ np.linalg.inv(_xyz_from_rec709()).T


def ciede2000(lab1: np.ndarray, lab2: np.ndarray, kl: float = 1.0, kc: float = 1.0, kh: float = 1.0) -> np.ndarray:
    """CIEDE2000 colour difference between L*a*b* colours (..., 3) -> (...,).

    Sharma, Wu and Dalal, "The CIEDE2000 color-difference formula: implementation notes,
    supplementary test data, and mathematical observations", Color Res. Appl. 30 (2005),
    eqs. (1)-(22), including their rule for the mean hue when |h1 - h2| > 180 deg.
    """
    lab1 = np.asarray(lab1, dtype=np.float64)
    lab2 = np.asarray(lab2, dtype=np.float64)
    l1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    l2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    c1 = np.hypot(a1, b1)
    c2 = np.hypot(a2, b2)
    c_mean7 = ((c1 + c2) / 2) ** 7
    g = 0.5 * (1 - np.sqrt(c_mean7 / (c_mean7 + 25.0**7)))
    a1p, a2p = (1 + g) * a1, (1 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    h1p = np.where((a1p == 0) & (b1 == 0), 0.0, h1p)
    h2p = np.where((a2p == 0) & (b2 == 0), 0.0, h2p)

    dl = l2 - l1
    dc = c2p - c1p
    chroma_zero = c1p * c2p == 0
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(chroma_zero, 0.0, dh)
    dH = 2 * np.sqrt(c1p * c2p) * np.sin(np.radians(dh) / 2)

    l_mean = (l1 + l2) / 2
    c_mean = (c1p + c2p) / 2
    h_sum = h1p + h2p
    h_mean = np.where(
        np.abs(h1p - h2p) <= 180, h_sum / 2, np.where(h_sum < 360, (h_sum + 360) / 2, (h_sum - 360) / 2)
    )
    h_mean = np.where(chroma_zero, h_sum, h_mean)
    t = (
        1 - 0.17 * np.cos(np.radians(h_mean - 30)) + 0.24 * np.cos(np.radians(2 * h_mean))
        + 0.32 * np.cos(np.radians(3 * h_mean + 6)) - 0.20 * np.cos(np.radians(4 * h_mean - 63))
    )
    d_theta = 30 * np.exp(-(((h_mean - 275) / 25) ** 2))
    c_mean_p7 = c_mean**7
    rc = 2 * np.sqrt(c_mean_p7 / (c_mean_p7 + 25.0**7))
    sl = 1 + 0.015 * (l_mean - 50) ** 2 / np.sqrt(20 + (l_mean - 50) ** 2)
    sc = 1 + 0.045 * c_mean
    sh = 1 + 0.015 * c_mean * t
    rt = -np.sin(np.radians(2 * d_theta)) * rc
    tl, tc, th = dl / (kl * sl), dc / (kc * sc), dH / (kh * sh)
    return np.sqrt(tl**2 + tc**2 + th**2 + rt * tc * th)


def fit_colour_matrix(camera: np.ndarray, reference: np.ndarray, neutral: np.ndarray) -> tuple[np.ndarray, float]:
    """The 3x3 matrix M and scale s minimising sum_i |M c_i - s r_i|^2 / |r_i|^2 subject to
    M n = (1, 1, 1): a neutral of camera colour n (normalized to mean 1) becomes Rec.709
    neutral with unit gain, so photo units are unchanged.

    Args:
        camera: (N, 3) measured white-balanced camera RGB of the patches (photo units).
        reference: (N, 3) their reference linear Rec.709 reflectances.
        neutral: (3,) camera RGB of the chart's neutral; it is divided by its mean.

    Returns:
        M (3, 3) with rgb709 = M @ camera, and s, the scale from reference reflectance to
        photo units (illumination times exposure), from the same fit.

    Equality-constrained linear least squares, solved exactly through its KKT system
    (Golub and Van Loan, Matrix Computations, sec. 6.2): the 9 entries of M, s and three
    Lagrange multipliers.
    """
    c = np.asarray(camera, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    n = np.asarray(neutral, dtype=np.float64)
    n = n / n.mean()
    w = 1.0 / np.maximum(np.linalg.norm(r, axis=1), 1e-6)
    # Unknowns x = (M row-major, s). Residual rows: for patch i, channel k:
    # w_i (M[k] . c_i - s r_ik).
    rows = []
    for k in range(3):
        a = np.zeros((len(c), 10))
        a[:, 3 * k:3 * k + 3] = c * w[:, None]
        a[:, 9] = -r[:, k] * w
        rows.append(a)
    a = np.concatenate(rows, axis=0)
    cons = np.zeros((3, 10))
    for k in range(3):
        cons[k, 3 * k:3 * k + 3] = n
    kkt = np.zeros((13, 13))
    kkt[:10, :10] = 2 * a.T @ a
    kkt[:10, 10:] = cons.T
    kkt[10:, :10] = cons
    rhs = np.concatenate([np.zeros(10), np.ones(3)])
    x = np.linalg.solve(kkt, rhs)
    return x[:9].reshape(3, 3), float(x[9])


def camera_neutral_estimate(camera: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(3,) the camera RGB of a true neutral, mean 1, from the patches: n = A^-1 (1, 1, 1)
    for the unconstrained least-squares matrix A (camera -> reference, relative weights).

    The chart's own greys are not exactly neutral (X-Rite's white 9.5 has b* = +2.9 under
    D65), so taking their camera colour as the neutral would bias the fit; all 24 patches
    determine A, and with it the camera's response to a neutral.
    """
    c = np.asarray(camera, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    w = 1.0 / np.maximum(np.linalg.norm(r, axis=1), 1e-6)
    a_t, *_ = np.linalg.lstsq(c * w[:, None], r * w[:, None], rcond=None)
    n = np.linalg.solve(a_t.T, np.ones(3))
    return n / n.mean()


# ----------------------------------------------------------------------------- chart


def detect_chart_mcc(bgr8: np.ndarray) -> np.ndarray | None:
    """Find a ColorChecker 24 with OpenCV's mcc module in an 8-bit BGR image.

    Returns (24, 4, 2) pixel coordinates (OpenCV's: pixel centres at integers) of the
    central part of each patch, in the reference order of PATCH_NAMES (mcc resolves the
    chart's orientation from its colours), or None when no chart is found.
    """
    import cv2

    detector = cv2.mcc.CCheckerDetector.create()
    if not detector.process(bgr8, 1):
        return None
    checker = detector.getBestColorChecker()
    if checker is None:
        return None
    polygons = np.asarray(checker.getColorCharts(), dtype=np.float64)
    if polygons.shape != (96, 2):
        return None
    return polygons.reshape(24, 4, 2)


def patches_from_corners(corners_uv: np.ndarray, fraction: float = 0.5) -> np.ndarray:
    """Patch polygons (24, 4, 2) from the chart's four outer corners (4, 2).

    The corners bound the 6 x 4 grid of patches, in the order: the dark-skin corner, the
    bluish-green corner, the black corner, the white corner. Each patch is the central
    `fraction` of its grid cell, mapped through the homography of the corners.
    """
    import cv2

    corners = np.asarray(corners_uv, dtype=np.float64)
    grid = np.array([[0, 0], [6, 0], [6, 4], [0, 4]], dtype=np.float64)
    h = cv2.getPerspectiveTransform(grid.astype(np.float32), corners.astype(np.float32))
    half = fraction / 2
    out = np.zeros((24, 4, 2))
    for k in range(24):
        row, col = divmod(k, 6)
        cx, cy = col + 0.5, row + 0.5
        square = np.array([[cx - half, cy - half], [cx + half, cy - half],
                           [cx + half, cy + half], [cx - half, cy + half]])
        out[k] = cv2.perspectiveTransform(square[None].astype(np.float64), h)[0]
    return out


def patch_means(rgb: np.ndarray, mask: np.ndarray, polygons: np.ndarray,
                min_valid: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean RGB (24, 3) over the valid pixels inside each polygon (24, 4, 2, OpenCV pixel
    coordinates), and the valid fraction of each (24,). A patch with less than `min_valid`
    of its pixels valid gets NaN."""
    import cv2

    h, w = mask.shape
    means = np.full((len(polygons), 3), np.nan)
    fractions = np.zeros(len(polygons))
    for k, poly in enumerate(polygons):
        inside = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(inside, np.rint(poly).astype(np.int32), 1)
        inside = inside.astype(bool)
        total = int(inside.sum())
        good = inside & mask
        fractions[k] = good.sum() / total if total else 0.0
        if total and fractions[k] >= min_valid:
            means[k] = rgb[good].mean(axis=0)
    return means, fractions


# ----------------------------------------------------------------------------- entry


@dataclass(frozen=True)
class Conf:
    """Options of the colour calibration."""

    min_valid_fraction: float = 0.5
    """A patch with fewer valid (unclipped) pixels than this fraction of its area is an error."""
    max_neutral_cast: float = 0.01
    """The file's white balance is trusted, and the matrix maps (1, 1, 1) exactly to
    neutral, unless the chart shows a neutral departing from (1, 1, 1) by more than this
    fraction in a channel; then the matrix maps the chart's neutral to neutral instead
    (correcting the white balance), with a warning."""
    detection_max_size: int = 2048
    """The chart is detected on a copy area-averaged to at most this many pixels on its
    longer side (mcc is slow on full sensors); patches are sampled at full size."""
    max_delta_e: float = 10.0
    """A fit whose worst patch differs by more than this CIEDE2000 is refused (wrong
    chart, wrong patch order, or a non-uniformly lit chart)."""


def given_corners(folder: Path) -> np.ndarray | None:
    """corners_px of colorchecker.toml in `folder` (OpenCV pixels), None without the file;
    CaptureError naming it when malformed."""
    path = folder / "colorchecker.toml"
    if not path.is_file():
        return None
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaptureError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"corners_px"})
    if unknown:
        raise CaptureError(f"{path}: unknown key(s) {', '.join(unknown)}; the only key is corners_px")
    corners = np.asarray(data.get("corners_px", []), dtype=np.float64)
    if corners.shape != (4, 2):
        raise CaptureError(
            f"{path}: corners_px must be four [u, v] pixel positions (dark skin, bluish green, "
            f"black, white corner of the patch grid), got {data.get('corners_px')!r}"
        )
    return corners - 0.5  # COLMAP pixel convention (centres at +0.5) -> OpenCV's


def validate(in_dir: Path) -> None:
    """Check the folder before any stage runs: colorchecker.toml when present, and a photo."""
    given_corners(Path(in_dir))
    find_photos(Path(in_dir), "ColorChecker calibration")


def calibrate(in_dir: Path, out_path: Path, conf: Conf = Conf(), linearize_conf=None) -> dict:
    """Fit the colour matrix of the ColorChecker photo (or bracket) in `in_dir` and write
    `out_path` (JSON, CAPTURE.md): {"matrix", "delta_e2000", "reference"} plus the
    chart's measured neutral, the fit's scale and how the chart was found.

    `colorchecker.toml` in `in_dir`, optional, gives `corners_px` (COLMAP pixels) and
    skips detection.
    """
    in_dir = Path(in_dir)
    files = find_photos(in_dir, "ColorChecker calibration", exclude=out_path)
    image = linearize(files, linearize_conf, colour_matrix=np.eye(3))
    warnings: list[str] = []
    corners = given_corners(in_dir)
    if corners is not None:
        polygons = patches_from_corners(corners)
        method = "corners_px of colorchecker.toml"
    else:
        small, factor = shrink_for_detection(tone_map_bgr8(image.rgb, image.mask), conf.detection_max_size)
        polygons = detect_chart_mcc(small)
        if polygons is not None:
            polygons = (polygons + 0.5) * factor - 0.5
        method = "OpenCV mcc"
        if polygons is None:
            raise CaptureError(
                f"{in_dir}: OpenCV's mcc detector found no ColorChecker 24 in {files[0].name}. "
                f"Fill more of the frame with the chart, light it evenly, or give its corners in "
                f"{in_dir / 'colorchecker.toml'} as corners_px = [[u, v], ...] (dark skin, bluish "
                f"green, black, white corner of the patch grid, in pixels)"
            )
    camera, fractions = patch_means(image.rgb, image.mask, polygons, conf.min_valid_fraction)
    bad = [PATCH_NAMES[k] for k in range(24) if not np.all(np.isfinite(camera[k]))]
    if bad:
        raise CaptureError(
            f"{in_dir}: too few valid pixels in patch(es) {', '.join(bad)} (clipped or outside "
            f"the photo; valid fractions {np.round(fractions, 2).tolist()}); reshoot with less "
            f"exposure or the whole chart in view"
        )
    reference = reference_rec709()
    neutral = camera_neutral_estimate(camera, reference)
    cast = float(np.max(np.abs(neutral - 1.0)))
    if cast > conf.max_neutral_cast:
        warnings.append(
            f"the chart's neutral is not neutral in the file's white balance (camera RGB "
            f"{np.round(neutral, 4).tolist()}); the matrix maps it to neutral, so it also "
            f"corrects the white balance"
        )
    else:
        neutral = np.ones(3)
    matrix, scale = fit_colour_matrix(camera, reference, neutral)
    if not scale > 0:
        raise StageError(f"{in_dir}: the colour fit gave a non-positive scale {scale:.4g}; is it a ColorChecker 24?")
    corrected = camera @ matrix.T / scale
    # No clipping: cyan lies outside Rec.709 (R < 0) and its Lab is still defined via XYZ.
    delta_e = ciede2000(rec709_to_lab(reference), rec709_to_lab(corrected))
    if float(delta_e.max()) > conf.max_delta_e:
        raise StageError(
            f"{in_dir}: the colour fit is poor: worst CIEDE2000 {delta_e.max():.2f} "
            f"({PATCH_NAMES[int(delta_e.argmax())]}) > {conf.max_delta_e}; check the chart is a "
            f"ColorChecker 24 (post-2014) lit evenly, and that the patches were found "
            f"(found by {method})"
        )
    for w in warnings:
        log.warning("%s: %s", in_dir, w)
    result = {
        "matrix": matrix.tolist(),
        "delta_e2000": [round(float(d), 4) for d in delta_e],
        "reference": REFERENCE,
        "delta_e2000_mean": float(delta_e.mean()),
        "delta_e2000_max": float(delta_e.max()),
        "neutral_camera": neutral.tolist(),
        "scale": scale,
        "detection": method,
        "photos": [f.name for f in files],
        "warnings": warnings,
    }
    write_json(out_path, result)
    return result


def load_matrix(path: Path) -> np.ndarray:
    """The (3, 3) colour matrix of a colour.json (white-balanced camera RGB -> linear
    Rec.709), for stages.linearize's `colour_matrix`."""
    data = read_json(path)
    m = np.asarray(data.get("matrix") if isinstance(data, dict) else None, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise CaptureError(f"{path}: 'matrix' must be a 3x3 list of numbers; rerun `python -m pipeline calib colour`")
    return m
