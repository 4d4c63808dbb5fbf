"""pipeline.export: each format read back by an independent reader.

- Mitsuba: the exported scene rendered with Mitsuba 3 (scalar_rgb) against the photo's linear
  image, within the estimate's own re-render residual; the same comparison fails for a scene
  whose lighting is turned; the conversions equal the fixtures' (fixtures/mitsuba_scene.py).
- MERL: a reader written here from the format's reference reader (BRDFRead.cpp of the MERL
  database: its rotations and index functions), not from pipeline.export.merl.
- glTF: pygltflib loads the file; values, frame (Y up) and texture checked; the fit against
  the naive mapping, the GGX terms against their closed forms.
- Blender: the lighting map's orientation against Blender's lookup (measured in Blender
  5.0.1, numbers below) and, where a Blender Python is set up (`make setup-blender`),
  Blender itself importing the glTF and rendering the map (bench/blender_check.py).
- A run directory that is not finished: exit 2, a message naming what is missing, no traceback.

One posed run of fixtures/captures/few_views (true cameras, so pose and register are skipped;
~40 s) is made per session with `make run`'s own chain, which exports into OUT/export/.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from core.errors import CaptureError
from pipeline.export import envmap, export_run, load_run, parse_targets
from pipeline.export import mitsuba as mx
from pipeline.export.gltf import GLTF_FROM_WORLD
from pipeline.export.merl import MERL_DIMS, MERL_SCALE, merl_table, write_merl
from core.files import read_exr, read_json, write_exr, write_json
from core.reflect.gltf_brdf import (
    GltfMaterial, fit_gltf, gltf_brdf_eval, gltf_f0, gltf_mismatch, halfangle_grid,
)
from core.reflect.halfangle import halfangle_measure, halfdiff_to_directions
from core.reflect.latlong import latlong_directions
from core.reflect.microfacet import Material, brdf_eval

ROOT = Path(__file__).resolve().parents[1]

TOL = {
    # Midpoint rule on a 100 x 100 x 200 grid with the horizon's indicator cutting cells:
    # measured 0.09 % from (2 pi)^2 (0.03 % at 200 x 200 x 400); 0.2 % leaves room for that,
    # not for a wrong Jacobian (a missing cos(theta_d) is 33 % off).
    "measure_rel": 2e-3,
    # halfdiff_to_directions and the reader's rotations are exact; float64 rounding only.
    "angles": 1e-9,
    # A MERL value read at its bin's centre is the BRDF there; stored / MERL_SCALE * MERL_SCALE
    # rounds by ~1e-16, acos near 0 loses ~1e-8 in theta_h, the lobe's slope turns it into ~1e-7.
    "merl_centre_rel": 1e-6,
    # Reading at arbitrary directions returns the value of their bin: for alpha = 0.4 the lobe
    # changes by a few % over one bin; measured median 0.6 %, 99th percentile 4 %.
    "merl_random_median": 0.02,
    "merl_random_p99": 0.10,
    # The fit's mismatch on the default fixture's material, measured 5.2 / 6.9 / 10.0 % (R, G, B)
    # with energy within 0.04 %: bounds a little above, so that a worse fit fails.
    "gltf_rms_rel": 0.12,
    "gltf_energy_rel": 0.005,
    # GGX's D is normalised (int D cos theta_h = 1); midpoint quadrature in u^2 spacing, 4000 nodes.
    "ggx_norm": 1e-3,
    # glTF stores float32 positions; the mesh is in units of ~1.
    "gltf_pos": 1e-6,
    # Render-back: the Mitsuba render (its own noise removed, estimated from two seeds) against
    # the photo, relative RMS over the object's valid, non-edge pixels, may exceed the estimate's
    # re-render residual on the same pixels by 10 %: Mitsuba's Smith G is Walter's approximation
    # (< 0.5 %), its pixels are box-filtered where the estimate's are centre rays, and the noise
    # estimate from two renders of 13 000 pixels is itself uncertain by ~0.2 % absolute.
    # Measured on few_views v00: 2.39 % against 2.71 %.
    "render_vs_estimate": 1.10,
    # The mean over the object, per channel, within 1 % of the photo's (measured 0.1 %): the
    # photo units carried through (envmap scale, blend weights).
    "render_mean_rel": 0.01,
    # Lighting turned by 90 deg: the same comparison must fail by far (measured 54 % against 2.7 %).
    "wrong_factor": 2.0,
    # Closed forms evaluated in float64: rounding only.
    "float64": 1e-12,
    # Values stored as float32 (EXR, glTF accessors, Blender's sockets) of numbers ~1.
    "float32": 1e-6,
    # Blender's vertex positions: float32 through its +Y-up to +Z-up conversion matrix.
    "blender_pos": 1e-5,
    # The mismatch on the fit's own (coarser) grid: quadrature, measured 1-3 % apart.
    "mismatch_grids_rel": 0.1,
    # One MERL read at the mirror direction, theta_d = 36.87 deg: its bin centre is 0.37 deg
    # away in theta_d, where F D G change by < 1 %.
    "merl_one_bin_rel": 0.05,
}
RENDER_SPP = 64


# ---------------------------------------------------------------------------
# A finished run, made once per session


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory) -> Path:
    from fixtures.posed import posed_copy
    from pipeline.run import run_pipeline

    base = tmp_path_factory.mktemp("export_run")
    data = posed_copy(ROOT / "fixtures" / "captures" / "few_views", base / "few_views",
                      truth=ROOT / "fixtures" / "truth" / "few_views.json")
    out = base / "out"
    run_pipeline(data, out, report=False)
    return out


def test_make_run_writes_every_export(run_dir):
    rec = read_json(run_dir / "export" / "export.json")
    run = read_json(run_dir / "run.json")
    assert run["status"] == "complete" and run["stages"]["export"]["status"] == "ran"
    assert set(rec["targets"]) == {"mitsuba", "gltf", "merl", "blender"}
    for p in rec["result"]["outputs"].values():
        assert (run_dir / "export" / p).is_file(), p


def test_export_is_skipped_when_up_to_date(run_dir, tmp_path):
    first = export_run(run_dir, ["merl"], tmp_path / "e")
    again = export_run(run_dir, ["merl"], tmp_path / "e")
    assert not first.skipped and again.skipped
    assert not export_run(run_dir, ["merl"], tmp_path / "e", force=True).skipped


# ---------------------------------------------------------------------------
# Half/difference angles


def test_halfangle_measure_integrates_pairs_of_directions():
    """int over pairs of upper-hemisphere directions of d(wi) d(wo) = (2 pi)^2 (closed form)."""
    n = 100
    th = (np.arange(n) + 0.5) / n * np.pi / 2
    pd = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    TH, TD, PD = np.meshgrid(th, th, pd, indexing="ij")
    wi, wo = halfdiff_to_directions(TH, TD, PD)
    above = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    total = np.sum(halfangle_measure(TH, TD) * above) * (np.pi / 2 / n) ** 2 * (np.pi / n) * 2 * np.pi
    assert abs(total / (2 * np.pi) ** 2 - 1) < TOL["measure_rel"]


# ---------------------------------------------------------------------------
# An independent MERL reader, from the database's BRDFRead.cpp


def _rotate(v, axis, angle):
    """BRDFRead.cpp rotate_vector: Rodrigues' formula."""
    v, axis = np.asarray(v, float), np.asarray(axis, float)
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return v * c + axis * np.sum(axis * v, -1, keepdims=True) * (1 - c) + np.cross(axis, v) * s


