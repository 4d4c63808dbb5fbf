"""The committed fixtures (no Mitsuba needed): every capture follows CAPTURE.md, its DNGs
hold what its truth radiance predicts through linearize's own colour and exposure math
(within the Poisson-Gaussian noise the truth states), its truth is consistent with its
lighting map, and the committed convention renders agree with closed forms and brute force.

References: rawpy/LibRaw (raw values, levels, colour matrix), exifread (AsShotNeutral),
stages.linearize.inspect_file (the metadata linearize uses), open3d (meshes), the
brute-force irradiance sum (core.reflect.brute), analytic ray-sphere reflection,
core.camera's projection.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from fixtures import conventions as conv
from core.camera import Camera
from core.capture import load_capture
from core.files import read_exr

ROOT = Path(__file__).resolve().parent.parent
CAPTURES = ROOT / "fixtures" / "captures"
TRUTH = ROOT / "fixtures" / "truth"
CASE_NAMES = sorted(p.name for p in CAPTURES.iterdir() if (p / "capture.toml").is_file()) if CAPTURES.is_dir() else []

TOL = {
    # z = (raw - expected) / sigma over unclipped object sites: its mean is 0 within
    # ~1/sqrt(N) (N ~ 1e4 sites) plus the truth EXR's half-float rounding (2^-11 relative,
    # i.e. < 0.1 sigma at these noise levels); its std is 1 within a few %, plus the render
    # noise that the photo carries but the truth does not (it is the mean of the same
    # samples, so none) and the rounding of DN (1/12 DN^2, negligible above read noise).
    # Measured: |mean| <= 0.025, std 0.99-1.012 over all cases.
    "z_mean": 0.06,
    "z_std": (0.96, 1.04),
    "sh_rel": 1e-6,          # truth SH vs re-projection of the committed map: float32 map, float64 sums
    "mirror_median": 0.015,  # mirror sphere vs map at the reflected direction: 256 spp of box-filter
                             # antialiasing against an 8x8 sub-pixel reference (measured 0.5%)
    "lambert_median": 0.01,  # Lambert sphere vs brute-force irradiance: the issue's ~1% (measured 0.13%,
                             # render noise at 16384 spp ~0.4% per pixel)
    "lambert_bias": 0.004,   # signed median: no systematic offset beyond the 1/1024-row envmap blending
    "marker_px": 0.1,        # marker centroids vs projection: blob centroid of a 0.01-radius sphere
    "size_mb": 25.0,         # all committed fixtures together
    "normal_agree": 0.99,    # vertex normals vs face normals (cos), fine tessellation
}


def _truth(name):
    return json.loads((TRUTH / f"{name}.json").read_text())


def test_there_are_captures():
    assert "default" in CASE_NAMES and len(CASE_NAMES) >= 1


@pytest.mark.parametrize("name", CASE_NAMES)
def test_capture_follows_contract(name):
    cap = load_capture(CAPTURES / name)
    truth = _truth(name)
    assert [v.photo for v in cap.views] == [c["photo"] for c in truth["cameras"]]
    assert (cap.envmap is not None) == truth["lighting"]["known"]
    assert len(cap.context) == 1
    for cam in truth["cameras"]:
        R = np.asarray(cam["R"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0


@pytest.mark.parametrize("name", CASE_NAMES)
def test_meshes_load_with_outward_normals(name):
    import open3d as o3d

    cap = load_capture(CAPTURES / name)
    for path, closed in [(cap.mesh, True)] + [(c, False) for c in cap.context]:
        mesh = o3d.io.read_triangle_mesh(str(path))
        assert mesh.has_vertex_normals(), path
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        vn = np.asarray(mesh.vertex_normals)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        fn = np.cross(b - a, c - a)
        fn /= np.linalg.norm(fn, axis=1, keepdims=True)
        assert np.min(np.sum(fn * vn[f].mean(1), 1) / np.linalg.norm(vn[f].mean(1), axis=1)) > TOL["normal_agree"]
        if closed:  # convex objects about the origin: outward means away from the centre
            assert np.all(np.sum(fn * (a + b + c) / 3.0, 1) > 0), path
            assert mesh.is_watertight() or path.suffix == ".obj"  # the UV sphere duplicates its seam
            if path.suffix == ".obj":
                assert mesh.has_triangle_uvs()
        else:
            assert np.all(fn[:, 2] > 0.99)  # cards lie flat, facing up
    truth = _truth(name)
    bbox = np.asarray(o3d.io.read_triangle_mesh(str(cap.mesh)).get_axis_aligned_bounding_box().get_extent())
    assert np.linalg.norm(bbox) == pytest.approx(truth["object_size"], rel=1e-6)


def _as_shot_neutral(path):
    import exifread

    with open(path, "rb") as fh:
        tags = exifread.process_file(fh, details=False)
    tag = tags.get("Image AsShotNeutral") or tags.get("Image Tag 0xC628")
    return np.array([float(v) for v in tag.values])


@pytest.mark.parametrize("name", CASE_NAMES)
def test_dngs_match_truth_radiance_within_noise(name):
    """Truth radiance -> camera values by linearize's inverse colour math -> expected DN,
    against the DNG's raw values read by rawpy; metadata read by linearize.inspect_file."""
    import rawpy

    from core.develop import inspect_file, photo_exposure
    from core.develop.colour import camera_to_rec709_matrix

    truth = _truth(name)
    sensor = truth["noise"]["sensor"]
    for view, rel in truth["radiance"].items():
        image, channels, _ = read_exr(TRUTH.parent / rel)  # paths are relative to fixtures/
        assert channels == ["R", "G", "B", "object"]
        radiance, obj = image[:, :, :3].astype(np.float64), image[:, :, 3] > 0.5
        for shot_info in truth["noise"]["exposures"][view]:
            path = CAPTURES / name / shot_info["file"]
            shot = inspect_file(path)
            assert shot.time_s == pytest.approx(shot_info["exposure_time_s"], rel=1e-9)
            assert shot.f_number == pytest.approx(shot_info["f_number"], rel=1e-6)
            assert shot.iso == pytest.approx(shot_info["iso"])
            e = photo_exposure(shot.time_s, shot.f_number, shot.iso)
            neutral = _as_shot_neutral(path)
            m = camera_to_rec709_matrix(shot.xyz_to_camera, neutral)
            camera = (radiance @ np.linalg.inv(m).T) * neutral * e  # normalized camera RGB
            with rawpy.imread(str(path)) as raw:
                cfa = raw.raw_image.astype(np.float64)
                colours = raw.raw_colors.copy()
                colours[colours == 3] = 1  # LibRaw calls the second green 3
                black = np.asarray(raw.black_level_per_channel, dtype=np.float64)[raw.raw_colors]
                white = float(raw.white_level)
            assert cfa.shape == radiance.shape[:2]
            assert white == sensor["white_level"]
            value = np.take_along_axis(camera, colours[:, :, None], axis=2)[:, :, 0]
            signal = np.maximum(value, 0) * (white - black)
            gain = sensor["gain_e_per_dn"] * 100.0 / shot.iso
            sigma = np.sqrt(signal / gain + sensor["read_noise_dn"] ** 2 + 1.0 / 12.0)
            expected = black + signal
            keep = obj & (cfa < white) & (expected + 5 * sigma < white)
            assert keep.sum() > 1000
            z = (cfa[keep] - expected[keep]) / sigma[keep]
            assert abs(z.mean()) < TOL["z_mean"], (path, z.mean())
            assert TOL["z_std"][0] < z.std() < TOL["z_std"][1], (path, z.std())


