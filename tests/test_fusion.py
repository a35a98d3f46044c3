"""Fusion (method.md §4) on constructed label maps: vote, absorption, merge, nodes and edges."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prose.config import FusionConfig
from prose.stages import fusion
from prose.stages.fusion import knn_edges, near_duplicates, pca_obb, voxel_majority
from tests.helpers import box_surface, geometry_from_points, segmentation_from_rows

CONF = FusionConfig()


def patch(x0=0.0, x1=1.0, z=0.505) -> np.ndarray:
    """A flat 1 cm lattice patch; x = 0.005 + 0.01 i, so every 5 cm voxel holds 5 x 5 points."""
    xs = np.arange(0.005 + x0, x1, 0.01)
    ys = np.arange(0.005, 0.2, 0.01)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1).astype(np.float32)


def two_objects():
    """Object A: the patch (2000 points); object B: a box 2 m away (ids are point ranges)."""
    a = patch()
    b = box_surface((3.0, 0.1, 0.5), (0.3, 0.3, 0.3))
    return np.concatenate([a, b]), np.arange(len(a)), np.arange(len(a), len(a) + len(b))


def rows_for(n_points, assignments):
    """A label row: assignments is [(point indices, label)], everything else -1."""
    row = np.full(n_points, -1, np.int32)
    for idx, lab in assignments:
        row[idx] = lab
    return row


def run(points, rows):
    return fusion.run(CONF, geometry_from_points(points, len(rows)), segmentation_from_rows(rows))


def test_vote_stitches_an_identity_switch():
    pts, a, b = two_objects()
    # Frame 0 calls A "0", frame 1 calls it "1" (a tracker identity switch); B is "2" in both.
    out = run(pts, [rows_for(len(pts), [(a, 0), (b, 2)]), rows_for(len(pts), [(a, 1), (b, 2)])])
    assert len(out.graph.nodes) == 2
    node_a = out.graph.nodes[0]  # the largest node gets id 0
    assert node_a.n_points == len(a)
    assert out.provenance[node_a.id] == [0, 1]
    assert out.stats["absorbed"] == 1 and out.stats["raw_instances"] == 3
    assert set(np.unique(out.label_maps[:, 0, a])) == {node_a.id}


@pytest.mark.parametrize("id0_from, absorbed", [(0.2, True), (0.25, True), (0.3, False)])
def test_absorption_threshold_is_half(id0_from, absorbed):
    """Instance 1 spans x < 0.5; instance 0 spans x >= id0_from and wins the shared voxels (tie
    -> smaller id). Instance 1 loses (0.5 - id0_from) / 0.5 of its points: 60 %, 50 %, 40 %."""
    pts = patch()
    x = pts[:, 0]
    rows = [
        rows_for(len(pts), [(np.flatnonzero(x >= id0_from), 0)]),
        rows_for(len(pts), [(np.flatnonzero(x < 0.5), 1)]),
    ]
    out = run(pts, rows)
    assert (len(out.graph.nodes) == 1) == absorbed
    assert out.stats["absorbed"] == (1 if absorbed else 0)
    if not absorbed:  # 40 % overlap: containment 0.4 < 0.6, so no near-duplicate merge either
        assert out.stats["merged"] == 0
        # instance 1 keeps x < 0.3 (600 points), instance 0 everything from 0.3 (1400 points)
        assert sorted(n.n_points for n in out.graph.nodes) == [600, 1400]


def test_near_duplicate_part_is_merged():
    """Instance 1 re-detects the left 40 % of A in three frames, so it wins those voxels; neither
    instance loses half of its points (no absorption) but 1 is contained in 0 at distance 0."""
    pts = patch()
    left = np.flatnonzero(pts[:, 0] < 0.4)
    rows = [rows_for(len(pts), [(np.arange(len(pts)), 0)])] + [rows_for(len(pts), [(left, 1)])] * 3
    out = run(pts, rows)
    assert out.stats["absorbed"] == 0
    assert out.stats["merged"] == 1
    assert len(out.graph.nodes) == 1 and out.graph.nodes[0].n_points == len(pts)


def _dup_inputs(offset_z):
    """Two instances on two parallel patches offset_z apart inside the same 5 cm voxel layer."""
    p0, p1 = patch(z=0.501), patch(z=0.501 + offset_z)
    pts = np.concatenate([p0, p1])
    from prose.stages.voxels import voxel_keys

    vox = np.unique(voxel_keys(pts, 0.05), return_inverse=True)[1]
    label = np.repeat([0, 1], len(p0))
    return vox, label, np.arange(len(pts)), pts


def test_near_duplicates_chamfer_gate():
    assert near_duplicates(*_dup_inputs(0.02), CONF) == [(0, 1)]  # 2 cm apart: same object
    assert near_duplicates(*_dup_inputs(0.045), CONF) == []  # 4.5 cm apart: Chamfer > 3 cm


def test_near_duplicates_containment_gate():
    pts = patch()
    from prose.stages.voxels import voxel_keys

    vox = np.unique(voxel_keys(pts, 0.05), return_inverse=True)[1]
    x = pts[:, 0]
    for x_split, expected in ((0.45, []), (0.1, [(0, 1)])):
        # Instance 0 spans x < 0.6, instance 1 x >= x_split: containment 0.27, then 0.83.
        sel0, sel1 = np.flatnonzero(x < 0.6), np.flatnonzero(x >= x_split)
        label = np.concatenate([np.zeros(sel0.size, int), np.ones(sel1.size, int)])
        point = np.concatenate([sel0, sel1])
        shared = (0.6 - x_split) / min(0.6, 1.0 - x_split)  # containment on 5 cm voxels
        assert (shared >= 0.6) == bool(expected)
        assert near_duplicates(vox[point], label, point, pts, CONF) == expected


def test_voxel_majority_weighted_with_ties_to_smaller_id():
    vox = np.array([0, 0, 0, 1, 1, 2])
    label = np.array([3, 1, 2, 5, 4, 7])
    weight = np.array([2, 2, 1, 1, 3, 1])
    assert voxel_majority(vox, label, weight).tolist() == [1, 4, 7]


def test_nodes_frames_best_frame_and_labels():
    pts, a, b = two_objects()
    half_b = b[: len(b) // 2]
    rows = [
        rows_for(len(pts), [(a, 0), (half_b, 1)]),
        rows_for(len(pts), [(a, 0), (b, 1)]),
        rows_for(len(pts), [(a, 0)]),
    ]
    seg = segmentation_from_rows(rows, {0: "table", 1: "box"})
    out = fusion.run(CONF, geometry_from_points(pts, 3), seg)
    by_label = {n.label: n for n in out.graph.nodes}
    assert set(by_label) == {"table", "box"}
    box = by_label["box"]
    assert box.frames == [0, 1] and box.best_frame == 1
    assert by_label["table"].frames == [0, 1, 2]
    np.testing.assert_allclose(box.centroid, [3.0, 0.1, 0.5], atol=0.01)
    np.testing.assert_allclose(box.height, 0.5, atol=0.01)
    np.testing.assert_allclose(np.sort(box.obb.extent), [0.3, 0.3, 0.3], atol=0.03)
    assert out.graph.edges == []  # 2.5 m apart: beyond the 1 m edge radius


def test_small_fused_instances_are_dropped():
    pts, a, b = two_objects()
    few = b[:5]
    out = run(pts, [rows_for(len(pts), [(a, 0), (few, 1)])])
    assert [n.n_points for n in out.graph.nodes] == [len(a)]
    assert (out.label_maps[0, 0, few] == -1).all()


def test_label_maps_must_match_geometry():
    pts, a, _ = two_objects()
    seg = segmentation_from_rows([rows_for(len(pts), [(a, 0)])])
    with pytest.raises(ValueError, match=r"label maps \(1, 1, 3536\) match neither the frames \(2, 1, 3536\)"):
        fusion.run(CONF, geometry_from_points(pts, 2), seg)


def test_pca_obb_recovers_a_rotated_box():
    rot = Rotation.from_euler("zyx", [30, 10, -20], degrees=True).as_matrix()
    pts = box_surface((0, 0, 0), (1.0, 0.5, 0.2), spacing=0.01) @ rot.T + [1, 2, 3]
    obb = pca_obb(pts.astype(np.float64))
    np.testing.assert_allclose(obb.extent, [1.0, 0.5, 0.2], atol=0.01)
    np.testing.assert_allclose(obb.center, [1, 2, 3], atol=0.01)
    np.testing.assert_allclose(np.abs(obb.rotation.T @ rot), np.eye(3), atol=0.01)
    assert np.linalg.det(obb.rotation) == pytest.approx(1.0)


def test_knn_edges_k_radius_and_relations():
    line = np.array([[0, 0, 0], [0.3, 0, 0], [0.6, 0, 0], [0.9, 0, 0], [1.2, 0, 0]], float)
    edges = knn_edges(line, np.array([0, 0, 1.0]), k=2, radius=1.0)
    assert [(e.source, e.target) for e in edges] == [(0, 1), (0, 2), (1, 2), (2, 3), (2, 4), (3, 4)]
    assert all(e.relation == "near" for e in edges)
    stack = np.array([[0, 0, 0], [0.1, 0, 0.8], [5, 5, 5]], float)
    edges = knn_edges(stack, np.array([0, 0, 1.0]), k=5, radius=1.0)
    assert [(e.source, e.target, e.relation) for e in edges] == [(0, 1, "below")]
    assert edges[0].distance == pytest.approx(np.hypot(0.1, 0.8))
    # Gravity is whatever the capture says: the same stack with up = -z flips the relation.
    assert knn_edges(stack, np.array([0, 0, -1.0]), 5, 1.0)[0].relation == "above"


def test_sparse_segmenter_ids():
    """Shipped masks can use any ids: fusion works on dense ids (no per-id arrays sized by the
    largest id) and reports the originals."""
    pts, a, b = two_objects()
    big = [2_000_000_000, 1_500_000_007]
    rows = [rows_for(len(pts), [(a, big[0]), (b, big[1])])]
    seg = segmentation_from_rows(rows, {big[0]: "sofa", big[1]: "lamp"})
    seg.scores[big[1]] = 0.5
    out = fusion.run(CONF, geometry_from_points(pts, 1), seg)
    by_label = {n.label: n for n in out.graph.nodes}
    assert set(by_label) == {"sofa", "lamp"}
    assert out.provenance[by_label["sofa"].id] == [big[0]]
    assert by_label["lamp"].score == pytest.approx(0.5)
