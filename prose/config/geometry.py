"""Stage 1, geometry, and its model backends."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from prose.config.base import ConfigModel


class GeometryModelConfig(ConfigModel):
    """Geometry model backends (``prose.models``: VGGT-1B, VGGT-Omega, MapAnything, Depth Anything 3), for
    RGB-only captures."""

    weights: str | None = Field(
        None,
        description="Local checkpoint path, or hub id 'org/name' (optionally '/file' in it); None: the backend's "
        "default (vggt: facebook/VGGT-1B, vggt_omega: facebook/VGGT-Omega/vggt_omega_1b_512.pt, "
        "mapanything: facebook/map-anything-apache, da3: depth-anything/DA3-BASE).",
    )
    allow_download: bool = Field(
        False,
        description="Let hub weights missing from the local cache be downloaded at start; False refuses them before "
        "any stage runs.",
    )
    device: Literal["cuda", "cpu"] = Field(
        "cuda", description="torch device; 'cuda' without a GPU is refused at start."
    )
    precision: Literal["auto", "bf16", "fp16", "fp32"] = Field(
        "auto", description="Autocast dtype; 'auto' = bf16 on Ampere or newer, fp16 on older GPUs, fp32 on CPU."
    )
    resize_mode: Literal["crop", "pad"] = Field(
        "crop",
        description="Model input: 'crop' = width to the model size, taller images centre-cropped (cut pixels get no "
        "point); 'pad' = long side to the size, white padding.",
    )
    input_size: int | None = Field(
        None,
        ge=28,
        description="Model input width in pixels; None: the model's (518 VGGT-1B / MapAnything, 512 VGGT-Omega).",
    )
    gpu_memory_gb: float = Field(
        16.0,
        gt=0,
        description="Memory budget for one window; the window size is the most frames whose published peak memory fits "
        "it (docs/models.md: figures and sources).",
    )
    window_frames: int | None = Field(None, ge=2, description="Frames per window; None: chosen from gpu_memory_gb.")
    window_overlap: int = Field(
        8,
        ge=1,
        description="Frames shared by consecutive windows; each window is aligned to the previous by a Sim(3) on them.",
    )
    confidence_percentile: float = Field(
        10.0,
        ge=0,
        lt=100,
        description="Also drop each window's least confident pixels, this percentage (the absolute floor is "
        "geometry.min_confidence).",
    )
    use_capture_poses: bool = Field(
        True,
        description="When the capture has poses: pass them to backends that take them and align the prediction to them "
        "by Sim(3). False for honest RGB-only evaluation.",
    )
    use_capture_intrinsics: bool = Field(
        True, description="When the capture has intrinsics, pass them to backends that take them (MapAnything)."
    )
    camera_height_m: float | None = Field(
        1.5,
        gt=0,
        description="Non-metric predictions, and the depth of non-metric RGB-D bundles (backend rgbd), are scaled so "
        "the median camera height above the floor is this (hand-held / head-mounted); keeps metre "
        "thresholds of later stages meaningful. Still reported non-metric. None: keep the model's / the "
        "bundle's scale.",
    )
    skip_with_depth: bool = Field(
        True, description="Captures with depth, intrinsics and poses skip the model (method.md §1)."
    )


class GeometryConfig(ConfigModel):
    """Stage 1: per-capture geometry (``prose.stages.geometry``)."""

    backend: Literal["rgbd", "vggt", "vggt_omega", "mapanything", "da3"] = Field(
        "rgbd",
        description="'rgbd' back-projects the capture's own depth; 'vggt' (VGGT-1B), 'vggt_omega', 'mapanything', "
        "'da3' (Depth Anything 3) run a geometry model on RGB-only captures (GPU workers, prose[gpu] + the model "
        "package).",
    )
    down_voxel_m: float = Field(
        0.02, gt=0, description="Voxel size of the downsampled cloud every later stage works on."
    )
    pixel_stride: int = Field(
        2,
        ge=1,
        le=8,
        description="Every s-th pixel of every s-th row is back-projected, and the 2D-3D index and every per-pixel "
        "map after it (segmentation and fusion label maps) live on that grid. Project choice (method.md "
        "back-projects every pixel): at 640 x 480 and 2 cm voxels a pixel is 3-13 mm wide at 0.5-4 m, so stride 2 "
        "still puts several samples in every voxel; it quarters the stages' work and memory per frame with the "
        "default suite's accuracy unchanged (docs/pipeline.md, 'Speed of the CPU stages').",
    )
    min_depth_m: float = Field(0.1, ge=0, description="Depth below this is invalid (sensor near limit).")
    max_depth_m: float = Field(
        4.0,
        gt=0,
        description="Depth beyond this is not used: RGB-D error grows with the square of range, and far walls add "
        "noise, not objects.",
    )
    gravity: Literal["auto", "bundle", "estimate"] = Field(
        "auto", description="'auto' uses the bundle's gravity when present, else estimates it (method.md §1)."
    )
    plane_distance_m: float = Field(
        0.03, gt=0, description="Inlier distance of the support-plane search used to estimate gravity."
    )
    min_confidence: float = Field(0.0, ge=0, description="Model backends: drop points whose confidence is below this.")
    noise_adaptive: bool = Field(
        True,
        description="rgbd: measure the capture's depth noise k (sigma = k d^2, prose.stages.depth_noise) and scale "
        "the metre thresholds of plane fitting, segmentation and registration by k / noise_reference_k when k is "
        "above noise_tolerance x noise_reference_k. Project choice (method.md has no noise model): noise-x4 "
        "failed with a wrong valid result at fixed thresholds (docs/benchmarks.md, 'Noisy depth').",
    )
    noise_reference_k: float = Field(
        0.0025,
        gt=0,
        description="The depth noise the metre thresholds' defaults were measured at (the benchmark's default "
        "rendering, sigma = 0.0025 d^2).",
    )
    noise_tolerance: float = Field(
        1.5,
        ge=1,
        description="Below this multiple of noise_reference_k the thresholds stay exactly the defaults (the estimate "
        "on default-noise captures scatters around the reference).",
    )
    model: GeometryModelConfig = GeometryModelConfig()
