"""Reading ADT-imported bundles back with the documented conventions (docs/formats.md), shared by
tests/test_adt.py and tests/test_adt_sequence.py; independent of the importer and of the loader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def read_bundle(path: Path) -> dict:
    """transforms.json, K, OpenCV poses, metric depth and masks, read with the documented conventions."""
    doc = json.loads((path / "transforms.json").read_text())
    K = np.array([[doc["fl_x"], 0, doc["cx"]], [0, doc["fl_y"], doc["cy"]], [0, 0, 1.0]])
    frames = doc["frames"]
    return {
        "doc": doc,
        "K": K,
        "c2w": np.array([np.array(f["transform_matrix"]) @ GL_TO_CV for f in frames]),
        "rgb": np.array([np.array(Image.open(path / f["file_path"])) for f in frames]),
        "depth": np.array([np.array(Image.open(path / f["depth_file_path"])) for f in frames])
        * doc["depth_unit_scale_factor"],
        "masks": np.array([np.array(Image.open(path / f["mask_path"])) for f in frames]).astype(np.int64),
        "instances": {int(k): v for k, v in json.loads((path / "instances.json").read_text()).items()},
        "adt": json.loads((path / "adt.json").read_text()),
    }


def world_points(b: dict, f: int) -> np.ndarray:
    """(H, W, 3) world point of every pixel of frame f (depth 0 gives the camera centre)."""
    h, w = b["depth"].shape[1:]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(b["K"]).T
    cam = rays * b["depth"][f][..., None]
    return cam @ b["c2w"][f][:3, :3].T + b["c2w"][f][:3, 3]


def project(b: dict, f: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (col, row) indices and camera z of world points in frame f."""
    w2c = np.linalg.inv(b["c2w"][f])
    cam = points @ w2c[:3, :3].T + w2c[:3, 3]
    pix = cam @ b["K"].T
    return np.floor(pix[:, :2] / pix[:, 2:3]).astype(np.int64), cam[:, 2]
