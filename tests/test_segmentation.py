"""Segmentation: the geometric backend on a constructed room, the provided backend, colour words."""

import numpy as np
import pytest

from prose.config import SegmentationConfig
from prose.io.capture import Capture, CaptureError
from prose.stages import segmentation
from prose.stages.segmentation import color_name, connected_components, fit_plane_ransac
from tests.helpers import box_surface, geometry_from_points

SPACING = 0.04


def grid(a_range, b_range, fixed, axes):
    a = np.arange(*a_range, SPACING)
    b = np.arange(*b_range, SPACING)
    ga, gb = np.meshgrid(a, b, indexing="ij")
    p = np.zeros((ga.size, 3))
    p[:, axes[0]], p[:, axes[1]], p[:, axes[2]] = ga.ravel(), gb.ravel(), fixed
    return p


def room():
    """A 5 x 4 x 2.6 m room with five objects; returns points, colours and object point ranges."""
    structure = [
        grid((0, 5), (0, 4), 0.0, (0, 1, 2)),
        grid((0, 5), (0, 4), 2.6, (0, 1, 2)),
        grid((0, 5), (0, 2.6), 0.0, (0, 2, 1)),
        grid((0, 5), (0, 2.6), 4.0, (0, 2, 1)),
        grid((0, 4), (0, 2.6), 0.0, (1, 2, 0)),
        grid((0, 4), (0, 2.6), 5.0, (1, 2, 0)),
    ]
    table = np.concatenate(
        [box_surface((2.5, 2.0, 0.75), (1.4, 0.9, 0.04), SPACING)]
        + [
            box_surface((2.5 + sx * 0.6, 2.0 + sy * 0.35, 0.37), (0.05, 0.05, 0.7), SPACING)
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
    )
    objects = {
        "table": table,
        "red": box_surface((1.0, 1.0, 0.25), (0.4, 0.4, 0.5), SPACING),
        "green": box_surface((4.0, 1.0, 0.3), (0.5, 0.4, 0.6), SPACING),
        "blue": box_surface((4.0, 3.0, 0.2), (0.4, 0.6, 0.4), SPACING),
        # A tall, wide bookcase 15 cm from the wall: its front is a big vertical plane, not a wall.
        "bookcase": box_surface((1.2, 3.7, 0.95), (1.2, 0.3, 1.9), SPACING),
    }
    palette = {
        "table": (120, 80, 40),
        "red": (200, 30, 30),
        "green": (30, 180, 40),
        "blue": (30, 40, 200),
        "bookcase": (230, 230, 225),
    }
    pts = [np.concatenate(structure)]
    cols = [np.full((len(pts[0]), 3), 170, np.uint8)]
    ranges, start = {}, len(pts[0])
    for name, p in objects.items():
        pts.append(p)
        cols.append(np.tile(np.array(palette[name], np.uint8), (len(p), 1)))
        ranges[name] = np.arange(start, start + len(p))
        start += len(p)
    return np.concatenate(pts).astype(np.float32), np.concatenate(cols), ranges


def test_geometric_segmentation_separates_objects_from_structure():
    pts, cols, ranges = room()
    geo = geometry_from_points(pts, 1, cols, voxel=SPACING)
    seg = segmentation.run(SegmentationConfig(min_instance_points=20, cluster_voxel_m=1.5 * SPACING), None, geo)
    labels = seg.label_maps[0, 0]
    n_struct = ranges["table"][0]
    assert (labels[:n_struct] == -1).mean() > 0.97  # floor, walls, ceiling removed
    found = {}
    for name, idx in ranges.items():
        idx = idx[pts[idx, 2] > 0.05]  # a box's bottom face lies on the floor plane (and is never seen)
        ids, counts = np.unique(labels[idx], return_counts=True)
        best = ids[np.argmax(counts)]
        assert best >= 0 and counts.max() / len(idx) > 0.8, name
        found[name] = int(best)
    assert len(set(found.values())) == 5  # five distinct instances
    assert len(seg.names) == 5
    assert seg.names[found["red"]] == "red object" and seg.names[found["blue"]] == "blue object"
    kinds = [p["kind"] for p in seg.info["planes"]]
    assert kinds.count("boundary") == 6


def test_geometric_segmentation_is_deterministic():
    pts, cols, _ = room()
    geo = geometry_from_points(pts, 1, cols, voxel=SPACING)
    a = segmentation.run(SegmentationConfig(), None, geo)
    b = segmentation.run(SegmentationConfig(), None, geo)
    np.testing.assert_array_equal(a.label_maps, b.label_maps)


def test_fit_plane_ransac_with_outliers():
    rng = np.random.default_rng(0)
    n = np.array([1.0, 2.0, 2.0]) / 3.0
    basis = np.linalg.svd(n[None])[2][1:]
    on = rng.uniform(-2, 2, (3000, 2)) @ basis + 1.5 * n + rng.normal(0, 0.003, (3000, 1)) * n
    pts = np.concatenate([on, rng.uniform(-2, 2, (3000, 3))])
    normal, offset = fit_plane_ransac(pts, 0.02, 300, rng)
    assert abs(abs(normal @ n) - 1) < 1e-3
    assert offset * np.sign(normal @ n) == pytest.approx(1.5, abs=0.01)


def test_connected_components_26_neighbourhood():
    pts = np.array([[0, 0, 0], [0.04, 0.04, 0.04], [0.2, 0, 0], [0.2, 0.041, 0]], np.float32)
    comp = connected_components(pts, 0.04)
    assert comp[0] == comp[1] and comp[2] == comp[3] and comp[0] != comp[2]


@pytest.mark.parametrize(
    "rgb, word",
    [
        ((0.8, 0.1, 0.1), "red"),
        ((0.1, 0.7, 0.2), "green"),
        ((0.1, 0.2, 0.8), "blue"),
        ((0.05, 0.05, 0.05), "black"),
        ((0.9, 0.9, 0.9), "white"),
        ((0.5, 0.5, 0.5), "gray"),
        ((0.5, 0.3, 0.1), "brown"),
        ((0.9, 0.8, 0.1), "yellow"),
    ],
)
def test_color_words(rgb, word):
    assert color_name(np.array(rgb)) == word


def test_provided_masks_pass_through_and_are_required():
    masks = np.full((2, 3, 4), -1, np.int32)
    masks[0, 1, 1] = 7
    masks[1, 2, 3] = 9
    cap = Capture(
        name="c",
        path="/data/cap",
        kind="bundle",
        images=np.zeros((2, 3, 4, 3), np.uint8),
        frame_names=["a", "b"],
        masks=masks,
        instance_names={7: "chair", 8: "lamp"},
    )
    seg = segmentation.run(SegmentationConfig(backend="provided"), cap, None)
    assert seg.names == {7: "chair", 9: "object"}  # only ids that appear; unnamed ids get "object"
    np.testing.assert_array_equal(seg.label_maps, masks)
    cap.masks = None
    with pytest.raises(CaptureError, match="/data/cap: segmentation.backend='provided' but the capture ships no masks"):
        segmentation.run(SegmentationConfig(backend="provided"), cap, None)


def test_provided_masks_from_a_bundle_on_disk(tmp_path):
    """masks/ PNGs (0 = none) + instances.json id -> name, read by the loader, become the stage's
    label maps with the shipped ids; an id instances.json does not name is an "object"."""
    from PIL import Image

    from prose.io.capture import load_capture
    from tests.capture_bundles import H, W, write_bundle, write_json

    write_bundle(tmp_path / "b", masks=True)
    extra = np.zeros((H, W), np.uint16)
    extra[:, : W // 2] = 7
    extra[-1, -1] = 12  # only on frame 2, absent from instances.json
    Image.fromarray(extra).save(tmp_path / "b/masks/0002.png")
    write_json(tmp_path / "b/instances.json", {"3": "chair", "7": "table", "5": "lamp"})  # 5 never appears
    seg = segmentation.run(SegmentationConfig(backend="provided"), load_capture(tmp_path / "b"), None)
    assert seg.backend == "provided" and seg.names == {3: "chair", 7: "table", 12: "object"}
    assert seg.scores == {3: 1.0, 7: 1.0, 12: 1.0}
    assert seg.label_maps.dtype == np.int32 and seg.label_maps.shape == (3, H, W)
    assert (seg.label_maps[:, :, : W // 2] == 7).all()
    assert (seg.label_maps[:2, : H // 2, W // 2 :] == 3).all() and (seg.label_maps[:2, H // 2 :, W // 2 :] == -1).all()
    assert seg.label_maps[2, -1, -1] == 12 and (seg.label_maps[2, :-1, W // 2 :] == -1).all()
    seg.save(tmp_path / "art")
    back = segmentation.Segmentation.load(tmp_path / "art")
    np.testing.assert_array_equal(back.label_maps, seg.label_maps)
    assert back.names == seg.names
