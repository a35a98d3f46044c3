"""Typed configuration of every stage.

Each stage has one pydantic model; :class:`PipelineConfig` nests them. Unknown keys are
rejected (a typo in an option must not silently fall back to a default). Presets are named
partial overrides merged onto the defaults (see :data:`PRESETS`).

The defaults take the numbers of ``shared/docs/method.md`` where it gives them (fusion voxels
and thresholds, RANSAC iterations, inlier distance and seed, ...), but they are not method.md
throughout: the backends default to the CPU stand-ins (the paper's models are the
``foundation`` preset), and registration departs from method.md §6 in several settings, each
marked "project choice" in its field's description (README, "Registration": default vs §6 vs
why). The ``method-registration`` preset is §6 as written; ``paper`` is the foundation chain
with it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class _Conf(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    def fingerprint(self) -> str:
        """Stable short hash of the configuration (for artifact reuse)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


class CaptureConfig(_Conf):
    """How uploads are read (``prose.io.capture``)."""

    sample_interval_s: float = Field(0.5, gt=0, description="Keep one frame every this many seconds (videos, and bundles with timestamps).")
    max_frames: int = Field(2000, ge=2, description="Refuse captures with more frames than this after sampling.")
    max_archive_bytes: int = Field(4 << 30, gt=0, description="Largest total expanded size of a .zip upload.")
    max_archive_entries: int = Field(100_000, gt=0, description="Most entries accepted in a .zip upload.")
    default_depth_unit_scale: float = Field(0.001, gt=0, description="Metres per depth unit when transforms.json has no depth_unit_scale_factor (uint16 mm).")
    max_depth_m: float = Field(10.0, gt=0, description="Depth beyond this many metres is treated as invalid.")


class GeometryModelConfig(_Conf):
    """Geometry model backends (``prose.models``: VGGT-1B, VGGT-Omega, MapAnything), for RGB-only captures."""

    weights: str | None = Field(None, description="Local checkpoint path, or hub id 'org/name' (optionally '/file' in it); None: the backend's default (vggt: facebook/VGGT-1B, vggt_omega: facebook/VGGT-Omega/vggt_omega_1b_512.pt, mapanything: facebook/map-anything-apache).")
    allow_download: bool = Field(False, description="Let hub weights missing from the local cache be downloaded at start; False refuses them before any stage runs.")
    device: Literal["cuda", "cpu"] = Field("cuda", description="torch device; 'cuda' without a GPU is refused at start.")
    precision: Literal["auto", "bf16", "fp16", "fp32"] = Field("auto", description="Autocast dtype; 'auto' = bf16 on Ampere or newer, fp16 on older GPUs, fp32 on CPU.")
    resize_mode: Literal["crop", "pad"] = Field("crop", description="Model input: 'crop' = width to the model size, taller images centre-cropped (cut pixels get no point); 'pad' = long side to the size, white padding.")
    input_size: int | None = Field(None, ge=28, description="Model input width in pixels; None: the model's (518 VGGT-1B / MapAnything, 512 VGGT-Omega).")
    gpu_memory_gb: float = Field(16.0, gt=0, description="Memory budget for one window; the window size is the most frames whose published peak memory fits it (README: figures and sources).")
    window_frames: int | None = Field(None, ge=2, description="Frames per window; None: chosen from gpu_memory_gb.")
    window_overlap: int = Field(8, ge=1, description="Frames shared by consecutive windows; each window is aligned to the previous by a Sim(3) on them.")
    confidence_percentile: float = Field(10.0, ge=0, lt=100, description="Also drop each window's least confident pixels, this percentage (the absolute floor is geometry.min_confidence).")
    use_capture_poses: bool = Field(True, description="When the capture has poses: pass them to backends that take them and align the prediction to them by Sim(3). False for honest RGB-only evaluation.")
    use_capture_intrinsics: bool = Field(True, description="When the capture has intrinsics, pass them to backends that take them (MapAnything).")
    camera_height_m: float | None = Field(1.5, gt=0, description="Non-metric predictions, and the depth of non-metric RGB-D bundles (backend rgbd), are scaled so the median camera height above the floor is this (hand-held / head-mounted); keeps metre thresholds of later stages meaningful. Still reported non-metric. None: keep the model's / the bundle's scale.")
    skip_with_depth: bool = Field(True, description="Captures with depth, intrinsics and poses skip the model (method.md §1).")


