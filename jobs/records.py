"""Job and scan records in Redis, shared by the API and the workers.

Keys (prefix ``prose:``):
- ``job:<id>``           hash: id, kind (registration | scan), owner, status, created_at(_ts),
                         updated_at, options (JSON config), plan (JSON), callback_url, error (JSON),
                         scans (JSON: role -> scan id), digests (JSON: role -> upload sha256);
- ``job:<id>:progress``  hash: "<role>/<stage>" (role "pair" for pair stages) -> JSON entry
                         {stage, role, state: pending|running|done|failed|canceled, queue, skipped,
                         cached, reused, attempts, started_at, finished_at, duration_s, error, info};
- ``idem:<owner>:<key>`` JSON {digest, job_id} of an Idempotency-Key.

Status moves only forward (queued -> running -> succeeded | failed | canceled), atomically (a
Lua script), so a late worker can never resurrect a canceled job.
"""

from __future__ import annotations

import json
import time
from datetime import datetime, timezone
from typing import Any

import redis

PREFIX = "prose"
TERMINAL = ("succeeded", "failed", "canceled")
_JSON_FIELDS = ("options", "plan", "error", "scans", "digests", "uploads", "keys")

_TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return false end
local allowed = false
for s in string.gmatch(ARGV[2], '[^,]+') do if s == cur then allowed = true end end
if not allowed then return cur end
redis.call('HSET', KEYS[1], 'status', ARGV[1])
for i = 3, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
return ARGV[1]
"""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def job_key(job_id: str) -> str:
    return f"{PREFIX}:job:{job_id}"


def progress_field(role: str | None, stage: str) -> str:
    return f"{role or 'pair'}/{stage}"


class JobRecords:
    def __init__(self, conn: redis.Redis, ttl_s: int = 7 * 24 * 3600):
        self.conn = conn
        self.ttl_s = ttl_s
        self._transition = conn.register_script(_TRANSITION)

    def create(self, record: dict[str, Any], plan: list[dict]) -> None:
        fields = {k: (json.dumps(v) if k in _JSON_FIELDS else ("" if v is None else str(v))) for k, v in record.items()}
        fields["plan"] = json.dumps(plan)
        progress = {progress_field(p["role"], p["stage"]): json.dumps(p["progress"]) for p in plan}
        with self.conn.pipeline() as pipe:
            pipe.hset(job_key(record["id"]), mapping=fields)
            pipe.hset(job_key(record["id"]) + ":progress", mapping=progress)
            pipe.execute()

    def get(self, job_id: str) -> dict[str, Any] | None:
        with self.conn.pipeline() as pipe:
            pipe.hgetall(job_key(job_id))
            pipe.hgetall(job_key(job_id) + ":progress")
            raw, progress = pipe.execute()
        return parse_record(raw, progress)

    @staticmethod
    async def aget(aconn, job_id: str) -> dict[str, Any] | None:
        """``get`` on a ``redis.asyncio`` connection: one round trip (MULTI/EXEC: a consistent snapshot), no thread hop (the poll path)."""
        async with aconn.pipeline() as pipe:
            pipe.hgetall(job_key(job_id))
            pipe.hgetall(job_key(job_id) + ":progress")
            raw, progress = await pipe.execute()
        return parse_record(raw, progress)

    def transition(self, job_id: str, new: str, allowed_from: tuple[str, ...], **fields: Any) -> str | None:
        """Set ``status = new`` when the current status is in ``allowed_from``; returns the status
        now stored (``new`` on success), None for an unknown job."""
        args = [new, ",".join(allowed_from), "updated_at", now_iso()]
        for k, v in fields.items():
            args += [k, json.dumps(v) if k in _JSON_FIELDS else str(v)]
        out = self._transition(keys=[job_key(job_id)], args=args)
        if new in TERMINAL and out is not None and out.decode() == new:
            self.expire(job_id)
        return None if out is None else out.decode()

    def expire(self, job_id: str) -> None:
        with self.conn.pipeline() as pipe:
            pipe.expire(job_key(job_id), self.ttl_s)
            pipe.expire(job_key(job_id) + ":progress", self.ttl_s)
            pipe.execute()

    def status(self, job_id: str) -> str | None:
        raw = self.conn.hget(job_key(job_id), "status")
        return None if raw is None else raw.decode()

    def update_progress(self, job_id: str, role: str | None, stage: str, **changes: Any) -> dict:
        key, fld = job_key(job_id) + ":progress", progress_field(role, stage)
        raw = self.conn.hget(key, fld)
        entry = json.loads(raw) if raw else {"stage": stage, "role": role}
        entry.update(changes)
        self.conn.hset(key, fld, json.dumps(entry))
        return entry

    def delete(self, job_id: str) -> None:
        self.conn.delete(job_key(job_id), job_key(job_id) + ":progress")


def parse_record(raw: dict[bytes, bytes], progress: dict[bytes, bytes]) -> dict[str, Any] | None:
    """A job record from its two hashes (None when the job hash is empty: unknown or expired)."""
    if not raw:
        return None
    rec: dict[str, Any] = {}
    for k, v in raw.items():
        k, v = k.decode(), v.decode()
        rec[k] = json.loads(v) if k in _JSON_FIELDS and v else (v or None)
    order = {progress_field(p["role"], p["stage"]): i for i, p in enumerate(rec.get("plan") or [])}
    entries = sorted(((k.decode(), json.loads(v)) for k, v in progress.items()), key=lambda kv: order.get(kv[0], 99))
    rec["progress"] = [e for _, e in entries]
    return rec


def timestamp() -> float:
    return time.time()
