"""Capture input: one loader for every upload format (docs/formats.md).

``load_capture(path, conf)`` accepts a capture bundle (folder or ``.zip``, nerfstudio
``transforms.json``), a video, or a folder / ``.zip`` of images, validates everything, and
returns a :class:`Capture`. ``probe_capture(path, conf)`` says what an upload is (kind, depth or
not, frame count) without decoding any image or video, so a pipeline can refuse a pair before
any stage runs. Every problem raises :class:`CaptureError` whose message starts with the file it
is about (``room.zip!images/000003.png`` for a file inside an archive) followed by the problem;
nothing is returned half-loaded.
"""

from __future__ import annotations

import json
import math
import re
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from PIL import Image

from prose.config import CaptureConfig
from prose.io.artifacts import read_npy, write_json, write_npy

#: OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward).
#: Version of the decode artifact (``Capture.save``).
ARTIFACT_VERSION = 1
_OPTIONAL_ARRAYS = ("depths", "intrinsics", "cam_to_world", "timestamps", "gravity", "masks")

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])

VIDEO_SUFFIXES = (".mp4", ".mov", ".webm")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
SUPPORTED = (
    "a capture bundle (folder or .zip with transforms.json), a video (.mp4, .mov, .webm), "
    "or a folder / .zip of images (.jpg, .jpeg, .png)"
)

TRANSFORMS = "transforms.json"
INSTANCES = "instances.json"

#: Tolerance of the rigidity test on poses (|R^T R - I|, |det R - 1|, last row).
RIGID_TOL = 1e-3
#: Timestamps this close to a sampling instant count as on it (float noise of 1/fps steps).
_TIME_EPS = 1e-6
_COPY_CHUNK = 1 << 20
#: Largest transforms.json / instances.json read (about 500k frames); bounds memory when probing.
_MAX_JSON_BYTES = 256 << 20
#: ISO-BMFF box types that open real .mp4 / .mov files, and the EBML magic of .webm.
_MP4_BOXES = (b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"pnot")
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"
#: PIL modes accepted for depth (integer: units of depth_unit_scale_factor; F: metres) and masks.
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I", "F")
_MASK_MODES = ("L", "P", "I;16", "I;16B", "I;16L", "I")
_PINHOLE_KEYS = ("fl_x", "fl_y", "cx", "cy")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "OPENCV")
#: Files that archivers and desktops add; never part of a capture.
_JUNK_DIRS = ("__MACOSX",)
_JUNK_FILES = (".DS_Store", "Thumbs.db")
_PIL_ERRORS = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)


class CaptureError(ValueError):
    """An upload that cannot be used; the message names the file and the problem."""


