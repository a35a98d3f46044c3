"""``prose.io.capture`` video uploads: the container header checked (limits before any frame
is decoded), frames sampled, resized by the decoder to the working size, turned upright by the
display matrix. The videos are encoded here with PyAV (a default dependency)."""

from __future__ import annotations

import sys
from pathlib import Path

import av
import numpy as np
import pytest

from prose.config import CaptureConfig
from prose.io.capture import load_capture, probe_capture
from prose.io.capture import video as video_module
from tests.capture_bundles import H, W, fails

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test

#: (suffix, codec) of each container the loader accepts.
CONTAINERS = {".mp4": "mpeg4", ".mov": "h264", ".webm": "libvpx-vp9"}


def write_video(
    path: Path, n: int = 25, fps: int = 10, size: tuple[int, int] = (W, H), codec: str = "mpeg4", rotation: int = 0
) -> Path:
    """``n`` frames at ``fps``: frame i is grey level 10 i (mod 250) with a white top-left quadrant; with
    ``rotation`` the stream's display matrix says to turn it that many degrees counter-clockwise."""
    w, h = size
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        if rotation:
            stream.set_display_rotation(rotation)
        for i in range(n):
            img = np.full((h, w, 3), (10 * i) % 250, np.uint8)
            img[: h // 2, : w // 2] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def fake_mp4(path: Path) -> Path:
    path.write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(64))
    return path


# --------------------------------------------------------------------------- decoding


@pytest.mark.parametrize("suffix", list(CONTAINERS))
def test_video_decode_sampled(tmp_path: Path, suffix: str) -> None:
    path = write_video(tmp_path / f"walk{suffix}", codec=CONTAINERS[suffix])  # 2.5 s at 10 fps
    cap = load_capture(path)
    assert cap.kind == "video" and cap.images.shape == (5, H, W, 3) and not cap.has_depth
    np.testing.assert_allclose(cap.timestamps, [0.0, 0.5, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(cap.images[:, 20, 28, 0], [0, 50, 100, 150, 200], atol=8)
    assert cap.images[:, 2, 2].min() > 240  # the white quadrant stays top-left
    assert load_capture(path, CaptureConfig(sample_interval_s=1.0)).n_frames == 3


def test_video_resized_at_decode_to_the_working_size(tmp_path: Path) -> None:
    path = write_video(tmp_path / "hd.mp4", n=12, size=(1280, 720))
    cap = load_capture(path)  # capture.video_long_side = 518 (VGGT-1B's working size)
    assert cap.images.shape == (3, 291, 518, 3)  # 720 * 518 / 1280 = 291.4
    assert load_capture(path, CaptureConfig(video_long_side=512)).images.shape[1:3] == (288, 512)
    small = write_video(tmp_path / "small.mp4", n=12)
    assert load_capture(small).images.shape[1:3] == (H, W)  # never enlarged


@pytest.mark.parametrize(("rotation", "turns"), [(90, 1), (-90, -1), (180, 2)])
def test_video_rotation_metadata_honoured(tmp_path: Path, rotation: int, turns: int) -> None:
    plain = load_capture(write_video(tmp_path / "plain.mp4", size=(64, 48)))
    with av.open(str(write_video(tmp_path / "phone.mp4", size=(64, 48), rotation=rotation))) as c:
        assert next(c.decode(video=0)).rotation % 360 == rotation % 360  # the display matrix is in the file
    turned = load_capture(tmp_path / "phone.mp4")
    assert turned.images.shape[1:3] == ((64, 48) if rotation != 180 else (48, 64))
    np.testing.assert_array_equal(turned.images, np.rot90(plain.images, turns, axes=(1, 2)))
    # A portrait phone video (90 degrees counter-clockwise): the white quadrant ends bottom-left.
    if rotation == 90:
        assert turned.images[0, 60, 2].min() > 240 and turned.images[0, 2, 2].max() < 10


# --------------------------------------------------------------------------- limits, from the header


@pytest.fixture
def no_decoding(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if any frame is converted to pixels."""
    monkeypatch.setattr(video_module, "_frame_rgb", lambda *a: pytest.fail("a frame was decoded"))


@pytest.mark.usefixtures("no_decoding")
@pytest.mark.parametrize(
    ("conf", "problem"),
    [
        (CaptureConfig(max_duration_s=2.0), r"video is 2\.5 s long, more than capture\.max_duration_s = 2"),
        (CaptureConfig(max_frames=4), "5 frames after sampling one every 0.5 s, more than capture.max_frames = 4"),
        (CaptureConfig(max_image_pixels=500), f"video frames are {W}x{H} = {W * H} pixels, more than"),
        (CaptureConfig(max_total_pixels=4 * W * H), r"about 5 frames of 32x24 = 3840 pixels after sampling"),
    ],
    ids=["duration", "frames", "frame-pixels", "total-pixels"],
)
def test_video_limits_refused_from_the_header(tmp_path: Path, conf: CaptureConfig, problem: str) -> None:
    path = write_video(tmp_path / "long.mp4")
    for fn in (probe_capture, load_capture):
        with fails("long.mp4", problem):
            fn(path, conf)
    assert probe_capture(path).kind == "video"  # within the default limits


def test_video_duration_checked_while_decoding(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A container whose header gives no duration is still stopped at the limit."""
    path = write_video(tmp_path / "stream.webm", n=40, codec="libvpx-vp9")  # 4 s
    monkeypatch.setattr(video_module, "_duration_s", lambda *a: None)
    with fails("stream.webm", r"video runs past 2 s \(capture\.max_duration_s\)"):
        load_capture(path, CaptureConfig(max_duration_s=2.0))


# --------------------------------------------------------------------------- bad videos


def test_video_without_pyav_is_an_installation_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """PyAV is a dependency: its absence is the server's fault (ImportError), not the upload's."""
    monkeypatch.setitem(sys.modules, "av", None)  # importing av now fails
    for fn in (probe_capture, load_capture):
        with pytest.raises(ImportError, match=r"reading video needs PyAV.*pip install 'av>=18'"):
            fn(fake_mp4(tmp_path / "walk.mp4"))


def test_video_bad_header(tmp_path: Path) -> None:
    (tmp_path / "walk.mov").write_bytes(b"this is not a video at all")
    with fails("walk.mov", "not an MP4, QuickTime or WebM video"):
        probe_capture(tmp_path / "walk.mov")


def test_video_corrupt(tmp_path: Path) -> None:
    for fn in (probe_capture, load_capture):
        with fails("broken.mp4", "cannot read video"):
            fn(fake_mp4(tmp_path / "broken.mp4"))
