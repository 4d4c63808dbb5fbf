"""Every input of a capture is read and checked before any stage runs (issue 21): one
bad input of each kind through `python -m pipeline run` (in-process) is exit 2 with a
message naming the file, no traceback, and nothing written to OUT; a stage command
validates the same way."""

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.__main__ import main
from core.files import write_exr
from pipeline.run import load_capture_and_options, validate_inputs
from test_run import TETRAHEDRON_PLY

PLY_HEADER = ("ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
              "element face {nf}\nproperty list uchar int vertex_indices\nend_header\n")
IDENTITY_CAMERA = {"model": "PINHOLE", "width": 8, "height": 6, "params": [10, 10, 4, 3],
                   "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 1]}
BOARD_TOML = ('squares_x = 5\nsquares_y = 7\nsquare_length = 0.04\nmarker_length = 0.02\n'
              'dictionary = "DICT_6X6_250"\n')


def _capture(root: Path, toml: str = "") -> Path:
    (root / "photos").mkdir(parents=True)
    (root / "capture.toml").write_text(toml)
    (root / "object.ply").write_text(TETRAHEDRON_PLY)
    (root / "photos" / "a.dng").write_bytes(b"not read: validation comes first")
    return root


def _write(root: Path, rel: str, content) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif isinstance(content, np.ndarray):
        write_exr(path, content.astype(np.float32))
    else:
        path.write_text(content if isinstance(content, str) else json.dumps(content))


def _envmap(h, w, nan=False):
    image = np.ones((h, w, 3), np.float32)
    if nan:
        image[1, 2, 0] = np.nan
    return image


# (id, capture.toml, {file: content}, the file the message must name, what it must say)
CASES = [
    ("mesh_empty", "", {"object.ply": "ply\n"}, "object.ply", "no triangles"),
    ("mesh_nan", "", {"object.ply": PLY_HEADER.format(nv=3, nf=1) + "0 0 0\n1 nan 0\n0 1 0\n3 0 1 2\n"},
     "object.ply", "NaN or infinity"),
    ("mesh_face_index", "", {"object.ply": PLY_HEADER.format(nv=3, nf=2) + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n3 0 1 7\n"},
     "object.ply", "vertices that do not exist"),
    ("mesh_zero_area", "", {"object.ply": PLY_HEADER.format(nv=3, nf=1) + "0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n"},
     "object.ply", "zero area"),
    ("context_mesh", "[object]\ncontext = ['context/marker.ply']\n", {"context/marker.ply": "ply\n"},
     "marker.ply", "no triangles"),
    ("envmap_unreadable", "[lighting]\nenvmap = 'lighting/env.exr'\n", {"lighting/env.exr": b"not an exr"},
     "env.exr", "cannot read"),
    ("envmap_not_2to1", "[lighting]\nenvmap = 'lighting/env.exr'\n", {"lighting/env.exr": _envmap(8, 8)},
     "env.exr", "2:1"),
    ("envmap_nan", "[lighting]\nenvmap = 'lighting/env.exr'\n", {"lighting/env.exr": _envmap(8, 16, nan=True)},
     "env.exr", "NaN or infinite"),
    ("material_unknown_model", "[material]\nknown = 'mat.json'\n", {"mat.json": {"model": "phong", "kd": [1, 1, 1]}},
     "mat.json", "not one of"),
    ("material_not_json", "[material]\nknown = 'mat.json'\n", {"mat.json": "{kd: oops"}, "mat.json", "not a readable"),
    ("poses_not_json", "[poses]\npath = 'cams.json'\n", {"cams.json": "[{"}, "cams.json", "not valid JSON"),
    ("poses_missing_photo", "[poses]\npath = 'cams.json'\n",
     {"cams.json": [{**IDENTITY_CAMERA, "photo": "photos/b.dng"}]},
     "cams.json", "no camera for photo(s) photos/a.dng"),
    ("poses_not_rotation", "[poses]\npath = 'cams.json'\n",
     {"cams.json": [{**IDENTITY_CAMERA, "photo": "photos/a.dng", "R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}]},
     "cams.json", "not a rotation"),
    ("charuco_no_board", "", {"calib/charuco/a.jpg": b"jpeg"}, "board.toml", "missing"),
    ("charuco_bad_board", "", {"calib/charuco/board.toml": BOARD_TOML + "colour = 'red'\n",
                               "calib/charuco/a.jpg": b"jpeg"}, "board.toml", "unknown key"),
    ("charuco_no_photos", "", {"calib/charuco/board.toml": BOARD_TOML}, "charuco", "no photos found"),
    ("colorchecker_no_photos", "", {"calib/colorchecker/notes.txt": "x"}, "colorchecker", "no photos found"),
    ("colorchecker_bad_toml", "", {"calib/colorchecker/colorchecker.toml": "corners_px = [[1, 2]]\n",
                                   "calib/colorchecker/a.dng": b"raw"}, "colorchecker.toml", "four [u, v]"),
    ("probe_no_toml", "", {"calib/probe/a.dng": b"raw"}, "probe.toml", "missing"),
    ("flatfield_no_photos", "", {"calib/flatfield/readme.md": "x"}, "flatfield", "no photos found"),
]


@pytest.mark.parametrize("toml, files, name, match", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_refused_before_any_stage(tmp_path, capsys, toml, files, name, match):
    data = _capture(tmp_path / "cap", toml)
    for rel, content in files.items():
        _write(data, rel, content)
    out = tmp_path / "out"
    assert main(["run", str(data), "--out", str(out), "-q", "--no-report"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and name in err and match in err, err
    assert "Traceback" not in err
    assert not out.exists(), "nothing is written before the inputs are validated"


def test_stage_command_validates_first(tmp_path, capsys):
    """`python -m pipeline gather` (any stage) reads the inputs before it runs."""
    data = _capture(tmp_path / "cap", "[lighting]\nenvmap = 'lighting/env.exr'\n")
    _write(data, "lighting/env.exr", _envmap(8, 16, nan=True))
    out = tmp_path / "out"
    assert main(["gather", str(data), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "env.exr" in err and "NaN" in err and "Traceback" not in err
    assert not out.exists()


def test_good_inputs_pass(tmp_path):
    """The same kinds of input, well formed, pass (the checks are not merely strict)."""
    data = _capture(tmp_path / "cap", "[object]\ncontext = ['context/m.ply']\n[lighting]\nenvmap = 'lighting/env.exr'\n"
                                      "[poses]\npath = 'cams.json'\n")
    _write(data, "context/m.ply", TETRAHEDRON_PLY)
    _write(data, "lighting/env.exr", _envmap(8, 16))
    _write(data, "cams.json", [{**IDENTITY_CAMERA, "photo": "photos/a.dng"}])
    _write(data, "calib/charuco/board.toml", BOARD_TOML)
    _write(data, "calib/charuco/a.jpg", b"jpeg")
    _write(data, "calib/flatfield/a.dng", b"raw")
    capture, _ = load_capture_and_options(data)
    validate_inputs(capture)
