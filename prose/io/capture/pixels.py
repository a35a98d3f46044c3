"""Pixel readers: RGB images, depth (16-bit PNG, float TIFF, .npy) at its own resolution,
confidence maps and instance masks. Sizes and modes were checked from the headers
(``survey``); each reader checks again that the decoded array has the size the header said."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from prose.io.capture.model import CaptureError, _why
from prose.io.capture.survey import DEPTH_MODES, LEVEL_MODES, PIL_ERRORS

DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".npy")
#: ARKit confidence levels (ARConfidenceLevel): 0 low, 1 medium, 2 high.
CONFIDENCE_LEVELS = (0, 1, 2)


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
    except PIL_ERRORS as exc:
        raise CaptureError(f"{label}: cannot decode {what} ({_why(exc)})") from None


def _read_depth(path: Path, label: str, size: tuple[int, int], scale: float, max_depth: float) -> np.ndarray:
    """One depth file as (h, w) float32 metres at its own ``size`` (w, h); 0 = no measurement."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        raw = _read_npy(path, label, "depth", size)
    elif suffix in DEPTH_SUFFIXES:
        raw = _read_pixels(path, label, "depth image", (size, "its header"), modes=DEPTH_MODES)
    else:
        raise CaptureError(
            f"{label}: unsupported depth format '{suffix}'; supported: 16-bit .png, 32-bit float .tif/.tiff, .npy"
        )
    # Integer depth counts units of depth_unit_scale_factor; floating-point depth is metres.
    factor = scale if np.issubdtype(raw.dtype, np.integer) else 1.0
    out = np.multiply(raw, np.float32(factor), dtype=np.float32, casting="unsafe")
    out[~((out >= 0) & (out <= max_depth))] = 0  # NaN fails both comparisons, so it is cleared too
    return out


def _read_confidence(path: Path, label: str, size: tuple[int, int]) -> np.ndarray:
    """(h, w) uint8 ARKit confidence levels; any value outside 0, 1, 2 is refused, naming it."""
    if path.suffix.lower() == ".npy":
        raw = _read_npy(path, label, "confidence", size)
    else:
        raw = _read_pixels(path, label, "confidence map", (size, "its depth map"), modes=LEVEL_MODES)
    if not np.issubdtype(raw.dtype, np.integer):
        raise CaptureError(f"{label}: confidence map must hold integer levels 0, 1, 2, not {raw.dtype}")
    top = int(raw.max(initial=0))
    if top > CONFIDENCE_LEVELS[-1] or int(raw.min(initial=0)) < 0:
        bad = top if top > CONFIDENCE_LEVELS[-1] else int(raw.min())
        raise CaptureError(
            f"{label}: confidence map has the value {bad}; ARKit levels are 0 (low), 1 (medium), 2 (high)"
        )
    return raw.astype(np.uint8)


def _read_npy(path: Path, label: str, what: str, size: tuple[int, int]) -> np.ndarray:
    try:
        raw = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise CaptureError(f"{label}: cannot read {what} array ({_why(exc)})") from None
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.integer) or np.issubdtype(raw.dtype, np.floating)):
        raise CaptureError(f"{label}: {what} array must be (H, W) numbers, got shape {raw.shape} dtype {raw.dtype}")
    if raw.shape != (size[1], size[0]):
        raise CaptureError(
            f"{label}: {what} array is {raw.shape[1]}x{raw.shape[0]}, its header said {size[0]}x{size[1]}"
        )
    return raw