def _std_to_half_diff(wi, wo):
    """BRDFRead.cpp std_coords_to_half_diff_coords."""
    half = wi + wo
    half = half / np.linalg.norm(half, axis=-1, keepdims=True)
    theta_h = np.arccos(np.clip(half[..., 2], -1, 1))
    phi_h = np.arctan2(half[..., 1], half[..., 0])
    temp = _rotate(wi, [0, 0, 1], -phi_h)
    diff = _rotate(temp, [0, 1, 0], -theta_h)
    return theta_h, np.arccos(np.clip(diff[..., 2], -1, 1)), np.arctan2(diff[..., 1], diff[..., 0])


class MerlReader:
    """Reads a MERL .binary as BRDFRead.cpp does: header, channel-major doubles, nearest bin."""

    def __init__(self, path: Path):
        raw = Path(path).read_bytes()
        self.dims = tuple(int(x) for x in np.frombuffer(raw[:12], "<i4"))
        n = self.dims[0] * self.dims[1] * self.dims[2]
        if n != 90 * 90 * 180 or len(raw) != 12 + 3 * n * 8:
            raise ValueError(f"{path}: dimensions {self.dims} and size {len(raw)} do not match the MERL format")
        self.data = np.frombuffer(raw[12:], "<f8")

    def lookup(self, wi, wo) -> np.ndarray:
        th, td, pd = _std_to_half_diff(np.asarray(wi, float), np.asarray(wo, float))
        ih = np.where(th <= 0, 0, np.sqrt(th / (np.pi / 2) * 90 * 90).astype(int)).clip(0, 89)
        idd = (td / (np.pi / 2) * 90).astype(int).clip(0, 89)
        pd = np.where(pd < 0, pd + np.pi, pd)
        ip = (pd / np.pi * 180).astype(int).clip(0, 179)
        ind = ip + idd * 180 + ih * 180 * 90
        n = 90 * 90 * 180
        return np.stack([self.data[ind] * (1.0 / 1500.0), self.data[ind + n] * (1.15 / 1500.0),
                         self.data[ind + 2 * n] * (1.66 / 1500.0)], -1)


MAT = Material(kd=(0.45, 0.5, 0.3), ks=(0.25, 0.2, 0.3), roughness=0.4, ior=1.55)


@pytest.fixture(scope="module")
def merl_file(tmp_path_factory) -> Path:
    return write_merl(tmp_path_factory.mktemp("merl") / "m.binary", merl_table(MAT))


