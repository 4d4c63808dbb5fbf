"""The forward model on samples (core.inverse.forward) against the brute-force
integrator core.reflect.brute (a sum over every pixel of the lighting map)."""

import numpy as np
import pytest

from core.inverse import basis, forward
from core.reflect.brute import irradiance_brute, radiance_brute
from core.reflect.latlong import load_envmap
from core.reflect.microfacet import Material
from fixtures import LIGHTING

TOL = {
    # Conditions: real maps downsampled to 32x64 (the brute sum uses the same map),
    # roughness 0.1-0.4, views with n.wo >= 0.3, kd 0.5, ks 0.1, default ForwardConf.
    "radiance_rms": 0.005,     # issue 7: forward model within 0.5 % of brute force (measured 0.04-0.25 %)
    "irradiance_rms": 0.001,   # tabulated direct sum, bilinear on a 128-row normal grid (measured < 0.03 %)
    # with visibility (64 directions, nearest-direction rule as in the reference; measured 0.24 %)
    "occluded_rms": 0.005,
    # With a near field: the same reference with each occluded pixel given its cell's near
    # radiance. The irradiance sums each cell over the same 32-row pixels as the reference,
    # the lobe nodes read the cell's value exactly; what is left is the lobe quadrature.
    "near_rms": 0.005,         # (measured 0.05 %)
    "near_furnace": 1e-6,      # near field = the uniform map: occlusion changes nothing (float32 lookups)
    "furnace_rms": 2e-3,       # uniform map, alpha 0.1: the lobe quadrature alone, 48 nodes (measured ~1e-3)
    "furnace_max": 0.015,      # its worst sample (lobe cut by the horizon; measured 1.1 %)
    # rank-8 Fresnel basis vs the exact formula, ior 1.33-3 (measured 1.6e-4: grid interpolation)
    "fresnel": 2e-4,
    "fresnel_low": 0.01,       # ior 1.05, near the table's end where F0 is 6e-4 (measured 0.58 %)
    "lobe_weights": 1e-12,     # Gauss-Legendre weights sum to 1 (floating point)
    # The specular term alone (kd 0), alpha 0.3, courtyard and forest at 128 x 256 (the brute
    # sum on the same map), default 48 nodes, 200 samples with n.wo >= 0.2:
    "specular_rms": 0.06,      # RMS / RMS of S (measured 3.1 %, 4.3 %; 16x24 nodes: under 1 %)
    "dlog_specular": 0.40,     # d ln S / d ln alpha, RMS / its RMS (measured 26 %, 34 %)
    "prefilter_gain": 3.0,     # point lookups' derivative error over the prefiltered one (measured 5.4, 5.0)
}
MAPS = ["sunset", "forest", "studio"]


def random_geometry(n, seed, min_cos=0.3):
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    view = rng.normal(size=(n, 3))
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    view = np.where(np.sum(view * normal, 1, keepdims=True) < 0, -view, view)
    keep = np.sum(view * normal, 1) >= min_cos
    return normal[keep], view[keep]


@pytest.fixture(scope="module")
def maps32():
    return {m: basis.downsample_latlong(load_envmap(LIGHTING / f"{m}.exr"), 32, 64) for m in MAPS}


@pytest.mark.parametrize("name", MAPS)
@pytest.mark.parametrize("alpha", [0.1, 0.4])
def test_radiance_matches_brute_force(maps32, name, alpha):
    env_map = maps32[name]
    normal, view = random_geometry(300, 1)
    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.1, 0.1, 0.1), roughness=alpha, ior=1.5)
    ref = radiance_brute(env_map, mat, normal, view)
    env = forward.Environment.from_latlong(env_map)
    got = forward.render(env, normal, view, mat.kd, mat.ks, alpha, 1.5)
    rel = np.abs(got - ref) / ref
    assert np.sqrt(np.mean(rel ** 2)) < TOL["radiance_rms"]
    e_ref = irradiance_brute(env_map, normal)
    e = env.irradiance(normal)
    assert np.sqrt(np.mean(((e - e_ref) / e_ref) ** 2)) < TOL["irradiance_rms"]


