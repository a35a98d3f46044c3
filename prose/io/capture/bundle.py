"""The plan of an upload, found without touching pixels: a capture bundle's ``transforms.json``
(+ ``instances.json``) parsed and validated into frame specs (files, intrinsics, rigid poses,
timestamps), or the list of a folder's images in natural order."""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import CaptureConfig
from prose.io.capture.archive import _member_parts, _Source
from prose.io.capture.model import IMAGE_SUFFIXES, SUPPORTED, CaptureError
from prose.io.capture.sampling import _check_frame_count, sample_by_time

TRANSFORMS = "transforms.json"
INSTANCES = "instances.json"

#: Tolerance of the rigidity test on poses (|R^T R - I|, |det R - 1|, last row).
RIGID_TOL = 1e-3
_PINHOLE_KEYS = ("fl_x", "fl_y", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV")


@dataclass(frozen=True)
class _FrameSpec:
    """One frame of transforms.json, validated; paths are bundle-relative POSIX paths."""

    index: int  # position in transforms.json "frames" (named in messages)
    image: str
    depth: str | None
    mask: str | None
    c2w_gl: np.ndarray  # (4, 4) camera-to-world, OpenGL camera axes, as in the file
    timestamp: float | None
    pinhole: tuple[float, float, float, float]  # fx, fy, cx, cy in pixels
    size: tuple[int, int] | None  # (w, h) declared in the json, if any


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


@dataclass(frozen=True)
class _ImagesPlan:
    files: list[str]  # natural order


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
    """Parse and validate transforms.json (+ instances.json) without touching pixels."""
    where = source.show(TRANSFORMS)
    doc = _read_json(source, TRANSFORMS)
    frames = _frames_list(doc, where)
    _check_pinhole(doc, where)
    specs = [_parse_frame(frame, i, doc, source, where) for i, frame in enumerate(frames)]
    _all_or_none(specs, "depth", "depth_file_path", where)
    _all_or_none(specs, "mask", "mask_path", where)
    _check_time_order(specs, where)
    kept = [specs[i] for i in sample_by_time([s.timestamp for s in specs], conf.sample_interval_s)]
    _check_frame_count(len(kept), len(specs), where, conf)
    scale = doc.get("depth_unit_scale_factor", conf.default_depth_unit_scale)
    return _BundlePlan(
        frames=kept,
        depth_scale=_number(scale, f"{where}: depth_unit_scale_factor", positive=True),
        gravity=_gravity(doc.get("gravity"), where),
        metric=_flag(doc, "metric", where, default=True),
        instance_names=_instance_names(source),
    )


def _read_json(source: _Source, rel: str) -> Any:
    where = source.show(rel)
    raw = source.read_bytes(rel)
    try:
        return json.loads(raw)
    except json.JSONDecodeError as exc:
        raise CaptureError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except UnicodeDecodeError:
        raise CaptureError(f"{where}: not valid JSON (not UTF-8 text)") from None
    except RecursionError:
        raise CaptureError(f"{where}: not valid JSON (nested too deeply)") from None


def _json_type(value: Any) -> str:
    """JSON's name for the type of a parsed value (for messages)."""
    names = {dict: "object", list: "array", str: "string", bool: "boolean", type(None): "null"}
    return names.get(type(value), "number" if isinstance(value, (int, float)) else type(value).__name__)


def _frames_list(doc: Any, where: str) -> list[Any]:
    if not isinstance(doc, dict):
        raise CaptureError(f"{where}: top level must be a JSON object, not {_json_type(doc)}")
    if "frames" not in doc:
        raise CaptureError(f"{where}: no 'frames' list")
    frames = doc["frames"]
    if not isinstance(frames, list):
        raise CaptureError(f"{where}: 'frames' must be an array, not {_json_type(frames)}")
    if not frames:
        raise CaptureError(f"{where}: 'frames' is empty; a capture needs at least 2 frames")
    return frames


def _parse_frame(frame: Any, i: int, top: dict[str, Any], source: _Source, where: str) -> _FrameSpec:
    """One entry of 'frames': referenced files exist, intrinsics complete, pose rigid."""
    at = f"{where}: frames[{i}]"
    if not isinstance(frame, dict):
        raise CaptureError(f"{at} must be an object, not {_json_type(frame)}")
    if "file_path" not in frame:
        raise CaptureError(f"{at} has no file_path")
    image = _reference(frame["file_path"], where, f"frames[{i}].file_path", source)
    at = f"{at} ({image})"
    _check_pinhole(frame, at)
    pinhole, size = _frame_intrinsics(frame, top, at)
    optional = {
        key: None if frame.get(key) is None else _reference(frame[key], where, f"frames[{i}].{key}", source)
        for key in ("depth_file_path", "mask_path")
    }
    timestamp = frame.get("timestamp")
    return _FrameSpec(
        index=i,
        image=image,
        depth=optional["depth_file_path"],
        mask=optional["mask_path"],
        c2w_gl=_rigid_pose(frame.get("transform_matrix"), at),
        timestamp=None if timestamp is None else _number(timestamp, f"{at}: timestamp"),
        pinhole=pinhole,
        size=size,
    )


def _reference(value: Any, where: str, key: str, source: _Source) -> str:
    """A path from transforms.json, relative to the bundle root, that must exist inside it."""
    if not isinstance(value, str) or not value.strip():
        raise CaptureError(f"{where}: {key} must be a non-empty string, not {_json_type(value)}")
    parts = _member_parts(value)
    if parts is None or not parts:
        raise CaptureError(f"{where}: {key} {value!r} points outside the bundle; paths are relative to its root")
    rel = "/".join(parts)
    if not source.is_file(rel):
        raise CaptureError(f"{source.show(rel)}: file not found (referenced by {key} in {where})")
    return rel


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(value: Any, what: str, positive: bool = False) -> float:
    if not _is_number(value):
        raise CaptureError(f"{what} must be a number, not {_json_type(value)}")
    if not math.isfinite(value):
        raise CaptureError(f"{what} is not finite ({value})")
    if positive and value <= 0:
        raise CaptureError(f"{what} must be positive, got {value}")
    return float(value)


def _flag(doc: dict[str, Any], key: str, where: str, default: bool) -> bool:
    value = doc.get(key, default)
    if not isinstance(value, bool):
        raise CaptureError(f"{where}: {key} must be true or false, not {_json_type(value)}")
    return value


def _check_pinhole(entry: dict[str, Any], at: str) -> None:
    """Refuse camera models and distortion that a pinhole K cannot express (method.md §1)."""
    model = entry.get("camera_model")
    if model is not None and model not in _PINHOLE_MODELS:
        raise CaptureError(f"{at}: camera_model {model!r} is not supported; frames must be rectified pinhole images")
    distorted = [k for k in _DISTORTION_KEYS if entry.get(k) not in (None, 0)]
    if distorted:
        raise CaptureError(f"{at}: non-zero distortion ({', '.join(distorted)}); undistort the frames first")


def _frame_intrinsics(
    frame: dict[str, Any], top: dict[str, Any], at: str
) -> tuple[tuple[float, float, float, float], tuple[int, int] | None]:
    """(fx, fy, cx, cy) and the declared (w, h); each key per frame if present, else top level."""

    def pick(key: str) -> Any:
        return frame[key] if key in frame else top.get(key)

    missing = [k for k in _PINHOLE_KEYS if pick(k) is None]
    if missing:
        raise CaptureError(f"{at}: missing intrinsics {', '.join(missing)} (neither in the frame nor at the top level)")
    fx, fy = (_number(pick(k), f"{at}: {k}", positive=True) for k in ("fl_x", "fl_y"))
    cx, cy = (_number(pick(k), f"{at}: {k}") for k in ("cx", "cy"))
    w, h = pick("w"), pick("h")
    if w is None and h is None:
        return (fx, fy, cx, cy), None
    sides = []
    for key, value in (("w", w), ("h", h)):
        if not _is_number(value) or not math.isfinite(value) or value <= 0 or value != int(value):
            raise CaptureError(f"{at}: {key} must be a positive whole number of pixels, not {value!r}")
        sides.append(int(value))
    return (fx, fy, cx, cy), (sides[0], sides[1])


def _rigid_pose(value: Any, at: str) -> np.ndarray:
    """The (4, 4) camera-to-world matrix of a frame (OpenGL axes), checked to be rigid.

    Accepted within RIGID_TOL, then the rotation is snapped to the nearest exact rotation so
    that later back-projection does not inherit a tiny scale or shear.
    """
    if not (
        isinstance(value, list)
        and len(value) == 4
        and all(isinstance(row, list) and len(row) == 4 and all(map(_is_number, row)) for row in value)
    ):
        raise CaptureError(f"{at}: transform_matrix must be a 4x4 array of numbers, not {value!r:.80}")
    m = np.array(value, dtype=np.float64)
    if not np.isfinite(m).all():
        raise CaptureError(f"{at}: transform_matrix has non-finite values")
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL:
        raise CaptureError(f"{at}: transform_matrix is not rigid: last row is {m[3].tolist()}, not [0, 0, 0, 1]")
    rot = m[:3, :3]
    off = np.abs(rot.T @ rot - np.eye(3)).max()
    if off > RIGID_TOL:
        raise CaptureError(
            f"{at}: transform_matrix is not rigid: |R^T R - I| = {off:.3g} > {RIGID_TOL} (scale or shear)"
        )
    det = float(np.linalg.det(rot))
    if abs(det - 1.0) > RIGID_TOL:
        raise CaptureError(f"{at}: transform_matrix is not rigid: det(R) = {det:.3g}, not +1 (a reflection)")
    u, _, vt = np.linalg.svd(rot)
    m[:3, :3] = u @ vt
    return m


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
    last: tuple[int, float] | None = None  # (index, timestamp) of the last frame with a timestamp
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
    g = np.array(value, dtype=np.float64)
    norm = float(np.linalg.norm(g)) if np.isfinite(g).all() else 0.0
    if norm < 1e-9:
        raise CaptureError(f"{where}: gravity {value} is not a direction (zero or non-finite)")
    return g / norm


def _instance_names(source: _Source) -> dict[int, str]:
    """instances.json as {id: name}; ids are positive integers (0 is 'no instance' in masks)."""
    if not source.is_file(INSTANCES):
        return {}
    where = source.show(INSTANCES)
    doc = _read_json(source, INSTANCES)
    if not isinstance(doc, dict):
        raise CaptureError(f'{where}: must be an object {{"<id>": "<name>"}}, not {_json_type(doc)}')
    names: dict[int, str] = {}
    for key, value in doc.items():
        if not re.fullmatch(r"[0-9]+", key) or int(key) == 0:
            raise CaptureError(f"{where}: key {key!r} is not a positive integer instance id")
        if not isinstance(value, str):
            raise CaptureError(f"{where}: name of instance {key} must be a string, not {_json_type(value)}")
        names[int(key)] = value
    return names
