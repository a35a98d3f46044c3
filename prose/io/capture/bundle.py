"""The plan of an upload, found without touching pixels: a capture bundle's ``transforms.json``
(+ ``instances.json``) parsed and validated into frame specs (files, cameras, rigid poses,
timestamps), or the list of a folder's images in natural order. The sizes of the files come
later, from their headers (``survey``)."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import CaptureConfig
from prose.io.capture.archive import _member_parts, _Source
from prose.io.capture.camera import _Camera, _read_camera
from prose.io.capture.model import IMAGE_SUFFIXES, SUPPORTED, CaptureError
from prose.io.capture.sampling import _check_frame_count, sample_by_time
from prose.io.capture.values import _flag, _is_number, _json_type, _number, _parse_json

TRANSFORMS = "transforms.json"
INSTANCES = "instances.json"

#: Tolerance of the rigidity test on poses (|R^T R - I|, |det R - 1|, last row).
RIGID_TOL = 1e-3
#: Per-frame files, by transforms.json key (the image is ``file_path``).
_LAYERS = {"depth": "depth_file_path", "confidence": "confidence_file_path", "mask": "mask_path"}
#: Bounds of numbers that are not camera intrinsics (those are in ``camera``).
_MAX_POSE_ENTRY = 1e6  # metres: a translation beyond 1000 km is no room capture
_MAX_TIMESTAMP = 1e11  # seconds
_DEPTH_SCALE_RANGE = (1e-6, 1.0)  # metres per integer unit: micrometres to metres
_MAX_INSTANCE_ID = 2**31 - 1  # masks are int32 inside prose/


@dataclass(frozen=True)
class _FrameSpec:
    """One frame of transforms.json, validated; paths are bundle-relative POSIX paths."""

    index: int  # position in transforms.json "frames" (named in messages)
    image: str
    depth: str | None
    confidence: str | None  # ARKit confidence levels 0, 1, 2 at the depth map's size
    mask: str | None
    c2w_gl: np.ndarray  # (4, 4) camera-to-world, OpenGL camera axes, as in the file
    timestamp: float | None
    camera: _Camera  # of the image as stored (before its EXIF orientation)
    size: tuple[int, int] | None  # (w, h) declared in the json, if any
    # From the headers (survey): stored (w, h) of the image and of the depth map, EXIF quarter turns.
    stored: tuple[int, int] = (0, 0)
    depth_size: tuple[int, int] | None = None
    turns: int = 0


@dataclass(frozen=True)
class _BundlePlan:
    frames: list[_FrameSpec]  # kept after sampling, in file order
    depth_scale: float  # metres per integer depth unit
    gravity: np.ndarray | None
    metric: bool
    instance_names: dict[int, str]

    @property
    def has_depth(self) -> bool:
        return self.frames[0].depth is not None

    @property
    def has_masks(self) -> bool:
        return self.frames[0].mask is not None

    @property
    def has_confidence(self) -> bool:
        return self.frames[0].confidence is not None


@dataclass(frozen=True)
class _ImagesPlan:
    files: list[str]  # natural order
    orientations: list[int] = field(default_factory=list)  # EXIF orientation per file (survey)


def _plan(source: _Source, conf: CaptureConfig) -> _BundlePlan | _ImagesPlan:
    """What to decode: a bundle when transforms.json is at the root, else the top-level images."""
    if source.is_file(TRANSFORMS):
        return _plan_bundle(source, conf)
    files = sorted((f for f in source.top_files() if _is_image_name(f)), key=natural_key)
    if not files:
        raise CaptureError(
            f"{source.root_label}: no {TRANSFORMS} and no images (.jpg, .jpeg, .png) at its top level; "
            f"supported: {SUPPORTED}"
        )
    _check_frame_count(len(files), len(files), source.root_label, conf)
    return _ImagesPlan(files)


def _is_image_name(name: str) -> bool:
    return not name.startswith(".") and Path(name).suffix.lower() in IMAGE_SUFFIXES


def natural_key(name: str) -> list[Any]:
    """Sort key that orders 'img2' before 'img10' (digit runs compare as numbers)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def _plan_bundle(source: _Source, conf: CaptureConfig) -> _BundlePlan:
    """Parse and validate transforms.json (+ instances.json) without touching pixels.

    The frame count is checked right after parsing, before any per-frame work (issue 13: a
    300 000-frame document costs only its parse, and the document's size is bounded before that).
    """
    where = source.show(TRANSFORMS)
    doc = _read_json(source, TRANSFORMS, conf)
    frames = _frames_list(doc, where, conf)
    specs = _rigid_poses([_parse_frame(frame, i, doc, source, where) for i, frame in enumerate(frames)], where)
    for attr, key in _LAYERS.items():
        _all_or_none(specs, attr, key, where)
    if specs[0].confidence is not None and specs[0].depth is None:
        raise CaptureError(f"{where}: confidence_file_path is given without depth_file_path; it grades depth")
    _check_distinct(specs, where)
    _check_time_order(specs, where)
    kept = [specs[i] for i in sample_by_time([s.timestamp for s in specs], conf.sample_interval_s)]
    _check_frame_count(len(kept), len(specs), where, conf)
    scale = doc.get("depth_unit_scale_factor", conf.default_depth_unit_scale)
    lo, hi = _DEPTH_SCALE_RANGE
    return _BundlePlan(
        frames=kept,
        depth_scale=_number(scale, f"{where}: depth_unit_scale_factor", positive=True, low=lo, high=hi),
        gravity=_gravity(doc.get("gravity"), where),
        metric=_flag(doc, "metric", where, default=True),
        instance_names=_instance_names(source, conf),
    )


