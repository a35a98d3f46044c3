"""``prose.io.capture`` undoes what a device's lens and orientation do to a frame (issue 12 item 4):
OPENCV and OPENCV_FISHEYE distortion (nerfstudio / COLMAP coefficients) is resampled to a pinhole
image with the same K, and a frame's EXIF orientation turns it upright with K and the pose turned
alike. The distorted frames are rendered here, with the lens models written out independently of
the loader's, from a scene whose truth is known at every pinhole ray."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, ImageOps

from prose.io.capture import load_capture, probe_capture
from tests.capture_bundles import fails, pose_gl, rgb, write_bundle, write_json
from tests.test_capture_devices import backproject

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test

LW, LH = 96, 72
K = (80.0, 80.0, 48.0, 36.0)  # fx, fy, cx, cy
LENSES = {
    "OPENCV": {"k1": -0.2, "k2": 0.05, "p1": 0.002, "p2": -0.003, "k3": 0.01},
    "OPENCV_FISHEYE": {"k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": 0.0},
}


# --------------------------------------------------------------------------- the scene at each pinhole ray


def colour(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 128 + 90 * np.sin(4 * x) * np.cos(3 * y)


def depth_m(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """z of the plane Z = 2 + 0.3 X seen along the ray (x, y, 1)."""
    return 2.0 / (1.0 - 0.3 * x)


def undistort_points(model: str, c: dict[str, float], xd: np.ndarray, yd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert the lens (normalised coordinates) by fixed-point / Newton iteration."""
    if model == "OPENCV_FISHEYE":
        theta_d = np.hypot(xd, yd)
        theta = theta_d.copy()
        for _ in range(30):
            t2 = theta**2
            f = theta * (1 + c["k1"] * t2 + c["k2"] * t2**2 + c["k3"] * t2**3 + c["k4"] * t2**4) - theta_d
            df = 1 + 3 * c["k1"] * t2 + 5 * c["k2"] * t2**2 + 7 * c["k3"] * t2**3 + 9 * c["k4"] * t2**4
            theta -= f / df
        scale = np.divide(np.tan(theta), theta_d, out=np.ones_like(theta_d), where=theta_d > 0)
        return xd * scale, yd * scale
    x, y = xd.copy(), yd.copy()
    for _ in range(100):
        r2 = x * x + y * y
        radial = 1 + c["k1"] * r2 + c["k2"] * r2**2 + c["k3"] * r2**3
        dx = 2 * c["p1"] * x * y + c["p2"] * (r2 + 2 * x * x)
        dy = c["p1"] * (r2 + 2 * y * y) + 2 * c["p2"] * x * y
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def pinhole_rays() -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = K
    v, u = np.mgrid[0:LH, 0:LW] + 0.5
    return (u - cx) / fx, (v - cy) / fy


