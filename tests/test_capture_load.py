"""``prose.io.capture``: every upload format of docs/formats.md loads with the values written,
and uploads that are no capture at all are refused naming what is supported."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from prose.config import CaptureConfig
from prose.io.capture import (
    GL_TO_CV,
    Capture,
    load_capture,
    natural_key,
    probe_capture,
    sample_by_time,
)
from tests.capture_bundles import CX, CY, FX, FY, H, W, depth_mm, edit, fails, pose_gl, rgb, write_bundle, zip_dir

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


# --------------------------------------------------------------------------- successful loads


def check_room(cap: Capture) -> None:
    """``cap`` is the bundle of :func:`write_bundle` with default arguments."""
    assert cap.kind == "bundle" and cap.n_frames == 3 and cap.image_size == (H, W) and cap.has_depth
    assert cap.images.dtype == np.uint8 and cap.images.shape == (3, H, W, 3)
    np.testing.assert_array_equal(cap.images[2], rgb(2))
    assert cap.frame_names == ["images/0000.png", "images/0001.png", "images/0002.png"]
    k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    np.testing.assert_allclose(cap.intrinsics, np.broadcast_to(k, (3, 3, 3)))
    np.testing.assert_allclose(cap.cam_to_world[1], pose_gl(1) @ GL_TO_CV, atol=1e-12)
    assert cap.depths.dtype == np.float32
    np.testing.assert_allclose(cap.depths[1], depth_mm(1) * 0.001, rtol=1e-6)
    assert cap.metric and cap.gravity is None and cap.timestamps is None and cap.masks is None


def test_load_folder_bundle(bundle: Path) -> None:
    cap = load_capture(bundle)
    check_room(cap)
    assert cap.name == "room" and cap.path == str(bundle)


@pytest.mark.parametrize("top", ["", "room/"], ids=["zip-root", "zip-single-folder"])
def test_load_zip_bundle(bundle: Path, tmp_path: Path, top: str) -> None:
    archive = zip_dir(bundle, tmp_path / "upload.zip", top)
    cap = load_capture(archive, name="ref")
    check_room(cap)
    assert cap.name == "ref"
    info = probe_capture(archive)
    assert (info.kind, info.has_depth, info.n_frames, info.metric) == ("bundle", True, 3, True)


def test_zip_ignores_macos_junk(bundle: Path, tmp_path: Path) -> None:
    archive = zip_dir(bundle, tmp_path / "upload.zip", "room/")
    with zipfile.ZipFile(archive, "a") as zf:
        zf.writestr("__MACOSX/room/._transforms.json", b"junk")
    check_room(load_capture(archive))


def test_gl_to_cv_camera_looks_forward_along_plus_z(tmp_path: Path) -> None:
    # An identity GL camera looks down world -z with y up; in OpenCV axes the same camera has
    # z (forward) = world -z and y (down) = world -y, and a point ahead of it has positive depth.
    root = tmp_path / "b"
    write_bundle(root)
    edit(root, lambda d: d["frames"][0].update(transform_matrix=np.eye(4).tolist()))
    c2w = load_capture(root).cam_to_world[0]
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, -1])
    np.testing.assert_allclose(c2w[:3, 1], [0, -1, 0])
    ahead = np.linalg.inv(c2w) @ [0.0, 0.0, -2.0, 1.0]
    np.testing.assert_allclose(ahead[:3], [0, 0, 2])


@pytest.mark.parametrize(
    ("depth", "top", "scale"),
    [("png", {}, 0.001), ("png", {"depth_unit_scale_factor": 0.0001}, 0.0001), ("tiff", {}, 0.001), ("npy", {}, 0.001)],
    ids=["png-default-mm", "png-custom-factor", "float-tiff-metres", "npy-metres"],
)
def test_depth_units(tmp_path: Path, depth: str, top: dict[str, Any], scale: float) -> None:
    write_bundle(tmp_path / "b", depth=depth, top=top)
    cap = load_capture(tmp_path / "b")
    np.testing.assert_allclose(cap.depths[2], depth_mm(2).astype(np.float64) * scale, rtol=1e-6)


def test_depth_beyond_max_or_nonfinite_is_cleared(tmp_path: Path) -> None:
    root = tmp_path / "b"
    write_bundle(root, depth="npy")
    d = depth_mm(0).astype(np.float32) / 1000
    d[0, 0], d[0, 1], d[0, 2], d[0, 3] = np.nan, np.inf, 2.5, -1.0
    np.save(root / "depth/0000.npy", d)
    cap = load_capture(root, CaptureConfig(max_depth_m=2.0))
    assert cap.depths[0, 0, :4].tolist() == [0, 0, 0, 0]
    assert np.isfinite(cap.depths).all() and cap.depths.max() <= 2.0


def test_per_frame_intrinsics_override_top_level(bundle: Path) -> None:
    edit(bundle, lambda d: d["frames"][1].update(fl_x=50.0, cy=11.5))
    k = load_capture(bundle).intrinsics
    np.testing.assert_allclose(k[1], [[50.0, 0, CX], [0, FY, 11.5], [0, 0, 1]])
    np.testing.assert_allclose(k[0], [[FX, 0, CX], [0, FY, CY], [0, 0, 1]])


def test_intrinsics_only_per_frame(bundle: Path) -> None:
    def move(doc: dict[str, Any]) -> None:
        values = {k: doc.pop(k) for k in ("fl_x", "fl_y", "cx", "cy", "w", "h")}
        for frame in doc["frames"]:
            frame.update(values)

    edit(bundle, move)
    check_room(load_capture(bundle))


def test_sample_by_time_keeps_one_frame_per_interval() -> None:
    assert sample_by_time([0.0, 0.2, 0.4, 0.6, 0.8, 1.0], 0.5) == [0, 3, 5]
    # 30 fps with float noise: exactly every 15th frame.
    assert sample_by_time([i / 30 for i in range(61)], 0.5) == [0, 15, 30, 45, 60]
    assert sample_by_time([None, 0.0, None, 0.1, 0.7], 0.5) == [0, 1, 2, 4]


def test_bundle_timestamps_subsampled(tmp_path: Path) -> None:
    write_bundle(tmp_path / "b", n=6, timestamps=[0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    cap = load_capture(tmp_path / "b")
    assert cap.frame_names == ["images/0000.png", "images/0003.png", "images/0005.png"]
    np.testing.assert_allclose(cap.timestamps, [0.0, 0.6, 1.0])
    np.testing.assert_allclose(cap.cam_to_world[1], pose_gl(3) @ GL_TO_CV, atol=1e-12)
    np.testing.assert_allclose(cap.depths[1], depth_mm(3) * 0.001, rtol=1e-6)
    assert probe_capture(tmp_path / "b").n_frames == 3
    assert load_capture(tmp_path / "b", CaptureConfig(sample_interval_s=0.1)).n_frames == 6


def test_gravity_normalised_and_metric_flag(tmp_path: Path) -> None:
    write_bundle(tmp_path / "b", top={"gravity": [0.0, -9.81, 0.0], "metric": False})
    cap = load_capture(tmp_path / "b")
    np.testing.assert_allclose(cap.gravity, [0.0, -1.0, 0.0])
    assert cap.metric is False and probe_capture(tmp_path / "b").metric is False


def test_masks_zero_becomes_minus_one(tmp_path: Path) -> None:
    write_bundle(tmp_path / "b", masks=True)
    cap = load_capture(tmp_path / "b")
    assert cap.masks.dtype == np.int32 and cap.masks.shape == (3, H, W)
    assert cap.masks[0, 0, 0] == 7 and cap.masks[0, 0, -1] == 3 and cap.masks[0, -1, -1] == -1
    assert set(np.unique(cap.masks)) == {-1, 3, 7}
    assert cap.instance_names == {3: "chair", 7: "table"}
    assert probe_capture(tmp_path / "b").has_masks


def test_rgb_with_poses_but_no_depth(tmp_path: Path) -> None:
    write_bundle(tmp_path / "b", depth=None)
    cap = load_capture(tmp_path / "b")
    assert cap.depths is None and not cap.has_depth and cap.cam_to_world.shape == (3, 4, 4)
    assert probe_capture(tmp_path / "b").has_depth is False


def test_images_folder_natural_order(tmp_path: Path) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in (10, 2, 1):
        Image.fromarray(rgb(i % 7)).save(folder / f"img{i}.jpg", quality=95)
    (folder / "notes.txt").write_text("ignored")
    cap = load_capture(folder)
    assert cap.kind == "images" and cap.frame_names == ["img1.jpg", "img2.jpg", "img10.jpg"]
    assert cap.images.shape == (3, H, W, 3) and cap.depths is None and cap.cam_to_world is None
    assert not cap.has_depth and cap.metric is False
    np.testing.assert_allclose(cap.images[1, 5, 5], rgb(2)[5, 5], atol=4)  # JPEG is lossy
    info = probe_capture(folder)
    assert (info.kind, info.has_depth, info.n_frames) == ("images", False, 3)


def test_images_zip(tmp_path: Path) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(3):
        Image.fromarray(rgb(i)).save(folder / f"{i}.png")
    cap = load_capture(zip_dir(folder, tmp_path / "shots.zip", "shots/"))
    assert cap.kind == "images" and cap.n_frames == 3
    np.testing.assert_array_equal(cap.images[2], rgb(2))


def test_natural_key() -> None:
    assert sorted(["f10.png", "F2.png", "f1.png"], key=natural_key) == ["f1.png", "F2.png", "f10.png"]


# --------------------------------------------------------------------------- refusals: paths and formats


def test_missing_path(tmp_path: Path) -> None:
    with fails("nowhere", "no such file or directory"):
        load_capture(tmp_path / "nowhere")


@pytest.mark.parametrize("name", ["notes.txt", "anim.gif", "one.jpg"])
def test_unsupported_file_lists_supported(tmp_path: Path, name: str) -> None:
    (tmp_path / name).write_bytes(b"x")
    with fails(name, r"unsupported format.*supported: a capture bundle.*\.mp4.*\.jpeg"):
        probe_capture(tmp_path / name)


def test_folder_with_nothing_usable(tmp_path: Path) -> None:
    folder = tmp_path / "stuff"
    (folder / "sub").mkdir(parents=True)
    (folder / "clip.gif").write_bytes(b"GIF89a")
    with fails("stuff", r"no transforms\.json and no images.*supported:"):
        load_capture(folder)
