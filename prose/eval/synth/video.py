"""A rendered capture bundle as the video a phone would upload: its RGB frames, in order, encoded
with PyAV (``mpeg4`` in ``.mp4``, yuv420p). No depth, intrinsics, poses or gravity travel with it:
the video is the RGB-only input of the foundation chain (tests, ``make deploy-test``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image


def bundle_to_mp4(bundle: str | Path, out: str | Path, fps: float = 2.0, codec: str = "mpeg4") -> Path:
    """Encode the frames of ``bundle`` (transforms.json order) as ``out`` at ``fps`` frames per
    second. At the default 2 fps and the loader's default 0.5 s sampling, every frame is kept.
    Odd sizes are cropped by one pixel (yuv420p needs even width and height)."""
    import av

    bundle, out = Path(bundle), Path(out)
    frames = json.loads((bundle / "transforms.json").read_text())["frames"]
    first = np.asarray(Image.open(bundle / frames[0]["file_path"]).convert("RGB"))
    h, w = first.shape[0] // 2 * 2, first.shape[1] // 2 * 2
    with av.open(str(out), "w") as container:
        stream = container.add_stream(codec, rate=int(round(fps)))
        if not isinstance(stream, av.VideoStream):
            raise ValueError(f"codec {codec!r} is not a video codec")
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for frame in frames:
            img = np.asarray(Image.open(bundle / frame["file_path"]).convert("RGB"))[:h, :w]
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return out
