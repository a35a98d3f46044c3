"""Set-of-Marks rendering: outlined crops with legible markers, adaptive grids within the pixel
budget, context frames (REF above SRC) and side-by-side pair images."""

import numpy as np
import pytest

from prose.stages.correspondence.set_of_marks import (
    DIM,
    OUTLINE,
    CaptureView,
    Renderer,
    fill_speckles,
    fit_scale,
    grid_capacity,
    grid_shape,
    label_anchors,
)
from tests.helpers import marked_scene

RED, BLUE = (200, 30, 30), (40, 60, 200)


def renderer(ref_objects, src_objects, **kw):
    views = []
    for objs in (ref_objects, src_objects):
        images, labels, graph, _ = marked_scene(objs)
        views.append(CaptureView(images, labels, graph))
    return Renderer(*views, **kw)


def is_outline(pixels):
    return np.all(pixels == OUTLINE, axis=-1)


@pytest.mark.parametrize("n, shape", [(1, (1, 1)), (2, (1, 2)), (3, (2, 2)), (5, (2, 3)), (10, (3, 4)), (40, (6, 7))])
def test_grid_shape_adapts_to_the_count(n, shape):
    rows, cols = grid_shape(n)
    assert (rows, cols) == shape and rows * cols >= n and (rows - 1) * cols < n


def test_crop_outlines_the_silhouette_and_dims_the_background():
    r = renderer([(0.5, RED, (20, 30))], [(0.5, BLUE, (20, 30))], cell_px=128, padding=0.25)
    crop = r.crop("reference", 0)
    assert crop.shape == (128, 128, 3)
    # the 30 px tall object fills 1/1.5 of the window: rows ~21..106; its centre keeps the full colour
    assert tuple(crop[64, 64]) == RED
    outline = is_outline(crop)
    assert outline[:, 64].sum() >= 4 and not outline[64, 64]  # above and below the object, never on it
    ys = np.flatnonzero(outline[:, 64])
    assert 10 < ys.min() < 25 and 100 < ys.max() < 118
    # background (the frame's grey 200) is dimmed
    assert crop[2, 100, 0] == int(200 * DIM)
    assert r.crop("reference", 0) is crop  # cut once, reused by every grid


