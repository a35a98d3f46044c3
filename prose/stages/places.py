"""The evidence of change detection (:mod:`prose.stages.changes`, whose docstring states the
rules): what the other capture's depth says about a node's place, and how a matched object moved.

A node's points, registered into the other capture's frame, are projected into every frame of
it; where a point lands inside the image, in front of the camera and on a pixel with depth, the
frame votes *in place* (the surface is there) or *free* (the camera saw past it) — or not at all
(an occlusion, no depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from prose.config import ChangesConfig
from prose.stages.geometry import Geometry
from prose.stages.registration.gravity import gravity_pair_hypotheses
from prose.transforms import transform_points

NEAR_M = 0.05  # closer to the camera than this a point is behind it, for projection


@dataclass(frozen=True)
class Place:
    """What the other capture saw of a node's place: ``observed``, the share of the node's
    tested points some frame voted on; ``free``, the share of those seen free (module docstring)."""

    observed: float
    free: float

    def vacated(self, conf: ChangesConfig) -> bool:
        return self.observed >= conf.min_observed and self.free >= conf.min_free

    def occupied(self, conf: ChangesConfig, observed: float | None = None) -> bool:
        """Seen on at least ``observed`` (default ``min_observed``) of its points, mostly in place."""
        return self.observed >= (conf.min_observed if observed is None else observed) and self.free < conf.min_free

    def to_json(self) -> dict:
        return {"observed": round(self.observed, 4), "free": round(self.free, 4)}


def place_votes(
    points: np.ndarray, geometry: Geometry, to_world: np.ndarray, conf: ChangesConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(in place, free) vote counts (N,) int32 of ``geometry``'s frames for each of ``points``.

    points: (N, 3) in any frame; to_world: (4, 4) maps them into ``geometry``'s world frame.
    Pixel (u, v) is the ray through (u + 0.5, v + 0.5), so a point projecting to p lies in pixel
    floor(p); the depth of a pixel is that of its cell of the geometry's pixel grid
    (:attr:`~prose.stages.geometry.Geometry.pixel_depth`, z in that camera, OpenCV axes).
    """
    world = transform_points(to_world, np.asarray(points, np.float64))
    height, width = geometry.image_size
    n = len(world)
    in_place = np.zeros(n, np.int64)
    free = np.zeros(n, np.int64)
    window = max(1, _WINDOW_VALUES // max(n, 1))  # frames at a time: a few MB of temporaries
    for start in range(0, geometry.n_frames, window):
        frames = np.arange(start, min(start + window, geometry.n_frames))
        rot, origin = geometry.cam_to_world[frames, :3, :3], geometry.cam_to_world[frames, :3, 3]
        cam = np.matmul(world[None] - origin[:, None, :], rot)  # per frame R^T (X - t), each row
        z = cam[:, :, 2]
        f, p = np.nonzero(z > NEAR_M)  # (frame in the window, point) pairs in front of the camera
        K = geometry.intrinsics[frames[f]]
        zf = z[f, p]
        col = np.floor(K[:, 0, 0] * cam[f, p, 0] / zf + K[:, 0, 2])
        row = np.floor(K[:, 1, 1] * cam[f, p, 1] / zf + K[:, 1, 2])
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        f, p, zf = f[inside], p[inside], zf[inside]
        cell_row, cell_col = geometry.cell_of_pixel(row[inside].astype(np.int64), col[inside].astype(np.int64))
        depth = geometry.pixel_depth[frames[f], cell_row, cell_col].astype(np.float64)
        seen = depth > 0
        p, zf, depth = p[seen], zf[seen], depth[seen]
        tol = conf.depth_tol_m + conf.depth_tol_rel * zf
        in_place += np.bincount(p[np.abs(depth - zf) <= tol], minlength=n)
        free += np.bincount(p[depth > zf + tol], minlength=n)
    return in_place.astype(np.int32), free.astype(np.int32)


_WINDOW_VALUES = 1 << 18  # points x frames projected at once by place_votes


def place(points: np.ndarray, geometry: Geometry, to_world: np.ndarray, conf: ChangesConfig) -> Place:
    """The :class:`Place` of a node's ``points`` (N, 3) in the frames of ``geometry``."""
    if len(points) == 0:
        return Place(0.0, 0.0)
    in_place, free = place_votes(points, geometry, to_world, conf)
    seen = (in_place + free) > 0
    if not seen.any():
        return Place(0.0, 0.0)
    return Place(float(seen.mean()), float((free[seen] > in_place[seen]).mean()))


def overlay(a: np.ndarray, b: np.ndarray, distance: float) -> float:
    """The larger of the shares of ``a`` within ``distance`` of ``b`` and of ``b`` within it of ``a``."""
    if len(a) == 0 or len(b) == 0:
        return 0.0
    ab = np.isfinite(cKDTree(b).query(a, distance_upper_bound=distance)[0]).mean()
    ba = np.isfinite(cKDTree(a).query(b, distance_upper_bound=distance)[0]).mean()
    return float(max(ab, ba))


def yaw_deg(rotation: np.ndarray, up: np.ndarray) -> float:
    """Signed angle (degrees, counter-clockwise seen from above) of a rotation about ``up``."""
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    v = rotation @ e1
    return float(np.degrees(np.arctan2(np.cross(e1, v) @ up, e1 @ v)))


def object_motion(ref_points: np.ndarray, src_points: np.ndarray, up: np.ndarray, conf: ChangesConfig) -> dict:
    """How a matched object moved from its reference place to its source place, both point sets
    in the reference frame (module docstring): translation (3,), yaw in degrees or None, fit."""
    start = ref_points.mean(axis=0)
    motion, fit = gravity_pair_hypotheses(ref_points, src_points, up, up, conf.overlay_m)[0]
    if fit < conf.min_overlay:
        return {"translation": src_points.mean(axis=0) - start, "rotation_deg": None, "fit": fit}
    back = np.linalg.inv(motion)  # source place -> reference place, inverted: the object's motion
    return {
        "translation": back[:3, :3] @ start + back[:3, 3] - start,
        "rotation_deg": yaw_deg(back[:3, :3], up),
        "fit": fit,
    }
