"""Which models a configuration loads, and whether they can run here (no torch unless asked).

A :class:`ModelNeed` is one model a stage loads (a geometry model backend or SAM 3, with its
weights). ``prose register`` checks every need before any stage (:func:`check_models`); the
service splits the checks: admission only works out the needs of a submission, the workers check
them at start (advertising what they can run) and again in the stage, before loading.
"""

from __future__ import annotations

from dataclasses import dataclass

from prose.config import PipelineConfig
from prose.models import geometry_backends
from prose.models import sam3 as sam3_model
from prose.models.weights import check_weights


@dataclass(frozen=True)
class ModelNeed:
    """A model that a stage loads: what a worker of the stage's queue must have to run it."""

    stage: str  # geometry | segmentation
    backend: str  # vggt, vggt_omega, mapanything | sam3
    model: str  # weights: a hub id or a local path (geometry.model.weights, segmentation.sam3.model)

    def __str__(self) -> str:
        return f"{self.stage}.backend={self.backend} with weights {self.model}"


def _with_backend(conf: PipelineConfig, backend: str) -> PipelineConfig:
    return conf.model_copy(update={"geometry": conf.geometry.model_copy(update={"backend": backend})})


def _geometry_need(conf: PipelineConfig, backend: str) -> ModelNeed:
    return ModelNeed("geometry", backend, geometry_backends.weights_for(_with_backend(conf, backend).geometry))


def model_needs(conf: PipelineConfig, has_depth: bool) -> list[ModelNeed]:
    """The models the stages load for one capture: none for the CPU backends, none for geometry
    of a capture with depth when ``geometry.model.skip_with_depth``."""
    out = []
    if conf.geometry.backend != "rgbd" and not (has_depth and conf.geometry.model.skip_with_depth):
        out.append(_geometry_need(conf, conf.geometry.backend))
    if conf.segmentation.backend == "sam3":
        out.append(ModelNeed("segmentation", "sam3", conf.segmentation.sam3.model))
    return out


def model_candidates(conf: PipelineConfig) -> list[ModelNeed]:
    """Every model this configuration's model sections can load (each geometry model backend, and
    SAM 3): what a service worker checks at start, to advertise what it can run."""
    geometry = [_geometry_need(conf, b) for b in geometry_backends.SPECS]
    return [*geometry, ModelNeed("segmentation", "sam3", conf.segmentation.sam3.model)]


def check_model(conf: PipelineConfig, need: ModelNeed, weights_only: bool = False) -> None:
    """Whether ``need`` can run here (ConfigError naming the setting): its weights present without
    downloading (``weights_only``: nothing else, no torch import), else also the device, the
    model packages and the model settings."""
    if need.stage == "geometry":
        gconf = _with_backend(conf, need.backend).geometry
        if weights_only:
            check_weights(need.model, gconf.model.allow_download)
        else:
            geometry_backends.check_backend(gconf)
    elif weights_only:
        sam3_model.resolve_weights(conf.segmentation.sam3, cached_only=True)
    else:
        sam3_model.check(conf.segmentation.sam3)


def check_models(conf: PipelineConfig, has_depth: bool, stage: str | None = None) -> None:
    """The model checks of one capture's stages (only ``stage``'s, when given), where the models
    load: ``prose register`` before any stage, a service worker in the stage, before loading."""
    for need in model_needs(conf, has_depth):
        if stage is None or need.stage == stage:
            check_model(conf, need)
