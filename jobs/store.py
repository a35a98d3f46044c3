"""The artifact store: uploads, content-addressed stage artifacts and per-job files.

Layout of the local store (``PROSE_STORE_DIR``)::

    uploads/<job>/<role><suffix>       the streamed upload (deleted with the job)
    artifacts/<stage>/<key>/           one stage's output for one set of inputs + config
    artifacts/<stage>/.<key>.<uuid>.tmp  a stage's staging folder while it runs
    jobs/<job>/                        options.json, result.json, PLY clouds of the job
    tmp/<host>-<pid>/                  a worker process's temporary files (zip extraction)

A stage artifact is published by renaming a finished staging folder onto its key, so it appears
complete or not at all; a folder that exists means the stage is done for those inputs and that
configuration (``key`` hashes both), which is how retries and repeated scans skip work.

Everything goes through :class:`ArtifactStore`; an S3-compatible store would implement the same
methods (``stage_dir`` then materialises an object prefix in a local cache).

Leftovers of processes that died are removed here too: the ``tmp/`` folder of a process that no
longer runs (:meth:`LocalStore.clean_tmp`), staging folders of interrupted stages
(:meth:`LocalStore.remove_staging`). Which artifacts are still used is known from Redis
(:mod:`jobs.retention`), which removes the others with :meth:`LocalStore.remove_stage`.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
import uuid
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Protocol

from prose.io.artifacts import ArtifactCache, plain_name


class ArtifactStore(Protocol):
    def has_stage(self, stage: str, key: str) -> bool: ...
    def stage_dir(self, stage: str, key: str) -> Path: ...
    def publish_stage(self, stage: str, key: str) -> AbstractContextManager[Path]: ...
    def upload_path(self, job_id: str, role: str, suffix: str) -> Path: ...
    def job_dir(self, job_id: str, create: bool = False) -> Path: ...
    def delete_job(self, job_id: str) -> None: ...


class LocalStore:
    """:class:`ArtifactStore` on a local (or shared network) directory; stage artifacts are a
    :class:`prose.io.artifacts.ArtifactCache` under ``artifacts/`` (the layout ``prose register
    --artifacts`` writes too)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.artifacts = ArtifactCache(self.root / "artifacts")

    def has_stage(self, stage: str, key: str) -> bool:
        return self.artifacts.has(stage, key)

    def stage_dir(self, stage: str, key: str) -> Path:
        return self.artifacts.path(stage, key)

    def publish_stage(self, stage: str, key: str) -> AbstractContextManager[Path]:
        """An empty staging folder that becomes ``stage_dir(stage, key)`` atomically on success."""
        return self.artifacts.publish(stage, key)

    def upload_path(self, job_id: str, role: str, suffix: str) -> Path:
        path = self.root / "uploads" / plain_name(job_id, "job id") / f"{plain_name(role, 'role')}{suffix}"
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def job_dir(self, job_id: str, create: bool = False) -> Path:
        path = self.root / "jobs" / plain_name(job_id, "job id")
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    def delete_job(self, job_id: str) -> None:
        for top in ("uploads", "jobs"):
            shutil.rmtree(self.root / top / plain_name(job_id, "job id"), ignore_errors=True)

    def remove_stage(self, stage: str, key: str) -> bool:
        """Remove one stage artifact; False when there was none. It is renamed aside first, so it
        disappears whole at once (a stage checking for it sees it complete or not at all)."""
        path = self.stage_dir(stage, key)
        doomed = path.parent / f".{key}.{uuid.uuid4().hex}{DELETING}"
        try:
            os.rename(path, doomed)
        except FileNotFoundError:
            return False
        shutil.rmtree(doomed, ignore_errors=True)
        return True

    def remove_staging(self, max_age_s: Callable[[str], float] | None = None) -> list[Path]:
        """Remove the staging folders of interrupted stages (and artifacts half removed): all of
        them when ``max_age_s`` is None (no stage can be running: the service is starting),
        otherwise those of each stage last written more than ``max_age_s(stage)`` seconds ago (a
        stage running longer than that has been stopped by its timeout). Returns what it removed."""
        removed = []
        now = time.time()
        for folder in self.artifacts.root.glob("*/.*"):
            if not folder.is_dir() or not folder.name.endswith((STAGING, DELETING)):
                continue
            if max_age_s is not None and folder.name.endswith(STAGING):
                try:
                    if now - folder.stat().st_mtime < max_age_s(folder.parent.name):
                        continue
                except FileNotFoundError:  # published or removed meanwhile
                    continue
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
        return removed

    def process_tmp(self, pid: int | None = None, create: bool = False) -> Path:
        """``tmp/<host>-<pid>/``: the temporary folder of one process of this host (this one by
        default)."""
        path = self.root / "tmp" / f"{socket.gethostname()}-{pid or os.getpid()}"
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    def clean_tmp(self) -> list[Path]:
        """Remove the temporary folders of this host's processes that no longer run (a worker
        killed mid-extraction leaves its files there); returns them."""
        prefix = f"{socket.gethostname()}-"
        removed = []
        for folder in (self.root / "tmp").glob(f"{prefix}*"):
            pid = folder.name[len(prefix) :]
            if pid.isdigit() and not pid_alive(int(pid)):
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(folder)
        return removed


#: Name endings of a stage's staging folder (``ArtifactCache.publish``) and of an artifact being removed.
STAGING = ".tmp"
DELETING = ".deleting"


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists on this host (it may belong to another user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
