"""Tests of ``prose.io.capture``: every upload format of docs/formats.md and every refusal.

Bundles are built here, in ``tmp_path``, with known poses, intrinsics, depth and masks, so each
test can assert the loaded arrays against the values it wrote.
"""

from __future__ import annotations

import io
import json
import re
import stat
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from prose.io.capture import (
    GL_TO_CV,
    Capture,
    CaptureError,
    copy_capped,
    load_capture,
    natural_key,
    probe_capture,
    sample_by_time,
)
from prose.config import CaptureConfig

W, H = 32, 24
FX, FY, CX, CY = 30.0, 31.0, 16.0, 12.0
DEPTH_SUFFIX = {"png": "png", "tiff": "tif", "npy": "npy"}


# --------------------------------------------------------------------------- builders


def pose_gl(i: int) -> np.ndarray:
    """(4, 4) camera-to-world, OpenGL axes: a yaw of 10i degrees and a distinct translation."""
    a = np.deg2rad(10.0 * i)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    m[:3, 3] = [0.1 * i, 0.2, -0.3 * i]
    return m


def depth_mm(i: int) -> np.ndarray:
    """(H, W) uint16 millimetres, different at every pixel and frame."""
    v, u = np.mgrid[0:H, 0:W]
    return (1000 + 10 * u + v + 100 * i).astype(np.uint16)


def rgb(i: int, w: int = W, h: int = H) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[...] = (40 * i, 10, 200)
    img[0, 0] = (1, 2, 3)
    return img


def write_json(path: Path, doc: Any) -> None:
    path.write_text(json.dumps(doc))


