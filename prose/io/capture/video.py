"""Video uploads: the container header checked without decoding (probing), and RGB frames of
the first video stream decoded with PyAV (an optional extra, imported only here) while sampling."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from prose.config import CaptureConfig
from prose.io.capture.model import VIDEO_SUFFIXES, Capture, CaptureError, _why
from prose.io.capture.sampling import _check_frame_count, _TimeSampler

#: ISO-BMFF box types that open real .mp4 / .mov files, and the EBML magic of .webm.
_MP4_BOXES = (b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"pnot")
_EBML_MAGIC = b"\x1a\x45\xdf\xa3"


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


def _import_av(path: Path) -> Any:
    """PyAV, imported only when a video is actually decoded (optional extra)."""
    try:
        import av
    except ImportError:
        raise CaptureError(
            f"{path}: reading video needs PyAV, which is not installed: pip install prose[video]"
        ) from None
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
                    raise CaptureError(
                        f"{path}: more than capture.max_frames = {conf.max_frames} frames "
                        f"after sampling one every {conf.sample_interval_s} s"
                    )
                rgb = frame.to_ndarray(format="rgb24")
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