@pytest.mark.parametrize("name", CASE_NAMES)
def test_truth_lighting_is_the_map_used(name):
    from core.reflect.latlong import load_envmap
    from core.reflect.sh import sh_project_latlong

    truth = _truth(name)
    light = truth["lighting"]
    sh = np.asarray(light["sh"])
    assert sh.shape == (81, 3) and light["sh_order"] == 8
    cap = load_capture(CAPTURES / name)
    if cap.envmap is not None:
        conf = cap.conf.lighting
        assert (conf.scale, conf.rotation_deg) == (light["scale"], light["rotation_deg"])
        ref = sh_project_latlong(load_envmap(cap.envmap, conf.scale, conf.rotation_deg), 8)
        assert np.abs(ref - sh).max() < TOL["sh_rel"] * np.abs(sh).max()
    ident = truth["identifiable"]
    if not any(truth["material"]["ks"]):
        assert ident["ks"] is False and ident["roughness"] is False and ident["ior"] is False
    if not light["known"]:
        assert ident["lighting_order"] == 2 and ident["scale_known"] is False


def test_textured_truth_has_texture():
    if "textured" not in CASE_NAMES:
        pytest.skip("no textured capture committed")
    truth = _truth("textured")
    tex, _, _ = read_exr(TRUTH.parent / truth["material"]["kd_texture"])
    assert tex.shape[2] == 3 and tex.min() > 0 and tex.max() <= max(truth["material"]["kd"]) + 1e-3


