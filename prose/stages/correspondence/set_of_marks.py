"""Set-of-Marks rendering for the VLM correspondence stage (method.md §5).

Per height bin the VLM sees three images:

1. a REF crop grid: one square crop per reference node from its best frame (the frame with its
   largest mask), widened by ``crop_padding`` around the mask box, the background dimmed, the
   silhouette outlined, and the node's marker stamped at the top-left with a dark halo;
2. the same SRC grid;
3. a context image: for each capture the one frame that shows most of the bin's nodes (REF on
   top, SRC below), every shown node outlined and labelled with its marker.

Markers share one namespace over the pair (REF ``1..N``, SRC ``N+1..N+M``; chosen by the caller),
so a returned pair of numbers names a candidate correspondence. Verification shows the two
crops of one candidate side by side (:meth:`Renderer.pair_image`).

Grids adapt to the count (``ceil(sqrt(n))`` columns) and every image stays within the pixel
budget and the long side the VLM client accepts, by shrinking cells, never by dropping nodes,
down to a readable cell (:func:`grid_capacity` says how many crops that leaves room for).
Crops are cut once per node and reused by every grid; all pixel work is numpy on whole arrays
and PIL resizes; only the marker text is drawn per node.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image as PILImage
from PIL import ImageDraw, ImageFont
from scipy import ndimage

from prose.io.frames import Frames
from prose.stages.fusion import frame_areas
from prose.stages.geometry import from_grid, grid_size
from prose.stages.parsed import ParsedCapture
from prose.stages.scene_graph import SceneGraph

OUTLINE = np.array([255, 230, 0], np.uint8)  # bright yellow: visible on most materials
HALO = (0, 0, 0)
TEXT = (255, 255, 255)
BACKGROUND = 96  # grey of padding outside the frame
DIM = 0.55  # background brightness inside a crop (the object stays at full brightness)
HEADER_PX = 28
GUTTER_PX = 4
MIN_CELL_PX = 48


@lru_cache(maxsize=32)
def font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """The scalable font bundled with Pillow (no system font needed)."""
    return ImageFont.load_default(size=max(8, int(size)))


@dataclass
class CaptureView:
    """What rendering needs of one capture. images: (F, H, W, 3) uint8 RGB; label_maps: fused
    node ids (-1 none), the ids of ``graph.nodes``, on the geometry's pixel grid of stride
    ``stride`` ((F, H, W) at stride 1; :class:`prose.stages.geometry.Geometry`). A frame's
    image-size map (each pixel its cell's id) is made when a crop first needs it."""

    images: Frames
    label_maps: np.ndarray
    graph: SceneGraph
    stride: int = 1

    @classmethod
    def of(cls, parsed: ParsedCapture) -> CaptureView:
        return cls(parsed.capture.images, parsed.fusion.label_maps, parsed.fusion.graph, parsed.geometry.pixel_stride)

    def __post_init__(self) -> None:
        size = (int(self.images.shape[1]), int(self.images.shape[2]))
        grid = (len(self.images), *grid_size(size, self.stride))
        if self.label_maps.shape != grid:
            raise ValueError(
                f"images {self.images.shape} and fused label maps {self.label_maps.shape} differ in frames or "
                f"size (stride {self.stride}: {grid} expected); render from the capture the fusion was run on"
            )
        n = max((nd.id for nd in self.graph.nodes), default=-1) + 1
        self.areas = frame_areas(self.label_maps, n)  # (F, n) grid cells of every node in every frame
        self._full: dict[int, np.ndarray] = {}
        self._clean: dict[int, np.ndarray] = {}
        self._boxes: dict[int, list] = {}

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])

    def frame_labels(self, frame: int) -> np.ndarray:
        """(H, W) int32 fused node id of every pixel of one frame (cached)."""
        if frame not in self._full:
            self._full[frame] = from_grid(self.label_maps[frame : frame + 1], self.stride, self.image_size)[0]
        return self._full[frame]

    def box(self, frame: int, node_id: int) -> tuple[slice, slice] | None:
        """(rows, cols) slices of a node's mask in one frame, None when absent (one pass per frame)."""
        if frame not in self._boxes:
            self._boxes[frame] = ndimage.find_objects(self.frame_labels(frame) + 1)
        boxes = self._boxes[frame]
        return boxes[node_id] if node_id < len(boxes) else None

    def labels(self, frame: int) -> np.ndarray:
        """(H, W) int32 fused label map of one frame with depth-dropout speckles filled (cached)."""
        if frame not in self._clean:
            self._clean[frame] = fill_speckles(self.frame_labels(frame))
        return self._clean[frame]