def _read_json(source: _Source, rel: str, conf: CaptureConfig) -> Any:
    return _parse_json(source.read_bytes(rel, conf.max_metadata_bytes), source.show(rel))


def _frames_list(doc: Any, where: str, conf: CaptureConfig) -> list[Any]:
    if not isinstance(doc, dict):
        raise CaptureError(f"{where}: top level must be a JSON object, not {_json_type(doc)}")
    if "frames" not in doc:
        raise CaptureError(f"{where}: no 'frames' list")
    frames = doc["frames"]
    if not isinstance(frames, list):
        raise CaptureError(f"{where}: 'frames' must be an array, not {_json_type(frames)}")
    if not frames:
        raise CaptureError(f"{where}: 'frames' is empty; a capture needs at least 2 frames")
    if len(frames) > conf.max_listed_frames:
        raise CaptureError(
            f"{where}: {len(frames)} frames listed, more than capture.max_listed_frames = {conf.max_listed_frames}"
        )
    return frames


def _parse_frame(frame: Any, i: int, top: dict[str, Any], source: _Source, where: str) -> _FrameSpec:
    """One entry of 'frames': referenced files exist, camera complete and bounded, pose rigid."""
    at = f"{where}: frames[{i}]"
    if not isinstance(frame, dict):
        raise CaptureError(f"{at} must be an object, not {_json_type(frame)}")
    if "file_path" not in frame:
        raise CaptureError(f"{at} has no file_path")
    image = _reference(frame["file_path"], where, f"frames[{i}].file_path", source)
    at = f"{at} ({image})"
    camera, size = _read_camera(frame, top, at)
    layers = {
        attr: None if frame.get(key) is None else _reference(frame[key], where, f"frames[{i}].{key}", source)
        for attr, key in _LAYERS.items()
    }
    timestamp = frame.get("timestamp")
    return _FrameSpec(
        index=i,
        image=image,
        depth=layers["depth"],
        confidence=layers["confidence"],
        mask=layers["mask"],
        c2w_gl=_pose_matrix(frame.get("transform_matrix"), at),  # rigidity: _rigid_poses, for all frames at once
        timestamp=None
        if timestamp is None
        else _number(timestamp, f"{at}: timestamp", low=-_MAX_TIMESTAMP, high=_MAX_TIMESTAMP),
        camera=camera,
        size=size,
    )


def _reference(value: Any, where: str, key: str, source: _Source) -> str:
    """A path from transforms.json, relative to the bundle root, that must exist inside it."""
    if not isinstance(value, str) or not value.strip():
        raise CaptureError(f"{where}: {key} must be a non-empty string, not {_json_type(value)}")
    parts = _member_parts(value)
    if parts is None or not parts:
        raise CaptureError(f"{where}: {key} {value!r:.200} points outside the bundle; paths are relative to its root")
    rel = "/".join(parts)
    if not source.is_file(rel):
        raise CaptureError(f"{source.show(rel)}: file not found (referenced by {key} in {where})")
    return rel


def _check_distinct(specs: list[_FrameSpec], where: str) -> None:
    """Every frame has its own files: 2 000 frames of one image would cost 2 000 decodes (issue 13)."""
    for attr, key in {"image": "file_path", **_LAYERS}.items():
        first: dict[str, int] = {}
        for spec in specs:
            rel = getattr(spec, attr)
            if rel is None:
                continue
            if (seen := first.setdefault(rel, spec.index)) != spec.index:
                raise CaptureError(
                    f"{where}: frames[{spec.index}] and frames[{seen}] have the same {key} {rel!r}; "
                    "every frame needs its own file"
                )