class GeometryConfig(_Conf):
    """Stage 1: per-capture geometry (``prose.stages.geometry``)."""

    backend: Literal["rgbd", "vggt", "vggt_omega", "mapanything"] = Field("rgbd", description="'rgbd' back-projects the capture's own depth; 'vggt' (VGGT-1B), 'vggt_omega', 'mapanything' run a geometry model on RGB-only captures (GPU workers, prose[gpu] + the model package).")
    down_voxel_m: float = Field(0.02, gt=0, description="Voxel size of the downsampled cloud every later stage works on.")
    min_depth_m: float = Field(0.1, ge=0, description="Depth below this is invalid (sensor near limit).")
    max_depth_m: float = Field(4.0, gt=0, description="Depth beyond this is not used: RGB-D error grows with the square of range, and far walls add noise, not objects.")
    gravity: Literal["auto", "bundle", "estimate"] = Field("auto", description="'auto' uses the bundle's gravity when present, else estimates it (method.md §1).")
    plane_distance_m: float = Field(0.03, gt=0, description="Inlier distance of the support-plane search used to estimate gravity.")
    min_confidence: float = Field(0.0, ge=0, description="Model backends: drop points whose confidence is below this.")
    model: GeometryModelConfig = GeometryModelConfig()


class Sam3SegmentationConfig(_Conf):
    """Segmentation backend ``sam3`` (``prose.models.sam3``): text-prompted video segmentation with
    SAM 3 through Hugging Face transformers, run on windows of consecutive frames."""

    model: str = Field("facebook/sam3", description="Checkpoint: a local directory (config.json, weights, processor files) or a Hugging Face hub id; with HF_HUB_OFFLINE=1 a hub id must already be in the local cache.")
    cache_dir: str | None = Field(None, description="Hugging Face cache directory for a hub id (None: the default, HF_HUB_CACHE / HF_HOME).")
    device: str = Field("cuda", pattern=r"^(cpu|cuda(:\d+)?)$", description="Torch device: 'cuda', 'cuda:N', or 'cpu' (tests and debugging only; very slow).")
    dtype: Literal["bfloat16", "float16", "float32"] = Field("bfloat16", description="Weights and session dtype.")
    score_threshold: float = Field(0.5, ge=0, le=1, description="Detections scoring below this are dropped (SAM 3 score_threshold_detection).")
    new_object_threshold: float = Field(0.7, ge=0, le=1, description="A detection must score at least this to start a new track (SAM 3 new_det_thresh).")
    mask_threshold: float = Field(0.5, gt=0, lt=1, description="A pixel belongs to a mask when its mask probability exceeds this (0.5 = the library's logit > 0).")
    max_objects: int | None = Field(None, ge=1, description="Most objects tracked at once in a window, over all prompts (SAM 3 max_num_objects; None: the library default, no practical limit). The API has no per-prompt cap.")
    window_frames: int = Field(64, ge=2, description="Frames per SAM 3 video session; longer captures run in several windows (memory grows with frames x objects).")
    window_overlap: int = Field(8, ge=1, description="Frames shared by consecutive windows; instance ids are carried across windows by mask IoU on these frames.")
    link_iou: float = Field(0.5, gt=0, le=1, description="An instance of a window takes the id of an instance of the previous window with the same prompt when their masks over the shared frames reach this IoU (one-to-one, best IoU first).")

    @model_validator(mode="after")
    def _overlap_below_window(self) -> "Sam3SegmentationConfig":
        if self.window_overlap >= self.window_frames:
            raise ValueError(f"window_overlap ({self.window_overlap}) must be smaller than window_frames ({self.window_frames})")
        return self


