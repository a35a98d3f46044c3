"""Geometric alignment helpers for registration: gravity-constrained pair hypotheses and ICP.

Both captures know their up axis (method.md §1), so once the two up vectors are aligned a
rigid motion between them has 4 degrees of freedom: a yaw about up and a translation. A pair
of matched instances then needs no descriptor at all: a coarse yaw sweep followed by a 4-DOF
ICP aligns the two instances even when they were seen from opposite sides, where FPFH
correspondences are mostly wrong. Every transform maps source points into the reference frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about the unit ``axis`` (right hand)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest (3, 3) rotation taking unit vector ``a`` onto unit vector ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return axis_rotation(perp / np.linalg.norm(perp), np.pi)
    return axis_rotation(axis / s, np.arctan2(s, c))


def _horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)  # e1 x e2 = up


def fit_yaw_translation(src: np.ndarray, dst: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Least-squares (4, 4) transform, a yaw about ``up`` plus a translation, taking src (K, 3)
    onto dst (K, 3): 2-D Procrustes in the horizontal plane, mean offset along up."""
    e1, e2 = _horizontal_basis(up)
    ps, pd = src - src.mean(axis=0), dst - dst.mean(axis=0)
    sx, sy, dx, dy = ps @ e1, ps @ e2, pd @ e1, pd @ e2
    theta = np.arctan2(np.sum(sx * dy - sy * dx), np.sum(sx * dx + sy * dy))
    T = np.eye(4)
    T[:3, :3] = axis_rotation(up, theta)
    T[:3, 3] = dst.mean(axis=0) - T[:3, :3] @ src.mean(axis=0)
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _icp_yaw(T: np.ndarray, src: np.ndarray, tree: cKDTree, ref: np.ndarray, up: np.ndarray,
             distance: float, iterations: int) -> np.ndarray:
    """4-DOF point-to-point ICP from ``T`` (correspondences closer than ``distance``)."""
    for _ in range(iterations):
        moved = _apply(T, src)
        d, idx = tree.query(moved, distance_upper_bound=distance)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            break
        T = fit_yaw_translation(moved[ok], ref[idx[ok]], up) @ T
    return T


def gravity_pair_hypothesis(ref_points: np.ndarray, src_points: np.ndarray, up_ref: np.ndarray,
                            up_src: np.ndarray, threshold: float, n_yaw: int = 24,
                            max_points: int = 400) -> tuple[np.ndarray, float]:
    """Align one matched instance pair under the gravity constraint.

    The source instance is tilted so its up matches the reference up, then every yaw of a
    ``n_yaw`` sweep starts a short 4-DOF ICP from centroid alignment; the best start is refined
    further. Returns the (4, 4) source -> reference transform and the fraction of the source
    instance within ``threshold`` of the reference instance under it.
    """
    R0 = np.eye(4)
    R0[:3, :3] = rotation_between(up_src, up_ref)
    src = _subsample(np.asarray(src_points, np.float64), max_points) @ R0[:3, :3].T
    ref = np.asarray(ref_points, np.float64)
    tree = cKDTree(ref)
    best, best_fit = np.eye(4), -1.0
    for k in range(n_yaw):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(up_ref, 2 * np.pi * k / n_yaw)
        T[:3, 3] = ref.mean(axis=0) - T[:3, :3] @ src.mean(axis=0)
        T = _icp_yaw(T, src, tree, ref, up_ref, 4 * threshold, 3)
        fit = _fit_fraction(T, src, tree, threshold)
        if fit > best_fit:
            best, best_fit = T, fit
    best = _icp_yaw(best, src, tree, ref, up_ref, 2 * threshold, 10)
    return best @ R0, _fit_fraction(best, src, tree, threshold)


def _fit_fraction(T: np.ndarray, src: np.ndarray, tree: cKDTree, threshold: float) -> float:
    d, _ = tree.query(_apply(T, src), distance_upper_bound=threshold)
    return float(np.isfinite(d).mean()) if len(src) else 0.0


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` points, evenly strided (deterministic)."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def icp_refine(T: np.ndarray, reference_cloud: np.ndarray, source_cloud: np.ndarray,
               distances: tuple[float, ...], iterations: int, voxel: float) -> np.ndarray:
    """Point-to-plane ICP of the whole clouds from ``T``, coarse to fine over ``distances``
    (Open3D, deterministic). Returns the refined (4, 4) transform."""
    import open3d as o3d

    reg = o3d.pipelines.registration

    def cloud(p: np.ndarray) -> "o3d.geometry.PointCloud":
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, np.float64)))
        pcd = pcd.voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        return pcd

    ref, src = cloud(reference_cloud), cloud(source_cloud)
    criteria = reg.ICPConvergenceCriteria(max_iteration=iterations)
    for distance in distances:
        T = reg.registration_icp(src, ref, distance, T, reg.TransformationEstimationPointToPlane(), criteria).transformation
    return np.asarray(T)
