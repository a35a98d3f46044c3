"""The stage outputs of a pair registered with ``--artifacts`` (tests/conftest.py ``registered``),
loaded back from the artifact folder under the keys the run used."""

from __future__ import annotations

from pathlib import Path

from prose import chain
from prose.config import build_config
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.parsed import ParsedCapture


def stage_dirs(pair: Path) -> dict:
    """(stage, role) -> the folder ``prose register --artifacts pair/artifacts`` kept it in."""
    conf = build_config()
    digests = {role: chain.upload_digest(pair / role) for role in chain.ROLES}
    keys = chain.plan_keys(conf, digests)
    art = pair / "artifacts"
    return {(s, r): art / s / k for r, ks in keys.items() for s, k in ks.items() if k is not None}


def parsed_pair(pair: Path) -> tuple[dict[str, ParsedCapture], Correspondences]:
    """role -> the parsed capture, and the correspondences, of the registered pair."""
    dirs = stage_dirs(pair)
    parsed = {
        role: ParsedCapture(*(chain.BY_NAME[s].output.load(dirs[(s, role)]) for s in ("decode", "geometry", "fusion")))
        for role in chain.ROLES
    }
    return parsed, Correspondences.load(dirs[("correspondence", "pair")])
