"""Stage register on synthetic scenes with known truth: the similarity sfm -> mesh found
with no initial guess, its failure modes (symmetric layouts, wrong meshes) and the
kernels it is built from, each against an independent reference named in the test."""

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fixtures.meshes import Card, cards_mesh, ellipsoid, icosphere, marker_cards, write_ply
from core.camera import Camera, project, save_cameras
from core.capture import load_capture
from core.errors import CaptureError, StageError
from stages import register
from stages.register import (
    Conf, DistanceGrid, Similarity, edge_offsets, fit_residuals, load_surfaces, mesh_edges, outline_weights,
    register_points, rotation_angle_deg, sample_surface, shading_fit, similarity_icp, verify_fit,
)

TOL = {
    # Noiseless closed-form identities: float64 rounding on pixel coordinates of ~100.
    "projection_px": 1e-9,
    # Area sampling: 40000 draws, binomial standard deviation of the fraction 0.0022: 5 sigma.
    "area_fraction": 0.011,
    # DistanceGrid is exact on the grid: the lookup is at most one cell diagonal (sqrt 3 cells) off.
    "grid_cells": np.sqrt(3.0),
    # Registration from noisy points (noise 0.1% of the object size, 10% outliers): measured
    # 0.005-0.02 deg, 2e-4 relative scale, 3e-4 of the size in translation; 5-10x margin.
    "rotation_deg": 0.1,
    "scale_rel": 2e-3,
    "translation_frac": 2e-3,
    # Edge search on a box-filtered, blurred step: bilinear sampling and parabola peak
    # interpolation are biased by < 0.05 px.
    "edge_px": 0.05,
    # R^2 by nnls against numpy's closed-form correlation.
    "r2": 1e-9,
    # Distance from a far point to the unit icosphere (level 3): its faces lie inside the
    # unit sphere by at most the sagitta of a 0.16-long edge, 0.004; float32 ray casting.
    "far_distance": 0.01,
}


def scene(tmp_path: Path, sizes=(0.95, 0.75, 0.0, 0.6, 0.0, 0.0)):
    """A sphere of radius 1 above a ring of up to six marker cards (the fixtures' layout,
    size 0 leaves a card out): by default three unequal cards at 0, 60 and 180 degrees,
    a layout without rotational symmetry."""
    rng = np.random.default_rng(0)
    cards = marker_cards(rng, [60.0 * k for k in range(6)], [0.95] * 6, 1.85, -1.08, texture_px=8)
    cards = [Card(_scaled(c, s / 0.95), c.texture) for c, s in zip(cards, sizes) if s > 0]
    obj, ctx = tmp_path / "object.ply", tmp_path / "markers.ply"
    write_ply(obj, icosphere(1.0, 3))
    write_ply(ctx, cards_mesh(cards))
    return obj, ctx


def _scaled(card: Card, factor: float) -> np.ndarray:
    m = card.to_world.copy()
    m[:2, :2] *= factor
    return m


def sfm_points(surfaces, rng, n=1000, object_share=0.3, noise=0.001, outliers=0.1):
    """Points seen from above, as COLMAP finds them on the fixtures: most on the textured
    cards, `object_share` on the object's upper half; Gaussian noise (a fraction of the
    object size) and uniform outliers; and each point's direction towards its cameras."""
    q, nrm, geom = surfaces.closest(surfaces.samples)
    up = nrm[:, 2] > -0.2
    on_object = np.isin(geom, surfaces.object_ids)
    pick = np.concatenate([
        rng.choice(np.flatnonzero(up & on_object), int(object_share * n), replace=False),
        rng.choice(np.flatnonzero(up & ~on_object), n - int(object_share * n), replace=False)])
    pts = surfaces.samples[pick] + rng.normal(0, noise * surfaces.object_size, (len(pick), 3))
    views = nrm[pick] + np.array([0, 0, 0.5])
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    bad = rng.uniform(pts.min(0) - 1, pts.max(0) + 1, (int(outliers * len(pts)), 3))
    bad_views = rng.normal(size=bad.shape)
    return np.concatenate([pts, bad]), np.concatenate([views, bad_views / np.linalg.norm(bad_views, axis=1)[:, None]])


def to_sfm(points, views, truth: Similarity):
    """Mesh-frame points and directions -> the SfM frame of x_mesh = s R x_sfm + t."""
    return (points - truth.t) @ truth.R / truth.scale, views @ truth.R


def sfm_photos(truth: Similarity, n: int = 12) -> register.SfmViews:
    """A ring of 12 photos of the object (4.4 from its centre, 1.8 above), as the SfM frame
    of x_mesh = s R x_sfm + t has them: x_cam / s = (R_c R) x_sfm + (R_c t + t_c) / s."""
    cams = _ring_cameras(n, 4.0, 1.8)
    R = np.array([c.rotation @ truth.R for c in cams])
    t = np.array([(c.rotation @ truth.t + c.translation) / truth.scale for c in cams])
    return register.SfmViews(R, t, ("PINHOLE",) * n, (tuple(cams[0].params),) * n, ((320, 240),) * n)


def random_similarity(seed: int) -> Similarity:
    return Similarity(0.37, Rotation.random(random_state=seed).as_matrix(), np.array([2.0, -1.0, 5.0]))


