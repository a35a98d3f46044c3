"""Synthetic registration pairs with exact ground truth (docs/formats.md, "Synthetic pairs").

``render_pair(out_dir, seed, conf)`` furnishes one room per seed with open3d primitives, walks
two egocentric RGB-D captures through it, moves and removes a few objects between them, puts the
source capture in its own random frame and writes two capture bundles plus ``gt.json``. The
output is a function of ``(seed, conf)`` only: the same inputs give the same bytes.

Frames. The reference world has z up and the floor at z = 0, the room centred on the origin.
The source world is ``X_src = s * (R_G @ X_ref + t_G)`` with ``s = conf.source_scale``, so the
ground truth ``T_ref_src`` (``X_ref = T_ref_src @ X_src``) is ``[[R_G^T / s, -R_G^T t_G], [0, 1]]``
(rigid when ``s == 1``). Never identity: method.md lists identity ground truth as a trap.

Shared view ("overlap"). Each walk looks across a yaw range of ``sweep_deg`` (so it sees an
azimuth arc of ``sweep_deg + fov_deg``); the source arc is shifted from the reference arc by about
``(1 - overlap)`` of that length and starts from a different path. The shared view is measured on
a 64x48 preview render of both walks in the reference world, on object surfaces only (walls and
floor are seen from everywhere and would make every pair look overlapping): the mean over the
two captures of the fraction of their object-occupied 10 cm voxels that the other capture also
sees (a moved object does not count as shared). Among 14 candidate source walks the one closest
to ``conf.overlap`` is kept; gt.json reports the measured value.
"""

from __future__ import annotations

import colorsys
import json
import math
import shutil
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import open3d as o3d
from PIL import Image
from pydantic import Field, model_validator

from prose.io.artifacts import write_json
from prose.io.capture import GL_TO_CV
from prose.config import _Conf, validate

GT_VERSION = 1
FRAME_INTERVAL_S = 0.5  # one frame every 0.5 s: the method's reference sampling interval

_GAP = 0.05  # free floor kept between footprints, so objects never touch or interpenetrate
_WALL_GAP = 0.04  # furniture stands this far from its wall (pictures protrude only 3.5 cm)
_CAM_WALL_CLEARANCE = 0.6  # a walking head stays this far from walls ...
_CAM_OBJECT_CLEARANCE = 0.4  # ... and from footprints, so no frame stares into a surface
_NEAR_M, _MAX_NEAR_FRACTION = 0.5, 0.2  # a frame is bad when >20 % of it is nearer than 0.5 m
_OVERLAP_VOXEL_M = 0.10
_PREVIEW_WH = (64, 48)
_MIN_ROTATION_DEG = 20.0  # the source frame is always visibly rotated
_PLAIN, _STRIPES, _CHECKER, _NOISE, _WOOD = range(5)
_FLOOR_MODES = ("wall", "free", "around")
# Two fixed directions for the procedural noise texture (any non-degenerate pair works).
_NOISE_DIRS = np.array([[0.8, 0.5, 0.33], [-0.3, 0.7, -0.65]], np.float32)
_LIGHTS = np.array([[0.35, 0.25, 0.9], [-0.6, -0.45, 0.66]], np.float32)
_LIGHTS /= np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_POWER = np.array([0.45, 0.25], np.float32)
_AMBIENT, _HEADLIGHT = 0.3, 0.2  # the headlight keeps walls facing away from both lights readable


class SynthConfig(_Conf):
    """One synthetic pair (``prose.eval.synth``); the whole configuration is recorded in gt.json."""

    width: int = Field(640, ge=16, le=4096, description="Image width in pixels.")
    height: int = Field(480, ge=16, le=4096, description="Image height in pixels.")
    n_frames: int = Field(30, ge=2, le=1000, description="Frames per capture, one every 0.5 s.")
    fov_deg: float = Field(70.0, ge=30, le=120, description="Horizontal field of view; fl_x = fl_y = (w/2) / tan(fov/2), cx = w/2, cy = h/2.")
    overlap: float = Field(0.5, ge=0.3, le=0.8, description="Target shared-view fraction of the two captures (module docstring: how it is measured).")
    sweep_deg: float = Field(140.0, ge=20, le=200, description="Yaw range each walk looks across.")
    n_moved: int = Field(2, ge=0, le=8, description="Objects moved between the captures (>= 0.5 m, plus a new yaw).")
    n_removed: int = Field(1, ge=0, le=8, description="Objects present in the reference only.")
    rotation: Literal["full", "yaw"] = Field("full", description="Random rotation of the source frame: any 3D rotation, or about the up axis only.")
    translation_m: tuple[float, float] = Field((1.0, 5.0), description="Range of |t_G|, the source frame's translation, metres (before source_scale).")
    depth_noise: float = Field(0.0025, ge=0, le=0.05, description="Depth noise sigma = depth_noise * d^2 (metres, d in metres); 0 disables.")
    depth_dropout: float = Field(0.02, ge=0, le=0.5, description="Fraction of pixels whose depth is set to 0 at random.")
    edge_dropout: bool = Field(True, description="Also set depth to 0 on both sides of depth discontinuities, like real sensors.")
    max_depth_m: float = Field(8.0, gt=0.5, le=60, description="Depth beyond this is written as 0 (no measurement), metres before source_scale.")
    source_scale: float = Field(1.0, ge=0.25, le=4.0, description="Scale s of the source world (camera translations and depth); "
                                "!= 1 writes metric: false and T_ref_src is a similarity of scale 1/s.")
    gravity: bool = Field(True, description="Write each bundle's gravity vector into transforms.json; False omits it so gravity must be estimated.")
    image_format: Literal["jpg", "png"] = Field("jpg", description="RGB file format.")
    jpeg_quality: int = Field(92, ge=50, le=100, description="JPEG quality of the RGB images.")
    image_noise: float = Field(2.0, ge=0, le=20, description="Sigma of Gaussian RGB noise, 8-bit levels.")

    @model_validator(mode="after")
    def _check_ranges(self) -> "SynthConfig":
        lo, hi = self.translation_m
        if not 0 <= lo <= hi:
            raise ValueError(f"translation_m must be (min, max) with 0 <= min <= max, got {self.translation_m}")
        if self.sweep_deg + self.fov_deg > 330:
            raise ValueError("sweep_deg + fov_deg must stay below 330 so the two walks can look apart")
        if self.max_depth_m * self.source_scale > 65.0:
            raise ValueError("max_depth_m * source_scale must fit uint16 millimetres (<= 65 m)")
        return self


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class _Material:
    """Albedo mixed with ``albedo2`` by a procedural texture of ``scale`` cycles per metre."""

    albedo: tuple[float, float, float]
    albedo2: tuple[float, float, float]
    texture: int = _PLAIN
    scale: float = 8.0
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def darker(self, factor: float = 0.55) -> "_Material":
        dark = tuple(float(c) * factor for c in self.albedo)
        return _Material(dark, dark)


