"""Ray casting (open3d RaycastingScene) and shading: z-depth, instance ids and textured Lambert
RGB per pixel, Gaussian image noise, and the sensor effects applied to depth."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import open3d as o3d

from prose.eval.synth.config import SynthConfig
from prose.eval.synth.objects import _CHECKER, _NOISE, _STRIPES, _WOOD, _Object, _Part, _pose_matrix

# Two fixed directions for the procedural noise texture (any non-degenerate pair works).
_NOISE_DIRS = np.array([[0.8, 0.5, 0.33], [-0.3, 0.7, -0.65]], np.float32)
_LIGHTS = np.array([[0.35, 0.25, 0.9], [-0.6, -0.45, 0.66]], np.float32)
_LIGHTS /= np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_POWER = np.array([0.45, 0.25], np.float32)
_AMBIENT, _HEADLIGHT = 0.3, 0.2  # the headlight keeps walls facing away from both lights readable


@dataclass
class _Scene:
    """A RaycastingScene and per-geometry-id lookup tables (one geometry per part).

    object_id (P,) int32 (0 = structure); albedo, albedo2 (P, 3) float32; texture (P,) int8;
    scale (P,) float32; axis (P, 3) float32; pose_cs (P, 2) cos/sin of the object yaw and pose_t
    (P, 3) its translation, so textures are evaluated in object coordinates and move with it.
    """

    raycaster: o3d.t.geometry.RaycastingScene
    object_id: np.ndarray
    albedo: np.ndarray
    albedo2: np.ndarray
    texture: np.ndarray
    scale: np.ndarray
    axis: np.ndarray
    pose_cs: np.ndarray
    pose_t: np.ndarray


def _build_scene(structure: list[_Part], objects: list[_Object]) -> _Scene:
    raycaster = o3d.t.geometry.RaycastingScene()
    rows = []
    for oid, pose, parts in [(0, (0.0, 0.0, 0.0, 0.0), structure)] + [(o.id, o.pose, o.parts) for o in objects]:
        m = _pose_matrix(pose)
        for p in parts:
            vertices = (p.vertices @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
            # open3d converts numpy arrays to tensors implicitly; its stubs list only Tensor / mesh overloads
            raycaster.add_triangles(vertices, p.triangles.astype(np.uint32))  # type: ignore[call-overload]
            rows.append((oid, p.material, pose))
    mats = [r[1] for r in rows]
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return _Scene(
        raycaster,
        np.array([r[0] for r in rows], np.int32),
        f32([m.albedo for m in mats]),
        f32([m.albedo2 for m in mats]),
        np.array([m.texture for m in mats], np.int8),
        f32([m.scale for m in mats]),
        f32([m.axis for m in mats]),
        f32([(math.cos(r[2][3]), math.sin(r[2][3])) for r in rows]),
        f32([r[2][:3] for r in rows]),
    )


def _intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])


def _pixel_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H*W, 3) float32 camera-frame (OpenCV) ray directions with z = 1, row-major pixels.

    Through (u + 0.5, v + 0.5), the loader's convention; z = 1 makes the ray parameter t_hit
    equal to the z-depth along the optical axis, which is what the depth maps store.
    """
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return d.reshape(-1, 3).astype(np.float32)


class _Hits(NamedTuple):
    depth: np.ndarray  # (N,) float32 z-depth, 0 on a miss
    gid: np.ndarray  # (N,) int32 geometry id, -1 on a miss
    points: np.ndarray  # (N, 3) float32 world hit points
    normals: np.ndarray  # (N, 3) float32 world normals, turned to face the camera
    cos_view: np.ndarray  # (N,) float32 |cos| of the angle between normal and ray


def _cast(scene: _Scene, c2w: np.ndarray, dirs_cam: np.ndarray) -> _Hits:
    """Cast every pixel of the (n, 4, 4) OpenCV camera-to-world poses in one batch.

    Written for speed (this and :func:`_shade` are the whole render time): one ray buffer,
    ``np.take`` gathers, sign multiplications instead of boolean indexing.
    """
    n, hw = len(c2w), len(dirs_cam)
    rays: np.ndarray = np.empty((n, hw, 6), np.float32)  # flattened to (n * hw, 6) below
    rays[..., :3] = c2w[:, None, :3, 3]
    rays[..., 3:] = np.matmul(dirs_cam[None], c2w[:, :3, :3].transpose(0, 2, 1).astype(np.float32))
    rays = rays.reshape(-1, 6)
    # open3d's generated stubs drop the defaults of Tensor's dtype and device arguments
    out = scene.raycaster.cast_rays(o3d.core.Tensor(rays))  # type: ignore[call-overload]
    t = out["t_hit"].numpy()
    depth = np.where(np.isfinite(t), t, np.float32(0))
    gid = out["geometry_ids"].numpy().view(np.int32)  # INVALID_ID (2^32 - 1) reads as -1
    normals = out["primitive_normals"].numpy()
    dots = np.einsum("ij,ij->i", normals, rays[:, 3:])
    normals *= np.where(dots > 0, np.float32(-1), np.float32(1))[:, None]  # two-sided: face the camera
    inv_len = np.tile(1 / np.linalg.norm(dirs_cam, axis=1), n)
    points = rays[:, :3] + rays[:, 3:] * depth[:, None]
    return _Hits(depth, gid, points, normals, np.abs(dots) * inv_len)


