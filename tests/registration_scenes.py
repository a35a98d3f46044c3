"""Synthetic registration problems shared by the tests of ``prose.stages.registration`` (kornia style).

The synthetic scene is a room (floor + three walls, sampled as points) holding box, L-shaped,
chair-like and table-like objects. The source capture samples the same surfaces again (new
points, noise, a cropped part of the room), and is expressed in its own world frame through a
known random rigid ``T_gt`` (``X_ref = T_gt @ X_src``); registration must bring ``T_gt`` back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from prose.config import RegistrationConfig
from prose.eval.metrics import pair_error
from prose.stages.registration.register import register
from prose.stages.registration.result import Registration
from prose.stages.registration.scoring import voxel_downsample
from prose.stages.scene_graph import OBB, Node, SceneGraph
from prose.transforms import similarity_scale, transform_points

CONF = RegistrationConfig()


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
    graph = SceneGraph(
        nodes, [], np.array([0.0, 0.0, 1.0]), 0.0, points, np.zeros((len(points), 3), np.uint8), point_node
    )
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


def run_metric(pair: Pair, pairs, metric, conf: RegistrationConfig = CONF) -> Registration:
    return register(pair.reference, pair.source, pair.reference_cloud, pair.source_cloud, pairs, conf, metric=metric)


def correct_pairs(ids) -> list[tuple[int, int]]:
    return [(i, i + SRC_ID_OFFSET) for i in ids]


def add_node(graph: SceneGraph, node_id: int, points: np.ndarray) -> SceneGraph:
    """A copy of ``graph`` with one more node holding ``points``."""
    objects = {n.id: graph.node_points(n.id).astype(float) for n in graph.nodes}
    objects[node_id] = points
    return make_graph(objects, np.zeros((0, 3)))[0]


def assert_accurate(T: np.ndarray, T_gt: np.ndarray, rre_deg: float = 2.0, rte_m: float = 0.05) -> None:
    rre, rte = pose_errors(T, T_gt)
    assert rre < rre_deg and rte < rte_m, f"RRE {rre:.3f} deg, RTE {rte:.4f} m"


def similarity_errors(result: Registration, T_gt: np.ndarray) -> tuple[float, float, float]:
    """(RRE degrees, RTE metres, relative scale error) of a similarity result."""
    err = pair_error(result.transform, T_gt, True, result.scale)
    return err.rre_deg, err.rte_m, abs(result.scale / similarity_scale(T_gt) - 1.0)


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
    return Pair(
        reference,
        source,
        np.concatenate([pair.reference_cloud, ref_points]).astype(np.float32),
        np.concatenate([pair.source_cloud, src_points]).astype(np.float32),
        pair.T_gt,
    )