def test_committed_fixtures_are_small():
    files = [p for d in (CAPTURES, TRUTH) for p in d.rglob("*") if p.is_file()]
    size_mb = sum(p.stat().st_size for p in files) / 2**20
    assert size_mb < TOL["size_mb"], size_mb


def _convention(name):
    path = TRUTH / "conventions" / f"{name}.exr"
    # Both are committed: a missing one is a broken checkout, not a reason to skip.
    assert path.is_file(), f"{path} missing (regenerate with python -m fixtures.conventions)"
    assert (conv.SHARED_LIGHTING / f"{conv.MAP['name']}.exr").is_file(), \
        f"{conv.SHARED_LIGHTING}: lighting maps missing"
    return read_exr(path)[0]


def test_committed_mirror_sphere_reflects_the_map():
    image = _convention("mirror")
    ref, mask = conv.mirror_reference(conv.convention_map(), conv.MAP["rotation_deg"], conv.camera(conv.SPHERE_VIEW))
    rel = np.abs(image - ref).sum(-1) / ref.sum(-1)
    assert np.median(rel[mask]) < TOL["mirror_median"]
    # The same image against a wrongly turned map must fail: the test can tell.
    wrong, _ = conv.mirror_reference(conv.convention_map(), -conv.MAP["rotation_deg"], conv.camera(conv.SPHERE_VIEW))
    assert np.median((np.abs(image - wrong).sum(-1) / wrong.sum(-1))[mask]) > 10 * TOL["mirror_median"]


def test_committed_lambert_sphere_matches_brute_force(record_property):
    from core.reflect.irradiance import irradiance_quadratic
    from core.reflect.sh import sh_project_latlong
    from fixtures.mitsuba_scene import rotation_z

    image = _convention("lambert")
    env = conv.convention_map()
    ref, mask, normals = conv.lambert_reference(env, conv.MAP["rotation_deg"], conv.LAMBERT_KD,
                                                conv.camera(conv.SPHERE_VIEW))
    rel = (image - ref)[mask] / ref[mask]
    assert np.median(np.abs(rel)) < TOL["lambert_median"]
    assert abs(np.median(rel)) < TOL["lambert_bias"]
    # Reported, not asserted: the 9-term irradiance against the exact one.
    l9 = sh_project_latlong(env, 2)
    e9 = np.asarray(conv.LAMBERT_KD) / np.pi * irradiance_quadratic(
        l9, normals[mask] @ rotation_z(conv.MAP["rotation_deg"]))
    sh_err = np.abs(e9 - ref[mask]) / ref[mask]
    record_property("sh9_irradiance_rel_err_median", float(np.median(sh_err)))
    record_property("sh9_irradiance_rel_err_max", float(sh_err.max()))
    print(f"9-term SH irradiance vs exact: median {np.median(sh_err):.2%}, max {sh_err.max():.2%}")


def test_committed_markers_project_where_mitsuba_draws_them():
    image = _convention("markers")[:, :, 0]
    cam = conv.camera(conv.MARKER_VIEW)
    uv, _ = cam.world_to_pixel(np.asarray(conv.MARKER_POINTS))
    uv = uv[np.argsort(uv[:, 0])]
    found = conv.marker_centroids(image)
    assert found.shape == uv.shape
    assert np.abs(found - uv).max() < TOL["marker_px"]


# --- the generator's own numerics (numpy only) -------------------------------------------

def test_halve_latlong_matches_exact_overlap_downsampling():
    from fixtures.generate import halve_latlong
    from core.reflect.latlong import downsample_latlong

    image = np.random.default_rng(0).random((16, 32, 3))
    assert np.abs(halve_latlong(image) - downsample_latlong(image, 8, 16)).max() < 1e-12