@dataclass
class Capture:
    """One capture, in memory, in the conventions of ``prose/`` (docs/formats.md).

    images:       (F, H, W, 3) uint8 RGB.
    depths:       (F, H, W) float32 metres, 0 where there is no measurement; None for RGB-only.
    intrinsics:   (F, 3, 3) float64 pinhole K; pixel (u, v) is the ray through (u+0.5, v+0.5).
    cam_to_world: (F, 4, 4) float64 camera-to-world, OpenCV camera axes; None when unknown.
    timestamps:   (F,) float64 seconds (NaN for a bundle frame without one), or None.
    gravity:      (3,) float64 unit vector in the world frame pointing down, or None.
    masks:        (F, H, W) int32 instance ids shipped with the capture (-1 = none), or None.
    instance_names: id -> name for the ids in ``masks``.
    metric:       False when depth / poses are up to an unknown per-capture scale (and for
                  RGB-only uploads, whose scale comes from the geometry model).
    kind:         "bundle", "video" or "images".
    """

    name: str
    path: str
    kind: str
    images: np.ndarray
    frame_names: list[str]
    depths: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    cam_to_world: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    gravity: np.ndarray | None = None
    masks: np.ndarray | None = None
    instance_names: dict[int, str] = field(default_factory=dict)
    metric: bool = True

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    @property
    def has_depth(self) -> bool:
        return self.depths is not None and self.intrinsics is not None and self.cam_to_world is not None

    def save(self, directory: str | Path) -> None:
        """The decode stage's artifact: ``capture.json`` (name, kind, metric, frame and instance
        names, which arrays are present) and one ``<array>.npy`` per array the capture has."""
        directory = Path(directory)
        arrays = {"images": self.images}
        arrays.update({k: getattr(self, k) for k in _OPTIONAL_ARRAYS if getattr(self, k) is not None})
        for key, array in arrays.items():
            write_npy(directory / f"{key}.npy", array)
        write_json(directory / "capture.json", {
            "schema_version": ARTIFACT_VERSION, "name": self.name, "path": self.path, "kind": self.kind,
            "frame_names": list(self.frame_names), "metric": bool(self.metric),
            "instance_names": {str(k): v for k, v in self.instance_names.items()},
            "n_frames": self.n_frames, "image_size": list(self.image_size), "arrays": sorted(arrays),
        })

    @classmethod
    def load(cls, directory: str | Path) -> "Capture":
        """The :class:`Capture` written by :meth:`save`, its arrays memory-mapped (read-only)."""
        directory = Path(directory)
        meta = json.loads((directory / "capture.json").read_text())
        arrays = {key: read_npy(directory / f"{key}.npy") for key in meta["arrays"]}
        return cls(meta["name"], meta["path"], meta["kind"], arrays["images"], list(meta["frame_names"]),
                   instance_names={int(k): v for k, v in meta["instance_names"].items()}, metric=meta["metric"],
                   **{k: arrays.get(k) for k in _OPTIONAL_ARRAYS})


@dataclass(frozen=True)
class CaptureInfo:
    """What an upload is, found without decoding any image or video (:func:`probe_capture`).

    kind:      "bundle", "video" or "images".
    has_depth: every frame carries depth (a bundle, so intrinsics and poses too).
    n_frames:  frames that :func:`load_capture` will return (after sampling); None for a video,
               whose count is known only by decoding it.
    has_masks: every frame carries an instance mask (segmentation ``provided``).
    metric:    the bundle's ``metric`` flag; False for RGB-only uploads.
    """

    path: str
    kind: Literal["bundle", "video", "images"]
    has_depth: bool
    n_frames: int | None
    has_masks: bool = False
    metric: bool = False


# --------------------------------------------------------------------------- public entry points


def probe_capture(path: str | Path, conf: CaptureConfig | None = None) -> CaptureInfo:
    """Kind, depth presence and frame count of an upload; validates the container, decodes nothing.

    Checks everything that needs no pixels: archive safety and size, ``transforms.json``
    structure, intrinsics, rigid poses, referenced files present, depth on all frames or none,
    frame count after sampling. Raises :class:`CaptureError`.
    """
    conf = conf or CaptureConfig()
    path = _upload_path(path)
    if _is_video(path):
        _check_video_header(path)
        return CaptureInfo(str(path), "video", has_depth=False, n_frames=None)
    with _open_source(path, conf, extract=False) as source:
        plan = _plan(source, conf)
    if isinstance(plan, _ImagesPlan):
        return CaptureInfo(str(path), "images", has_depth=False, n_frames=len(plan.files))
    return CaptureInfo(str(path), "bundle", plan.has_depth, len(plan.frames), plan.has_masks, plan.metric)


def load_capture(path: str | Path, conf: CaptureConfig | None = None, name: str | None = None) -> Capture:
    """Load and validate an upload into memory; raises :class:`CaptureError`.

    ``name`` defaults to the folder name or the file name without its suffix. A ``.zip`` is
    extracted into a temporary directory that is removed before this returns (or raises).
    """
    conf = conf or CaptureConfig()
    path = _upload_path(path)
    name = name or (path.name if path.is_dir() else path.stem)
    if _is_video(path):
        _check_video_header(path)
        return _load_video(path, conf, name)
    with _open_source(path, conf, extract=True) as source:
        plan = _plan(source, conf)
        if isinstance(plan, _ImagesPlan):
            images = _read_rgb_stack(source, plan.files)
            return Capture(name, str(path), "images", images, list(plan.files), metric=False)
        return _decode_bundle(plan, source, conf, name, str(path))


