"""Camera intrinsics from ChArUco board photos (../shared/CAPTURE.md, "Calibration
inputs and outputs"), with OpenCV's aruco module (the 4.7+/5 CharucoDetector API) and
cv2.calibrateCamera.

Output is COLMAP's OPENCV model (fx, fy, cx, cy, k1, k2, p1, p2) in full-sensor pixels
with pixel centres at +0.5: OpenCV puts pixel centres at integer coordinates, so the
principal point is shifted by half a pixel (cx_colmap = cx_opencv + 0.5).

The photos may be RAW (linearized, then tone-mapped for the detector) or ordinary
display images, JPEG, PNG or 8-bit TIFF, read as they are: intrinsics are geometry
only, and need no radiometry. A display image is read without its EXIF orientation, in
the sensor's pixel grid, and the intrinsics are in its pixels: a JPEG the camera wrote
at a reduced size calibrates that size, not the RAW sensor's.
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import CaptureError, StageError
from core.files import write_json

from .photos import find_photos, linearize, tone_map_bgr8

log = logging.getLogger("pipeline.calib.intrinsics")


@dataclass(frozen=True)
class Board:
    """The ChArUco board of board.toml (CAPTURE.md)."""

    squares_x: int
    """Squares along the board's width."""
    squares_y: int
    """Squares along the board's height."""
    square_length: float
    """Side of a chessboard square, any unit."""
    marker_length: float
    """Side of an ArUco marker, the same unit."""
    dictionary: str
    """An OpenCV aruco dictionary name, e.g. DICT_5X5_100."""
    legacy_pattern: bool = False
    """Boards with an even number of rows printed by OpenCV < 4.6 or calib.io use the
    legacy layout (CharucoBoard.setLegacyPattern); a mismatch finds no corners at all."""
    detector_params: Path | None = None
    """An OpenCV aruco DetectorParameters file (YAML, as OpenCV's calibration samples
    read it), resolved against board.toml's folder; None: OpenCV's defaults."""

    def opencv(self):
        """The cv2.aruco.CharucoBoard."""
        import cv2

        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length, self.marker_length,
            cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)),
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def detector_parameters(self):
        """The cv2.aruco.DetectorParameters of `detector_params`, or None for OpenCV's defaults."""
        import cv2

        if self.detector_params is None:
            return None
        params = cv2.aruco.DetectorParameters()
        try:
            # A file OpenCV cannot parse raises from the constructor (cv2.error, surfacing
            # as SystemError in some builds).
            storage = cv2.FileStorage(str(self.detector_params), cv2.FILE_STORAGE_READ)
            try:
                ok = storage.isOpened() and params.readDetectorParameters(storage.root())
            finally:
                storage.release()
        except (cv2.error, SystemError):
            ok = False
        if not ok:
            raise CaptureError(f"{self.detector_params}: not an OpenCV DetectorParameters file (YAML with keys such "
                               f"as adaptiveThreshWinSizeMin); fix it or remove detector_params from board.toml")
        return params