def _pose_matrix(value: Any, at: str) -> np.ndarray:
    """The (4, 4) camera-to-world matrix of a frame (OpenGL axes) as written: numbers, bounded."""
    if not (
        isinstance(value, list)
        and len(value) == 4
        and all(isinstance(row, list) and len(row) == 4 and all(map(_is_number, row)) for row in value)
    ):
        raise CaptureError(f"{at}: transform_matrix must be a 4x4 array of numbers, not {value!r:.80}")
    if any(isinstance(x, float) and not math.isfinite(x) for row in value for x in row):
        raise CaptureError(f"{at}: transform_matrix has non-finite values")
    if any(abs(x) > _MAX_POSE_ENTRY for row in value for x in row):  # before float(): a long integer overflows
        raise CaptureError(f"{at}: transform_matrix has an entry beyond {_MAX_POSE_ENTRY:g} (metres, or a rotation)")
    return np.array(value, dtype=np.float64)


def _rigid_poses(specs: list[_FrameSpec], where: str) -> list[_FrameSpec]:
    """The frames with their poses checked to be rigid, all at once (one batched SVD).

    Accepted within RIGID_TOL, then each rotation is snapped to the nearest exact rotation so
    that later back-projection does not inherit a tiny scale or shear.
    """
    m = np.stack([s.c2w_gl for s in specs])
    rot = m[:, :3, :3]
    last_row = np.abs(m[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    off = np.abs(np.transpose(rot, (0, 2, 1)) @ rot - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rot)
    bad = (last_row > RIGID_TOL) | (off > RIGID_TOL) | (np.abs(det - 1.0) > RIGID_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        at = f"{where}: frames[{specs[i].index}] ({specs[i].image}): transform_matrix is not rigid"
        if last_row[i] > RIGID_TOL:
            raise CaptureError(f"{at}: last row is {m[i, 3].tolist()}, not [0, 0, 0, 1]")
        if off[i] > RIGID_TOL:
            raise CaptureError(f"{at}: |R^T R - I| = {off[i]:.3g} > {RIGID_TOL} (scale or shear)")
        raise CaptureError(f"{at}: det(R) = {det[i]:.3g}, not +1 (a reflection)")
    u, _, vt = np.linalg.svd(rot)
    m[:, :3, :3] = u @ vt
    return [replace(s, c2w_gl=pose) for s, pose in zip(specs, m, strict=True)]


def _all_or_none(specs: list[_FrameSpec], attr: str, key: str, where: str) -> None:
    """A per-frame layer (depth, masks) must be on every frame or on none."""
    lacking = [s.index for s in specs if getattr(s, attr) is None]
    if lacking and len(lacking) < len(specs):
        shown = ", ".join(map(str, lacking[:5])) + (", ..." if len(lacking) > 5 else "")
        raise CaptureError(
            f"{where}: {len(specs) - len(lacking)} of {len(specs)} frames have {key} but frames [{shown}] do not; "
            "give it for every frame or for none"
        )


def _check_time_order(specs: list[_FrameSpec], where: str) -> None:
    last: tuple[int, float] | None = None  # (index, timestamp) of the last timed frame
    for spec in specs:
        if spec.timestamp is None:
            continue
        if last is not None and spec.timestamp < last[1]:
            raise CaptureError(
                f"{where}: frames[{spec.index}] timestamp {spec.timestamp} is earlier than frames[{last[0]}]'s "
                f"{last[1]}; frames must be listed in time order"
            )
        last = (spec.index, spec.timestamp)


def _gravity(value: Any, where: str) -> np.ndarray | None:
    """The bundle's gravity as a unit vector (world frame, pointing down), or None."""
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 3 and all(map(_is_number, value))):
        raise CaptureError(f"{where}: gravity must be an array of 3 numbers, not {value!r:.80}")
    if any(isinstance(x, float) and not math.isfinite(x) for x in value):
        raise CaptureError(f"{where}: gravity {value} is not a direction (zero or non-finite)")
    g = np.array([_number(x, f"{where}: gravity component") for x in value], dtype=np.float64)
    norm = float(np.linalg.norm(g))
    if norm < 1e-9:
        raise CaptureError(f"{where}: gravity {value} is not a direction (zero or non-finite)")
    return g / norm


def _instance_names(source: _Source, conf: CaptureConfig) -> dict[int, str]:
    """instances.json as {id: name}; ids are positive int32 integers (0 is 'no instance' in masks)."""
    if not source.is_file(INSTANCES):
        return {}
    where = source.show(INSTANCES)
    doc = _read_json(source, INSTANCES, conf)
    if not isinstance(doc, dict):
        raise CaptureError(f'{where}: must be an object {{"<id>": "<name>"}}, not {_json_type(doc)}')
    names: dict[int, str] = {}
    for key, value in doc.items():
        # The length first: int() of a 5000-digit key raises ValueError (Python's digit limit).
        if not re.fullmatch(r"[0-9]{1,10}", key) or not 0 < int(key) <= _MAX_INSTANCE_ID:
            raise CaptureError(
                f"{where}: key {key!r:.40} is not a positive integer instance id (at most {_MAX_INSTANCE_ID})"
            )
        if not isinstance(value, str):
            raise CaptureError(f"{where}: name of instance {key} must be a string, not {_json_type(value)}")
        names[int(key)] = value
    return names
