"""Egocentric camera walks through the room, and the choice of the source walk whose shared view
with the reference walk is closest to ``conf.overlap`` (measured on preview renders)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from prose.eval.synth.config import SynthConfig
from prose.eval.synth.layout import _distance_to_rects, _Layout
from prose.eval.synth.render import _cast, _intrinsics, _pixel_directions, _Scene
from prose.eval.synth.room import _Room

_CAM_WALL_CLEARANCE = 0.6  # a walking head stays this far from walls ...
_CAM_OBJECT_CLEARANCE = 0.4  # ... and from footprints, so no frame stares into a surface
_NEAR_M, _MAX_NEAR_FRACTION = 0.5, 0.2  # a frame is bad when >20 % of it is nearer than 0.5 m
_OVERLAP_VOXEL_M = 0.10
_PREVIEW_WH = (64, 48)


def _camera_rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(F, 3, 3) camera-to-world rotations, OpenCV axes, world z up; angles in radians."""
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)  # forward x up, normalised
    down = np.cross(forward, right)
    x = np.cos(roll)[:, None] * right + np.sin(roll)[:, None] * down
    y = -np.sin(roll)[:, None] * right + np.cos(roll)[:, None] * down
    return np.stack([x, y, forward], -1)


def _walk_path(rng, layout: _Layout, n: int) -> np.ndarray:
    """(n, 2) positions along a straight stroll that keeps clear of walls and footprints."""
    lx, ly = layout.size[:2]
    half = np.array([lx, ly]) / 2 - _CAM_WALL_CLEARANCE
    rects, s = layout.floor_rects(), np.linspace(0, 1, n)[:, None]
    for attempt in range(80):
        length = rng.uniform(0.8, 2.2) * (1 - attempt / 100)
        heading = rng.uniform(0, 2 * math.pi)
        path = rng.uniform(-half, half) + s * length * np.array([math.cos(heading), math.sin(heading)])
        if (np.abs(path) <= half).all() and (_distance_to_rects(path, rects) >= _CAM_OBJECT_CLEARANCE).all():
            return path
    # Cluttered room: stand at the most open spot and only look around.
    gx, gy = np.meshgrid(np.linspace(-half[0], half[0], 25), np.linspace(-half[1], half[1], 25))
    grid = np.c_[gx.ravel(), gy.ravel()]
    return np.repeat(grid[np.argmax(_distance_to_rects(grid, rects))][None], n, 0)


def _sample_walk(rng, layout: _Layout, conf: SynthConfig, yaw_centre: float) -> np.ndarray:
    """(F, 4, 4) OpenCV camera-to-world poses of one egocentric walk, reference world.

    Head at 1.4-1.7 m with a small bob, yaw sweeping ``sweep_deg`` around ``yaw_centre``
    (degrees), looking 10-25 degrees down, a little roll.
    """
    n = conf.n_frames
    s = np.linspace(0, 1, n)
    phase = rng.uniform(0, 2 * math.pi, 4)
    xy = _walk_path(rng, layout, n)
    z = rng.uniform(1.4, 1.7) + 0.015 * np.sin(2 * math.pi * rng.uniform(3, 6) * s + phase[0])
    sign = rng.choice([-1.0, 1.0])
    yaw = np.radians(yaw_centre + sign * (s - 0.5) * conf.sweep_deg + 3 * np.sin(2 * math.pi * 2 * s + phase[1]))
    pitch = -np.radians(np.clip(rng.uniform(13, 20) + 4 * np.sin(2 * math.pi * 1.5 * s + phase[2]), 10, 25))
    roll = np.radians(2 * np.sin(2 * math.pi * s + phase[3]))
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = _camera_rotations(yaw, pitch, roll)
    c2w[:, :3, 3] = np.c_[xy, z]
    return c2w


class _Preview(NamedTuple):
    points: np.ndarray  # (M, 3) hit points on objects (structure left out), reference world
    n_bad: int  # frames more than 20 % nearer than 0.5 m
    n_empty: int  # frames in which objects cover < 2 % of the image


def _preview(scene: _Scene, c2w: np.ndarray, conf: SynthConfig) -> _Preview:
    w, h = _PREVIEW_WH
    hits = _cast(scene, c2w, _pixel_directions(_intrinsics(w, h, conf.fov_deg), w, h))
    depth = hits.depth.reshape(len(c2w), -1)
    objects = (np.take(scene.object_id, np.maximum(hits.gid, 0)) * (hits.gid >= 0)).reshape(len(c2w), -1) > 0
    near = ((depth > 0) & (depth < _NEAR_M)).mean(1) > _MAX_NEAR_FRACTION
    keep = (hits.depth > 0) & (hits.depth < conf.max_depth_m) & objects.ravel()
    return _Preview(hits.points[keep], int(near.sum()), int((objects.mean(1) < 0.02).sum()))


def _shared_fraction(a: np.ndarray, b: np.ndarray, voxel: float = _OVERLAP_VOXEL_M) -> float:
    """Mean over the two clouds of the share of their voxels the other cloud also occupies."""
    va, vb = (np.unique(_voxel_keys(p, voxel)) for p in (a, b))
    if len(va) == 0 or len(vb) == 0:
        return 0.0
    shared = len(np.intersect1d(va, vb, assume_unique=True))
    return 0.5 * (shared / len(va) + shared / len(vb))


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel (21 bits per axis, plenty for a room)."""
    v = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


def _choose_walks(rng, room: _Room, src_objects, scenes: tuple[_Scene, _Scene], conf: SynthConfig):
    """Reference walk, then the candidate source walk whose shared view is closest to the target.

    Returns (ref c2w, src c2w, measured overlap, yaw offset in degrees); both in the reference world.
    """
    ref_layout, src_layout = _Layout(room.size, rng, room.objects), _Layout(room.size, rng, src_objects)
    # Four reference candidates facing the four quarters of the room: keep the one whose frames
    # are never blocked and most often show objects.
    yaws = rng.uniform(0, 360) + 90.0 * np.arange(4)
    walks = [_sample_walk(rng, ref_layout, conf, yaw) for yaw in yaws]
    views = [_preview(scenes[0], w, conf) for w in walks]
    best = min(range(4), key=lambda i: views[i].n_bad + 0.02 * views[i].n_empty)
    ref_walk, ref_view, yaw_ref = walks[best], views[best], yaws[best]
    arc = conf.sweep_deg + conf.fov_deg
    # Shifts around the arc-overlap guess; the object surfaces decide among them.
    shifts = np.clip((1 - conf.overlap) * arc * np.repeat([0.4, 0.6, 0.8, 1.0, 1.2, 1.4, 1.6], 2), 0, 360 - arc)
    candidates = []
    for shift in shifts * rng.choice([-1.0, 1.0], len(shifts)):
        walk = _sample_walk(rng, src_layout, conf, yaw_ref + shift)
        view = _preview(scenes[1], walk, conf)
        shared = _shared_fraction(ref_view.points, view.points)
        score = abs(shared - conf.overlap) + 0.02 * view.n_empty + view.n_bad
        candidates.append((score, shared, float(shift), walk))
    score, shared, shift, src_walk = min(candidates, key=lambda c: c[0])
    return ref_walk, src_walk, shared, shift
