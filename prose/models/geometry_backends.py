"""The geometry model backends (method.md §1) by name: their specs, the start-up check, the
adapter around a network and the released network, loaded once per process (torch and the model
packages only then, inside the adapters' ``load_network``: :mod:`prose.models.vggt`,
:mod:`prose.models.mapanything`, :mod:`prose.models.da3`)."""

from __future__ import annotations

import importlib.util
from functools import lru_cache

from prose.config import ConfigError, GeometryConfig, GeometryModelConfig
from prose.models import da3, mapanything, vggt
from prose.models.base import ModelSpec, torch_device
from prose.models.da3 import DA3, DA3Adapter
from prose.models.mapanything import MAPANYTHING, MapAnythingAdapter
from prose.models.reconstruction import window_size
from prose.models.vggt import VGGT_1B, VGGT_OMEGA, VGGTAdapter
from prose.models.weights import check_weights

SPECS: dict[str, ModelSpec] = {s.backend: s for s in (VGGT_1B, VGGT_OMEGA, MAPANYTHING, DA3)}


def spec_for(backend: str) -> ModelSpec:
    if backend not in SPECS:
        raise ConfigError(f"geometry.backend = {backend!r} is not a model backend; known: {', '.join(SPECS)}")
    return SPECS[backend]


def weights_for(conf: GeometryConfig) -> str:
    return conf.model.weights or spec_for(conf.backend).default_weights


def check_backend(conf: GeometryConfig) -> None:
    """Everything a model backend needs, checked before any stage runs (ConfigError naming
    the setting): weights present offline, the device, the model package, a feasible window."""
    spec = spec_for(conf.backend)
    size = conf.model.input_size or spec.input_size
    if size % spec.patch:
        raise ConfigError(
            f"geometry.model.input_size = {size} must be a multiple of {conf.backend}'s patch size {spec.patch}"
        )
    window_size(spec, conf.model)
    check_weights(weights_for(conf), conf.model.allow_download)
    torch_device(conf.model.device)
    if importlib.util.find_spec(spec.package) is None:
        raise ConfigError(
            f"geometry.backend = {conf.backend!r} needs the {spec.package!r} package, which is not "
            f"installed: {spec.install} (the GPU worker image has it)"
        )


def make_adapter(backend: str, network, mconf: GeometryModelConfig):
    """The adapter of ``backend`` around a numpy ``network`` (the released model or a double)."""
    spec = spec_for(backend)
    if spec is MAPANYTHING:
        return MapAnythingAdapter(network, mconf.resize_mode, mconf.input_size)
    if spec is DA3:
        return DA3Adapter(network, mconf.resize_mode, mconf.input_size)
    return VGGTAdapter(network, spec, mconf.resize_mode, mconf.input_size)


def load_network(conf: GeometryConfig):
    """The released network of the configured backend, loaded once per process and setting
    (a pair's two captures share it)."""
    return _cached_network(
        conf.backend, weights_for(conf), conf.model.device, conf.model.precision, conf.model.allow_download
    )


@lru_cache(maxsize=1)
def _cached_network(backend: str, weights: str, device: str, precision: str, allow_download: bool):
    ref = check_weights(weights, allow_download)
    if backend == "mapanything":
        return mapanything.load_network(ref, device, precision, allow_download)
    if backend == "da3":
        return da3.load_network(ref, device, precision, allow_download)
    return vggt.load_network(spec_for(backend), ref, device, precision, allow_download)