def load_board(path: Path) -> Board:
    """Parse and validate board.toml."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise CaptureError(
            f"{path}: missing. A ChArUco folder needs board.toml with squares_x, squares_y, "
            f"square_length, marker_length and dictionary (see CAPTURE.md)"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaptureError(f"{path}: not valid TOML ({exc})") from None
    fields = ("squares_x", "squares_y", "square_length", "marker_length", "dictionary", "legacy_pattern",
              "detector_params")
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise CaptureError(f"{path}: unknown key(s) {', '.join(unknown)}; valid keys are {', '.join(fields)}")
    missing = [k for k in fields[:5] if k not in data]
    if missing:
        raise CaptureError(f"{path}: missing key(s) {', '.join(missing)}")
    for k in ("squares_x", "squares_y"):
        if isinstance(data[k], bool) or not isinstance(data[k], int) or data[k] < 2:
            raise CaptureError(f"{path}: {k} must be an integer >= 2, got {data[k]!r}")
    for k in ("square_length", "marker_length"):
        if isinstance(data[k], bool) or not isinstance(data[k], (int, float)) or not data[k] > 0:
            raise CaptureError(f"{path}: {k} must be a positive number, got {data[k]!r}")
    if not data["marker_length"] < data["square_length"]:
        raise CaptureError(f"{path}: marker_length must be smaller than square_length")
    names = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
    if not isinstance(data["dictionary"], str) or data["dictionary"] not in names:
        raise CaptureError(f"{path}: dictionary {data['dictionary']!r} is not one of {', '.join(names)}")
    legacy = data.get("legacy_pattern", False)
    if not isinstance(legacy, bool):
        raise CaptureError(f"{path}: legacy_pattern must be true or false")
    detector = data.get("detector_params")
    if detector is not None:
        if not isinstance(detector, str):
            raise CaptureError(f"{path}: detector_params must be a file name, got {detector!r}")
        detector = path.parent / detector
        if not detector.is_file():
            raise CaptureError(f"{path}: detector_params names {detector}, which is missing")
    board = Board(int(data["squares_x"]), int(data["squares_y"]), float(data["square_length"]),
                  float(data["marker_length"]), data["dictionary"], legacy, detector)
    board.detector_parameters()
    return board


@dataclass(frozen=True)
class Conf:
    """Options of the intrinsics calibration."""

    min_corners: int = 12
    """A photo with fewer ChArUco corners is left out (and said so)."""
    min_photos: int = 3
    """At least this many usable photos: focal length and distortion need several views
    at different angles (Zhang 2000)."""
    max_rms_px: float = 2.0
    """A calibration whose reprojection RMS exceeds this is refused (blur, a wrong
    board.toml, or a lens the OPENCV model cannot describe)."""
    max_focal_se: float = 0.01
    """A focal length whose standard error exceeds this fraction of it is reported with a
    warning: the photos do not pin it down (too few, or too similar, views of the board)."""


def detect_corners(gray8: np.ndarray, board, detector_params=None, refine: bool = True
                   ) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners of one 8-bit grey image: (N, 2) OpenCV pixel positions (centres at
    integers) and (N,) corner ids; N = 0 when the board is not found. `detector_params`:
    a cv2.aruco.DetectorParameters (None: OpenCV's defaults); `refine` False keeps
    CharucoDetector's own corners, as OpenCV's calibration samples do.

    CharucoDetector's own corners are off by a few tenths of a pixel on sharp synthetic
    boards; a cv2.cornerSubPix pass with a window inside the white margin around the
    markers brings them to a few hundredths (bench/README.md, "calib", measures both). A
    wider window reaches into the markers and
    biases the saddle point, so its half-size is 12% of the square's size in pixels.
    """
    import cv2

    if detector_params is None:
        detector = cv2.aruco.CharucoDetector(board)
    else:
        detector = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), detector_params)
    corners, ids, _, _ = detector.detectBoard(gray8)
    if ids is None or corners is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    corners = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    ids = np.asarray(ids, dtype=int).ravel()
    if not refine:
        return corners.reshape(-1, 2).astype(np.float64), ids
    half = max(2, int(0.12 * _square_size_px(corners.reshape(-1, 2), ids, board.getChessboardSize()[0] - 1)))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    corners = cv2.cornerSubPix(gray8, corners, (half, half), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64), ids


def _square_size_px(corners: np.ndarray, ids: np.ndarray, per_row: int) -> float:
    """Median image distance between horizontally adjacent ChArUco corners (ids k, k+1 in
    one row of `per_row` corners); the smallest inter-corner distance when none are adjacent."""
    where = {int(i): k for k, i in enumerate(ids)}
    d = [np.linalg.norm(corners[where[i + 1]] - corners[where[i]])
         for i in where if i + 1 in where and (i + 1) % per_row != 0]
    if d:
        return float(np.median(d))
    if len(corners) < 2:
        return 0.0
    diff = np.linalg.norm(corners[:, None] - corners[None], axis=-1)
    return float(np.min(diff[diff > 0]))


