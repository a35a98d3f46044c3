"""Typed configuration of every stage: the public names of the ``prose.config`` package.

Each stage has one pydantic model (one module per stage group here); :class:`PipelineConfig`
nests them, :data:`PRESETS` names partial configurations, :func:`build_config` /
:func:`load_config` build one (``prose.config.pipeline`` says how the defaults relate to
method.md); :mod:`prose.config.access` says who may set each field (a request or only the
deployment). Import from ``prose.config``; the modules of the package import each other directly.
"""

from prose.config.access import (
    CLIENT_PATHS,
    DEPLOYMENT_PATHS,
    check_client_options,
    check_request_bounds,
    field_paths,
)
from prose.config.base import ConfigError, ConfigModel, MalformedDocument, deep_merge, json_object, validate
from prose.config.capture import CaptureConfig
from prose.config.geometry import GeometryConfig, GeometryModelConfig
from prose.config.matcher import MatcherConfig, SimulatorConfig
from prose.config.pipeline import (
    PRESETS,
    PipelineConfig,
    build_config,
    compose_options,
    load_config,
    preset_options,
    with_overrides,
)
from prose.config.registration import RegistrationConfig
from prose.config.segmentation import FusionConfig, Sam3SegmentationConfig, SegmentationConfig
from prose.config.vlm import STRUCTURAL_CLASSES, ListingConfig, VLMConfig

__all__ = [
    "CLIENT_PATHS",
    "DEPLOYMENT_PATHS",
    "CaptureConfig",
    "ConfigError",
    "ConfigModel",
    "FusionConfig",
    "GeometryConfig",
    "GeometryModelConfig",
    "ListingConfig",
    "MalformedDocument",
    "MatcherConfig",
    "PRESETS",
    "PipelineConfig",
    "RegistrationConfig",
    "STRUCTURAL_CLASSES",
    "Sam3SegmentationConfig",
    "SegmentationConfig",
    "SimulatorConfig",
    "VLMConfig",
    "build_config",
    "check_client_options",
    "check_request_bounds",
    "compose_options",
    "deep_merge",
    "field_paths",
    "json_object",
    "load_config",
    "preset_options",
    "validate",
    "with_overrides",
]
