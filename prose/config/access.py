"""Who may set each configuration field: the trust boundary of the service (docs/security.md, "Security model").

A request's ``options`` say *what* to compute: stage parameters (:data:`CLIENT`). Where the
server connects, which credentials, weights and devices it uses, and how much one request may
spend (:data:`DEPLOYMENT`) come only from the deployment (``PROSE_DEFAULT_OPTIONS``,
``PROSE_VLM_ENDPOINTS``): a request that sets one is refused, naming the field
(:func:`check_client_options`), and so is one that asks a stage for more work than
:data:`CLIENT_RANGES` allows (:func:`check_request_bounds`). ``prose register`` runs on the
caller's own machine and may set everything.

Every field of :class:`~prose.config.PipelineConfig` is in exactly one of the two tables
(tests/test_config.py walks the model), so a new field must be classified here.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

from prose.config.base import ConfigError
from prose.config.pipeline import PipelineConfig

#: Section path -> the fields a request may set (stage parameters).
CLIENT: dict[str, tuple[str, ...]] = {
    "capture": (
        "sample_interval_s",
        "default_depth_unit_scale",
        "max_depth_m",
        "depth_resample",
        "min_depth_confidence",
    ),
    "geometry": (
        "backend",
        "down_voxel_m",
        "pixel_stride",
        "min_depth_m",
        "max_depth_m",
        "gravity",
        "plane_distance_m",
        "min_confidence",
        "noise_adaptive",
        "noise_reference_k",
        "noise_tolerance",
    ),
    "geometry.model": (
        "resize_mode",
        "confidence_percentile",
        "use_capture_poses",
        "use_capture_intrinsics",
        "camera_height_m",
        "skip_with_depth",
    ),
    "segmentation": (
        "backend",
        "plane_distance_m",
        "plane_iterations",
        "max_planes",
        "min_plane_area_m2",
        "boundary_tolerance_m",
        "boundary_outlier_frac",
        "cluster_voxel_m",
        "min_cell_points",
        "min_instance_points",
        "seed",
    ),
    "segmentation.sam3": ("score_threshold", "new_object_threshold", "mask_threshold", "window_overlap", "link_iou"),
    "fusion": ("vote_voxel_m", "absorb_ratio", "containment", "chamfer_m", "min_node_points", "knn", "edge_radius_m"),
    "matcher": (
        "backend",
        "bins",
        "bin_alpha",
        "use_bins",
        "verify",
        "cross_bin",
        "cross_bin_max_nodes",
        "views",
        "crop_px",
        "crop_padding",
        "w_color",
        "w_shape",
        "w_height",
        "height_scale_m",
        "min_score",
        "consistency_tol_m",
        "consistency_rel",
        "scale_range",
        "scale_step",
    ),
    "changes": (
        "enabled",
        "same_label",
        "overlay_m",
        "depth_tol_m",
        "depth_tol_rel",
        "min_observed",
        "min_free",
        "min_overlay",
        "min_points",
        "max_points",
        "part_gap_m",
        "repair_leftovers",
        "veto_observed",
        "min_margin",
        "removed_min_free",
    ),
    "matcher.simulator": (
        "seed",
        "hard_rate",
        "miss_rate",
        "hallucination_rate",
        "similarity_colour",
        "similarity_size",
        "similarity_power",
        "height_growth",
        "height_scale_m",
        "crowd_free",
        "crowd_miss",
        "crowd_hallucination",
        "context_only_miss",
        "same_yes_true",
        "same_yes_false",
        "same_yes_floor",
        "different_no_true",
        "different_no_false",
        "unparseable_rate",
        "min_overlap",
    ),
    "registration": (
        "estimate_scale",
        "ransac_confidence",
        "score_max_points",
        "descriptor_voxel_m",
        "descriptor_max_points",
        "ransac_iterations",
        "inlier_threshold_m",
        "seed",
        "vote_on",
        "score_voxel_m",
        "score_distance_m",
        "min_score",
        "min_margin",
        "appearance_decides",
        "colour_check",
        "colour_tolerance",
        "min_instance_points",
        "fallback_voxel_m",
        "fallback_below_score",
        "refine",
        "gravity_hypotheses",
        "gravity_candidates",
        "early_exit_score",
        "early_exit_support",
        "fpfh_skip_support",
        "icp",
        "icp_candidates",
        "icp_coarse_distances_m",
        "icp_distances_m",
        "icp_levelled",
        "level_max_tilt_deg",
        "icp_kernel_m",
        "noisy_icp_kernel_m",
        "icp_iterations",
        "icp_fine_iterations",
        "icp_max_points",
        "icp_coarse_max_points",
        "icp_voxel_m",
        "support_distance_m",
        "fallback_max_points",
        "fallback_threshold_factor",
    ),
    "vlm": ("endpoint", "jpeg_quality", "temperature"),
    "listing": (
        "backend",
        "frames",
        "prefer_sharp",
        "batch_size",
        "landmark_salience",
        "static_rigid",
        "hallucination_guard",
        "occlusion_recovery",
        "scene_prior",
        "max_objects",
        "excluded_classes",
        "reask_unusable",
        "excluded_body_parts",
    ),
}

#: Section path -> the fields only the deployment sets: endpoints, credentials and the names of
#: the variables holding them, model ids and caches, devices and dtypes, and every limit that
#: bounds what one request costs (sizes, counts, memory budgets, timeouts, retries, tokens).
DEPLOYMENT: dict[str, tuple[str, ...]] = {
    "capture": (
        "max_frames",
        "max_archive_bytes",
        "max_archive_entries",
        "max_listed_frames",
        "max_metadata_bytes",
        "max_image_pixels",
        "max_total_pixels",
        "max_duration_s",
        "video_long_side",
    ),
    "geometry.model": (
        "weights",
        "allow_download",
        "device",
        "precision",
        "input_size",
        "gpu_memory_gb",
        "window_frames",
        "window_overlap",
    ),
    "segmentation.sam3": ("model", "cache_dir", "device", "dtype", "max_objects", "window_frames"),
    "matcher": ("image_pixels",),
    "matcher.simulator": ("latency_s",),
    "vlm": (
        "base_url",
        "model",
        "api_key_env",
        "connect_timeout_s",
        "timeout_s",
        "max_concurrency",
        "max_retries",
        "backoff_s",
        "backoff_max_s",
        "image_long_side",
        "max_images_per_request",
        "structured_output",
        "disable_thinking",
        "length_retry_max_tokens",
    ),
    "listing": ("max_tokens",),
}

#: Dotted path -> the range a request may ask for, where a stage parameter multiplies what one
#: request costs (iterations, points, frames, VLM questions, search steps): the model's own
#: bounds are those of ``prose register`` on the caller's machine; a request to the service asks
#: for at most about ten times the default. For a sequence, each item. The deployment is not
#: bound by these (PROSE_DEFAULT_OPTIONS).
CLIENT_RANGES: dict[str, tuple[float, float]] = {
    # Voxels: the cost grows as a surface sampled at the voxel (1 / voxel^2) or, for the dense
    # grid of segmentation's connected components, a volume (1 / cell^3).
    "geometry.down_voxel_m": (0.005, 0.5),
    "geometry.pixel_stride": (1, 4),
    "segmentation.cluster_voxel_m": (0.02, 1.0),
    "fusion.vote_voxel_m": (0.01, 1.0),
    "registration.descriptor_voxel_m": (0.005, 1.0),
    "registration.score_voxel_m": (0.01, 1.0),
    "registration.fallback_voxel_m": (0.01, 1.0),
    "registration.icp_voxel_m": (0.01, 1.0),
    "segmentation.plane_iterations": (1, 10_000),
    "segmentation.max_planes": (0, 64),
    "fusion.knn": (1, 64),
    "matcher.bins": (1, 64),
    "matcher.cross_bin_max_nodes": (1, 256),
    "matcher.crop_px": (32, 1024),
    "matcher.scale_range": (0.01, 100),
    "matcher.scale_step": (0.005, 1),
    "registration.ransac_iterations": (1, 200_000),
    "registration.score_max_points": (100, 50_000),
    "registration.descriptor_max_points": (3, 50_000),
    "registration.gravity_candidates": (1, 16),
    "registration.icp_candidates": (1, 32),
    "registration.icp_iterations": (1, 200),
    "registration.icp_max_points": (6, 50_000),
    "registration.icp_coarse_max_points": (6, 50_000),
    "registration.fallback_max_points": (3, 200_000),
    "changes.max_points": (50, 20_000),
    "listing.frames": (1, 64),
    "listing.batch_size": (1, 64),
    "listing.max_objects": (1, 200),
    "listing.reask_unusable": (0, 3),
}

#: Dotted path -> the most items a request may list in a sequence parameter.
CLIENT_MAX_ITEMS: dict[str, int] = {
    "registration.icp_distances_m": 8,
    "registration.icp_coarse_distances_m": 8,
    "listing.excluded_classes": 256,
    "listing.excluded_body_parts": 64,
}

#: Top-level keys of ``options`` that are no configuration section (a named preset).
META_KEYS = ("preset",)


def _paths(table: dict[str, tuple[str, ...]]) -> frozenset[str]:
    return frozenset(f"{section}.{name}" for section, names in table.items() for name in names)


CLIENT_PATHS = _paths(CLIENT)
DEPLOYMENT_PATHS = _paths(DEPLOYMENT)


def _section(model: type[BaseModel], name: str) -> type[BaseModel] | None:
    """The model of field ``name`` when it is a nested section, else None."""
    annotation = model.model_fields[name].annotation
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def field_paths(model: type[BaseModel] = PipelineConfig, prefix: str = "") -> list[str]:
    """Dotted path of every field of ``model`` that is not itself a section, nested sections walked."""
    out: list[str] = []
    for name in model.model_fields:
        sub = _section(model, name)
        out += field_paths(sub, f"{prefix}{name}.") if sub is not None else [prefix + name]
    return out


def deployment_paths(options: dict[str, Any], model: type[BaseModel] = PipelineConfig, prefix: str = "") -> list[str]:
    """The dotted paths ``options`` sets that only the deployment may set (unknown keys are left
    to validation, which refuses them)."""
    out: list[str] = []
    for key, value in options.items():
        if not isinstance(key, str) or key not in model.model_fields:
            continue
        path, sub = prefix + key, _section(model, key)
        if path in DEPLOYMENT_PATHS:
            out.append(path)
        elif sub is not None and isinstance(value, dict):
            out += deployment_paths(value, sub, path + ".")
    return out


def _lookup(options: dict[str, Any], path: str) -> Any:
    """The value ``options`` gives at dotted ``path`` (None: not given, or not under sections)."""
    value: Any = options
    for key in path.split("."):
        if not isinstance(value, dict):
            return None
        value = value.get(key)
    return value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def beyond_request_bounds(options: dict[str, Any]) -> list[str]:
    """What ``options`` asks beyond :data:`CLIENT_RANGES` / :data:`CLIENT_MAX_ITEMS`, one phrase
    each (values of the wrong type are left to validation, which refuses them)."""
    out: list[str] = []
    for path, (low, high) in CLIENT_RANGES.items():
        value = _lookup(options, path)
        items = value if isinstance(value, list) else [value]
        bad = next((v for v in items if _is_number(v) and not low <= v <= high), None)
        if bad is not None:
            out.append(f"{path} = {bad!r} (a request may ask for {low:g} to {high:g})")
    for path, most in CLIENT_MAX_ITEMS.items():
        value = _lookup(options, path)
        if isinstance(value, list) and len(value) > most:
            out.append(f"{path} lists {len(value)} items (a request may list at most {most})")
    return out


def check_client_options(options: dict[str, Any]) -> None:
    """Refuse request options that set a deployment-only field (ConfigError naming each)."""
    found = deployment_paths({k: v for k, v in options.items() if k not in META_KEYS})
    if found:
        hint = " (choose a named endpoint with vlm.endpoint)" if any(p.startswith("vlm.") for p in found) else ""
        raise ConfigError(
            f"options set {', '.join(found)}: chosen by the deployment only (PROSE_DEFAULT_OPTIONS, "
            f'PROSE_VLM_ENDPOINTS), never by a request{hint}; remove them (docs/security.md, "Security model")'
        )


def check_request_bounds(options: dict[str, Any]) -> None:
    """Refuse request options that ask a stage for more work than a request may (ConfigError
    naming each); run after validation, so that a value the model itself refuses gets its message."""
    beyond = beyond_request_bounds(options)
    if beyond:
        raise ConfigError(
            f'options ask for {"; ".join(beyond)}: more than a request may (docs/security.md, "Security model")'
        )