def write_bundle(root: Path, n: int = 3, depth: str | None = "png", masks: bool = False,
                 timestamps: list[float] | None = None, top: dict[str, Any] | None = None) -> dict[str, Any]:
    """A capture bundle of ``n`` frames W x H under ``root``; returns its transforms.json."""
    for sub in ("images", "depth", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n):
        Image.fromarray(rgb(i)).save(root / f"images/{i:04d}.png")
        frame: dict[str, Any] = {"file_path": f"images/{i:04d}.png", "transform_matrix": pose_gl(i).tolist()}
        if depth == "png":
            Image.fromarray(depth_mm(i)).save(root / f"depth/{i:04d}.png")
        elif depth == "tiff":
            Image.fromarray(depth_mm(i).astype(np.float32) / 1000).save(root / f"depth/{i:04d}.tif")
        elif depth == "npy":
            np.save(root / f"depth/{i:04d}.npy", depth_mm(i).astype(np.float32) / 1000)
        if depth is not None:
            frame["depth_file_path"] = f"depth/{i:04d}.{DEPTH_SUFFIX[depth]}"
        if masks:
            mask = np.zeros((H, W), np.uint16)
            mask[:, : W // 2] = 7
            mask[: H // 2, W // 2 :] = 3
            Image.fromarray(mask).save(root / f"masks/{i:04d}.png")
            frame["mask_path"] = f"masks/{i:04d}.png"
        if timestamps is not None:
            frame["timestamp"] = timestamps[i]
        frames.append(frame)
    doc = {"fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": W, "h": H, "frames": frames, **(top or {})}
    write_json(root / "transforms.json", doc)
    if masks:
        write_json(root / "instances.json", {"3": "chair", "7": "table"})
    return doc


def zip_dir(src: Path, dest: Path, top: str = "") -> Path:
    """Zip every file under ``src``, at the archive root or under one folder ``top``."""
    with zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(src.rglob("*")):
            if f.is_file():
                zf.write(f, top + f.relative_to(src).as_posix())
    return dest


def fails(where: str, problem: str) -> Any:
    """pytest.raises(CaptureError) whose message names ``where`` (literal), then ``problem`` (regex)."""
    return pytest.raises(CaptureError, match=re.escape(where) + ".*" + problem)


@pytest.fixture(autouse=True)
def system_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Route tempfile to a watched folder; it must be empty after every test (cleanup, no leaks)."""
    folder = tmp_path / "system-tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    yield folder
    assert list(folder.iterdir()) == []


@pytest.fixture
def bundle(tmp_path: Path) -> Path:
    root = tmp_path / "room"
    write_bundle(root)
    return root


def edit(root: Path, change) -> Path:
    """Rewrite ``root``/transforms.json through ``change(doc)``."""
    doc = json.loads((root / "transforms.json").read_text())
    change(doc)
    write_json(root / "transforms.json", doc)
    return root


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
    [("png", {}, 0.001), ("png", {"depth_unit_scale_factor": 0.0001}, 0.0001),
     ("tiff", {}, 0.001), ("npy", {}, 0.001)],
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


# --------------------------------------------------------------------------- video


def fake_mp4(path: Path) -> Path:
    path.write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(64))
    return path


def test_probe_detects_video_without_pyav(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "av", None)  # importing av now fails
    info = probe_capture(fake_mp4(tmp_path / "walk.mp4"))
    assert (info.kind, info.has_depth, info.n_frames) == ("video", False, None)


def test_video_without_pyav_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "av", None)
    with fails("walk.mp4", r"PyAV.*pip install prose\[video\]"):
        load_capture(fake_mp4(tmp_path / "walk.mp4"))


def test_video_bad_header(tmp_path: Path) -> None:
    (tmp_path / "walk.mov").write_bytes(b"this is not a video at all")
    with fails("walk.mov", "not an MP4, QuickTime or WebM video"):
        probe_capture(tmp_path / "walk.mov")


def test_video_decode_sampled(tmp_path: Path) -> None:
    av = pytest.importorskip("av")
    path = tmp_path / "walk.mp4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for i in range(25):  # 2.5 s at 10 fps
            frame = av.VideoFrame.from_ndarray(np.full((H, W, 3), 10 * i, np.uint8), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    cap = load_capture(path)
    assert cap.kind == "video" and cap.images.shape == (5, H, W, 3) and not cap.has_depth
    np.testing.assert_allclose(cap.timestamps, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(cap.images[:, 12, 16, 0], [0, 50, 100, 150, 200], atol=6)
    assert load_capture(path, CaptureConfig(sample_interval_s=1.0)).n_frames == 3


def test_video_corrupt(tmp_path: Path) -> None:
    pytest.importorskip("av")
    with fails("broken.mp4", "cannot decode video"):
        load_capture(fake_mp4(tmp_path / "broken.mp4"))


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


# --------------------------------------------------------------------------- refusals: files and pixels


def test_corrupt_image(bundle: Path) -> None:
    (bundle / "images/0001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with fails("room/images/0001.png", "cannot decode image"):
        load_capture(bundle)


def test_truncated_jpeg(tmp_path: Path) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(rgb(i)).save(folder / f"{i}.jpg")
    data = (folder / "1.jpg").read_bytes()
    (folder / "1.jpg").write_bytes(data[: len(data) // 2])
    with fails("shots/1.jpg", "cannot decode image"):
        load_capture(folder)


def test_corrupt_depth(bundle: Path) -> None:
    (bundle / "depth/0002.png").write_bytes(b"not a png")
    with fails("room/depth/0002.png", "cannot decode depth image"):
        load_capture(bundle)


def test_8bit_depth_refused(bundle: Path) -> None:
    Image.fromarray(np.zeros((H, W), np.uint8)).save(bundle / "depth/0000.png")
    with fails("room/depth/0000.png", "pixel mode 'L'"):
        load_capture(bundle)


@pytest.mark.parametrize("key", ["file_path", "depth_file_path", "mask_path"])
def test_referenced_file_missing(tmp_path: Path, key: str) -> None:
    root = tmp_path / "room"
    write_bundle(root, masks=True)
    rel = json.loads((root / "transforms.json").read_text())["frames"][1][key]
    (root / rel).unlink()
    for fn in (probe_capture, load_capture):
        with fails(f"room/{rel}", rf"file not found \(referenced by frames\[1\]\.{key}"):
            fn(root)


def test_depth_size_mismatch(bundle: Path) -> None:
    Image.fromarray(np.ones((H, W - 2), np.uint16)).save(bundle / "depth/0001.png")
    with fails("room/depth/0001.png", rf"depth image is {W - 2}x{H} but .*images/0001.png is {W}x{H}"):
        load_capture(bundle)


def test_npy_depth_size_mismatch(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", depth="npy")
    np.save(tmp_path / "room/depth/0001.npy", np.ones((H + 1, W), np.float32))
    with fails("room/depth/0001.npy", "depth array is .* sizes must match"):
        load_capture(tmp_path / "room")


def test_mask_size_mismatch(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", masks=True)
    Image.fromarray(np.ones((H // 2, W // 2), np.uint16)).save(tmp_path / "room/masks/0002.png")
    with fails("room/masks/0002.png", rf"mask is {W // 2}x{H // 2} but .*images/0002.png"):
        load_capture(tmp_path / "room")


def test_images_of_different_sizes_in_bundle(bundle: Path) -> None:
    Image.fromarray(rgb(2, w=W * 2, h=H * 2)).save(bundle / "images/0002.png")
    with fails("room/images/0002.png", rf"image is {2 * W}x{2 * H} but .*images/0000.png is {W}x{H}"):
        load_capture(bundle)


def test_images_of_different_sizes_in_folder(tmp_path: Path) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    Image.fromarray(rgb(0)).save(folder / "a.png")
    Image.fromarray(rgb(1, w=W + 1)).save(folder / "b.png")
    with fails("shots/b.png", "sizes must match"):
        load_capture(folder)


def test_json_size_not_matching_image(bundle: Path) -> None:
    edit(bundle, lambda d: d["frames"][1].update(w=64, h=48))
    with fails("room/images/0001.png", rf"image is {W}x{H} but .*frames\[1\] says w=64, h=48"):
        load_capture(bundle)


def test_partial_depth(bundle: Path) -> None:
    edit(bundle, lambda d: d["frames"][1].pop("depth_file_path"))
    for fn in (probe_capture, load_capture):
        with fails("room/transforms.json", r"2 of 3 frames have depth_file_path but frames \[1\] do not"):
            fn(bundle)


# --------------------------------------------------------------------------- refusals: transforms.json


def test_missing_intrinsics(bundle: Path) -> None:
    edit(bundle, lambda d: (d.pop("fl_y"), d.pop("cx")))
    with fails("room/transforms.json", r"frames\[0\] \(images/0000.png\): missing intrinsics fl_y, cx"):
        probe_capture(bundle)


def test_non_finite_pose(bundle: Path) -> None:
    def nan_pose(doc: dict[str, Any]) -> None:
        doc["frames"][2]["transform_matrix"][0][3] = float("nan")  # json.dumps writes NaN
    edit(bundle, nan_pose)
    with fails("room/transforms.json", r"frames\[2\] .*transform_matrix has non-finite values"):
        load_capture(bundle)


@pytest.mark.parametrize(
    ("matrix", "problem"),
    [(np.diag([1.1, 1.0, 1.0, 1.0]), r"R\^T R - I"),
     (np.diag([-1.0, 1.0, 1.0, 1.0]), r"det\(R\) = -1"),
     (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1.0]]), "last row")],
    ids=["scaled", "reflection", "last-row"],
)
def test_non_rigid_pose(bundle: Path, matrix: np.ndarray, problem: str) -> None:
    edit(bundle, lambda d: d["frames"][1].update(transform_matrix=matrix.tolist()))
    with fails("room/transforms.json", rf"frames\[1\] \(images/0001.png\): transform_matrix is not rigid.*{problem}"):
        probe_capture(bundle)


def test_nearly_rigid_pose_snapped(bundle: Path) -> None:
    m = pose_gl(1)
    m[:3, :3] *= 1.0002
    edit(bundle, lambda d: d["frames"][1].update(transform_matrix=m.tolist()))
    r = load_capture(bundle).cam_to_world[1, :3, :3]
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("text", "problem"),
    [("{not json", r"not valid JSON \(.* line 1"),
     ("[1, 2]", "top level must be a JSON object, not array"),
     ('{"fl_x": 1}', "no 'frames' list"),
     ('{"frames": {}}', "'frames' must be an array, not object"),
     ('{"frames": []}', "'frames' is empty"),
     ('{"frames": [1, 2]}', r"frames\[0\] must be an object, not number"),
     ('{"frames": [{"transform_matrix": []}]}', r"frames\[0\] has no file_path"),
     ('{"frames": [{"file_path": 3}]}', r"frames\[0\]\.file_path must be a non-empty string, not number")],
    ids=["not-json", "array", "no-frames", "frames-object", "frames-empty", "frame-number", "no-file-path",
         "file-path-number"],
)
def test_malformed_transforms(bundle: Path, text: str, problem: str) -> None:
    (bundle / "transforms.json").write_text(text)
    with fails("room/transforms.json", problem):
        probe_capture(bundle)


@pytest.mark.parametrize(
    ("change", "problem"),
    [(lambda d: d["frames"][0].update(transform_matrix="eye"), "transform_matrix must be a 4x4 array"),
     (lambda d: d["frames"][0].update(transform_matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "must be a 4x4 array"),
     (lambda d: d["frames"][0].pop("transform_matrix"), "transform_matrix must be a 4x4 array"),
     (lambda d: d.update(fl_x="500"), "fl_x must be a number, not string"),
     (lambda d: d.update(fl_y=-3), "fl_y must be positive"),
     (lambda d: d.update(w=31.5), "w must be a positive whole number"),
     (lambda d: d["frames"][0].update(timestamp="noon"), "timestamp must be a number"),
     (lambda d: d.update(depth_unit_scale_factor=0), "depth_unit_scale_factor must be positive"),
     (lambda d: d.update(metric="yes"), "metric must be true or false"),
     (lambda d: d.update(camera_model="OPENCV_FISHEYE"), "camera_model 'OPENCV_FISHEYE' is not supported"),
     (lambda d: d.update(camera_model="OPENCV", k1=0.1, p1=0.0), r"non-zero distortion \(k1\)"),
     (lambda d: d["frames"][0].update(file_path="../outside.png"), "points outside the bundle"),
     (lambda d: d["frames"][0].update(file_path="/etc/passwd"), "points outside the bundle")],
    ids=["pose-string", "pose-3x3", "pose-missing", "fl-string", "fl-negative", "w-fraction", "timestamp-string",
         "scale-zero", "metric-string", "fisheye", "distortion", "dotdot-path", "absolute-path"],
)
def test_wrong_types_and_values(bundle: Path, change, problem: str) -> None:
    edit(bundle, change)
    with fails("room/transforms.json", problem):
        probe_capture(bundle)


@pytest.mark.parametrize("gravity", [[0, 0, 0], [0, 0, float("inf")], [0, 1], "down"])
def test_bad_gravity(bundle: Path, gravity: Any) -> None:
    edit(bundle, lambda d: d.update(gravity=gravity))
    with fails("room/transforms.json", "gravity"):
        probe_capture(bundle)


def test_timestamps_out_of_order(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", timestamps=[0.0, 1.0, 0.5])
    with fails("room/transforms.json", r"frames\[2\] timestamp 0.5 is earlier than frames\[1\]"):
        probe_capture(tmp_path / "room")


def test_fewer_than_two_frames(tmp_path: Path) -> None:
    write_bundle(tmp_path / "one", n=1)
    with fails("one/transforms.json", "1 frame; a capture needs at least 2"):
        load_capture(tmp_path / "one")


def test_fewer_than_two_frames_after_sampling(tmp_path: Path) -> None:
    write_bundle(tmp_path / "short", timestamps=[0.0, 0.1, 0.2])
    with fails("short/transforms.json", r"1 frame after sampling one every 0.5 s \(of 3\); a capture needs at least 2"):
        probe_capture(tmp_path / "short")


def test_too_many_frames(bundle: Path) -> None:
    with fails("room/transforms.json", "3 frames, more than capture.max_frames = 2"):
        load_capture(bundle, CaptureConfig(max_frames=2))


def test_symlink_out_of_folder_bundle(bundle: Path, tmp_path: Path) -> None:
    Image.fromarray(rgb(1)).save(tmp_path / "secret.png")
    (bundle / "images/0001.png").unlink()
    (bundle / "images/0001.png").symlink_to(tmp_path / "secret.png")
    with fails("room/images/0001.png", "resolves outside the upload"):
        probe_capture(bundle)


def test_oversized_metadata(bundle: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("prose.io.capture.archive._MAX_JSON_BYTES", 100)
    with fails("room/transforms.json", "larger than the 100 accepted for metadata"):
        probe_capture(bundle)


def test_bad_instances_json(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", masks=True)
    write_json(tmp_path / "room/instances.json", {"chair": 3})
    with fails("room/instances.json", "key 'chair' is not a positive integer instance id"):
        probe_capture(tmp_path / "room")


# --------------------------------------------------------------------------- refusals: archives


def evil_zip(path: Path, entry: zipfile.ZipInfo | str, data: bytes = b"owned") -> Path:
    """An otherwise valid bundle archive plus one hostile entry, written last."""
    src = path.parent / "evil-src"
    write_bundle(src)
    zip_dir(src, path)
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr(entry, data)
    return path


def symlink_entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3  # Unix: the high 16 bits of external_attr are st_mode
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return info


@pytest.mark.parametrize(
    ("entry", "problem"),
    [("../evil.txt", r"entry '\.\./evil\.txt' escapes the archive"),
     ("/tmp/evil.txt", r"entry '/tmp/evil\.txt' escapes the archive"),
     ("images/..\\..\\evil.txt", "escapes the archive"),
     (symlink_entry("images/evil.txt"), "is a symbolic link")],
    ids=["dotdot", "absolute", "backslash-dotdot", "symlink"],
)
def test_hostile_zip_refused_before_extracting(tmp_path: Path, system_tmp: Path, entry: Any, problem: str) -> None:
    archive = evil_zip(tmp_path / "up" / "evil.zip", entry, b"/etc/passwd")
    for fn in (probe_capture, load_capture):
        with fails("evil.zip", problem + ".*archive refused"):
            fn(archive)
    assert not any(p.name == "evil.txt" for p in tmp_path.rglob("*"))
    assert list(system_tmp.iterdir()) == []  # nothing was extracted, not even the good entries


def test_zip_declared_size_over_limit(bundle: Path, tmp_path: Path) -> None:
    archive = zip_dir(bundle, tmp_path / "big.zip")
    declared = sum(i.file_size for i in zipfile.ZipFile(archive).infolist())
    with fails("big.zip", rf"expands to {declared} bytes, more than capture.max_archive_bytes = 1000"):
        probe_capture(archive, CaptureConfig(max_archive_bytes=1000))


def test_zip_too_many_entries(bundle: Path, tmp_path: Path) -> None:
    archive = zip_dir(bundle, tmp_path / "many.zip")
    with fails("many.zip", "more than capture.max_archive_entries = 3"):
        load_capture(archive, CaptureConfig(max_archive_entries=3))


def test_zip_header_lying_about_size(tmp_path: Path) -> None:
    # The central directory claims 10 bytes for a 5000-byte member: the declared total passes
    # the limit, but extraction must not trust it.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("payload.bin", bytes(5000))
        zf.writestr("a.png", b"x")
    data = bytearray(buf.getvalue())
    central = data.index(b"PK\x01\x02")
    data[central + 24 : central + 28] = (10).to_bytes(4, "little")  # uncompressed size field
    (tmp_path / "liar.zip").write_bytes(bytes(data))
    assert zipfile.ZipFile(tmp_path / "liar.zip").getinfo("payload.bin").file_size == 10
    with fails("liar.zip!payload.bin", "CRC|expands past"):
        load_capture(tmp_path / "liar.zip", CaptureConfig(max_archive_bytes=1000))


def test_copy_capped_stops_at_budget() -> None:
    out = io.BytesIO()
    assert copy_capped(io.BytesIO(bytes(100)), out, 100, "a.zip!x") == 100
    with fails("a.zip!x", "expands past capture.max_archive_bytes"):
        copy_capped(io.BytesIO(bytes(101)), io.BytesIO(), 100, "a.zip!x")


def test_not_a_zip(tmp_path: Path) -> None:
    (tmp_path / "broken.zip").write_bytes(b"PK but not really")
    with fails("broken.zip", "not a readable .zip archive"):
        probe_capture(tmp_path / "broken.zip")


def test_error_inside_zip_names_the_member_and_cleans_up(bundle: Path, tmp_path: Path, system_tmp: Path) -> None:
    (bundle / "depth/0001.png").write_bytes(b"garbage")
    archive = zip_dir(bundle, tmp_path / "up.zip", "room/")
    with fails("up.zip!room/depth/0001.png", "cannot decode depth image"):
        load_capture(archive)
    assert list(system_tmp.iterdir()) == []
