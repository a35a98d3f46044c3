"""The two entry points: :func:`probe_capture` (what an upload is, nothing decoded) and
:func:`load_capture` (the validated :class:`Capture`)."""

from __future__ import annotations

from pathlib import Path

from prose.config import CaptureConfig
from prose.io.capture.archive import _DirSource, _open_source, _Source
from prose.io.capture.bundle import _BundlePlan, _ImagesPlan, _plan
from prose.io.capture.decode import _decode_bundle, _decode_images
from prose.io.capture.model import IMAGE_SUFFIXES, SUPPORTED, VIDEO_SUFFIXES, Capture, CaptureError, CaptureInfo
from prose.io.capture.survey import _survey_bundle, _survey_images
from prose.io.capture.video import _is_video, _load_video, _probe_video


def probe_capture(path: str | Path, conf: CaptureConfig | None = None) -> CaptureInfo:
    """Kind, depth presence and frame count of an upload; validates the container, decodes nothing.

    Checks everything that needs no pixels: archive safety and size, ``transforms.json``
    structure and numbers, cameras, rigid poses, referenced files present and distinct, depth on
    all frames or none, frame count after sampling, and from the file headers the image sizes
    and the pixel limits (a video: its duration, frame size and the frames it will give).
    Raises :class:`CaptureError`.
    """
    conf = conf or CaptureConfig()
    path = _upload_path(path)
    if _is_video(path):
        return _probe_video(path, conf)
    with _open_source(path, conf, extract=False) as source:
        plan = _surveyed_plan(source, conf)
    if isinstance(plan, _ImagesPlan):
        return CaptureInfo(str(path), "images", has_depth=False, n_frames=len(plan.files))
    return CaptureInfo(str(path), "bundle", plan.has_depth, len(plan.frames), plan.has_masks, plan.metric)


def load_capture(
    path: str | Path,
    conf: CaptureConfig | None = None,
    name: str | None = None,
    tmp_dir: Path | None = None,
    into: Path | None = None,
) -> Capture:
    """Load and validate an upload into memory, or (``into``, a folder) frame by frame into the
    decode artifact's ``.npy`` files there, the capture's frame arrays then read from them a window
    at a time (:class:`~prose.io.frames.FrameStack`; a video's frames stay in memory); raises
    :class:`CaptureError`.

    ``name`` defaults to the folder name or the file name without its suffix. A ``.zip`` is
    extracted into a temporary directory under ``tmp_dir`` (default: ``tempfile``'s; the service
    puts it under its store) that is removed before this returns (or raises).
    """
    conf = conf or CaptureConfig()
    path = _upload_path(path)
    name = name or (path.name if path.is_dir() else path.stem)
    if _is_video(path):
        return _load_video(path, conf, name)
    with _open_source(path, conf, extract=True, tmp_dir=tmp_dir) as source:
        assert isinstance(source, _DirSource)  # extracted, or a folder
        plan = _surveyed_plan(source, conf)
        if isinstance(plan, _ImagesPlan):
            return _decode_images(plan, source, name, str(path), into)
        return _decode_bundle(plan, source, conf, name, str(path), into)


def _surveyed_plan(source: _Source, conf: CaptureConfig) -> _BundlePlan | _ImagesPlan:
    """The upload's plan, its files' headers read and checked against the limits."""
    plan = _plan(source, conf)
    if isinstance(plan, _ImagesPlan):
        return _survey_images(plan, source, conf)
    return _survey_bundle(plan, source, conf)


def _upload_path(path: str | Path) -> Path:
    """The upload as a Path, refused early when missing or of an unsupported kind."""
    path = Path(path)
    if not path.exists():
        raise CaptureError(f"{path}: no such file or directory")
    suffix = path.suffix.lower()
    if path.is_dir() or suffix == ".zip" or suffix in VIDEO_SUFFIXES:
        return path
    hint = " (a single image is not a capture: upload a folder or .zip of images)" if suffix in IMAGE_SUFFIXES else ""
    raise CaptureError(f"{path}: unsupported format '{suffix or path.name}'{hint}; supported: {SUPPORTED}")