def test_merl_header_and_scales(merl_file):
    r = MerlReader(merl_file)
    assert r.dims == MERL_DIMS == (90, 90, 180)
    assert MERL_SCALE == (1 / 1500, 1.15 / 1500, 1.66 / 1500)


def test_merl_reader_rejects_a_truncated_file(merl_file, tmp_path):
    bad = tmp_path / "cut.binary"
    bad.write_bytes(merl_file.read_bytes()[:-8])
    with pytest.raises(ValueError, match="do not match"):
        MerlReader(bad)


def test_merl_bin_centres_read_back_exactly(merl_file):
    """Directions built here from bin centres (inverting the reader's rotations, at random
    phi_h: the model is isotropic) read back the BRDF at those directions."""
    rng = np.random.default_rng(1)
    i = rng.integers(0, 90, 4000)
    j = rng.integers(0, 90, 4000)
    k = rng.integers(0, 180, 4000)
    th = (np.pi / 2) * ((i + 0.5) / 90) ** 2
    td = (np.pi / 2) * (j + 0.5) / 90
    pd = np.pi * (k + 0.5) / 180
    ph = rng.uniform(-np.pi, np.pi, 4000)
    d = np.stack([np.sin(td) * np.cos(pd), np.sin(td) * np.sin(pd), np.cos(td)], -1)
    wi = _rotate(_rotate(d, [0, 1, 0], th), [0, 0, 1], ph)
    h = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    wo = 2 * np.sum(wi * h, -1, keepdims=True) * h - wi
    got = MerlReader(merl_file).lookup(wi, wo)
    want = brdf_eval(MAT, np.array([0, 0, 1.0]), wi, wo)
    above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
    assert above.sum() > 1000 and (~above).sum() > 100
    np.testing.assert_allclose(got[above], want[above], rtol=TOL["merl_centre_rel"], atol=0)
    assert np.all(got[~above] == 0.0)


def test_merl_reads_any_direction_within_its_bins(merl_file):
    rng = np.random.default_rng(2)
    wi = rng.normal(size=(20000, 3))
    wo = rng.normal(size=(20000, 3))
    wi[:, 2], wo[:, 2] = np.abs(wi[:, 2]) + 0.1, np.abs(wo[:, 2]) + 0.1
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    got = MerlReader(merl_file).lookup(wi, wo)
    want = brdf_eval(MAT, np.array([0, 0, 1.0]), wi, wo)
    rel = np.abs(got / want - 1)
    assert np.median(rel) < TOL["merl_random_median"]
    assert np.percentile(rel, 99) < TOL["merl_random_p99"]


def test_halfdiff_to_directions_inverts_the_merl_readers_angles():
    rng = np.random.default_rng(3)
    th, td, pd = rng.uniform(0, 1.4, 500), rng.uniform(0, 1.5, 500), rng.uniform(-3, 3, 500)
    wi, wo = halfdiff_to_directions(th, td, pd)
    a, b, c = _std_to_half_diff(wi, wo)
    np.testing.assert_allclose(a, th, atol=TOL["angles"])
    np.testing.assert_allclose(b, td, atol=TOL["angles"])
    np.testing.assert_allclose(c, pd, atol=TOL["angles"])


# ---------------------------------------------------------------------------
# glTF's BRDF and the fit


def test_ggx_terms_against_closed_forms():
    g = GltfMaterial((0.0, 0.0, 0.0), 0.5, 1.0, (1.0, 1.0, 1.0), 1.5)
    a = g.roughness ** 2
    # D normalised: int D(h) cos theta_h d(h) = 1 over the hemisphere.
    n = 4000
    u = (np.arange(n) + 0.5) / n
    th = 0.5 * np.pi * u * u
    d = a * a / (np.pi * (np.cos(th) ** 2 * (a * a - 1) + 1) ** 2)
    assert abs(np.sum(d * np.cos(th) * np.sin(th) * np.pi * u / n) * 2 * np.pi - 1) < TOL["ggx_norm"]
    # At normal incidence V = 1/4 (G = 1) and F = f0: f = f0 D(0) / 4 = f0 / (4 pi a^2).
    f = gltf_brdf_eval(g, np.ones(1), np.ones(1), np.ones(1), np.ones(1))[0]
    np.testing.assert_allclose(f, gltf_f0(1.5) / (4 * np.pi * a * a), rtol=TOL["float64"])
    # specular 0: Lambert with the base colour.
    lam = GltfMaterial((0.2, 0.4, 0.6), 0.5, 0.0, (1.0, 1.0, 1.0), 1.5)
    np.testing.assert_allclose(gltf_brdf_eval(lam, np.full(3, .3), np.full(3, .8), np.full(3, .9), np.full(3, .7)),
                               np.tile(np.array([0.2, 0.4, 0.6]) / np.pi, (3, 1)), rtol=TOL["float64"])