class SegmentationConfig(_Conf):
    """Stage 3: instance segmentation (``prose.stages.segmentation``)."""

    backend: Literal["geometric", "provided", "sam3"] = Field("geometric", description="'geometric' needs no weights (planes out, connected components); 'provided' uses masks shipped with the capture; 'sam3' prompts SAM 3 with the listed object names (GPU worker, see the sam3 section).")
    sam3: Sam3SegmentationConfig = Field(Sam3SegmentationConfig(), description="Settings of the 'sam3' backend.")
    plane_distance_m: float = Field(0.03, gt=0, description="Inlier distance of structural plane RANSAC.")
    plane_iterations: int = Field(500, gt=0, description="RANSAC iterations per plane (seeded, vectorised).")
    max_planes: int = Field(12, ge=0, description="Most structural planes removed.")
    min_plane_area_m2: float = Field(1.0, gt=0, description="A plane must cover at least this area to count as room structure.")
    boundary_tolerance_m: float = Field(0.1, gt=0, description="Points further than this behind a plane are 'beyond' it; points closer than this in front of a boundary plane are structure.")
    boundary_outlier_frac: float = Field(0.01, ge=0, le=1, description="A plane is room structure (floor, wall, ceiling) when at most this share of the cloud lies beyond it.")
    cluster_voxel_m: float = Field(0.04, gt=0, description="Grid size of the connected-component split of the non-structural points.")
    min_cell_points: int = Field(2, ge=1, description="A grid cell joins a component only with at least this many downsampled points (filters range noise).")
    min_instance_points: int = Field(40, ge=1, description="Components with fewer downsampled points are discarded as clutter.")
    seed: int = 42


class FusionConfig(_Conf):
    """Stage 4: per-instance fusion and scene graph (``prose.stages.fusion``), method.md §4."""

    vote_voxel_m: float = Field(0.05, gt=0, description="Voxel of the majority vote and of the containment test.")
    absorb_ratio: float = Field(0.5, gt=0, le=1, description="Merge an instance into another when at least this share of its points was relabelled to it.")
    containment: float = Field(0.6, gt=0, le=1, description="Near-duplicate merge: |Va∩Vb| / min(|Va|,|Vb|) at least this.")
    chamfer_m: float = Field(0.03, gt=0, description="Near-duplicate merge: min of the two mean NN distances at most this.")
    min_node_points: int = Field(20, ge=1, description="Fused instances with fewer points are dropped from the graph.")
    knn: int = Field(5, ge=1, description="Edges: each node to its k nearest neighbours ...")
    edge_radius_m: float = Field(1.0, gt=0, description="... within this centroid distance.")


class SimulatorConfig(_Conf):
    """Error model of the simulated VLM (``prose.eval.vlm_sim``; the module docstring states it).
    Defaults calibrated on synthetic seeds 7000-7009 (provided masks) (README, "VLM correspondence")."""

    seed: int = Field(0, description="Seed of every simulated answer (each answer is a function of the seed and the query only).")
    hard_rate: float = Field(0.25, ge=0, le=1, description="Share of true pairs that are 'hard' (seen from too different a side, say): never returned by any query; drawn once per pair, so asking again does not help.")
    miss_rate: float = Field(0.25, ge=0, le=1, description="Bin queries: chance that a true pair that is not hard, shown in an uncrowded query, is not returned (drawn per query).")
    hallucination_rate: float = Field(0.25, ge=0, le=1, description="Bin queries: chance of returning a wrong pair of two identical-looking nodes at the same height (scaled down by dissimilarity, up by height difference and crowding).")
    similarity_colour: float = Field(0.2, gt=0, description="Mean-RGB distance (0-1 units) at which colour similarity falls to exp(-1).")
    similarity_size: float = Field(0.35, gt=0, description="Mean |log ratio| of sorted OBB extents at which size similarity falls to exp(-1).")
    similarity_power: float = Field(1.0, gt=0, description="Hallucination chance scales with similarity to this power (only near-twins are confused).")
    height_growth: float = Field(1.0, ge=0, description="Hallucination chance is multiplied by 1 + this * (1 - exp(-|dh| / height_scale_m)) for two nodes |dh| apart in height: look-alikes at other heights are confused more (the confusions height bins keep out of a query).")
    height_scale_m: float = Field(0.4, gt=0, description="Height difference over which the height term of the hallucination chance rises to 1 - exp(-1) of its growth.")
    crowd_free: int = Field(10, ge=1, description="Objects a bin query can show before crowding degrades it.")
    crowd_miss: float = Field(0.04, ge=0, description="Per object beyond crowd_free, the detection chance is multiplied by exp(-this).")
    crowd_hallucination: float = Field(0.08, ge=0, description="Per object beyond crowd_free, the hallucination chance grows by this fraction.")
    context_only_miss: float = Field(0.3, ge=0, le=1, description="Extra miss chance when a query shows only the context frames (no crops).")
    same_yes_true: float = Field(0.97, ge=0, le=1, description="'same?' on a truly same pair: chance of yes.")
    same_yes_false: float = Field(0.6, ge=0, le=1, description="'same?' on a wrong pair of identical-looking nodes: chance of yes (the yes-bias; scaled by similarity).")
    same_yes_floor: float = Field(0.1, ge=0, le=1, description="'same?' on a wrong pair: the least chance of yes, however dissimilar.")
    different_no_true: float = Field(0.95, ge=0, le=1, description="'different?' on a truly same pair: chance of no.")
    different_no_false: float = Field(0.4, ge=0, le=1, description="'different?' on a wrong pair of identical-looking nodes: chance of no (scaled by similarity); drawn independently of 'same?'.")
    unparseable_rate: float = Field(0.02, ge=0, le=1, description="Chance that an answer is text no parser can read (exercises fail-closed handling).")
    min_overlap: float = Field(0.5, gt=0, le=1, description="A node is ground-truth object g when at least this share of its fused pixels carry g in the capture's GT masks.")
    latency_s: float = Field(0.0, ge=0, description="Simulated seconds per answer (speed benchmarks).")


