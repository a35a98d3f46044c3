"""Builders shared by the ``prose.io.capture`` tests (tests/test_capture_*.py).

Bundles are built in ``tmp_path``, with known poses, intrinsics, depth and masks, so each test
can assert the loaded arrays against the values it wrote. The fixtures ``bundle`` and
``system_tmp`` are in ``tests/conftest.py``.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from prose.io.capture import CaptureError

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


def write_bundle(
    root: Path,
    n: int = 3,
    depth: str | None = "png",
    masks: bool = False,
    timestamps: list[float] | None = None,
    top: dict[str, Any] | None = None,
) -> dict[str, Any]:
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


def edit(root: Path, change) -> Path:
    """Rewrite ``root``/transforms.json through ``change(doc)``."""
    doc = json.loads((root / "transforms.json").read_text())
    change(doc)
    write_json(root / "transforms.json", doc)
    return root


def downsample_depth(bundle: Path, size: tuple[int, int]) -> int:
    """Rewrite every depth PNG of ``bundle`` at ``size`` (w, h), as a LiDAR phone exports it: each
    low-resolution pixel takes the depth at its centre (the full-resolution pixel containing it,
    no averaging across edges). transforms.json keeps its paths and its RGB intrinsics: the loader
    scales them for the depth map. Returns how many files were rewritten."""
    doc = json.loads((bundle / "transforms.json").read_text())
    w, h = size
    for frame in doc["frames"]:
        path = bundle / frame["depth_file_path"]
        full = np.asarray(Image.open(path))
        rows = np.floor((np.arange(h) + 0.5) * full.shape[0] / h).astype(int)
        cols = np.floor((np.arange(w) + 0.5) * full.shape[1] / w).astype(int)
        Image.fromarray(np.ascontiguousarray(full[np.ix_(rows, cols)])).save(path)
    return len(doc["frames"])