def sample_by_time(timestamps: Sequence[float | None], interval_s: float) -> list[int]:
    """Indices of the frames kept when sampling one frame every ``interval_s`` seconds.

    The first timed frame is kept, then the first frame at or after each later multiple of
    ``interval_s`` from it (a fixed grid, so jittery timestamps do not drift the rate). Frames
    without a timestamp (None) are always kept.
    """
    sampler = _TimeSampler(interval_s)
    return [i for i, t in enumerate(timestamps) if sampler.take(t)]


class _TimeSampler:
    """Streaming form of :func:`sample_by_time` (videos are sampled while decoding)."""

    def __init__(self, interval_s: float) -> None:
        self.interval = interval_s
        self.start: float | None = None
        self.next = -math.inf

    def take(self, t: float | None) -> bool:
        if t is None:
            return True
        if self.start is None:
            self.start, self.next = t, t + self.interval
            return True
        if t < self.next - _TIME_EPS:
            return False
        step = math.floor((t - self.start) / self.interval + _TIME_EPS) + 1
        self.next = self.start + step * self.interval
        return True


# --------------------------------------------------------------------------- upload kinds and roots


def _upload_path(path: str | Path) -> Path:
    """The upload as a Path, refused early when missing or of an unsupported kind."""
    path = Path(path)
    if not path.exists():
        raise CaptureError(f"{path}: no such file or directory")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix == ".zip" or suffix in VIDEO_SUFFIXES:
        return path
    hint = " (a single image is not a capture: upload a folder or .zip of images)" if suffix in IMAGE_SUFFIXES else ""
    raise CaptureError(f"{path}: unsupported format '{suffix or path.name}'{hint}; supported: {SUPPORTED}")


def _is_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def _check_video_header(path: Path) -> None:
    """Refuse a file that is not an MP4/QuickTime/WebM container, reading only 12 bytes."""
    try:
        with open(path, "rb") as f:
            head = f.read(12)
    except OSError as exc:
        raise CaptureError(f"{path}: cannot read video ({_why(exc)})") from None
    if head[4:8] not in _MP4_BOXES and head[:4] != _EBML_MAGIC:
        raise CaptureError(f"{path}: not an MP4, QuickTime or WebM video (unrecognised header)")


def _member_parts(name: str) -> tuple[str, ...] | None:
    """Components of a relative path, or None when it is absolute or climbs out with '..'.

    Backslashes count as separators so that ``..\\evil`` from Windows archivers is caught too.
    """
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return None
    parts = tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))
    return None if ".." in parts else parts


def _is_junk(parts: Sequence[str]) -> bool:
    return parts[0] in _JUNK_DIRS or parts[-1] in _JUNK_FILES


class _Source:
    """The root of an upload (folder, archive, or extracted archive) as bundle-relative paths.

    ``show(rel)`` is how messages name a file: ``room/images/0.jpg`` in a folder,
    ``room.zip!images/0.jpg`` in an archive (even once extracted to a temporary directory).
    """

    def __init__(self, shown_prefix: str, root_label: str) -> None:
        self.shown_prefix = shown_prefix
        self.root_label = root_label

    def show(self, rel: str) -> str:
        return self.shown_prefix + rel

    def is_file(self, rel: str) -> bool:
        raise NotImplementedError

    def read_bytes(self, rel: str) -> bytes:
        """The whole file, at most ``_MAX_JSON_BYTES`` (only small metadata files are read so)."""
        raise NotImplementedError

    def _too_big(self, rel: str, size: int) -> CaptureError:
        return CaptureError(f"{self.show(rel)}: {size} bytes, larger than the {_MAX_JSON_BYTES} accepted for metadata")

    def top_files(self) -> list[str]:
        raise NotImplementedError


