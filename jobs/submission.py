"""Creating registration and scan jobs (used by the API; callable directly in tests and tools).

A job is accepted only after everything checkable is checked: the options build a valid
:class:`~prose.config.PipelineConfig`, every upload passes ``probe_capture`` and the configured
backends' checks, a referenced scan exists, belongs to the caller, has succeeded and was parsed
with the same per-capture configuration.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path

from redis import Redis

from prose.config import PipelineConfig
from prose.chain import CAPTURE_STAGES, capture_keys, check
from jobs.records import JobRecords, now_iso, timestamp
from jobs.settings import Settings
from jobs.planning import build_plan, enqueue_plan


class Conflict(RuntimeError):
    """The request is valid but cannot be served in the current state (HTTP 409)."""


class NotFound(LookupError):
    """An unknown (or another tenant's) job or scan (HTTP 404)."""


@dataclass
class Upload:
    path: Path
    digest: str          # sha256 of the bytes, computed while streaming


def new_id(kind: str) -> str:
    return ("scn_" if kind == "scan" else "job_") + uuid.uuid4().hex[:20]


def scan_for(records: JobRecords, scan_id: str, owner: str, conf: PipelineConfig) -> tuple[str, dict]:
    """(digest, capture keys) of a stored scan usable as a capture of this configuration."""
    rec = records.get(scan_id)
    if rec is None or rec.get("kind") != "scan" or rec.get("owner") != owner:
        raise NotFound(f"scan {scan_id!r} not found")
    if rec["status"] != "succeeded":
        raise Conflict(f"scan {scan_id} is {rec['status']}; it can be used once it has succeeded")
    digest = rec["digests"]["reference"]
    wanted, stored = capture_keys(conf, digest), rec["keys"]["reference"]
    differ = [s.name for s in CAPTURE_STAGES if wanted[s.name] != stored.get(s.name)]
    if differ:
        raise Conflict(f"scan {scan_id} was parsed with a different configuration of {', '.join(differ)}; "
                       "submit with the scan's options for those sections, or create a new scan")
    return digest, stored


def create_job(conn: Redis, settings: Settings, job_id: str, kind: str, owner: str, conf: PipelineConfig,
               options: dict, uploads: dict[str, Upload], scans: dict[str, str], callback_url: str | None) -> dict:
    """Check, record and enqueue one job; returns its record. Raises CaptureError (bad upload),
    NotFound / Conflict (scans) or redis errors (queue unavailable)."""
    records = JobRecords(conn, settings.job_ttl_s)
    check(conf, {role: u.path for role, u in uploads.items()})
    digests = {role: u.digest for role, u in uploads.items()}
    scan_keys = {}
    for role, scan_id in scans.items():
        digests[role], scan_keys[role] = scan_for(records, scan_id, owner, conf)
    plan, keys = build_plan(job_id, kind, conf, digests, scan_keys)
    created = now_iso()
    record = {"id": job_id, "kind": kind, "owner": owner, "status": "queued", "created_at": created,
              "created_at_ts": timestamp(), "updated_at": created, "options": options, "scans": scans,
              "digests": digests, "uploads": {r: str(u.path) for r, u in uploads.items()}, "keys": keys,
              "callback_url": callback_url, "stage": None}
    records.create(record, plan)
    timeouts = {e["stage"]: settings.stage_timeout(e["stage"]) for e in plan}
    enqueue_plan(conn, job_id, plan, timeouts, settings.stage_retries)
    return record
