"""What an upload will cost, from its file headers, before any pixel is decoded (issue 13).

Every file a kept frame uses is opened for its header only (PIL reads the size, mode and EXIF
block without decoding; a ``.npy`` header is a few hundred bytes): the image's size against
``capture.max_image_pixels``, all frames' sizes against ``capture.max_total_pixels``, the sizes
of depth, confidence and masks against their image, the intrinsics against the image size and
the EXIF orientation. Both :func:`probe_capture` (at submission) and :func:`load_capture` run it.
"""

from __future__ import annotations

import struct
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image, UnidentifiedImageError

from prose.config import CaptureConfig
from prose.io.capture.archive import _Source
from prose.io.capture.bundle import TRANSFORMS, _BundlePlan, _FrameSpec, _ImagesPlan
from prose.io.capture.camera import _EXIF_DISPLAY, _check_camera_fits, _rigid_turns
from prose.io.capture.model import CaptureError, _why

#: PIL modes accepted for depth (integer: units of depth_unit_scale_factor; F: metres), confidence, masks.
DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I", "F")
LEVEL_MODES = ("L", "P", "I;16", "I;16B", "I;16L", "I")
PIL_ERRORS = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)
#: What a damaged EXIF block can raise while PIL parses it (the orientation is then unknown: 1).
_EXIF_ERRORS = (OSError, ValueError, SyntaxError, struct.error, KeyError, IndexError, TypeError, UnicodeDecodeError)
_EXIF_ORIENTATION = 0x0112
_FORMATS = {".png": ["PNG"], ".jpg": ["JPEG"], ".jpeg": ["JPEG"], ".tif": ["TIFF"], ".tiff": ["TIFF"]}
#: Depth smaller than its image must scale both sides alike (same field of view), within this.
_ASPECT_TOL = 0.01


@dataclass(frozen=True)
class _Header:
    size: tuple[int, int]  # (w, h) as stored
    mode: str  # PIL mode, or "npy:<dtype>" for a .npy array
    orientation: int = 1  # EXIF orientation of an image (1: shown as stored)

    @property
    def pixels(self) -> int:
        return self.size[0] * self.size[1]


def _header(source: _Source, rel: str, what: str, conf: CaptureConfig, npy: bool = False) -> _Header:
    """Size, mode (and an image's EXIF orientation) of one file; nothing is decoded. ``npy``: a
    ``.npy`` file is read as an array (depth, confidence), else every file as an image."""
    label = source.show(rel)
    with source.open(rel) as f:
        header = _npy_header(f, label, what) if npy and rel.lower().endswith(".npy") else _pil_header(f, label, what)
    if header.pixels > conf.max_image_pixels:
        w, h = header.size
        raise CaptureError(
            f"{label}: {what} is {w}x{h} = {header.pixels} pixels, more than capture.max_image_pixels = "
            f"{conf.max_image_pixels}"
        )
    return header


def _pil_header(f: BinaryIO, label: str, what: str) -> _Header:
    # The format its suffix names is tried first (a quarter faster than PIL's detection over all
    # formats; 6 000 headers for a 2 000-frame RGB-D bundle), then any format.
    first = _FORMATS.get(Path(label).suffix.lower())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # our own limit is lower
            try:
                im = Image.open(f, formats=first)
            except UnidentifiedImageError:
                f.seek(0)
                im = Image.open(f)
            with im:
                return _Header(im.size, im.mode, _exif_orientation(im.info.get("exif")))
    except Image.DecompressionBombError as exc:
        raise CaptureError(f"{label}: {what} has too many pixels ({_why(exc)})") from None
    except PIL_ERRORS as exc:
        raise CaptureError(f"{label}: cannot decode {what} ({_why(exc)})") from None


def _exif_orientation(raw: bytes | None) -> int:
    """The EXIF orientation tag of an image's raw EXIF block (PIL ``info['exif']``, read with the
    header: ``Image.getexif`` would decode a PNG whose eXIf chunk follows its pixels), else 1."""
    if not raw:
        return 1
    try:
        value = Image.Exif()
        value.load(raw)
        orientation = value.get(_EXIF_ORIENTATION, 1)
    except _EXIF_ERRORS:
        return 1
    return orientation if isinstance(orientation, int) and orientation in _EXIF_DISPLAY else 1


def _npy_header(f: BinaryIO, label: str, what: str) -> _Header:
    try:
        version = np.lib.format.read_magic(f)
        read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read(f)
    except (OSError, ValueError, EOFError, SyntaxError) as exc:
        raise CaptureError(f"{label}: cannot read {what} array ({_why(exc)})") from None
    if len(shape) == 3 and shape[2] == 1:
        shape = shape[:2]
    if len(shape) != 2 or dtype.kind not in "iuf":
        raise CaptureError(f"{label}: {what} array must be (H, W) numbers, got shape {shape} dtype {dtype}")
    return _Header((int(shape[1]), int(shape[0])), f"npy:{dtype.kind}")


def _check_total(n: int, size: tuple[int, int], where: str, conf: CaptureConfig) -> None:
    total = n * size[0] * size[1]
    if total > conf.max_total_pixels:
        raise CaptureError(
            f"{where}: {n} frames of {size[0]}x{size[1]} = {total} pixels, more than capture.max_total_pixels = "
            f"{conf.max_total_pixels}"
        )


