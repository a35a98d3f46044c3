"""Tests of prose.stages.registration.core: pure helpers alone, then synthetic round trips (kornia style).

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
from prose.stages.registration.core import (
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
from prose.stages.scene_graph import OBB, Node, SceneGraph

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
    source_scale: float = 1.0,
) -> Pair:
    """Reference and source captures of the room; node i of the reference is node i + 100 of the
    source. ``moved`` gives new placements (by index in ``layout``) for objects moved between
    captures. The source misses the part of the room beyond ``source_crop_x`` (partial overlap).
    ``source_scale`` s: the source world is s times larger (a non-metric reconstruction), so
    T_gt is a similarity of scale 1 / s."""
    rng = np.random.default_rng(seed)
    T_gt = random_rigid(rng, max_translation)
    T_gt[:3, :3] /= source_scale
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
    import prose.stages.registration.core as registration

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


#: Run in a subprocess: a RANSAC fit, a scaled Umeyama fit and a whole registration, as hex.
_THREADS_SCRIPT = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
from test_registration import ransac_problem, make_pair, correct_pairs, CONF
from prose.stages.registration.core import ransac_rigid, kabsch, register
s, d, _, _ = ransac_problem(seed=2)
w = np.random.default_rng(0).uniform(0.5, 2.0, len(s))
pair = make_pair(0)
reg = register(pair.reference, pair.source, pair.reference_cloud, pair.source_cloud, correct_pairs([3, 6]), CONF)
print(ransac_rigid(s, d, 3000, 0.03, seed=42, confidence=0.999)[0].tobytes().hex())
print(kabsch(s, 1.7 * d, w, with_scale=True).tobytes().hex())
print(reg.transform.tobytes().hex(), repr([h.score for h in reg.hypotheses]))
"""


def test_registration_is_bit_identical_for_1_and_2_threads():
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    outputs = []
    for threads in ("1", "2"):
        env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
        env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(tests_dir), env.get("PYTHONPATH", "")])
        out = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, tests_dir], env=env, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        outputs.append(out.stdout.splitlines())
    assert len(outputs[0]) == 3 and outputs[0] == outputs[1]


def test_ransac_early_exit_keeps_the_answer_and_saves_iterations():
    # 40 % inliers: the adaptive bound at 99.9 % is ~105 samples; the cap is 10 000.
    for seed in range(4):
        src, dst, T, truth = ransac_problem(seed=seed)
        full_info, early_info = {}, {}
        T_full, m_full = ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=1.0, info=full_info)
        T_early, m_early = ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=0.999, info=early_info)
        assert full_info["iterations"] == 10_000
        assert early_info["iterations"] <= 1000  # stopped after the first blocks
        assert_accurate(T_early, T, rre_deg=0.15, rte_m=0.004)
        assert m_early.sum() >= m_full.sum() - 1  # the refit on the inliers lands on the same consensus
        assert mask_agreement(m_early, truth) > 0.95


def mask_agreement(mask: np.ndarray, truth: np.ndarray) -> float:
    return float((mask == truth).mean())


def test_ransac_iterations_needed_matches_the_formula():
    from prose.stages.registration.core import ransac_iterations_needed

    # log(1 - 0.99) / log(1 - 0.5^3) = -4.60517 / -0.133531 = 34.4875
    assert ransac_iterations_needed(0.5, 0.99) == pytest.approx(34.4875, abs=1e-3)
    assert ransac_iterations_needed(0.1, 0.999) == pytest.approx(np.log(0.001) / np.log(1 - 0.001))
    assert ransac_iterations_needed(0.3, 1.0) == float("inf")
    assert ransac_iterations_needed(0.0, 0.99) == float("inf")
    assert ransac_iterations_needed(1.0, 0.99) == 1.0


def test_ransac_low_inlier_ratio_runs_to_the_cap():
    # 3 % inliers: the bound (~2.6e5 samples at 99.9 %) exceeds the cap, so all 10 000 run.
    src, dst, _, _ = ransac_problem(seed=5, n_inliers=6, n_outliers=194)
    info = {}
    ransac_rigid(src, dst, 10_000, 0.03, seed=42, confidence=0.999, info=info)
    assert info["iterations"] == 10_000


def test_umeyama_recovers_a_similarity_and_respects_weights():
    rng = np.random.default_rng(8)
    T = random_rigid(rng)
    S = T.copy()
    S[:3, :3] *= 2.5
    src = rng.normal(size=(40, 3))
    dst = transform_points(S, src)
    np.testing.assert_allclose(kabsch(src, dst, with_scale=True), S, atol=1e-10)
    from prose.stages.registration.core import similarity_scale

    assert similarity_scale(kabsch(src, dst, with_scale=True)) == pytest.approx(2.5, abs=1e-12)
    assert similarity_scale(kabsch(src, dst)) == pytest.approx(1.0, abs=1e-12)  # rigid unless asked
    dst[:6] += rng.normal(0, 1.0, (6, 3))  # corrupted, weight 0
    weights = np.r_[np.zeros(6), np.full(34, 0.7)]
    np.testing.assert_allclose(kabsch(src, dst, weights, with_scale=True), S, atol=1e-10)


