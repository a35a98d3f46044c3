"""Video-segmenter output and how windows of it become one capture-wide labelling (method.md §3):
the segmentation stage's ``sam3`` backend runs a video segmenter (``prose.models.sam3``) over
windows of consecutive frames (:func:`prose.models.geometry_math.plan_windows`), and ids are
carried from window to window by mask IoU on the frames they share (:func:`link_instances`,
:func:`track_in_windows`). Where several masks claim a pixel, the smallest wins (:func:`label_map`).

Numpy only; the segmenter itself is any callable that yields :class:`FrameMasks`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import chain, islice

import numpy as np

from prose.models.geometry_math import plan_windows


class SegmentationError(RuntimeError):
    """The stage cannot run on what it was given (e.g. ``sam3`` without object names)."""


@dataclass
class FrameMasks:
    """The instances a video segmenter reports on one frame.

    ids: (K,) int64 track ids, unique within one window (the model's own, or global after linking);
    masks: (K, H, W) bool; scores: (K,) float32; names: K prompt names, one per instance.
    """

    ids: np.ndarray
    masks: np.ndarray
    scores: np.ndarray
    names: list[str]

    @classmethod
    def empty(cls, height: int, width: int) -> FrameMasks:
        return cls(np.zeros(0, np.int64), np.zeros((0, height, width), bool), np.zeros(0, np.float32), [])


def label_map(masks: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(H, W) int32 label map from (K, H, W) bool masks with ids (K,): where masks overlap, the
    smallest mask (by area in this frame) wins, then the lower id; -1 where no mask is."""
    out = np.full(masks.shape[1:], -1, np.int32)
    if len(ids) == 0:
        return out
    area = _flat(masks).sum(axis=1)
    # Painted largest first, so each smaller mask overwrites the larger ones under it.
    for k in np.lexsort((-np.asarray(ids), -area)):
        out[masks[k]] = ids[k]
    return out


def _flat(masks: np.ndarray) -> np.ndarray:
    """(K, H, W) -> (K, H*W), also for K = 0."""
    return masks.reshape(masks.shape[0], int(np.prod(masks.shape[1:])))


def _instances(frames: Sequence[FrameMasks]) -> tuple[np.ndarray, np.ndarray]:
    """Sorted distinct ids over ``frames`` and the prompt name of each."""
    named = {int(i): n for fm in frames for i, n in zip(fm.ids, fm.names)}
    ids = np.array(sorted(named), np.int64)
    return ids, np.array([named[int(i)] for i in ids], dtype=object)


def link_instances(previous: Sequence[FrameMasks], current: Sequence[FrameMasks], min_iou: float) -> dict[int, int]:
    """Which instance of the previous window each instance of the current one continues.

    ``previous`` and ``current`` are the two windows' results on the same shared frames. The IoU of
    two instances is that of their masks pooled over those frames. Pairs with the same prompt name
    and IoU >= ``min_iou`` are taken best first, each instance at most once. Returns
    {current id: previous id}; an instance left out starts a new id.
    """
    prev_ids, prev_names = _instances(previous)
    cur_ids, cur_names = _instances(current)
    if len(prev_ids) == 0 or len(cur_ids) == 0:
        return {}
    inter = np.zeros((len(cur_ids), len(prev_ids)))
    area_cur, area_prev = np.zeros(len(cur_ids)), np.zeros(len(prev_ids))
    for p, c in zip(previous, current, strict=True):
        a, b = _flat(c.masks).astype(np.float32), _flat(p.masks).astype(np.float32)
        ci, pi = np.searchsorted(cur_ids, c.ids), np.searchsorted(prev_ids, p.ids)
        inter[np.ix_(ci, pi)] += a @ b.T
        area_cur[ci] += a.sum(axis=1)
        area_prev[pi] += b.sum(axis=1)
    union = area_cur[:, None] + area_prev[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[cur_names[:, None] != prev_names[None, :]] = 0.0
    links: dict[int, int] = {}
    used: set[int] = set()
    for flat in np.argsort(-iou, axis=None, kind="stable"):
        c, p = np.unravel_index(flat, iou.shape)
        if iou[c, p] < min_iou:
            break
        if int(cur_ids[c]) not in links and p not in used:
            links[int(cur_ids[c])] = int(prev_ids[p])
            used.add(p)
    return links


def _to_global(fm: FrameMasks, to_global: dict[int, int], names: dict[int, str]) -> FrameMasks:
    """One frame in global ids. An unmapped instance with pixels gets the next free id (and its name
    goes into ``names``); one without pixels that is still unmapped is dropped."""
    for i, name, area in zip(fm.ids, fm.names, _flat(fm.masks).sum(axis=1)):
        if int(i) not in to_global and area > 0:
            to_global[int(i)] = len(names)
            names[len(names)] = name
    keep = np.array([int(i) in to_global for i in fm.ids], bool).reshape(-1)
    return FrameMasks(
        np.array([to_global[int(i)] for i in fm.ids[keep]], np.int64),
        fm.masks[keep],
        fm.scores[keep],
        [n for n, k in zip(fm.names, keep) if k],
    )


def track_in_windows(
    segment: Callable[[int, int], Iterable[FrameMasks]],
    n_frames: int,
    image_size: tuple[int, int],
    window_frames: int,
    window_overlap: int,
    link_iou: float,
) -> tuple[np.ndarray, dict[int, str], dict[int, float], dict]:
    """Run ``segment(start, end)`` (one FrameMasks per frame of [start, end), in order) on every
    window of :func:`plan_windows` and merge the windows into one capture-wide labelling.

    Ids: an instance continuing one of the previous window (:func:`link_instances` on the shared
    frames) keeps its id; every other instance gets the next free id, in order of first
    appearance. Shared frames keep the earlier window's labels (they come at the end of that
    window, where its tracks have the most memory). Score of an id: the highest score it had.
    Frames are consumed as they come; only the shared frames' masks are held between windows.
    Returns label_maps (F, H, W) int32, names {id: prompt}, scores {id: score} and info.
    """
    windows = plan_windows(n_frames, window_frames, window_overlap)
    maps = np.full((n_frames, *image_size), -1, np.int32)
    names: dict[int, str] = {}
    scores: dict[int, float] = {}
    carried: list[FrameMasks] = []  # the previous window's frames shared with this one, global ids
    written, report = 0, []
    for k, (start, end) in enumerate(windows):
        frames = iter(segment(start, end))
        shared = written - start  # frames the previous window already labelled
        head = list(islice(frames, shared))
        links = link_instances(carried, head, link_iou) if shared > 0 and len(head) == shared else {}
        to_global, count = dict(links), 0
        seen: set[int] = set()
        keep_from = (windows[k + 1][0] if k + 1 < len(windows) else end) - start
        carried = []
        for offset, fm in enumerate(chain(head, frames)):
            if offset >= end - start:
                raise SegmentationError(
                    f"the segmenter returned more than {end - start} frames for window [{start}, {end})"
                )
            fm = _to_global(fm, to_global, names)
            for i, sc in zip(fm.ids, fm.scores):
                scores[int(i)] = max(scores.get(int(i), 0.0), float(sc))
            seen.update(int(i) for i in fm.ids)
            if offset >= shared:
                maps[start + offset] = label_map(fm.masks, fm.ids)
            if offset >= keep_from:
                carried.append(fm)
            count = offset + 1
        if count != end - start:
            raise SegmentationError(f"the segmenter returned {count} frames for window [{start}, {end})")
        written = end
        report.append({"frames": [start, end], "instances": len(seen), "linked": len(links)})
    present = {
        int(i) for i in np.unique(maps) if i >= 0
    }  # an id seen only on frames another window labelled is dropped
    return maps, {i: n for i, n in names.items() if i in present}, {i: scores[i] for i in present}, {"windows": report}