@lru_cache(maxsize=4096)
def marker_patch(text: str, size: int) -> PILImage.Image:
    """RGBA patch of ``text`` in white with a dark halo (stroke), rendered once per text and size."""
    stroke = max(2, size // 7)
    f = font(size)
    left, top, right, bottom = f.getbbox(text, stroke_width=stroke)  # whole pixels for an int stroke
    patch = PILImage.new("RGBA", (int(right - left), int(bottom - top)), (0, 0, 0, 0))
    ImageDraw.Draw(patch).text((-left, -top), text, fill=TEXT, font=f, stroke_width=stroke, stroke_fill=HALO)
    return patch


def stamp(img: PILImage.Image, text: str, xy: tuple[int, int], size: int, anchor: str = "lt") -> None:
    """Paste ``text`` (white, dark halo: reads on any background) with its top-left ('lt'),
    left-middle ('lm') or centre ('mm') at ``xy``."""
    patch = marker_patch(text, int(size))
    x, y = xy
    if anchor[0] == "m":
        x -= patch.width // 2
    if anchor[1] == "m":
        y -= patch.height // 2
    # kept inside the image: a marker cut off at the border would be misread
    x = min(max(int(x), 0), max(img.width - patch.width, 0))
    y = min(max(int(y), 0), max(img.height - patch.height, 0))
    img.paste(patch, (x, y), patch)


def ring(mask: np.ndarray, width: int) -> np.ndarray:
    """(H, W) bool pixels within ``width`` px outside ``mask`` (H, W) bool: the outline."""
    grown = mask.copy()
    for _ in range(max(1, width)):
        g = grown.copy()
        g[1:] |= grown[:-1]
        g[:-1] |= grown[1:]
        g[:, 1:] |= grown[:, :-1]
        g[:, :-1] |= grown[:, 1:]
        grown = g
    return grown & ~mask


def fill_speckles(labels: np.ndarray, reach: int = 2) -> np.ndarray:
    """(H, W) int32 label map with unlabelled pixels (-1) within ``reach`` px of a node given that
    node's id (the largest nearby): depth dropouts punch small holes that would otherwise be
    outlined as edges. Numpy max filter, separable, ``reach`` passes of 3 x 3."""
    grown = labels.astype(np.int32, copy=True)
    for _ in range(reach):
        for axis in (0, 1):
            g = grown.copy()
            a, b = [slice(None)] * 2, [slice(None)] * 2
            a[axis], b[axis] = slice(1, None), slice(None, -1)
            np.maximum(g[tuple(a)], grown[tuple(b)], out=g[tuple(a)])
            np.maximum(g[tuple(b)], grown[tuple(a)], out=g[tuple(b)])
            grown = g
    return np.where(labels < 0, grown, labels).astype(np.int32)


def label_anchors(labels: np.ndarray, sel: np.ndarray, min_pixels: int = 16) -> dict[int, tuple[int, int]]:
    """Where to print each selected node's marker: (x, y) of its mask pixel nearest the mask's
    median, so the number sits on the object. Nodes with fewer than ``min_pixels`` are left out."""
    ys, xs = np.nonzero(sel)
    lab = labels[ys, xs]
    order = np.argsort(lab, kind="stable")
    ys, xs, lab = ys[order], xs[order], lab[order]
    ids, starts, counts = np.unique(lab, return_index=True, return_counts=True)
    out = {}
    for node, a, n in zip(ids, starts, counts):
        if n < min_pixels:
            continue
        y, x = ys[a : a + n], xs[a : a + n]
        k = np.argmin((y - np.median(y)) ** 2 + (x - np.median(x)) ** 2)
        out[int(node)] = (int(x[k]), int(y[k]))
    return out


def grid_shape(n: int) -> tuple[int, int]:
    """(rows, cols) for n cells, near-square, wider than tall."""
    cols = max(1, math.ceil(math.sqrt(n)))
    return max(1, math.ceil(n / cols)), cols


def fit_scale(width: int, height: int, pixels: int, long_side: int) -> float:
    """Largest scale ≤ 1 that keeps width·height within ``pixels`` and both sides within ``long_side``."""
    return min(1.0, math.sqrt(pixels / max(1, width * height)), long_side / max(width, height))


def grid_cell(rows: int, cols: int, cell_px: int, pixels: int, long_side: int) -> int:
    """Largest cell side ≤ ``cell_px`` whose grid (gutters and header included) fits the pixel
    budget and the long side; never below MIN_CELL_PX (a crop smaller than that is unreadable)."""

    def size(c: int) -> tuple[int, int]:
        return cols * (c + GUTTER_PX) + GUTTER_PX, rows * (c + GUTTER_PX) + GUTTER_PX + HEADER_PX

    cell = max(MIN_CELL_PX, int(cell_px * fit_scale(*size(cell_px), pixels, long_side)))
    while cell > MIN_CELL_PX and (size(cell)[0] * size(cell)[1] > pixels or max(size(cell)) > long_side):
        cell -= 1
    return cell


def grid_capacity(pixels: int, long_side: int) -> int:
    """Most crops one grid holds with cells of at least MIN_CELL_PX within the pixel budget and
    the long side (0 when not even one fits): beyond it :func:`grid_cell` stops shrinking and the
    grid outgrows its budget, so a caller with more nodes splits them over several queries."""
    n = 0
    while True:
        rows, cols = grid_shape(n + 1)
        w = cols * (MIN_CELL_PX + GUTTER_PX) + GUTTER_PX
        h = rows * (MIN_CELL_PX + GUTTER_PX) + GUTTER_PX + HEADER_PX
        if w * h > pixels or max(w, h) > long_side:
            return n
        n += 1


class Renderer:
    """Crops, grids, context and pair images of one pair of captures (module docstring)."""

    def __init__(
        self,
        reference: CaptureView,
        source: CaptureView,
        cell_px: int = 256,
        padding: float = 0.25,
        pixels: int = 1 << 20,
        long_side: int = 1024,
    ):
        self.views = {"reference": reference, "source": source}
        self.cell_px, self.padding, self.pixels, self.long_side = cell_px, padding, pixels, long_side
        self._crops: dict[tuple[str, int], np.ndarray] = {}

    def crop(self, role: str, node_id: int) -> np.ndarray:
        """(cell_px, cell_px, 3) uint8 outlined crop of one node from its best frame (cached)."""
        key = (role, int(node_id))
        if key not in self._crops:
            self._crops[key] = self._cut(self.views[role], int(node_id))
        return self._crops[key]

    def _cut(self, view: CaptureView, node_id: int) -> np.ndarray:
        frame = view.graph.node(node_id).best_frame
        box = view.box(frame, node_id)
        c = self.cell_px
        if box is None:  # not visible in its best frame (cannot happen for fused nodes): grey cell
            return np.full((c, c, 3), BACKGROUND, np.uint8)
        rows, cols = box
        side = max(rows.stop - rows.start, cols.stop - cols.start, 8) * (1 + 2 * self.padding)
        side = int(math.ceil(side))
        top = int(round((rows.start + rows.stop - 1) / 2 - side / 2))
        left = int(round((cols.start + cols.stop - 1) / 2 - side / 2))
        h, w = view.image_size
        win = np.full((side, side, 3), BACKGROUND, np.uint8)
        win_mask = np.zeros((side, side), bool)
        y0, y1, x0, x1 = max(top, 0), min(top + side, h), max(left, 0), min(left + side, w)
        win[y0 - top : y1 - top, x0 - left : x1 - left] = view.images[frame, y0:y1, x0:x1]
        win_mask[y0 - top : y1 - top, x0 - left : x1 - left] = (
            fill_speckles(view.frame_labels(frame)[y0:y1, x0:x1]) == node_id
        )
        img = np.asarray(PILImage.fromarray(win).resize((c, c), PILImage.Resampling.BILINEAR))
        m = np.asarray(PILImage.fromarray(win_mask).resize((c, c), PILImage.Resampling.NEAREST))
        out = np.where(m[..., None], img, (img * DIM).astype(np.uint8))
        out[ring(m, max(2, c // 80))] = OUTLINE
        return out

    def grid(self, role: str, marked: list[tuple[int, int]], title: str) -> np.ndarray:
        """(H, W, 3) uint8 grid of the crops of ``marked`` = [(marker, node id)], in that order."""
        n = max(1, len(marked))
        rows, cols = grid_shape(n)
        cell = grid_cell(rows, cols, self.cell_px, self.pixels, self.long_side)
        step = cell + GUTTER_PX
        canvas = np.full((rows * step + GUTTER_PX + HEADER_PX, cols * step + GUTTER_PX, 3), 32, np.uint8)
        for k, (_, node_id) in enumerate(marked):
            crop = self.crop(role, node_id)
            if crop.shape[0] != cell:
                crop = np.asarray(PILImage.fromarray(crop).resize((cell, cell), PILImage.Resampling.BILINEAR))
            r, q = divmod(k, cols)
            y, x = HEADER_PX + GUTTER_PX + r * step, GUTTER_PX + q * step
            canvas[y : y + cell, x : x + cell] = crop
        img = PILImage.fromarray(canvas)
        stamp(img, title, (GUTTER_PX, HEADER_PX // 2), HEADER_PX - 8, anchor="lm")
        size = max(14, cell // 6)
        for k, (marker, _) in enumerate(marked):
            r, q = divmod(k, cols)
            stamp(img, str(marker), (GUTTER_PX + q * step + 4, HEADER_PX + GUTTER_PX + r * step + 3), size)
        return np.asarray(img)

    def context_frame(self, role: str, node_ids: list[int]) -> int:
        """The frame of ``role`` that shows most of ``node_ids`` (then: most of their pixels)."""
        view = self.views[role]
        a = view.areas[:, np.asarray(node_ids, int)] if node_ids else np.zeros((len(view.areas), 0))
        seen = (a >= 64).sum(1)  # a few pixels of a node is not "showing" it
        return int(np.lexsort((-a.sum(1), -seen))[0])

    def _context_panel(self, role: str, marked: list[tuple[int, int]], scale: float, title: str):
        """One capture's labelled context frame, scaled; returns (image, markers shown)."""
        view = self.views[role]
        ids = [n for _, n in marked]
        f = self.context_frame(role, ids)
        h, w = view.image_size
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        img = np.asarray(PILImage.fromarray(view.images[f]).resize(size, PILImage.Resampling.BILINEAR)).copy()
        labels = np.asarray(PILImage.fromarray(view.labels(f)).resize(size, PILImage.Resampling.NEAREST))
        sel = np.isin(labels, ids)
        edge = np.zeros_like(sel)
        edge[1:] |= labels[1:] != labels[:-1]
        edge[:-1] |= labels[1:] != labels[:-1]
        edge[:, 1:] |= labels[:, 1:] != labels[:, :-1]
        edge[:, :-1] |= labels[:, 1:] != labels[:, :-1]
        img[ring(edge & sel, 1) | (edge & sel)] = OUTLINE
        pil = PILImage.fromarray(np.concatenate([np.full((HEADER_PX, size[0], 3), 32, np.uint8), img]))
        stamp(pil, title, (GUTTER_PX, HEADER_PX // 2), HEADER_PX - 8, anchor="lm")
        anchors = label_anchors(labels, sel)
        shown = []
        for marker, node in marked:
            if node in anchors:
                x, y = anchors[node]
                stamp(pil, str(marker), (x, y + HEADER_PX), max(14, size[1] // 18), anchor="mm")
                shown.append(marker)
        return np.asarray(pil), shown

    def context(self, ref_marked: list[tuple[int, int]], src_marked: list[tuple[int, int]]):
        """(H, W, 3) uint8: REF context frame above SRC, both labelled; and the markers visible in it."""
        h_r, w_r = self.views["reference"].image_size
        h_s, w_s = self.views["source"].image_size
        width, height = max(w_r, w_s), h_r + h_s + 2 * HEADER_PX
        scale = fit_scale(width, height, self.pixels, self.long_side)
        top, shown_r = self._context_panel("reference", ref_marked, scale, "REFERENCE (context)")
        bottom, shown_s = self._context_panel("source", src_marked, scale, "SOURCE (context)")
        out = np.full((top.shape[0] + bottom.shape[0] + GUTTER_PX, max(top.shape[1], bottom.shape[1]), 3), 32, np.uint8)
        out[: top.shape[0], : top.shape[1]] = top
        out[top.shape[0] + GUTTER_PX :, : bottom.shape[1]] = bottom
        return out, shown_r + shown_s

    def pair_image(self, reference_node: int, source_node: int) -> np.ndarray:
        """(H, W, 3) uint8: the reference crop (left) and the source crop (right) of one candidate."""
        a, b = self.crop("reference", reference_node), self.crop("source", source_node)
        c = a.shape[0]
        canvas = np.full((c + HEADER_PX + 2 * GUTTER_PX, 2 * c + 3 * GUTTER_PX, 3), 32, np.uint8)
        canvas[HEADER_PX + GUTTER_PX : HEADER_PX + GUTTER_PX + c, GUTTER_PX : GUTTER_PX + c] = a
        canvas[HEADER_PX + GUTTER_PX : HEADER_PX + GUTTER_PX + c, 2 * GUTTER_PX + c : 2 * GUTTER_PX + 2 * c] = b
        pil = PILImage.fromarray(canvas)
        stamp(pil, "LEFT: reference", (GUTTER_PX, HEADER_PX // 2), HEADER_PX - 10, anchor="lm")
        stamp(pil, "RIGHT: source", (2 * GUTTER_PX + c, HEADER_PX // 2), HEADER_PX - 10, anchor="lm")
        scale = fit_scale(canvas.shape[1], canvas.shape[0], self.pixels, self.long_side)
        if scale < 1:
            pil = pil.resize(
                (max(1, round(canvas.shape[1] * scale)), max(1, round(canvas.shape[0] * scale))),
                PILImage.Resampling.BILINEAR,
            )
        return np.asarray(pil)