def test_lambert_maps_exactly():
    m = Material(kd=(0.3, 0.5, 0.7), model="lambert")
    g = fit_gltf(m)
    assert g.base_color == pytest.approx((0.3, 0.5, 0.7)) and g.specular == 0.0
    assert max(gltf_mismatch(m, g).rms_rel) < 1e-12


@pytest.fixture(scope="module")
def default_fit():
    m = Material(kd=(0.55, 0.38, 0.22), ks=(0.22, 0.23, 0.24), roughness=0.2, ior=1.5)
    return m, fit_gltf(m)


def test_gltf_fit_beats_the_naive_mapping_and_keeps_energy(default_fit):
    m, g = default_fit
    naive = GltfMaterial(m.kd, math.sqrt(m.roughness), max(m.ks), tuple(k / max(m.ks) for k in m.ks), m.ior)
    fit, base = gltf_mismatch(m, g), gltf_mismatch(m, naive)
    assert all(f < b for f, b in zip(fit.rms_rel, base.rms_rel))
    assert max(fit.rms_rel) < TOL["gltf_rms_rel"]
    assert max(abs(e) for e in fit.energy_rel) < TOL["gltf_energy_rel"]


def test_gltf_mismatch_is_measured_off_the_fit_grid(default_fit):
    """The reported mismatch uses a finer grid than the fit; on the fit's own grid it is not smaller
    by more than quadrature noise (a fit that only matched its nodes would be)."""
    m, g = default_fit
    fine = gltf_mismatch(m, g)
    coarse = gltf_mismatch(m, g, halfangle_grid())
    np.testing.assert_allclose(fine.rms_rel, coarse.rms_rel, rtol=TOL["mismatch_grids_rel"])


# ---------------------------------------------------------------------------
# glTF files


def test_gltf_loads_with_pygltflib(run_dir):
    pygltflib = pytest.importorskip("pygltflib", reason="pygltflib is a dev dependency (pip install -e .[dev])")
    from core.raycast import load_mesh, orient_outward

    path = run_dir / "export" / "gltf" / "object.gltf"
    doc = pygltflib.GLTF2().load(str(path))
    mat = doc.materials[0]
    rec = read_json(run_dir / "export" / "export.json")["gltf"]["material"]
    assert mat.pbrMetallicRoughness.metallicFactor == 0.0
    assert mat.pbrMetallicRoughness.roughnessFactor == pytest.approx(rec["roughness"])
    assert mat.pbrMetallicRoughness.baseColorFactor[:3] == pytest.approx(rec["base_color"])
    assert mat.extensions["KHR_materials_ior"]["ior"] == pytest.approx(rec["ior"])
    assert mat.extensions["KHR_materials_specular"]["specularFactor"] == pytest.approx(rec["specular"])
    assert set(doc.extensionsUsed) == {"KHR_materials_ior", "KHR_materials_specular"}
    # The measured values travel with it, and ior is the measured one.
    measured = read_json(run_dir / "material.json")
    assert mat.extras["lambert+beckmann"]["kd"] == pytest.approx(measured["kd"])
    assert rec["ior"] == pytest.approx(measured["ior"])
    # Positions: the capture's mesh turned +Z up -> +Y up.
    prim = doc.meshes[0].primitives[0]
    blob = (path.parent / doc.buffers[0].uri).read_bytes()

    def array(index, dtype, components):
        acc = doc.accessors[index]
        view = doc.bufferViews[acc.bufferView]
        return np.frombuffer(blob, dtype, acc.count * components, view.byteOffset + (acc.byteOffset or 0))

    pos = array(prim.attributes.POSITION, "<f4", 3).reshape(-1, 3)
    idx = array(prim.indices, "<u4", 1).reshape(-1, 3)
    mesh, _ = orient_outward(load_mesh(load_run(run_dir).mesh))
    np.testing.assert_allclose(pos @ GLTF_FROM_WORLD, mesh.vertices, atol=TOL["gltf_pos"])
    np.testing.assert_array_equal(idx, mesh.faces)
    assert doc.accessors[prim.attributes.POSITION].max == pytest.approx(pos.max(0).tolist())


def _gltf_validator() -> Path | None:
    """node_modules holding the Khronos validator (`make setup-gltf-validator`), or GLTF_VALIDATOR_DIR's."""
    base = Path(os.environ.get("GLTF_VALIDATOR_DIR", ROOT / ".venv" / "gltf-validator"))
    modules = base / "node_modules"
    return modules if (modules / "gltf-validator").is_dir() and shutil.which("node") else None


def test_gltf_passes_the_khronos_validator(run_dir, tmp_path):
    modules = _gltf_validator()
    if modules is None:
        pytest.skip("the Khronos glTF validator is not installed (make setup-gltf-validator: npm gltf-validator)")
    textured = export_run(_textured_run(tmp_path), ["gltf"], tmp_path / "e")
    for path in (run_dir / "export" / "gltf" / "object.gltf", tmp_path / "e" / textured.outputs["gltf"]):
        proc = subprocess.run(["node", str(ROOT / "tests" / "gltf_validate.js"), str(path)], capture_output=True,
                              text=True, timeout=120, env={**os.environ, "NODE_PATH": str(modules)})
        assert proc.returncode == 0, proc.stderr
        report = json.loads(proc.stdout)
        # Errors, warnings and infos: none. (Hints are the validator's suggestions, none expected either.)
        assert report["issues"]["messages"] == [], report["issues"]["messages"]
        assert report["info"]["hasTextures"] == (path.parent == tmp_path / "e" / "gltf")