def test_sample_surface_is_area_proportional():
    # Closed form: two triangles of areas 0.5 and 1.5 get 1/4 and 3/4 of the samples.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [6, 0, 0], [3, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    pts, nrm = sample_surface(v, f, 40000, np.random.default_rng(1))
    first = pts[:, 0] < 1.5
    assert abs(first.mean() - 0.25) < TOL["area_fraction"]
    assert np.all(pts[first].sum(axis=1) <= 1 + 1e-12) and np.allclose(nrm, [0, 0, 1])


def test_similarity_moves_cameras_without_changing_projections():
    # Identity: a similarity applied to the world and the camera leaves every pixel where it was.
    rng = np.random.default_rng(2)
    sim = random_similarity(3)
    R_cam = Rotation.random(random_state=4).as_matrix()
    t_cam = np.array([0.1, -0.2, 4.0])
    x = rng.normal(size=(50, 3))
    params = [300.0, 300.0, 160.0, 120.0]
    before = project("PINHOLE", params, x @ R_cam.T + t_cam)
    R2, t2 = sim.camera(R_cam, t_cam)
    after = project("PINHOLE", params, sim.apply(x) @ R2.T + t2)
    assert np.abs(after - before).max() < TOL["projection_px"]


def test_distance_grid_against_kdtree():
    # Reference: scipy's exact nearest-neighbour distances to the same samples.
    rng = np.random.default_rng(5)
    samples = rng.normal(size=(3000, 3))
    samples /= np.linalg.norm(samples, axis=1, keepdims=True)
    grid = DistanceGrid(samples, cells=64)
    q = rng.uniform(-1.2, 1.2, (2000, 3))
    d, off, _ = grid.lookup(q, cap=10.0)
    ref = cKDTree(samples).query(q)[0]
    assert np.abs(d - ref).max() < TOL["grid_cells"] * grid.cell
    assert np.abs(np.linalg.norm(off, axis=1) - ref).max() < 2 * TOL["grid_cells"] * grid.cell


def test_icp_recovers_a_perturbed_similarity(tmp_path):
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    rng = np.random.default_rng(6)
    pts, views = sfm_points(surfaces, rng)
    truth = random_similarity(7)
    sfm, sfm_views = to_sfm(pts, views, truth)
    start = Similarity(truth.scale * 1.05, Rotation.from_rotvec([0.03, -0.04, 0.02]).as_matrix() @ truth.R,
                       truth.t + 0.05 * surfaces.object_size)
    size = surfaces.object_size
    sim, info = similarity_icp(sfm, surfaces, start, Conf().icp_iterations, 0.01 * size, 0.1 * size, views=sfm_views)
    # Yaw about +z is held only by the points near the three cards' edges: without step
    # control ICP never converged here and wandered 0.05-0.24 deg (300-3000 iterations).
    assert info.converged, info
    assert rotation_angle_deg(sim.R, truth.R) < TOL["rotation_deg"]
    assert abs(sim.scale / truth.scale - 1) < TOL["scale_rel"]
    assert np.linalg.norm(sim.t - truth.t) / size < TOL["translation_frac"]


def test_icp_step_leaving_the_scale_range_keeps_the_last_good_state(tmp_path):
    # Regression (register "RMS inf, inlier fraction 0" on every COLMAP-posed quick
    # benchmark capture): from a coarse start at twice the scale, the first Gauss-Newton
    # step jumps the scale out of [1/1.5, 1.5] of the start. ICP used to return that
    # state, which put every point far off the surfaces; the fit of the final refinement
    # had no inlier and an RMS over nothing (inf). Now it stops before that step. (With
    # step control that overshooting step is halved instead; a range of [1/1.1, 1.1]
    # around a start at twice the true scale makes even a step that lowers the cost
    # leave it, which is the branch tested.)
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    pts, views = sfm_points(surfaces, np.random.default_rng(6), n=200)
    truth = random_similarity(7)
    sfm, sfm_views = to_sfm(pts, views, truth)
    size = surfaces.object_size
    R = Rotation.from_rotvec(np.random.default_rng(4).normal(size=3) * 0.2).as_matrix() @ truth.R
    centre = sfm[:200].mean(axis=0)
    start = Similarity(2.0 * truth.scale, R, truth.apply(centre) - 2.0 * truth.scale * R @ centre)
    sim, info = similarity_icp(sfm, surfaces, start, 50, 0.01 * size, 0.1 * size, max_scale_change=1.1,
                               views=sfm_views)
    assert info.diverged  # the case this test is about did happen
    assert 1 / 1.1 < sim.scale / start.scale < 1.1
    before = fit_residuals(sfm, surfaces, start, 0.01 * size, 0.1 * size, sfm_views)
    after = fit_residuals(sfm, surfaces, sim, 0.01 * size, 0.1 * size, sfm_views)
    assert after.median <= before.median and np.isfinite(after.median)


def test_a_fit_with_no_inliers_is_refused_with_finite_numbers(tmp_path):
    # Every point 99 units above the unit sphere's top (closed form: distance 99 to the
    # sphere, icosphere faces at most the sagitta farther): no inlier, so the RMS over the
    # inliers does not exist; the message must say so and give the median distance.
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    size = surfaces.object_size
    pts = np.tile([0.0, 0.0, 100.0], (40, 1))
    views = np.tile([0.0, 0.0, 1.0], (40, 1))
    fit = fit_residuals(pts, surfaces, Similarity(1.0, np.eye(3), np.zeros(3)), 0.01 * size, 0.1 * size, views)
    assert fit.inlier_fraction == 0.0
    assert 99.0 - 1e-4 <= fit.median <= 99.0 + TOL["far_distance"]
    with pytest.raises(StageError) as err:
        verify_fit(fit, size, Conf(), "test")
    message = str(err.value)
    assert "inf" not in message.replace("inlier", "") and "nan" not in message
    assert "none of the 40 sparse points" in message and f"{fit.median:.4g}" in message
    assert "no point in the object's region" in message


