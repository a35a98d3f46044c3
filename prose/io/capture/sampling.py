"""Which frames a capture keeps: one every ``sample_interval_s`` seconds (:func:`sample_by_time`),
and the bounds on how many frames a capture may have after sampling."""

from __future__ import annotations

import math
from collections.abc import Sequence

from prose.config import CaptureConfig
from prose.io.capture.model import CaptureError

#: Timestamps this close to a sampling instant count as on it (float noise of 1/fps steps).
_TIME_EPS = 1e-6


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


def _check_frame_count(kept: int, total: int | None, where: str, conf: CaptureConfig) -> None:
    """At least 2 and at most ``conf.max_frames`` frames; ``total`` is the count before sampling."""
    how = f" after sampling one every {conf.sample_interval_s} s" if kept != total else ""
    how += f" (of {total})" if how and total is not None else ""
    if kept < 2:
        raise CaptureError(f"{where}: {kept} frame{'' if kept == 1 else 's'}{how}; a capture needs at least 2")
    if kept > conf.max_frames:
        raise CaptureError(f"{where}: {kept} frames{how}, more than capture.max_frames = {conf.max_frames}")
