"""Mitsuba against CAPTURE.md's conventions (fresh renders; skipped without Mitsuba).

- the envmap's orientation and rotation: a mirror sphere shows the map at the
  analytically reflected direction;
- its radiometry: a Lambertian sphere matches the brute-force irradiance sum;
- the camera: points project with core.camera where Mitsuba draws them;
- the BRDF: the blendbsdf of fixtures.mitsuba_scene evaluates CAPTURE.md's
  lambert+beckmann (core.reflect.microfacet, exact Smith G) up to Mitsuba's rational
  Smith G1 approximation.

tests/test_fixtures.py runs the same comparisons on the committed renders without Mitsuba.
"""

import numpy as np
import pytest

pytestmark = pytest.mark.mitsuba
mi_module = pytest.importorskip("mitsuba", reason="Mitsuba 3 is an optional extra (pip install -e '.[fixtures]')")

from fixtures import conventions as conv  # noqa: E402
from fixtures import mitsuba_scene as ms  # noqa: E402

TOL = {
    "mirror_median": 0.015,   # box-filter antialiasing at 64 spp vs an 8x8 sub-pixel reference
    "lambert_median": 0.012,  # the issue's ~1%, at 2048 spp (render noise ~1% per pixel, so the
                              # median |error| is ~0.7% from noise alone)
    "lambert_bias": 0.004,    # signed median: the envmap's residual 1/1024-row blending
    "marker_px": 0.1,         # the 0.1 px
    "texture_median": 0.03,   # textured sphere at 512 spp (~2% render noise per pixel) and the
                              # UV sphere's facets (48 x 96) against the analytic sphere
    "brdf_rel": 0.01,         # Mitsuba's Walter-rational Smith G1 is < 0.5% from exact per G1,
                              # so < 1% on the product G1 G1; diffuse part exact
}
SPP = {"mirror": 64, "lambert": 2048, "markers": 64}


@pytest.fixture(scope="module")
def renders():
    return conv.render_all(out_dir=None, spp=SPP)


def test_mirror_sphere_reflects_the_map(renders):
    env = conv.convention_map()
    ref, mask = conv.mirror_reference(env, conv.MAP["rotation_deg"], conv.camera(conv.SPHERE_VIEW))
    rel = np.abs(renders["mirror"] - ref).sum(-1) / ref.sum(-1)
    assert np.median(rel[mask]) < TOL["mirror_median"]
    for wrong in (0.0, -conv.MAP["rotation_deg"], 180.0):  # the comparison can tell a wrong orientation
        bad, _ = conv.mirror_reference(env, wrong, conv.camera(conv.SPHERE_VIEW))
        assert np.median((np.abs(renders["mirror"] - bad).sum(-1) / bad.sum(-1))[mask]) > 10 * TOL["mirror_median"]


def test_lambert_sphere_matches_brute_force(renders):
    ref, mask, _ = conv.lambert_reference(conv.convention_map(), conv.MAP["rotation_deg"], conv.LAMBERT_KD,
                                          conv.camera(conv.SPHERE_VIEW))
    rel = (renders["lambert"] - ref)[mask] / ref[mask]
    assert np.median(np.abs(rel)) < TOL["lambert_median"]
    assert abs(np.median(rel)) < TOL["lambert_bias"]


def test_markers_project_where_mitsuba_draws_them(renders):
    cam = conv.camera(conv.MARKER_VIEW)
    uv, _ = cam.world_to_pixel(np.asarray(conv.MARKER_POINTS))
    found = conv.marker_centroids(renders["markers"][:, :, 0])
    assert found.shape == uv.shape
    assert np.abs(found - uv[np.argsort(uv[:, 0])]).max() < TOL["marker_px"]