def test_register_points_without_initial_guess(tmp_path):
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    pts, views = sfm_points(surfaces, np.random.default_rng(8))
    truth = random_similarity(9)
    sfm, sfm_views = to_sfm(pts, views, truth)
    reg = register_points(sfm, surfaces, Conf(), sfm_views)
    sim = reg.similarity
    size = surfaces.object_size
    assert rotation_angle_deg(sim.R, truth.R) < TOL["rotation_deg"]
    assert abs(sim.scale / truth.scale - 1) < TOL["scale_rel"]
    assert np.linalg.norm(sim.t - truth.t) / size < TOL["translation_frac"]
    assert reg.alternatives == []  # unequal cards: no symmetric alternative
    assert verify_fit(reg.fit, size, Conf(), "test") == []


@pytest.mark.parametrize("seed,found", [(20, True), (21, True), (22, False)])
def test_register_points_from_the_cards_alone(tmp_path, seed, found):
    # The default fixture's case: six equal cards around the sphere and every sparse point
    # on the cards, none on the object, so the cloud is one flat ring and only the
    # exhaustive search (no FPFH, whose RANSAC runs on open3d's threads and differs from
    # run to run) gives the hypotheses. A shrunken ring fits on the flat cards within a
    # gate in mesh units; ranked so, clouds that ICP had shrunk through chained
    # symmetric turns won: at ed490fa these seeds registered at scales 0.007 and 0.021
    # against 0.37 (inlier fractions 0.95 against the truth's 0.91), and on
    # fixtures/captures/default a cloud at a third of its scale was refused as 16-fold
    # ambiguous. The truth's scale must come out, turned by a multiple of 60 degrees
    # about the ring's axis at most, or the registration is refused: on seed 22 every
    # start of the exhaustive search settles near 0.244 of the truth's scale, where the
    # ring still lies on the cards; the photos do not see the object there
    # (SfmViews.object_in_view), and verify_fit says so instead of registering it.
    obj, ctx = scene(tmp_path, sizes=(0.95,) * 6)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    pts, views = sfm_points(surfaces, np.random.default_rng(seed), n=400, object_share=0.0)
    truth = random_similarity(seed + 100)
    sfm, sfm_views = to_sfm(pts, views, truth)
    reg = register_points(sfm, surfaces, Conf(fpfh=False), sfm_views, sfm_photos(truth))
    if not found:
        with pytest.raises(StageError, match="leaves the object out of 100 % of the photos"):
            verify_fit(reg.fit, surfaces.object_size, Conf(), "test", reg.object_in_view)
        return
    assert reg.object_in_view == 1.0
    sim = reg.similarity
    assert abs(sim.scale / truth.scale - 1) < TOL["scale_rel"]
    turn = Rotation.from_matrix(sim.R @ truth.R.T)
    angle = np.degrees(turn.magnitude())
    assert abs(angle - 60.0 * round(angle / 60.0)) < TOL["rotation_deg"]
    if round(angle / 60.0):
        assert abs(abs(turn.as_rotvec() / np.radians(angle)) @ [0, 0, 1] - 1) < 1e-3


def test_symmetric_layout_is_reported(tmp_path):
    # Six equal cards around a sphere: turns of 60 degrees about z fit as well.
    obj, ctx = scene(tmp_path, sizes=(0.95,) * 6)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    pts, views = sfm_points(surfaces, np.random.default_rng(10))
    truth = random_similarity(11)
    sfm, sfm_views = to_sfm(pts, views, truth)
    alternatives = register_points(sfm, surfaces, Conf(), sfm_views).alternatives
    turns = sorted(round(a.rotation_from_best_deg / 60.0) for a in alternatives)
    assert turns and set(turns) <= {1, 2, 3}
    for a in alternatives:
        assert abs(a.rotation_from_best_deg - 60.0 * round(a.rotation_from_best_deg / 60.0)) < 1.0
        assert abs(abs(np.asarray(a.axis) @ [0, 0, 1]) - 1) < 1e-3


def test_wrong_object_mesh_is_refused(tmp_path):
    # Points from the sphere, registered against an ellipsoid in its place.
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    pts, views = sfm_points(surfaces, np.random.default_rng(12), outliers=0.0)
    wrong = tmp_path / "wrong.ply"
    write_ply(wrong, ellipsoid((1.3, 0.8, 0.7), 3))
    wrong_surfaces = load_surfaces(wrong, (ctx,), samples=20000, seed=0)
    size = wrong_surfaces.object_size
    identity = Similarity(1.0, np.eye(3), np.zeros(3))
    fit = fit_residuals(pts, wrong_surfaces, identity, 0.01 * size, 0.1 * size, views)
    with pytest.raises(StageError, match="do not lie on the object mesh|does not fit"):
        verify_fit(fit, size, Conf(), "test")
    # ... and the right mesh passes the same check (the helper can also say yes).
    size = surfaces.object_size
    assert verify_fit(fit_residuals(pts, surfaces, identity, 0.01 * size, 0.1 * size, views), size, Conf(), "t") == []


