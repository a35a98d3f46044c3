"""``prose bench-registration``: time registration alone on a reproducible large pair.

The issue's speed target is one pair with up to 40 matched instances and clouds of 2 x 300 k
points before downsampling, registered in under 3 s. :func:`build_case` makes such a pair
without rendering: a furnished room (floor, four walls, ``n_objects`` pieces of box-built
furniture) sampled as surface points twice (independent samples and noise), the source
cropped to a partial view, a few objects moved, a few pairs wrong, and the source expressed in
its own random frame (optionally scaled, for the non-metric path). Both clouds are
downsampled at the geometry stage's 2 cm, as the pipeline hands them to registration.

``prose bench-registration`` registers the case ``--repeat`` times and prints the wall time of
every phase (min and median: the machine may be shared), the total, the process CPU time (a
steadier figure on a loaded machine), and the pose and scale error against the truth.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from prose.config import load_config
from prose.eval.metrics import pair_error
from prose.stages.fusion import pca_obb
from prose.stages.geometry import voxel_centroids
from prose.stages.registration.register import register
from prose.stages.registration.result import Registration
from prose.stages.scene_graph import Node, SceneGraph

#: Furniture as unions of boxes (lo, hi) in the object frame, z up, resting on z = 0.
SHAPES = {
    "box": [((-0.30, -0.20, 0.0), (0.30, 0.20, 0.45))],
    "cabinet": [((-0.25, -0.25, 0.0), (0.25, 0.25, 1.10))],
    "shelf": [((-0.45, -0.15, 0.0), (0.45, 0.15, 1.60)), ((-0.45, -0.30, 0.0), (0.45, -0.15, 0.40))],
    "l_shape": [((-0.50, -0.20, 0.0), (0.50, 0.20, 0.40)), ((0.10, 0.20, 0.0), (0.50, 0.70, 0.40))],
    "chair": [((-0.22, -0.22, 0.42), (0.22, 0.22, 0.47)), ((-0.22, 0.17, 0.47), (0.22, 0.22, 0.95))]
    + [((x - 0.02, y - 0.02, 0.0), (x + 0.02, y + 0.02, 0.42)) for x in (-0.19, 0.19) for y in (-0.19, 0.19)],
    "table": [((-0.60, -0.40, 0.72), (0.60, 0.40, 0.76))]
    + [((x - 0.03, y - 0.03, 0.0), (x + 0.03, y + 0.03, 0.72)) for x in (-0.55, 0.55) for y in (-0.35, 0.35)],
}

ROOM_M = (10.0, 8.0, 2.6)  # x, y extent and wall height
DOWN_VOXEL_M = 0.02  # geometry.down_voxel_m
NOISE_M = 0.003


@dataclass
class Case:
    """A registration problem with its truth. T_gt (4, 4) maps source points into the reference
    frame (a similarity of scale 1 / ``scale`` when the source is scaled)."""

    reference: SceneGraph
    source: SceneGraph
    reference_cloud: np.ndarray
    source_cloud: np.ndarray
    pairs: list[tuple[int, int]]
    T_gt: np.ndarray
    n_raw_points: tuple[int, int]


def _box_surface(rng: np.random.Generator, lo, hi, n: int) -> np.ndarray:
    """``n`` points uniformly on the surface of the axis-aligned box [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face = rng.choice(6, n, p=np.repeat(areas, 2) / (2 * areas.sum()))
    p = rng.uniform(lo, hi, (n, 3))
    axis, side = face // 2, face % 2
    p[np.arange(n), axis] = np.where(side == 0, lo[axis], hi[axis])
    return p


def _area(boxes) -> float:
    s = np.array([np.subtract(hi, lo) for lo, hi in boxes])
    return float((2 * (s[:, 0] * s[:, 1] + s[:, 1] * s[:, 2] + s[:, 0] * s[:, 2])).sum())


def _layout(rng: np.random.Generator, n_objects: int) -> list[tuple[str, float, float, float, float]]:
    """(shape, x, y, yaw, size factor) on a jittered grid that keeps pieces apart."""
    cols = int(np.ceil(np.sqrt(n_objects * ROOM_M[0] / ROOM_M[1])))
    rows = int(np.ceil(n_objects / cols))
    cells = rng.permutation(rows * cols)[:n_objects]
    dx, dy = (ROOM_M[0] - 1.0) / cols, (ROOM_M[1] - 1.0) / rows
    names = sorted(SHAPES)
    out = []
    for c in cells:
        x = 0.5 + (c % cols + 0.5) * dx + rng.uniform(-0.1, 0.1) * dx
        y = 0.5 + (c // cols + 0.5) * dy + rng.uniform(-0.1, 0.1) * dy
        out.append((names[rng.integers(len(names))], x, y, rng.uniform(0, 2 * np.pi), rng.uniform(0.8, 1.2)))
    return out


def _sample_capture(rng: np.random.Generator, layout, n_points: int, crop_x: float):
    """Object point sets (id -> (n, 3)) and structure points of one capture, reference world."""
    w, d, h = ROOM_M
    walls = [
        ((0, 0, 0), (w, d, 0)),
        ((0, 0, 0), (0, d, h)),
        ((0, 0, 0), (w, 0, h)),
        ((w, 0, 0), (w, d, h)),
        ((0, d, 0), (w, d, h)),
    ]
    wall_area = [np.prod([s for s in np.subtract(hi, lo) if s > 0]) for lo, hi in walls]
    obj_area = [_area(SHAPES[s]) * f * f for s, *_, f in layout]
    density = n_points / (sum(wall_area) + sum(obj_area))
    objects = {}
    for i, (shape, x, y, yaw, f) in enumerate(layout):
        boxes = SHAPES[shape]
        pts = np.concatenate(
            [
                _box_surface(
                    rng, np.multiply(lo, f), np.multiply(hi, f), rng.poisson(density * _area([(lo, hi)]) * f * f)
                )
                for lo, hi in boxes
            ]
        )
        c, s = np.cos(yaw), np.sin(yaw)
        pts = pts @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) + [x, y, 0.0]
        objects[i + 1] = pts[pts[:, 0] < crop_x] + rng.normal(0, NOISE_M, (int((pts[:, 0] < crop_x).sum()), 3))
    structure = np.concatenate(
        [rng.uniform(lo, hi, (rng.poisson(density * a), 3)) for (lo, hi), a in zip(walls, wall_area)]
    )
    structure = structure[structure[:, 0] < crop_x]
    return objects, structure + rng.normal(0, NOISE_M, structure.shape)


def _graph(objects: dict[int, np.ndarray], structure: np.ndarray, T: np.ndarray, up: np.ndarray):
    """Scene graph (nodes = objects, points at 2 cm) and the whole downsampled cloud, mapped by T."""

    def apply(p):
        return p @ T[:3, :3].T + T[:3, 3]

    down = {
        i: voxel_centroids(apply(p), DOWN_VOXEL_M * np.cbrt(abs(np.linalg.det(T[:3, :3]))))
        for i, p in objects.items()
        if len(p)
    }
    nodes, pts, owner = [], [], []
    for i, p in down.items():
        if len(p) < 3:
            continue
        c = p.mean(axis=0)
        nodes.append(Node(i, f"object {i}", c, pca_obb(p), len(p), [0], 0, float(c @ up), np.full(3, 0.5)))
        pts.append(p)
        owner.append(np.full(len(p), i, np.int32))
    points = np.concatenate(pts).astype(np.float32)
    graph = SceneGraph(nodes, [], up, 0.0, points, np.full((len(points), 3), 128, np.uint8), np.concatenate(owner))
    scale = np.cbrt(abs(np.linalg.det(T[:3, :3])))
    cloud = np.concatenate([voxel_centroids(apply(structure), DOWN_VOXEL_M * scale), points]).astype(np.float32)
    return graph, cloud


def build_case(
    seed: int = 0,
    n_objects: int = 40,
    n_points: int = 300_000,
    scale: float = 1.0,
    n_moved: int = 2,
    n_wrong: int = 4,
    crop: float = 0.8,
) -> Case:
    """The benchmark pair for ``seed`` (module docstring). ``scale`` s: source world = s x
    (rigid image of the reference world), so T_gt has scale 1 / s. ``crop``: the source sees
    the part of the room with x < crop * width. Pairs: every object both captures kept, with
    ``n_wrong`` of them assigned to the wrong source object (a cyclic swap)."""
    rng = np.random.default_rng(seed)
    layout = _layout(rng, n_objects)
    moved = list(rng.choice(n_objects, n_moved, replace=False)) if n_moved else []
    src_layout = list(layout)
    for i in moved:
        shape, x, y, yaw, f = layout[i]
        src_layout[i] = (shape, float(np.clip(x + rng.choice([-1, 1]) * 0.8, 0.5, ROOM_M[0] - 0.5)), y, yaw + 1.2, f)
    G = np.eye(4)  # reference world -> source world, before scaling
    G[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    G[:3, 3] = rng.uniform(-3, 3, 3)
    S = np.diag([scale, scale, scale, 1.0]) @ G
    ref_objs, ref_struct = _sample_capture(np.random.default_rng(seed + 1), layout, n_points, np.inf)
    src_objs, src_struct = _sample_capture(np.random.default_rng(seed + 2), src_layout, n_points, crop * ROOM_M[0])
    up = np.array([0.0, 0.0, 1.0])
    reference, ref_cloud = _graph(ref_objs, ref_struct, np.eye(4), up)
    source, src_cloud = _graph(src_objs, src_struct, S, G[:3, :3] @ up)
    src_ids = {n.id for n in source.nodes}
    common = [n.id for n in reference.nodes if n.id in src_ids][:40]
    targets = list(common)
    wrong = common[: min(n_wrong, len(common))]
    for k in range(len(wrong)):  # cyclic swap among the first n_wrong
        targets[k] = wrong[(k + 1) % len(wrong)]
    pairs = [(a, b) for a, b in zip(common, targets)]
    n_raw = (
        sum(len(p) for p in ref_objs.values()) + len(ref_struct),
        sum(len(p) for p in src_objs.values()) + len(src_struct),
    )
    return Case(reference, source, ref_cloud, src_cloud, pairs, np.linalg.inv(S), n_raw)


def time_registration(case: Case, conf, repeat: int) -> tuple[list[dict], Registration]:
    """Register ``case`` ``repeat`` times; per-run phase timings (s) and the last result."""
    metric = (True, bool(np.isclose(np.linalg.det(case.T_gt[:3, :3]), 1.0)))
    runs, result = [], None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        result = register(
            case.reference, case.source, case.reference_cloud, case.source_cloud, case.pairs, conf, metric=metric
        )
        runs.append(
            {**result.timings_s, "total": time.perf_counter() - t0, "total CPU (all threads)": time.process_time() - c0}
        )
    if result is None:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    return runs, result


def run_bench_registration(args: argparse.Namespace) -> int:
    conf = load_config(args.config, args.preset).registration
    t0 = time.perf_counter()
    case = build_case(args.seed, args.objects, args.points, args.scale)
    print(
        f"case: seed {args.seed}, {len(case.pairs)} matched pairs, raw points {case.n_raw_points[0]} + "
        f"{case.n_raw_points[1]}, downsampled {len(case.reference_cloud)} + {len(case.source_cloud)} "
        f"(built in {time.perf_counter() - t0:.1f} s)"
    )
    runs, result = time_registration(case, conf, args.repeat)
    err = pair_error(result.transform, case.T_gt, result.valid, result.scale)
    print(
        f"valid={result.valid} method={result.method} RRE {err.rre_deg:.3f} deg RTE {err.rte_m * 100:.2f} cm "
        f"scale {result.scale:.4f} (truth {1.0 / args.scale:.4f})"
    )
    print(f"| phase | min (s) | median (s) |  ({args.repeat} runs)")
    print("|---|---|---|")
    for key in runs[0]:
        vals = [r.get(key, 0.0) for r in runs]
        print(f"| {key} | {min(vals):.3f} | {float(np.median(vals)):.3f} |")
    return 0


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``bench-registration`` subcommand on ``sub``; returned, so the CLI adds its --config / --preset."""
    p = sub.add_parser(
        "bench-registration", help="time registration alone on a reproducible 40-pair, 2 x 300k-point case"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--objects",
        type=int,
        default=40,
        help="furniture pieces in the room (pairs: those both captures keep, at most 40)",
    )
    p.add_argument("--points", type=int, default=300_000, help="raw points per capture before the 2 cm downsampling")
    p.add_argument(
        "--scale", type=float, default=1.0, help="scale of the source world (!= 1: non-metric source, Sim(3) path)"
    )
    p.add_argument("--repeat", type=int, default=3, help="registrations timed (min and median are printed)")
    p.set_defaults(func=run_bench_registration)
    return p
