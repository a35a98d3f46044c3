"""Creating registration and scan jobs (the API's submissions).

A job is accepted only after everything checkable is checked: the options build a valid
:class:`~prose.config.PipelineConfig`, every upload passes ``probe_capture`` and the configured
backends' capture checks, a live worker advertises every model the stages will load
(:mod:`jobs.capabilities`; the API loads none and imports no torch), a referenced scan exists,
belongs to the caller, has succeeded and was parsed with the same per-capture configuration.
Record reads and writes are async (the API's ``redis.asyncio`` connection); probing the uploads
and enqueueing (RQ is synchronous) run in worker threads.
"""

from __future__ import annotations

import asyncio
import uuid
from dataclasses import dataclass
from pathlib import Path

from redis import Redis

from jobs.capabilities import NoWorker, no_worker_detail, read_live, unmet
from jobs.planning import build_plan, enqueue_plan
from jobs.records import AsyncJobRecords, JobRecord, now_iso, timestamp
from jobs.retention import retain
from jobs.settings import Settings
from prose.chain import CAPTURE_STAGES, Kind, capture_keys, check
from prose.config import PipelineConfig
from prose.io.capture import CaptureInfo
from prose.models.availability import model_needs


class Conflict(RuntimeError):
    """The request is valid but cannot be served in the current state (HTTP 409)."""


class NotFound(LookupError):
    """An unknown (or another tenant's) job or scan (HTTP 404)."""


@dataclass
class Upload:
    path: Path
    digest: str  # sha256 of the bytes, computed while streaming


@dataclass
class Submission:
    """What a client asked for, parsed and checked for form (not yet against the store)."""

    job_id: str
    kind: Kind
    owner: str
    conf: PipelineConfig
    options: dict  # the merged options the configuration was built from
    uploads: dict[str, Upload]  # role -> streamed upload
    scans: dict[str, str]  # role -> stored scan id used instead of an upload
    callback_url: str | None = None


def new_id(kind: str) -> str:
    return ("scn_" if kind == "scan" else "job_") + uuid.uuid4().hex[:20]


def usable_scan(rec: JobRecord | None, scan_id: str, owner: str, conf: PipelineConfig) -> tuple[str, dict]:
    """(digest, capture keys) of the stored scan ``rec``, when it can stand for a capture of this
    configuration; NotFound / Conflict otherwise."""
    if rec is None or rec.kind != "scan" or rec.owner != owner:
        raise NotFound(f"scan {scan_id!r} not found")
    if rec.status != "succeeded":
        raise Conflict(f"scan {scan_id} is {rec.status}; it can be used once it has succeeded")
    digest = rec.digests["reference"]
    wanted, stored = capture_keys(conf, digest), rec.keys["reference"]
    differ = [s.name for s in CAPTURE_STAGES if wanted[s.name] != stored.get(s.name)]
    if differ:
        raise Conflict(
            f"scan {scan_id} was parsed with a different configuration of {', '.join(differ)}; "
            "submit with the scan's options for those sections, or create a new scan"
        )
    return digest, stored


async def require_workers(records: AsyncJobRecords, conf: PipelineConfig, infos: dict[str, CaptureInfo]) -> None:
    """NoWorker unless, for every model the stages will load for these uploads, a live worker of
    its queue advertises it (a stored scan's captures need none: their stages are done)."""
    needs = [need for info in infos.values() for need in model_needs(conf, info.has_depth)]
    if not needs:
        return
    workers = await read_live(records.conn)
    missing = unmet(needs, workers)
    if missing:
        raise NoWorker(no_worker_detail(missing, workers))


async def create_job(records: AsyncJobRecords, queue_conn: Redis, settings: Settings, sub: Submission) -> JobRecord:
    """Check, record and enqueue one job; returns its record. Raises CaptureError / ConfigError
    (an upload or configuration the stages cannot use), NoWorker (no live worker can run a model
    it needs), NotFound / Conflict (scans) or Redis errors (queue unavailable)."""
    infos = await asyncio.to_thread(check, sub.conf, {role: u.path for role, u in sub.uploads.items()}, False)
    await require_workers(records, sub.conf, infos)
    digests = {role: u.digest for role, u in sub.uploads.items()}
    scan_keys = {}
    for role, scan_id in sub.scans.items():
        digests[role], scan_keys[role] = usable_scan(await records.get(scan_id), scan_id, sub.owner, sub.conf)
    plan, progress, keys = build_plan(sub.job_id, sub.kind, sub.conf, digests, scan_keys)
    created = now_iso()
    rec = JobRecord(
        id=sub.job_id,
        kind=sub.kind,
        owner=sub.owner,
        status="queued",
        created_at=created,
        created_at_ts=timestamp(),
        updated_at=created,
        options=sub.options,
        plan=plan,
        callback_url=sub.callback_url,
        scans=sub.scans,
        digests=digests,
        uploads={r: str(u.path) for r, u in sub.uploads.items()},
        keys=keys,
        progress=progress,
    )
    await records.create(rec)
    await asyncio.to_thread(retain, queue_conn, rec)  # its artifacts live as long as a job uses them
    timeouts = {e.stage: settings.stage_timeout(e.stage) for e in plan}
    await asyncio.to_thread(enqueue_plan, queue_conn, rec.id, plan, timeouts, settings.stage_retries, rec.created_at_ts)
    return rec