def card_plane_band(rng, count: int, noise: float, height: float = -1.08, radius: float = 0.8):
    """`count` points scattered uniformly over a disc of `radius` under the unit sphere at
    z = `height` (the plane of scene()'s cards, inside their ring where no card is: the
    sphere is closer to every point than any card, also 0.1 below the plane), with
    Gaussian noise of `noise` in every axis, seen from above: the tracks that COLMAP's
    homography-guided matching made on the default case at 24 photos (fit_residuals)."""
    r, a = radius * np.sqrt(rng.random(count)), rng.uniform(0, 2 * np.pi, count)
    pts = np.stack([r * np.cos(a), r * np.sin(a), np.full(count, height)], axis=1) + rng.normal(0, noise, (count, 3))
    views = np.tile([0.0, 0.0, 1.0], (count, 1))
    return pts, views


def test_points_on_the_context_plane_do_not_refuse_the_right_mesh(tmp_path):
    # Regression (bench stages, default case at 24 photos: "108 object-region points off
    # the object"): a band of sparse points on the card plane's extension under the
    # untextured sphere, 0.08-0.5 below it and off every card, made the right mesh look
    # wrong. They lie on the context's plane, which explains them; the object's own
    # points still decide: a wrong mesh with the same band is refused.
    obj, ctx = scene(tmp_path)
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    size = surfaces.object_size
    rng = np.random.default_rng(21)
    pts, views = sfm_points(surfaces, rng, outliers=0.0)
    # The noise of sfm_points (0.1% of the size), a tenth of the inlier distance: every
    # band point is within it of the plane, none within it of a surface (the sphere's
    # bottom is 0.08 above the plane, 2.3 inlier distances).
    band, band_views = card_plane_band(rng, 120, 0.001 * size)
    pts, views = np.concatenate([pts, band]), np.concatenate([views, band_views])
    identity = Similarity(1.0, np.eye(3), np.zeros(3))
    tau, margin = 0.01 * size, 0.1 * size
    fit = fit_residuals(pts, surfaces, identity, tau, margin, views)
    assert fit.context_plane_points == len(band)
    assert verify_fit(fit, size, Conf(), "test") == [
        f"{len(band)} sparse points near the object lie off every surface on the plane of the context (past its "
        f"faces' edges): matches that fit the context plane's homography, not the object; they were left out of "
        f"the shape check"]
    # The same band lowered 3 inlier distances off the plane (30 noise sigmas; 0.18-0.43
    # from the sphere) is explained by no surface and no plane: it stays in the
    # object's check and counts against the mesh (300 of 420 points on the object).
    lowered = fit_residuals(np.concatenate([pts[:-len(band)], band - [0, 0, 3 * tau]]), surfaces, identity, tau,
                            margin, views)
    assert lowered.context_plane_points == 0
    assert lowered.object_region_points == fit.object_region_points + len(band)
    assert lowered.object_points == fit.object_points == fit.object_region_points
    # A wrong object mesh is refused with the band present, by the sphere's own points.
    wrong = tmp_path / "wrong.ply"
    write_ply(wrong, ellipsoid((1.3, 0.8, 0.7), 3))
    wrong_surfaces = load_surfaces(wrong, (ctx,), samples=20000, seed=0)
    size = wrong_surfaces.object_size
    wrong_fit = fit_residuals(pts, wrong_surfaces, identity, 0.01 * size, 0.1 * size, views)
    with pytest.raises(StageError, match="do not lie on the object mesh"):
        verify_fit(wrong_fit, size, Conf(), "test")


def test_shading_fit_is_the_squared_correlation():
    # Reference: numpy's Pearson correlation; with one predictor and a positive slope the
    # non-negative least-squares R^2 is r^2; a negative slope is clamped to 0.
    rng = np.random.default_rng(13)
    x = rng.normal(size=500)
    y = 2.0 * x + rng.normal(size=500)
    r = np.corrcoef(x, y)[0, 1]
    assert abs(shading_fit(y, x[:, None]) - r * r) < TOL["r2"]
    assert shading_fit(-y, x[:, None]) < TOL["r2"]


def test_edge_offsets_find_a_subpixel_step():
    # Closed form: a vertical step at x = 40.3, box-filtered over each pixel (what a
    # renderer's pixel integral gives) and blurred by sigma = 1 px as register does; the
    # derivative is then symmetric about the edge. Searched from x = 38.5 and 41.8.
    import cv2

    h, w, edge = 20, 80, 40.3
    left = np.arange(w)[None, :].astype(float)
    frac = np.clip(left + 1 - edge, 0, 1)  # covered part of each pixel [j, j+1)
    image = cv2.GaussianBlur(np.repeat(0.2 + 0.6 * frac, h, axis=0).astype(np.float32), (0, 0), 1.0)
    uv = np.array([[38.5, 10.5], [41.8, 5.5]])
    normal = np.array([[1.0, 0.0], [1.0, 0.0]])
    offset, strength = edge_offsets(image, uv, normal, 4.0)
    assert np.abs(uv[:, 0] + offset - edge).max() < TOL["edge_px"]
    assert np.all(strength > 0)


