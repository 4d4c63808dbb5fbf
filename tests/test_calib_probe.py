"""calib.probe: a chrome ball in a known analytic environment, rendered by ray tracing
(camera ray -> sphere intersection -> mirror reflection -> environment, 3 x 3 rays per
pixel), turned into a noisy RAW bracket by fixtures.rawsim and unwrapped back.

Truth: the closed-form environment at the map's pixel directions. The renderer goes
from pixels to directions by ray-sphere intersection; calib.probe goes from directions
to pixels by a bisection on the ball's normal: they share no geometry code.
"""

from __future__ import annotations

import numpy as np
import pytest

from calib.charts import rotation_from_euler_deg
from calib.probe import Conf, ball_cone, calibrate, load_probe_toml, mirror_points
from fixtures.rawsim import Exposure, Sensor, photo_to_raw, write_dng
from core.camera import project, unproject
from core.errors import CaptureError
from core.files import read_exr
from core.reflect.latlong import latlong_directions, latlong_solid_angles

TOL = {
    # The acceptance bound: within 5 % outside the blind spot and the rim, for
    # every measured pixel of a noiseless (quantized) RAW bracket; measured 0.5 %.
    "map_rel": 0.05,
    # With sensor noise a worst pixel of 4000 is a 4-sigma event: the bound holds for
    # 99 % of them (measured 3.1 %), and the mean (measured 1.0 %) within 1.5 %.
    "map_p99_rel": 0.05,
    "map_mean_rel": 0.015,
    # With a detected ball the edge bias below tilts and shrinks the cone, turning
    # directions by ~0.2 deg: in this map's steep sun flank that is measured 6.3 % at
    # the 99th percentile and 1.6 % on average; bounds 10 % and 2.5 %. (Give the ball
    # in probe.toml for the accuracy of the bounds above.)
    "map_detected_p99_rel": 0.10,
    "map_detected_mean_rel": 0.025,
    # Ball outline from the Hough transform refined on 180 edge points: the rim mirrors
    # the background beside it, and where the reflection inside the rim is steep the
    # edge is pulled inwards by up to ~1 px (measured centre error 0.7 px); 1.5 px.
    "ball_px": 1.5,
    # The cone of a circular outline around an elliptical one (see its test).
    "cone_rad": 1e-3,
    # The cone through the detected edge points: their bias (above) tilts it by up to
    # ~1 px / 800 px; 2e-3 rad.
    "detected_cone_rad": 2e-3,
    # Two maps of one photo through colour matrices differing by a factor: float32 EXR.
    "same_photo": 1e-5,
    # Bisection to ~1e-13 rad, checked against the reflection law in float64: round-off.
    "mirror": 1e-9,
    # At least this fraction of the sphere is measured with the default mask (the blind
    # cone of 30 deg is 6.7 %, the rim and the photo's edges take a little more).
    "measured_fraction": 0.85,
}

WIDTH, HEIGHT = 640, 480
PARAMS = [800.0, 800.0, 321.0, 238.5]
BALL_CENTRE = np.array([0.03, -0.02, 0.7])   # camera frame, metres
BALL_RADIUS = 0.17
REFLECTANCE = 0.7
# World-to-camera: the camera looks along world +X, level, then turned 30 deg about +Z.
R_WORLD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ rotation_from_euler_deg(0, 0, 30).T
SUN = np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81])
EXPOSURES = [Exposure(time_s=1 / 100, f_number=8.0, iso=100), Exposure(time_s=1 / 12, f_number=8.0, iso=100),
             Exposure(time_s=1 / 3, f_number=8.0, iso=100)]
SCALE = 0.85 / EXPOSURES[0].value / 4.6   # the sun's peak at 85 % of the short exposure's range


def environment(d):
    """Radiance (..., 3) of world direction(s) d (..., 3): a blue sky brightening to the
    zenith, a warm ground, and a sun-like lobe of 12 deg width."""
    d = np.asarray(d, dtype=np.float64)
    z = d[..., 2:3]
    sky = np.array([0.25, 0.35, 0.6]) * (0.6 + 0.4 * z)
    ground = np.array([0.25, 0.18, 0.1]) / (1 + np.exp(z / 0.08))
    sun = np.array([4.0, 3.5, 3.0]) * np.exp(-(1 - d @ SUN)[..., None] / (2 * np.radians(12) ** 2))
    return sky + ground + sun