def test_grid_stamps_markers_with_a_halo_and_keeps_the_budget():
    objs = [(0.1 * i, RED, (10, 12)) for i in range(12)]
    r = renderer(objs, objs, cell_px=256, pixels=200_000, long_side=600)
    marked = [(i + 1, i) for i in range(12)]
    img = r.grid("reference", marked, "REFERENCE objects")
    h, w = img.shape[:2]
    assert h * w <= 200_000 and max(h, w) <= 600
    rows, cols = grid_shape(12)
    cell = (w - 4) // cols - 4
    assert cell < 256  # cells shrank to fit
    # marker of the first cell: white text and a black halo at its top-left corner
    corner = img[28 + 4 : 28 + 4 + cell // 4, 4 : 4 + cell // 4]
    assert (corner == 255).all(-1).sum() > 10 and (corner == 0).all(-1).sum() > 10


def test_grid_capacity_is_the_most_crops_a_grid_holds_in_its_budget():
    assert grid_capacity(1 << 20, 1024) == 361  # 19 x 19 cells of 48 px (52 with the gutter)
    assert grid_capacity(10_000, 1024) == 2 and grid_capacity(4096, 1024) == 0
    objs = [(0.1 * i, RED, (10, 12)) for i in range(4)]
    r = renderer(objs, objs, cell_px=256, pixels=10_000, long_side=1024)
    two = r.grid("reference", [(1, 0), (2, 1)], "REFERENCE objects")
    three = r.grid("reference", [(1, 0), (2, 1), (3, 2)], "REFERENCE objects")
    assert two.shape[0] * two.shape[1] <= 10_000 < three.shape[0] * three.shape[1]  # three outgrow it


def test_context_puts_reference_on_top_and_labels_visible_nodes():
    r = renderer([(0.5, RED, (20, 30)), (0.6, RED, (20, 20))], [(0.5, BLUE, (20, 30)), (0.4, BLUE, (16, 16))])
    img, shown = r.context([(1, 0), (2, 1)], [(3, 0), (4, 1)])
    half = img.shape[0] // 2
    top, bottom = img[:half].reshape(-1, 3), img[half:].reshape(-1, 3)
    assert (top == RED).all(1).sum() > 100 and (top == BLUE).all(1).sum() == 0
    assert (bottom == BLUE).all(1).sum() > 100 and (bottom == RED).all(1).sum() == 0
    assert sorted(shown) == [1, 3]  # nodes 1 live in frame 1, nodes 0 in frame 0: one frame per capture
    assert is_outline(img).sum() > 50


def test_context_frame_shows_most_nodes():
    objs = [(0.5, RED, (10, 10))] * 5  # nodes alternate between frames 0 and 1: frame 0 holds 3
    r = renderer(objs, objs)
    assert r.context_frame("reference", [0, 1, 2, 3, 4]) == 0
    assert r.context_frame("reference", [1, 3]) == 1


def test_pair_image_is_reference_left_source_right():
    r = renderer([(0.5, RED, (20, 30))], [(0.5, BLUE, (20, 30))], cell_px=100)
    img = r.pair_image(0, 0)
    left, right = img[:, : img.shape[1] // 2].reshape(-1, 3), img[:, img.shape[1] // 2 :].reshape(-1, 3)
    assert (left == RED).all(1).sum() > 500 and (left == BLUE).all(1).sum() == 0
    assert (right == BLUE).all(1).sum() > 500 and (right == RED).all(1).sum() == 0


def test_helpers():
    labels = np.full((12, 12), -1, np.int32)
    labels[2:6, 2:6] = 3
    labels[3, 3] = -1  # a dropout speckle inside the object
    filled = fill_speckles(labels)
    assert filled[3, 3] == 3 and filled[11, 11] == -1 and filled[7, 7] == 3  # holes filled, masks grow by 2 px
    anchors = label_anchors(filled, filled == 3, min_pixels=4)
    assert filled[anchors[3][1], anchors[3][0]] == 3
    assert fit_scale(2000, 1000, 500_000, 4000) == pytest.approx(0.5)
    assert fit_scale(2000, 1000, 10**9, 1000) == pytest.approx(0.5)
    assert fit_scale(100, 100, 10**9, 1000) == 1.0
    with pytest.raises(ValueError, match="differ in frames or size"):
        images, labels3, graph, _ = marked_scene([(0.5, RED, (4, 4))])
        CaptureView(images[:, :10], labels3, graph)


def test_a_view_of_grid_label_maps_draws_at_image_size():
    """Fused label maps on a stride-2 pixel grid: each frame is drawn at image size, every pixel
    taking its cell's id, so a node's box is its image box to within one cell."""
    images, labels, graph, _ = marked_scene([(0.5, RED, (10, 12)), (0.8, BLUE, (7, 9))], n_frames=1)
    grid = np.ascontiguousarray(labels[:, 1::2, 1::2])
    view, full = CaptureView(images, grid, graph, stride=2), CaptureView(images, labels, graph)
    assert view.frame_labels(0).shape == images.shape[1:3]
    for node in (0, 1):
        got, want = view.box(0, node), full.box(0, node)
        assert all(abs(g.start - w.start) <= 1 and abs(g.stop - w.stop) <= 1 for g, w in zip(got, want))
        assert view.areas[0, node] == (grid[0] == node).sum()
    assert (view.frame_labels(0)[1::2, 1::2] == grid[0]).all()
    with pytest.raises(ValueError, match=r"stride 2: \(1, 48, 64\) expected"):
        CaptureView(images, labels, graph, stride=2)
