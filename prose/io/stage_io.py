"""Save / load of the stage outputs that have no artifact class of their own, so that stages can
run in separate processes (the service's stage jobs): the decoded capture and the
correspondences.

Artifacts (docs/artifacts.md): ``capture.npz`` (images (F,H,W,3) uint8 and whichever of depths
(F,H,W) float32, intrinsics (F,3,3), cam_to_world (F,4,4), timestamps (F,), gravity (3,),
masks (F,H,W) int32 the capture has) + ``capture.json`` (name, path, kind, frame names,
instance names, metric, and which arrays are present).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from prose.io.artifacts import read_npz, write_json, write_npz
from prose.io.capture import Capture
from prose.stages.correspondence.matching import Correspondences, Match

SCHEMA_VERSION = 1
_CAPTURE_ARRAYS = ("depths", "intrinsics", "cam_to_world", "timestamps", "gravity", "masks")


@dataclass(frozen=True)
class CaptureMeta:
    """What the result document needs of a capture, read from ``capture.json`` only (no pixels)."""

    name: str
    kind: str
    n_frames: int
    image_size: tuple[int, int]
    metric: bool


def save_capture(capture: Capture, directory: str | Path) -> None:
    """Write ``capture.npz`` + ``capture.json`` into ``directory``."""
    directory = Path(directory)
    arrays = {"images": capture.images}
    arrays.update({k: getattr(capture, k) for k in _CAPTURE_ARRAYS if getattr(capture, k) is not None})
    write_npz(directory / "capture.npz", **arrays)
    write_json(directory / "capture.json", {
        "schema_version": SCHEMA_VERSION, "name": capture.name, "path": capture.path, "kind": capture.kind,
        "frame_names": list(capture.frame_names), "metric": bool(capture.metric),
        "instance_names": {str(k): v for k, v in capture.instance_names.items()},
        "n_frames": capture.n_frames, "image_size": list(capture.image_size), "arrays": sorted(arrays),
    })


def load_capture_artifact(directory: str | Path) -> Capture:
    """The :class:`Capture` written by :func:`save_capture`."""
    directory = Path(directory)
    meta = json.loads((directory / "capture.json").read_text())
    arrays = read_npz(directory / "capture.npz")
    return Capture(meta["name"], meta["path"], meta["kind"], arrays["images"], list(meta["frame_names"]),
                   instance_names={int(k): v for k, v in meta["instance_names"].items()}, metric=meta["metric"],
                   **{k: arrays.get(k) for k in _CAPTURE_ARRAYS})


def load_capture_meta(directory: str | Path) -> CaptureMeta:
    meta = json.loads((Path(directory) / "capture.json").read_text())
    return CaptureMeta(meta["name"], meta["kind"], int(meta["n_frames"]), tuple(meta["image_size"]), bool(meta["metric"]))


def save_correspondences(corr: Correspondences, directory: str | Path) -> None:
    write_json(Path(directory) / "correspondence.json", corr.to_json())


def load_correspondences(directory: str | Path) -> Correspondences:
    """The inverse of :meth:`Correspondences.to_json` (``correspondence.json``)."""
    doc = json.loads((Path(directory) / "correspondence.json").read_text())
    matches = [Match(int(m["reference_node"]), int(m["source_node"]), m["reference_label"], m["source_label"],
                     float(m["score"]), bool(m["consistent"]), bool(m.get("selected", False))) for m in doc["matches"]]
    return Correspondences(matches, doc["backend"], doc.get("info", {}))