def test_mitsuba_envmap_array_samples_pixel_footprints():
    """Slow loop: Mitsuba row i' sits at theta = pi i' / (kH - 1) and column j' at
    u = (j' + 0.5) / (kW), azimuth reversed; each must hold the CAPTURE.md pixel whose
    footprint contains that direction."""
    from fixtures.mitsuba_scene import mitsuba_envmap_array

    h, w, k = 6, 12, 3
    image = np.random.default_rng(1).random((h, w, 3)).astype(np.float32)
    fine = mitsuba_envmap_array(image, upsample=k)
    assert fine.shape == (k * h, k * w, 3)
    for i in range(k * h):
        theta = np.pi * i / (k * h - 1)
        row = min(int(theta / (np.pi / h)), h - 1)
        for j in range(k * w):
            phi_mitsuba = 2 * np.pi * (j + 0.5) / (k * w)
            phi = (2 * np.pi - phi_mitsuba) % (2 * np.pi)  # reversed azimuth
            col = int(phi / (2 * np.pi / w))
            assert np.array_equal(fine[i, j], image[row, col]), (i, j)


def test_blend_weights_reproduce_kd_and_ks():
    from fixtures.mitsuba_scene import blend_weights

    for kd, ks in [((0.55, 0.38, 0.22), (0.22, 0.22, 0.24)), ((0.3, 0.4, 0.5), (0.45, 0.3, 0.2)),
                   ((0.7, 0.6, 0.5), (0.0, 0.0, 0.0))]:
        w, r_d, r_s = blend_weights(kd, ks)
        assert np.allclose((1 - w) * r_d, kd, atol=1e-15) and np.allclose(w * r_s, ks, atol=1e-15)
        assert r_d.max() <= 1 and r_s.max() <= 1
    with pytest.raises(ValueError):
        blend_weights((0.8, 0.5, 0.5), (0.3, 0.1, 0.1))


def test_icosphere_and_ellipsoid_are_exact_closed_surfaces():
    from fixtures.meshes import ellipsoid, icosphere

    s = icosphere(2.0, 3)
    assert len(s.faces) == 20 * 4 ** 3
    assert np.allclose(np.linalg.norm(s.vertices, axis=1), 2.0, atol=1e-12)
    edges = {tuple(sorted(e)) for f in s.faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    assert len(s.vertices) - len(edges) + len(s.faces) == 2  # Euler: a closed genus-0 surface
    e = ellipsoid((1.25, 0.9, 0.75), 3)
    a = np.array([1.25, 0.9, 0.75])
    assert np.allclose(np.sum((e.vertices / a) ** 2, 1), 1.0, atol=1e-12)
    # Normal = gradient of the implicit function, by central differences.
    p = e.vertices[:50]
    grad = np.stack([(np.sum(((p + d) / a) ** 2, 1) - np.sum(((p - d) / a) ** 2, 1)) / 2e-6
                     for d in np.eye(3) * 1e-6], 1)
    assert np.allclose(e.normals[:50], grad / np.linalg.norm(grad, axis=1, keepdims=True), atol=1e-6)


def test_look_at_and_mitsuba_sensor_frame():
    from fixtures.mitsuba_scene import PinholeView, look_at, sensor_to_world

    eye, target = np.array([3.0, -4.0, 2.0]), np.array([0.1, 0.2, -0.3])
    R, t = look_at(eye, target)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) == pytest.approx(1.0)
    cam = Camera("", "PINHOLE", 320, 240, [300, 300, 161.0, 118.0], R.tolist(), t.tolist())
    uv, z = cam.world_to_pixel(np.stack([target, target + [0, 0, 0.5]]))
    assert np.allclose(uv[0], [161.0, 118.0]) and z[0] > 0
    assert uv[1, 1] < uv[0, 1]  # world up is image up (smaller v)
    m = sensor_to_world(PinholeView(320, 240, 300.0, 161.0, 118.0, tuple(map(tuple, R)), tuple(t)))
    assert np.allclose(m[:3, 3], eye)
    assert np.allclose(m[:3, 2], R[2]) and np.allclose(m[:3, 0], -R[0]) and np.allclose(m[:3, 1], -R[1])


# --- the cases' photo size and background samples (Case.image_size, Case.background_spp) --

COMMITTED_CASES = [n for n in CASE_NAMES if (TRUTH / f"{n}.json").is_file()]


