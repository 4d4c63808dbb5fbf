"""Stage pose on sparse, wide-baseline captures: the committed fixtures few_views (3 photos
38 and 45 degrees apart) and bracket (6 photos about 60 degrees apart, elevations
alternating 10/25 degrees) cannot be posed from their features, and the refusal must say
why with the numbers (tracks through three photos, the photos that match nothing, COLMAP's
initial-pair test) and what to do. The track counting is checked against an independent
reference (scipy's connected components)."""

import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from core.capture import load_capture
from core.errors import StageError
from stages import linearize, pose
from stages.pose import tracks_in_three_photos

ROOT = Path(__file__).resolve().parents[1] / "fixtures"


def reference_counts(matches: dict, features: int) -> tuple[dict, dict]:
    """Tracks as connected components of a graph over (photo, feature) nodes, by scipy,
    counted per photo pair and triple by brute force over every photo combination."""
    photos = sorted({i for ij in matches for i in ij})
    node = {p: k * features for k, p in enumerate(photos)}
    rows = [node[i] + m[:, 0] for (i, j), m in matches.items()]
    cols = [node[j] + m[:, 1] for (i, j), m in matches.items()]
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    n = len(photos) * features
    _, label = connected_components(coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    used = np.zeros(n, bool)
    used[rows], used[cols] = True, True
    members: dict[int, set] = {}
    for k in np.flatnonzero(used):
        members.setdefault(label[k], set()).add(photos[k // features])
    pairs, triples = {}, {}
    for pair in itertools.combinations(photos, 2):
        c = sum(1 for s in members.values() if len(s) >= 3 and set(pair) <= s)
        if c:
            pairs[pair] = c
    for triple in itertools.combinations(photos, 3):
        c = sum(1 for s in members.values() if set(triple) <= s)
        if c:
            triples[triple] = c
    return pairs, triples


def test_tracks_in_three_photos_match_connected_components():
    rng = np.random.default_rng(0)
    features = 40
    matches = {}
    for i, j in itertools.combinations([1, 2, 3, 4, 5], 2):
        m = rng.choice(features, size=(12, 2))
        matches[(i, j)] = m.astype(np.uint32)
    expect = reference_counts(matches, features)
    # Not a vacuous comparison: the draw has tracks through three photos, and the
    # reference sees photo 1's matches removed (one pair's alone can be bridged by the
    # tracks through the other photos).
    assert sum(expect[1].values()) > 10
    fewer = {ij: m for ij, m in matches.items() if 1 not in ij}
    assert reference_counts(fewer, features) != expect
    assert tracks_in_three_photos(matches) == expect


def test_two_view_tracks_are_not_counted():
    # a-b and c-d share no feature: every track has two photos, none counts.
    chain = {(1, 2): np.array([[0, 0], [1, 1]]), (3, 4): np.array([[0, 0]])}
    assert tracks_in_three_photos(chain) == ({}, {})
    # One feature of photo 2 matched into 1 and 3: one track through (1, 2, 3).
    three = {(1, 2): np.array([[5, 7]]), (2, 3): np.array([[7, 9]])}
    assert tracks_in_three_photos(three) == ({(1, 2): 1, (1, 3): 1, (2, 3): 1}, {(1, 2, 3): 1})


def _pose_error(name: str, tmp_path: Path) -> str:
    data = ROOT / "captures" / name
    if not (data / "capture.toml").is_file():
        pytest.skip(f"fixture capture {name} is not generated (make fixtures)")
    capture = load_capture(data)
    linearize.run(linearize.Conf(), capture, tmp_path)
    with pytest.raises(StageError) as info:
        pose.run(pose.Conf(), capture, tmp_path)
    return str(info.value)


def test_few_views_refusal_names_the_reason(tmp_path):
    # Measured (stage at this commit): 46 verified matches between v00 and v01 only (by
    # the truth cameras, 8 agree on the marker cards, 19 on the background at infinity,
    # the rest are wrong); v02, 45 degrees from v01, matches neither photo.
    text = _pose_error("few_views", tmp_path)
    assert "registered none of 3 photos" in text
    assert "no point is seen in three photos" in text
    assert "v02.png matches no other photo" in text
    assert "passes the mapper's initial-pair test, but too few of its matches are seen in a third photo" in text
    assert "30 degrees between neighbours" in text and "[poses] path" in text


def test_bracket_refusal_names_the_failed_threshold(tmp_path):
    # Measured on the full-transport render: three pairs 120 degrees apart match (v03-v05
    # 64, v01-v03 56, v00-v04 29 verified) and v02 matches none; the best pair's matches lie
    # on the ground plane of the cards, so COLMAP's geometry is a homography whose
    # translation is in units of the plane's distance, and the mapper's forward-motion test
    # (|t_z| < 0.95) compares 1.31 with it; as a unit vector the pair's t_z is 0.73 and the
    # pair would pass, but no point is seen in a third photo either way. Which photos match
    # depends on the render's noise: the message must name the pairs and the photos left.
    text = _pose_error("bracket", tmp_path)
    assert "registered none of 6 photos" in text
    assert "no point is seen in three photos" in text
    pairs = re.findall(r"(v\d\d\.png)-(v\d\d\.png) \d+", text)
    alone = re.search(r"; ((?:v\d\d\.png(?:, )?)+) match(?:es)? no other photo", text)
    assert pairs and alone, text
    # Every photo is either in a named pair or named as matching none.
    named = {p for pair in pairs for p in pair} | set(alone.group(1).split(", "))
    assert named == {f"v0{k}.png" for k in range(6)}, text
    forward = re.search(r"forward motion ([\d.]+) >= 0\.95 .*as a unit vector ([\d.]+)\)", text)
    assert forward, text
    # The test's own numbers: the raw value fails the threshold, the unit one would pass.
    assert float(forward.group(1)) >= 0.95 > float(forward.group(2))