@pytest.mark.parametrize("kd,ks,roughness,ior", [
    ((0.55, 0.38, 0.22), (0.22, 0.22, 0.24), 0.2, 1.5),
    ((0.3, 0.4, 0.5), (0.4, 0.3, 0.2), 0.1, 1.8),
    ((0.7, 0.6, 0.5), (0.0, 0.0, 0.0), 0.3, 1.5),
])
def test_blendbsdf_is_lambert_beckmann(kd, ks, roughness, ior):
    from core.reflect.microfacet import Material, brdf_eval

    mi = ms.load_mitsuba("llvm_ad_rgb")
    import drjit as dr

    bsdf = mi.load_dict(ms.bsdf_dict(mi, kd, ks, roughness, ior))
    rng = np.random.default_rng(4)
    n = 2000
    # Local frame: normal +z. Directions in the upper hemisphere, many near the specular lobe.
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2]) + 0.05
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    h = np.concatenate([rng.normal(scale=roughness, size=(n, 2)), np.ones((n, 1))], 1)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    wi = 2 * np.sum(wo * h, 1, keepdims=True) * h - wo
    keep = wi[:, 2] > 0.05
    wo, wi = wo[keep], wi[keep]
    si = dr.zeros(mi.SurfaceInteraction3f, len(wo))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.wi = mi.Vector3f(wo[:, 0], wo[:, 1], wo[:, 2])  # Mitsuba's wi: towards the camera
    value = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(wi[:, 0], wi[:, 1], wi[:, 2]))  # f * cos(light)
    ours = np.array(value).T if np.array(value).shape[0] == 3 else np.array(value)
    ours = ours / wi[:, 2:3]
    model = "lambert+beckmann" if any(ks) else "lambert"
    ref = brdf_eval(Material(kd=kd, ks=ks, roughness=roughness, ior=ior, model=model),
                    np.array([0.0, 0.0, 1.0]), wi, wo)
    rel = np.abs(ours - ref) / ref
    assert np.percentile(rel, 99) < TOL["brdf_rel"], np.percentile(rel, 99)


def test_textured_obj_follows_obj_uv_convention(tmp_path):
    """A Lambertian UV sphere with the textured case's kd texture: each pixel is
    kd(u, v) / pi * E(n), with (u, v) of the hit point from the sphere's parameterization
    and the texture read with v = 0 at its bottom row (the truth's kd_texture convention)."""
    from fixtures.cases import CASES
    from fixtures.generate import kd_texture
    from fixtures.meshes import uv_sphere, write_obj
    from core.reflect.brute import irradiance_brute
    from pipeline.score import _texture_lookup

    mi = ms.load_mitsuba("llvm_ad_rgb")
    write_obj(tmp_path / "s.obj", uv_sphere(1.0, 48, 96))
    tex = kd_texture(CASES["textured"])
    env = conv.convention_map()
    spec = conv.SPHERE_VIEW
    cam = conv.camera(spec)
    view = ms.PinholeView(spec["width"], spec["height"], spec["focal_px"], spec["cx"], spec["cy"],
                          tuple(map(tuple, cam.R)), tuple(cam.t))
    bsdf = ms.bsdf_dict(mi, tex.reshape(-1, 3).max(0), (0, 0, 0), 0.3, 1.5, kd_texture=tex)
    shapes = {"o": {"type": "obj", "filename": str(tmp_path / "s.obj"), "bsdf": bsdf}}
    rot = conv.MAP["rotation_deg"]
    img = ms.render(mi, ms.scene_dict(ms.sensor_dict(mi, view, 512), ms.envmap_dict(mi, env, 1.0, rot), shapes))
    _, n, _ = conv.sphere_hits(cam, 1)
    n = n[:, :, 0]
    mask = conv.sphere_hits(cam, 4)[2].all(axis=2)
    theta = np.arccos(np.clip(n[..., 2], -1, 1))
    phi = np.mod(np.arctan2(n[..., 1], n[..., 0]), 2 * np.pi)
    uv = np.stack([phi / (2 * np.pi), 1 - theta / np.pi], -1)[mask]
    irradiance = irradiance_brute(env, n[mask] @ ms.rotation_z(rot))
    errors = {}
    for name, uvs in (("obj", uv), ("flipped", np.stack([uv[:, 0], 1 - uv[:, 1]], -1))):
        ref = _texture_lookup(tex.astype(np.float64), uvs) / np.pi * irradiance
        errors[name] = np.median(np.abs(img[mask] - ref) / ref)
    assert errors["obj"] < TOL["texture_median"], errors
    assert errors["flipped"] > 10 * TOL["texture_median"], errors
