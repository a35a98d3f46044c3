"""The entry points: :func:`render_pair` (one pair, reused when already rendered) and
:func:`main_synth` (the CLI's ``prose synth``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import validate
from prose.eval.synth.bundle import _ground_truth, _instances, _source_frame, _to_source, _transforms, _write_capture
from prose.eval.synth.config import GT_VERSION, SynthConfig
from prose.eval.synth.render import _build_scene
from prose.eval.synth.room import _change_scene, _furnish_room
from prose.eval.synth.walks import _choose_walks
from prose.io.artifacts import write_json


def _reuse_or_clear(out: Path, seed: int, conf: SynthConfig, overwrite: bool) -> dict[str, Any] | None:
    """The finished pair already in ``out`` for this (seed, conf), else make room for a new one."""
    gt_path = out / "gt.json"
    if gt_path.is_file() and not overwrite:
        gt = json.loads(gt_path.read_text())
        if (
            gt.get("version") == GT_VERSION
            and gt.get("seed") == seed
            and gt.get("config") == json.loads(json.dumps(conf.model_dump(mode="json")))
        ):
            return gt
    stale = [p for p in (out / "reference", out / "source", gt_path) if p.exists()]
    if stale and not overwrite:
        raise FileExistsError(
            f"{out}: holds another (or an unfinished) synthetic pair; pass overwrite=True (CLI: --overwrite) to "
            "replace it"
        )
    for p in stale:  # only the paths this module writes: OUT itself may hold other things
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()
    return None


def render_pair(
    out_dir: str | Path, seed: int, conf: SynthConfig | None = None, *, overwrite: bool = False
) -> dict[str, Any]:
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
    rng_room, rng_change, rng_walk, rng_frame, rng_ref, rng_src = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)
    )
    room = _furnish_room(rng_room)
    src_objects, moved, removed = _change_scene(rng_change, room, conf)
    scenes = (_build_scene(room.structure, room.objects), _build_scene(room.structure, src_objects))
    ref_walk, src_walk, shared, shift = _choose_walks(rng_walk, room, src_objects, scenes, conf)
    G = _source_frame(rng_frame, conf)
    counts_ref = _write_capture(out / "reference", scenes[0], ref_walk, conf, rng_ref, 1.0)
    counts_src = _write_capture(out / "source", scenes[1], src_walk, conf, rng_src, conf.source_scale)
    down = np.array([0.0, 0.0, -1.0])
    write_json(out / "reference" / "transforms.json", _transforms(ref_walk, conf, down, True))
    write_json(
        out / "source" / "transforms.json",
        _transforms(_to_source(G, conf.source_scale, src_walk), conf, G[:3, :3] @ down, conf.source_scale == 1.0),
    )
    write_json(out / "reference" / "instances.json", _instances(room.objects, counts_ref))
    write_json(out / "source" / "instances.json", _instances(src_objects, counts_src))
    gt = _ground_truth(seed, conf, room, src_objects, (moved, removed), G, (counts_ref, counts_src), (shared, shift))
    write_json(out / "gt.json", gt)
    return gt


def main_synth(out: str | Path, seed: int, overwrite: bool = False, **overrides: Any) -> dict[str, Any]:
    """CLI entry (``prose synth OUT --seed N``): ``overrides`` are SynthConfig fields."""
    return render_pair(out, seed, validate(SynthConfig, overrides, "synth configuration"), overwrite=overwrite)
