"""What a loaded upload is: :class:`Capture` (with its decode artifact), :class:`CaptureInfo`
(what probing finds), :class:`CaptureError`, and the conventions every reader shares (the
OpenGL -> OpenCV axis flip, the accepted file suffixes).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from prose.io.artifacts import read_npy, write_json, write_npy
from prose.io.frames import Frames, FrameStack

#: Version of the decode artifact (``Capture.save``).
ARTIFACT_VERSION = 1
_OPTIONAL_ARRAYS = ("depths", "intrinsics", "cam_to_world", "timestamps", "gravity", "masks")
#: The per-frame arrays, read from the artifact a window at a time (:class:`FrameStack`).
FRAME_ARRAYS = ("images", "depths", "masks")

#: OpenGL camera axes (x right, y up, z back) -> OpenCV (x right, y down, z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])

VIDEO_SUFFIXES = (".mp4", ".mov", ".webm")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
SUPPORTED = (
    "a capture bundle (folder or .zip with transforms.json), a video (.mp4, .mov, .webm), "
    "or a folder / .zip of images (.jpg, .jpeg, .png)"
)


class CaptureError(ValueError):
    """An upload that cannot be used; the message names the file and the problem."""


@dataclass
class Capture:
    """One capture, in the conventions of ``prose/`` (docs/formats.md). ``images``, ``depths`` and
    ``masks`` are numpy arrays or, decoded into or loaded from the decode artifact,
    :class:`~prose.io.frames.FrameStack` s that read frames from it when indexed (a stage reads
    them a frame or a window at a time, so a long capture is never in memory whole).

    images:       (F, H, W, 3) uint8 RGB.
    depths:       (F, H, W) float32 metres, 0 where there is no measurement; None for RGB-only.
    intrinsics:   (F, 3, 3) float64 pinhole K; pixel (u, v) is the ray through (u+0.5, v+0.5).
    cam_to_world: (F, 4, 4) float64 camera-to-world, OpenCV camera axes; None when unknown.
    timestamps:   (F,) float64 seconds (NaN for a bundle frame without one), or None.
    gravity:      (3,) float64 unit vector in the world frame pointing down, or None.
    masks:        (F, H, W) int32 instance ids shipped with the capture (-1 = none), or None.
    instance_names: id -> name for the ids in ``masks``.
    metric:       False when depth / poses are up to an unknown per-capture scale (and for
                  RGB-only uploads, whose scale comes from the geometry model).
    kind:         "bundle", "video" or "images".
    """

    name: str
    path: str
    kind: str
    images: Frames
    frame_names: list[str]
    depths: Frames | None = None
    intrinsics: np.ndarray | None = None
    cam_to_world: np.ndarray | None = None
    timestamps: np.ndarray | None = None
    gravity: np.ndarray | None = None
    masks: Frames | None = None
    instance_names: dict[int, str] = field(default_factory=dict)
    metric: bool = True

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    @property
    def has_depth(self) -> bool:
        return self.depths is not None and self.intrinsics is not None and self.cam_to_world is not None

    def save(self, directory: str | Path) -> None:
        """The decode stage's artifact: ``capture.json`` (name, kind, metric, frame and instance
        names, which arrays are present) and one ``<array>.npy`` per array the capture has (a
        :class:`FrameStack` already in ``directory`` stays; one elsewhere is linked or copied)."""
        directory = Path(directory)
        arrays: dict[str, Frames] = {"images": self.images}
        arrays.update({k: getattr(self, k) for k in _OPTIONAL_ARRAYS if getattr(self, k) is not None})
        for key, array in arrays.items():
            if isinstance(array, FrameStack):
                directory.mkdir(parents=True, exist_ok=True)
                array.copy_to(directory / f"{key}.npy")
            else:
                write_npy(directory / f"{key}.npy", array)
        write_json(
            directory / "capture.json",
            {
                "schema_version": ARTIFACT_VERSION,
                "name": self.name,
                "path": self.path,
                "kind": self.kind,
                "frame_names": list(self.frame_names),
                "metric": bool(self.metric),
                "instance_names": {str(k): v for k, v in self.instance_names.items()},
                "n_frames": self.n_frames,
                "image_size": list(self.image_size),
                "arrays": sorted(arrays),
            },
        )

    @classmethod
    def load(cls, directory: str | Path) -> Capture:
        """The :class:`Capture` written by :meth:`save`: its frame arrays :class:`FrameStack` s,
        the others memory-mapped (read-only)."""
        directory = Path(directory)
        meta = json.loads((directory / "capture.json").read_text())
        arrays: dict[str, Frames] = {
            key: (FrameStack if key in FRAME_ARRAYS else read_npy)(directory / f"{key}.npy") for key in meta["arrays"]
        }
        optional: dict[str, Any] = {k: arrays.get(k) for k in _OPTIONAL_ARRAYS}
        return cls(
            meta["name"],
            meta["path"],
            meta["kind"],
            arrays["images"],
            list(meta["frame_names"]),
            instance_names={int(k): v for k, v in meta["instance_names"].items()},
            metric=meta["metric"],
            **optional,
        )


@dataclass(frozen=True)
class CaptureInfo:
    """What an upload is, found without decoding any image or video (:func:`probe_capture`).

    kind:      "bundle", "video" or "images".
    has_depth: every frame carries depth (a bundle, so intrinsics and poses too).
    n_frames:  frames that :func:`load_capture` will return (after sampling); None for a video,
               whose count is known only by decoding it.
    has_masks: every frame carries an instance mask (segmentation ``provided``).
    metric:    the bundle's ``metric`` flag; False for RGB-only uploads.
    """

    path: str
    kind: Literal["bundle", "video", "images"]
    has_depth: bool
    n_frames: int | None
    has_masks: bool = False
    metric: bool = False


def _why(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__
