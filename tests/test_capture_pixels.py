"""``prose.io.capture`` refusals of files and pixels: corrupt or missing files, modes, sizes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from prose.io.capture import load_capture, probe_capture
from tests.capture_bundles import H, W, edit, fails, rgb, write_bundle

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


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
    edit(bundle, lambda d: [d.pop("w"), d.pop("h")])  # no declared size: the first image's is the reference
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
