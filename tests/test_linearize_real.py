"""Stage linearize on real RAW files from real cameras (../shared/realdata/raw, see its
README.md), against an independent reference: LibRaw's own linear rendering
(rawpy.postprocess with gamma 1, no auto brightness, 16 bits, the same white balance and
LibRaw's camera matrix); and the bad files a user's card can hold, refused early with a
message naming the file and the likely cause."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from pipeline.__main__ import main as cli
from core.errors import CaptureError
from core.develop.colour import colour_for, colour_matrix_problem
from core.develop.demosaic import DEMOSAIC_METHODS
from stages import linearize as lin

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
RAW = REALDATA / "raw"
needs_realdata = pytest.mark.skipif(not RAW.is_dir(), reason=f"{RAW} is absent (the shared real-data folder)")

TOL = {
    # Issue 21: per channel, every compared pixel within 1 % of LibRaw's linear output.
    # Both decode the same integers with the same levels, white balance, bilinear demosaic
    # and matrix; what differs is LibRaw's 16-bit rounding and its integer matrix
    # arithmetic (bench/README.md, "linearize on real sensors").
    "libraw_rel": 0.01,
    # Compared pixels: LibRaw's output above 1 % of full scale (its 16-bit rounding is
    # then below 0.01 %) and below 99 % (LibRaw clips at 65535 after the matrix).
    "ref_range": (0.01, 0.99),
}

GOOD = {
    # file: (make, model) as LibRaw (or EXIF) names them
    "canon_eos_d30.crw": ("Canon", "EOS D30"),
    "kodak_dc50.kdc": ("Eastman Kodak Company", "Kodak Digital Science DC50 Zoom Camera"),
}


def libraw_linear(path: Path, neutral: np.ndarray) -> np.ndarray:
    """LibRaw's linear sRGB rendering of `path` in [0, 1]: gamma 1, no auto brightness,
    16 bits, its bilinear demosaic, its camera matrix, the white balance 1 / neutral, the
    levels as read (no adjust_maximum) and no highlight clipping before the matrix
    (HighlightMode.Ignore scales the multipliers so that the largest is 1)."""
    import rawpy

    mul = 1.0 / np.asarray(neutral, dtype=np.float64)
    with rawpy.imread(str(path)) as raw:
        rgb = raw.postprocess(
            gamma=(1, 1), no_auto_bright=True, output_bps=16, use_camera_wb=False, use_auto_wb=False,
            user_wb=[float(mul[0]), float(mul[1]), float(mul[2]), float(mul[1])],
            demosaic_algorithm=rawpy.DemosaicAlgorithm.LINEAR, highlight_mode=rawpy.HighlightMode.Ignore,
            adjust_maximum_thr=0.0, output_color=rawpy.ColorSpace.sRGB, user_flip=0, bright=1.0)
    return rgb.astype(np.float64) / 65535.0, mul.max()


@needs_realdata
@pytest.mark.parametrize("name", sorted(GOOD))
def test_real_raw_matches_libraw(name):
    path = RAW / name
    image = lin.linearize_view([path], lin.Conf(interpolation_variance=0.0))
    meta = image.meta
    assert (meta["pipeline:make"], meta["pipeline:model"]) == GOOD[name]
    assert meta["pipeline:colour_source"] != "identity (no colour matrix known)"
    assert image.mask.mean() > 0.9
    ref, largest_mul = libraw_linear(path, np.array(meta["pipeline:neutral"]))
    # Photo units are ((raw - black) / (white - black)) / E, white-balanced with green = 1;
    # LibRaw's are (raw - black) / (white - black) times the multipliers over the largest.
    ours = image.rgb.astype(np.float64) * meta["pipeline:exposure"] / largest_mul
    lo, hi = TOL["ref_range"]
    compared = image.mask & np.all(ref > lo, axis=2) & np.all(ref < hi, axis=2)
    # One pixel in from anything left out: the border rules of the two demosaics differ.
    compared = cv2.erode(compared.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert compared.sum() > 50_000
    rel = np.abs(ours[compared] - ref[compared]) / ref[compared]
    assert np.all(rel.max(axis=0) < TOL["libraw_rel"]), rel.max(axis=0)


@needs_realdata
def test_cut_off_raw_refused_before_demosaic(monkeypatch):
    """The Sony ARW whose image data was cut off (every raw value 0) is refused, naming
    the file and the cause, before any demosaic runs (it took 27 s of a 16 MP demosaic)."""
    def no_demosaic(*args, **kwargs):
        raise AssertionError("demosaiced a photo that holds nothing")

    monkeypatch.setitem(DEMOSAIC_METHODS, "bilinear", no_demosaic)
    path = RAW / "bad_sony_arw_image_data_cut.arw"
    with pytest.raises(lin.BadFile, match="every raw value is 0.*cut off") as info:
        lin.linearize_view([path], lin.Conf())
    assert str(path) in str(info.value)


@needs_realdata
@pytest.mark.parametrize("name, match", [
    ("bad_nikon_nef_truncated.nef", "truncated"),
    ("bad_canon_cr2_metadata_only.cr2", "not a RAW photo"),
    ("kodak_c330_yrgb_not_bayer.raw", "not a 2x2 Bayer RAW"),
])
def test_bad_real_files_refused(name, match):
    with pytest.raises(CaptureError, match=match) as info:
        lin.linearize_view([RAW / name], lin.Conf())
    assert name in str(info.value)


def _capture(root: Path, photos: dict[str, Path]) -> Path:
    """A capture with a tetrahedron for object.ply and `photos` {name: file} copied in
    (a symlink out of the capture is refused)."""
    (root / "photos").mkdir(parents=True)
    (root / "capture.toml").write_text("")
    (root / "object.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 4\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    for name, src in photos.items():
        shutil.copyfile(src, root / "photos" / name)
    return root


@needs_realdata
def test_cli_exit_2_on_cut_off_file(tmp_path, capsys):
    """`python -m pipeline linearize` on a capture holding the cut-off ARW: exit 2, the
    file and the cause named, no traceback; --skip-bad leaves no usable photo: exit 2."""
    root = _capture(tmp_path / "cap", {"cut.arw": RAW / "bad_sony_arw_image_data_cut.arw"})
    out = tmp_path / "out"
    assert cli(["linearize", str(root), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "cut.arw" in err and "cut off" in err and "Traceback" not in err
    assert not (out / "linear" / "linearize.json").exists()
    assert cli(["linearize", str(root), "--out", str(out), "-q", "--skip-bad"]) == 2
    err = capsys.readouterr().err
    assert "no usable photos" in err and "cut.arw" in err and "Traceback" not in err


def test_cli_skip_bad_drops_empty_photo(tmp_path, capsys):
    """Of two photos from one camera, one with all-zero data: exit 2 naming it; with
    --skip-bad exit 0, the photo dropped with a warning and listed in linearize.json."""
    sensor = Sensor()
    root = _capture(tmp_path / "cap", {})
    photo = np.full((32, 40, 3), 0.3 / Exposure().value)
    cfa = photo_to_raw(photo, sensor, Exposure(), np.random.default_rng(5))
    write_dng(root / "photos" / "a.dng", cfa, sensor, Exposure())
    write_dng(root / "photos" / "b.dng", np.zeros_like(cfa), sensor, Exposure())
    out = tmp_path / "out"
    assert cli(["linearize", str(root), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "b.dng" in err and "every raw value is 0" in err and "Traceback" not in err
    assert cli(["linearize", str(root), "--out", str(out), "-q", "--skip-bad"]) == 0
    err = capsys.readouterr().err
    assert "skipped" in err and "b.dng" in err
    record = json.loads((out / "linear" / "linearize.json").read_text())
    assert [Path(s["file"]).name for s in record["skipped"]] == ["b.dng"]
    assert (out / "linear" / "a.exr").is_file() and not (out / "linear" / "b.exr").exists()


def _dng(path: Path, photo: np.ndarray) -> Path:
    sensor = Sensor()
    write_dng(path, photo_to_raw(photo, sensor, Exposure(), np.random.default_rng(3)), sensor, Exposure())
    return path


def test_lens_cap_refused(tmp_path):
    """A photo that recorded no light (only read noise about the black level) is an error."""
    path = _dng(tmp_path / "cap_on.dng", np.zeros((32, 40, 3)))
    with pytest.raises(lin.BadFile, match="no light recorded.*lens cap") as info:
        lin.linearize_view([path], lin.Conf())
    assert "cap_on.dng" in str(info.value)


def test_overexposed_refused(tmp_path):
    """A photo clipped everywhere but a few pixels has under min_valid_fraction valid: an
    error that says overexposed; saturated everywhere, the same before the demosaic."""
    photo = np.full((32, 40, 3), 1e6)
    photo[10:13, 10:13] = 0.1
    path = _dng(tmp_path / "bright.dng", photo)
    with pytest.raises(lin.BadView, match="yields nothing.*overexposed") as info:
        lin.linearize_view([path], lin.Conf())
    assert "bright.dng" in str(info.value)
    path = _dng(tmp_path / "white.dng", np.full((32, 40, 3), 1e6))
    with pytest.raises(lin.BadFile, match="every raw value is 16383.*overexposed") as info:
        lin.linearize_view([path], lin.Conf())
    assert "white.dng" in str(info.value)


def test_dark_exposure_of_a_bracket_accepted(tmp_path):
    """A bracket's shortest exposure may hold almost no light: refused alone, accepted in
    its bracket (the merged view is what must be usable)."""
    sensor = Sensor()
    photo = np.full((32, 40, 3), 0.4 / Exposure().value)
    long, short = Exposure(1 / 100, 8, 100), Exposure(1 / 409600, 8, 100)
    for name, e in (("1.dng", long), ("2.dng", short)):
        write_dng(tmp_path / name, photo_to_raw(photo, sensor, e, np.random.default_rng(7)), sensor, e)
    with pytest.raises(lin.BadFile, match="no light recorded"):
        lin.linearize_view([tmp_path / "2.dng"], lin.Conf())
    image = lin.linearize_view([tmp_path / "1.dng", tmp_path / "2.dng"], lin.Conf())
    assert image.mask.mean() > 0.5


def test_colour_matrix_fallbacks(tmp_path):
    """No usable matrix (LibRaw's zero, or its identity default) -> the stated identity
    fallback with a warning; degenerate matrices are named as such."""
    assert colour_matrix_problem(np.zeros((3, 3))) == "all zeros"
    assert colour_matrix_problem(np.ones((3, 3))) == "singular (rank < 3)"
    assert colour_matrix_problem(np.full((3, 3), np.nan)) == "not a finite 3x3 matrix"
    assert colour_matrix_problem(np.eye(3)) is None
    for rgb_cam in (np.zeros((3, 3)), np.eye(3), None):
        shot = lin.Shot(tmp_path / "x.raw", "raw", 4, 4, "", "", None, None, None, None, None, rgb_cam=rgb_cam)
        m, source = colour_for(shot, None, None)
        np.testing.assert_array_equal(m, np.eye(3))
        assert source == "identity (no colour matrix known)"
        assert any("no colour matrix" in w and "x.raw" in w for w in shot.warnings)
    with pytest.raises(CaptureError, match="all zeros"):
        colour_for(lin.Shot(tmp_path / "x.raw", "raw", 4, 4, "", "", None, None, None, None, None),
                        None, np.zeros((3, 3)))