class MatcherConfig(_Conf):
    """Stage 5: cross-capture correspondence (``prose.stages.correspondence``; the VLM matcher: ``prose.stages.correspondence.vlm_matcher``)."""

    backend: Literal["appearance", "vlm", "simulated"] = Field("appearance", description="'appearance' is the CPU stand-in for the VLM; 'vlm' asks the VLM server of the vlm section (method.md §5); 'simulated' asks the same queries to a ground-truth simulator (synthetic captures with GT masks).")
    bins: int = Field(5, ge=1, description="K: equal-count height quantile bins over both graphs' pooled node heights.")
    bin_alpha: float = Field(0.2, ge=0, description="Each bin edge is widened by this times the smaller of the two widths meeting there.")
    use_bins: bool = Field(True, description="False: one query with every node (ablation 'without bins').")
    verify: Literal["both", "same", "none"] = Field("both", description="'both': 'same?' then the negated 'different?' (method.md); 'same': the 'same?' check only; 'none': keep every candidate (ablations).")
    cross_bin: bool = Field(True, description="Ask one catch-all query for nodes unmatched by every bin query.")
    cross_bin_max_nodes: int = Field(12, ge=1, description="Most nodes per capture in the cross-bin query, the largest (most fused points) first.")
    views: Literal["crops+context", "context"] = Field("crops+context", description="Images of a bin query: REF/SRC crop grids plus the context frames, or the context frames only (ablation).")
    image_pixels: int = Field(1024 * 1024, ge=4096, description="Pixel budget of every rendered image (grids, context, pairs).")
    crop_px: int = Field(256, ge=32, description="Largest side of one crop cell; grids shrink cells to stay within image_pixels.")
    crop_padding: float = Field(0.25, ge=0, description="A crop is the node's mask box widened by this fraction on each side (context around the object).")
    simulator: SimulatorConfig = SimulatorConfig()
    w_color: float = Field(0.45, ge=0, description="Weight of colour similarity in the appearance score.")
    w_shape: float = Field(0.35, ge=0, description="Weight of OBB-extent similarity.")
    w_height: float = Field(0.20, ge=0, description="Weight of height-above-floor similarity.")
    height_scale_m: float = Field(0.25, gt=0, description="Height difference at which height similarity falls to exp(-1).")
    min_score: float = Field(0.55, ge=0, le=1, description="Assigned pairs below this score are not reported.")
    consistency_tol_m: float = Field(0.15, gt=0, description="Pairwise centroid distances must agree within this (plus the relative term).")
    consistency_rel: float = Field(0.1, ge=0, description="Relative part of the pairwise-distance tolerance.")
    scale_range: tuple[float, float] = Field((0.2, 5.0), description="Non-metric pairs: the relative scales (reference units per source unit) the appearance matcher searches (prose.stages.correspondence.appearance.search_scale).")
    scale_step: float = Field(0.04, gt=0, le=1, description="Step of that search, in log scale (0.04: about 4 %).")

    @model_validator(mode="after")
    def _scale_range_ordered(self) -> "MatcherConfig":
        lo, hi = self.scale_range
        if not 0 < lo < hi:
            raise ValueError(f"scale_range must be (low, high) with 0 < low < high, got {self.scale_range}")
        return self


