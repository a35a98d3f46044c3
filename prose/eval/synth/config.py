"""The configuration of one synthetic pair (:class:`SynthConfig`) and the constants of its output."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from prose.config import ConfigModel

GT_VERSION = 1
FRAME_INTERVAL_S = 0.5  # one frame every 0.5 s: the method's reference sampling interval


class SynthConfig(ConfigModel):
    """One synthetic pair (``prose.eval.synth``); the whole configuration is recorded in gt.json."""

    width: int = Field(640, ge=16, le=4096, description="Image width in pixels.")
    height: int = Field(480, ge=16, le=4096, description="Image height in pixels.")
    n_frames: int = Field(30, ge=2, le=1000, description="Frames per capture, one every 0.5 s.")
    fov_deg: float = Field(
        70.0,
        ge=30,
        le=120,
        description="Horizontal field of view; fl_x = fl_y = (w/2) / tan(fov/2), cx = w/2, cy = h/2.",
    )
    overlap: float = Field(
        0.5,
        ge=0.3,
        le=0.8,
        description="Target shared-view fraction of the two captures (prose.eval.synth package docstring: how it is "
        "measured).",
    )
    sweep_deg: float = Field(140.0, ge=20, le=200, description="Yaw range each walk looks across.")
    n_moved: int = Field(2, ge=0, le=8, description="Objects moved between the captures (>= 0.5 m, plus a new yaw).")
    n_removed: int = Field(1, ge=0, le=8, description="Objects present in the reference only.")
    rotation: Literal["full", "yaw"] = Field(
        "full", description="Random rotation of the source frame: any 3D rotation, or about the up axis only."
    )
    translation_m: tuple[float, float] = Field(
        (1.0, 5.0), description="Range of |t_G|, the source frame's translation, metres (before source_scale)."
    )
    depth_noise: float = Field(
        0.0025, ge=0, le=0.05, description="Depth noise sigma = depth_noise * d^2 (metres, d in metres); 0 disables."
    )
    depth_dropout: float = Field(
        0.02, ge=0, le=0.5, description="Fraction of pixels whose depth is set to 0 at random."
    )
    edge_dropout: bool = Field(
        True, description="Also set depth to 0 on both sides of depth discontinuities, like real sensors."
    )
    max_depth_m: float = Field(
        8.0,
        gt=0.5,
        le=60,
        description="Depth beyond this is written as 0 (no measurement), metres before source_scale.",
    )
    source_scale: float = Field(
        1.0,
        ge=0.25,
        le=4.0,
        description="Scale s of the source world (camera translations and depth); "
        "!= 1 writes metric: false and T_ref_src is a similarity of scale 1/s.",
    )
    gravity: bool = Field(
        True,
        description="Write each bundle's gravity vector into transforms.json; False omits it so gravity must be "
        "estimated.",
    )
    image_format: Literal["jpg", "png"] = Field("jpg", description="RGB file format.")
    jpeg_quality: int = Field(92, ge=50, le=100, description="JPEG quality of the RGB images.")
    image_noise: float = Field(2.0, ge=0, le=20, description="Sigma of Gaussian RGB noise, 8-bit levels.")

    @model_validator(mode="after")
    def _check_ranges(self) -> SynthConfig:
        lo, hi = self.translation_m
        if not 0 <= lo <= hi:
            raise ValueError(f"translation_m must be (min, max) with 0 <= min <= max, got {self.translation_m}")
        if self.sweep_deg + self.fov_deg > 330:
            raise ValueError("sweep_deg + fov_deg must stay below 330 so the two walks can look apart")
        if self.max_depth_m * self.source_scale > 65.0:
            raise ValueError("max_depth_m * source_scale must fit uint16 millimetres (<= 65 m)")
        return self
