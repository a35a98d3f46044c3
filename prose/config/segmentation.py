"""Stage 3, segmentation (the geometric and SAM 3 backends), and stage 4, fusion."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from prose.config.base import ConfigModel


class Sam3SegmentationConfig(ConfigModel):
    """Segmentation backend ``sam3`` (``prose.models.sam3``): text-prompted video segmentation with
    SAM 3 through Hugging Face transformers, run on windows of consecutive frames."""

    model: str = Field(
        "facebook/sam3",
        description="Checkpoint: a local directory (config.json, weights, processor files) or a Hugging Face hub id; "
        "with HF_HUB_OFFLINE=1 a hub id must already be in the local cache.",
    )
    cache_dir: str | None = Field(
        None, description="Hugging Face cache directory for a hub id (None: the default, HF_HUB_CACHE / HF_HOME)."
    )
    device: str = Field(
        "cuda",
        pattern=r"^(cpu|cuda(:\d+)?)$",
        description="Torch device: 'cuda', 'cuda:N', or 'cpu' (tests and debugging only; very slow).",
    )
    dtype: Literal["bfloat16", "float16", "float32"] = Field("bfloat16", description="Weights and session dtype.")
    score_threshold: float = Field(
        0.5, ge=0, le=1, description="Detections scoring below this are dropped (SAM 3 score_threshold_detection)."
    )
    new_object_threshold: float = Field(
        0.7, ge=0, le=1, description="A detection must score at least this to start a new track (SAM 3 new_det_thresh)."
    )
    mask_threshold: float = Field(
        0.5,
        gt=0,
        lt=1,
        description="A pixel belongs to a mask when its mask probability exceeds this (0.5 = the library's logit > 0).",
    )
    max_objects: int | None = Field(
        None,
        ge=1,
        description="Most objects tracked at once in a window, over all prompts (SAM 3 max_num_objects; None: the "
        "library default, no practical limit). The API has no per-prompt cap.",
    )
    window_frames: int = Field(
        64,
        ge=2,
        description="Frames per SAM 3 video session; longer captures run in several windows (memory grows with frames "
        "x objects).",
    )
    window_overlap: int = Field(
        8,
        ge=1,
        description="Frames shared by consecutive windows; instance ids are carried across windows by mask IoU on "
        "these frames.",
    )
    link_iou: float = Field(
        0.5,
        gt=0,
        le=1,
        description="An instance of a window takes the id of an instance of the previous window with the same prompt "
        "when their masks over the shared frames reach this IoU (one-to-one, best IoU first).",
    )

    @model_validator(mode="after")
    def _overlap_below_window(self) -> Sam3SegmentationConfig:
        if self.window_overlap >= self.window_frames:
            raise ValueError(
                f"window_overlap ({self.window_overlap}) must be smaller than window_frames ({self.window_frames})"
            )
        return self


class SegmentationConfig(ConfigModel):
    """Stage 3: instance segmentation (``prose.stages.segmentation``)."""

    backend: Literal["geometric", "provided", "sam3"] = Field(
        "geometric",
        description="'geometric' needs no weights (planes out, connected components); 'provided' uses masks shipped "
        "with the capture; 'sam3' prompts SAM 3 with the listed object names (GPU worker, see the sam3 "
        "section).",
    )
    sam3: Sam3SegmentationConfig = Field(Sam3SegmentationConfig(), description="Settings of the 'sam3' backend.")
    plane_distance_m: float = Field(0.03, gt=0, description="Inlier distance of structural plane RANSAC.")
    plane_iterations: int = Field(500, gt=0, description="RANSAC iterations per plane (seeded, vectorised).")
    max_planes: int = Field(12, ge=0, description="Most structural planes removed.")
    min_plane_area_m2: float = Field(
        1.0, gt=0, description="A plane must cover at least this area to count as room structure."
    )
    boundary_tolerance_m: float = Field(
        0.1,
        gt=0,
        description="Points further than this behind a plane are 'beyond' it; points closer than this in front of a "
        "boundary plane are structure.",
    )
    boundary_outlier_frac: float = Field(
        0.01,
        ge=0,
        le=1,
        description="A plane is room structure (floor, wall, ceiling) when at most this share of the cloud lies beyond "
        "it.",
    )
    cluster_voxel_m: float = Field(
        0.04, gt=0, description="Grid size of the connected-component split of the non-structural points."
    )
    min_cell_points: int = Field(
        2,
        ge=1,
        description="A grid cell joins a component only with at least this many downsampled points (filters range "
        "noise).",
    )
    min_instance_points: int = Field(
        40, ge=1, description="Components with fewer downsampled points are discarded as clutter."
    )
    seed: int = 42


class FusionConfig(ConfigModel):
    """Stage 4: per-instance fusion and scene graph (``prose.stages.fusion``), method.md §4."""

    vote_voxel_m: float = Field(0.05, gt=0, description="Voxel of the majority vote and of the containment test.")
    absorb_ratio: float = Field(
        0.5,
        gt=0,
        le=1,
        description="Merge an instance into another when at least this share of its points was relabelled to it.",
    )
    containment: float = Field(
        0.6, gt=0, le=1, description="Near-duplicate merge: |Va∩Vb| / min(|Va|,|Vb|) at least this."
    )
    chamfer_m: float = Field(
        0.03, gt=0, description="Near-duplicate merge: min of the two mean NN distances at most this."
    )
    min_node_points: int = Field(20, ge=1, description="Fused instances with fewer points are dropped from the graph.")
    knn: int = Field(5, ge=1, description="Edges: each node to its k nearest neighbours ...")
    edge_radius_m: float = Field(1.0, gt=0, description="... within this centroid distance.")