def write_lens_bundle(root: Path, model: str) -> None:
    """Two frames as the lens records them: each distorted pixel shows the scene at its true ray."""
    for sub in ("images", "depth", "masks"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    x, y = undistort_points(model, LENSES[model], *pinhole_rays())  # pinhole_rays() = distorted pixel centres here
    frames = []
    for i in range(2):
        Image.fromarray(np.repeat(np.rint(colour(x, y))[..., None], 3, -1).astype(np.uint8)).save(
            root / f"images/{i}.png"
        )
        Image.fromarray(np.rint(depth_m(x, y) * 1000).astype(np.uint16)).save(root / f"depth/{i}.png")
        Image.fromarray(np.where(x > 0, 5, 9).astype(np.uint8)).save(root / f"masks/{i}.png")
        frames.append(
            {"file_path": f"images/{i}.png", "depth_file_path": f"depth/{i}.png", "mask_path": f"masks/{i}.png"}
            | {"transform_matrix": pose_gl(i).tolist()}
        )
    fx, fy, cx, cy = K
    doc = {"camera_model": model, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": LW, "h": LH, "frames": frames}
    write_json(root / "transforms.json", doc | LENSES[model])


@pytest.mark.parametrize("model", list(LENSES))
def test_distortion_undone_to_a_pinhole_with_the_same_k(tmp_path: Path, model: str) -> None:
    write_lens_bundle(tmp_path / "lens", model)
    cap = load_capture(tmp_path / "lens")
    x, y = pinhole_rays()
    fx, fy, cx, cy = K
    np.testing.assert_allclose(cap.intrinsics[0], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])  # K kept
    inner = (slice(2, -2), slice(2, -2))  # the border pixels see past the recorded image
    err = np.abs(cap.images[0, ..., 0].astype(float) - colour(x, y))[inner]
    assert err.max() < 6 and err.mean() < 1.5, (err.max(), err.mean())
    np.testing.assert_allclose(cap.depths[0][inner], depth_m(x, y)[inner], rtol=0.004)
    wrong = (cap.masks[0] == 5) != (x > 0)
    assert wrong.sum() <= LH  # at most about one pixel per row, on the boundary x = 0
    # Without undoing the lens the same comparison fails: the test can see the difference.
    raw = np.asarray(Image.open(tmp_path / "lens/images/0.png"))[..., 0].astype(float)
    assert np.abs(raw - colour(x, y))[inner].max() > max(10, 2 * err.max())


def test_distortion_coefficients_without_camera_model_are_opencv(tmp_path: Path) -> None:
    write_lens_bundle(tmp_path / "lens", "OPENCV")
    doc = json.loads((tmp_path / "lens/transforms.json").read_text())
    doc.pop("camera_model")
    write_json(tmp_path / "lens/transforms.json", doc)
    x, y = pinhole_rays()
    cap = load_capture(tmp_path / "lens")
    np.testing.assert_allclose(cap.depths[0][2:-2, 2:-2], depth_m(x, y)[2:-2, 2:-2], rtol=0.004)


# --------------------------------------------------------------------------- EXIF orientation


def jpeg_with_orientation(path: Path, pixels: np.ndarray, orientation: int) -> None:
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(pixels).save(path, quality=95, exif=exif.tobytes())


def oriented_bundle(root: Path, orientation: int) -> None:
    """write_bundle's frames as JPEGs carrying ``orientation``; depth and poses as stored."""
    doc = write_bundle(root, n=3)
    for i, frame in enumerate(doc["frames"]):
        pixels = rgb(i)
        pixels[:4, :8] = (255, 255, 255)  # a mark in the stored top-left corner
        jpeg_with_orientation(root / f"images/{i:04d}.jpg", pixels, orientation)
        frame["file_path"] = f"images/{i:04d}.jpg"
    write_json(root / "transforms.json", doc)


@pytest.mark.parametrize(("orientation", "turns"), [(3, 2), (6, 3), (8, 1)])
def test_exif_orientation_turns_image_k_and_pose_together(tmp_path: Path, orientation: int, turns: int) -> None:
    oriented_bundle(tmp_path / "turned", orientation)
    oriented_bundle(tmp_path / "plain", 1)
    turned, plain = load_capture(tmp_path / "turned"), load_capture(tmp_path / "plain")
    with Image.open(tmp_path / "turned/images/0001.jpg") as im:
        shown = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    np.testing.assert_array_equal(turned.images[1], shown)  # as PIL displays it
    np.testing.assert_array_equal(turned.images, np.rot90(plain.images, turns, axes=(1, 2)))
    for f in range(3):  # the same rays, so the same 3D points at the turned pixels
        np.testing.assert_allclose(backproject(turned, f), np.rot90(backproject(plain, f), turns), atol=1e-9)
    assert turned.image_size == (plain.image_size if turns == 2 else plain.image_size[::-1])


def test_exif_mirror_refused_for_posed_frames(tmp_path: Path) -> None:
    oriented_bundle(tmp_path / "room", 2)
    with fails(
        "room/images/0000.jpg", "EXIF orientation 2 mirrors the image; a mirrored frame has no rigid camera pose"
    ):
        probe_capture(tmp_path / "room")


@pytest.mark.parametrize("orientation", [2, 5, 6, 7])
def test_exif_orientation_of_an_image_folder(tmp_path: Path, orientation: int) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(2):
        pixels = rgb(i)
        pixels[:4, :8] = 255
        jpeg_with_orientation(folder / f"{i}.jpg", pixels, orientation)
    cap = load_capture(folder)
    with Image.open(folder / "1.jpg") as im:
        np.testing.assert_array_equal(cap.images[1], np.asarray(ImageOps.exif_transpose(im).convert("RGB")))


def exif_only_header(orientation: Any) -> bytes:
    """A JPEG whose EXIF says ``orientation`` (any value: a broken tag is shown as stored)."""
    out = io.BytesIO()
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(rgb(0)).save(out, "JPEG", exif=exif.tobytes())
    return out.getvalue()


@pytest.mark.parametrize("orientation", [0, 9, 300])
def test_exif_orientation_out_of_range_is_ignored(tmp_path: Path, orientation: int) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(2):
        (folder / f"{i}.jpg").write_bytes(exif_only_header(orientation))
    assert load_capture(folder).image_size == (rgb(0).shape[0], rgb(0).shape[1])