class RegistrationConfig(_Conf):
    """Stage 6: registration (``prose.stages.registration.register``), method.md §6.

    The local descriptor is FPFH (``prose.stages.registration.descriptors``). Fields whose
    default departs from §6 say "project choice" and why; the ``method-registration`` preset
    sets each of them back to §6, except the point caps (speed; §6 fixes no number)."""

    estimate_scale: Literal["auto", "always", "never"] = Field("auto", description="Sim(3): 'auto' estimates the relative scale when either capture is non-metric (method.md §1), 'always' on every pair, 'never' keeps scale 1.")
    ransac_confidence: float = Field(0.999, gt=0, le=1, description="RANSAC stops once this confidence of having drawn an all-inlier sample is reached (adaptive bound from the best inlier ratio); 1 = always run ransac_iterations (method.md §6: 10 000 fixed). Project choice 0.999, for speed: on bench pair 1005 the result was the same with and without it (README, \"RANSAC, determinism\").")
    score_max_points: int = Field(4000, ge=100, description="Voting uses at most this many points of each voted cloud (evenly strided after the score_voxel_m downsampling). Project choice (method.md §6 scores the whole source cloud): bounds the cost of scoring many hypotheses; not measured against the whole cloud.")
    descriptor_voxel_m: float = Field(0.025, gt=0, description="Instance points are downsampled to this before FPFH.")
    descriptor_max_points: int = Field(3000, ge=3, description="Descriptors run on at most this many points per instance: for a pair with a larger instance the descriptor voxel (and the FPFH radii with it) grows by 1.25x steps, for both instances alike, until both fit. Project choice (method.md §6 sets no cap), for speed: large instances like sofas otherwise dominate the time; its effect on accuracy is not measured alone.")
    ransac_iterations: int = Field(10_000, gt=0, description="RANSAC iterations per hypothesis.")
    inlier_threshold_m: float = Field(0.03, gt=0, description="RANSAC inlier distance.")
    seed: int = Field(42, description="RANSAC seed (fixed: results are reproducible).")
    vote_on: Literal["objects+cloud", "objects", "cloud"] = Field("objects+cloud", description="What votes between hypotheses: 'cloud' = inlier ratio of the whole source cloud (method.md §6), 'objects' = of the source's object points against the reference's, 'objects+cloud' = the geometric mean of both. Project choice 'objects+cloud': the whole-cloud vote is fooled by a symmetric room (RR 90 % against 100 % on bench seeds 1000-1009: pair 1002 took a 178° turn; README).")
    score_voxel_m: float = Field(0.05, gt=0, description="The voting points are downsampled to this.")
    score_distance_m: float = Field(0.05, gt=0, description="A source point is an inlier of a hypothesis when it lands this close to the reference cloud.")
    min_score: float = Field(0.1, ge=0, le=1, description="Hypotheses scoring below this (on the vote_on score) are not usable; the full-cloud fallback runs, and the result is invalid when it scores below this too. method.md §6 says only 'all scores tiny' (no number); 0.1 is the project's.")
    min_margin: float | None = Field(1.1, ge=1, description="The winner must score this many times more than any hypothesis that is a different answer (≥ 10° or ≥ 1 m apart), else the result is invalid as ambiguous. None: no such refusal (method.md §6). Project choice 1.1: a scene that cannot tell two answers apart gets a refusal, not a coin flip (README: seed 1002 at 0.75x is refused, not wrong); not measured on RR.")
    min_instance_points: int = Field(30, ge=3, description="Pairs whose instances have fewer points make no hypothesis.")
    fallback_voxel_m: float = Field(0.05, gt=0, description="Voxel of the full-cloud FPFH fallback.")
    fallback_below_score: float = Field(0.3, ge=0, le=1, description="The full-cloud fallback also competes when the best pair hypothesis scores below this; 0 = only when no hypothesis is usable (method.md §6). Project choice 0.3: every matched pair may be wrong (tests: all pairs wrong, the fallback wins); not measured on the bench.")
    refine: bool = Field(True, description="Refit the winner on the correspondences of every pair it explains, kept only when the score does not drop (when icp is off; ICP supersedes it). Project choice (method.md §6 has no refinement); not measured on the bench.")
    gravity_hypotheses: bool = Field(True, description="Also make gravity-constrained hypotheses per pair (yaw sweep + 4-DOF ICP under both captures' up axes); False is method.md §6 (FPFH only). Project choice: they align instances seen from opposite sides, where FPFH correspondences are mostly wrong; their effect on RR is not measured alone (README).")
    gravity_candidates: int = Field(3, ge=1, description="Gravity hypotheses kept per pair: the best yaws at least 30° apart (symmetric objects fit at several).")
    early_exit_score: float | None = Field(0.8, gt=0, le=1, description="Stop making pair hypotheses once one scores at least this and aligns a majority of the matched pairs, and at least early_exit_support of them (centroids within support_distance_m); the remaining pairs are listed as skipped. None: every pair makes its hypotheses (method.md §6). Project choice 0.8, for speed: bench-registration's case ran no FPFH at all and the hard-case tests never exit (README, \"Registration speed\").")
    early_exit_support: int = Field(5, ge=1, description="Fewest matched pairs a hypothesis must align for the early exit (besides a majority of all pairs).")
    icp: bool = Field(True, description="Whole-cloud point-to-plane ICP: a coarse pass from the best hypotheses before voting, a fine pass on the winner (each kept only when the inlier ratio does not drop). Project choice (method.md §6 has none): without it RR fell from 100 % to 80 % on bench seeds 1000-1009 and the median errors grew about fourfold (README).")
    icp_candidates: int = Field(6, ge=1, description="How many of the best-scoring hypotheses get the coarse ICP pass.")
    icp_coarse_distances_m: tuple[float, ...] = Field((0.1, 0.05), description="Correspondence distances of the coarse pass.")
    icp_distances_m: tuple[float, ...] = Field((0.05, 0.025), description="Correspondence distances of the fine pass on the winner.")
    icp_iterations: int = Field(15, ge=1, description="ICP iterations per distance.")
    icp_max_points: int = Field(5000, ge=6, description="ICP uses at most this many source points (evenly strided).")
    icp_coarse_max_points: int = Field(2000, ge=6, description="The coarse pass (run from several hypotheses) uses at most this many of them.")
    icp_voxel_m: float = Field(0.05, gt=0, description="Both clouds are downsampled to this for ICP.")
    support_distance_m: float = Field(0.2, gt=0, description="A matched pair supports a hypothesis when its T maps the source centroid this close to the reference centroid (tie-break, refinement).")
    fallback_max_points: int = Field(20_000, ge=3, description="Full-cloud fallback: FPFH is matched at no more than this many points per cloud (a seeded random subset). Project choice (method.md §6 sets no cap): bounds the 33-D nearest-neighbour search on large clouds.")
    fallback_threshold_factor: float = Field(1.5, gt=0, description="RANSAC inlier distance of the full-cloud fallback, in units of fallback_voxel_m.")


