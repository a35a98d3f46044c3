"""``prose.io.capture`` video uploads: header check without PyAV, decoding with sampling."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from prose.config import CaptureConfig
from prose.io.capture import load_capture, probe_capture
from tests.capture_bundles import H, W, fails

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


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
