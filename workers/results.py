"""The job-level outputs written by the ``finalize`` stage: the result document (the same
``prose.result/1`` document ``prose register`` prints), the scan summary and PLY clouds."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from prose.io.artifacts import write_json
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.pipeline import ParsedCapture
from prose.io.result import build_result, graph_in_capture_frame
from prose.io.stage_io import load_capture_meta, load_correspondences
from workers.stages import ROLES, StageContext

#: Result-document timing names of the capture stages (``load`` is what the CLI calls decode).
_TIMING_NAMES = {"decode": "load", "geometry": "geometry", "listing": "listing", "segmentation": "segmentation",
                 "fusion": "fusion"}


class _StoredRegistration:
    """``registration.json`` seen through the attributes :func:`prose.io.result.build_result` reads."""

    def __init__(self, doc: dict):
        self._doc = doc
        self.transform = np.asarray(doc["transform"], float)
        self.scale = float(doc["scale"])
        self.valid = bool(doc["valid"])
        self.reason = doc["reason"]

    def to_json(self) -> dict:
        return self._doc


def timings(job: dict) -> dict:
    """Per-stage seconds from the job's progress, in the layout of the CLI's ``timings_s``."""
    out: dict = {}
    for entry in job["progress"]:
        if entry.get("duration_s") is None or entry.get("skipped"):
            continue
        if entry["role"] is None:
            if entry["stage"] != "finalize":
                out[entry["stage"]] = entry["duration_s"]
        else:
            name = _TIMING_NAMES.get(entry["stage"], entry["stage"])
            out.setdefault(entry["role"], {})[name] = entry["duration_s"]
    out["total"] = round(time.time() - float(job["created_at_ts"]), 4)
    return out


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY of (N, 3) float32 points with (N, 3) uint8 colours (atomic)."""
    import os
    import tempfile

    rec = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        rec[axis] = points[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        rec[c] = colors[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(rec.tobytes())
    os.replace(tmp, path)


def finalize_registration(ctx: StageContext) -> None:
    parsed = {}
    for role in ROLES:
        geo = Geometry.load(ctx.inputs("geometry", role))
        parsed[role] = ParsedCapture(load_capture_meta(ctx.inputs("decode", role)), geo, None,
                                     Fusion.load(ctx.inputs("fusion", role)))
        write_ply(ctx.out / f"{role}_cloud.ply", geo.down_points / np.float32(geo.capture_scale), geo.down_colors)
        write_json(ctx.out / f"{role}_scene_graph.json", graph_in_capture_frame(parsed[role]))
    reg_dir = ctx.inputs("registration", None)
    corr = load_correspondences(reg_dir)
    reg = _StoredRegistration(json.loads((reg_dir / "registration.json").read_text()))
    document = build_result(ctx.conf, parsed["reference"], parsed["source"], corr, reg, timings(ctx.job))
    write_json(ctx.out / "correspondence.json", corr.to_json())
    write_json(ctx.out / "registration.json", reg.to_json())
    write_json(ctx.out / "result.json", document)
    # The VLM matcher's Set-of-Marks images (grids, context frames, verification pairs), when it ran.
    for image in sorted((ctx.inputs("correspondence", None) / "correspondence").glob("*.jpg")):
        shutil.copyfile(image, ctx.out / f"set_of_marks_{image.name}")
    ctx.info.update(valid=document["valid"])


def finalize_scan(ctx: StageContext) -> None:
    geo = Geometry.load(ctx.inputs("geometry", "reference"))
    fused = Fusion.load(ctx.inputs("fusion", "reference"))
    meta = load_capture_meta(ctx.inputs("decode", "reference"))
    graph = graph_in_capture_frame(ParsedCapture(meta, geo, None, fused))
    write_ply(ctx.out / "reference_cloud.ply", geo.down_points / np.float32(geo.capture_scale), geo.down_colors)
    write_json(ctx.out / "reference_scene_graph.json", graph)
    write_json(ctx.out / "scan.json", {
        "scene_graph": graph,
        "input": {"kind": meta.kind, "n_frames": meta.n_frames, "image_size": list(meta.image_size),
                  "metric": meta.metric, "n_points_downsampled": int(len(geo.down_points)), "fusion": fused.stats},
    })