def render_ball(supersample=3):
    """Photo (H, W, 3) in photo units of the ball and, around it, the environment itself."""
    offsets = (np.arange(supersample) + 0.5) / supersample
    u = (np.arange(WIDTH)[:, None] + offsets).ravel()
    v = (np.arange(HEIGHT)[:, None] + offsets).ravel()
    uu, vv = np.meshgrid(u, v)
    w = unproject("PINHOLE", PARAMS, np.stack([uu, vv], axis=-1))
    b = w @ BALL_CENTRE
    disc = b ** 2 - BALL_CENTRE @ BALL_CENTRE + BALL_RADIUS ** 2
    hit = disc > 0
    lam = b - np.sqrt(np.where(hit, disc, 0.0))
    n = (lam[..., None] * w - BALL_CENTRE) / BALL_RADIUS
    r = w - 2 * np.sum(w * n, axis=-1, keepdims=True) * n
    radiance = np.where(hit[..., None], REFLECTANCE * environment(r @ R_WORLD), environment(w @ R_WORLD))
    photo = radiance.reshape(HEIGHT, supersample, WIDTH, supersample, 3).mean(axis=(1, 3))
    return photo * SCALE


def true_outline():
    """Centre (2,) and radius of the circle best fitting (algebraic least squares) the
    ball's exact image outline, the projected grazing cone: what a user measures."""
    axis = BALL_CENTRE / np.linalg.norm(BALL_CENTRE)
    alpha = np.arcsin(BALL_RADIUS / np.linalg.norm(BALL_CENTRE))
    e1 = np.cross(axis, [0, 1, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    phi = np.linspace(0, 2 * np.pi, 360, endpoint=False)[:, None]
    rays = np.cos(alpha) * axis + np.sin(alpha) * (np.cos(phi) * e1 + np.sin(phi) * e2)
    uv = project("PINHOLE", PARAMS, rays)
    a = np.concatenate([uv, np.ones((len(uv), 1))], axis=1)
    (c0, c1, c2), *_ = np.linalg.lstsq(a, np.sum(uv ** 2, axis=1), rcond=None)
    centre = np.array([c0 / 2, c1 / 2])
    return centre, float(np.sqrt(c2 + centre @ centre))


def _toml(ball: bool, reflectance: bool = True) -> str:
    rows = ", ".join("[" + ", ".join(f"{x:.17g}" for x in row) + "]" for row in R_WORLD)
    text = f'[camera]\nmodel = "PINHOLE"\nparams = {PARAMS}\n[pose]\nR = [{rows}]\nt = [0, 0, 0]\n'
    lines = []
    if ball:
        centre, radius = true_outline()
        lines += [f"center_px = [{centre[0]:.6f}, {centre[1]:.6f}]", f"radius_px = {radius:.6f}"]
    if reflectance:
        lines.append(f"reflectance = {REFLECTANCE}")
    return text + ("[ball]\n" + "\n".join(lines) + "\n" if lines else "")


@pytest.fixture(scope="module")
def brackets(tmp_path_factory):
    """Two RAW brackets of one render: noiseless (only quantized) and with sensor noise."""
    root = tmp_path_factory.mktemp("calib")
    photo = render_ball()
    sensor = Sensor()
    out = {}
    for name, rng in (("clean", None), ("noisy", np.random.default_rng(40))):
        folder = root / name
        folder.mkdir()
        for k, exposure in enumerate(EXPOSURES):
            write_dng(folder / f"ball_{k}.dng", photo_to_raw(photo, sensor, exposure, rng), sensor, exposure)
        out[name] = folder
    return out


@pytest.fixture(scope="module")
def bracket(brackets):
    return brackets["noisy"]


def _probe_dir(bracket, tmp_path, toml):
    folder = tmp_path / "probe"
    folder.mkdir()
    for f in bracket.glob("*.dng"):
        (folder / f.name).write_bytes(f.read_bytes())
    (folder / "probe.toml").write_text(toml)
    return folder


def pixel_means(height, n=8):
    """The environment's mean over each lat-long pixel's solid angle (H, 2H, 3), by an
    n x n midpoint rule in (cos theta, phi), which is exact in solid angle."""
    width = 2 * height
    t = (np.arange(n) + 0.5) / n
    ct = np.cos(np.pi * np.arange(height + 1) / height)
    z = ct[:-1, None] + (ct[1:] - ct[:-1])[:, None] * t[None, :]                 # (H, n)
    phi = 2 * np.pi * (np.arange(width)[:, None] + t[None, :]) / width          # (W, n)
    rho = np.sqrt(1 - z ** 2)
    d = np.stack(np.broadcast_arrays(rho[:, None, :, None] * np.cos(phi)[None, :, None, :],
                                     rho[:, None, :, None] * np.sin(phi)[None, :, None, :],
                                     z[:, None, :, None]), axis=-1)
    return environment(d).mean(axis=(2, 3))


def _errors(out, conf):
    image, channels, _ = read_exr(out)
    assert channels == ["R", "G", "B", "mask"] and image.shape == (conf.height, 2 * conf.height, 4)
    truth = pixel_means(conf.height) * SCALE
    rel = np.abs(image[..., :3] / truth - 1).max(axis=-1)
    return rel, image[..., 3] > 0.5


def test_recovers_known_environment(brackets, tmp_path):
    conf = Conf(height=48, supersample=4)
    folder = _probe_dir(brackets["clean"], tmp_path, _toml(ball=True))
    summary = calibrate(folder, tmp_path / "probe.exr", conf)
    rel, mask = _errors(tmp_path / "probe.exr", conf)
    assert summary["measured_fraction"] > TOL["measured_fraction"], summary["measured_fraction"]
    assert rel[mask].max() < TOL["map_rel"], rel[mask].max()
    assert summary["warnings"] == []
    # The masked blind spot is where the error would be: including it fails.
    assert rel.max() > TOL["map_rel"]
    # The direction straight behind the ball (world frame) is masked.
    behind = R_WORLD.T @ (BALL_CENTRE / np.linalg.norm(BALL_CENTRE))
    row = int(np.arccos(behind[2]) / np.pi * conf.height)
    col = int(np.mod(np.arctan2(behind[1], behind[0]), 2 * np.pi) / (2 * np.pi) * 2 * conf.height)
    assert not mask[row, col]


def test_noisy_bracket(bracket, tmp_path):
    conf = Conf(height=48, supersample=4)
    folder = _probe_dir(bracket, tmp_path, _toml(ball=True))
    calibrate(folder, tmp_path / "probe.exr", conf)
    rel, mask = _errors(tmp_path / "probe.exr", conf)
    assert np.percentile(rel[mask], 99) < TOL["map_p99_rel"], np.percentile(rel[mask], 99)
    assert rel[mask].mean() < TOL["map_mean_rel"], rel[mask].mean()


@pytest.mark.parametrize("detection_max_size", [2048, WIDTH // 2])
def test_detects_the_ball(bracket, tmp_path, detection_max_size):
    conf = Conf(height=48, supersample=4, detection_max_size=detection_max_size)
    folder = _probe_dir(bracket, tmp_path, _toml(ball=False))
    summary = calibrate(folder, tmp_path / "probe.exr", conf)
    centre, radius = true_outline()
    assert np.abs(np.array(summary["ball"]["center_px"]) - centre).max() < TOL["ball_px"], summary["ball"]
    assert abs(summary["ball"]["radius_px"] - radius) < TOL["ball_px"]
    # The cone fitted to the detected edge points (an ellipse's, not a circle's).
    true_axis = BALL_CENTRE / np.linalg.norm(BALL_CENTRE)
    true_alpha = np.arcsin(BALL_RADIUS / np.linalg.norm(BALL_CENTRE))
    axis = np.array(summary["ball_axis_camera"])
    assert np.arccos(min(1.0, axis @ true_axis)) < TOL["detected_cone_rad"]
    assert abs(np.radians(summary["ball_half_angle_deg"]) - true_alpha) < TOL["detected_cone_rad"]
    rel, mask = _errors(tmp_path / "probe.exr", conf)
    assert summary["measured_fraction"] > TOL["measured_fraction"]
    assert np.percentile(rel[mask], 99) < TOL["map_detected_p99_rel"], np.percentile(rel[mask], 99)
    assert rel[mask].mean() < TOL["map_detected_mean_rel"], rel[mask].mean()


def test_mirror_points_obey_the_reflection_law():
    """Against the law of reflection itself: the ray from the camera to each point,
    reflected about the sphere's normal there, leaves along the asked direction."""
    axis = BALL_CENTRE / np.linalg.norm(BALL_CENTRE)
    alpha = np.arcsin(BALL_RADIUS / np.linalg.norm(BALL_CENTRE))
    dirs = latlong_directions(32, 64).reshape(-1, 3)
    p, cos_i, ok = mirror_points(dirs, axis, alpha)
    c = axis / np.sin(alpha)
    n = p - c
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=TOL["mirror"])
    w = p / np.linalg.norm(p, axis=1, keepdims=True)
    r = w - 2 * np.sum(w * n, axis=1, keepdims=True) * n
    np.testing.assert_allclose(r[ok], dirs[ok], atol=TOL["mirror"])
    # Everything except the blind cap behind the ball (half-angle alpha, 0.7 % of the
    # sphere) is reflected by a point facing the camera.
    area = latlong_solid_angles(32, 64).ravel()
    assert area[~ok].sum() / (4 * np.pi) < (1 - np.cos(alpha)) / 2 + 0.005 and np.all(cos_i[ok] > 0)


def test_ball_cone_of_the_true_outline():
    centre, radius = true_outline()
    axis, alpha = ball_cone("PINHOLE", PARAMS, centre, radius)
    true_axis = BALL_CENTRE / np.linalg.norm(BALL_CENTRE)
    true_alpha = np.arcsin(BALL_RADIUS / np.linalg.norm(BALL_CENTRE))
    # An off-axis ball's outline is an ellipse whose centre is ~1 px from the projected
    # ball centre here; CAPTURE.md's circle (centre, radius) approximates it, so the cone
    # is right to ~1e-3 rad (0.8 px), which turns reflected directions by ~0.1 deg.
    assert np.arccos(min(1.0, axis @ true_axis)) < TOL["cone_rad"]
    assert abs(alpha - true_alpha) < TOL["cone_rad"]


def test_uses_the_colour_calibration_beside_its_output(bracket, tmp_path):
    """In OUT/calib/ the probe is linearized with the ColorChecker matrix written there:
    a matrix that doubles red doubles the map's red."""
    import json

    conf = Conf(height=32)
    folder = _probe_dir(bracket, tmp_path, _toml(ball=True))
    plain = calibrate(folder, tmp_path / "plain" / "probe.exr", conf)
    from core.develop.colour import camera_to_rec709_matrix

    sensor = Sensor()
    m = camera_to_rec709_matrix(np.asarray(sensor.xyz_to_camera), sensor.neutral)
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "colour.json").write_text(json.dumps({"matrix": (np.diag([2.0, 1, 1]) @ m).tolist()}))
    summary = calibrate(folder, tmp_path / "calib" / "probe.exr", conf)
    assert summary["colour"] == "calibrated (ColorChecker)" and plain["colour"] == "file ColorMatrix"
    a, _, _ = read_exr(tmp_path / "plain" / "probe.exr")
    b, _, _ = read_exr(tmp_path / "calib" / "probe.exr")
    measured = (a[..., 3] > 0) & (b[..., 3] > 0)
    np.testing.assert_allclose(b[..., 0][measured], 2 * a[..., 0][measured], rtol=TOL["same_photo"])
    np.testing.assert_allclose(b[..., 1:3][measured], a[..., 1:3][measured], rtol=TOL["same_photo"])


def test_missing_reflectance_warns(bracket, tmp_path):
    folder = _probe_dir(bracket, tmp_path, _toml(ball=True, reflectance=False))
    summary = calibrate(folder, tmp_path / "probe.exr", Conf(height=32))
    assert any("reflectance" in w for w in summary["warnings"])


@pytest.mark.parametrize("text, words", [
    ('[camera]\nmodel = "PINHOLE"\n', "give model and params"),
    ('[camera]\nmodel = "PINHOLE"\nparams = [1, 2, 3]\n', "takes 4 params"),
    (f'[camera]\nmodel = "PINHOLE"\nparams = {PARAMS}\n[ball]\nradius_px = 3\n', "both center_px and radius_px"),
    (f'[camera]\nmodel = "PINHOLE"\nparams = {PARAMS}\n[ball]\nreflectance = 1.5\n', "must be in (0, 1]"),
    (f'[camera]\nmodel = "PINHOLE"\nparams = {PARAMS}\n[pose]\nR = [[2,0,0],[0,1,0],[0,0,1]]\n', "not a rotation"),
    (f'[camera]\nmodel = "PINHOLE"\nparams = {PARAMS}\n[lens]\nx = 1\n', "unknown table [lens]"),
])
def test_probe_toml_validation(tmp_path, text, words):
    path = tmp_path / "probe.toml"
    path.write_text(text)
    with pytest.raises(CaptureError) as exc:
        load_probe_toml(path)
    assert words in str(exc.value) and str(path) in str(exc.value)