def test_joint_parameter_layout_tiles_the_vector():
    # Reference: the layout written out by hand for 3 cameras, 4 points and 3 intrinsics
    # (poses 0-17, points 18-29, rim biases 30-32, intrinsics 33-35), and every column
    # function against the slice of its block.
    layout = register.ParamLayout(3, 4, 3)
    assert (layout.poses, layout.points, layout.rim, layout.intrinsics) == \
        (slice(0, 18), slice(18, 30), slice(30, 33), slice(33, 36))
    assert layout.size == 36
    columns = np.arange(layout.size)
    cams, pts = np.arange(3), np.arange(4)
    assert np.array_equal(np.stack([layout.pose_column(cams, k) for k in range(6)], axis=1).ravel(),
                          columns[layout.poses])
    assert np.array_equal(np.stack([layout.point_column(pts, k) for k in range(3)], axis=1).ravel(),
                          columns[layout.points])
    assert np.array_equal(layout.rim_column(cams), columns[layout.rim])
    assert [layout.intrinsic_column(i) for i in range(3)] == list(columns[layout.intrinsics])
    held = register.ParamLayout(3, 4)
    assert held.intrinsics == slice(33, 33) and held.size == 33  # held intrinsics: an empty block


def test_outline_weights_drop_an_outline_locked_on_a_texture_edge():
    # Camera 0: twelve outlines whose lines lie within 0.1 px of the pose, and one 1.2 px
    # off (the texture block edge one row inside a card's border); camera 1: every outline
    # about 2 px off, as before its pose has converged; contour samples (-1) in both.
    # Reference: Tukey's biweight in closed form, scale 1.4826 * median |mean offset|.
    rng = np.random.default_rng(21)
    n_edges, per = 100, 20
    means0 = np.r_[rng.uniform(-0.1, 0.1, 12), 1.2]
    means1 = rng.choice([-1, 1], 8) * rng.uniform(1.8, 2.2, 8)
    outline = np.concatenate([np.repeat(np.arange(13), per), np.repeat(n_edges + np.arange(8), per),
                              np.full(30, -1)])
    offset = np.concatenate([np.repeat(means0, per), np.repeat(means1, per), rng.normal(0, 0.5, 30)])
    sqrt_w = rng.uniform(0.5, 1.0, len(outline))
    new, info = outline_weights(outline, offset, sqrt_w, n_edges)
    c = 4.685 * 1.4826 * np.median(np.abs(means0))
    expected0 = np.repeat(np.where(np.abs(means0) < c, (1 - (means0 / c) ** 2) ** 2, 0.0), per)
    assert np.allclose(new[: 13 * per] ** 2, sqrt_w[: 13 * per] ** 2 * expected0, rtol=1e-12)
    assert np.all(new[12 * per: 13 * per] == 0) and np.all(new[: 12 * per] > 0)
    # camera 1's outlines agree with each other's scale: none is singled out
    assert np.all(new[13 * per: 21 * per] > 0.5 * sqrt_w[13 * per: 21 * per])
    assert np.array_equal(new[-30:], sqrt_w[-30:])  # the contour is left alone
    assert info["outlines"] == 21 and info["outlines_rejected"] == 1


def test_mesh_edges_of_a_square():
    # A square of two triangles: four boundary edges (one face) and one shared diagonal.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    e = mesh_edges([(v, np.array([[0, 1, 2], [0, 2, 3]]))])
    boundary = np.isnan(e.n2[:, 0])
    assert boundary.sum() == 4 and (~boundary).sum() == 1
    assert np.allclose(e.n1, [0, 0, 1])


def given_capture(tmp_path: Path, entries: list[str]) -> Path:
    root = tmp_path / "cap"
    (root / "photos").mkdir(parents=True)
    for name in ("a", "b"):
        (root / "photos" / f"{name}.dng").write_bytes(b"")
    write_ply(root / "object.ply", icosphere(1.0, 1))
    cams = [Camera(p, "PINHOLE", 320, 240, [300, 300, 160, 120], np.eye(3).tolist(), [0, 0, 5]) for p in entries]
    save_cameras(root / "poses.json", cams)
    (root / "capture.toml").write_text('[poses]\npath = "poses.json"\n')
    return root


def test_given_poses_are_validated_and_copied(tmp_path):
    cap = load_capture(given_capture(tmp_path, ["photos/b.dng", "photos/a.dng"]))
    result = register.run(Conf(), cap, tmp_path / "out")
    assert result.counts == {"photos": 2, "registered": 2}
    from core.camera import load_cameras

    assert [c.photo for c in load_cameras(tmp_path / "out" / "cameras.json")] == ["photos/a.dng", "photos/b.dng"]


def test_given_poses_missing_a_photo_are_refused(tmp_path):
    cap = load_capture(given_capture(tmp_path, ["photos/a.dng"]))
    with pytest.raises(CaptureError, match="photos/b.dng"):
        register.run(Conf(), cap, tmp_path / "out")


def test_unknown_option_is_refused(tmp_path):
    cap = load_capture(given_capture(tmp_path, ["photos/a.dng", "photos/b.dng"]))
    with pytest.raises(CaptureError, match="pose_refinement"):
        register.run(Conf(pose_refinement="magic"), cap, tmp_path / "out")


