"""Footprints on the floor (rotated rectangles) and :class:`_Layout`, the rejection sampling of
object poses that keeps objects inside the room and clear of one another."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from prose.eval.synth.objects import _Object

_GAP = 0.05  # free floor kept between footprints, so objects never touch or interpenetrate
_WALL_GAP = 0.04  # furniture stands this far from its wall (pictures protrude only 3.5 cm)
_FLOOR_MODES = ("wall", "free", "around")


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
            return not (
                _rects_overlap(strip, np.array(tall).reshape(-1, 5), 0).any()
                or _rects_overlap(rect, np.array(pics).reshape(-1, 5), 0.1).any()
            )
        blockers = [
            o.rect()
            for o in others
            if o.placement in _FLOOR_MODES or (o.placement == "picture" and o.pose[2] < obj.height + 0.02)
        ]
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
            yaw = (
                rng.integers(4) * math.pi / 2 + rng.normal(0, 0.05)
                if obj.category == "table"
                else rng.uniform(0, 2 * math.pi)
            )
            return (rng.uniform(-hx, hx), rng.uniform(-hy, hy), 0.0, yaw), None
        if mode == "around":
            return self._sample_around(obj)
        supports = [
            o for o in self.objects if o.surface is not None and (obj.category != "tv" or o.category == "cabinet")
        ]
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
