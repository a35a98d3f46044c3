"""Decoding a surveyed plan into the arrays of a :class:`Capture`.

Per bundle frame, in this order: the image, depth (at its own resolution, graded by its
confidence map), and mask are decoded as stored; a distorted frame is resampled to a pinhole
image with the same K (``camera``); depth is brought onto the image's pixel grid (nearest, or
edge-aware, ``capture.depth_resample``), so that the geometry stage's 2D-3D index maps image
pixels; last, the frame is turned upright by its EXIF orientation, with K and the pose turned
alike (the same rays, so the same 3D points).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from prose.blas import cpu_threads
from prose.config import CaptureConfig
from prose.io.capture.archive import _DirSource
from prose.io.capture.bundle import _BundlePlan, _FrameSpec, _ImagesPlan
from prose.io.capture.camera import _orient, _source_grid, _turned_camera
from prose.io.capture.model import GL_TO_CV, Capture
from prose.io.capture.pixels import _read_confidence, _read_depth, _read_pixels
from prose.io.capture.resample import Grid, depth_on_grid, identity_grid, sample_bilinear_rgb, sample_nearest, scaled
from prose.io.capture.survey import LEVEL_MODES
from prose.io.frames import Frames, FrameWriter

T = TypeVar("T")
R = TypeVar("R")


def in_order(fn: Callable[[T], R], items: Sequence[T], threads: int) -> Iterator[R]:
    """``map(fn, items)`` on ``threads`` threads, in order, at most 2 x ``threads`` results ahead
    of the caller (frames decode while earlier ones are written; image and PNG decoding release
    the GIL). One thread: plain ``map``."""
    if threads <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="prose-decode") as pool:
        pending: deque[Future[R]] = deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


class _FrameSink:
    """Where decoded frames of one array go, in frame order: a preallocated array in memory, or
    (``into`` a folder) its ``<key>.npy`` artifact written frame by frame (:class:`FrameWriter`)."""

    def __init__(self, into: Path | None, key: str, shape: tuple[int, ...], dtype: Any):
        self.writer = FrameWriter(into / f"{key}.npy", shape, dtype) if into is not None else None
        self.array = np.empty(shape, dtype) if into is None else None
        self.count = 0

    def add(self, frame: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.add(frame)
        else:
            assert self.array is not None
            self.array[self.count] = frame
        self.count += 1

    def finish(self) -> Frames:
        if self.writer is not None:
            return self.writer.finish()
        assert self.array is not None
        return self.array

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.abort()


def _decode_images(plan: _ImagesPlan, source: _DirSource, name: str, path: str, into: Path | None = None) -> Capture:
    """A folder's images, each turned upright by its EXIF orientation, as one (F, H, W, 3) stack."""
    sink: _FrameSink | None = None
    try:
        for rel, orientation in zip(plan.files, plan.orientations, strict=True):
            rgb = _orient(_read_pixels(source.path(rel), source.show(rel), "image", None, "RGB"), orientation)
            if sink is None:
                sink = _FrameSink(into, "images", (len(plan.files), *rgb.shape), np.uint8)
            sink.add(rgb)  # the survey checked that every displayed size is the first one's
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    assert sink is not None  # a plan has at least 2 files
    return Capture(name, path, "images", sink.finish(), list(plan.files), metric=False)


def _decode_bundle(
    plan: _BundlePlan, source: _DirSource, conf: CaptureConfig, name: str, path: str, into: Path | None = None
) -> Capture:
    """Decode the planned frames into preallocated arrays, or (``into``) frame by frame into the
    decode artifact's ``.npy`` files there (see :class:`Capture` for layouts)."""
    frames = plan.frames
    (w, h) = frames[0].stored if frames[0].turns % 2 == 0 else frames[0].stored[::-1]
    n = len(frames)
    sinks = {"images": _FrameSink(into, "images", (n, h, w, 3), np.uint8)}
    if plan.has_depth:
        sinks["depths"] = _FrameSink(into, "depths", (n, h, w), np.float32)
    if plan.has_masks:
        sinks["masks"] = _FrameSink(into, "masks", (n, h, w), np.int32)
    ks, poses = np.empty((n, 3, 3)), np.empty((n, 4, 4))

    def upright(fr: _FrameSpec) -> dict[str, np.ndarray]:
        image, depth, mask = _decode_frame(fr, source, plan, conf)
        out = {"images": np.rot90(image, fr.turns)}
        if depth is not None:
            out["depths"] = np.rot90(depth, fr.turns)
        if mask is not None:
            ids = np.rot90(mask, fr.turns).astype(np.int32)
            ids[ids <= 0] = -1  # formats.md: 0 in the PNG is "no instance"; -1 inside prose/
            out["masks"] = ids
        return out

    try:
        for i, (fr, decoded) in enumerate(zip(frames, in_order(upright, frames, cpu_threads()))):
            for key, sink in sinks.items():
                sink.add(decoded[key])
            ks[i], poses[i] = _turned_camera(fr.camera.k_matrix(), fr.c2w_gl @ GL_TO_CV, fr.turns, fr.stored)
        arrays = {key: sink.finish() for key, sink in sinks.items()}
    except BaseException:
        for sink in sinks.values():
            sink.abort()
        raise
    images, depths, masks = arrays["images"], arrays.get("depths"), arrays.get("masks")
    timestamps = [np.nan if f.timestamp is None else f.timestamp for f in frames]
    return Capture(
        name=name,
        path=path,
        kind="bundle",
        images=images,
        frame_names=[f.image for f in frames],
        depths=depths,
        intrinsics=ks,
        cam_to_world=poses,
        timestamps=None if np.isnan(timestamps).all() else np.array(timestamps, np.float64),
        gravity=plan.gravity,
        masks=masks,
        instance_names=plan.instance_names,
        metric=plan.metric,
    )


def _decode_frame(
    fr: _FrameSpec, source: _DirSource, plan: _BundlePlan, conf: CaptureConfig
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """One frame's image (h, w, 3), depth (h, w) metres and mask (h, w) on its stored pinhole grid."""
    w, h = fr.stored
    label = source.show(fr.image)
    image = _read_pixels(source.path(fr.image), label, "image", (fr.stored, "its header"), "RGB")
    grid: Grid = identity_grid(w, h)
    if fr.camera.distorted:
        grid = _source_grid(fr.camera, w, h)
        image = sample_bilinear_rgb(image, grid)
    depth = None
    if fr.depth is not None and fr.depth_size is not None:
        depth = _read_depth(
            source.path(fr.depth), source.show(fr.depth), fr.depth_size, plan.depth_scale, conf.max_depth_m
        )
        if fr.confidence is not None:
            level = _read_confidence(source.path(fr.confidence), source.show(fr.confidence), fr.depth_size)
            depth[level < conf.min_depth_confidence] = 0
        if fr.depth_size != fr.stored or fr.camera.distorted:
            dw, dh = fr.depth_size
            depth = depth_on_grid(depth, scaled(grid, dw / w, dh / h), conf.depth_resample)
    mask = None
    if fr.mask is not None:
        mask = _read_pixels(source.path(fr.mask), source.show(fr.mask), "mask", (fr.stored, label), modes=LEVEL_MODES)
        if fr.camera.distorted:
            mask = sample_nearest(mask, grid)
    return image, depth, mask