def _flat_render(camera: Camera, surfaces, object_id: int, supersample: int = 4) -> np.ndarray:
    """(H, W) float32 image of the scene with flat grey levels (object 1.0, cards 0.55,
    background 0.15), box-filtered over supersample^2 rays per pixel (open3d ray casting),
    then blurred by sigma = 1 px as refine_with_edges blurs the photos."""
    import cv2
    import open3d as o3d

    from core.camera import unproject

    s = supersample
    v, u = np.meshgrid((np.arange(camera.height * s) + 0.5) / s, (np.arange(camera.width * s) + 0.5) / s,
                       indexing="ij")
    d_cam = unproject(camera.model, camera.params, np.stack([u, v], -1).reshape(-1, 2))
    d = d_cam @ camera.rotation
    rays = np.concatenate([np.broadcast_to(camera.centre, d.shape), d], -1).astype(np.float32)
    ids = surfaces.scene.cast_rays(o3d.core.Tensor(rays))["geometry_ids"].numpy().astype(np.int64)
    grey = np.where(ids == object_id, 1.0, np.where(ids == o3d.t.geometry.RaycastingScene.INVALID_ID, 0.15, 0.55))
    grey = grey.reshape(camera.height, s, camera.width, s).mean(axis=(1, 3)).astype(np.float32)
    return cv2.GaussianBlur(grey, (0, 0), 1.0)


def test_joint_adjustment_refines_a_self_calibrated_principal_point(tmp_path):
    # Eight cameras orbit a sphere above asymmetric cards; their photos (flat-shaded ray
    # casts) are made with the principal point 4 px left of and 3 px above the centre, but
    # the adjustment starts from the centre with every camera turned to keep its optical
    # axis on the same pixel (what COLMAP's self-calibration, which holds the principal
    # point at the centre, returns). Reference: the cameras the photos were cast with.
    from scipy.spatial.transform import Rotation

    from fixtures.mitsuba_scene import look_at
    from stages.register import joint_edge_adjustment, read_mesh

    rng = np.random.default_rng(20)
    obj, ctx = tmp_path / "object.ply", tmp_path / "markers.ply"
    write_ply(obj, icosphere(1.0, 4))
    write_ply(ctx, cards_mesh(marker_cards(rng, [0, 40, 110, 165, 250, 300], [0.95] * 6, 1.85, -1.08, texture_px=8)))
    surfaces = load_surfaces(obj, (ctx,), samples=20000, seed=0)
    edges = mesh_edges([read_mesh(obj), read_mesh(ctx)])
    true_params, start_params = [330.0, 156.0, 117.0, 0.0], [330.0, 160.0, 120.0, 0.0]
    turn = Rotation.from_rotvec([3.0 / 330.0, -4.0 / 330.0, 0.0]).as_matrix()
    truth, start, images = [], [], []
    for k in range(8):
        az, el = np.deg2rad(45.0 * k + 10.0), np.deg2rad(20.0 if k % 2 else 40.0)
        R, t = look_at(5.0 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]), [0, 0, -0.2])
        cam = Camera(f"v{k}", "SIMPLE_RADIAL", 320, 240, true_params, R.tolist(), t.tolist())
        truth.append(cam)
        images.append(_flat_render(cam, surfaces, surfaces.object_ids[0]))
        start.append(Camera(f"v{k}", "SIMPLE_RADIAL", 320, 240, start_params, (turn @ R).tolist(), (turn @ t).tolist()))
    # Feature tracks: card points seen by the cameras, at their true pixels + 0.2 px noise.
    on_cards = surfaces.samples[~np.isin(surfaces.closest(surfaces.samples)[2], surfaces.object_ids)]
    tracks = []
    for X in on_cards[rng.choice(len(on_cards), 300, replace=False)]:
        seen = []
        for k, cam in enumerate(truth):
            uv, z = cam.world_to_pixel(X[None])
            if z[0] > 0 and 8 < uv[0, 0] < 312 and 8 < uv[0, 1] < 232:
                seen.append((k, uv[0] + rng.normal(0, 0.2, 2)))
        if len(seen) >= 3:
            tracks.append((X + rng.normal(0, 0.003, 3), np.array([k for k, _ in seen]), np.array([p for _, p in seen])))

    def errors(cams):
        return max(rotation_angle_deg(c.rotation, t.rotation) for c, t in zip(cams, truth))

    fixed, _ = joint_edge_adjustment(start, images, edges, surfaces, tracks, rounds=4, edge_sigma_px=0.5,
                                     feature_sigma_px=1.0)
    refined, info = joint_edge_adjustment(start, images, edges, surfaces, tracks, rounds=8, edge_sigma_px=0.5,
                                          feature_sigma_px=1.0, refine_intrinsics=True)
    # Held at the centre, the principal point's 5 px error stays in the rotations
    # (measured: 0.87 deg at the start, 0.77 deg after the adjustment).
    assert errors(start) > 0.8 and errors(fixed) > 0.3
    # Refined against the meshes' edges it is recovered: the issue's 0.1 deg per photo,
    # and the principal point within 0.5 px (0.09 deg of turn at f = 330 px). Measured:
    # 0.08 px and 0.035 deg (SIMPLE_RADIAL, COLMAP's self-calibration model; PINHOLE's
    # free aspect ratio leaves cy 0.54 px and the rotations 0.13 deg off).
    assert np.abs(np.array(info["intrinsics_after"]) - true_params).max() < 0.5, info["intrinsics_after"]
    assert errors(refined) < 0.1, errors(refined)
    assert all(c.params == info["intrinsics_after"] for c in refined)