def _random_caps(n: int, seed: int = 5):
    """64 visibility directions, per sample which lie outside a random spherical cap (n, 64):
    the occluders of the occlusion tests, and the generator that drew them, for what follows."""
    from core.reflect.sh import fibonacci_sphere

    rng = np.random.default_rng(seed)
    dirs = fibonacci_sphere(64)
    cap = rng.normal(size=(n, 3))
    cap /= np.linalg.norm(cap, axis=1, keepdims=True)
    return dirs, (dirs @ cap.T).T < 0.3, rng


def test_occluded_radiance_matches_brute_force(maps32):
    env_map = maps32["sunset"]
    normal, view = random_geometry(200, 2)
    # Occluders: a random half-space cap per sample plus the surface's own horizon.
    dirs, outside_cap, rng = _random_caps(len(normal))
    open_ = outside_cap & ((normal @ dirs.T) > 0)
    bits = np.packbits(open_.astype(np.uint8), axis=1)
    vis = forward.Visibility.build(dirs, bits)
    pix = basis.latlong_directions(32, 64).reshape(-1, 3)
    nearest = vis.nearest(pix)
    # The forward model's rule: a visibility direction below the tangent plane records the
    # surface itself, so the map pixels nearest to it count as open.
    below = (normal @ dirs.T) <= 0
    pix_vis = (open_ | below)[:, nearest].reshape(len(normal), 32, 64).astype(float)
    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.1, 0.1, 0.1), roughness=0.2, ior=1.5)
    ref = radiance_brute(env_map, mat, normal, view, visibility=pix_vis)
    env = forward.Environment.from_latlong(env_map).with_visibility(vis)
    got = forward.render(env, normal, view, mat.kd, mat.ks, 0.2, 1.5, vis=vis)
    lit = ref.mean(1) > 0.05 * ref.mean()
    rel = np.abs(got - ref)[lit] / ref[lit]
    assert np.sqrt(np.mean(rel ** 2)) < TOL["occluded_rms"]


