"""How uploads are read (``prose.io.capture``)."""

from __future__ import annotations

from pydantic import Field

from prose.config.base import ConfigModel


class CaptureConfig(ConfigModel):
    """How uploads are read (``prose.io.capture``)."""

    sample_interval_s: float = Field(
        0.5, gt=0, description="Keep one frame every this many seconds (videos, and bundles with timestamps)."
    )
    max_frames: int = Field(2000, ge=2, description="Refuse captures with more frames than this after sampling.")
    max_archive_bytes: int = Field(4 << 30, gt=0, description="Largest total expanded size of a .zip upload.")
    max_archive_entries: int = Field(100_000, gt=0, description="Most entries accepted in a .zip upload.")
    default_depth_unit_scale: float = Field(
        0.001,
        gt=0,
        description="Metres per depth unit when transforms.json has no depth_unit_scale_factor (uint16 mm).",
    )
    max_depth_m: float = Field(10.0, gt=0, description="Depth beyond this many metres is treated as invalid.")
