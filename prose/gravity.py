"""The up axis and the floor of a capture (method.md §1), in one place for every caller: the
geometry stage (:func:`prose.stages.geometry.from_depth`) and the camera-height scale prior of
non-metric predictions and bundles (:func:`prose.models.reconstruction.camera_height_scale`).

Up is opposite to the bundle's gravity when the bundle has one (and ``geometry.gravity`` is not
'estimate'), else estimated from the points (:func:`estimate_up`). Everything is in the world
frame of the capture, OpenCV camera axes.
"""

from __future__ import annotations

import numpy as np

from prose.io.capture import CaptureError
from prose.normals import estimate_normals
from prose.stages.voxels import voxel_centroids


def up_axis(
    gravity: np.ndarray | None, points: np.ndarray, cam_to_world: np.ndarray, mode: str = "auto", where: str = "capture"
) -> tuple[np.ndarray, str]:
    """The up axis (unit (3,), world frame) and where it came from: 'bundle', 'estimated' or 'camera'.

    gravity: the bundle's (3,) gravity (pointing down) or None; points: (N, 3) world points,
    roughly metric (:func:`estimate_up` works in metres); cam_to_world: (F, 4, 4); mode: the
    ``geometry.gravity`` setting ('auto', 'bundle', 'estimate'); ``where`` names the capture in
    the error raised when mode 'bundle' finds no gravity.
    """
    if mode != "estimate" and gravity is not None:
        return -np.asarray(gravity, float) / np.linalg.norm(gravity), "bundle"
    if mode == "bundle":
        raise CaptureError(f"{where}: geometry.gravity='bundle' but the capture has no gravity vector")
    return estimate_up(points, cam_to_world)


def camera_down(cam_to_world: np.ndarray) -> np.ndarray:
    """Mean camera 'down' direction (OpenCV +y axis) in the world, unit (3,)."""
    d = cam_to_world[:, :3, 1].mean(axis=0)
    n = np.linalg.norm(d)
    return d / n if n > 1e-9 else np.array([0.0, 0.0, -1.0])


def estimate_up(
    points: np.ndarray, cam_to_world: np.ndarray, prior_deg: float = 35.0, refine_deg: float = 8.0
) -> tuple[np.ndarray, str]:
    """Estimate up (method.md §1): the normal of the horizontal support surfaces, near the mean
    camera 'up' of a hand-held / head-mounted device.

    Floors, table tops and seats all share the up normal, so their normals form the dominant
    cluster near the camera prior; walls are perpendicular to it and fall outside the cone.
    """
    prior = -camera_down(cam_to_world)
    down = voxel_centroids(points, 0.05)
    if len(down) < 50:
        return prior, "camera"
    normals = estimate_normals(down, 0.15, 30)
    normals = normals * np.sign(normals @ prior)[:, None]  # unoriented normals -> the prior's side
    up = prior
    for cone in (prior_deg, refine_deg, refine_deg / 2):
        near = normals[normals @ up > np.cos(np.radians(cone))]
        if len(near) < 30:
            return prior, "camera"
        up = near.mean(axis=0)
        up /= np.linalg.norm(up)
    return up, "estimated"


def floor_height(points: np.ndarray, up: np.ndarray, percentile: float = 1.0) -> float:
    """Height of the floor along ``up``: a low percentile of point heights (robust to noise)."""
    if len(points) == 0:
        return 0.0
    return float(np.percentile(points @ up, percentile))
