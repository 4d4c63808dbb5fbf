"""capture.toml parsing: defaults, unknown keys, wrong types, path escapes, views."""

import pytest

from core.capture import load_capture
from core.errors import CaptureError


def make_capture(root, toml="", photos=("photos/a.dng",)):
    root.mkdir(parents=True, exist_ok=True)
    (root / "capture.toml").write_text(toml)
    (root / "object.ply").write_text("ply\n")
    for p in photos:
        (root / p).parent.mkdir(parents=True, exist_ok=True)
        (root / p).write_bytes(b"raw")
    return root


def test_defaults_and_views(tmp_path):
    root = make_capture(tmp_path / "cap", photos=["photos/a.dng", "photos/b.dng",
                                                  "photos/c/1.dng", "photos/c/2.dng"])
    cap = load_capture(root)
    assert cap.conf.material.model == "auto" and cap.conf.lighting.scale == 1.0
    assert [v.name for v in cap.views] == ["a", "b", "c"]
    assert cap.views[2].photo == "photos/c" and len(cap.views[2].files) == 2
    assert cap.views[0].photo == "photos/a.dng"


@pytest.mark.parametrize("toml,match", [
    ("[object]\nmesh2 = 'x'\n", "unknown key.*mesh2"),
    ("[lighting]\nscale = 'big'\n", "scale: expected a number"),
    ("[material]\nmodel = 'phong'\n", "not one of auto"),
    ("[nonsense]\n", "unknown key.*nonsense"),
    ("[object]\nmesh = '../outside.ply'\n", "outside the capture"),
    ("[lighting]\nenvmap = '/etc/passwd'\n", "outside the capture"),
    ("[camera]\nmodel = 'PINHOLE'\n", "both model and params"),
    ("this is not toml", "not valid TOML"),
])
def test_bad_capture_toml(tmp_path, toml, match):
    root = make_capture(tmp_path / "cap", toml)
    with pytest.raises(CaptureError, match=match):
        load_capture(root)


def test_missing_photos_and_mesh(tmp_path):
    root = make_capture(tmp_path / "cap", photos=())
    with pytest.raises(CaptureError, match="no photos found"):
        load_capture(root)
    (root / "object.ply").unlink()
    with pytest.raises(CaptureError, match="object mesh is missing"):
        load_capture(root)


def test_sidecars_are_not_views_but_jpegs_are(tmp_path):
    # An XMP sidecar beside its RAW is not a second view named "a"; a JPEG is kept so
    # that linearize can refuse it by name instead of silently measuring nothing.
    root = make_capture(tmp_path / "cap", photos=["photos/a.dng", "photos/a.xmp", "photos/notes.txt",
                                                  "photos/b.jpg"])
    cap = load_capture(root)
    assert [v.name for v in cap.views] == ["a", "b"]
    assert [f.name for f in cap.views[0].files] == ["a.dng"]