class _DirSource(_Source):
    def __init__(self, root: Path, shown_prefix: str, root_label: str) -> None:
        super().__init__(shown_prefix, root_label)
        self.root = root
        self._resolved = root.resolve()

    def path(self, rel: str) -> Path:
        """The file of ``rel``; refuses symbolic links that lead out of the upload."""
        p = self.root / rel
        if not p.resolve().is_relative_to(self._resolved):
            raise CaptureError(f"{self.show(rel)}: resolves outside the upload (symbolic link); refused")
        return p

    def is_file(self, rel: str) -> bool:
        return self.path(rel).is_file()

    def read_bytes(self, rel: str) -> bytes:
        try:
            path = self.path(rel)
            if (size := path.stat().st_size) > _MAX_JSON_BYTES:
                raise self._too_big(rel, size)
            return path.read_bytes()
        except OSError as exc:
            raise CaptureError(f"{self.show(rel)}: cannot read ({_why(exc)})") from None

    def top_files(self) -> list[str]:
        return [p.name for p in self.root.iterdir() if p.is_file() and p.name not in _JUNK_FILES]


class _ZipSource(_Source):
    """An archive read in place (probing): names and small JSON members only, no extraction."""

    def __init__(self, zf: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo], prefix: str, label: str) -> None:
        super().__init__(f"{label}!{prefix}", f"{label}!{prefix}" if prefix else label)
        self.zf, self.members, self.prefix = zf, members, prefix

    def is_file(self, rel: str) -> bool:
        return self.prefix + rel in self.members

    def read_bytes(self, rel: str) -> bytes:
        info = self.members[self.prefix + rel]
        if info.file_size > _MAX_JSON_BYTES:  # zipfile never returns more than the declared size
            raise self._too_big(rel, info.file_size)
        try:
            return self.zf.read(info)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError) as exc:
            raise CaptureError(f"{self.show(rel)}: corrupt archive member ({_why(exc)})") from None

    def top_files(self) -> list[str]:
        tails = (name[len(self.prefix):] for name in self.members if name.startswith(self.prefix))
        return [tail for tail in tails if "/" not in tail]


@contextmanager
def _open_source(path: Path, conf: CaptureConfig, extract: bool) -> Iterator[_Source]:
    """The upload's root; an archive is checked whole first, then read in place or extracted.

    Extraction goes to a temporary directory removed when the block exits, error or not.
    """
    if path.is_dir():
        yield _DirSource(path, f"{path}/", str(path))
        return
    label = str(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise CaptureError(f"{label}: not a readable .zip archive ({_why(exc)})") from None
    with zf:
        members = _checked_members(zf, label, conf)
        prefix = _archive_root(members)
        if not extract:
            yield _ZipSource(zf, members, prefix, label)
            return
        with tempfile.TemporaryDirectory(prefix="prose-capture-") as tmp:
            _extract_members(zf, members, Path(tmp), conf.max_archive_bytes, label)
            yield _DirSource(Path(tmp) / prefix, f"{label}!{prefix}", f"{label}!{prefix}" if prefix else label)


def _checked_members(zf: zipfile.ZipFile, label: str, conf: CaptureConfig) -> dict[str, zipfile.ZipInfo]:
    """Normalised name -> entry of every file worth extracting; refuses the whole archive first.

    Refused: too many entries, entries escaping the root (absolute, '..'), symbolic links,
    encrypted entries, a declared expanded size above ``conf.max_archive_bytes``.
    """
    infos = zf.infolist()
    if len(infos) > conf.max_archive_entries:
        raise CaptureError(f"{label}: {len(infos)} entries, more than capture.max_archive_entries = {conf.max_archive_entries}")
    members: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in infos:
        parts = _member_parts(info.filename)
        if parts is None:
            raise CaptureError(f"{label}: entry {info.filename!r} escapes the archive (absolute path or '..'); archive refused")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise CaptureError(f"{label}: entry {info.filename!r} is a symbolic link; archive refused")
        if info.flag_bits & 0x1:
            raise CaptureError(f"{label}: entry {info.filename!r} is encrypted; upload an unencrypted .zip")
        total += info.file_size
        if parts and not info.is_dir() and not _is_junk(parts):
            members["/".join(parts)] = info
    if total > conf.max_archive_bytes:
        raise CaptureError(f"{label}: expands to {total} bytes, more than capture.max_archive_bytes = {conf.max_archive_bytes}")
    return members


def _archive_root(names: Iterable[str]) -> str:
    """'' when files sit at the archive root, else 'top/' for a single top-level folder."""
    names = list(names)
    tops = {name.split("/", 1)[0] for name in names}
    if len(tops) == 1 and all("/" in name for name in names):
        return f"{tops.pop()}/"
    return ""


def _extract_members(
    zf: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo], dest: Path, max_bytes: int, label: str
) -> None:
    """Write each member under ``dest`` (names already checked by ``_checked_members``).

    Bytes are counted as they are decompressed: the declared sizes were checked before, but a
    header can lie, so the real total is capped at ``max_bytes`` too.
    """
    budget = max_bytes
    for name, info in members.items():
        target = dest.joinpath(*name.split("/"))
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(target, "wb") as dst:
                budget -= copy_capped(src, dst, budget, f"{label}!{name}")
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
            raise CaptureError(f"{label}!{name}: corrupt archive member, cannot extract ({_why(exc)})") from None
        except OSError as exc:  # e.g. a file and a folder of the same name, or a full disk
            raise CaptureError(f"{label}!{name}: cannot extract ({_why(exc)})") from None


