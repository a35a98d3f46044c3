"""Geometric alignment for registration: gravity-constrained pair hypotheses and whole-cloud ICP.

Both captures know their up axis (method.md §1), so once the two up vectors are aligned a
rigid motion between them has 4 degrees of freedom: a yaw about up and a translation. A pair
of matched instances then needs no descriptor at all: a coarse yaw sweep followed by a 4-DOF
ICP aligns the two instances even when they were seen from opposite sides, where FPFH
correspondences are mostly wrong. Every transform maps source points into the reference frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from prose.geometry import voxel_centroids
from prose.metrics import rotation_error_deg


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


def gravity_pair_hypotheses(ref_points: np.ndarray, src_points: np.ndarray, up_ref: np.ndarray,
                            up_src: np.ndarray, threshold: float, n_yaw: int = 24, keep: int = 3,
                            min_separation_deg: float = 30.0, max_points: int = 400) -> list[tuple[np.ndarray, float]]:
    """Align one matched instance pair under the gravity constraint.

    The source instance is tilted so its up matches the reference up, then every yaw of a
    ``n_yaw`` sweep starts a short 4-DOF ICP from centroid alignment. A symmetric object (a
    table, a round lamp) fits equally well at several yaws, and only the rest of the room can
    tell them apart, so the best ``keep`` fits at least ``min_separation_deg`` apart are
    refined and all returned, best first: (4, 4) source -> reference transform and the fraction
    of the source instance within ``threshold`` of the reference instance under it.
    """
    R0 = np.eye(4)
    R0[:3, :3] = rotation_between(up_src, up_ref)
    src = _subsample(np.asarray(src_points, np.float64), max_points) @ R0[:3, :3].T
    ref = np.asarray(ref_points, np.float64)
    tree = cKDTree(ref)
    starts = []
    for k in range(n_yaw):
        T = np.eye(4)
        T[:3, :3] = axis_rotation(up_ref, 2 * np.pi * k / n_yaw)
        T[:3, 3] = ref.mean(axis=0) - T[:3, :3] @ src.mean(axis=0)
        T = _icp_yaw(T, src, tree, ref, up_ref, 4 * threshold, 3)
        starts.append((_fit_fraction(T, src, tree, threshold), k, T))
    starts.sort(key=lambda s: (-s[0], s[1]))
    chosen: list[np.ndarray] = []
    for _, _, T in starts:
        if all(rotation_error_deg(T[:3, :3], other[:3, :3]) >= min_separation_deg for other in chosen):
            chosen.append(T)
        if len(chosen) == keep:
            break
    out = []
    for T in chosen:
        T = _icp_yaw(T, src, tree, ref, up_ref, 2 * threshold, 10)
        out.append((T @ R0, _fit_fraction(T, src, tree, threshold)))
    return sorted(out, key=lambda c: -c[1])


def _fit_fraction(T: np.ndarray, src: np.ndarray, tree: cKDTree, threshold: float) -> float:
    d, _ = tree.query(_apply(T, src), distance_upper_bound=threshold)
    return float(np.isfinite(d).mean()) if len(src) else 0.0


def _subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` points, evenly strided (deterministic)."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


class PointToPlaneICP:
    """Point-to-plane ICP of a source cloud onto a reference cloud, in numpy (bit-reproducible:
    no multi-threaded reductions, unlike Open3D's ICP).

    Both clouds are voxel-downsampled to ``voxel`` once; reference normals are estimated once
    and the source is capped at ``max_points`` (evenly strided), so many starting transforms
    can be refined cheaply.
    """

    def __init__(self, reference_cloud: np.ndarray, source_cloud: np.ndarray, voxel: float, max_points: int = 8000):
        import open3d as o3d

        ref = voxel_centroids(reference_cloud, voxel)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        self.reference, self.normals = ref, np.asarray(pcd.normals)
        self.tree = cKDTree(ref)
        self.source = _subsample(voxel_centroids(source_cloud, voxel), max_points)

    def __call__(self, T: np.ndarray, distances: tuple[float, ...], iterations: int) -> np.ndarray:
        """Refine ``T`` (4, 4) coarse to fine over the correspondence ``distances``."""
        T = np.asarray(T, np.float64).copy()
        for distance in distances:
            for _ in range(iterations):
                step = self._step(T, distance)
                if step is None:
                    break
                T = step @ T
                if np.abs(step - np.eye(4)).max() < 1e-7:
                    break
        return T

    def _step(self, T: np.ndarray, distance: float) -> np.ndarray | None:
        """One Gauss-Newton step of the linearised point-to-plane error, or None (too few pairs)."""
        p = _apply(T, self.source)
        d, idx = self.tree.query(p, distance_upper_bound=distance)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            return None
        p, q, n = p[ok], self.reference[idx[ok]], self.normals[idx[ok]]
        J = np.concatenate([np.cross(p, n), n], axis=1)  # d(residual)/d(rotation vector, translation)
        r = np.einsum("ij,ij->i", p - q, n)
        x = np.linalg.lstsq(J.T @ J, -J.T @ r, rcond=None)[0]
        step = np.eye(4)
        angle = np.linalg.norm(x[:3])
        step[:3, :3] = axis_rotation(x[:3] / angle, angle) if angle > 1e-12 else np.eye(3)
        step[:3, 3] = x[3:]
        return step
