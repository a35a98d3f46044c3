"""Appearance matcher: scores, one-to-one assignment, pairwise-distance consistency."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.config import FusionConfig, MatcherConfig
from prose.stages import correspondence, fusion
from prose.stages.correspondence import appearance
from prose.stages.correspondence.correspondences import consistent_subset
from tests.helpers import box_surface, geometry_from_points, segmentation_from_rows

# (centre, size, colour): distinct objects plus two identical "chairs".
OBJECTS = [
    ((1.0, 1.0, 0.40), (0.9, 0.6, 0.8), (150, 40, 40)),
    ((3.0, 1.0, 0.75), (1.4, 0.8, 0.05), (120, 90, 50)),
    ((4.5, 3.0, 0.90), (0.4, 0.4, 1.8), (40, 60, 160)),
    ((0.8, 3.2, 0.25), (0.5, 0.5, 0.5), (40, 150, 60)),
    ((2.0, 2.5, 0.45), (0.45, 0.45, 0.9), (200, 200, 200)),  # chair A
    ((2.0, 3.6, 0.45), (0.45, 0.45, 0.9), (200, 200, 200)),  # chair B (identical)
]


def consistent(out):
    return [(m.reference_node, m.source_node) for m in out.matches if m.consistent]


IDENTITY = np.eye(4)


def graph(objects, T=IDENTITY):
    pts, cols, labels = [], [], []
    for i, (c, s, rgb) in enumerate(objects):
        p = box_surface(c, s, 0.03)
        pts.append(p)
        cols.append(np.tile(np.array(rgb, np.uint8), (len(p), 1)))
        labels.append(np.full(len(p), i))
    pts = np.concatenate(pts) @ T[:3, :3].T + T[:3, 3]
    up = T[:3, :3] @ [0, 0, 1.0]
    geo = geometry_from_points(pts, 1, np.concatenate(cols), up=up)
    geo.floor_height = float(T[:3, 3] @ up)  # floor z = 0 maps to this height along up
    seg = segmentation_from_rows([np.concatenate(labels)])
    return fusion.run(FusionConfig(), geo, seg).graph


def centroid_index(g, centre, T=IDENTITY):
    target = T[:3, :3] @ np.asarray(centre) + T[:3, 3]
    return min(g.nodes, key=lambda n: np.linalg.norm(n.centroid - target)).id


def random_rigid(seed):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).uniform(-3, 3, 3)
    return T


def test_matches_static_objects_across_frames():
    G = random_rigid(1)  # source world = G * reference world
    ref, src = graph(OBJECTS), graph(OBJECTS, G)
    out = correspondence.run(MatcherConfig(), ref, src)
    sel = consistent(out)
    assert [p for p in out.candidate_pairs[: len(sel)]] == sorted(
        sel, key=lambda p: -next(m.score for m in out.matches if (m.reference_node, m.source_node) == p)
    )
    truth = {centroid_index(ref, c): centroid_index(src, c, G) for c, _, _ in OBJECTS}
    assert len(sel) >= 5
    assert all(truth[r] == s for r, s in sel)
    assert len({r for r, _ in sel}) == len(sel) and len({s for _, s in sel}) == len(sel)  # one-to-one
    assert all(0 <= m.score <= 1 for m in out.matches)


def test_moved_object_is_not_consistent():
    G = random_rigid(2)
    moved = list(OBJECTS)
    c, s, rgb = moved[0]
    moved[0] = ((c[0] + 1.5, c[1] + 0.8, c[2]), s, rgb)  # same look, new place
    ref, src = graph(OBJECTS), graph(moved, G)
    out = correspondence.run(MatcherConfig(), ref, src)
    ref_moved = centroid_index(ref, OBJECTS[0][0])
    assert ref_moved not in [r for r, _ in consistent(out)]
    assert len(consistent(out)) >= 4


def test_removed_object_and_empty_graphs():
    G = random_rigid(3)
    ref, src = graph(OBJECTS), graph(OBJECTS[1:], G)
    out = correspondence.run(MatcherConfig(), ref, src)
    assert centroid_index(ref, OBJECTS[0][0]) not in [r for r, _ in consistent(out)]
    pts = box_surface((1, 1, 1), (1, 1, 1), 0.05)
    nothing = fusion.run(
        FusionConfig(), geometry_from_points(pts, 1), segmentation_from_rows([np.full(len(pts), -1)])
    ).graph
    assert nothing.nodes == [] and nothing.edges == []
    empty = correspondence.run(MatcherConfig(), ref, nothing)
    assert empty.matches == [] and empty.candidate_pairs == []


def test_consistent_subset_drops_the_outlier_pair():
    ref = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [2, 2, 0]], float)
    src = ref + 10.0
    src[3] = [15, 15, 15]  # one pair inconsistent with the others
    keep = consistent_subset(ref, src, np.ones(4), 0.1, 0.0)
    assert keep.tolist() == [True, True, True, False]
    # Swapped twins: two pairs that agree with everything except each other -> the lower score goes.
    keep = consistent_subset(ref[:2], src[:2] + [[0, 0, 0], [1.0, 0, 0]], np.array([0.9, 0.8]), 0.1, 0.0)
    assert keep.tolist() == [True, False]


def pairs_and_flags(out):
    return sorted((m.reference_node, m.source_node, m.consistent) for m in out.matches)


def test_metric_pair_is_matched_at_scale_one_without_search():
    G = random_rigid(1)
    ref, src = graph(OBJECTS), graph(OBJECTS, G)
    out = correspondence.run(MatcherConfig(), ref, src, metric=(True, True))
    assert "scale" not in out.info  # no search ran
    score, rows, cols, ok = appearance._assign(MatcherConfig(), ref, src, appearance.color_similarity(ref, src), 1.0)
    assert np.array_equal(score, appearance.appearance_scores(MatcherConfig(), ref, src))
    assert pairs_and_flags(out) == sorted(
        (ref.nodes[i].id, src.nodes[j].id, bool(k)) for i, j, k in zip(rows, cols, ok)
    )


def test_scaled_copy_of_the_source_gives_the_same_pairs():
    from prose.stages.registration.scale import scale_graph

    G = random_rigid(4)
    ref, src = graph(OBJECTS), graph(OBJECTS, G)
    original = correspondence.run(MatcherConfig(), ref, src)
    assert len(consistent(original)) >= 5
    for s in (0.5, 0.7, 1.6, 2.0):
        scaled = scale_graph(src, s)
        as_metric = correspondence.run(MatcherConfig(), ref, scaled)  # compared as if metric: sizes disagree
        out = correspondence.run(MatcherConfig(), ref, scaled, metric=(True, False))
        assert pairs_and_flags(out) == pairs_and_flags(original), s
        assert out.info["scale"]["relative"] == pytest.approx(1 / s, rel=1e-6)
        assert len(consistent(as_metric)) < len(consistent(original)), s


def test_scale_search_range_is_validated():
    with pytest.raises(ValueError, match="0 < low < high"):
        MatcherConfig(scale_range=(2.0, 0.5))
