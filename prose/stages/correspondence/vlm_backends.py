"""Who answers the VLM matcher's queries, by ``matcher.backend`` name.

``vlm``, the OpenAI-compatible client of the ``vlm`` section (``prose.models.vlm``), is built in.
Every other name is an installed Python entry point of group :data:`GROUP`. prose declares its
own ``simulated`` backend there (pyproject.toml, ``simulated = "prose.eval.vlm_sim:matcher_backend"``),
so the runtime never imports the evaluation code, and another package adds a backend by
declaring one. A backend is a callable ``(matcher_conf, vlm_conf, reference, source) -> VLM``;
``reference`` / ``source`` are the two ``prose.stages.parsed.ParsedCapture``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from prose.config import ConfigError, MatcherConfig, VLMConfig
from prose.models.vlm import make_vlm
from prose.models.vlm_types import VLM

#: The entry-point group of the VLM matcher backends.
GROUP = "prose.vlm_backends"

Backend = Callable[[MatcherConfig, VLMConfig, Any, Any], VLM]


def server_backend(conf: MatcherConfig, vlm_conf: VLMConfig, reference, source) -> VLM:
    """Backend ``vlm``: the client of the ``vlm`` section's server (the captures are not needed)."""
    return make_vlm(vlm_conf)


BUILT_IN: dict[str, Backend] = {"vlm": server_backend}


def installed() -> list[EntryPoint]:
    """The :data:`GROUP` entry points of the installed distributions."""
    return list(entry_points(group=GROUP))


def entry_point(name: str, entries: Iterable[EntryPoint] | None = None) -> EntryPoint:
    """The entry point of backend ``name`` among ``entries`` (default: :func:`installed`);
    ConfigError naming the group and what is installed when there is none."""
    found = {ep.name: ep for ep in (installed() if entries is None else entries)}
    if name not in found:
        raise ConfigError(
            f"matcher.backend = {name!r}: no installed package declares this VLM backend in the Python "
            f"entry-point group {GROUP!r} (installed: {', '.join(sorted(found)) or 'none'}); install the package "
            "that provides it. prose declares 'simulated' itself: reinstall prose (pip install -e .) if it is missing"
        )
    return found[name]


def backend(name: str, entries: Iterable[EntryPoint] | None = None) -> Backend:
    """The backend called ``name``: built in, else its entry point's object (loaded now)."""
    if name in BUILT_IN:
        return BUILT_IN[name]
    return entry_point(name, entries).load()


def check(conf: MatcherConfig, entries: Iterable[EntryPoint] | None = None) -> None:
    """Refuse, before any stage runs, a VLM matcher backend that is not installed (ConfigError);
    nothing is imported."""
    if conf.backend != "appearance" and conf.backend not in BUILT_IN:
        entry_point(conf.backend, entries)


def make_backend_vlm(conf: MatcherConfig, vlm_conf: VLMConfig, reference, source) -> VLM:
    """The VLM of the configured backend for this pair of parsed captures."""
    return backend(conf.backend)(conf, vlm_conf, reference, source)
