"""report.html: image kernels against closed forms and slow loops, escaping of hostile
names, self-containment, and a real headless Chromium rendering it."""

from __future__ import annotations

import base64
import html.parser
import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.files import write_exr, write_json
from core.linear import LUMA_709
from pipeline.report import (
    ReportConf, build_report, shrink, signed_colormap, srgb_encode, tonemap, white_level, write_report,
)

TOL = {
    # srgb_encode is the IEC 61966-2-1 closed form; float64 rounding only.
    "srgb": 1e-12,
    # PNG is lossless, so a decoded inline image equals the uint8 array exactly.
    "png": 0,
    # The residual table prints 4 significant digits.
    "table_rel": 5e-4,
    # A screenshot is "non-blank" if its pixels are not all one colour: the page has
    # text and images, so the grey-level standard deviation is tens of levels.
    "screenshot_std": 10.0,
    # Chromium draws the inlined pure-green patch scaled and colour-managed: count
    # pixels within this distance of (0, 255, 0) in 8-bit RGB.
    "green_px": 60,
}

# A file name cannot hold "/", so no closing tags; everything else a browser would act on.
HOSTILE = '<script>alert("x")<img src=x onerror=alert(1)>&amp;\''


def make_run(root: Path, names=("a", HOSTILE), size=(24, 32)) -> Path:
    """A run directory with everything the report reads, and known residuals:
    render = photo * 0.9 on the object (left half), so photo - render = 0.1 photo."""
    rng = np.random.default_rng(3)
    h, w = size
    root.mkdir(parents=True, exist_ok=True)
    for i, n in enumerate(names):
        rgb = rng.uniform(0.2, 0.8, (h, w, 3)).astype(np.float32)
        if i == 0:
            rgb[:8, -8:] = (0.0, 1e3, 0.0)  # a saturated green patch to find in the screenshot
        mask = np.ones((h, w), np.float32)
        var = np.full((h, w, 3), 1e-4, np.float32)
        write_exr(root / "linear" / f"{n}.exr", np.concatenate([rgb, mask[..., None], var], axis=-1),
                  ["R", "G", "B", "mask", "var.R", "var.G", "var.B"])
        render = np.zeros_like(rgb)
        render[:, : w // 2] = 0.9 * rgb[:, : w // 2]
        write_exr(root / "estimate" / "render" / f"{n}.exr", render)
    env = np.ones((16, 32, 3), np.float32) * np.linspace(0.5, 2.0, 32)[None, :, None]
    write_exr(root / "lighting.exr", env)
    sh = np.zeros((9, 3))
    sh[0] = 1.0 / 0.282095
    write_json(root / "lighting.json", {"sh_order": 2, "sh": sh, "identifiable_order": 2, "envmap": "lighting.exr",
                                        "estimated": True, "warnings": [f"lighting {HOSTILE}"]})
    write_json(root / "material.json", {
        "model": "lambert+beckmann", "kd": [0.5, 0.4, 0.3], "ks": [0.04, 0.04, 0.04], "roughness": 0.2,
        "ior": 1.5, "uncertainty": {"kd": [0.01, 0.01, 0.01], "ks": [0.002] * 3, "roughness": 0.01, "ior": 0.4},
        "identifiable": {"kd": True, "ks": True, "roughness": True, "ior": False}, "scale_known": False,
        "warnings": ["ior: no grazing views"]})
    write_json(root / "cameras.json", [
        {"photo": f"photos/{n}.dng", "model": "PINHOLE", "width": w, "height": h, "params": [30, 30, w / 2, h / 2],
         "R": np.eye(3), "t": [0, 0, 2.0], "registered": True} for n in names])
    write_json(root / "register" / "register.json", {"fingerprint": "x", "result": {
        "stage": "register", "counts": {"registered": len(names)}, "metrics": {"rms": 0.0012}}})
    write_json(root / "run.json", {
        "capture": "/data/cap", "version": "0.1.0", "status": "complete", "started": "t0", "finished": "t1",
        "stages": {"linearize": {"status": "ran", "wall_s": 1.5, "peak_rss_mb": 200.0,
                                 "warnings": [f"view {HOSTILE}: no metadata"]}},
        "warnings": [f"linearize: view {HOSTILE}: no metadata"], "errors": []})
    return root


class _Collector(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.srcs, self.text, self.attrs = [], [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs.extend(k for k, _ in attrs)
        self.srcs.extend(v for k, v in attrs if k in ("src", "href"))

    def handle_data(self, data):
        self.text.append(data)


def test_srgb_encode_closed_form():
    # Reference values from the IEC 61966-2-1 formula evaluated by hand at the breakpoint,
    # mid grey and white; below the breakpoint the curve is linear with slope 12.92.
    x = np.array([0.0, 0.001, 0.0031308, 0.18, 1.0, 2.0])
    ref = np.array([0.0, 0.01292, 0.0031308 * 12.92, 1.055 * 0.18 ** (1 / 2.4) - 0.055, 1.0, 1.0])
    assert np.abs(srgb_encode(x) - ref).max() < TOL["srgb"]


def test_shrink_matches_slow_loop():
    rng = np.random.default_rng(0)
    img = rng.random((37, 50, 3))
    k = 3  # ceil(50 / 20)
    out = shrink(img, 20)
    ref = np.zeros((37 // k, 50 // k, 3))
    for i in range(37 // k):
        for j in range(50 // k):
            ref[i, j] = img[i * k:(i + 1) * k, j * k:(j + 1) * k].reshape(-1, 3).mean(axis=0)
    assert out.shape == ref.shape and np.abs(out - ref).max() < 1e-12
    assert shrink(img, 64) is img


def test_tonemap_and_white_level():
    rgb = np.full((2, 2, 3), 0.5)
    assert np.all(tonemap(rgb, 0.5) == 255) and np.all(tonemap(rgb, 1e9) == 0)
    # white level: the luminance percentile over masked pixels only (numpy percentile as reference)
    rng = np.random.default_rng(1)
    img = rng.random((10, 10, 3))
    mask = rng.random((10, 10)) > 0.3
    y = img @ LUMA_709
    assert white_level([(img, mask)], 90.0) == pytest.approx(np.percentile(y[mask], 90.0), rel=1e-12)


def test_signed_colormap_signs():
    values = np.array([[-1.0, 0.0, 1.0]])
    out = signed_colormap(values, 1.0, np.array([[True, True, False]])).astype(int)
    assert out[0, 0, 2] > out[0, 0, 0]  # negative is blue
    assert np.all(out[0, 2] == 128)  # off the mask: mid grey
    pos = signed_colormap(np.array([[1.0]]), 1.0, np.array([[True]])).astype(int)
    assert pos[0, 0, 0] > pos[0, 0, 2]  # positive is red


def test_report_escapes_and_is_self_contained(tmp_path):
    run = make_run(tmp_path / "run")
    text = build_report(run)
    assert "<script" not in text.lower()
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;img src=x onerror=alert(1)&gt;&amp;amp;&#x27;" in text
    p = _Collector()
    p.feed(text)
    assert "script" not in p.tags and not any(a.startswith("on") for a in p.attrs)
    assert HOSTILE in "".join(p.text)  # shown to the reader as text, verbatim
    # Self-contained: every src/href is an inline data URI (no file:, http:, relative paths).
    assert p.srcs and all(s.startswith("data:image/png;base64,") for s in p.srcs)
    # Each photo, render and residual appears (2 views x 3), plus the residual colour bar,
    # 2 lighting images and a lobe plot.
    assert len(p.srcs) == 2 * 3 + 1 + 2 + 1
    for s in p.srcs:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.size > 0
    body = "".join(p.text)
    for needed in ("lambert+beckmann", "ior: no grazing views", "NO", "linearize", "rms"):
        assert needed in body


def test_report_residual_numbers(tmp_path):
    """The residual table against an independent computation: photo - 0.9 photo on the
    left half, luminance RMS, as make_run built it."""
    run = make_run(tmp_path / "run", names=("v",))
    from core.files import read_exr

    img, _, _ = read_exr(run / "linear" / "v.exr")
    y = img[..., :3].astype(np.float64) @ LUMA_709
    res = 0.1 * y[:, : y.shape[1] // 2]
    rms = float(np.sqrt(np.mean(res ** 2)))
    text = build_report(run)
    assert f"{rms:.4g}" in text
    rel = 100 * rms / float(np.mean(y[:, : y.shape[1] // 2]))
    assert f"{rel:.4g}" in text


def test_report_reads_the_photo_on_the_renders_grid(tmp_path):
    """A re-render of every 3rd pixel (estimate's, for a photo gather traced on a stride,
    metadata pipeline:stride) is held against the photo's pixels on that grid: the residual
    table is the grid's, computed here independently."""
    from core.files import read_exr

    run = make_run(tmp_path / "run", names=("v",), size=(25, 32))
    img, _, _ = read_exr(run / "linear" / "v.exr")
    grid = img[::3, ::3, :3]
    render = np.zeros_like(grid)
    half = grid.shape[1] // 2
    render[:, :half] = 0.8 * grid[:, :half]
    write_exr(run / "estimate" / "render" / "v.exr", render, metadata={"pipeline:stride": 3})
    y = grid.astype(np.float64) @ LUMA_709
    rms = float(np.sqrt(np.mean((0.2 * y[:, :half]) ** 2)))
    text = build_report(run)
    assert f"{rms:.4g}" in text and "is 11x9" not in text
    write_exr(run / "estimate" / "render" / "v.exr", render)  # no stride: not the photo's size
    assert "re-rendering of v is 11x9, the photo 32x25" in build_report(run)


def test_inline_photo_pixels_exact(tmp_path):
    """A decoded inline photo equals tonemap(shrink(photo)) exactly (lossless PNG)."""
    run = make_run(tmp_path / "run", names=("v",))
    conf = ReportConf(max_width=16)
    text = build_report(run, conf)
    p = _Collector()
    p.feed(text)
    from core.files import read_exr

    img, _, _ = read_exr(run / "linear" / "v.exr")
    white = white_level([(img[..., :3], img[..., 3] > 0.5)], conf.white_percentile)
    ref = tonemap(shrink(img[..., :3], 16), white)
    photos = [s for s in p.srcs]
    decoded = [cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
               for s in photos]
    assert any(d.shape == ref.shape and np.abs(d[..., ::-1].astype(int) - ref).max() <= TOL["png"]
               for d in decoded)


def test_report_shows_kd_texture(tmp_path):
    run = make_run(tmp_path / "run", names=("v",))
    material = json.loads((run / "material.json").read_text())
    write_json(run / "material.json", {**material, "kd_texture": "kd.exr"})
    tex = np.zeros((8, 8, 3), np.float32)
    tex[..., 1] = 1.0  # pure green albedo, shown at full green
    write_exr(run / "kd.exr", tex)
    p = _Collector()
    p.feed(build_report(run))
    decoded = [cv2.imdecode(np.frombuffer(base64.b64decode(s.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
               for s in p.srcs]
    assert any(d.shape == (8, 8, 3) and np.all(d[..., ::-1] == (0, 255, 0)) for d in decoded)


def test_report_partial_run(tmp_path):
    """A run that stopped after linearize still gives a report that says what is missing."""
    run = tmp_path / "run"
    make_run(run, names=("v",))
    for p in ("material.json", "lighting.json", "lighting.exr", "cameras.json"):
        (run / p).unlink()
    shutil.rmtree(run / "estimate")
    path = write_report(run)
    text = path.read_text()
    assert "material.json not in the run directory" in text and "no re-rendering" in text
    assert sorted(q.name for q in run.iterdir() if q.name.startswith(".")) == []  # no temp file left


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        if path := shutil.which(name):
            return path
    return None


@pytest.mark.skipif(_chromium() is None, reason="Debian chromium is not installed and could not be "
                    "(make setup-browser tries apt-get install chromium)")
def test_report_in_headless_chromium(tmp_path):
    run = make_run(tmp_path / "run")
    page = write_report(run)
    shot = tmp_path / "shot.png"
    env = {**os.environ, "HOME": str(tmp_path)}
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1200,2000",
           page.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90, env=env, cwd=tmp_path)
    assert shot.is_file(), f"no screenshot: rc {proc.returncode}\n{proc.stderr[-2000:]}"
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[:2] == (2000, 1200)
    assert float(img.std()) > TOL["screenshot_std"]
    # The inline images were decoded and drawn (the CSP allows data: images only):
    # the green patch of the first photo shows up.
    rgb = img[..., ::-1].astype(int)
    green = np.linalg.norm(rgb - np.array([0, 255, 0]), axis=-1) < TOL["green_px"]
    assert green.sum() > 20, "the inline photo was not drawn"


def test_report_shows_the_photometric_alignment(tmp_path):
    run = make_run(tmp_path / "run", names=("v",))
    path = run / "estimate" / "estimate.json"
    record = json.loads(path.read_text()) if path.exists() else {}
    record["photo_alignment"] = {"applied": True, "shift_px": {"v": [-0.123456, 0.05]},
                                 "test": {"t": {"v": 5.2}, "cv_gain": {"v": 0.004}, "rule": "the rule"}}
    write_json(path, record)
    text = build_report(run)
    assert "Photometric alignment" in text and "-0.123" in text and "the rule" in text
    record["photo_alignment"] = {"applied": False, "reason": "nothing to shift", "test": {"t": {"v": 1.0}}}
    write_json(path, record)
    assert "Not applied: nothing to shift" in build_report(run)


def test_report_shows_the_symmetric_alternatives(tmp_path):
    run = make_run(tmp_path / "run", names=("v",))
    path = run / "register" / "register.json"
    record = json.loads(path.read_text()) if path.exists() else {}
    record["ambiguity"] = {"candidates": 2, "turns_deg": [0.0, 60.02], "inlier_fractions": [0.99, 0.99],
                           "silhouette_agreement": [0.93, 0.92], "view_dependent_r2": [0.2297, 0.0114],
                           "resolved": True, "chosen": 1, "why": "the best ahead in 10 of <10> photos"}
    write_json(path, record)
    text = build_report(run)
    assert "Symmetric alternatives" in text and "0.2297" in text
    assert "10 of &lt;10&gt; photos" in text  # escaped
    assert "<td>chosen</td><td>60</td>" in text  # the second row, turned by 60 deg, is marked
    del record["ambiguity"]
    write_json(path, record)
    assert "Symmetric alternatives" not in build_report(run)