@dataclass(frozen=True, eq=False)
class _Part:
    """One primitive: vertices (V, 3) in its object's frame, triangles (T, 3)."""

    vertices: np.ndarray
    triangles: np.ndarray
    material: _Material


def _part(mesh: o3d.geometry.TriangleMesh, material: _Material, offset=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0)) -> _Part:
    vertices = np.asarray(mesh.vertices, np.float64) * np.asarray(scale) + np.asarray(offset)
    return _Part(vertices, np.asarray(mesh.triangles, np.int32), material)


def _box(size, centre, material: _Material) -> _Part:
    """Axis-aligned box of full side lengths ``size`` centred on ``centre``."""
    size = np.asarray(size, float)
    return _part(o3d.geometry.TriangleMesh.create_box(*size), material, np.asarray(centre) - size / 2)


def _cylinder(radius: float, height: float, base, material: _Material) -> _Part:
    """Vertical cylinder standing on ``base`` (create_cylinder is centred, hence the shift)."""
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, height, resolution=24)
    return _part(mesh, material, np.asarray(base) + (0.0, 0.0, height / 2))


def _sphere(radius: float, centre, material: _Material, squash: float = 1.0) -> _Part:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=12)
    return _part(mesh, material, centre, (1.0, 1.0, squash))


def _cone(radius: float, height: float, base, material: _Material) -> _Part:
    return _part(o3d.geometry.TriangleMesh.create_cone(radius, height, resolution=24), material, base)