def test_edge_restarts_leave_a_wrong_basin():
    # One view's mesh edges fix a turn across the view only weakly: a photo of
    # fixtures/captures/default refined from its truth pose orbited by 0.6 deg about the
    # object's centre can settle a few tenths of a degree off at nearly the RMS offset of
    # the right basin (on the direct-light render, photo v02 in 2 of 12 random draws:
    # 0.46 deg off at 0.243 px where the others converged within 0.06-0.08 deg at
    # 0.224-0.227 px; the case that failed the project's CI). The restarts
    # (+-edge_restart_deg about the image axes, least edge_cost kept) must find the
    # truth's basin. The 0.1 deg bound is the rotation target. Which photo and
    # draw land in a wrong basin depends on the render's noise and the machine's floating
    # point, not that some do: the first one found over the photos is the case.
    import cv2

    from stages import linearize
    from core.linear import read_luminance

    root = Path(__file__).resolve().parents[1] / "fixtures"
    data = root / "captures" / "default"
    if not (data / "capture.toml").is_file():
        pytest.skip("fixture capture default is not generated (make fixtures)")
    capture = load_capture(data)
    truth = json.loads((root / "truth" / "default.json").read_text())
    conf = Conf()
    surfaces = load_surfaces(capture.mesh, capture.context, conf.target_samples, conf.seed)
    edges = mesh_edges([register.read_mesh(capture.mesh)] + [register.read_mesh(p) for p in capture.context])
    centre = 0.5 * (surfaces.object_bounds[0] + surfaces.object_bounds[1])
    with tempfile.TemporaryDirectory() as tmp:
        linearize.run(linearize.Conf(), capture, Path(tmp))
        found = None
        for t in sorted(truth["cameras"], key=lambda c: c["photo"]):
            name = Path(t["photo"]).stem
            lum, _, _ = read_luminance(Path(tmp) / "linear" / f"{name}.exr")
            image = cv2.GaussianBlur(np.nan_to_num(lum).astype(np.float32), (0, 0), 1.0)
            cam = Camera(name, t["model"], t["width"], t["height"], t["params"], t["R"], t["t"], True)
            rng = np.random.default_rng(1)
            for _ in range(12):
                rv = rng.normal(size=3)
                rv[2] *= 0.3
                rv *= np.radians(0.6) / np.linalg.norm(rv)
                start = register.orbit(cam, centre, rv)
                single, _ = register.refine_camera_to_edges(start, image, edges, surfaces, conf.edge_iterations,
                                                            conf.edge_radius_px, conf.edge_fine_px)
                if rotation_angle_deg(single.rotation, cam.rotation) > 0.2:
                    found = (start, image, cam)
                    break
            if found:
                break
    if found is None:
        # On the full-light-transport render no draw (nor any at 1 deg) settles in a wrong
        # basin: the restarts have nothing to undo here. Not a pass: the case is reported.
        pytest.skip("no start of 12 per photo of default settles in a wrong basin: the restarts are not exercised "
                    "on this render")
    start, image, cam = found
    best, info = register.refine_camera_multistart(start, image, edges, surfaces, conf)
    assert info.restarted
    assert rotation_angle_deg(best.rotation, cam.rotation) < 0.1


def test_crowded_edges_are_parallel_steps_side_by_side():
    # A horizontal outline at y = 50 with a parallel one 1.5 px below it (a card seen nearly
    # edge-on), a third 6 px below (clear), and a vertical outline meeting the first at a
    # corner: only the two close parallel lines are crowded, and only where they overlap.
    x = np.arange(10.0, 40.0, 1.5)
    lines = [np.stack([x, np.full_like(x, 50.0)], 1), np.stack([x[x > 25], np.full(np.sum(x > 25), 51.5)], 1),
             np.stack([x, np.full_like(x, 57.5)], 1)]
    horizontal = np.concatenate(lines)
    y = np.arange(50.0, 30.0, -1.5)
    vertical = np.stack([np.full_like(y, 10.0), y], 1)
    uv = np.concatenate([horizontal, vertical])
    tangent = np.concatenate([np.tile([1.0, 0.0], (len(horizontal), 1)), np.tile([0.0, 1.0], (len(vertical), 1))])
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    crowded = register.crowded_edges(uv, tangent, normal, register.EDGE_CLEARANCE_PX)
    first = np.arange(len(x))
    second = len(x) + np.arange(np.sum(x > 25))
    third = len(x) + len(second) + np.arange(len(x))
    assert np.all(crowded[second])
    # The first line is crowded over the second's span (within 3 px of it), clear elsewhere.
    assert np.all(crowded[first[x > 25 + 3]]) and not np.any(crowded[first[x < 25 - 3]])
    assert not np.any(crowded[third])
    assert not np.any(crowded[len(horizontal):])  # the corner's crossing edge does not count


@pytest.mark.parametrize("r2, wins, shading, expected", [
    ([0.23, 0.06], 10, None, 0),         # textured: the view test alone decides
    ([0.23, 0.06], 7, None, None),       # 7 of 10 photos: p 0.17, undecided
    ([0.02, 0.001], 10, None, None),     # consistent but explaining almost nothing: undecided
    ([0.37, 0.01], 12, [0.93, 0.19], 0),  # both tests, agreeing
    ([0.37, 0.01], 12, [0.19, 0.93], None),  # both decisive, disagreeing: refused
])
def test_photometric_decision_rules(monkeypatch, r2, wins, shading, expected):
    from types import SimpleNamespace

    n = 12 if shading is not None else 10
    rss = np.array([[1.0] * n, [2.0] * wins + [0.5] * (n - wins)])
    # Patched where photometric_decision looks them up (stages/register/symmetry.py).
    monkeypatch.setattr(register.symmetry, "view_dependent_choice",
                        lambda *a, **k: register.ViewDependence(r2, rss, 6, 1000, n))
    monkeypatch.setattr(register.symmetry, "photometric_choice", lambda *a, **k: shading)
    textured = "true" if shading is None else "auto"
    capture = SimpleNamespace(conf=SimpleNamespace(material=SimpleNamespace(textured=textured)))
    chosen, evidence = register.photometric_decision([None, None], [0, 1], None, None, capture, Conf())
    assert chosen == expected, evidence
    assert evidence["view_wins"] == wins and evidence["view_photos"] == n


