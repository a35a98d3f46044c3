"""Capture input: one loader for every upload format (docs/formats.md).

``load_capture(path, conf)`` accepts a capture bundle (folder or ``.zip``, nerfstudio
``transforms.json``), a video, or a folder / ``.zip`` of images, validates everything, and
returns a :class:`Capture` of rectified pinhole frames at image resolution, upright.
``probe_capture(path, conf)`` says what an upload is (kind, depth or not, frame count) and
checks what it will cost (frames, pixels, duration: ``capture.max_*``) from the document and the
file headers without decoding any image or video, so a pipeline can refuse a pair before any
stage runs. Every problem raises :class:`CaptureError` whose message starts with the file it
is about (``room.zip!images/000003.png`` for a file inside an archive) followed by the problem;
nothing is returned half-loaded.

Layout: ``model`` (Capture, CaptureInfo, CaptureError, shared conventions), ``values`` (bounded
JSON numbers), ``sampling`` (which frames are kept), ``archive`` (folders and ``.zip`` uploads,
archive safety), ``camera`` (intrinsics, lens distortion, EXIF orientation), ``bundle``
(transforms.json plan), ``survey`` (file headers: sizes and cost), ``pixels`` (image, depth,
confidence and mask readers), ``resample`` (depth and undistortion onto the image grid),
``decode`` (a plan into a Capture), ``video``, ``loader`` (the entry points). This ``__init__`` is
the package's documented public API: import from ``prose.io.capture``; the modules import one
another directly, never this package.
"""

from prose.io.capture.archive import copy_capped
from prose.io.capture.bundle import INSTANCES, RIGID_TOL, TRANSFORMS, natural_key
from prose.io.capture.loader import load_capture, probe_capture
from prose.io.capture.model import (
    ARTIFACT_VERSION,
    GL_TO_CV,
    IMAGE_SUFFIXES,
    SUPPORTED,
    VIDEO_SUFFIXES,
    Capture,
    CaptureError,
    CaptureInfo,
)
from prose.io.capture.pixels import DEPTH_SUFFIXES
from prose.io.capture.sampling import sample_by_time

__all__ = [
    "ARTIFACT_VERSION",
    "DEPTH_SUFFIXES",
    "GL_TO_CV",
    "IMAGE_SUFFIXES",
    "INSTANCES",
    "RIGID_TOL",
    "SUPPORTED",
    "TRANSFORMS",
    "VIDEO_SUFFIXES",
    "Capture",
    "CaptureError",
    "CaptureInfo",
    "copy_capped",
    "load_capture",
    "natural_key",
    "probe_capture",
    "sample_by_time",
]