def _textured_run(root: Path) -> Path:
    """A run directory by hand: a UV-mapped quad (OBJ), a 2 x 2 kd texture, known scale."""
    cap = root / "cap"
    cap.mkdir(parents=True)
    (cap / "capture.toml").write_text('[object]\nmesh = "object.obj"\n')
    (cap / "object.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                                    "vn 0 0 1\nvn 0 0 1\nvn 0 0 1\nvn 0 0 1\n"
                                    "f 1/1/1 2/2/2 3/3/3\nf 1/1/1 3/3/3 4/4/4\n")
    out = root / "run"
    tex = np.zeros((2, 2, 4), np.float32)
    tex[..., 3] = 1
    tex[0, 0, :3], tex[0, 1, :3], tex[1, 0, :3], tex[1, 1, :3] = (.6, .1, .1), (.1, .6, .1), (.1, .1, .6), (.3, .3, .3)
    write_exr(out / "kd.exr", tex)
    write_json(out / "material.json", {"model": "lambert+beckmann", "kd": [.6, .6, .6], "ks": [.1, .1, .1],
                                       "roughness": .3, "ior": 1.45, "kd_texture": "kd.exr", "scale_known": True})
    write_json(out / "lighting.json", {"sh_order": 0, "sh": [[1, 1, 1]], "envmap": "lighting.exr"})
    write_exr(out / "lighting.exr", np.ones((4, 8, 3), np.float32))
    write_json(out / "cameras.json", [{"photo": "photos/a.dng", "model": "PINHOLE", "width": 8, "height": 6,
                                       "params": [10, 10, 4, 3], "R": np.eye(3).tolist(), "t": [0, 0, 3]}])
    write_json(out / "run.json", {"status": "complete", "capture": str(cap), "errors": []})
    return out


def test_gltf_texture_orientation_and_scale(tmp_path):
    pygltflib = pytest.importorskip("pygltflib", reason="pygltflib is a dev dependency")
    import cv2

    out = _textured_run(tmp_path)
    res = export_run(out, ["gltf", "mitsuba"], tmp_path / "e")
    doc = pygltflib.GLTF2().load(str(tmp_path / "e" / res.outputs["gltf"]))
    pbr = doc.materials[0].pbrMetallicRoughness
    assert pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0] and pbr.baseColorTexture.index == 0
    assert doc.samplers[0].magFilter == 9728  # NEAREST: one albedo per texel, as kd.exr means it
    png = cv2.imread(str(tmp_path / "e" / "gltf" / doc.images[0].uri), cv2.IMREAD_UNCHANGED)[..., ::-1]
    # Row 0 of the PNG is kd.exr's row 0 (OBJ v = 1, glTF t = 0): red top-left, blue bottom-left.
    assert np.argmax(png[0, 0]) == 0 and np.argmax(png[0, 1]) == 1 and np.argmax(png[1, 0]) == 2
    # glTF's t = 1 - OBJ v at each vertex.
    blob = (tmp_path / "e" / "gltf" / doc.buffers[0].uri).read_bytes()
    acc = doc.accessors[doc.meshes[0].primitives[0].attributes.TEXCOORD_0]
    st = np.frombuffer(blob, "<f4", acc.count * 2, doc.bufferViews[acc.bufferView].byteOffset).reshape(-1, 2)
    acc = doc.accessors[doc.meshes[0].primitives[0].attributes.POSITION]
    pos = np.frombuffer(blob, "<f4", acc.count * 3, doc.bufferViews[acc.bufferView].byteOffset).reshape(-1, 3)
    xyz = pos @ GLTF_FROM_WORLD  # back to the OBJ's frame, where (x, y) = (u, v) for this quad
    np.testing.assert_allclose(st[:, 0], xyz[:, 0], atol=TOL["float32"])
    np.testing.assert_allclose(st[:, 1], 1 - xyz[:, 1], atol=TOL["float32"])
    # Mitsuba gets kd / (1 - w) per texel, nearest-filtered.
    w, _, _ = mx.blend_weights((.6, .6, .6), (.1, .1, .1))
    mts, _, _ = read_exr(tmp_path / "e" / "mitsuba" / "kd.exr")
    np.testing.assert_allclose(mts[0, 0], np.array([.6, .1, .1]) / (1 - w), rtol=TOL["float32"])
    xml = ET.parse(tmp_path / "e" / "mitsuba" / "scene.xml").getroot()
    assert xml.find(".//texture/string[@name='filter_type']").get("value") == "nearest"


