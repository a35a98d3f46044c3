"""Video uploads, decoded with PyAV (a default dependency, imported only here, when a video is
probed or decoded).

Probing reads the container header only: the duration (``capture.max_duration_s``), the frame
size (``capture.max_image_pixels``) and the frames that sampling will keep (``capture.max_frames``,
``capture.max_total_pixels``), so that a long video is refused before any stage. Decoding keeps
one frame every ``capture.sample_interval_s``, resized by the decoder (swscale, area filter) to
a long side of at most ``capture.video_long_side`` (method.md §1: the geometry model's working
size; a full-resolution stack is never built), and turned upright by the stream's display matrix
(a phone held in portrait records landscape pixels and a rotation).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from prose.config import CaptureConfig
from prose.io.capture.model import VIDEO_SUFFIXES, Capture, CaptureError, CaptureInfo, _why
from prose.io.capture.sampling import _check_frame_count, _TimeSampler

#: ISO-BMFF box types that open real .mp4 / .mov files, and the EBML magic of .webm.
_MP4_BOXES = (b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"pnot")
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"
#: A frame this much past max_duration_s (timestamps jitter) means the header's duration was wrong.
_DURATION_SLACK_S = 0.5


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


def _import_av() -> Any:
    """PyAV, imported when a video is probed or decoded (it loads FFmpeg's libraries)."""
    try:
        import av
    except ImportError as exc:  # a broken install, not a bad upload: no CaptureError (no 4xx)
        raise ImportError(f"reading video needs PyAV, a dependency of prose: pip install 'av>=18' ({exc})") from None
    return av


def _output_size(w: int, h: int, long_side: int) -> tuple[int, int]:
    """(w, h) scaled so that the long side is at most ``long_side`` (never enlarged)."""
    scale = min(1.0, long_side / max(w, h))
    return max(1, round(w * scale)), max(1, round(h * scale))


def _probe_video(path: Path, conf: CaptureConfig) -> CaptureInfo:
    """The container's header checked against the limits; no frame is decoded by this code."""
    _check_video_header(path)
    av = _import_av()
    try:
        with av.open(str(path)) as container:
            stream = _video_stream(container, path)
            w, h = stream.codec_context.width, stream.codec_context.height
            duration = _duration_s(container, stream)
    except av.error.FFmpegError as exc:
        raise CaptureError(f"{path}: cannot read video ({_why(exc)})") from None
    _check_frame_size(path, w, h, conf)
    if duration is not None:
        if duration > conf.max_duration_s:
            raise CaptureError(
                f"{path}: video is {duration:.1f} s long, more than capture.max_duration_s = {conf.max_duration_s:g}"
            )
        # Sampling keeps the frames at 0, interval, 2 interval ... before the end.
        kept = max(1, math.ceil(duration / conf.sample_interval_s - 1e-6))
        _check_frame_count(kept, None, str(path), conf)
        ow, oh = _output_size(w, h, conf.video_long_side)
        if kept * ow * oh > conf.max_total_pixels:
            raise CaptureError(
                f"{path}: about {kept} frames of {ow}x{oh} = {kept * ow * oh} pixels after sampling, more than "
                f"capture.max_total_pixels = {conf.max_total_pixels}"
            )
    return CaptureInfo(str(path), "video", has_depth=False, n_frames=None)


def _video_stream(container: Any, path: Path) -> Any:
    if not container.streams.video:
        raise CaptureError(f"{path}: no video stream")
    return container.streams.video[0]


def _duration_s(container: Any, stream: Any) -> float | None:
    """Seconds, from the stream's header, else the container's; None when neither says."""
    if stream.duration is not None and stream.time_base is not None:
        return float(stream.duration * stream.time_base)
    if container.duration is not None:
        return container.duration / 1_000_000  # AV_TIME_BASE
    return None


def _check_frame_size(path: Path, w: int, h: int, conf: CaptureConfig) -> None:
    if w <= 0 or h <= 0:
        raise CaptureError(f"{path}: the video stream has no frame size ({w}x{h})")
    if w * h > conf.max_image_pixels:
        raise CaptureError(
            f"{path}: video frames are {w}x{h} = {w * h} pixels, more than capture.max_image_pixels = "
            f"{conf.max_image_pixels}"
        )


def _upright(rgb: np.ndarray, rotation: float) -> np.ndarray:
    """The decoded frame as displayed: ``rotation`` is the display matrix's counter-clockwise
    angle (PyAV ``VideoFrame.rotation``). Only quarter turns are applied, as FFmpeg does."""
    turns = round(rotation / 90.0)
    if turns % 4 == 0 or abs(rotation - 90.0 * turns) > 1.0:
        return rgb
    return np.ascontiguousarray(np.rot90(rgb, turns))


def _load_video(path: Path, conf: CaptureConfig, name: str) -> Capture:
    """RGB frames of the first video stream, one every ``conf.sample_interval_s`` seconds."""
    _probe_video(path, conf)
    av = _import_av()
    sampler = _TimeSampler(conf.sample_interval_s)
    frames: list[np.ndarray] = []
    times: list[float] = []
    names: list[str] = []
    try:
        with av.open(str(path)) as container:
            stream = _video_stream(container, path)
            stream.thread_type = "AUTO"  # threaded decoding; frames still come in display order
            rate = float(stream.average_rate) if stream.average_rate else None
            for index, frame in enumerate(container.decode(stream)):
                t = frame.time if frame.time is not None else (index / rate if rate else None)
                if not sampler.take(t):
                    continue
                _check_running(path, conf, len(frames), t, times)
                rgb = _upright(_frame_rgb(frame, path, conf), frame.rotation)
                if frames and rgb.shape != frames[0].shape:
                    raise CaptureError(
                        f"{path}: frame {index} is {rgb.shape[1]}x{rgb.shape[0]} but the first frame is "
                        f"{frames[0].shape[1]}x{frames[0].shape[0]}; sizes must match"
                    )
                frames.append(rgb)
                times.append(np.nan if t is None else t)
                names.append(f"frame_{index:06d}")
    except av.error.FFmpegError as exc:
        raise CaptureError(f"{path}: cannot decode video ({_why(exc)})") from None
    _check_frame_count(len(frames), None, str(path), conf)
    return Capture(
        name, str(path), "video", np.stack(frames), names, timestamps=np.array(times, np.float64), metric=False
    )


def _frame_rgb(frame: Any, path: Path, conf: CaptureConfig) -> np.ndarray:
    """(h, w, 3) uint8 RGB of one decoded frame, resized by the decoder to the working size."""
    _check_frame_size(path, frame.width, frame.height, conf)
    ow, oh = _output_size(frame.width, frame.height, conf.video_long_side)
    if (ow, oh) == (frame.width, frame.height):
        return frame.to_ndarray(format="rgb24")
    return frame.to_ndarray(format="rgb24", width=ow, height=oh, interpolation="AREA")


def _check_running(path: Path, conf: CaptureConfig, kept: int, t: float | None, times: list[float]) -> None:
    """Limits while decoding, for containers whose header gave no duration or a wrong one."""
    if kept == conf.max_frames:
        raise CaptureError(
            f"{path}: more than capture.max_frames = {conf.max_frames} frames "
            f"after sampling one every {conf.sample_interval_s} s"
        )
    if t is not None and times and not math.isnan(times[0]) and t - times[0] > conf.max_duration_s + _DURATION_SLACK_S:
        raise CaptureError(
            f"{path}: video runs past {conf.max_duration_s:g} s (capture.max_duration_s), though its header said less"
        )
