"""Camera intrinsics from ChArUco board photos (../shared/CAPTURE.md, "Calibration
inputs and outputs"), with OpenCV's aruco module (the 4.7+/5 CharucoDetector API) and
cv2.calibrateCamera.

Output is COLMAP's OPENCV model (fx, fy, cx, cy, k1, k2, p1, p2) in full-sensor pixels
with pixel centres at +0.5: OpenCV puts pixel centres at integer coordinates, so the
principal point is shifted by half a pixel (cx_colmap = cx_opencv + 0.5).
"""

from __future__ import annotations

import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import CaptureError, StageError
from pipeline.files import write_json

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

    def opencv(self):
        """The cv2.aruco.CharucoBoard."""
        import cv2

        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length, self.marker_length,
            cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)),
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board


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
    fields = ("squares_x", "squares_y", "square_length", "marker_length", "dictionary", "legacy_pattern")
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
    return Board(int(data["squares_x"]), int(data["squares_y"]), float(data["square_length"]),
                 float(data["marker_length"]), data["dictionary"], legacy)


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


def detect_corners(gray8: np.ndarray, board) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners of one 8-bit grey image: (N, 2) OpenCV pixel positions (centres at
    integers) and (N,) corner ids; N = 0 when the board is not found.

    CharucoDetector's own corners are off by 0.15-0.4 px on sharp synthetic boards
    (measured); a cv2.cornerSubPix pass with a window inside the white margin around the
    markers brings them to 0.02-0.05 px. A wider window reaches into the markers and
    biases the saddle point, so its half-size is 12% of the square's size in pixels.
    """
    import cv2

    detector = cv2.aruco.CharucoDetector(board)
    corners, ids, _, _ = detector.detectBoard(gray8)
    if ids is None or corners is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=int)
    corners = np.asarray(corners, dtype=np.float32).reshape(-1, 1, 2)
    ids = np.asarray(ids, dtype=int).ravel()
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


def calibrate_from_corners(board, detections: list[tuple[np.ndarray, np.ndarray]], size: tuple[int, int]):
    """cv2.calibrateCamera on ChArUco detections with the OPENCV model (k3 fixed at 0).

    Args:
        board: cv2.aruco.CharucoBoard.
        detections: per photo, (N, 2) OpenCV pixel corners and (N,) ids.
        size: (width, height) in pixels.

    Returns:
        (params (8,) COLMAP OPENCV with cx, cy shifted by +0.5, overall RMS px,
        per-photo RMS px (P,)).
    """
    import cv2

    obj_points, img_points = [], []
    for corners, ids in detections:
        obj, img = board.matchImagePoints(corners.reshape(-1, 1, 2).astype(np.float32), ids.reshape(-1, 1))
        obj_points.append(np.asarray(obj, dtype=np.float32).reshape(-1, 1, 3))
        img_points.append(np.asarray(img, dtype=np.float32).reshape(-1, 1, 2))
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj_points, img_points, size, None, None, flags=cv2.CALIB_FIX_K3, criteria=criteria
    )
    per_photo = []
    for obj, img, rv, tv in zip(obj_points, img_points, rvecs, tvecs):
        proj, _ = cv2.projectPoints(obj, rv, tv, k, dist)
        per_photo.append(float(np.sqrt(np.mean(np.sum((proj - img).reshape(-1, 2) ** 2, axis=1)))))
    d = np.asarray(dist, dtype=np.float64).ravel()
    params = np.array([k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5, d[0], d[1], d[2], d[3]])
    return params, float(rms), np.array(per_photo)


def calibrate(in_dir: Path, out_path: Path, conf: Conf = Conf(), linearize_conf=None) -> dict:
    """Calibrate the camera from the ChArUco photos and board.toml in `in_dir`; write the
    CAPTURE.md intrinsics JSON to `out_path` and return it."""
    in_dir = Path(in_dir)
    board_spec = load_board(in_dir / "board.toml")
    board = board_spec.opencv()
    files = find_photos(in_dir, "ChArUco calibration", exclude=out_path)
    size = None
    used, detections, counts, skipped = [], [], {}, []
    for f in files:
        image = linearize([f], linearize_conf)
        h, w = image.rgb.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CaptureError(f"{f}: {w}x{h} pixels, but {files[0].name} is {size[0]}x{size[1]}; "
                               f"every ChArUco photo must come from the same camera at the same size")
        gray = np.ascontiguousarray(tone_map_bgr8(image.rgb, image.mask)[:, :, 1])
        corners, ids = detect_corners(gray, board)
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
    params, rms, per_photo = calibrate_from_corners(board, detections, size)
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
        "photos": [{"photo": f.name, "rms_px": r, "corners": len(d[1])} for f, r, d in zip(used, per_photo, detections)],
        "warnings": skipped,
    }
    write_json(out_path, result)
    return result