@dataclass(frozen=True)
class Calibration:
    """What calibrate_from_corners found."""

    params: np.ndarray
    """(8,) COLMAP OPENCV fx, fy, cx, cy (shifted by +0.5), k1, k2, p1, p2."""
    k3: float
    """OpenCV's third radial coefficient: 0 (held) for the OPENCV model."""
    rms_px: float
    """Overall reprojection RMS, pixels."""
    per_photo_rms_px: np.ndarray
    """(P,) each photo's reprojection RMS, pixels."""
    se: np.ndarray
    """(4,) standard errors of fx, fy, cx, cy (OpenCV's, from the Jacobian at the fit)."""


def calibrate_from_corners(board, detections: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int],
                           fix_k3: bool = True) -> Calibration:
    """cv2.calibrateCameraExtended on ChArUco detections, with the OPENCV model (k3 held
    at 0) or, `fix_k3` False, OpenCV's 5-coefficient model (k1, k2, p1, p2, k3: what
    OpenCV's calibration samples fit, to compare with their results).

    Args:
        board: cv2.aruco.CharucoBoard.
        detections: per photo, (N, 2) OpenCV pixel corners and (N,) ids.
        size: (width, height) in pixels.
    """
    import cv2

    obj_points, img_points = [], []
    for corners, ids in detections:
        obj, img = board.matchImagePoints(corners.reshape(-1, 1, 2).astype(np.float32), ids.reshape(-1, 1))
        obj_points.append(np.asarray(obj, dtype=np.float32).reshape(-1, 1, 3))
        img_points.append(np.asarray(img, dtype=np.float32).reshape(-1, 1, 2))
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, dist, rvecs, tvecs, sd_intrinsics, _, _ = cv2.calibrateCameraExtended(
        obj_points, img_points, size, None, None, flags=cv2.CALIB_FIX_K3 if fix_k3 else 0, criteria=criteria
    )
    per_photo = []
    for obj, img, rv, tv in zip(obj_points, img_points, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, k, dist)
        per_photo.append(float(np.sqrt(np.mean(np.sum((proj - img).reshape(-1, 2) ** 2, axis=1)))))
    d = np.asarray(dist, dtype=np.float64).ravel()
    params = np.array([k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5, d[0], d[1], d[2], d[3]])
    return Calibration(params, float(d[4]) if d.size > 4 else 0.0, float(rms), np.array(per_photo),
                       np.asarray(sd_intrinsics, dtype=np.float64).ravel()[:4])


DISPLAY_SUFFIXES = (".jpg", ".jpeg", ".png")
"""Display images calibrate geometry as they are; TIFFs are read so when 8-bit."""
IMAGE_SUFFIXES = DISPLAY_SUFFIXES + (".tif", ".tiff")


def _display_gray(path: Path) -> np.ndarray | None:
    """An 8-bit grey copy of a JPEG, PNG or 8-bit TIFF in the sensor's pixel grid (EXIF
    orientation ignored); None for a TIFF of more bits (linearized as a linear photo)."""
    import cv2

    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is not None and image.dtype != np.uint8:
            return None
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if gray is None:
        raise CaptureError(f"{path}: cannot be read as an image (truncated or not a {suffix[1:].upper()}); "
                           f"copy it again or remove it")
    return gray


def validate(in_dir: Path) -> None:
    """Check the folder before any stage runs: board.toml (and its detector_params) and
    at least one photo or image; CaptureError naming the file otherwise."""
    load_board(Path(in_dir) / "board.toml")
    find_photos(Path(in_dir), "ChArUco calibration", images=IMAGE_SUFFIXES)


