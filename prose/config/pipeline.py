"""Typed configuration of every stage.

Each stage has one pydantic model; :class:`PipelineConfig` nests them. Unknown keys are
rejected (a typo in an option must not silently fall back to a default). Presets are named
partial overrides merged onto the defaults (see :data:`PRESETS`).

The defaults take the numbers of ``shared/docs/method.md`` where it gives them (fusion voxels
and thresholds, RANSAC iterations, inlier distance and seed, ...), but they are not method.md
throughout: the backends default to the CPU stand-ins (the paper's models are the
``foundation`` preset), and registration departs from method.md §6 in several settings, each
marked "project choice" in its field's description (docs/pipeline.md, "Defaults against method.md §6": default vs §6 vs
why). The ``method-registration`` preset is §6 as written; ``paper`` is the paper's chain (VGGT-1B
geometry) with it; ``foundation`` is the project's foundation-model chain (DA3 geometry).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prose.config.base import ConfigError, ConfigModel, deep_merge, validate
from prose.config.capture import CaptureConfig
from prose.config.changes import ChangesConfig
from prose.config.geometry import GeometryConfig
from prose.config.matcher import MatcherConfig
from prose.config.registration import RegistrationConfig
from prose.config.segmentation import FusionConfig, SegmentationConfig
from prose.config.vlm import ListingConfig, VLMConfig


class PipelineConfig(ConfigModel):
    """The whole chain; one section per stage."""

    capture: CaptureConfig = CaptureConfig()
    geometry: GeometryConfig = GeometryConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    fusion: FusionConfig = FusionConfig()
    matcher: MatcherConfig = MatcherConfig()
    registration: RegistrationConfig = RegistrationConfig()
    vlm: VLMConfig = VLMConfig()
    listing: ListingConfig = ListingConfig()
    changes: ChangesConfig = ChangesConfig()


#: The foundation-model stages of method.md after geometry, on a GPU worker with a VLM server: VLM
#: object listing, SAM 3 prompted by the listed names, VLM correspondence (bins, Set-of-Marks,
#: verification).
_FOUNDATION_STAGES: dict[str, Any] = {
    "listing": {"backend": "vlm"},
    "segmentation": {"backend": "sam3"},
    "matcher": {"backend": "vlm"},
}

#: The project's foundation chain: geometry by Depth Anything 3 (DA3-Base), a VGGT-family
#: multi-view model (method.md §1 names VGGT, VGGT-Omega and MapAnything) chosen for deployment:
#: its weights are Apache-2.0 where VGGT-1B's are non-commercial, and it installs from PyPI where
#: VGGT installs from git. Its authors report better multi-view depth and pose than VGGT (not
#: measured here: no weights can be downloaded on the development machines). Skipped for
#: captures that carry depth.
_FOUNDATION: dict[str, Any] = deep_merge(_FOUNDATION_STAGES, {"geometry": {"backend": "da3"}})


#: Registration as method.md §6 writes it: FPFH pair hypotheses (mutual NN, RANSAC with 10 000
#: fixed iterations, 3 cm, seed 42: no adaptive stopping, no early exit, no FPFH skipped), each
#: scored by the inlier ratio of the whole source cloud, highest wins; no gravity hypotheses, no
#: ICP, no refit of the winner, no ambiguity refusal; the full-cloud fallback only when no
#: hypothesis is usable (min_score 0.08 rejects only "all scores tiny", for which §6 gives no
#: number). Kept from the defaults, where §6 fixes nothing: the voxels and distances, the
#: descriptor / voting / fallback point caps, the tie-break by supporting pairs, and Sim(3) for
#: non-metric captures (method.md §1).
_METHOD_REGISTRATION: dict[str, Any] = {
    "registration": {
        "ransac_confidence": 1.0,
        "early_exit_score": None,
        "fpfh_skip_support": None,
        "vote_on": "cloud",
        "gravity_hypotheses": False,
        "icp": False,
        "refine": False,
        "min_margin": None,
        "fallback_below_score": 0.0,
        "min_score": 0.08,
    }
}


#: Named partial configurations, merged onto the defaults.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu": {},
    "provided-masks": {"segmentation": {"backend": "provided"}},
    # RGB-only captures on a GPU worker (docs/models.md, "GPU worker: RGB-only captures").
    "rgb-vggt": {"geometry": {"backend": "vggt"}},
    "rgb-mapanything": {"geometry": {"backend": "mapanything"}},
    "foundation": _FOUNDATION,
    # The VLM correspondence stage answered by the simulated VLM from ground truth (synthetic
    # bundles with masks/): measures the stage without a GPU.
    "simulated-vlm": {"matcher": {"backend": "simulated"}},
    "method-registration": _METHOD_REGISTRATION,
    # The paper's configuration where it differs from the defaults: VGGT-1B geometry, the
    # foundation stages, and registration as method.md §6 writes it. The descriptor stays FPFH
    # (the only one here).
    "paper": deep_merge(deep_merge(_FOUNDATION_STAGES, {"geometry": {"backend": "vggt"}}), _METHOD_REGISTRATION),
}


def preset_options(name: Any) -> dict[str, Any]:
    """The partial configuration of preset ``name`` (None: {}); ConfigError for an unknown one."""
    if name is None:
        return {}
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]


def compose_options(deployment: dict[str, Any], request: dict[str, Any]) -> dict[str, Any]:
    """The options of a service job: the deployment's (``PROSE_DEFAULT_OPTIONS``), then the
    request's, each on top of its own ``preset`` (a request's preset replaces the deployment's:
    ``{"preset": "cpu"}`` means the defaults even where the deployment runs ``foundation``).
    The result names no preset; ConfigError for an unknown one."""
    deployment, request = dict(deployment), dict(request)
    deployment_preset, request_preset = deployment.pop("preset", None), request.pop("preset", None)
    base = preset_options(deployment_preset) if request_preset is None else {}
    return deep_merge(deep_merge(base, deployment), deep_merge(preset_options(request_preset), request))


def build_config(overrides: dict[str, Any] | None = None, preset: str | None = None) -> PipelineConfig:
    """Defaults, then ``preset``, then ``overrides``; raises :class:`ConfigError` with the bad field."""
    return validate(PipelineConfig, deep_merge(preset_options(preset), overrides or {}), "configuration")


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
