"""Ground-truth objects built from open3d primitives: materials (albedo pairs mixed by a procedural
texture), parts, the :class:`_Object` record and one builder per furniture category."""

from __future__ import annotations

import colorsys
import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

_PLAIN, _STRIPES, _CHECKER, _NOISE, _WOOD = range(5)


def _triple(values: Iterable[float]) -> tuple[float, float, float]:
    """Three floats (an RGB colour, an axis) as the triple a :class:`_Material` holds."""
    a, b, c = (float(v) for v in values)
    return a, b, c


@dataclass(frozen=True)
class _Material:
    """Albedo mixed with ``albedo2`` by a procedural texture of ``scale`` cycles per metre."""

    albedo: tuple[float, float, float]
    albedo2: tuple[float, float, float]
    texture: int = _PLAIN
    scale: float = 8.0
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def darker(self, factor: float = 0.55) -> _Material:
        dark = _triple(float(c) * factor for c in self.albedo)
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
        return (
            _pose_matrix(self.pose)[:3] @ np.vstack([np.c_[p.vertices, np.ones(len(p.vertices))] for p in self.parts]).T
        )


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

    def material(
        self,
        textures=(_PLAIN, _STRIPES, _CHECKER, _NOISE, _WOOD),
        sat=(0.35, 0.75),
        val=(0.35, 0.85),
        hue: float | None = None,
        contrast_hue: bool = False,
    ) -> _Material:
        rng = self._rng
        base = self.colour(sat, val, hue)
        h, s, v = colorsys.rgb_to_hsv(*base)
        h2 = rng.uniform() if contrast_hue else h + rng.uniform(-0.04, 0.04)
        second = colorsys.hsv_to_rgb(h2 % 1.0, min(1.0, s * rng.uniform(0.6, 1.2)), v * rng.uniform(0.45, 0.75))
        axis = np.eye(3)[rng.integers(3)] if rng.uniform() < 0.7 else _unit(rng.normal(size=3))
        kind = int(rng.choice(textures))
        return _Material(base, second, kind, float(rng.uniform(4.0, 14.0)), _triple(axis))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------- object builders


def _table(rng, pal: _Palette) -> _Object:
    length, width, height = rng.uniform(1.0, 1.8), rng.uniform(0.6, 1.0), rng.uniform(0.72, 0.78)
    top = pal.material((_WOOD, _PLAIN, _NOISE), val=(0.4, 0.8))
    parts = [_box((length, width, 0.04), (0, 0, height - 0.02), top)]
    ix, iy = length / 2 - 0.07, width / 2 - 0.07
    parts += [_cylinder(0.03, height - 0.04, (sx * ix, sy * iy, 0), top.darker()) for sx in (-1, 1) for sy in (-1, 1)]
    return _Object(
        "table", parts, (length / 2, width / 2), height, "free", surface=(height, length / 2 - 0.06, width / 2 - 0.06)
    )