def copy_capped(src: BinaryIO, dst: BinaryIO, budget: int, label: str) -> int:
    """Copy ``src`` to ``dst``, raising :class:`CaptureError` once more than ``budget`` bytes came."""
    copied = 0
    while chunk := src.read(_COPY_CHUNK):
        copied += len(chunk)
        if copied > budget:
            raise CaptureError(
                f"{label}: expands past capture.max_archive_bytes while extracting "
                "(the archive's declared sizes are wrong); archive refused"
            )
        dst.write(chunk)
    return copied


# --------------------------------------------------------------------------- plans (no pixels)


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
    optional = {key: None if frame.get(key) is None else _reference(frame[key], where, f"frames[{i}].{key}", source)
                for key in ("depth_file_path", "mask_path")}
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
    if not (isinstance(value, list) and len(value) == 4
            and all(isinstance(row, list) and len(row) == 4 and all(map(_is_number, row)) for row in value)):
        raise CaptureError(f"{at}: transform_matrix must be a 4x4 array of numbers, not {value!r:.80}")
    m = np.array(value, dtype=np.float64)
    if not np.isfinite(m).all():
        raise CaptureError(f"{at}: transform_matrix has non-finite values")
    if np.abs(m[3] - [0.0, 0.0, 0.0, 1.0]).max() > RIGID_TOL:
        raise CaptureError(f"{at}: transform_matrix is not rigid: last row is {m[3].tolist()}, not [0, 0, 0, 1]")
    rot = m[:3, :3]
    off = np.abs(rot.T @ rot - np.eye(3)).max()
    if off > RIGID_TOL:
        raise CaptureError(f"{at}: transform_matrix is not rigid: |R^T R - I| = {off:.3g} > {RIGID_TOL} (scale or shear)")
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
    last: _FrameSpec | None = None
    for spec in specs:
        if spec.timestamp is None:
            continue
        if last is not None and spec.timestamp < last.timestamp:
            raise CaptureError(
                f"{where}: frames[{spec.index}] timestamp {spec.timestamp} is earlier than frames[{last.index}]'s "
                f"{last.timestamp}; frames must be listed in time order"
            )
        last = spec