@dataclass(eq=False)  # identity, not field-wise (fields hold arrays)
class _Object:
    """A ground-truth object. The object frame has z up, footprint ``[-hx, hx] x [-hy, hy]``, front
    towards +y; ``pose`` = (x, y, z, yaw) maps it into the reference world."""

    category: str
    parts: list[_Part]
    half: tuple[float, float]
    height: float
    placement: str  # "wall", "free", "around" (a table), "surface" (on a table/cabinet), "picture"
    movable: bool = False
    surface: tuple[float, float, float] | None = None  # (top z, half x, half y) items can stand on
    id: int = 0
    pose: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    on: int | None = None  # id of the object a surface item stands on

    def rect(self) -> np.ndarray:
        """(5,) footprint on the floor: x, y, yaw, half x, half y."""
        return np.array([self.pose[0], self.pose[1], self.pose[3], *self.half])

    def world_vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices of all parts, reference world."""
        return _pose_matrix(self.pose)[:3] @ np.vstack([np.c_[p.vertices, np.ones(len(p.vertices))] for p in self.parts]).T


def _pose_matrix(pose) -> np.ndarray:
    x, y, z, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], float)


# --------------------------------------------------------------------------- materials


class _Palette:
    """Hands out well-separated hues so that distinct objects get distinct colours (colour
    statistics stay informative); identical objects reuse one material on purpose."""

    def __init__(self, rng: np.random.Generator):
        self._rng = rng
        self._hues = list((rng.permutation(18) + rng.uniform(0.2, 0.8)) / 18)

    def colour(self, sat=(0.35, 0.75), val=(0.35, 0.85), hue: float | None = None) -> tuple[float, float, float]:
        if hue is None:
            hue = self._hues.pop() if self._hues else float(self._rng.uniform())
        return colorsys.hsv_to_rgb(hue % 1.0, self._rng.uniform(*sat), self._rng.uniform(*val))

    def material(self, textures=(_PLAIN, _STRIPES, _CHECKER, _NOISE, _WOOD), sat=(0.35, 0.75), val=(0.35, 0.85),
                 hue: float | None = None, contrast_hue: bool = False) -> _Material:
        rng = self._rng
        base = self.colour(sat, val, hue)
        h, s, v = colorsys.rgb_to_hsv(*base)
        h2 = rng.uniform() if contrast_hue else h + rng.uniform(-0.04, 0.04)
        second = colorsys.hsv_to_rgb(h2 % 1.0, min(1.0, s * rng.uniform(0.6, 1.2)), v * rng.uniform(0.45, 0.75))
        axis = np.eye(3)[rng.integers(3)] if rng.uniform() < 0.7 else _unit(rng.normal(size=3))
        kind = int(rng.choice(textures))
        return _Material(base, second, kind, float(rng.uniform(4.0, 14.0)), tuple(float(a) for a in axis))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------- object builders


def _table(rng, pal: _Palette) -> _Object:
    length, width, height = rng.uniform(1.0, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.72, 0.78)
    top = pal.material((_WOOD, _PLAIN, _NOISE), val=(0.4, 0.8))
    parts = [_box((length, width, 0.04), (0, 0, height - 0.02), top)]
    ix, iy = length / 2 - 0.07, width / 2 - 0.07
    parts += [_cylinder(0.03, height - 0.04, (sx * ix, sy * iy, 0), top.darker()) for sx in (-1, 1) for sy in (-1, 1)]
    return _Object("table", parts, (length / 2, width / 2), height, "free", surface=(height, length / 2 - 0.06, width / 2 - 0.06))


def _chair_factory(rng, pal: _Palette):
    """All chairs of a room are identical (shape and colour): the hard case for matching."""
    w, seat_h, back_h = rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.47), rng.uniform(0.38, 0.5)
    mat = pal.material((_PLAIN, _NOISE, _WOOD))
    legs = mat.darker(0.6)
    parts = [_box((w, w, 0.05), (0, 0, seat_h - 0.025), mat), _box((w, 0.04, back_h), (0, -w / 2 + 0.02, seat_h + back_h / 2), mat)]
    parts += [_box((0.04, 0.04, seat_h - 0.05), (sx * (w / 2 - 0.03), sy * (w / 2 - 0.03), (seat_h - 0.05) / 2), legs)
              for sx in (-1, 1) for sy in (-1, 1)]
    return lambda: _Object("chair", parts, (w / 2, w / 2), seat_h + back_h, "around", movable=True)


def _sofa(rng, pal: _Palette) -> _Object:
    length, depth = rng.uniform(1.6, 2.3), rng.uniform(0.85, 0.95)
    fabric = pal.material((_NOISE, _PLAIN, _CHECKER), val=(0.3, 0.7))
    cushion = replace(fabric, albedo=tuple(min(1.0, c * 1.15) for c in fabric.albedo))
    arm, n_seats = 0.16, int(rng.integers(2, 4))
    parts = [_box((length, depth, 0.3), (0, 0, 0.22), fabric),
             _box((length, 0.2, 0.78), (0, -depth / 2 + 0.1, 0.46), fabric)]
    parts += [_box((arm, depth, 0.55), (sx * (length / 2 - arm / 2), 0, 0.345), fabric) for sx in (-1, 1)]
    parts += [_cylinder(0.03, 0.07, (sx * (length / 2 - 0.08), sy * (depth / 2 - 0.08), 0), fabric.darker(0.3))
              for sx in (-1, 1) for sy in (-1, 1)]
    seat_w = (length - 2 * arm) / n_seats
    parts += [_box((seat_w - 0.02, depth - 0.24, 0.12), (-length / 2 + arm + (k + 0.5) * seat_w, 0.1, 0.43), cushion)
              for k in range(n_seats)]
    return _Object("sofa", parts, (length / 2, depth / 2), 0.85, "wall")


def _bookcase(rng, pal: _Palette) -> _Object:
    width, depth, height = rng.uniform(0.8, 1.2), rng.uniform(0.3, 0.36), rng.uniform(1.5, 2.0)
    wood, t, n = pal.material((_WOOD, _PLAIN), val=(0.3, 0.75)), 0.025, int(rng.integers(4, 6))
    parts = [_box((t, depth, height), (sx * (width / 2 - t / 2), 0, height / 2), wood) for sx in (-1, 1)]
    parts.append(_box((width, 0.01, height), (0, -depth / 2 + 0.005, height / 2), wood.darker(0.8)))
    pitch = (height - t) / n
    parts += [_box((width - 2 * t, depth - 0.01, t), (0, 0.005, t / 2 + k * pitch), wood) for k in range(n + 1)]
    for k in range(n):
        parts += _books(rng, pal, width / 2 - t - 0.01, (k * pitch + t, pitch - t - 0.03), depth)
    return _Object("bookcase", parts, (width / 2, depth / 2), height, "wall")


def _books(rng, pal: _Palette, half_width: float, shelf: tuple[float, float], depth: float) -> list[_Part]:
    """Upright books side by side on one shelf (z from ``shelf[0]``, at most ``shelf[1]`` tall)."""
    parts, x, fill = [], -half_width, rng.uniform(0.3, 0.9)
    while True:
        w = rng.uniform(0.02, 0.05)
        if x + w > half_width:
            return parts
        if rng.uniform() < fill:
            h, d = shelf[1] * rng.uniform(0.6, 0.95), rng.uniform(0.15, min(0.24, depth - 0.04))
            mat = pal.material((_PLAIN, _STRIPES), hue=rng.uniform(), val=(0.25, 0.85))
            parts.append(_box((w, d, h), (x + w / 2, -depth / 2 + 0.01 + d / 2, shelf[0] + h / 2), mat))
        x += w + 0.002


def _floor_lamp(rng, pal: _Palette) -> _Object:
    height, shade_r, shade_h = rng.uniform(1.5, 1.8), rng.uniform(0.17, 0.22), rng.uniform(0.26, 0.32)
    metal = _Material((0.25, 0.25, 0.27), (0.25, 0.25, 0.27))
    shade = pal.material((_PLAIN, _NOISE), sat=(0.1, 0.5), val=(0.7, 0.95))
    parts = [_cylinder(0.14, 0.03, (0, 0, 0), metal), _cylinder(0.015, height - shade_h, (0, 0, 0.03), metal),
             _cylinder(shade_r, shade_h, (0, 0, height - shade_h), shade)]
    return _Object("floor lamp", parts, (shade_r, shade_r), height, "wall", movable=True)


def _plant(rng, pal: _Palette) -> _Object:
    pot_r, pot_h = rng.uniform(0.12, 0.2), rng.uniform(0.25, 0.4)
    pot = pal.material((_PLAIN, _STRIPES, _NOISE))
    parts = [_cylinder(pot_r, pot_h, (0, 0, 0), pot), _cylinder(0.015, 0.25, (0, 0, pot_h), _Material((0.3, 0.22, 0.1), (0.3, 0.22, 0.1)))]
    leaf = pal.material((_NOISE,), sat=(0.5, 0.85), val=(0.25, 0.6), hue=rng.uniform(0.22, 0.4))
    spread, top = pot_r, pot_h
    for _ in range(int(rng.integers(4, 8))):
        r = rng.uniform(0.1, 0.2)
        off = rng.uniform(-0.12, 0.12, 2)
        z = pot_h + r + rng.uniform(0.02, 0.45)
        parts.append(_sphere(r, (off[0], off[1], z), leaf))
        spread, top = max(spread, float(np.abs(off).max()) + r), max(top, z + r)
    return _Object("potted plant", parts, (spread, spread), top, "wall", movable=True)


def _cabinet(rng, pal: _Palette) -> _Object:
    width, depth, height = rng.uniform(0.8, 1.4), rng.uniform(0.4, 0.5), rng.uniform(0.55, 0.85)
    body = pal.material((_PLAIN, _WOOD, _NOISE))
    handle = _Material((0.7, 0.7, 0.72), (0.7, 0.7, 0.72))
    parts = [_box((width, depth, height - 0.06), (0, 0, 0.03 + (height - 0.06) / 2), body),
             _box((width - 0.04, depth - 0.04, 0.06), (0, 0, 0.03), body.darker(0.4)),
             _box((width + 0.02, depth + 0.02, 0.03), (0, 0, height - 0.015), body.darker(0.8))]
    parts += [_box((0.12, 0.02, 0.02), (sx * width / 4, depth / 2 + 0.01, height - 0.12), handle) for sx in (-1, 1)]
    return _Object("cabinet", parts, (width / 2 + 0.01, depth / 2 + 0.02), height, "wall", surface=(height, width / 2 - 0.03, depth / 2 - 0.03))


def _tv(rng, pal: _Palette) -> _Object:
    width, height = rng.uniform(0.7, 1.0), rng.uniform(0.42, 0.6)
    black = _Material((0.04, 0.04, 0.05), (0.08, 0.09, 0.12), _NOISE, 3.0)
    parts = [_box((0.3, 0.2, 0.02), (0, 0, 0.01), black), _box((0.05, 0.04, 0.12), (0, -0.03, 0.08), black),
             _box((width, 0.05, height), (0, -0.03, 0.14 + height / 2), black)]
    return _Object("tv", parts, (width / 2, 0.1), 0.14 + height, "surface")


def _item(rng, pal: _Palette) -> _Object:
    """A small object on a table or cabinet: cup, bowl, book, box or vase."""
    kind = str(rng.choice(["cup", "bowl", "book", "box", "vase"]))
    mat = pal.material((_PLAIN, _STRIPES, _CHECKER, _NOISE))
    if kind == "cup":
        r, h = rng.uniform(0.035, 0.05), rng.uniform(0.08, 0.12)
        return _Object(kind, [_cylinder(r, h, (0, 0, 0), mat)], (r, r), h, "surface", movable=True)
    if kind == "bowl":
        r = rng.uniform(0.07, 0.11)
        return _Object(kind, [_sphere(r, (0, 0, 0.45 * r), mat, squash=0.45)], (r, r), 0.9 * r, "surface", movable=True)
    if kind == "vase":
        r, h = rng.uniform(0.04, 0.07), rng.uniform(0.18, 0.3)
        parts = [_cylinder(r, h, (0, 0, 0), mat), _cone(r * 1.4, 0.06, (0, 0, h - 0.01), mat)]
        return _Object(kind, parts, (1.4 * r, 1.4 * r), h + 0.05, "surface", movable=True)
    size = rng.uniform([0.15, 0.11, 0.02], [0.25, 0.17, 0.05]) if kind == "book" else rng.uniform(0.12, 0.3, 3)
    return _Object(kind, [_box(size, (0, 0, size[2] / 2), mat)], (size[0] / 2, size[1] / 2), float(size[2]), "surface", movable=True)


def _picture(rng, pal: _Palette) -> _Object:
    """Frame plus canvas; the object frame's y = -0.015 plane is the wall."""
    width, height = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8)
    frame = pal.material((_PLAIN,), val=(0.1, 0.5))
    canvas = pal.material((_STRIPES, _CHECKER, _NOISE, _WOOD), sat=(0.4, 0.9), val=(0.5, 0.95), contrast_hue=True)
    parts = [_box((width, 0.025, height), (0, -0.0025, height / 2), frame),
             _box((width - 0.06, 0.03, height - 0.06), (0, 0, height / 2), canvas)]
    return _Object("picture", parts, (width / 2, 0.015), height, "picture")


