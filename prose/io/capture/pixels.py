"""Pixel readers: RGB stacks, depth (16-bit PNG, float TIFF, .npy) and instance masks, each
checked against the size of the frame it belongs to before any pixel is decoded, and the
decoding of a planned bundle into the arrays of a :class:`Capture`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from prose.config import CaptureConfig
from prose.io.capture.archive import _DirSource
from prose.io.capture.bundle import TRANSFORMS, _BundlePlan, _FrameSpec
from prose.io.capture.model import GL_TO_CV, Capture, CaptureError, _why

DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
#: PIL modes accepted for depth (integer: units of depth_unit_scale_factor; F: metres) and masks.
_DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I", "F")
_MASK_MODES = ("L", "P", "I;16", "I;16B", "I;16L", "I")
_PIL_ERRORS = (OSError, ValueError, SyntaxError, Image.DecompressionBombError)


def _read_pixels(
    path: Path,
    label: str,
    what: str,
    expect: tuple[tuple[int, int], str] | None,
    convert: str | None = None,
    modes: tuple[str, ...] | None = None,
) -> np.ndarray:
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
        raise CaptureError(
            f"{label}: unsupported depth format '{suffix}'; supported: 16-bit .png, 32-bit float .tif/.tiff, .npy"
        )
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
        raise CaptureError(
            f"{label}: depth array is {raw.shape[1]}x{raw.shape[0]} but {other} is {ew}x{eh}; sizes must match"
        )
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
            rel = _layer_file(fr.depth, fr, "depth")
            _read_depth(source.path(rel), source.show(rel), expect, plan.depth_scale, conf.max_depth_m, depths[i])
        if masks is not None:
            rel = _layer_file(fr.mask, fr, "mask")
            masks[i] = _read_pixels(source.path(rel), source.show(rel), "mask", expect, modes=_MASK_MODES)
    if masks is not None:
        masks[masks <= 0] = -1  # formats.md: 0 in the PNG is "no instance"; -1 inside prose/
    timestamps = [np.nan if f.timestamp is None else f.timestamp for f in frames]
    return Capture(
        name=name,
        path=path,
        kind="bundle",
        images=images,
        frame_names=[f.image for f in frames],
        depths=depths,
        intrinsics=_k_matrices(frames),
        cam_to_world=np.stack([f.c2w_gl for f in frames]) @ GL_TO_CV,
        timestamps=None if np.isnan(timestamps).all() else np.array(timestamps, np.float64),
        gravity=plan.gravity,
        masks=masks,
        instance_names=plan.instance_names,
        metric=plan.metric,
    )


def _layer_file(rel: str | None, fr: _FrameSpec, what: str) -> str:
    """The file of a layer the plan has on every frame (the planner refuses a layer on only some)."""
    if rel is None:
        raise CaptureError(f"frames[{fr.index}] ({fr.image}) has no {what} file although the bundle has {what}")
    return rel


def _k_matrices(frames: Sequence[_FrameSpec]) -> np.ndarray:
    """(F, 3, 3) float64 K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] per frame."""
    fx, fy, cx, cy = np.array([f.pinhole for f in frames], np.float64).T
    k = np.zeros((len(frames), 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = fx, fy, cx, cy, 1.0
    return k
