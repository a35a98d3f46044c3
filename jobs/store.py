"""The artifact store: uploads, content-addressed stage artifacts and per-job files.

Layout of the local store (``PROSE_STORE_DIR``)::

    uploads/<job>/<role><suffix>       the streamed upload (deleted with the job)
    artifacts/<stage>/<key>/           one stage's output for one set of inputs + config
    jobs/<job>/                        options.json, result.json, PLY clouds of the job

A stage artifact is published by renaming a finished staging folder onto its key, so it appears
complete or not at all; a folder that exists means the stage is done for those inputs and that
configuration (``key`` hashes both), which is how retries and repeated scans skip work.

Everything goes through :class:`ArtifactStore`; an S3-compatible store would implement the same
methods (``stage_dir`` then materialises an object prefix in a local cache).
"""

from __future__ import annotations

import shutil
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