def calibrate(in_dir: Path, out_path: Path, conf: Conf = Conf(), linearize_conf=None) -> dict:
    """Calibrate the camera from the ChArUco photos and board.toml in `in_dir`; write the
    CAPTURE.md intrinsics JSON to `out_path` and return it."""
    in_dir = Path(in_dir)
    board_spec = load_board(in_dir / "board.toml")
    board = board_spec.opencv()
    detector_params = board_spec.detector_parameters()
    files = find_photos(in_dir, "ChArUco calibration", exclude=out_path, images=IMAGE_SUFFIXES)
    size = None
    used, detections, counts, skipped, kinds = [], [], {}, [], set()
    for f in files:
        gray = _display_gray(f) if f.suffix.lower() in IMAGE_SUFFIXES else None
        if gray is None:
            image = linearize([f], linearize_conf)
            gray = np.ascontiguousarray(tone_map_bgr8(image.rgb, image.mask)[:, :, 1])
            kinds.add("raw")
        else:
            kinds.add("display")
        h, w = gray.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CaptureError(f"{f}: {w}x{h} pixels, but {files[0].name} is {size[0]}x{size[1]}; "
                               f"every ChArUco photo must come from the same camera at the same size")
        corners, ids = detect_corners(gray, board, detector_params)
        counts[f.name] = len(ids)
        if len(ids) < conf.min_corners:
            skipped.append(f"{f.name}: {len(ids)} corners found, {conf.min_corners} needed; left out")
            continue
        used.append(f)
        detections.append((corners, ids))
    total = (board_spec.squares_x - 1) * (board_spec.squares_y - 1)
    if len(used) < conf.min_photos:
        found = ", ".join(f"{name}: {n}" for name, n in counts.items())
        raise CaptureError(
            f"{in_dir}: too few ChArUco corners: {len(used)} photo(s) with at least {conf.min_corners} "
            f"of the board's {total} corners, {conf.min_photos} needed (corners found per photo: {found}). "
            f"Check board.toml matches the printed board (size, dictionary, legacy_pattern), and "
            f"photograph the whole board sharply from {conf.min_photos} or more angles"
        )
    fit = calibrate_from_corners(board, detections, size)
    params, rms, per_photo = fit.params, fit.rms_px, fit.per_photo_rms_px
    focal_se = fit.se[:2] / params[:2]
    if np.any(focal_se > conf.max_focal_se):
        skipped.append(
            f"focal length fx {params[0]:.1f} +- {fit.se[0]:.1f}, fy {params[1]:.1f} +- {fit.se[1]:.1f} px "
            f"({100 * focal_se.max():.1f} %, more than {100 * conf.max_focal_se:g} %): the {len(used)} photos do not "
            f"determine it; photograph the board from more angles, tilted 30-45 degrees, filling the frame")
    if rms > conf.max_rms_px:
        raise StageError(
            f"{in_dir}: ChArUco calibration reprojection RMS {rms:.3f} px > {conf.max_rms_px} px "
            f"(per photo {np.round(per_photo, 3).tolist()}); reshoot blurred photos or check board.toml"
        )
    for s in skipped:
        log.warning("%s: %s", in_dir, s)
    result = {
        "model": "OPENCV",
        "width": size[0],
        "height": size[1],
        "params": params.tolist(),
        "rms_px": rms,
        "photos": [{"photo": f.name, "rms_px": r, "corners": len(d[1])}
                   for f, r, d in zip(used, per_photo, detections)],
        "se_px": {"fx": fit.se[0], "fy": fit.se[1], "cx": fit.se[2], "cy": fit.se[3]},
        "inputs": ("display images (JPEG/PNG/8-bit TIFF) read as they are: geometry only, in their pixels"
                   if kinds == {"display"} else "RAW photos, linearized" if kinds == {"raw"}
                   else "RAW photos and display images (geometry only)"),
        "warnings": skipped,
    }
    write_json(out_path, result)
    return result