def _texture_weight(scene: _Scene, gid: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) float32 in [0, 1]: share of ``albedo2``, from the hit point in object coordinates."""
    cs, d = np.take(scene.pose_cs, gid, 0), points - np.take(scene.pose_t, gid, 0)
    q = np.stack([cs[:, 0] * d[:, 0] + cs[:, 1] * d[:, 1], cs[:, 0] * d[:, 1] - cs[:, 1] * d[:, 0], d[:, 2]], 1)
    q *= np.take(scene.scale, gid)[:, None]
    w = np.zeros(len(gid), np.float32)
    kind = np.take(scene.texture, gid)
    for k in (_STRIPES, _CHECKER, _NOISE, _WOOD):
        idx = np.flatnonzero(kind == k)
        if len(idx) == 0:
            continue
        qk = np.take(q, idx, 0)
        along = np.einsum("ij,ij->i", qk, np.take(scene.axis, np.take(gid, idx), 0))
        if k == _STRIPES:
            w[idx] = (along - np.floor(along)) < 0.5
        elif k == _CHECKER:
            w[idx] = np.floor(qk + np.float32(0.137)).sum(1) % 2  # offset: faces often sit on integer planes
        elif k == _NOISE:
            w[idx] = 0.5 + 0.25 * (np.sin(qk @ (_NOISE_DIRS[0] * 1.7)) + np.sin(qk @ (_NOISE_DIRS[1] * 2.9) + 1.3))
        else:
            w[idx] = 0.5 + 0.5 * np.sin(2 * math.pi * along + 2.5 * np.sin(qk @ (_NOISE_DIRS[0] * 0.6)))
    return w


def _shade(scene: _Scene, hits: _Hits, noise: np.ndarray | None) -> np.ndarray:
    """(N, 3) uint8 RGB: textured albedo times Lambert lighting, plus ``noise`` (N, 3) levels."""
    gid = np.maximum(hits.gid, 0)
    a1, a2 = np.take(scene.albedo, gid, 0), np.take(scene.albedo2, gid, 0)
    a1 += _texture_weight(scene, gid, hits.points)[:, None] * (a2 - a1)
    light = np.maximum(hits.normals @ _LIGHTS.T, 0) @ (_LIGHT_POWER * 255)
    light += (_AMBIENT * 255) + (_HEADLIGHT * 255) * hits.cos_view
    light *= hits.gid >= 0  # a miss (outside the room; never in practice) is black
    a1 *= light[:, None]
    if noise is not None:
        a1 += noise
    return np.clip(a1, 0, 255).astype(np.uint8)


class _NoiseBank:
    """Gaussian image noise for every frame at a fraction of the cost of drawing it per pixel:
    one block drawn per capture, each frame reads it at a random offset."""

    def __init__(self, rng: np.random.Generator, size: int, sigma: float):
        self._rng, self._size = rng, size
        self._bank = (rng.standard_normal(size + 65_536, dtype=np.float32) * sigma) if sigma > 0 else None

    def take(self, n_pixels: int) -> np.ndarray | None:
        """(n_pixels, 3) float32 noise, or None when the noise is off."""
        if self._bank is None:
            return None
        if 3 * n_pixels > self._size:
            raise ValueError(f"noise bank holds {self._size // 3} pixels, asked for {n_pixels}")
        start = int(self._rng.integers(0, 65_536))
        return self._bank[start : start + 3 * n_pixels].reshape(-1, 3)


def _corrupt_depth(depth: np.ndarray, rng: np.random.Generator, conf: SynthConfig) -> np.ndarray:
    """(n, H, W) float32 metres with sensor effects: edge and random dropout, d^2 noise, range."""
    d = depth.copy()
    if conf.edge_dropout:
        edge = np.zeros(d.shape, bool)
        for axis in (1, 2):
            a, b = np.swapaxes(d, 0, axis)[1:], np.swapaxes(d, 0, axis)[:-1]
            jump = np.abs(a - b) > 0.02 + 0.04 * np.minimum(a, b)
            np.swapaxes(edge, 0, axis)[1:] |= jump
            np.swapaxes(edge, 0, axis)[:-1] |= jump
        d[edge] = 0
    if conf.depth_noise > 0:
        d += conf.depth_noise * d * d * rng.standard_normal(d.shape, dtype=np.float32)
    if conf.depth_dropout > 0:
        d[rng.random(d.shape, dtype=np.float32) < conf.depth_dropout] = 0
    d[(d > conf.max_depth_m) | (d < 0.05)] = 0
    return d
