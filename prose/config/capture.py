"""How uploads are read (``prose.io.capture``).

Two kinds of fields: how a capture is read (sampling, depth units and resampling, confidence,
video size), and what an upload may cost (the ``max_*`` limits, checked from the archive's
directory, ``transforms.json`` and the image / video headers before any pixel is decoded). The
limits are the deployment's, not the client's (issue 13's trust boundary decides who may set them).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from prose.config.base import ConfigModel


class CaptureConfig(ConfigModel):
    """How uploads are read (``prose.io.capture``)."""

    sample_interval_s: float = Field(
        0.5, gt=0, description="Keep one frame every this many seconds (videos, and bundles with timestamps)."
    )
    video_long_side: int = Field(
        518,
        ge=16,
        le=8192,
        description="Video frames are resized while decoding so that their long side is at most this many pixels "
        "(the geometry model's working size, method.md §1: 518 for VGGT-1B and MapAnything, 512 for VGGT-Omega); "
        "smaller videos keep their size.",
    )
    default_depth_unit_scale: float = Field(
        0.001,
        gt=0,
        description="Metres per depth unit when transforms.json has no depth_unit_scale_factor (uint16 mm).",
    )
    max_depth_m: float = Field(10.0, gt=0, description="Depth beyond this many metres is treated as invalid.")
    depth_resample: Literal["nearest", "edge_aware"] = Field(
        "nearest",
        description="How depth maps smaller than their image (an iPhone LiDAR export: 256x192 beside 1920x1440) are "
        "brought to the image's pixel grid: 'nearest' copies the nearest depth pixel; 'edge_aware' interpolates "
        "bilinearly where the four neighbours agree within 5 % and takes the nearest elsewhere (never blends across "
        "a depth edge). Measured choice: docs/formats.md.",
    )
    min_depth_confidence: int = Field(
        1,
        ge=0,
        le=2,
        description="With per-frame confidence maps (ARKit levels 0 low, 1 medium, 2 high), depth below this level "
        "is dropped; 0 keeps all.",
    )
    max_frames: int = Field(2000, ge=2, description="Refuse captures with more frames than this after sampling.")
    max_listed_frames: int = Field(
        20_000,
        ge=2,
        description="Refuse a transforms.json listing more frames than this (before sampling), checked before any "
        "frame is parsed.",
    )
    max_duration_s: float = Field(
        600.0, gt=0, description="Refuse videos longer than this many seconds (read from the container header)."
    )
    max_image_pixels: int = Field(
        40_000_000, gt=0, description="Refuse any image, depth map, mask or video frame with more pixels than this."
    )
    max_total_pixels: int = Field(
        4_000_000_000,
        gt=0,
        description="Refuse captures whose kept frames hold more image pixels than this in all (after video resizing).",
    )
    max_metadata_bytes: int = Field(
        16 << 20, gt=0, description="Largest transforms.json / instances.json accepted, checked before parsing it."
    )
    max_archive_bytes: int = Field(4 << 30, gt=0, description="Largest total expanded size of a .zip upload.")
    max_archive_entries: int = Field(100_000, gt=0, description="Most entries accepted in a .zip upload.")