# --------------------------------------------------------------------------- footprints


def _corners(rects: np.ndarray) -> np.ndarray:
    """(..., 5) rects (x, y, yaw, hx, hy) -> (..., 4, 2) corners."""
    c, s = np.cos(rects[..., 2]), np.sin(rects[..., 2])
    ux = np.stack([c, s], -1) * rects[..., 3:4]
    uy = np.stack([-s, c], -1) * rects[..., 4:5]
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float)
    return rects[..., None, :2] + signs[:, :1] * ux[..., None, :] + signs[:, 1:] * uy[..., None, :]


def _rects_overlap(rect: np.ndarray, others: np.ndarray, margin: float) -> np.ndarray:
    """(M,) whether ``rect`` grown by ``margin`` overlaps each of ``others`` (separating axes)."""
    if len(others) == 0:
        return np.zeros(0, bool)
    grown = rect + np.array([0, 0, 0, margin, margin])
    ca, cb = _corners(grown), _corners(others)  # (4, 2), (M, 4, 2)
    def axes(r):
        c, s = np.cos(r[..., 2]), np.sin(r[..., 2])
        return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)
    ax = np.concatenate([np.broadcast_to(axes(grown), (len(others), 2, 2)), axes(others)], 1)  # (M, 4, 2)
    pa, pb = np.einsum("mad,kd->mak", ax, ca), np.einsum("mad,mkd->mak", ax, cb)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def _inside_room(rect: np.ndarray, size, margin: float = 0.0) -> bool:
    half = np.asarray(size[:2]) / 2 - margin
    return bool((np.abs(_corners(rect)) <= half).all())


