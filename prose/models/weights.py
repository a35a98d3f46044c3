"""Where a geometry model's weights come from, checked before any stage runs (no torch here).

``geometry.model.weights`` is either a local path (a checkpoint file or a saved model folder)
or a Hugging Face hub id ``org/name``, optionally followed by ``/file`` inside that repository
(``facebook/VGGT-Omega/vggt_omega_1b_512.pt``). Hub weights must already be in the local cache
(``HF_HOME`` / ``HF_HUB_CACHE``) unless ``geometry.model.allow_download`` is set: a worker must
not discover mid-run that it cannot fetch 5 GB.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from prose.config import ConfigError

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+(/[^/].*)?$")


@dataclass(frozen=True)
class WeightsRef:
    """local: a path; otherwise hub ``repo`` (org/name) and optional ``filename`` in it."""

    local: Path | None = None
    repo: str | None = None
    filename: str | None = None

    def __str__(self) -> str:
        if self.local is not None:
            return str(self.local)
        return self.hub_repo() if self.filename is None else f"{self.repo}/{self.filename}"

    def hub_repo(self) -> str:
        """The hub repo (org/name) of a reference that is not a local path."""
        if self.repo is None:
            raise ValueError(f"{self!r} names neither a local path nor a hub repo")
        return self.repo


def resolve_weights(value: str) -> WeightsRef:
    """Local path when it exists (or looks like one), else a hub id."""
    path = Path(value).expanduser()
    if path.exists() or value.startswith(("/", ".", "~")) or not _HUB_ID.match(value):
        return WeightsRef(local=path)
    org, name, *rest = value.split("/", 2)
    return WeightsRef(repo=f"{org}/{name}", filename=rest[0] if rest else None)


def hub_cache_dir() -> Path:
    """The hub cache folder huggingface_hub uses (HF_HUB_CACHE, else HF_HOME/hub, else ~/.cache)."""
    try:
        from huggingface_hub import constants
    except ImportError:
        raise ConfigError(
            "hub weights need huggingface_hub, which is not installed: pip install 'prose[gpu]'"
        ) from None
    return Path(constants.HF_HUB_CACHE)


def is_cached(ref: WeightsRef) -> bool:
    """Whether hub weights are in the local cache (the file, or any snapshot of the repo)."""
    snapshots = hub_cache_dir() / f"models--{ref.hub_repo().replace('/', '--')}" / "snapshots"
    if not snapshots.is_dir():
        return False
    if ref.filename is None:
        return any(p.is_file() for snap in snapshots.iterdir() for p in snap.iterdir())
    return any((snap / ref.filename).is_file() for snap in snapshots.iterdir())


def check_weights(value: str, allow_download: bool, setting: str = "geometry.model.weights") -> WeightsRef:
    """Refuse weights that cannot be loaded offline; the message names the setting."""
    ref = resolve_weights(value)
    if ref.local is not None:
        if not ref.local.exists():
            raise ConfigError(
                f"{setting} = {value!r}: no such file or folder; give an existing checkpoint "
                "path or a hub id that is in the local cache"
            )
        return ref
    if not allow_download and not is_cached(ref):
        raise ConfigError(
            f"{setting} = {value!r}: not in the local hub cache ({hub_cache_dir()}); download it first "
            f"(hf download {ref.repo}{' ' + ref.filename if ref.filename else ''}), point "
            "HF_HOME at a cache that has it, or set geometry.model.allow_download = true"
        )
    return ref