def _chair_factory(rng, pal: _Palette):
    """All chairs of a room are identical (shape and colour): the hard case for matching."""
    w, seat_h, back_h = rng.uniform(0.42, 0.5), rng.uniform(0.43, 0.47), rng.uniform(0.38, 0.5)
    mat = pal.material((_PLAIN, _NOISE, _WOOD))
    legs = mat.darker(0.6)
    parts = [
        _box((w, w, 0.05), (0, 0, seat_h - 0.025), mat),
        _box((w, 0.04, back_h), (0, -w / 2 + 0.02, seat_h + back_h / 2), mat),
    ]
    parts += [
        _box((0.04, 0.04, seat_h - 0.05), (sx * (w / 2 - 0.03), sy * (w / 2 - 0.03), (seat_h - 0.05) / 2), legs)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return lambda: _Object("chair", parts, (w / 2, w / 2), seat_h + back_h, "around", movable=True)


def _sofa(rng, pal: _Palette) -> _Object:
    length, depth = rng.uniform(1.6, 2.3), rng.uniform(0.85, 0.95)
    fabric = pal.material((_NOISE, _PLAIN, _CHECKER), val=(0.3, 0.7))
    cushion = replace(fabric, albedo=_triple(min(1.0, c * 1.15) for c in fabric.albedo))
    arm, n_seats = 0.16, int(rng.integers(2, 4))
    parts = [
        _box((length, depth, 0.3), (0, 0, 0.22), fabric),
        _box((length, 0.2, 0.78), (0, -depth / 2 + 0.1, 0.46), fabric),
    ]
    parts += [_box((arm, depth, 0.55), (sx * (length / 2 - arm / 2), 0, 0.345), fabric) for sx in (-1, 1)]
    parts += [
        _cylinder(0.03, 0.07, (sx * (length / 2 - 0.08), sy * (depth / 2 - 0.08), 0), fabric.darker(0.3))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    seat_w = (length - 2 * arm) / n_seats
    parts += [
        _box((seat_w - 0.02, depth - 0.24, 0.12), (-length / 2 + arm + (k + 0.5) * seat_w, 0.1, 0.43), cushion)
        for k in range(n_seats)
    ]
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
    parts: list[_Part] = []
    x, fill = -half_width, rng.uniform(0.3, 0.9)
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
    parts = [
        _cylinder(0.14, 0.03, (0, 0, 0), metal),
        _cylinder(0.015, height - shade_h, (0, 0, 0.03), metal),
        _cylinder(shade_r, shade_h, (0, 0, height - shade_h), shade),
    ]
    return _Object("floor lamp", parts, (shade_r, shade_r), height, "wall", movable=True)


def _plant(rng, pal: _Palette) -> _Object:
    pot_r, pot_h = rng.uniform(0.12, 0.2), rng.uniform(0.25, 0.4)
    pot = pal.material((_PLAIN, _STRIPES, _NOISE))
    parts = [
        _cylinder(pot_r, pot_h, (0, 0, 0), pot),
        _cylinder(0.015, 0.25, (0, 0, pot_h), _Material((0.3, 0.22, 0.1), (0.3, 0.22, 0.1))),
    ]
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
    parts = [
        _box((width, depth, height - 0.06), (0, 0, 0.03 + (height - 0.06) / 2), body),
        _box((width - 0.04, depth - 0.04, 0.06), (0, 0, 0.03), body.darker(0.4)),
        _box((width + 0.02, depth + 0.02, 0.03), (0, 0, height - 0.015), body.darker(0.8)),
    ]
    parts += [_box((0.12, 0.02, 0.02), (sx * width / 4, depth / 2 + 0.01, height - 0.12), handle) for sx in (-1, 1)]
    return _Object(
        "cabinet",
        parts,
        (width / 2 + 0.01, depth / 2 + 0.02),
        height,
        "wall",
        surface=(height, width / 2 - 0.03, depth / 2 - 0.03),
    )


def _tv(rng, pal: _Palette) -> _Object:
    width, height = rng.uniform(0.7, 1.0), rng.uniform(0.42, 0.6)
    black = _Material((0.04, 0.04, 0.05), (0.08, 0.09, 0.12), _NOISE, 3.0)
    parts = [
        _box((0.3, 0.2, 0.02), (0, 0, 0.01), black),
        _box((0.05, 0.04, 0.12), (0, -0.03, 0.08), black),
        _box((width, 0.05, height), (0, -0.03, 0.14 + height / 2), black),
    ]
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
    return _Object(
        kind,
        [_box(size, (0, 0, size[2] / 2), mat)],
        (size[0] / 2, size[1] / 2),
        float(size[2]),
        "surface",
        movable=True,
    )


def _picture(rng, pal: _Palette) -> _Object:
    """Frame plus canvas; the object frame's y = -0.015 plane is the wall."""
    width, height = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8)
    frame = pal.material((_PLAIN,), val=(0.1, 0.5))
    canvas = pal.material((_STRIPES, _CHECKER, _NOISE, _WOOD), sat=(0.4, 0.9), val=(0.5, 0.95), contrast_hue=True)
    parts = [
        _box((width, 0.025, height), (0, -0.0025, height / 2), frame),
        _box((width - 0.06, 0.03, height - 0.06), (0, 0, height / 2), canvas),
    ]
    return _Object("picture", parts, (width / 2, 0.015), height, "picture")