@pytest.mark.parametrize("name", COMMITTED_CASES)
def test_case_defaults_reproduce_the_committed_cameras(name):
    """The committed captures were rendered before Case had image_size / background_spp:
    with those fields None the generator must rebuild exactly the truth's cameras (size,
    focal length, principal point, pose), i.e. the DNGs would be rendered unchanged."""
    from fixtures.cases import CASES
    from fixtures.generate import BACKGROUND_SPP, background_spp, case_views, image_size

    case = CASES[name]
    assert case.image_size is None and case.background_spp is None
    assert background_spp(case) == BACKGROUND_SPP
    cameras = _truth(name)["cameras"]
    views = case_views(case)
    assert len(views) == len(cameras)
    for view, cam in zip(views, cameras):
        assert image_size(case) == (cam["height"], cam["width"]) == (view.height, view.width)
        # Exact up to round-off: the rotations come from trigonometry and a cross product,
        # whose last bit differs between numpy/libm builds (seen: 1 ulp on a new machine).
        np.testing.assert_allclose(view.params, cam["params"], rtol=1e-13, atol=0)
        np.testing.assert_allclose(view.R, cam["R"], rtol=0, atol=1e-14)
        np.testing.assert_allclose(view.t, cam["t"], rtol=1e-13, atol=1e-14)


def test_case_image_size_scales_the_focal_length_and_enters_the_render_key():
    import dataclasses

    from fixtures.cases import CASES
    from fixtures.generate import FOCAL_PX, IMAGE_SIZE, case_views, render_key

    base = CASES["default"]
    big = dataclasses.replace(base, image_size=(480, 640))
    v0, v1 = case_views(base)[0], case_views(big)[0]
    assert (v1.height, v1.width) == (480, 640)
    # Same field of view: focal / width is that of the default size.
    assert v1.params[0] / v1.width == FOCAL_PX / IMAGE_SIZE[1] == v0.params[0] / v0.width
    # Same jitter draws, so the poses are the default case's.
    assert v1.R == v0.R and v1.t == v0.t
    env = np.zeros((2, 4, 3), np.float32)
    keys = {render_key(c, v, [], env) for c, v in
            [(base, v0), (dataclasses.replace(base, background_spp=8), v0), (big, v1)]}
    assert len(keys) == 3


@pytest.mark.parametrize("fields", [{"image_size": (241, 320)}, {"image_size": (0, 320)},
                                    {"background_spp": 1}])
def test_case_refuses_unrenderable_sizes(fields):
    import dataclasses

    from fixtures.cases import CASES

    with pytest.raises(ValueError, match="default"):
        dataclasses.replace(CASES["default"], **fields)


def test_ring_symmetries_finds_the_regular_ring_and_not_an_irregular_one():
    # Closed form: six equal cards every 60 degrees map onto themselves under 60k degrees
    # (the committed fixtures' ring, generate.CARD_RING); gaps of 40-85 degrees under
    # none; three cards every 120 degrees with one of another size under none either.
    from fixtures.generate import CARD_RING
    from fixtures.meshes import ring_symmetries

    assert ring_symmetries(CARD_RING["azimuths_deg"], CARD_RING["sizes"], 1.0, 0.01) == [
        60.0, 120.0, 180.0, 240.0, 300.0]
    assert ring_symmetries([0, 40, 110, 165, 250, 300], [0.95] * 6, 10.0, 0.02) == []
    assert ring_symmetries([0, 120, 240], [0.95, 0.95, 0.95], 1.0, 0.01) == [120.0, 240.0]
    assert ring_symmetries([0, 120, 240], [0.95, 0.95, 0.8], 1.0, 0.01) == []


def test_committed_fixtures_carry_interreflection():
    """Issue 19: every committed capture is rendered with full light transport (the cards and
    supports light the object, as in a real capture), except the direct-light diagnostic,
    and its truth says so; the max_depth in the truth is the case's."""
    from fixtures.cases import CASES

    assert "default_direct" in COMMITTED_CASES and CASES["default_direct"].max_depth == 2
    for name in COMMITTED_CASES:
        truth = _truth(name)
        assert truth.get("max_depth") == CASES[name].max_depth, name
        if name != "default_direct":
            assert truth["max_depth"] >= 4, name
            assert f"max_depth {truth['max_depth']}" in truth["generator"], name