# ---------------------------------------------------------------------------
# Blender's lighting orientation

# Measured in Blender 5.0.1 (bpy), Cycles, Environment Texture with Closest interpolation on a
# 8 x 16 map whose pixel (i, j) holds (j, i): the column and row each camera direction saw.
# Directions chosen away from pixel edges (bench/blender_check.py renders the general case).
BLENDER_MEASURED = [((1, 0.3, 0.2), 3, 7), ((0.2, 1, 0.3), 3, 4), ((-0.5, -1, 0.1), 3, 13),
                    ((0.3, -0.2, -0.9), 7, 9), ((-1, 0.4, 0.7), 2, 0)]


def test_blender_pixel_matches_blenders_measured_lookup():
    for d, row, col in BLENDER_MEASURED:
        r, c = envmap.blender_pixel(np.array(d, float), 8, 16)
        assert (int(r), int(c)) == (row, col), d


def test_blender_map_shows_each_direction_the_capture_pixel():
    """Every CAPTURE.md pixel centre direction, looked up Blender's way in the converted map,
    finds that pixel's value."""
    h, w = 16, 32
    image = np.arange(h * w * 3, dtype=np.float32).reshape(h, w, 3)
    blender = envmap.latlong_to_blender(image)
    d = latlong_directions(h, w)
    r, c = envmap.blender_pixel(d, h, w)
    np.testing.assert_array_equal(blender[r, c], image)
    # The comparison can fail: without the conversion, or with the mirror alone, it does.
    assert not np.array_equal(image[r, c], image)
    assert not np.array_equal(image[:, ::-1][r, c], image)


def test_blender_map_needs_an_even_width():
    with pytest.raises(ValueError, match="even width"):
        envmap.latlong_to_blender(np.zeros((3, 5, 3)))


def _blender_python() -> str | None:
    env = os.environ.get("BLENDER_PYTHON")
    if env:
        return env
    candidate = ROOT / ".venv-blender" / "bin" / "python"
    return str(candidate) if candidate.exists() else None