def _distance_to_rects(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """(N,) distance of each (N, 2) point to the nearest footprint (inf when there is none)."""
    if len(rects) == 0:
        return np.full(len(points), np.inf)
    d = points[:, None, :] - rects[None, :, :2]
    c, s = np.cos(rects[:, 2]), np.sin(rects[:, 2])
    qx, qy = np.abs(d[..., 0] * c + d[..., 1] * s), np.abs(-d[..., 0] * s + d[..., 1] * c)
    return np.hypot(np.maximum(qx - rects[:, 3], 0), np.maximum(qy - rects[:, 4], 0)).min(1)


# --------------------------------------------------------------------------- layout


class _Layout:
    """The objects placed in one room and rejection sampling of new poses among them."""

    def __init__(self, size, rng: np.random.Generator, objects=()):
        self.size, self.rng, self.objects = tuple(size), rng, list(objects)

    def floor_rects(self, exclude: int = -1) -> np.ndarray:
        rects = [o.rect() for o in self.objects if o.placement in _FLOOR_MODES and o.id != exclude]
        return np.array(rects).reshape(-1, 5)

    def fits(self, obj: _Object, pose, on: int | None) -> bool:
        """Whether ``obj`` at ``pose`` stays in the room and clear of every other object."""
        rect = np.array([pose[0], pose[1], pose[3], *obj.half])
        others = [o for o in self.objects if o is not obj and (o.id != obj.id or obj.id == 0)]
        if obj.placement == "surface":
            return self._fits_surface(rect, on, others)
        if not _inside_room(rect, self.size, 0.001):
            return False
        if obj.placement == "picture":
            # Not behind (nor into) anything standing in front of it and taller than its lower edge.
            strip = rect.copy()
            strip[:2] += 0.25 * np.array([-math.sin(pose[3]), math.cos(pose[3])])
            strip[4] = 0.26
            tall = [o.rect() for o in others if o.placement in _FLOOR_MODES and o.height > pose[2] - 0.02]
            pics = [o.rect() for o in others if o.placement == "picture"]
            return not (_rects_overlap(strip, np.array(tall).reshape(-1, 5), 0).any()
                        or _rects_overlap(rect, np.array(pics).reshape(-1, 5), 0.1).any())
        blockers = [o.rect() for o in others if o.placement in _FLOOR_MODES or (o.placement == "picture" and o.pose[2] < obj.height + 0.02)]
        return not _rects_overlap(rect, np.array(blockers).reshape(-1, 5), _GAP).any()

    def _fits_surface(self, rect: np.ndarray, on: int | None, others: list[_Object]) -> bool:
        support = next((o for o in self.objects if o.id == on), None)
        if support is None or support.surface is None:
            return False
        local = (_corners(rect) - support.pose[:2]) @ _rot2(support.pose[3])  # into the support's frame
        if (np.abs(local) > support.surface[1:]).any():
            return False
        neighbours = [o.rect() for o in others if o.on == on]
        return not _rects_overlap(rect, np.array(neighbours).reshape(-1, 5), 0.03).any()

    def place(self, obj: _Object, tries: int = 80, away_from: np.ndarray | None = None, modes=None) -> bool:
        """Find a pose for ``obj`` (at least 0.6 m from ``away_from`` when given) and keep it."""
        for _ in range(tries):
            mode = str(self.rng.choice(modes)) if modes else obj.placement
            sample = self._sample(obj, mode)
            if sample is None or not self.fits(obj, *sample):
                continue
            if away_from is not None and np.linalg.norm(_centre(replace(obj, pose=sample[0])) - away_from) < 0.6:
                continue
            obj.pose, obj.on = sample
            if obj not in self.objects:
                obj.id = obj.id or len(self.objects) + 1  # provisional: supports are referred to by id
                self.objects.append(obj)
            return True
        return False

    def _sample(self, obj: _Object, mode: str):
        """A candidate (pose, support id) for ``mode``, or None when the mode has no candidate."""
        rng, (lx, ly, _) = self.rng, self.size
        if mode in ("wall", "picture"):
            return self._sample_wall(obj, mode)
        if mode == "free":
            hx, hy = lx / 2 - 0.3 - max(obj.half), ly / 2 - 0.3 - max(obj.half)
            if hx <= 0 or hy <= 0:
                return None
            yaw = rng.integers(4) * math.pi / 2 + rng.normal(0, 0.05) if obj.category == "table" else rng.uniform(0, 2 * math.pi)
            return (rng.uniform(-hx, hx), rng.uniform(-hy, hy), 0.0, yaw), None
        if mode == "around":
            return self._sample_around(obj)
        supports = [o for o in self.objects if o.surface is not None and (obj.category != "tv" or o.category == "cabinet")]
        if not supports:
            return None
        sup = supports[rng.integers(len(supports))]
        u = rng.uniform(-1, 1, 2) * np.maximum(np.asarray(sup.surface[1:]) - max(obj.half), 0)
        x, y = np.asarray(sup.pose[:2]) + _rot2(sup.pose[3]) @ u
        yaw = sup.pose[3] if obj.category == "tv" else rng.uniform(0, 2 * math.pi)
        return (float(x), float(y), sup.pose[2] + sup.surface[0], yaw), sup.id

    def _sample_wall(self, obj: _Object, mode: str):
        rng, (lx, ly, lz) = self.rng, self.size
        k = int(rng.integers(4))
        normal = np.array([(0, 1), (-1, 0), (0, -1), (1, 0)][k], float)  # into the room
        length = lx if k % 2 == 0 else ly
        span = length / 2 - obj.half[0] - _WALL_GAP
        if span <= 0:
            return None
        wall = -normal * np.array([lx, ly]) / 2
        tangent = np.array([-normal[1], normal[0]])
        offset = obj.half[1] + (0.002 if mode == "picture" else _WALL_GAP)
        x, y = wall + tangent * rng.uniform(-span, span) + normal * offset
        z = 0.0
        if mode == "picture":
            top = min(1.8, lz - 0.25 - obj.height)
            if top < 0.9:
                return None
            z = rng.uniform(0.9, top)
        return (float(x), float(y), z, math.atan2(-normal[0], normal[1])), None  # +y faces the room

    def _sample_around(self, obj: _Object):
        """A chair at a table side, facing the table."""
        rng = self.rng
        tables = [o for o in self.objects if o.category == "table"]
        if not tables:
            return self._sample(obj, "free")
        table = tables[rng.integers(len(tables))]
        k = int(rng.integers(4))
        n = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)][k], float)
        h_n, h_t = (table.half[0], table.half[1]) if k < 2 else (table.half[1], table.half[0])
        along = rng.uniform(-1, 1) * max(h_t - 0.3, 0)
        local = n * (h_n + obj.half[1] + 0.12) + np.array([-n[1], n[0]]) * along
        rot = _rot2(table.pose[3])
        x, y = np.asarray(table.pose[:2]) + rot @ local
        nw = rot @ n
        return (float(x), float(y), 0.0, math.atan2(nw[0], -nw[1])), None


