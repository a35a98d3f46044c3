"""Tests of prose.registration: pure helpers alone, then synthetic round trips (kornia style).

The synthetic scene is a room (floor + three walls, sampled as points) holding box, L-shaped,
chair-like and table-like objects. The source capture samples the same surfaces again (new
points, noise, a cropped part of the room), and is expressed in its own world frame through a
known random rigid ``T_gt`` (``X_ref = T_gt @ X_src``); registration must bring ``T_gt`` back.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from prose.config import RegistrationConfig
from prose.registration import (
    Registration,
    fpfh_features,
    inlier_ratio,
    kabsch,
    kabsch_batch,
    mutual_nearest,
    ransac_rigid,
    register,
    transform_points,
    voxel_downsample,
)
from prose.scene_graph import OBB, Node, SceneGraph

CONF = RegistrationConfig()

# --------------------------------------------------------------------------- synthetic scenes


def random_rigid(rng: np.random.Generator, max_translation: float = 4.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-max_translation, max_translation, 3)
    return T


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RRE degrees, RTE metres) as in method.md's metrics."""
    cos = (np.trace(T_gt[:3, :3].T @ T_est[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def sample_box(rng, lo, hi, density: float) -> np.ndarray:
    """Points uniformly on the surface of the axis-aligned box [lo, hi], ``density`` per m^2."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    out = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        n = rng.poisson(density * size[u] * size[v])
        for side in (lo[axis], hi[axis]):
            p = np.empty((n, 3))
            p[:, axis] = side
            p[:, u] = rng.uniform(lo[u], hi[u], n)
            p[:, v] = rng.uniform(lo[v], hi[v], n)
            out.append(p)
    return np.concatenate(out)


#: Object shapes as unions of boxes (lo, hi) in the object frame, z up, resting on z = 0.
SHAPES = {
    "box": [((-0.30, -0.20, 0.0), (0.30, 0.20, 0.45))],
    "cabinet": [((-0.25, -0.25, 0.0), (0.25, 0.25, 1.10))],
    "l_shape": [((-0.50, -0.20, 0.0), (0.50, 0.20, 0.40)), ((0.10, 0.20, 0.0), (0.50, 0.70, 0.40))],
    "chair": [((-0.22, -0.22, 0.42), (0.22, 0.22, 0.47)), ((-0.22, 0.17, 0.47), (0.22, 0.22, 0.95))]
    + [((x - 0.02, y - 0.02, 0.0), (x + 0.02, y + 0.02, 0.42)) for x in (-0.19, 0.19) for y in (-0.19, 0.19)],
    "table": [((-0.60, -0.40, 0.72), (0.60, 0.40, 0.76))]
    + [((x - 0.03, y - 0.03, 0.0), (x + 0.03, y + 0.03, 0.72)) for x in (-0.55, 0.55) for y in (-0.35, 0.35)],
}


@dataclass
class Placed:
    shape: str
    x: float
    y: float
    yaw: float  # radians about z


ROOM = (6.0, 5.0, 2.5)  # x, y extent and wall height, metres
LAYOUT = [
    Placed("cabinet", 0.5, 4.4, 0.3),
    Placed("table", 3.0, 2.5, 0.4),
    Placed("chair", 2.0, 1.3, 2.5),
    Placed("l_shape", 4.6, 1.0, 1.1),
    Placed("box", 1.0, 2.6, 0.9),
    Placed("chair", 4.4, 3.9, -0.7),
]


def sample_object(rng, placed: Placed, density: float) -> np.ndarray:
    pts = np.concatenate([sample_box(rng, lo, hi, density) for lo, hi in SHAPES[placed.shape]])
    c, s = np.cos(placed.yaw), np.sin(placed.yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pts @ rot.T + [placed.x, placed.y, 0.0]


def sample_room(rng, density: float) -> np.ndarray:
    """Floor and three walls (x = 0, y = 0, x = W) as uniform random points."""
    w, d, h = ROOM
    planes = [((0, 0, 0), (w, d, 0)), ((0, 0, 0), (0, d, h)), ((0, 0, 0), (w, 0, h)), ((w, 0, 0), (w, d, h))]
    out = []
    for lo, hi in planes:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        area = np.prod([s for s in hi - lo if s > 0])
        out.append(rng.uniform(lo, hi, (rng.poisson(density * area), 3)))
    return np.concatenate(out)


def make_graph(objects: dict[int, np.ndarray], structure: np.ndarray) -> tuple[SceneGraph, np.ndarray]:
    """Scene graph whose nodes are ``objects`` (id -> points) and the whole cloud (float32)."""
    nodes = []
    for nid, pts in objects.items():
        c = pts.mean(axis=0) if len(pts) else np.zeros(3)
        ext = np.ptp(pts, axis=0) if len(pts) else np.zeros(3)
        nodes.append(Node(nid, f"obj{nid}", c, OBB(c, np.eye(3), ext), len(pts), [0], 0, float(c[2]), np.full(3, 0.5)))
    ids = list(objects)
    points = np.concatenate([objects[i] for i in ids]).astype(np.float32) if ids else np.zeros((0, 3), np.float32)
    point_node = np.concatenate([np.full(len(objects[i]), i, np.int32) for i in ids]) if ids else np.zeros(0, np.int32)
    graph = SceneGraph(nodes, [], np.array([0.0, 0.0, 1.0]), 0.0, points, np.zeros((len(points), 3), np.uint8), point_node)
    cloud = np.concatenate([structure, points.astype(float)]).astype(np.float32)
    return graph, cloud


@dataclass
class Pair:
    reference: SceneGraph
    source: SceneGraph
    reference_cloud: np.ndarray
    source_cloud: np.ndarray
    T_gt: np.ndarray  # source -> reference


CLOUD_VOXEL = 0.02  # geometry.down_voxel_m
SRC_ID_OFFSET = 100  # source node ids differ from reference ids: registration must use the pairs


def make_pair(
    seed: int,
    layout=LAYOUT,
    moved: dict[int, Placed] | None = None,
    object_density: float = 5000.0,
    room_density: float = 400.0,
    noise: float = 0.003,
    source_crop_x: float = 5.0,
    max_translation: float = 3.0,
) -> Pair:
    """Reference and source captures of the room; node i of the reference is node i + 100 of the
    source. ``moved`` gives new placements (by index in ``layout``) for objects moved between
    captures. The source misses the part of the room beyond ``source_crop_x`` (partial overlap)."""
    rng = np.random.default_rng(seed)
    T_gt = random_rigid(rng, max_translation)
    moved = moved or {}

    def capture(r, where, crop):
        # Dense surface samples with sensor noise, voxelised at the pipeline's 2 cm like the
        # geometry stage's downsampled cloud; the room structure stays sparser (test speed).
        objs = {}
        for i, placed in enumerate(where):
            pts = sample_object(r, placed, object_density)
            pts = pts[pts[:, 0] < crop]
            objs[i + 1] = voxel_downsample(pts + r.normal(0.0, noise, pts.shape), CLOUD_VOXEL)
        room = sample_room(r, room_density)
        room = room[room[:, 0] < crop]
        return objs, room + r.normal(0.0, noise, room.shape)

    ref_objs, ref_room = capture(np.random.default_rng(seed + 1), layout, np.inf)
    src_layout = [moved.get(i, p) for i, p in enumerate(layout)]
    src_objs, src_room = capture(np.random.default_rng(seed + 2), src_layout, source_crop_x)
    T_inv = np.linalg.inv(T_gt)
    src_objs = {i + SRC_ID_OFFSET: transform_points(T_inv, p) for i, p in src_objs.items()}
    reference, reference_cloud = make_graph(ref_objs, ref_room)
    source, source_cloud = make_graph(src_objs, transform_points(T_inv, src_room))
    return Pair(reference, source, reference_cloud, source_cloud, T_gt)


def run(pair: Pair, pairs, conf: RegistrationConfig = CONF) -> Registration:
    return register(pair.reference, pair.source, pair.reference_cloud, pair.source_cloud, pairs, conf)


def correct_pairs(ids) -> list[tuple[int, int]]:
    return [(i, i + SRC_ID_OFFSET) for i in ids]


def add_node(graph: SceneGraph, node_id: int, points: np.ndarray) -> SceneGraph:
    """A copy of ``graph`` with one more node holding ``points``."""
    objects = {n.id: graph.node_points(n.id).astype(float) for n in graph.nodes}
    objects[node_id] = points
    return make_graph(objects, np.zeros((0, 3)))[0]


@pytest.fixture(scope="module")
def room() -> Pair:
    return make_pair(0)


def assert_accurate(T: np.ndarray, T_gt: np.ndarray, rre_deg: float = 2.0, rte_m: float = 0.05) -> None:
    rre, rte = pose_errors(T, T_gt)
    assert rre < rre_deg and rte < rte_m, f"RRE {rre:.3f} deg, RTE {rte:.4f} m"


# --------------------------------------------------------------------------- kabsch


def test_kabsch_recovers_exact_transform():
    rng = np.random.default_rng(1)
    T = random_rigid(rng)
    src = rng.normal(size=(50, 3))
    est = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(est, T, atol=1e-10)


def test_kabsch_planar_points_give_the_rotation_not_its_reflection():
    # Coplanar points fit a rotation and its mirror through the plane equally well; only the
    # det(+1) correction makes the answer the rotation.
    rng = np.random.default_rng(2)
    T = random_rigid(rng)
    src = np.c_[rng.uniform(-1, 1, (30, 2)), np.zeros(30)]
    est = kabsch(src, transform_points(T, src))
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(est, T, atol=1e-9)


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(40, 3))
    mirrored = src * [1.0, 1.0, -1.0]  # the best orthogonal fit is a reflection
    u, _, vt = np.linalg.svd((src - src.mean(0)).T @ (mirrored - mirrored.mean(0)))
    assert np.linalg.det(vt.T @ u.T) < 0  # the unconstrained SVD answer is improper here
    R = kabsch(src, mirrored)[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_kabsch_weights_ignore_zero_weight_points():
    rng = np.random.default_rng(4)
    T = random_rigid(rng)
    src = rng.normal(size=(20, 3))
    dst = transform_points(T, src)
    dst[:5] += rng.normal(0, 1.0, (5, 3))  # corrupted, weight 0
    weights = np.r_[np.zeros(5), np.ones(15)]
    np.testing.assert_allclose(kabsch(src, dst, weights), T, atol=1e-10)
    assert not np.allclose(kabsch(src, dst), T, atol=1e-3)


def test_kabsch_batch_matches_single_fits():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(7, 3, 3))
    dst = rng.normal(size=(7, 3, 3))
    batch = kabsch_batch(src, dst)
    assert batch.shape == (7, 4, 4)
    for n in range(7):
        np.testing.assert_allclose(batch[n], kabsch(src[n], dst[n]), atol=1e-12)


def test_kabsch_rejects_malformed_input():
    with pytest.raises(ValueError, match="same shape"):
        kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="NaN"):
        kabsch(np.full((4, 3), np.nan), np.zeros((4, 3)))


# --------------------------------------------------------------------------- ransac


def ransac_problem(seed: int = 0, n_inliers: int = 80, n_outliers: int = 120):
    """Putative correspondences: 40 % exact-up-to-noise, 60 % random; returns (src, dst, T, truth)."""
    rng = np.random.default_rng(seed)
    T = random_rigid(rng)
    src = rng.uniform(-1.0, 1.0, (n_inliers + n_outliers, 3))
    dst = transform_points(T, src) + rng.normal(0, 0.005, src.shape)
    dst[n_inliers:] = transform_points(T, rng.uniform(-1.0, 1.0, (n_outliers, 3)))
    order = rng.permutation(len(src))
    truth = np.r_[np.ones(n_inliers, bool), np.zeros(n_outliers, bool)]
    return src[order], dst[order], T, truth[order]


def test_ransac_recovers_transform_with_60_percent_outliers():
    src, dst, T, truth = ransac_problem()
    est, mask = ransac_rigid(src, dst, iterations=2000, threshold=0.03, seed=42)
    assert_accurate(est, T, rre_deg=0.15, rte_m=0.004)  # needs the least-squares refit on the inliers
    assert mask[truth].mean() > 0.95  # the true inliers are found ...
    assert mask[~truth].sum() <= 2  # ... and (almost) nothing else


def test_ransac_is_deterministic_and_independent_of_chunking(monkeypatch):
    import prose.registration as registration

    # Pure outliers and few iterations: the answer is whatever the samples make of noise, so it
    # changes with the samples drawn -- and must not change for a fixed seed.
    src, dst, _, _ = ransac_problem(seed=1, n_inliers=0, n_outliers=300)
    first = ransac_rigid(src, dst, 200, 0.2, seed=42)
    second = ransac_rigid(src, dst, 200, 0.2, seed=42)
    assert first[0].tobytes() == second[0].tobytes()
    np.testing.assert_array_equal(first[1], second[1])
    assert ransac_rigid(src, dst, 200, 0.2, seed=43)[0].tobytes() != first[0].tobytes()
    monkeypatch.setattr(registration, "RANSAC_CHUNK_ELEMENTS", 1000)  # tiny chunks, same answer
    assert ransac_rigid(src, dst, 200, 0.2, seed=42)[0].tobytes() == first[0].tobytes()


def test_ransac_is_independent_of_thread_count():
    src, dst, _, _ = ransac_problem(seed=2)
    here = ransac_rigid(src, dst, 3000, 0.03, seed=42)[0].tobytes().hex()
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from test_registration import ransac_problem; from prose.registration import ransac_rigid;"
        "s, d, _, _ = ransac_problem(seed=2); print(ransac_rigid(s, d, 3000, 0.03, seed=42)[0].tobytes().hex())"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(tests_dir), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", code, tests_dir], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == here


def test_ransac_degenerate_input_gives_identity_without_raising():
    T, mask = ransac_rigid(np.zeros((2, 3)), np.ones((2, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (2,) and not mask.any()
    line = np.c_[np.linspace(0, 1, 20), np.zeros((20, 2))]  # collinear: rotation about the line is free
    T, mask = ransac_rigid(line, line + 0.5, 500, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert not mask.any()


# --------------------------------------------------------------------------- features, voting


def test_mutual_nearest_on_hand_made_features():
    a = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [1.1, 0.0]])
    b = np.array([[0.1, 0.0], [9.0, 0.0], [1.2, 0.0], [5.0, 0.0]])
    # a0<->b0, a2<->b1, a3<->b2 are mutual. a1's nearest is b2, whose nearest is a3; b3's
    # nearest is a3 (3.9) whose nearest is b2: both dropped.
    np.testing.assert_array_equal(mutual_nearest(a, b), [[0, 0], [2, 1], [3, 2]])
    assert mutual_nearest(a, np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(ValueError):
        mutual_nearest(a, np.zeros((3, 5)))


def test_inlier_ratio_on_hand_computed_case():
    tree = cKDTree(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    source = np.array([[0.0, 0.0, 0.25], [1.0, 0.0, 0.75], [5.0, 5.0, 5.0], [0.5, 0.0, 0.0]])
    # distances to the reference: 0.25, 0.75, far, 0.5 (boundary, inclusive)
    assert inlier_ratio(np.eye(4), source, tree, 0.5) == 0.5
    shift = np.eye(4)
    shift[:3, 3] = [0.0, 0.0, -0.75]  # now 0.5, 0, far, 0.9014
    assert inlier_ratio(shift, source, tree, 0.5) == 0.5
    assert inlier_ratio(shift, source, tree, 0.4) == 0.25
    assert inlier_ratio(np.eye(4), np.zeros((0, 3)), tree, 0.5) == 0.0


def test_voxel_downsample_averages_each_cell():
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.5, 0.5, 0.5]])
    out = voxel_downsample(pts, 0.1)
    np.testing.assert_allclose(sorted(out.tolist()), [[0.02, 0.02, 0.02], [0.5, 0.5, 0.5]])


def test_fpfh_features_shapes_and_tiny_input():
    pts = sample_box(np.random.default_rng(0), (0, 0, 0), (0.5, 0.4, 0.3), 4000)
    down, feats = fpfh_features(pts, 0.025)
    assert down.ndim == 2 and down.shape[1] == 3 and 100 < len(down) < len(pts)
    assert feats.shape == (len(down), 33) and np.isfinite(feats).all() and (feats.sum(1) > 0).all()
    # A capped subset keeps each point's full-neighbourhood descriptor.
    sub_down, sub_feats = fpfh_features(pts, 0.025, max_points=50, seed=1)
    assert len(sub_down) == 50
    rows = cKDTree(down).query(sub_down)[1]
    np.testing.assert_array_equal(down[rows], sub_down)
    np.testing.assert_allclose(feats[rows], sub_feats)
    down, feats = fpfh_features(pts[:2], 0.025)
    assert down.shape == (0, 3) and feats.shape == (0, 33)


def test_select_winner_prefers_score_then_support():
    from prose.registration import Hypothesis, select_winner

    def hyp(score, support, inliers=10):
        return Hypothesis(1, 2, 20, inliers, score, np.eye(4), n_support=support)

    assert select_winner([hyp(0.5, 1), hyp(0.6, 1)], CONF) == 1
    assert select_winner([hyp(0.5, 1), hyp(0.5, 3), hyp(0.5, 3)], CONF) == 1  # tie -> support, then order
    assert select_winner([hyp(0.9, 5, inliers=2), hyp(0.05, 5)], CONF) is None  # too few inliers / too low


# --------------------------------------------------------------------------- synthetic round trips


def test_correct_pairs_register_accurately_icp_or_refit(room):
    result = run(room, correct_pairs(range(1, 7)))
    assert result.valid and result.method == "pairs" and result.reason is None
    assert result.scale == 1.0 and result.winner in correct_pairs(range(1, 7))
    assert_accurate(result.transform, room.T_gt, rre_deg=0.5, rte_m=0.02)
    assert len(result.supporting_pairs) >= 5
    assert result.icp and not result.refined  # ICP supersedes the correspondence refit
    # Without ICP the refit runs, and never lowers the score.
    no_icp = RegistrationConfig(icp=False)
    refined = run(room, correct_pairs(range(1, 7)), no_icp)
    unrefined = run(room, correct_pairs(range(1, 7)), no_icp.model_copy(update={"refine": False}))
    assert refined.refined and not unrefined.refined
    assert refined.score >= unrefined.score
    assert_accurate(refined.transform, room.T_gt, rre_deg=0.5, rte_m=0.02)


@pytest.mark.parametrize("seed", [0, 1])
def test_one_correct_pair_is_valid_and_accurate(seed):
    pair = make_pair(seed)
    result = run(pair, [(6, 106)])  # the chair: asymmetric, so one instance fixes the pose
    assert result.valid and result.method == "pairs" and result.winner == (6, 106)
    assert_accurate(result.transform, pair.T_gt)


def test_no_pairs_runs_the_full_cloud_fallback(room):
    result = run(room, [])
    assert result.method == "fallback" and result.valid
    assert "no matched pairs" in result.reason and "fallback" in result.reason
    assert result.winner is None and result.hypotheses[-1].reference_node is None
    assert_accurate(result.transform, room.T_gt)


def test_wrong_pair_loses_to_correct_pairs(room):
    wrong = (2, 104)  # the table matched to the L-shaped unit
    result = run(room, [wrong, (3, 103), (6, 106)])
    assert result.valid and result.winner in [(3, 103), (6, 106)]
    scores: dict = {}
    for h in result.hypotheses:  # a pair may make several hypotheses (FPFH, gravity): its best counts
        key = (h.reference_node, h.source_node)
        scores[key] = max(scores.get(key, 0.0), h.score)
    assert scores[wrong] < CONF.min_score < scores[result.winner]
    assert wrong not in result.supporting_pairs
    assert_accurate(result.transform, room.T_gt)


def test_moved_object_pair_does_not_win_against_static_structure():
    moved_to = Placed("l_shape", 2.0, 3.8, 2.6)  # index 3 = node 4: moved and turned
    pair = make_pair(0, moved={3: moved_to})
    result = run(pair, [(4, 104), (3, 103)])
    moved = next(h for h in result.hypotheses if h.reference_node == 4)
    # The moved pair's own alignment is good locally (it overlays the two instances) ...
    local = inlier_ratio(moved.transform, pair.source.node_points(104), cKDTree(pair.reference.node_points(4)), 0.05)
    assert local > 0.5
    # ... but it explains little of the room, so the static chair wins.
    assert result.winner == (3, 103) and moved.score < result.score
    assert (4, 104) not in result.supporting_pairs
    assert_accurate(result.transform, pair.T_gt)


def test_tiny_instance_is_skipped_gracefully(room):
    tiny = np.random.default_rng(0).uniform(0, 0.05, (12, 3)) + [3.0, 2.5, 1.0]
    reference = add_node(room.reference, 50, tiny)
    source = add_node(room.source, 150, transform_points(np.linalg.inv(room.T_gt), tiny))
    result = register(reference, source, room.reference_cloud, room.source_cloud, [(50, 150), (6, 106)], CONF)
    assert result.valid and result.winner == (6, 106)
    assert {p for p, _ in result.skipped} == {(50, 150)} and all("12 points" in why for _, why in result.skipped)
    assert all(h.reference_node != 50 for h in result.hypotheses)
    only_tiny = register(reference, source, room.reference_cloud, room.source_cloud, [(50, 150)], CONF)
    assert only_tiny.method == "fallback" and "made a hypothesis" in only_tiny.reason


def test_wrong_pairs_and_featureless_clouds_are_invalid_with_a_reason():
    rng = np.random.default_rng(7)

    def blobs(offset):  # shapeless random blobs in sparse random clutter
        return {offset + i: rng.uniform(-0.15, 0.15, (300, 3)) + rng.uniform(0, 5, 3) for i in range(1, 4)}

    reference, reference_cloud = make_graph(blobs(0), rng.uniform(0, 5, (3000, 3)))
    source, source_cloud = make_graph(blobs(100), rng.uniform(0, 5, (3000, 3)))
    pairs = [(1, 102), (2, 103), (3, 101)]
    # Default: blobs align with blobs at many poses, all scoring alike -> refused as ambiguous.
    result = register(reference, source, reference_cloud, source_cloud, pairs, CONF)
    assert not result.valid and result.method == "none" and result.winner is None
    np.testing.assert_array_equal(result.transform, np.eye(4))
    assert result.reason.startswith("ambiguous: the best hypothesis") and "does not tell them apart" in result.reason
    assert result.supporting_pairs == []
    # method.md setting: FPFH finds nothing usable, and neither does the full-cloud fallback.
    method = RegistrationConfig(gravity_hypotheses=False, icp=False, vote_on="cloud", min_score=0.08)
    result = register(reference, source, reference_cloud, source_cloud, pairs, method)
    assert not result.valid and result.method == "none"
    assert "full-cloud fallback found no consistent alignment" in result.reason
    assert "best score" in result.reason and result.score < method.min_score


def test_degenerate_input_never_raises(room):
    empty = run(Pair(room.reference, room.source, room.reference_cloud, np.zeros((0, 3), np.float32), room.T_gt), [(6, 106)])
    assert not empty.valid and "source_cloud is empty" in empty.reason
    no_points = SceneGraph(room.source.nodes, [], room.source.up, 0.0)  # nodes listed, no fused points
    result = register(room.reference, no_points, room.reference_cloud, room.source_cloud, [(6, 106)], CONF)
    assert result.method in ("fallback", "none") and "0 points" in result.skipped[0][1]


def test_malformed_input_raises_value_error(room):
    bad = room.source_cloud.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="source_cloud: contains NaN"):
        run(Pair(room.reference, room.source, room.reference_cloud, bad, room.T_gt), [])
    with pytest.raises(ValueError, match=r"reference_cloud: expected an \(N, 3\)"):
        run(Pair(room.reference, room.source, room.reference_cloud[:, :2], room.source_cloud, room.T_gt), [])
    with pytest.raises(ValueError, match="not in the source scene graph"):
        run(room, [(6, 6)])


def test_register_is_deterministic(room):
    first = run(room, [(3, 103), (6, 106)])
    second = run(room, [(3, 103), (6, 106)])
    assert first.transform.tobytes() == second.transform.tobytes()
    assert [h.score for h in first.hypotheses] == [h.score for h in second.hypotheses]


def test_to_json_is_json_safe_and_reports_hypothesis_scores(room):
    result = run(room, [(2, 104), (3, 103), (6, 106)])
    doc = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert doc["method"] == "pairs" and doc["valid"] is True and doc["winner"] == list(result.winner)
    np.testing.assert_allclose(doc["transform"], result.transform)
    assert [h["score"] for h in doc["hypotheses"]] == [h.score for h in result.hypotheses]
    assert {(h["reference_node"], h["source_node"]) for h in doc["hypotheses"]} == {(2, 104), (3, 103), (6, 106)}
    assert doc["supporting_pairs"] == [list(p) for p in result.supporting_pairs]


def test_method_exact_configuration_round_trip(room):
    """method.md §6 as published: FPFH hypotheses only, whole-cloud vote, no ICP."""
    method = RegistrationConfig(gravity_hypotheses=False, icp=False, vote_on="cloud", min_score=0.08)
    result = register(room.reference, room.source, room.reference_cloud, room.source_cloud, [(3, 103), (6, 106)], method)
    assert result.valid and result.method == "pairs" and not result.icp
    assert {h.kind for h in result.hypotheses} == {"fpfh"}
    assert_accurate(result.transform, room.T_gt)


def test_default_adds_gravity_hypotheses_and_icp(room):
    result = run(room, [(3, 103), (6, 106)])
    kinds = [h.kind for h in result.hypotheses]
    assert kinds.count("fpfh") == 2 and 2 <= kinds.count("gravity") <= 2 * CONF.gravity_candidates
    assert result.valid and result.icp
    assert_accurate(result.transform, room.T_gt, rre_deg=1.0, rte_m=0.03)


def test_supporting_pairs_by_overlap_either_way(room):
    from prose.registration import supporting_pairs

    # Cut the reference instance to a corner: its centroid moves, but it still lies on the source one.
    pts = room.reference.node_points(3)
    corner = pts[np.linalg.norm(pts - pts.min(axis=0), axis=1) < 0.35]
    reference = add_node(room.reference, 60, corner)
    src_centre = transform_points(room.T_gt, room.source.node_points(103).astype(np.float64)).mean(axis=0)
    assert np.linalg.norm(corner.mean(axis=0) - src_centre) > CONF.support_distance_m  # overlap decides
    pairs = [(3, 103), (60, 103), (2, 104)]
    assert supporting_pairs(room.T_gt, pairs, reference, room.source, CONF) == [(3, 103), (60, 103)]
    assert supporting_pairs(np.eye(4), pairs, reference, room.source, CONF) == []


def test_all_pairs_wrong_the_fallback_competes_and_wins(room):
    result = run(room, [(2, 104), (4, 102)])  # every matched pair is wrong
    assert result.valid and result.method == "fallback"
    assert "used the full-cloud fallback" in result.reason
    assert_accurate(result.transform, room.T_gt)