class VLMConfig(_Conf):
    """The VLM server used by listing and correspondence (``prose.models.vlm``): any OpenAI-compatible
    ``/v1/chat/completions`` endpoint. The API key is read from the environment variable named
    by ``api_key_env`` and never stored or logged."""

    base_url: str = Field("http://127.0.0.1:8000/v1", description="Server base URL, up to and including /v1.")
    model: str = Field("Qwen/Qwen3-VL-8B-Instruct", description="Model name sent in every request.")
    api_key_env: str = Field("PROSE_VLM_API_KEY", description="Environment variable holding the API key (unset: no Authorization header).")
    connect_timeout_s: float = Field(5.0, gt=0, description="TCP connect timeout per attempt.")
    timeout_s: float = Field(120.0, gt=0, description="Whole-request timeout per attempt.")
    max_concurrency: int = Field(256, ge=1, description="Most requests in flight at once (per client); the rest wait in the client. 256 is vLLM's default batch (max_num_seqs), so a vLLM server runs every request it is sent at once; with n candidate pairs beyond the cap, verification takes about ceil(n / this) latencies per question. Lower it for a server that rate-limits (429s are retried, honouring Retry-After).")
    max_retries: int = Field(4, ge=0, description="Retries after the first attempt, on connect errors, timeouts, 429 and 5xx.")
    backoff_s: float = Field(0.5, ge=0, description="First retry delay; doubles each retry, with full jitter, capped by backoff_max_s.")
    backoff_max_s: float = Field(20.0, ge=0, description="Longest delay between retries (a server's Retry-After is honoured up to this).")
    image_long_side: int = Field(1024, ge=64, description="Images are shrunk so their long side is at most this many pixels before JPEG encoding.")
    jpeg_quality: int = Field(88, ge=30, le=100, description="JPEG quality of attached images.")
    max_images_per_request: int = Field(8, ge=1, description="Most images in one request (the server's limit); listing batches frames to fit.")
    structured_output: Literal["auto", "json_schema", "off"] = Field("auto", description="'json_schema' sends response_format with the query's schema; 'auto' does so and falls back to the plain-text path once the server rejects it; 'off' never sends it.")
    disable_thinking: bool = Field(True, description="Send chat_template_kwargs {enable_thinking: false} (Qwen3-style servers; method.md: non-thinking mode).")
    temperature: float = Field(0.0, ge=0, description="Sampling temperature (0: deterministic answers).")