def test_one_and_no_correspondences_give_identity():
    T, mask = ransac_rigid(np.zeros((1, 3)), np.ones((1, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (1,) and not mask.any()
    T, mask = ransac_rigid(np.zeros((0, 3)), np.zeros((0, 3)), 100, 0.03, seed=0)
    np.testing.assert_array_equal(T, np.eye(4))
    assert mask.shape == (0,)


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
    from prose.stages.registration.core import Hypothesis, select_winner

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
    from prose.stages.registration.core import supporting_pairs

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


# --------------------------------------------------------------------------- scale (Sim(3))


def similarity_errors(result: Registration, T_gt: np.ndarray) -> tuple[float, float, float]:
    """(RRE degrees, RTE metres, relative scale error) of a similarity result."""
    from prose.eval.metrics import pair_error
    from prose.stages.registration.core import similarity_scale

    err = pair_error(result.transform, T_gt, True, result.scale)
    return err.rre_deg, err.rte_m, abs(result.scale / similarity_scale(T_gt) - 1.0)


@pytest.mark.parametrize("scale", [0.5, 0.75, 1.5, 2.0])
def test_non_metric_source_recovers_scale_and_transform(scale):
    pair = make_pair(0, source_scale=scale)
    pairs = correct_pairs([3, 6, 1]) + [(2, 104)]  # one wrong pair among them
    result = run_metric(pair, pairs, (True, False))
    assert result.valid and result.scale_estimated and result.scale_info["from"] == "pairs"
    rre, rte, scale_err = similarity_errors(result, pair.T_gt)
    assert rre < 0.5 and rte < 0.02 and scale_err < 0.005, (rre, rte, scale_err)
    assert result.to_json()["scale"] == result.scale and result.to_json()["scale_estimated"] is True
    # Every hypothesis is reported for the original (unscaled) source.
    best = max(result.hypotheses, key=lambda h: h.score)
    assert similarity_errors(Registration(best.transform, result.scale, True, None, "pairs", None, 0, [], []), pair.T_gt)[2] < 0.05


def run_metric(pair: Pair, pairs, metric, conf: RegistrationConfig = CONF) -> Registration:
    return register(pair.reference, pair.source, pair.reference_cloud, pair.source_cloud, pairs, conf, metric=metric)


def test_no_pairs_non_metric_scale_from_the_clouds_then_refined():
    pair = make_pair(1, source_scale=2.0)
    result = run_metric(pair, [], (False, True))  # either capture non-metric triggers Sim(3)
    assert result.valid and result.method == "fallback" and result.scale_info["from"] == "clouds"
    assert abs(result.scale_info["initial"] * 2.0 - 1.0) > 0.02  # the cloud spreads are only a rough start ...
    rre, rte, scale_err = similarity_errors(result, pair.T_gt)
    assert result.scale_info["refined"] == "scaled ICP" and scale_err < 0.005 and rre < 0.5 and rte < 0.02  # ... the scaled ICP fixes it


def test_metric_pair_keeps_scale_exactly_one(room):
    result = run_metric(room, correct_pairs([3, 6]), (True, True))
    assert result.valid and result.scale == 1.0 and not result.scale_estimated and result.scale_info == {}
    doc = result.to_json()
    assert doc["scale"] == 1.0 and doc["scale_estimated"] is False
    # 'never' keeps the rigid path even for non-metric flags.
    never = run_metric(room, correct_pairs([3, 6]), (True, False), CONF.model_copy(update={"estimate_scale": "never"}))
    assert never.scale == 1.0 and not never.scale_estimated
    assert never.transform.tobytes() == result.transform.tobytes()


def test_estimate_scale_ignores_wrong_pairs():
    from prose.stages.registration.core import estimate_scale

    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 6, (12, 3))

    def graph(cs, s, offset):
        objs = {offset + i: (rng.uniform(-0.3, 0.3, (60, 3)) * [1.0, 0.6, 1.4] + c) * s for i, c in enumerate(cs)}
        return make_graph(objs, np.zeros((0, 3)))[0]

    reference, source = graph(centres, 1.0, 0), graph(centres, 1.0 / 1.8, 100)
    pairs = [(i, 100 + i) for i in range(8)] + [(8, 109), (9, 110), (10, 111), (11, 108)]  # 4 of 12 wrong
    s, info = estimate_scale(reference, source, pairs, reference.points, source.points)
    assert s == pytest.approx(1.8, rel=0.03) and info["from"] == "pairs" and info["n_agreeing"] >= 28
    only_wrong = estimate_scale(reference, source, [(8, 109)], reference.points, source.points)[1]
    assert only_wrong["n_ratios"] == 3  # one pair: its extents only


# --------------------------------------------------------------------------- degenerate and hard cases


class _FixedDescriptor:
    """A descriptor back-end that keeps only the first ``n`` points (a test double of the protocol)."""

    name = "fixed"

    def __init__(self, n: int):
        self.n = n

    def describe(self, points, voxel, max_points, seed):
        pts = np.asarray(points, np.float64)[: self.n]
        return pts, np.arange(len(pts), dtype=np.float64)[:, None]


@pytest.mark.parametrize("n", [0, 1])
def test_no_or_one_correspondence_skips_the_pair_and_fails_with_a_reason(monkeypatch, room, n):
    from prose.stages.registration import descriptors

    monkeypatch.setattr(descriptors, "build", lambda conf: _FixedDescriptor(n))
    conf = CONF.model_copy(update={"gravity_hypotheses": False})
    result = run(room, [(6, 106)], conf)
    assert result.skipped == [((6, 106), f"{n} mutual FIXED correspondences (< 3)")]
    assert not result.valid and result.method == "none" and np.array_equal(result.transform, np.eye(4))
    assert result.reason == ("none of the 1 matched pairs made a hypothesis (" + result.skipped[0][1] + "); "
                             "full-cloud fallback found no consistent alignment (fewer than 3 consistent correspondences)")


def round_table(rng, centre, radius=0.45, height=0.74, density=5000.0) -> np.ndarray:
    """A round table: a disc top and a central pedestal, symmetric about its vertical axis."""
    n_top = int(density * np.pi * radius**2)
    r, a = radius * np.sqrt(rng.uniform(0, 1, n_top)), rng.uniform(0, 2 * np.pi, n_top)
    top = np.c_[r * np.cos(a), r * np.sin(a), np.full(n_top, height)]
    n_leg = int(density * 2 * np.pi * 0.05 * height)
    a, z = rng.uniform(0, 2 * np.pi, n_leg), rng.uniform(0, height, n_leg)
    leg = np.c_[0.05 * np.cos(a), 0.05 * np.sin(a), z]
    return voxel_downsample(np.concatenate([top, leg]) + centre, CLOUD_VOXEL)


def with_extra_pair(pair: Pair, ref_points: np.ndarray, src_points_ref_frame: np.ndarray, node: int = 70) -> Pair:
    """``pair`` with one more object (node ``node`` / ``node + 100``), also in both clouds."""
    src_points = transform_points(np.linalg.inv(pair.T_gt), src_points_ref_frame)
    reference = add_node(pair.reference, node, ref_points)
    source = add_node(pair.source, node + SRC_ID_OFFSET, src_points)
    return Pair(reference, source, np.concatenate([pair.reference_cloud, ref_points]).astype(np.float32),
                np.concatenate([pair.source_cloud, src_points]).astype(np.float32), pair.T_gt)


def test_symmetric_round_table_never_gives_a_wrong_valid_answer(room):
    rng = np.random.default_rng(11)
    centre = np.array([1.5, 3.6, 0.0])
    pair = with_extra_pair(room, round_table(rng, centre), round_table(rng, centre))
    alone = run(pair, [(70, 170)])
    # The table fits at every yaw; only the room can fix it. Valid means right.
    if alone.valid:
        assert_accurate(alone.transform, pair.T_gt)
    else:
        assert alone.reason
    with_chair = run(pair, [(70, 170), (6, 106)])
    assert with_chair.valid
    assert_accurate(with_chair.transform, pair.T_gt)


def test_planar_instance_pairs_do_not_mislead(room):
    rng = np.random.default_rng(12)

    def panel():  # a flat 1.2 x 0.8 m board leaning in front of the wall x = 0: planar only
        u, v = rng.uniform(0, 1.2, 4000), rng.uniform(0.2, 1.0, 4000)
        return voxel_downsample(np.c_[np.full(4000, 0.08), u + 1.0, v] + rng.normal(0, 0.002, (4000, 3)), CLOUD_VOXEL)

    pair = with_extra_pair(room, panel(), panel())
    result = run(pair, [(70, 170), (3, 103)])
    assert result.valid
    assert_accurate(result.transform, pair.T_gt)
    alone = run(pair, [(70, 170)])  # a plane leaves 3 of 6 DOF free: right or refused, never wrong
    if alone.valid:
        assert_accurate(alone.transform, pair.T_gt)


def test_small_instances_under_50_points_do_not_break_registration(room):
    rng = np.random.default_rng(13)
    lamp = voxel_downsample(sample_box(rng, (2.4, 0.6, 0.0), (2.52, 0.72, 0.3), 250), CLOUD_VOXEL)
    assert CONF.min_instance_points <= len(lamp) < 50
    pair = with_extra_pair(room, lamp, voxel_downsample(sample_box(rng, (2.4, 0.6, 0.0), (2.52, 0.72, 0.3), 250), CLOUD_VOXEL))
    result = run(pair, [(70, 170), (6, 106)])
    assert result.valid and result.winner == (6, 106)
    assert_accurate(result.transform, pair.T_gt)
