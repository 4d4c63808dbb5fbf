"""fixtures/scenes.py, the generalization suite's scene generator: a seed draws one design,
always the same; the report seeds cover every layout and shape; the objects are closed,
outward meshes. One tiny render (Mitsuba, marked) writes a capture the pipeline reads."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from bench.generalize import REPORT_SEEDS, TUNE_SEEDS
from fixtures import scenes

NORMAL_AGREEMENT = 0.0
"""Vertex normals must point to the same side as the faces around them (dot > this):
a flipped face shows as a negative dot."""


def test_a_seed_draws_the_same_design_every_time():
    for seed in (*TUNE_SEEDS, *REPORT_SEEDS[:3]):
        a, b = scenes.draw_design(seed), scenes.draw_design(seed)
        assert dataclasses.asdict(a) == dataclasses.asdict(b)
        assert a.key() == b.key()


def test_seeds_draw_different_designs_and_the_key_sees_every_field():
    keys = {scenes.draw_design(s).key() for s in (*TUNE_SEEDS, *REPORT_SEEDS)}
    assert len(keys) == len(TUNE_SEEDS) + len(REPORT_SEEDS)
    d = scenes.draw_design(REPORT_SEEDS[0])
    assert dataclasses.replace(d, roughness=d.roughness + 0.01).key() != d.key()
    assert dataclasses.replace(d, render=scenes.RenderSettings(max_depth=7)).key() != d.key()


def test_the_report_seeds_cover_every_layout_and_shape_and_tune_is_separate():
    designs = [scenes.draw_design(s) for s in REPORT_SEEDS]
    assert {d.layout for d in designs} == set(scenes.LAYOUTS)
    assert {d.shape for d in designs} == set(scenes.SHAPES)
    assert not set(TUNE_SEEDS) & set(REPORT_SEEDS)


def test_designs_stay_inside_the_ranges_the_suite_promises():
    for seed in (*TUNE_SEEDS, *REPORT_SEEDS):
        d = scenes.draw_design(seed)
        assert 14 <= len(d.views) <= 24
        assert (d.views[0].height, d.views[0].width) in scenes.RESOLUTIONS
        assert 1 <= len(d.rings_deg) <= 3
        assert max(d.kd) + max(d.ks) <= 1.0  # a blendbsdf's bound (mitsuba_scene.blend_weights)
        assert d.cards
        for view in d.views:  # every camera outside the object, looking at it
            centre = view.centre
            assert np.linalg.norm(centre) > 2.0
            z = np.asarray(view.R)[2]
            assert np.dot(z, -centre / np.linalg.norm(centre)) > 0.95


@pytest.mark.parametrize("shape", scenes.SHAPES)
def test_objects_are_closed_and_face_outward(shape):
    rng = np.random.default_rng(7)
    mesh = scenes.object_mesh(shape, scenes._shape_params(rng, shape))
    v, f = mesh.vertices, mesh.faces
    # Vertices at one position are one vertex (the UV sphere repeats its seam for the texture).
    v, same = np.unique(np.round(v, 9), axis=0, return_inverse=True)
    f = same.reshape(-1)[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]  # the UV sphere's pole slivers
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2), "every edge shared by exactly two faces (closed, manifold)"
    a, b, c = (v[f[:, k]] for k in range(3))
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0, "positive signed volume: outward winding"
    fn = mesh.face_normals()
    for k in range(3):
        assert np.all(np.einsum("ij,ij->i", mesh.normals[mesh.faces[:, k]], fn) > NORMAL_AGREEMENT)


def test_the_bowl_is_concave():
    mesh = scenes.object_mesh("bowl", {"radius": 1.0, "depth": 0.6, "wall": 0.1, "foot": 0.4})
    top = mesh.vertices[:, 2].max()
    # Points on the axis between the inside's bottom and the rim are outside the object:
    # the vertices nearest the axis near the top are the inside's floor, well below the rim.
    near_axis = np.linalg.norm(mesh.vertices[:, :2], axis=1) < 1e-9
    assert np.sort(mesh.vertices[near_axis, 2])[-1] < top - 0.5


@pytest.mark.parametrize("style", scenes.TEXTURES)
def test_card_textures_are_deterministic_and_in_range(style):
    a = scenes.card_texture(style, 11, 128)
    assert a.shape == (128, 128, 3)
    np.testing.assert_array_equal(a, scenes.card_texture(style, 11, 128))
    assert a.min() >= 0.03 and a.max() <= 0.9


@pytest.mark.mitsuba
def test_a_tiny_scene_renders_into_a_capture_the_pipeline_reads(tmp_path):
    pytest.importorskip("mitsuba", reason="Mitsuba 3 is an optional extra (pip install -e '.[fixtures]')")
    from core.capture import load_capture
    from pipeline.score import load_truth

    d = scenes.draw_design(REPORT_SEEDS[0], scenes.RenderSettings(max_depth=5, spp_object=4, spp_background=4))
    small = []
    for v in d.views[:2]:  # two 64 x 48 photos of the same cameras, the focal length scaled with them
        k = 64 / v.width
        small.append(dataclasses.replace(v, width=64, height=48, focal_px=v.focal_px * k, cx=v.cx * k, cy=v.cy * k))
    d = dataclasses.replace(d, views=tuple(small))
    scenes.write_scene(d, tmp_path)
    capture = load_capture(tmp_path / "capture")
    assert len(capture.views) == 2
    truth = load_truth(tmp_path / "truth.json")
    assert len(truth["cameras"]) == 2 and truth["cameras"][0]["width"] == 64
    assert scenes.scene_ready(d, tmp_path)
    assert json.loads((tmp_path / "design.json").read_text())["seed"] == REPORT_SEEDS[0]