#: What the listing never keeps (method.md §2: people, hands, pets and bare room structure);
#: matched against the normalised name and its head noun ("brick wall" is a wall).
STRUCTURAL_CLASSES = ("wall", "floor", "ceiling", "ground", "room", "corner", "person", "man", "woman", "child",
                      "hand", "arm", "finger", "leg", "foot", "pet", "dog", "cat", "shadow", "reflection")


class ListingConfig(_Conf):
    """Stage 2: object listing by a VLM (``prose.stages.listing``), method.md §2."""

    backend: Literal["off", "vlm"] = Field("off", description="'vlm' asks the vlm section's server for the object names of each capture; 'off' skips the stage (the geometric segmentation needs no names).")
    frames: int = Field(16, ge=1, description="Frames sent per capture, in total (evenly spaced over the capture).")
    prefer_sharp: bool = Field(True, description="Send the sharpest frame (variance of the Laplacian) of each evenly spaced window instead of the window's evenly spaced frame.")
    batch_size: int = Field(8, ge=1, description="Frames per request; the effective size is also bounded by vlm.max_images_per_request.")
    landmark_salience: bool = Field(True, description="Prompt addition 1: prefer medium-to-large scene-anchoring objects, still list small distinctive ones.")
    static_rigid: bool = Field(True, description="Prompt addition 2: skip people, hands, pets and bare structure.")
    hallucination_guard: bool = Field(True, description="Prompt addition 3: no speculative variants or padding; fewer confident items beat many marginal ones.")
    occlusion_recovery: bool = Field(True, description="Prompt addition 4: include objects seen briefly, partially, occluded or in poor light.")
    scene_prior: bool = Field(True, description="Prompt addition 5: decide the room type first, then include its typical objects that are visible.")
    max_objects: int = Field(20, ge=1, description="Most names kept (asked for in the prompt and enforced after merging the batches).")
    excluded_classes: tuple[str, ...] = Field(STRUCTURAL_CLASSES, description="Names removed from the list (singular, lower case), also as the head noun of a longer name.")
    reask_unusable: int = Field(1, ge=0, description="Times a batch whose answer cannot be used (no parseable list) is asked again; transport errors are the client's retries.")
    max_tokens: int = Field(512, ge=16, description="Answer length limit per request.")


class PipelineConfig(_Conf):
    """The whole chain; one section per stage."""

    capture: CaptureConfig = CaptureConfig()
    geometry: GeometryConfig = GeometryConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    fusion: FusionConfig = FusionConfig()
    matcher: MatcherConfig = MatcherConfig()
    registration: RegistrationConfig = RegistrationConfig()
    vlm: VLMConfig = VLMConfig()
    listing: ListingConfig = ListingConfig()