def _displayed(size: tuple[int, int], turns: int) -> tuple[int, int]:
    return size if turns % 2 == 0 else (size[1], size[0])


def _check_same_size(size: tuple[int, int], label: str, first: tuple[tuple[int, int], str] | None) -> None:
    if first is not None and size != first[0]:
        (w, h), ((fw, fh), other) = size, first
        raise CaptureError(f"{label}: image is {w}x{h} but {other} is {fw}x{fh}; sizes must match")


def _survey_images(plan: _ImagesPlan, source: _Source, conf: CaptureConfig) -> _ImagesPlan:
    """Headers of a folder's images: one size for all (as displayed), within the pixel limits."""
    first: tuple[tuple[int, int], str] | None = None
    orientations = []
    for rel in plan.files:
        header = _header(source, rel, "image", conf)
        _, turns = _EXIF_DISPLAY[header.orientation]
        size = _displayed(header.size, turns)
        _check_same_size(size, source.show(rel), first)
        if first is None:
            first = (size, source.show(rel))
            _check_total(len(plan.files), size, source.root_label, conf)
        orientations.append(header.orientation)
    return replace(plan, orientations=orientations)


def _survey_bundle(plan: _BundlePlan, source: _Source, conf: CaptureConfig) -> _BundlePlan:
    """The plan's frames with their stored sizes and EXIF turns, every file's header checked."""
    frames: list[_FrameSpec] = []
    first: tuple[tuple[int, int], str] | None = None
    for spec in plan.frames:
        frame = _survey_frame(spec, source, conf)
        size = _displayed(frame.stored, frame.turns)
        _check_same_size(size, source.show(frame.image), first)
        if first is None:
            first = (size, source.show(frame.image))
            _check_total(len(plan.frames), size, source.show(TRANSFORMS), conf)
        frames.append(frame)
    return replace(plan, frames=frames)


def _survey_frame(spec: _FrameSpec, source: _Source, conf: CaptureConfig) -> _FrameSpec:
    """One frame's headers: image (declared size, camera, orientation), depth, confidence, mask."""
    label = source.show(spec.image)
    image = _header(source, spec.image, "image", conf)
    (w, h) = image.size
    if spec.size is not None and spec.size != image.size:
        raise CaptureError(
            f"{label}: image is {w}x{h} but {source.show(TRANSFORMS)} frames[{spec.index}] says "
            f"w={spec.size[0]}, h={spec.size[1]}"
        )
    _check_camera_fits(spec.camera, image.size, f"{source.show(TRANSFORMS)}: frames[{spec.index}] ({spec.image})")
    turns = _rigid_turns(image.orientation, label)
    depth_size = None
    if spec.depth is not None:
        depth = _header(source, spec.depth, "depth image", conf, npy=True)
        _check_mode(depth, DEPTH_MODES, "fiu", source.show(spec.depth), "depth image")
        _check_depth_size(depth.size, image.size, source.show(spec.depth), label, depth.mode.startswith("npy"))
        depth_size = depth.size
    if spec.confidence is not None and spec.depth is not None and depth_size is not None:
        level = _header(source, spec.confidence, "confidence map", conf, npy=True)
        _check_mode(level, LEVEL_MODES, "iu", source.show(spec.confidence), "confidence map")
        _check_equal(level.size, depth_size, source.show(spec.confidence), "confidence map", source.show(spec.depth))
    if spec.mask is not None:
        mask = _header(source, spec.mask, "mask", conf)
        _check_mode(mask, LEVEL_MODES, "iu", source.show(spec.mask), "mask")
        _check_equal(mask.size, image.size, source.show(spec.mask), "mask", label)
    return replace(spec, stored=image.size, depth_size=depth_size, turns=turns)


def _check_mode(header: _Header, modes: tuple[str, ...], npy_kinds: str, label: str, what: str) -> None:
    if header.mode.startswith("npy:"):
        if header.mode[4:] not in npy_kinds:
            raise CaptureError(f"{label}: {what} array has the wrong number type for a {what}")
    elif header.mode not in modes:
        raise CaptureError(f"{label}: {what} has pixel mode {header.mode!r}; supported: {', '.join(modes)}")


def _check_equal(size: tuple[int, int], other: tuple[int, int], label: str, what: str, other_label: str) -> None:
    if size != other:
        raise CaptureError(
            f"{label}: {what} is {size[0]}x{size[1]} but {other_label} is {other[0]}x{other[1]}; sizes must match"
        )


def _check_depth_size(size: tuple[int, int], image: tuple[int, int], label: str, image_label: str, npy: bool) -> None:
    """Depth has its image's size, or a lower resolution of the same view (both sides scaled alike)."""
    (dw, dh), (w, h) = size, image
    sx, sy = w / dw, h / dh
    if size == image or (dw <= w and dh <= h and abs(sx - sy) <= _ASPECT_TOL * max(sx, sy)):
        return
    what = "depth array" if npy else "depth image"
    raise CaptureError(
        f"{label}: {what} is {dw}x{dh} but {image_label} is {w}x{h}; sizes must match, or the depth be a lower "
        "resolution with the same aspect ratio"
    )