def _ring_cameras(n: int, radius: float, height: float) -> list[Camera]:
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(f"v{k:02d}", "PINHOLE", 320, 240, [300.0, 300.0, 160.0, 120.0],
                           R.tolist(), (-R @ c).tolist()))
    return cams


def test_a_camera_turned_about_the_object_stands_out_of_the_common_move():
    # The refinements move every camera by one similarity (the SfM model's, corrected
    # onto the mesh), over 10 % of the object size here, with 0.2 % of noise each; one camera is
    # also turned 3 deg about the object. Its own move is what centre_outliers flags, and the
    # common one flags nothing.
    rng = np.random.default_rng(5)
    sfm = _ring_cameras(12, 4.0, 1.5)
    size = 2.0
    sim = Similarity(1.02, Rotation.from_rotvec([0.0, 0.0, np.radians(1.0)]).as_matrix(), np.array([0.15, -0.1, 0.05]))
    moved = []
    for k, cam in enumerate(sfm):
        R, t = sim.camera(cam.rotation, cam.translation)
        t = t + rng.normal(scale=0.002 * size, size=3)
        c = Camera(cam.photo, cam.model, cam.width, cam.height, cam.params, R.tolist(), t.tolist())
        moved.append(register.orbit(c, np.zeros(3), np.radians([3.0, 0.0, 0.0])) if k == 3 else c)
    assert register.centre_outliers(moved, sfm, size, Conf()) == [3]
    residual = register.centre_residuals(moved, sfm) / size
    others = np.delete(residual, 3)
    # The noise: 0.2 % per axis, so about 0.35 % in length; the victim about 4.2 m * 0.052 / 2.
    assert others.max() < 0.01 and residual[3] > 0.05, residual
    # The plain moves, by the same rule, would flag cameras that only moved with the others.
    conf = Conf()
    plain = np.array([np.linalg.norm(a.centre - b.centre) for a, b in zip(moved, sfm)]) / size
    limit = max(conf.max_centre_move_ratio * np.median(plain), conf.min_centre_move_fraction)
    assert len(np.flatnonzero((plain > limit) | (plain > conf.max_centre_move_fraction))) > 1, plain


def test_the_photos_see_the_object_only_under_the_right_similarity():
    # Identity: a ring of photos looking at the origin sees the unit sphere there; moved
    # past the photos' field of view, or shrunk about a point off the object so that the
    # cameras stand inside it, it is out of view; a registration that leaves it out of
    # view is refused with what to do.
    truth = random_similarity(3)
    photos = sfm_photos(truth)
    assert photos.object_in_view(truth, np.zeros(3), 1.0) == 1.0
    off = Similarity(truth.scale, truth.R, truth.t + np.array([0.0, 0.0, 20.0]))
    assert photos.object_in_view(off, np.zeros(3), 1.0) == 0.0
    inside = Similarity(0.1 * truth.scale, truth.R, 0.1 * truth.t)
    assert photos.object_in_view(inside, np.zeros(3), 1.0) == 0.0
    fit = register.Fit(distances=np.full(100, 0.001), front=np.ones(100, bool), inlier=np.ones(100, bool),
                       inlier_fraction=0.95, rms=0.001, median=0.001, object_region_points=0,
                       object_inlier_fraction=float("nan"), object_points=0, inside_object_points=0,
                       context_plane_points=0, context_points=100, back_facing_points=0)
    with pytest.raises(StageError, match=r"leaves the object out of 75 % of the photos.*\[poses\]"):
        verify_fit(fit, 2.0, Conf(), "test", object_in_view=0.25)
    assert verify_fit(fit, 2.0, Conf(), "test", object_in_view=1.0) == []


def test_a_singular_edge_system_is_a_failed_fit_not_a_traceback():
    # A photo with no intensity step at all (a lens cap, a blank frame) gives the edge
    # fit's normal equations no rank: the fit reports a failure, which keeps it out of
    # the registration, instead of raising or following the interpolation's rounding.
    fixtures = Path(__file__).resolve().parents[1] / "fixtures"
    capture = load_capture(fixtures / "captures" / "default")
    truth = json.loads((fixtures / "truth" / "default.json").read_text())
    c = truth["cameras"][0]
    camera = Camera(Path(c["photo"]).stem, c["model"], c["width"], c["height"], c["params"], c["R"], c["t"])
    surfaces = load_surfaces(capture.mesh, capture.context, register.Conf().target_samples, 0)
    edges = mesh_edges([register.read_mesh(capture.mesh)] + [register.read_mesh(p) for p in capture.context])
    flat = np.full((c["height"], c["width"]), 0.5, np.float32)
    new, info = register.refine_camera_to_edges(camera, flat, edges, surfaces, 12, 10.0, 1.0)
    assert "singular" in info.failed, info
    assert register.edge_fit_refusal(camera, new, info, 0.5, 0.5, Conf()) == info.failed
