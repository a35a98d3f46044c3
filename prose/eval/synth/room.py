"""One furnished room per seed (structure, 12-25 objects, ids shuffled) and the source scene
derived from it (objects moved and removed)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from prose.eval.synth.config import SynthConfig
from prose.eval.synth.layout import _centre, _Layout
from prose.eval.synth.objects import (
    _CHECKER,
    _NOISE,
    _PLAIN,
    _WOOD,
    _bookcase,
    _box,
    _cabinet,
    _chair_factory,
    _floor_lamp,
    _item,
    _Material,
    _Object,
    _Palette,
    _Part,
    _picture,
    _plant,
    _sofa,
    _table,
    _triple,
    _tv,
)


@dataclass
class _Room:
    size: tuple[float, float, float]
    structure: list[_Part]  # floor, walls, ceiling: mask id 0
    objects: list[_Object]


def _structure(rng, pal: _Palette, size) -> list[_Part]:
    lx, ly, lz = size
    # Floor tiles / planks of 12-25 cm: finer patterns alias into moire at a few metres.
    floor = replace(
        pal.material((_WOOD, _CHECKER), sat=(0.2, 0.5), val=(0.35, 0.7)), scale=float(rng.uniform(2.0, 4.0))
    )
    wall = pal.material((_PLAIN, _NOISE), sat=(0.03, 0.2), val=(0.75, 0.95))
    wall = replace(wall, albedo2=_triple(c * 0.93 for c in wall.albedo), scale=1.5)  # subtle blotches only
    ceiling = _Material((0.92, 0.92, 0.9), (0.92, 0.92, 0.9))
    big_x, big_y = lx + 0.4, ly + 0.4
    return [
        _box((big_x, big_y, 0.1), (0, 0, -0.05), floor),
        _box((big_x, big_y, 0.1), (0, 0, lz + 0.05), ceiling),
        _box((big_x, 0.1, lz), (0, -ly / 2 - 0.05, lz / 2), wall),
        _box((big_x, 0.1, lz), (0, ly / 2 + 0.05, lz / 2), wall),
        _box((0.1, big_y, lz), (-lx / 2 - 0.05, 0, lz / 2), wall),
        _box((0.1, big_y, lz), (lx / 2 + 0.05, 0, lz / 2), wall),
    ]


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


def _change_scene(
    rng: np.random.Generator, room: _Room, conf: SynthConfig
) -> tuple[list[_Object], list[int], list[int]]:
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
    for oid in order[len(removed) :]:
        if len(moved) >= min(conf.n_moved, budget - len(removed)):
            break
        obj = next(o for o in objects if o.id == oid)
        modes = (
            ("surface",)
            if obj.placement == "surface"
            else ("wall", "free", "around")
            if obj.category == "chair"
            else ("wall", "free")
        )
        if layout.place(obj, tries=200, away_from=_centre(obj), modes=modes):
            moved.append(oid)
    return objects, sorted(moved), removed