def _rot2(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _centre(obj: _Object) -> np.ndarray:
    """(3,) centre of the object's axis-aligned bounding box, reference world."""
    v = obj.world_vertices()
    return (v.min(1) + v.max(1)) / 2


# --------------------------------------------------------------------------- the room


@dataclass
class _Room:
    size: tuple[float, float, float]
    structure: list[_Part]  # floor, walls, ceiling: mask id 0
    objects: list[_Object]


def _structure(rng, pal: _Palette, size) -> list[_Part]:
    lx, ly, lz = size
    # Floor tiles / planks of 12-25 cm: finer patterns alias into moire at a few metres.
    floor = replace(pal.material((_WOOD, _CHECKER), sat=(0.2, 0.5), val=(0.35, 0.7)), scale=float(rng.uniform(2.0, 4.0)))
    wall = pal.material((_PLAIN, _NOISE), sat=(0.03, 0.2), val=(0.75, 0.95))
    wall = replace(wall, albedo2=tuple(c * 0.93 for c in wall.albedo), scale=1.5)  # subtle blotches only
    ceiling = _Material((0.92, 0.92, 0.9), (0.92, 0.92, 0.9))
    big_x, big_y = lx + 0.4, ly + 0.4
    return [_box((big_x, big_y, 0.1), (0, 0, -0.05), floor), _box((big_x, big_y, 0.1), (0, 0, lz + 0.05), ceiling),
            _box((big_x, 0.1, lz), (0, -ly / 2 - 0.05, lz / 2), wall), _box((big_x, 0.1, lz), (0, ly / 2 + 0.05, lz / 2), wall),
            _box((0.1, big_y, lz), (-lx / 2 - 0.05, 0, lz / 2), wall), _box((0.1, big_y, lz), (lx / 2 + 0.05, 0, lz / 2), wall)]


def _furnish_room(rng: np.random.Generator) -> _Room:
    """12-25 objects: furniture mostly along walls, a table group in the room, items on top."""
    size = (float(rng.uniform(4.0, 7.0)), float(rng.uniform(3.5, 6.0)), float(rng.uniform(2.5, 3.0)))
    pal = _Palette(rng)
    structure = _structure(rng, pal, size)
    for _ in range(20):
        layout = _Layout(size, rng)
        _place_core(layout, rng, pal)
        target, fillers = int(rng.integers(12, 26)), (_item, _item, _item, _picture, _plant)
        for _ in range(60):
            if len(layout.objects) >= target:
                break
            layout.place(fillers[rng.integers(len(fillers))](rng, pal))
        if len(layout.objects) >= 12:
            break
    ids = rng.permutation(len(layout.objects)) + 1  # ids carry no hint of category or order
    for obj, new_id in zip(layout.objects, ids):
        obj.id = int(new_id)
    for obj in layout.objects:  # surface items refer to their support by its final id
        if obj.on is not None:
            obj.on = int(ids[obj.on - 1])
    return _Room(size, structure, layout.objects)


def _place_core(layout: _Layout, rng, pal: _Palette) -> None:
    """Big furniture first (it needs the most room), then chairs, lamps, plants, pictures."""
    plan = [_sofa(rng, pal)] + [_bookcase(rng, pal) for _ in range(rng.integers(1, 3))]
    if rng.uniform() < 0.6:
        plan.append(_cabinet(rng, pal))
    tables = [_table(rng, pal) for _ in range(rng.integers(1, 3))]
    if len(tables) == 2:
        tables[1].placement = "wall"
    chair = _chair_factory(rng, pal)
    plan += tables + [chair() for _ in range(rng.integers(2, 6))]
    plan += [_floor_lamp(rng, pal) for _ in range(rng.integers(1, 3))]
    plan += [_plant(rng, pal) for _ in range(rng.integers(1, 3))]
    plan += [_picture(rng, pal) for _ in range(rng.integers(1, 3))]
    if any(o.category == "cabinet" for o in plan) and rng.uniform() < 0.7:
        plan.append(_tv(rng, pal))
    plan += [_item(rng, pal) for _ in range(rng.integers(2, 4))]
    for obj in plan:
        if not layout.place(obj) and obj.placement == "wall":
            layout.place(obj, modes=("free",))


def _change_scene(rng: np.random.Generator, room: _Room, conf: SynthConfig) -> tuple[list[_Object], list[int], list[int]]:
    """The source scene: ``n_removed`` movable objects gone, ``n_moved`` others moved >= 0.6 m.

    Supports (tables, cabinets) never move, and at most 40 % of the objects change, so most of
    the room stays put and stays registrable.
    """
    budget = int(0.4 * len(room.objects))
    movable = [o.id for o in room.objects if o.movable]
    order = [int(i) for i in rng.permutation(movable)]
    removed = sorted(order[: min(conf.n_removed, budget)])
    objects = [replace(o) for o in room.objects if o.id not in removed]
    layout = _Layout(room.size, rng, objects)
    moved: list[int] = []
    for oid in order[len(removed):]:
        if len(moved) >= min(conf.n_moved, budget - len(removed)):
            break
        obj = next(o for o in objects if o.id == oid)
        modes = ("surface",) if obj.placement == "surface" else ("wall", "free", "around") if obj.category == "chair" else ("wall", "free")
        if layout.place(obj, tries=200, away_from=_centre(obj), modes=modes):
            moved.append(oid)
    return objects, sorted(moved), removed


# --------------------------------------------------------------------------- rendering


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
            raycaster.add_triangles(vertices, p.triangles.astype(np.uint32))
            rows.append((oid, p.material, pose))
    mats = [r[1] for r in rows]
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return _Scene(raycaster, np.array([r[0] for r in rows], np.int32), f32([m.albedo for m in mats]),
                  f32([m.albedo2 for m in mats]), np.array([m.texture for m in mats], np.int8),
                  f32([m.scale for m in mats]), f32([m.axis for m in mats]),
                  f32([(math.cos(r[2][3]), math.sin(r[2][3])) for r in rows]), f32([r[2][:3] for r in rows]))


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
    rays = np.empty((n, hw, 6), np.float32)
    rays[..., :3] = c2w[:, None, :3, 3]
    rays[..., 3:] = np.matmul(dirs_cam[None], c2w[:, :3, :3].transpose(0, 2, 1).astype(np.float32))
    rays = rays.reshape(-1, 6)
    out = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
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
        return self._bank[start:start + 3 * n_pixels].reshape(-1, 3)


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


# --------------------------------------------------------------------------- walks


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


# --------------------------------------------------------------------------- output


def _source_frame(rng: np.random.Generator, conf: SynthConfig) -> np.ndarray:
    """(4, 4) rigid G = [R_G, t_G]: the source world is ``s * G`` applied to the reference world."""
    while True:
        if conf.rotation == "full":
            q = _unit(rng.normal(size=4))  # uniform on SO(3)
            w, x, y, z = q
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        else:
            a = rng.uniform(-math.pi, math.pi)
            R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        if math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1))) >= _MIN_ROTATION_DEG:
            break
    G = np.eye(4)
    G[:3, :3] = R
    G[:3, 3] = _unit(rng.normal(size=3)) * rng.uniform(*conf.translation_m)
    return G


