"""Stage 5, cross-capture object correspondence (method.md §5): :func:`run` with the configured
matcher.

- ``correspondences``: what every matcher returns (:class:`Correspondences`, the artifact);
- ``appearance``: backend ``appearance``, the CPU stand-in for the VLM matcher;
- ``vlm_matcher`` (+ ``prompts``, ``height_bins``, ``set_of_marks``): the VLM matcher of
  method.md §5, answered by the backend ``vlm_backends`` names (``vlm``, ``simulated``, ...).
"""

from __future__ import annotations

from prose.config import MatcherConfig, VLMConfig
from prose.models.vlm_types import VLM
from prose.stages.correspondence import appearance, vlm_backends, vlm_matcher
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.parsed import ParsedCapture
from prose.stages.scene_graph import SceneGraph


def check(conf: MatcherConfig) -> None:
    """Refuse, before any stage runs, a matcher backend that is not installed (ConfigError)."""
    vlm_backends.check(conf)


def run(
    conf: MatcherConfig,
    reference: SceneGraph,
    source: SceneGraph,
    captures: tuple[ParsedCapture, ParsedCapture] | None = None,
    vlm_conf: VLMConfig | None = None,
    vlm: VLM | None = None,
    metric: tuple[bool, bool] = (True, True),
) -> Correspondences:
    """Correspondences between two scene graphs with the configured matcher.

    ``metric``: the captures' metric flags (``Geometry.metric``, reference then source); the
    ``appearance`` backend searches the relative scale when either is False.

    The VLM backends (``vlm``, ``simulated``; ``prose.stages.correspondence.vlm_matcher``) render
    from the captures: ``captures`` = (reference, source) ``prose.stages.parsed.ParsedCapture``;
    ``vlm_conf``: the ``vlm`` section; ``vlm``: an answering VLM to use instead of the backend's
    own. The rendered images travel in ``Correspondences.images``.
    """
    if conf.backend == "appearance":
        return appearance.match(conf, reference, source, metric)
    if captures is None:
        raise ValueError(
            f"matcher backend {conf.backend!r} renders the captures' frames: pass captures=(reference, source)"
        )
    return vlm_matcher.run(conf, vlm_conf or VLMConfig(), *captures, vlm=vlm)