def _check_frame_count(kept: int, total: int | None, where: str, conf: CaptureConfig) -> None:
    """At least 2 and at most ``conf.max_frames`` frames; ``total`` is the count before sampling."""
    how = f" after sampling one every {conf.sample_interval_s} s" if kept != total else ""
    how += f" (of {total})" if how and total is not None else ""
    if kept < 2:
        raise CaptureError(f"{where}: {kept} frame{'' if kept == 1 else 's'}{how}; a capture needs at least 2")
    if kept > conf.max_frames:
        raise CaptureError(f"{where}: {kept} frames{how}, more than capture.max_frames = {conf.max_frames}")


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
        raise CaptureError(f"{where}: must be an object {{\"<id>\": \"<name>\"}}, not {_json_type(doc)}")
    names: dict[int, str] = {}
    for key, value in doc.items():
        if not re.fullmatch(r"[0-9]+", key) or int(key) == 0:
            raise CaptureError(f"{where}: key {key!r} is not a positive integer instance id")
        if not isinstance(value, str):
            raise CaptureError(f"{where}: name of instance {key} must be a string, not {_json_type(value)}")
        names[int(key)] = value
    return names


# --------------------------------------------------------------------------- decoding


def _read_pixels(path: Path, label: str, what: str, expect: tuple[tuple[int, int], str] | None,
                 convert: str | None = None, modes: tuple[str, ...] | None = None) -> np.ndarray:
    """Decode one image file: (H, W, 3) when ``convert='RGB'``, else (H, W) in its own dtype.

    ``expect`` is ((W, H), label of the file that fixes the size); the header is checked against
    it, and against the accepted PIL ``modes``, before any pixel is decoded.
    """
    try:
        with Image.open(path) as im:
            if expect is not None and im.size != expect[0]:
                (w, h), (ew, eh) = im.size, expect[0]
                raise CaptureError(f"{label}: {what} is {w}x{h} but {expect[1]} is {ew}x{eh}; sizes must match")
            if modes is not None and im.mode not in modes:
                raise CaptureError(f"{label}: {what} has pixel mode {im.mode!r}; supported: {', '.join(modes)}")
            return np.asarray(im.convert(convert) if convert and im.mode != convert else im)
    except CaptureError:
        raise
    except _PIL_ERRORS as exc:
        raise CaptureError(f"{label}: cannot decode {what} ({_why(exc)})") from None


def _read_rgb_stack(source: _DirSource, files: Sequence[str]) -> np.ndarray:
    """(F, H, W, 3) uint8; every image must have the size of the first one."""
    first = _read_pixels(source.path(files[0]), source.show(files[0]), "image", None, "RGB")
    images = np.empty((len(files), *first.shape), np.uint8)
    images[0] = first
    expect = ((first.shape[1], first.shape[0]), source.show(files[0]))
    for i, rel in enumerate(files[1:], start=1):
        images[i] = _read_pixels(source.path(rel), source.show(rel), "image", expect, "RGB")
    return images


