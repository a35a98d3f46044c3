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

import os
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Protocol


class ArtifactStore(Protocol):
    def has_stage(self, stage: str, key: str) -> bool: ...
    def stage_dir(self, stage: str, key: str) -> Path: ...
    def publish_stage(self, stage: str, key: str) -> "contextmanager[Path]": ...
    def upload_path(self, job_id: str, role: str, suffix: str) -> Path: ...
    def job_dir(self, job_id: str, create: bool = False) -> Path: ...
    def delete_job(self, job_id: str) -> None: ...


def _check_name(value: str, what: str) -> str:
    if not value or any(c in value for c in "/\\\0") or value in (".", ".."):
        raise ValueError(f"invalid {what} {value!r}")
    return value


class LocalStore:
    """:class:`ArtifactStore` on a local (or shared network) directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()

    def has_stage(self, stage: str, key: str) -> bool:
        return self.stage_dir(stage, key).is_dir()

    def stage_dir(self, stage: str, key: str) -> Path:
        return self.root / "artifacts" / _check_name(stage, "stage") / _check_name(key, "artifact key")

    @contextmanager
    def publish_stage(self, stage: str, key: str) -> Iterator[Path]:
        """Yield an empty staging folder; on success it becomes ``stage_dir(stage, key)`` atomically.

        When another process published the same key first, this output is discarded (both were
        computed from the same inputs and configuration).
        """
        final = self.stage_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = final.parent / f".{key}.{uuid.uuid4().hex}.tmp"
        staging.mkdir()
        try:
            yield staging
            try:
                os.rename(staging, final)
            except OSError:
                if not final.is_dir():
                    raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def upload_path(self, job_id: str, role: str, suffix: str) -> Path:
        path = self.root / "uploads" / _check_name(job_id, "job id") / f"{_check_name(role, 'role')}{suffix}"
        path.parent.mkdir(parents=True, exist_ok=True)
        return path

    def job_dir(self, job_id: str, create: bool = False) -> Path:
        path = self.root / "jobs" / _check_name(job_id, "job id")
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path

    def delete_job(self, job_id: str) -> None:
        for top in ("uploads", "jobs"):
            shutil.rmtree(self.root / top / _check_name(job_id, "job id"), ignore_errors=True)