class ConfigError(ValueError):
    """A configuration file or override that cannot be used."""


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged onto ``base``, nested dicts key by key (``over`` wins); neither is modified."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


#: The foundation-model chain of method.md on a GPU worker with a VLM server: VGGT geometry
#: (skipped for captures that carry depth), VLM object listing, SAM 3 prompted by the listed
#: names, VLM correspondence (bins, Set-of-Marks, verification).
_FOUNDATION: dict[str, Any] = {"geometry": {"backend": "vggt"}, "listing": {"backend": "vlm"},
                               "segmentation": {"backend": "sam3"}, "matcher": {"backend": "vlm"}}

#: Registration as method.md §6 writes it: FPFH pair hypotheses (mutual NN, RANSAC with 10 000
#: fixed iterations, 3 cm, seed 42: no adaptive stopping, no early exit), each scored by the inlier ratio of
#: the whole source cloud, highest wins; no gravity hypotheses, no ICP, no refit of the winner,
#: no ambiguity refusal; the full-cloud fallback only when no hypothesis is usable (min_score
#: 0.08 rejects only "all scores tiny", for which §6 gives no number). Kept from the defaults,
#: where §6 fixes nothing: the voxels and distances, the descriptor / voting / fallback point
#: caps, the tie-break by supporting pairs, and Sim(3) for non-metric captures (method.md §1).
_METHOD_REGISTRATION: dict[str, Any] = {"registration": {
    "ransac_confidence": 1.0, "early_exit_score": None, "vote_on": "cloud", "gravity_hypotheses": False,
    "icp": False, "refine": False, "min_margin": None, "fallback_below_score": 0.0, "min_score": 0.08}}

#: Named partial configurations, merged onto the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "provided-masks": {"segmentation": {"backend": "provided"}},
    # RGB-only captures on a GPU worker (README, "GPU worker: RGB-only captures").
    "rgb-vggt": {"geometry": {"backend": "vggt"}},
    "rgb-mapanything": {"geometry": {"backend": "mapanything"}},
    "foundation": _FOUNDATION,
    # The VLM correspondence stage answered by the simulated VLM from ground truth (synthetic
    # bundles with masks/): measures the stage without a GPU.
    "simulated-vlm": {"matcher": {"backend": "simulated"}},
    "method-registration": _METHOD_REGISTRATION,
    # The paper's configuration where it differs from the defaults: the foundation chain with
    # registration as method.md §6 writes it. The descriptor stays FPFH (the only one here).
    "paper": deep_merge(_FOUNDATION, _METHOD_REGISTRATION),
}


def build_config(overrides: dict[str, Any] | None = None, preset: str | None = None) -> PipelineConfig:
    """Defaults, then ``preset``, then ``overrides``; raises :class:`ConfigError` with the bad field."""
    data: dict[str, Any] = {}
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; known: {', '.join(sorted(PRESETS))}")
        data = deep_merge(data, PRESETS[preset])
    return validate(PipelineConfig, deep_merge(data, overrides or {}), "configuration")


def validate(model: type[BaseModel], data: dict[str, Any], what: str):
    """``model.model_validate(data)``, with :class:`ConfigError` naming each bad field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '(top level)'}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"invalid {what}: {problems}") from None


def json_object(text: str | None, what: str) -> dict[str, Any]:
    """A JSON object given on the command line (``None`` / empty -> {}); ConfigError otherwise."""
    if not text:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{what}: not valid JSON ({exc.msg})") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{what}: must be a JSON object")
    return value


def with_overrides(conf: PipelineConfig, overrides: dict[str, Any]) -> PipelineConfig:
    """``conf`` with a partial configuration merged on (ConfigError naming a bad field)."""
    return validate(PipelineConfig, deep_merge(conf.model_dump(mode="json"), overrides), "configuration")


def load_config(path: str | Path | None, preset: str | None = None) -> PipelineConfig:
    """Read a JSON configuration file (a partial :class:`PipelineConfig`)."""
    if path is None:
        return build_config(None, preset)
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a JSON object")
    try:
        return build_config(data, preset)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