def _read_depth(
    path: Path, label: str, expect: tuple[tuple[int, int], str], scale: float, max_depth: float, out: np.ndarray
) -> None:
    """Decode one depth file into ``out`` ((H, W) float32 metres, 0 = no measurement)."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        raw = _read_npy(path, label, expect)
    elif suffix in DEPTH_SUFFIXES:
        raw = _read_pixels(path, label, "depth image", expect, modes=_DEPTH_MODES)
    else:
        raise CaptureError(f"{label}: unsupported depth format '{suffix}'; supported: 16-bit .png, 32-bit float .tif/.tiff, .npy")
    # Integer depth counts units of depth_unit_scale_factor; floating-point depth is metres.
    factor = scale if np.issubdtype(raw.dtype, np.integer) else 1.0
    np.multiply(raw, np.float32(factor), out=out, casting="unsafe")
    out[~((out >= 0) & (out <= max_depth))] = 0  # NaN fails both comparisons, so it is cleared too


def _read_npy(path: Path, label: str, expect: tuple[tuple[int, int], str]) -> np.ndarray:
    try:
        raw = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise CaptureError(f"{label}: cannot read depth array ({_why(exc)})") from None
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise CaptureError(f"{label}: depth array must be (H, W) numbers, got shape {raw.shape} dtype {raw.dtype}")
    (ew, eh), other = expect
    if raw.shape != (eh, ew):
        raise CaptureError(f"{label}: depth array is {raw.shape[1]}x{raw.shape[0]} but {other} is {ew}x{eh}; sizes must match")
    return raw


def _decode_bundle(plan: _BundlePlan, source: _DirSource, conf: CaptureConfig, name: str, path: str) -> Capture:
    """Decode the planned frames into preallocated arrays (see :class:`Capture` for layouts)."""
    frames = plan.frames
    images = _read_rgb_stack(source, [f.image for f in frames])
    n, h, w = images.shape[:3]
    depths = np.empty((n, h, w), np.float32) if plan.has_depth else None
    masks = np.empty((n, h, w), np.int32) if plan.has_masks else None
    for i, fr in enumerate(frames):
        expect = ((w, h), source.show(fr.image))
        if fr.size is not None and fr.size != (w, h):
            raise CaptureError(
                f"{source.show(fr.image)}: image is {w}x{h} but {source.show(TRANSFORMS)} frames[{fr.index}] "
                f"says w={fr.size[0]}, h={fr.size[1]}"
            )
        if depths is not None:
            _read_depth(source.path(fr.depth), source.show(fr.depth), expect, plan.depth_scale, conf.max_depth_m, depths[i])
        if masks is not None:
            masks[i] = _read_pixels(source.path(fr.mask), source.show(fr.mask), "mask", expect, modes=_MASK_MODES)
    if masks is not None:
        masks[masks <= 0] = -1  # formats.md: 0 in the PNG is "no instance"; -1 inside prose/
    timestamps = [np.nan if f.timestamp is None else f.timestamp for f in frames]
    return Capture(
        name=name, path=path, kind="bundle", images=images, frame_names=[f.image for f in frames],
        depths=depths, intrinsics=_k_matrices(frames),
        cam_to_world=np.stack([f.c2w_gl for f in frames]) @ GL_TO_CV,
        timestamps=None if np.isnan(timestamps).all() else np.array(timestamps, np.float64),
        gravity=plan.gravity, masks=masks, instance_names=plan.instance_names, metric=plan.metric,
    )


def _k_matrices(frames: Sequence[_FrameSpec]) -> np.ndarray:
    """(F, 3, 3) float64 K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] per frame."""
    fx, fy, cx, cy = np.array([f.pinhole for f in frames], np.float64).T
    k = np.zeros((len(frames), 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = fx, fy, cx, cy, 1.0
    return k


def _import_av(path: Path) -> Any:
    """PyAV, imported only when a video is actually decoded (optional extra)."""
    try:
        import av
    except ImportError:
        raise CaptureError(f"{path}: reading video needs PyAV, which is not installed: pip install prose[video]") from None
    return av


def _load_video(path: Path, conf: CaptureConfig, name: str) -> Capture:
    """RGB frames of the first video stream, one every ``conf.sample_interval_s`` seconds."""
    av = _import_av(path)
    sampler = _TimeSampler(conf.sample_interval_s)
    frames: list[np.ndarray] = []
    times: list[float] = []
    names: list[str] = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise CaptureError(f"{path}: no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"  # threaded decoding; frames still come in display order
            rate = float(stream.average_rate) if stream.average_rate else None
            for index, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.time is not None else (index / rate if rate else None)
                if not sampler.take(t):
                    continue
                if len(frames) == conf.max_frames:
                    raise CaptureError(f"{path}: more than capture.max_frames = {conf.max_frames} frames "
                                       f"after sampling one every {conf.sample_interval_s} s")
                rgb = frame.to_ndarray(format="rgb24")
                if frames and rgb.shape != frames[0].shape:
                    raise CaptureError(f"{path}: frame {index} is {rgb.shape[1]}x{rgb.shape[0]} but the first frame is "
                                       f"{frames[0].shape[1]}x{frames[0].shape[0]}; sizes must match")
                frames.append(rgb)
                times.append(np.nan if t is None else t)
                names.append(f"frame_{index:06d}")
    except av.error.FFmpegError as exc:
        raise CaptureError(f"{path}: cannot decode video ({_why(exc)})") from None
    _check_frame_count(len(frames), None, str(path), conf)
    return Capture(name, str(path), "video", np.stack(frames), names,
                   timestamps=np.array(times, np.float64), metric=False)


def _why(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__