@pytest.mark.blender
def test_blender_reads_the_export(run_dir, tmp_path):
    """Blender's own glTF importer and Environment Texture (bench/blender_check.py)."""
    python = _blender_python()
    if python is None:
        pytest.skip("no Blender Python: `make setup-blender` makes .venv-blender (bpy), or set BLENDER_PYTHON")
    lighting, _, _ = read_exr(run_dir / "lighting.exr")
    h, w = lighting.shape[:2]
    rng = np.random.default_rng(4)
    rows, cols = rng.integers(0, h, 12), rng.integers(0, w, 12)
    dirs = latlong_directions(h, w)[rows, cols]
    (tmp_path / "dirs.json").write_text(json.dumps(dirs.tolist()))
    proc = subprocess.run([python, str(ROOT / "bench" / "blender_check.py"), str(run_dir / "export"),
                           str(tmp_path / "dirs.json"), str(tmp_path / "out.json")],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((tmp_path / "out.json").read_text())
    # The map: Blender sees the capture's pixel in each direction (float32 EXR, exact).
    np.testing.assert_allclose(np.array(res["seen"]), lighting[rows, cols, :3], rtol=TOL["float32"])
    # The mesh: back in the capture's +Z-up frame after Blender's +Y-up conversion.
    from core.raycast import load_mesh, orient_outward

    mesh, _ = orient_outward(load_mesh(load_run(run_dir).mesh))
    np.testing.assert_allclose(np.array(res["vertices"]), mesh.vertices, atol=TOL["blender_pos"])
    rec = read_json(run_dir / "export" / "export.json")["gltf"]["material"]
    p = res["principled"]
    assert p["Metallic"] == pytest.approx(0.0)
    assert p["Roughness"] == pytest.approx(rec["roughness"], abs=TOL["float32"])
    assert p["IOR"] == pytest.approx(rec["ior"], abs=TOL["float32"] * 2)
    assert p["Base Color"][:3] == pytest.approx(rec["base_color"], abs=TOL["float32"])
    # KHR_materials_specular as Blender 5.0.1's importer reads it: Specular IOR Level = s / 2
    # (0.5 is its neutral value), Specular Tint = specularColorFactor.
    assert p["Specular IOR Level"] == pytest.approx(rec["specular"] / 2, abs=TOL["float32"])
    assert p["Specular Tint"][:3] == pytest.approx(rec["specular_color"], abs=TOL["float32"])


# ---------------------------------------------------------------------------
# Mitsuba


def test_mitsuba_conventions_equal_the_fixtures():
    """The export's conversions are the ones the fixtures were rendered with."""
    from fixtures import mitsuba_scene as ms

    for kd, ks in [((.55, .38, .22), (.22, .23, .24)), ((.7, .55, .45), (0, 0, 0)), ((.28, .42, .58), (.32, .28, .25))]:
        a, b = mx.blend_weights(kd, ks), ms.blend_weights(kd, ks)
        assert a[0] == b[0]
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
    img = np.random.default_rng(5).uniform(0, 1, (16, 32, 3)).astype(np.float32)
    np.testing.assert_array_equal(mx.mitsuba_envmap_array(img), ms.mitsuba_envmap_array(img))
    np.testing.assert_array_equal(mx.envmap_to_world(), ms.envmap_to_world(0.0))
    R, t = ms.look_at((3, 2, 1.5), (0, 0, 0))
    view = ms.PinholeView(320, 240, 330.0, 158.7, 120.8, tuple(map(tuple, R)), tuple(t))
    p = mx.perspective(R, t, 320, 240, 330.0, 158.7, 120.8)
    np.testing.assert_allclose(p.to_world, ms.sensor_to_world(view), atol=TOL["float64"])
    assert p.fov_x_deg == pytest.approx(np.degrees(2 * np.arctan(160 / 330.0)), rel=1e-12)
    assert p.principal_point_offset_x == pytest.approx((160 - 158.7) / 320)


def test_mitsuba_blend_weights_above_one_are_flagged():
    w, rd, rs = mx.blend_weights((0.9, 0.5, 0.5), (0.3, 0.3, 0.3))
    np.testing.assert_allclose((1 - w) * rd, (0.9, 0.5, 0.5))
    np.testing.assert_allclose(w * rs, (0.3, 0.3, 0.3))


def test_mitsuba_xml_names_every_registered_camera(run_dir):
    xml = ET.parse(run_dir / "export" / "mitsuba" / "scene.xml").getroot()
    cams = read_json(run_dir / "cameras.json")
    ids = [s.get("id") for s in xml.findall("sensor")]
    assert ids == [Path(c["photo"]).stem for c in cams if c.get("registered", True)]
    film = xml.find("sensor/film")
    assert film.find("integer[@name='width']").get("value") == str(cams[0]["width"])
    assert xml.find("emitter").get("type") == "envmap"
    cond = xml.find(".//bsdf[@type='roughconductor']")
    m = read_json(run_dir / "material.json")
    assert float(cond.find("float[@name='alpha']").get("value")) == pytest.approx(m["roughness"])
    assert float(cond.find("float[@name='eta']").get("value")) == pytest.approx(m["ior"])
    for shape in xml.findall("shape"):
        assert (run_dir / "export" / "mitsuba" / shape.find("string[@name='filename']").get("value")).is_file()


def _render_residuals(run_dir: Path, scene_xml: Path, view: str, spp: int) -> tuple[float, float, np.ndarray]:
    """(Mitsuba's residual against the photo with its own noise removed, the estimate's
    re-render residual on the same pixels, Mitsuba's mean / photo mean per channel)."""
    mi = pytest.importorskip("mitsuba", reason="Mitsuba 3 is a dev dependency (pip install -e .[dev])")
    mi.set_variant("scalar_rgb")
    scene = mi.load_file(str(scene_xml), spp=spp)
    index = [s.id() for s in scene.sensors()].index(view)
    a = np.array(mi.render(scene, sensor=index, seed=0), dtype=np.float64)[..., :3]
    b = np.array(mi.render(scene, sensor=index, seed=1), dtype=np.float64)[..., :3]
    lin, channels, _ = read_exr(run_dir / "linear" / f"{view}.exr")
    photo = lin[..., :3].astype(np.float64)
    maps = np.load(run_dir / "gather" / "maps" / f"{view}.npz")
    # The pixels the estimate fitted: valid object pixels (not clipped, not grazing), off the silhouette.
    on = maps["valid"] & ~maps["edge"] & (lin[..., channels.index("mask")] > 0.5)
    est = read_exr(run_dir / "estimate" / "render" / f"{view}.exr")[0][..., :3].astype(np.float64)
    norm = np.mean(np.sum(photo[on] ** 2, 1))
    mean = 0.5 * (a + b)
    raw = np.mean(np.sum((mean[on] - photo[on]) ** 2, 1))
    # Var((a + b) / 2) = Var(a - b) / 4 for independent renders.
    noise = np.mean(np.sum((a[on] - b[on]) ** 2, 1)) / 4
    mitsuba = math.sqrt(max(raw - noise, 0.0) / norm)
    estimate = math.sqrt(np.mean(np.sum((est[on] - photo[on]) ** 2, 1)) / norm)
    return mitsuba, estimate, mean[on].mean(0) / photo[on].mean(0)


def test_mitsuba_render_back_matches_the_photo(run_dir):
    mitsuba, estimate, ratio = _render_residuals(run_dir, run_dir / "export" / "mitsuba" / "scene.xml", "v00",
                                                 RENDER_SPP)
    assert mitsuba < TOL["render_vs_estimate"] * estimate, (mitsuba, estimate)
    np.testing.assert_allclose(ratio, 1.0, atol=TOL["render_mean_rel"])


def test_mitsuba_render_back_fails_with_the_lighting_turned(run_dir, tmp_path):
    """The comparison above can fail: the same scene with its envmap turned 90 deg about +Z."""
    folder = tmp_path / "turned"
    shutil.copytree(run_dir / "export" / "mitsuba", folder)
    xml = ET.parse(folder / "scene.xml")
    m = xml.find("emitter/transform/matrix")
    rot = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    m.set("value", " ".join(f"{x:.17g}" for x in (rot @ mx.envmap_to_world()).ravel()))
    xml.write(folder / "scene.xml")
    mitsuba, estimate, _ = _render_residuals(run_dir, folder / "scene.xml", "v00", RENDER_SPP // 4)
    assert mitsuba > TOL["wrong_factor"] * estimate, (mitsuba, estimate)


# ---------------------------------------------------------------------------
# Bad input


def test_targets_parse_and_refuse_unknown_names():
    assert parse_targets("all") == ("mitsuba", "gltf", "merl", "blender")
    assert parse_targets("merl,gltf") == ("gltf", "merl")
    with pytest.raises(CaptureError, match="unknown target.*mitsuba, gltf, merl, blender"):
        parse_targets("maya")


def _cli(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "pipeline", "export", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=120)


def test_unfinished_runs_are_refused_by_name(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    failed = tmp_path / "failed"
    failed.mkdir()
    write_json(failed / "run.json", {"status": "failed", "capture": "/data/x",
                                     "errors": [{"stage": "register", "message": "residual 3.2 px exceeds 1 px"}]})
    half = _textured_run(tmp_path / "half")
    (half / "lighting.exr").unlink()
    moved = _textured_run(tmp_path / "moved")
    shutil.rmtree(tmp_path / "moved" / "cap")
    cases = [(tmp_path / "nowhere", "not a run directory"), (empty, "run.json: missing"),
             (failed, "status is 'failed'.*stage register failed: residual 3.2 px"),
             (half, "missing lighting.exr"), (moved, "capture directory of this run is not there.*--data")]
    for path, message in cases:
        proc = _cli(path, "--to", "all")
        assert proc.returncode == 2, (path, proc.stderr)
        assert "Traceback" not in proc.stderr
        assert __import__("re").search(message, proc.stderr), (message, proc.stderr)
        assert not (path / "export").exists()
    proc = _cli(half, "--to", "maya")
    assert proc.returncode == 2 and "unknown target" in proc.stderr


def test_estimated_scale_is_moved_into_the_lighting(tmp_path):
    out = _textured_run(tmp_path)
    m = read_json(out / "material.json")
    m.update(kd=[1.2, 1.2, 1.2], ks=[0.3, 0.3, 0.3], scale_known=False, kd_texture=None)
    write_json(out / "material.json", m)
    res = export_run(out, ["blender", "merl"], tmp_path / "e")
    rec = read_json(tmp_path / "e" / "export.json")
    assert rec["scale_divided_by"] == pytest.approx(1.5)
    assert any("renders are unchanged" in w for w in res.warnings)
    light, _, _ = read_exr(tmp_path / "e" / "blender" / "lighting.exr")
    np.testing.assert_allclose(light, 1.5, rtol=TOL["float32"])
    table = MerlReader(tmp_path / "e" / "merl" / "material.binary")
    wi = np.array([[0.0, 0.6, 0.8]])
    np.testing.assert_allclose(table.lookup(wi, wi * [1, -1, 1]).ravel()[0],
                               brdf_eval(Material(kd=(.8, .8, .8), ks=(.2, .2, .2), roughness=.3, ior=1.45),
                                         np.array([0, 0, 1.0]), wi, wi * [1, -1, 1])[0, 0],
                               rtol=TOL["merl_one_bin_rel"])


def test_lambert_run_exports_a_diffuse(tmp_path):
    out = _textured_run(tmp_path)
    m = read_json(out / "material.json")
    m.update(model="lambert", kd=[0.2, 0.3, 0.4], ks=[0, 0, 0], kd_texture=None)
    write_json(out / "material.json", m)
    export_run(out, ["mitsuba", "merl", "gltf"], tmp_path / "e")
    xml = ET.parse(tmp_path / "e" / "mitsuba" / "scene.xml").getroot()
    bsdf = xml.find("bsdf[@id='material']")
    assert bsdf.get("type") == "diffuse"
    assert [float(v) for v in bsdf.find("rgb").get("value").split(",")] == pytest.approx([0.2, 0.3, 0.4])
    reader = MerlReader(tmp_path / "e" / "merl" / "material.binary")
    wi, wo = np.array([[0.3, 0.1, 0.95]]), np.array([[-0.5, 0.2, 0.84]])
    wi, wo = wi / np.linalg.norm(wi), wo / np.linalg.norm(wo)
    np.testing.assert_allclose(reader.lookup(wi, wo)[0], np.array([0.2, 0.3, 0.4]) / np.pi, rtol=TOL["float64"])
    rec = read_json(tmp_path / "e" / "export.json")["gltf"]
    assert rec["material"]["base_color"] == pytest.approx([0.2, 0.3, 0.4]) and rec["material"]["specular"] == 0