def _to_source(G: np.ndarray, scale: float, c2w: np.ndarray) -> np.ndarray:
    """Camera poses in the source world: rotation R_G R_c (still rigid), translation scaled."""
    out = G @ c2w
    out[..., :3, 3] *= scale
    return out


def _write_capture(bundle: Path, scene: _Scene, c2w: np.ndarray, conf: SynthConfig, rng, scale: float) -> np.ndarray:
    """Render and write every frame of one capture; returns (max_id + 1,) mask pixel counts.

    ``c2w`` is in the reference world (the scene's); depth is multiplied by ``scale`` on writing.
    """
    for sub in ("images", "depth", "masks"):
        (bundle / sub).mkdir(parents=True, exist_ok=True)
    K = _intrinsics(conf.width, conf.height, conf.fov_deg)
    dirs_cam = _pixel_directions(K, conf.width, conf.height)
    shape = (conf.height, conf.width)
    counts = np.zeros(int(scene.object_id.max()) + 1, np.int64)
    chunk = max(1, 1_500_000 // len(dirs_cam))  # ~1.5 M rays per cast keeps memory small
    noise = _NoiseBank(rng, 3 * chunk * len(dirs_cam), conf.image_noise)
    for start in range(0, len(c2w), chunk):
        hits = _cast(scene, c2w[start:start + chunk], dirs_cam)
        n = len(hits.depth) // len(dirs_cam)
        rgb = _shade(scene, hits, noise.take(len(hits.gid))).reshape(n, *shape, 3)
        masks = (np.take(scene.object_id, np.maximum(hits.gid, 0)) * (hits.gid >= 0)).reshape(n, *shape)
        depth = _corrupt_depth(hits.depth.reshape(n, *shape), rng, conf)
        counts += np.bincount(masks.ravel(), minlength=len(counts))
        for k in range(n):
            _write_frame(bundle, start + k, rgb[k], depth[k] * scale, masks[k], conf)
    return counts


def _write_frame(bundle: Path, index: int, rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, conf: SynthConfig) -> None:
    name = f"{index:06d}"
    image = Image.fromarray(rgb)
    if conf.image_format == "jpg":
        image.save(bundle / "images" / f"{name}.jpg", quality=conf.jpeg_quality)
    else:
        image.save(bundle / "images" / f"{name}.png", compress_level=1)
    mm = np.rint(depth_m * 1000.0)
    mm[mm > 65535] = 0
    # Low zlib levels: PNG compression would otherwise dominate the run time.
    Image.fromarray(mm.astype(np.uint16)).save(bundle / "depth" / f"{name}.png", compress_level=1)
    Image.fromarray(mask.astype(np.uint16)).save(bundle / "masks" / f"{name}.png", compress_level=1)


def _transforms(c2w_cv: np.ndarray, conf: SynthConfig, gravity: np.ndarray, metric: bool) -> dict[str, Any]:
    K = _intrinsics(conf.width, conf.height, conf.fov_deg)
    doc: dict[str, Any] = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": conf.width, "h": conf.height,
                           "depth_unit_scale_factor": 0.001, "metric": metric}
    if conf.gravity:
        doc["gravity"] = gravity.tolist()
    doc["frames"] = [{"file_path": f"images/{i:06d}.{conf.image_format}", "depth_file_path": f"depth/{i:06d}.png",
                      "mask_path": f"masks/{i:06d}.png", "transform_matrix": (c2w_cv[i] @ GL_TO_CV).tolist(),
                      "timestamp": i * FRAME_INTERVAL_S} for i in range(len(c2w_cv))]
    return doc


