"""Rigid and similarity transforms of 3-D points: the small helpers registration and evaluation share.

Pure numpy, no project imports. A transform ``T`` is (4, 4) ``[[s R, t], [0, 1]]`` mapping
points ``p`` to ``s R @ p + t`` (``s`` = 1 for a rigid one). Products are written element-wise
(einsum, no BLAS) so results are identical for any thread count.
"""

from __future__ import annotations

import numpy as np

#: The rotation part of a proper rigid transform must be orthonormal with det +1 to this tolerance.
ROTATION_ATOL = 1e-6


def as_points(points, name: str) -> np.ndarray:
    """(N, 3) finite float64 copy of ``points``, or ValueError naming the argument ``name``."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinite coordinates")
    return arr


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) float64 ``T[:3, :3] @ p + T[:3, 3]`` for each row ``p`` of ``points`` (N, 3)."""
    p = np.asarray(points, np.float64)
    return np.einsum("ij,nj->ni", T[:3, :3], p) + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of the (3, 3) rotation ``R``, degrees in [0, 180]."""
    cos = (np.trace(np.asarray(R)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def rotation_error_deg(r_est: np.ndarray, r_gt: np.ndarray) -> float:
    """Angle of ``R_gt^T R_est`` in degrees (both (3, 3) rotations): method.md's RRE."""
    return rotation_angle_deg(np.asarray(r_gt).T @ np.asarray(r_est))


def similarity_scale(T: np.ndarray) -> float:
    """The scale s of ``T = [[s R, t], [0, 1]]`` (cube root of the determinant of its 3 x 3 part)."""
    return float(np.cbrt(np.linalg.det(np.asarray(T, np.float64)[:3, :3])))


def is_proper_rigid(T: np.ndarray) -> bool:
    """True for a finite (4, 4) matrix with an orthonormal det +1 rotation and last row 0 0 0 1."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    rot = T[:3, :3]
    return bool(
        np.allclose(rot.T @ rot, np.eye(3), atol=ROTATION_ATOL)
        and abs(np.linalg.det(rot) - 1.0) < ROTATION_ATOL
        and np.allclose(T[3], [0, 0, 0, 1])
    )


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
