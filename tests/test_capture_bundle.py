"""``prose.io.capture`` refusals of transforms.json and instances.json: structure, types,
intrinsics, rigid poses, time order, frame counts, links and sizes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from prose.config import CaptureConfig
from prose.io.capture import load_capture, probe_capture
from tests.capture_bundles import edit, fails, pose_gl, rgb, write_bundle, write_json, zip_dir

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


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
    [
        (np.diag([1.1, 1.0, 1.0, 1.0]), r"R\^T R - I"),
        (np.diag([-1.0, 1.0, 1.0, 1.0]), r"det\(R\) = -1"),
        (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1.0]]), "last row"),
    ],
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
    [
        ("{not json", r"not valid JSON \(.* line 1"),
        ("[1, 2]", "top level must be a JSON object, not array"),
        ('{"fl_x": 1}', "no 'frames' list"),
        ('{"frames": {}}', "'frames' must be an array, not object"),
        ('{"frames": []}', "'frames' is empty"),
        ('{"frames": [1, 2]}', r"frames\[0\] must be an object, not number"),
        ('{"frames": [{"transform_matrix": []}]}', r"frames\[0\] has no file_path"),
        ('{"frames": [{"file_path": 3}]}', r"frames\[0\]\.file_path must be a non-empty string, not number"),
    ],
    ids=[
        "not-json",
        "array",
        "no-frames",
        "frames-object",
        "frames-empty",
        "frame-number",
        "no-file-path",
        "file-path-number",
    ],
)
def test_malformed_transforms(bundle: Path, text: str, problem: str) -> None:
    (bundle / "transforms.json").write_text(text)
    with fails("room/transforms.json", problem):
        probe_capture(bundle)


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        (lambda d: d["frames"][0].update(transform_matrix="eye"), "transform_matrix must be a 4x4 array"),
        (lambda d: d["frames"][0].update(transform_matrix=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "must be a 4x4 array"),
        (lambda d: d["frames"][0].pop("transform_matrix"), "transform_matrix must be a 4x4 array"),
        (lambda d: d.update(fl_x="500"), "fl_x must be a number, not string"),
        (lambda d: d.update(fl_y=-3), "fl_y must be positive"),
        (lambda d: d.update(w=31.5), "w must be a positive whole number"),
        (lambda d: d["frames"][0].update(timestamp="noon"), "timestamp must be a number"),
        (lambda d: d.update(depth_unit_scale_factor=0), "depth_unit_scale_factor must be positive"),
        (lambda d: d.update(metric="yes"), "metric must be true or false"),
        (lambda d: d.update(camera_model="EQUIRECTANGULAR"), "camera_model 'EQUIRECTANGULAR' is not supported"),
        (lambda d: d.update(camera_model="OPENCV", k4=0.1), "camera_model OPENCV has no coefficient k4"),
        (
            lambda d: d.update(camera_model="OPENCV_FISHEYE", p1=0.01),
            "camera_model OPENCV_FISHEYE has no coefficient p1",
        ),
        (lambda d: d.update(camera_model="PINHOLE", k1=0.1), "camera_model PINHOLE has no coefficient k1"),
        (lambda d: d["frames"][0].update(file_path="../outside.png"), "points outside the bundle"),
        (lambda d: d["frames"][0].update(file_path="/etc/passwd"), "points outside the bundle"),
    ],
    ids=[
        "pose-string",
        "pose-3x3",
        "pose-missing",
        "fl-string",
        "fl-negative",
        "w-fraction",
        "timestamp-string",
        "scale-zero",
        "metric-string",
        "model-unknown",
        "opencv-k4",
        "fisheye-p1",
        "pinhole-k1",
        "dotdot-path",
        "absolute-path",
    ],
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


@pytest.mark.parametrize("zipped", [False, True], ids=["folder", "zip"])
def test_oversized_metadata_refused_before_reading(bundle: Path, tmp_path: Path, zipped: bool, monkeypatch) -> None:
    upload = zip_dir(bundle, tmp_path / "room.zip") if zipped else bundle
    monkeypatch.setattr("prose.io.capture.values.json.loads", lambda *a: pytest.fail("parsed an oversized document"))
    size = (bundle / "transforms.json").stat().st_size
    with fails("transforms.json", f"{size} bytes, more than capture.max_metadata_bytes = 100"):
        probe_capture(upload, CaptureConfig(max_metadata_bytes=100))


def test_bad_instances_json(tmp_path: Path) -> None:
    write_bundle(tmp_path / "room", masks=True)
    write_json(tmp_path / "room/instances.json", {"chair": 3})
    with fails("room/instances.json", "key 'chair' is not a positive integer instance id"):
        probe_capture(tmp_path / "room")