def _instances(objects: list[_Object], counts: np.ndarray) -> dict[str, str]:
    """id -> category for the objects that appear in the capture's masks."""
    return {str(o.id): o.category for o in sorted(objects, key=lambda o: o.id) if o.id < len(counts) and counts[o.id] > 0}


def _ground_truth(seed: int, conf: SynthConfig, room: _Room, src_objects, changes, G, counts, overlap) -> dict[str, Any]:
    moved, removed = changes
    s = conf.source_scale
    S = np.diag([s, s, s, 1.0]) @ G  # reference world -> source world
    T = np.eye(4)
    T[:3, :3] = G[:3, :3].T / s
    T[:3, 3] = -G[:3, :3].T @ G[:3, 3]
    src = {o.id: o for o in src_objects}
    objects = []
    box = lambda v: None if v is None else [v.min(1).tolist(), v.max(1).tolist()]  # noqa: E731
    for o in sorted(room.objects, key=lambda o: o.id):
        v_ref = o.world_vertices()
        v_src = S[:3, :3] @ src[o.id].world_vertices() + S[:3, 3:] if o.id in src else None
        # One centre per object state, taken in the reference world (z up) and mapped: an AABB
        # centre taken in the rotated source frame would not be the same point.
        c_src = (S[:3, :3] @ _centre(src[o.id]) + S[:3, 3]).tolist() if o.id in src else None
        objects.append({"id": o.id, "category": o.category, "in_reference": True, "in_source": o.id in src,
                        "moved": o.id in moved, "removed": o.id in removed,
                        "center_reference": _centre(o).tolist(), "center_source": c_src,
                        "aabb_reference": box(v_ref), "aabb_source": box(v_src),
                        "pixels_reference": int(counts[0][o.id]), "pixels_source": int(counts[1][o.id]) if o.id in src else 0})
    return {"version": GT_VERSION, "seed": seed, "config": conf.model_dump(mode="json"), "T_ref_src": T.tolist(),
            "scale_ref_src": 1.0 / s, "objects": objects, "moved": moved, "removed": removed,
            "up_reference": [0.0, 0.0, 1.0], "up_source": (G[:3, :3] @ [0.0, 0.0, 1.0]).tolist(),
            "room_size": list(room.size), "overlap": {"target": conf.overlap, "measured": overlap[0], "yaw_offset_deg": overlap[1]}}


def _reuse_or_clear(out: Path, seed: int, conf: SynthConfig, overwrite: bool) -> dict[str, Any] | None:
    """The finished pair already in ``out`` for this (seed, conf), else make room for a new one."""
    gt_path = out / "gt.json"
    if gt_path.is_file() and not overwrite:
        gt = json.loads(gt_path.read_text())
        if gt.get("version") == GT_VERSION and gt.get("seed") == seed and gt.get("config") == json.loads(json.dumps(conf.model_dump(mode="json"))):
            return gt
    stale = [p for p in (out / "reference", out / "source", gt_path) if p.exists()]
    if stale and not overwrite:
        raise FileExistsError(f"{out}: holds another (or an unfinished) synthetic pair; pass overwrite=True (CLI: --overwrite) to replace it")
    for p in stale:  # only the paths this module writes: OUT itself may hold other things
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    return None


def render_pair(out_dir: str | Path, seed: int, conf: SynthConfig | None = None, *, overwrite: bool = False) -> dict[str, Any]:
    """Render one synthetic pair into ``out_dir`` (reference/, source/, gt.json); returns gt.json.

    A finished pair with the same seed and configuration is reused (gt.json is written last,
    so its presence means the bundles are complete); anything else there needs ``overwrite``.
    """
    conf = conf or SynthConfig()
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    out = Path(out_dir)
    cached = _reuse_or_clear(out, seed, conf, overwrite)
    if cached is not None:
        return cached
    # Independent streams: changing how one step draws numbers leaves the others unchanged.
    rng_room, rng_change, rng_walk, rng_frame, rng_ref, rng_src = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6))
    room = _furnish_room(rng_room)
    src_objects, moved, removed = _change_scene(rng_change, room, conf)
    scenes = (_build_scene(room.structure, room.objects), _build_scene(room.structure, src_objects))
    ref_walk, src_walk, shared, shift = _choose_walks(rng_walk, room, src_objects, scenes, conf)
    G = _source_frame(rng_frame, conf)
    counts_ref = _write_capture(out / "reference", scenes[0], ref_walk, conf, rng_ref, 1.0)
    counts_src = _write_capture(out / "source", scenes[1], src_walk, conf, rng_src, conf.source_scale)
    down = np.array([0.0, 0.0, -1.0])
    write_json(out / "reference" / "transforms.json", _transforms(ref_walk, conf, down, True))
    write_json(out / "source" / "transforms.json", _transforms(_to_source(G, conf.source_scale, src_walk), conf, G[:3, :3] @ down, conf.source_scale == 1.0))
    write_json(out / "reference" / "instances.json", _instances(room.objects, counts_ref))
    write_json(out / "source" / "instances.json", _instances(src_objects, counts_src))
    gt = _ground_truth(seed, conf, room, src_objects, (moved, removed), G, (counts_ref, counts_src), (shared, shift))
    write_json(out / "gt.json", gt)
    return gt


def main_synth(out: str | Path, seed: int, overwrite: bool = False, **overrides: Any) -> dict[str, Any]:
    """CLI entry (``prose synth OUT --seed N``): ``overrides`` are SynthConfig fields."""
    return render_pair(out, seed, validate(SynthConfig, overrides, "synth configuration"), overwrite=overwrite)