def _near_field_of(bits, normal, dirs, radiance_of):
    """forward.NearField with an entry per occluded direction above the horizon, radiance
    radiance_of(sample, direction) (grey), as gather writes it."""
    d = len(dirs)
    occluded = (np.unpackbits(bits, axis=1, count=d) == 0) & (normal @ dirs.T > 0)
    rows, cols = np.nonzero(occluded)
    ptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(normal)))])
    rad = np.repeat(radiance_of(rows, cols)[:, None], 3, axis=1)
    return forward.NearField.build(ptr, cols, rad, np.zeros(len(rows), bool), np.zeros((0, 3)),
                                   np.zeros((0, 3)), np.zeros((0, (d + 7) // 8), np.uint8))


def test_near_field_matches_brute_force(maps32):
    """Occluded directions lit by a near field (a different grey radiance per sample and
    direction): the brute-force sum over every map pixel with the pixel's visibility, plus
    the sum over the occluded pixels of a unit grey map weighted by their cell's near
    radiance (brute force is linear in the light)."""
    env_map = maps32["sunset"]
    normal, view = random_geometry(200, 2)
    dirs, outside_cap, rng = _random_caps(len(normal))
    open_ = outside_cap | ((normal @ dirs.T) <= 0)  # gather's bits: below the plane is open
    bits = np.packbits(open_.astype(np.uint8), axis=1)
    level = float(env_map.mean())
    table = rng.uniform(0.5, 2.0, size=(len(normal), len(dirs))) * level
    near = _near_field_of(bits, normal, dirs, lambda r, c: table[r, c])
    vis = forward.Visibility.build(dirs, bits, near=near)
    nearest = vis.nearest(basis.latlong_directions(32, 64).reshape(-1, 3))
    pix_open = open_[:, nearest].reshape(len(normal), 32, 64).astype(float)
    pix_near = (table * ~open_)[:, nearest].reshape(len(normal), 32, 64)
    mat = Material(kd=(0.5, 0.5, 0.5), ks=(0.1, 0.1, 0.1), roughness=0.2, ior=1.5)
    ref = (radiance_brute(env_map, mat, normal, view, visibility=pix_open)
           + radiance_brute(np.ones((32, 64, 1)), mat, normal, view, visibility=pix_near))
    env = forward.Environment.from_latlong(env_map).with_visibility(vis)
    got = forward.render(env, normal, view, mat.kd, mat.ks, 0.2, 1.5, vis=vis)
    rel = np.abs(got - ref) / ref
    assert np.sqrt(np.mean(rel ** 2)) < TOL["near_rms"]
    # The near field is a real part of these samples' light: without it the model is far off.
    dark = forward.render(env, normal, view, mat.kd, mat.ks, 0.2, 1.5, vis=vis.without_near())
    assert np.sqrt(np.mean(((dark - ref) / ref) ** 2)) > 10 * TOL["near_rms"]


def test_near_field_furnace():
    """A uniform map, and every occluded direction seeing that same radiance: occlusion must
    change nothing, in the irradiance and in the lobe (the near field replaces exactly the
    light the occluders remove)."""
    normal, view = random_geometry(400, 7)
    from core.reflect.sh import fibonacci_sphere
    dirs = fibonacci_sphere(128)
    open_ = (dirs[:, 2] > -0.2)[None] | (normal @ dirs.T <= 0)
    bits = np.packbits(open_.astype(np.uint8), axis=1)
    vis = forward.Visibility.build(dirs, bits,
                                   near=_near_field_of(bits, normal, dirs, lambda r, c: np.full(len(r), 2.0)))
    assert (~open_).any(axis=1).mean() > 0.5
    env = forward.Environment.from_latlong(np.full((64, 128, 3), 2.0))
    occ_env = env.with_visibility(vis)
    np.testing.assert_allclose(occ_env.irradiance(normal, vis), env.irradiance(normal), rtol=TOL["near_furnace"])
    for alpha in (0.1, 0.3):
        np.testing.assert_allclose(forward.specular_terms(occ_env, normal, view, alpha, vis=vis).evaluate(1.5),
                                   forward.specular_terms(env, normal, view, alpha).evaluate(1.5),
                                   rtol=TOL["near_furnace"])


def test_near_field_subset_matches_slow_loop():
    """NearField.subset / dense against a per-sample loop over the entries."""
    rng = np.random.default_rng(2)
    n, d = 50, 16
    counts = rng.integers(0, 6, n)
    ptr = np.concatenate([[0], np.cumsum(counts)])
    cols = np.concatenate([np.sort(rng.choice(d, c, replace=False)) for c in counts]).astype(np.int64)
    rad = rng.random((len(cols), 3))
    obj = rng.random(len(cols)) < 0.3
    k_o = int(obj.sum())
    near = forward.NearField.build(ptr, cols, rad, obj, rng.random((k_o, 3)), rng.random((k_o, 3)),
                                   rng.integers(0, 255, (k_o, 2)).astype(np.uint8))
    index = rng.permutation(n)[:30]
    sub = near.subset(index)
    dense = sub.dense(np.arange(30), d)
    for i, j in enumerate(index):
        want = np.zeros((d, 3), np.float32)
        for e in range(ptr[j], ptr[j + 1]):
            want[cols[e]] = 0.0 if obj[e] else rad[e]
        np.testing.assert_array_equal(dense[i], want)
    # Object hits follow their sample, in order.
    want_pos = np.concatenate([near.obj_position[np.cumsum(obj)[ptr[j]:ptr[j + 1]][obj[ptr[j]:ptr[j + 1]]] - 1]
                               for j in index])
    np.testing.assert_array_equal(sub.obj_position, want_pos)
    np.testing.assert_array_equal(sub.obj_sample,
                                  np.repeat(np.arange(30), [obj[ptr[j]:ptr[j + 1]].sum() for j in index]))


def test_white_furnace_lobe_quadrature():
    """Uniform unit lighting: S is the directional albedo of the lobe, brute force on 128 rows."""
    normal, view = random_geometry(100, 3)
    h = 128
    dirs = basis.latlong_directions(h, 2 * h).reshape(-1, 3)
    om = basis.latlong_solid_angles(h, 2 * h).ravel()
    ref = np.array([(basis.specular_lobe(n[None], dirs, v[None], 0.1, 1.5) * np.maximum(dirs @ n, 0)) @ om
                    for n, v in zip(normal, view)])
    conf = forward.ForwardConf(max_lights=0)
    env = forward.Environment.from_latlong(np.ones((16, 32, 3)), conf)
    got = forward.specular_terms(env, normal, view, 0.1, conf).evaluate(1.5)[:, 0]
    rel = np.abs(got - ref) / ref
    assert np.sqrt(np.mean(rel ** 2)) < TOL["furnace_rms"] and rel.max() < TOL["furnace_max"]


def test_fresnel_basis_and_lobe_weights():
    fb = forward.fresnel_basis()
    c = np.linspace(0.0, 1.0, 1001)
    for mu in (1.05, 1.33, 1.5, 2.2, 3.0):
        approx = fb.psi_at(mu) @ fb.phi_at(c)
        exact = basis.fresnel_dielectric(c, mu)
        assert np.max(np.abs(approx - exact) / exact) < (TOL["fresnel_low"] if mu < 1.2 else TOL["fresnel"])
    _, _, w = forward.lobe_nodes(forward.ForwardConf())
    assert abs(w.sum() - 1.0) < TOL["lobe_weights"]
    with pytest.raises(ValueError, match="ior"):
        fb.psi_at(10.0)


@pytest.mark.parametrize("name", ["courtyard", "forest"])
def test_specular_term_and_its_roughness_derivative_match_brute_force(name):
    """The lobe quadrature with prefiltered lookups (forward module docstring) against the
    brute-force sum over every pixel: S and the derivative that drives the roughness fit,
    from S at alpha / 1.1 and alpha x 1.1. Point lookups alias the map's detail finer than
    the lobe nodes' cells, which leaves S nearly right but its derivative wrong."""
    env_map = basis.downsample_latlong(load_envmap(LIGHTING / f"{name}.exr"), 128, 256)
    normal, view = random_geometry(400, 5, min_cos=0.2)
    normal, view = normal[:200], view[:200]
    alphas = (0.3 / 1.1, 0.3 * 1.1)
    ref = [radiance_brute(env_map, Material(kd=(0, 0, 0), ks=(1, 1, 1), roughness=a, ior=1.5), normal, view)
           for a in alphas]
    d_ref = np.log(ref[1] / ref[0])
    d_err = {}
    for pixels in (2.0, None):
        conf = forward.ForwardConf(lobe_footprint_pixels=pixels)
        env = forward.Environment.from_latlong(env_map, conf)
        got = [forward.render(env, normal, view, (0, 0, 0), (1, 1, 1), a, 1.5, conf) for a in alphas]
        if pixels is not None:
            assert np.sqrt(np.mean((got[1] - ref[1]) ** 2) / np.mean(ref[1] ** 2)) < TOL["specular_rms"]
        d_err[pixels] = np.sqrt(np.mean((np.log(got[1] / got[0]) - d_ref) ** 2) / np.mean(d_ref ** 2))
    assert d_err[2.0] < TOL["dlog_specular"], d_err
    assert d_err[None] > TOL["prefilter_gain"] * d_err[2.0], d_err


@pytest.mark.parametrize("two_levels", [False, True])
def test_tap_matrix_applies_the_lookups(two_levels):
    # T @ flat must equal the weighted sum of the pyramid's own lookups, with taps of one
    # pixel repeated within a row (the CSR is built unsorted, with duplicates).
    rng = np.random.default_rng(4)
    env = rng.random((16, 32, 3))
    pyr = forward.MapPyramid.build(env)
    dirs = rng.normal(size=(50, 6, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    dirs[:, 1] = dirs[:, 0]  # the same pixels twice in every row
    weight = rng.random((50, 6))
    level = rng.uniform(0, len(pyr.heights) - 1, size=(50, 6)) if two_levels else None
    T = pyr.tap_matrix(dirs, level, weight)
    direct = np.einsum("nkc,nk->nc", pyr.lookup(dirs, level), weight)
    # The pyramid and the tap weights are float32 (1e-7 relative), summed in two orders.
    np.testing.assert_allclose(T @ pyr.flat, direct, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(T.toarray() @ pyr.flat, direct, rtol=1e-5, atol=1e-6)
