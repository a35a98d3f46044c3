"""One Aria Digital Twin sequence as the importer reads it: the import settings, the frame
and instance types, and :class:`AriaSequence`, the reader on projectaria-tools (imported lazily)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from pydantic import Field

from prose.config import ConfigModel
from prose.io.capture import CaptureError

RGB_STREAM = "214-1"


#: Files an ADT sequence folder must hold for an import (metadata.json may be gt-metadata.json).
REQUIRED_FILES = ("video.vrs", "depth_images.vrs", "segmentations.vrs", "aria_trajectory.csv", "instances.json")


_METADATA_FILES = ("metadata.json", "gt-metadata.json")


class ADTError(CaptureError):
    """An ADT sequence that cannot be imported; the message names the path and the problem."""


class ADTImportConfig(ConfigModel):
    """How an ADT sequence becomes capture bundles (``prose import-adt --options``)."""

    interval_s: float = Field(
        0.5, gt=0, description="Keep one RGB frame every this many seconds (the method's sampling interval)."
    )
    size_px: int = Field(512, ge=16, le=4096, description="Width and height of the rectified pinhole images.")
    focal_px: float | None = Field(
        None,
        gt=0,
        description="Focal length of the rectified pinhole camera in pixels; None = size_px / 2, "
        "a 90 degree field of view (256 px at 512), the widest round value whose every pixel "
        "lies inside the Aria RGB fisheye's calibrated image circle.",
    )
    upright: bool = Field(
        True,
        description="Turn images 90 degrees clockwise (the Aria RGB sensor is mounted on its side) and the camera pose "
        "with them.",
    )
    windows: int = Field(
        1,
        ge=1,
        le=100,
        description="Cut the sequence into this many equal time windows, one bundle each "
        "(OUT/window_00 ...) plus OUT/pair.json; 1 writes a single bundle at OUT.",
    )
    max_sync_ms: float = Field(
        5.0, gt=0, description="An RGB frame is used only when its depth, segmentation and pose are this close in time."
    )
    structure_categories: tuple[str, ...] = Field(
        ("shelter",),
        description="ADT categories written as structure (mask 0) like "
        "people: 'shelter' is the room shell (walls, floor, ceiling).",
    )
    jpeg_quality: int = Field(95, ge=50, le=100, description="JPEG quality of the RGB images.")

    def focal(self) -> float:
        return self.focal_px if self.focal_px is not None else self.size_px / 2.0


@dataclass(frozen=True)
class Instance:
    """One ADT instance: ``adt_id`` as in segmentations.vrs; ``kind`` 'object' or 'human'."""

    adt_id: int
    name: str
    prototype: str
    category: str
    kind: str
    motion: str


@dataclass
class RectifiedFrame:
    """One RGB frame resampled to the linear camera (before any upright turn).

    t_ns:           RGB capture time, device clock, nanoseconds.
    rgb:            (S, S, 3) uint8.
    depth_mm:       (S, S) uint16 z-depth along the optical axis in millimetres, 0 = none.
    ids:            (S, S) uint64 ADT instance ids, 0 = none.
    T_scene_camera: (4, 4) float64 linear camera -> ADT scene frame, OpenCV camera axes.
    """

    t_ns: int
    rgb: np.ndarray
    depth_mm: np.ndarray
    ids: np.ndarray
    T_scene_camera: np.ndarray


class ADTSource(Protocol):
    """What the writer needs from a sequence (:class:`AriaSequence` reads a real one)."""

    path: Path
    scene: str
    gravity: np.ndarray  # (3,) unit vector, ADT scene frame, pointing down
    instances: dict[int, Instance]

    def frame_times_ns(self) -> np.ndarray: ...  # (N,) int64 usable RGB capture times, increasing

    def frame(self, t_ns: int) -> RectifiedFrame: ...


def nearest_gap(times: np.ndarray, others: np.ndarray) -> np.ndarray:
    """(N,) |t - nearest of ``others``| for each of ``times`` (int64 ns; huge when ``others`` is empty)."""
    times = np.asarray(times, np.int64)
    others = np.sort(np.asarray(others, np.int64))
    if others.size == 0:
        return np.full(times.shape, np.iinfo(np.int64).max)
    right = np.clip(np.searchsorted(others, times), 0, others.size - 1)
    left = np.clip(right - 1, 0, others.size - 1)
    return np.minimum(np.abs(others[right] - times), np.abs(others[left] - times))


def _import_aria(path: Path) -> Any:
    """The projectaria_tools modules the importer uses, or an error naming the ``aria`` extra."""
    try:
        from projectaria_tools.core import calibration, image, sensor_data, stream_id
        from projectaria_tools.projects import adt
    except ImportError as exc:
        raise ADTError(
            f"{path}: importing an ADT sequence needs projectaria-tools, which is not installed "
            f"({exc}); install the extra: pip install 'prose[aria]'"
        ) from None
    return _Aria(calibration, image, sensor_data, stream_id, adt)


@dataclass(frozen=True)
class _Aria:
    calibration: Any
    image: Any
    sensor_data: Any
    stream_id: Any
    adt: Any


def check_sequence_dir(path: Path) -> None:
    """Refuse, naming what is missing, a folder that is not a complete ADT sequence."""
    if not path.is_dir():
        raise ADTError(f"{path}: not a folder (an ADT sequence is a folder holding video.vrs, depth_images.vrs, ...)")
    missing = [name for name in REQUIRED_FILES if not (path / name).is_file()]
    if not any((path / name).is_file() for name in _METADATA_FILES):
        missing.append("metadata.json")
    if missing:
        raise ADTError(f"{path}: not a complete ADT sequence, missing {', '.join(missing)}")


class AriaSequence:
    """One ADT sequence read through projectaria_tools (the RGB camera only)."""

    def __init__(self, path: str | Path, conf: ADTImportConfig) -> None:
        self.path = Path(path)
        check_sequence_dir(self.path)
        self.conf = conf
        self.aria = aria = _import_aria(self.path)
        try:
            paths = aria.adt.AriaDigitalTwinDataPathsProvider(str(self.path))
            self.scene = paths.get_scene_name()
            data_paths = paths.get_datapaths()
            if data_paths is None:
                raise ADTError(
                    f"{self.path}: projectaria_tools finds no data paths in it (a multi-device v1 sequence? "
                    "pass one device's subsequence folder)"
                )
            self.provider = aria.adt.AriaDigitalTwinDataProvider(data_paths)
        except RuntimeError as exc:
            raise ADTError(f"{self.path}: projectaria_tools cannot open the sequence ({exc})") from None
        self.stream = aria.stream_id.StreamId(RGB_STREAM)
        self.fisheye = self.provider.get_aria_camera_calibration(self.stream)
        if self.fisheye is None:
            raise ADTError(f"{self.path / 'video.vrs'}: no calibration for the RGB stream {RGB_STREAM}")
        self.linear = aria.calibration.get_linear_camera_calibration(
            conf.size_px, conf.size_px, conf.focal(), "camera-rgb", self.fisheye.get_transform_device_camera()
        )
        self.T_device_camera = self.fisheye.get_transform_device_camera().to_matrix()
        self.instances = self._instances()
        self.gravity = self._gravity()

    def _instances(self) -> dict[int, Instance]:
        out = {}
        for i in self.provider.get_instance_ids():
            info = self.provider.get_instance_info_by_id(i)
            out[int(i)] = Instance(
                int(i),
                info.name,
                info.prototype_name,
                info.category,
                info.instance_type.name.lower(),
                info.motion_type.name.lower(),
            )
        return out

    def _gravity(self) -> np.ndarray:
        """Unit gravity in the scene frame from the trajectory (ADT: y is up, so [0, -1, 0])."""
        pose = self.provider.get_aria_3d_pose_by_timestamp_ns(self.provider.get_start_time_ns())
        g = np.asarray(pose.data().gravity_world, np.float64).ravel() if pose.is_valid() else np.zeros(3)
        if not np.isfinite(g).all() or np.linalg.norm(g) < 1e-6:
            raise ADTError(f"{self.path / 'aria_trajectory.csv'}: no gravity vector in the trajectory")
        return g / np.linalg.norm(g)

    def _stream_times(self, vrs: Any, what: str) -> np.ndarray:
        """Device times of the ground-truth stream rendered for the RGB camera (its description)."""
        domain = self.aria.sensor_data.TimeDomain.DEVICE_TIME
        for sid in vrs.get_all_streams():
            if vrs.get_image_configuration(sid).description == RGB_STREAM:
                return np.asarray(vrs.get_timestamps_ns(sid, domain), np.int64)
        raise ADTError(f"{self.path / what}: no stream rendered for the RGB camera {RGB_STREAM}")

    def frame_times_ns(self) -> np.ndarray:
        """(N,) int64 RGB capture times with depth, segmentation and pose within max_sync_ms."""
        rgb = np.asarray(self.provider.get_aria_device_capture_timestamps_ns(self.stream), np.int64)
        tol = int(round(self.conf.max_sync_ms * 1e6))
        ok = (rgb >= self.provider.get_start_time_ns() - tol) & (rgb <= self.provider.get_end_time_ns() + tol)
        for vrs, what in (
            (self.provider.depth_data_provider_ptr(), "depth_images.vrs"),
            (self.provider.segmentation_data_provider_ptr(), "segmentations.vrs"),
        ):
            ok &= nearest_gap(rgb, self._stream_times(vrs, what)) <= tol
        return rgb[ok]

    def frame(self, t_ns: int) -> RectifiedFrame:
        """Read and rectify the RGB, depth and segmentation of the frame at ``t_ns``."""
        p, sid, tol = self.provider, self.stream, self.conf.max_sync_ms * 1e6
        closest = self.aria.sensor_data.TimeQueryOptions.CLOSEST
        reads = {
            "RGB": p.get_aria_image_by_timestamp_ns(t_ns, sid, closest),
            "depth": p.get_depth_image_by_timestamp_ns(t_ns, sid, closest),
            "segmentation": p.get_segmentation_image_by_timestamp_ns(t_ns, sid, closest),
            "pose": p.get_aria_3d_pose_by_timestamp_ns(t_ns, closest),
        }
        for what, got in reads.items():
            if not got.is_valid() or abs(got.dt_ns()) > tol:
                raise ADTError(f"{self.path}: no {what} within {self.conf.max_sync_ms} ms of RGB frame {t_ns} ns")
        interp = self.aria.image.InterpolationMethod
        resample = lambda a, how: self.aria.calibration.distort_by_calibration(a, self.linear, self.fisheye, how)  # noqa: E731
        rgb, depth, ids = (reads[k].data().to_numpy_array() for k in ("RGB", "depth", "segmentation"))
        for what, name, arr, dtype, ndim in (
            ("RGB", "video.vrs", rgb, np.uint8, 3),
            ("depth", "depth_images.vrs", depth, np.uint16, 2),
            ("segmentation", "segmentations.vrs", ids, np.uint64, 2),
        ):
            if arr.dtype != dtype or arr.ndim != ndim:
                raise ADTError(
                    f"{self.path / name}: {what} frame at {t_ns} ns is {arr.dtype} {arr.shape}, "
                    f"expected {np.dtype(dtype).name} with {ndim} dimensions"
                )
        T_scene_device = reads["pose"].data().transform_scene_device.to_matrix()
        return RectifiedFrame(
            t_ns=int(t_ns),
            rgb=resample(rgb, interp.BILINEAR),
            depth_mm=resample(depth, interp.NEAREST_NEIGHBOR),
            ids=resample(ids, interp.NEAREST_NEIGHBOR),
            T_scene_camera=np.asarray(T_scene_device, np.float64) @ self.T_device_camera,
        )
