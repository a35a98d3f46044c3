"""``prose.io.capture`` on captures as devices export them (issue 12 item 4): depth at a lower
resolution than RGB, ARKit confidence maps, OPENCV / OPENCV_FISHEYE lens distortion, EXIF
orientation. Each test writes the device's form of a scene whose truth it knows and checks that
the loader returns the pinhole, image-resolution, upright capture of that scene."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from prose.config import CaptureConfig
from prose.io.capture import Capture, load_capture, probe_capture
from tests.capture_bundles import H, W, depth_mm, edit, fails, write_bundle

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


def backproject(cap: Capture, f: int) -> np.ndarray:
    """(H, W, 3) world points of frame ``f`` (pixel (u, v) is the ray through (u+0.5, v+0.5))."""
    h, w = cap.image_size
    v, u = np.mgrid[0:h, 0:w] + 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cap.intrinsics[f]).T
    cam = rays * cap.depths[f][..., None]
    return cam @ cap.cam_to_world[f][:3, :3].T + cap.cam_to_world[f][:3, 3]


def rewrite_depth(root: Path, size: tuple[int, int], make=None) -> list[np.ndarray]:
    """Every depth PNG of ``root`` replaced by a (h, w) uint16 map: ``make(i)``, else a ramp."""
    w, h = size
    maps = []
    for i, path in enumerate(sorted((root / "depth").glob("*.png"))):
        v, u = np.mgrid[0:h, 0:w]
        depth = make(i) if make else (1000 + 37 * u + 11 * v + 100 * i).astype(np.uint16)
        Image.fromarray(depth).save(path)
        maps.append(depth)
    return maps


# --------------------------------------------------------------------------- depth below RGB resolution


@pytest.mark.parametrize("size", [(16, 12), (8, 6), (W, H)], ids=["half", "quarter", "same"])
def test_low_resolution_depth_nearest_on_the_image_grid(tmp_path: Path, size: tuple[int, int]) -> None:
    write_bundle(tmp_path / "room")
    maps = rewrite_depth(tmp_path / "room", size)
    cap = load_capture(tmp_path / "room")
    assert cap.depths.shape == (3, H, W)
    rows = np.floor((np.arange(H) + 0.5) * size[1] / H).astype(int)  # the depth pixel under each centre
    cols = np.floor((np.arange(W) + 0.5) * size[0] / W).astype(int)
    for i in range(3):
        np.testing.assert_allclose(cap.depths[i], maps[i][np.ix_(rows, cols)] * 0.001, rtol=1e-6)


def test_iphone_sizes_non_integer_ratio(tmp_path: Path) -> None:
    """256x192 beside 640x480 (ratio 2.5), as test_capture_lowres measures on a rendered pair."""
    root = tmp_path / "phone"
    write_bundle(root, n=2)
    for i in range(2):
        Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(root / f"images/{i:04d}.png")
    edit(root, lambda d: d.update(w=640, h=480, fl_x=500.0, fl_y=500.0, cx=320.0, cy=240.0))
    maps = rewrite_depth(
        root, (256, 192), lambda i: (1000 + 10 * np.arange(256) + 5 * np.arange(192)[:, None]).astype(np.uint16)
    )
    cap = load_capture(root)
    assert cap.depths.shape == (2, 480, 640)
    assert cap.depths[0, 0, 0] == pytest.approx(maps[0][0, 0] * 0.001)
    assert cap.depths[0, 479, 639] == pytest.approx(maps[0][191, 255] * 0.001)
    assert cap.depths[0, 3, 3] == pytest.approx(maps[0][1, 1] * 0.001)  # (3.5 / 2.5 = 1.4 -> 1)


def step_and_ramp(i: int) -> np.ndarray:
    """(12, 16) mm: a ramp (one sloped surface) on the left, a 1 m / 3 m step on the right."""
    v, u = np.mgrid[0:12, 0:16]
    depth = 2000 + 20 * u + 10 * v
    depth[:, 8:] = np.where(u[:, 8:] < 12, 1000, 3000)
    return depth.astype(np.uint16)


def test_edge_aware_interpolates_surfaces_never_edges(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room")
    low = rewrite_depth(tmp_path / "room", (16, 12), step_and_ramp)[0] * 0.001
    smooth = load_capture(tmp_path / "room", CaptureConfig(depth_resample="edge_aware")).depths[0]
    nearest = load_capture(tmp_path / "room").depths[0]
    # On the ramp, bilinear: pixel (u, v) of the image is (u + 0.5) / 2 - 0.5 in depth-pixel indices.
    v, u = np.mgrid[1:23, 1:15]
    fu, fv = (u + 0.5) / 2 - 0.5, (v + 0.5) / 2 - 0.5
    np.testing.assert_allclose(smooth[1:23, 1:15], 2.0 + 0.02 * fu + 0.01 * fv, atol=1e-5)
    assert not np.allclose(nearest[1:23, 1:15], smooth[1:23, 1:15])
    # Across the step only the two surfaces' depths exist: nothing invented in between.
    assert set(np.unique(smooth[:, 16:]).round(4)) == {1.0, 3.0}
    np.testing.assert_array_equal(smooth[:, 16:], nearest[:, 16:])
    assert set(np.unique(low[:, 8:])) == {1.0, 3.0}


@pytest.mark.parametrize(
    ("size", "problem"),
    [((2 * W, 2 * H), "sizes must match"), ((16, 16), "same aspect ratio"), ((W - 2, H), "same aspect ratio")],
    ids=["larger", "square", "cropped"],
)
def test_depth_size_that_is_no_downscale_refused(tmp_path: Path, size: tuple[int, int], problem: str) -> None:
    write_bundle(tmp_path / "room")
    rewrite_depth(tmp_path / "room", size)
    with fails("room/depth/0000.png", rf"depth image is {size[0]}x{size[1]} but .*images/0000.png.*{problem}"):
        probe_capture(tmp_path / "room")


# --------------------------------------------------------------------------- ARKit confidence


def add_confidence(root: Path, size: tuple[int, int] = (W, H), value: Any = None) -> np.ndarray:
    """Confidence PNGs (uint8 levels 0, 1, 2 in bands of columns) and confidence_file_path."""
    w, h = size
    levels = np.broadcast_to((np.arange(w) * 3 // w).astype(np.uint8), (h, w)).copy()
    if value is not None:
        levels[0, 0] = value
    (root / "confidence").mkdir(exist_ok=True)
    for i in range(3):
        Image.fromarray(levels).save(root / f"confidence/{i:04d}.png")
    edit(root, lambda d: [f.update(confidence_file_path=f"confidence/{i:04d}.png") for i, f in enumerate(d["frames"])])
    return levels


@pytest.mark.parametrize("minimum", [0, 1, 2])
def test_confidence_drops_depth_below_the_minimum(tmp_path: Path, minimum: int) -> None:
    write_bundle(tmp_path / "room")
    levels = add_confidence(tmp_path / "room")
    cap = load_capture(tmp_path / "room", CaptureConfig(min_depth_confidence=minimum))
    keep = levels >= minimum
    np.testing.assert_allclose(cap.depths[1][keep], depth_mm(1)[keep] * 0.001, rtol=1e-6)
    assert (cap.depths[1][~keep] == 0).all() and (cap.depths[1][keep] > 0).all()
    assert CaptureConfig().min_depth_confidence == 1  # default: drop ARKit's "low"


def test_confidence_at_low_depth_resolution(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room")
    rewrite_depth(tmp_path / "room", (16, 12))
    levels = add_confidence(tmp_path / "room", (16, 12))
    depth = load_capture(tmp_path / "room").depths[0]
    dropped = np.repeat(np.repeat(levels == 0, 2, axis=0), 2, axis=1)  # image pixel -> its depth pixel
    assert (depth[dropped] == 0).all() and (depth[~dropped] > 0).all()


@pytest.mark.parametrize(
    ("change", "where", "problem"),
    [
        (lambda r: add_confidence(r, value=3), "room/confidence/0000.png", "confidence map has the value 3"),
        (lambda r: add_confidence(r, (16, 12)), "room/confidence/0000.png", "confidence map is 16x12 but .*depth"),
        (
            lambda r: (
                edit(r, lambda d: d["frames"][1].pop("confidence_file_path")) if add_confidence(r) is not None else 0
            ),
            "room/transforms.json",
            r"2 of 3 frames have confidence_file_path but frames \[1\] do not",
        ),
    ],
    ids=["level-3", "wrong-size", "partial"],
)
def test_bad_confidence_refused(tmp_path: Path, change, where: str, problem: str) -> None:
    write_bundle(tmp_path / "room")
    change(tmp_path / "room")
    with fails(where, problem):
        load_capture(tmp_path / "room")


def test_confidence_without_depth_refused(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", depth=None)
    add_confidence(tmp_path / "room")
    with fails("room/transforms.json", "confidence_file_path is given without depth_file_path"):
        probe_capture(tmp_path / "room")
