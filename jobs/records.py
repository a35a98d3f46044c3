"""Job and scan records in Redis, shared by the API and the workers.

A record (:class:`JobRecord`) is two Redis hashes, read together in one round trip (MULTI/EXEC:
a consistent snapshot; the poll path reads less, see below):

- ``prose:job:<id>``: one field per :class:`JobRecord` field but ``progress``. Text fields as
  they are (``""`` for none): id, kind (registration | scan), owner, status, created_at,
  created_at_ts (Unix seconds), updated_at, callback_url, stage (the stage that started last).
  JSON fields (absent until set): options (the merged configuration), plan (list of
  :class:`PlanEntry`), error (problem details), scans (role -> scan id), digests (role -> upload
  sha256), uploads (role -> stored upload path), keys (role or "pair" -> stage -> artifact key),
  webhook (:class:`WebhookDelivery`).
- ``prose:job:<id>:progress``: ``"<role>/<stage>"`` (role ``pair`` for pair stages) -> a JSON
  :class:`StageProgress` holding only the fields set so far. Each stage writes its own field, and
  an update of one entry is atomic (a Lua script), so no two writers overwrite each other.

Status moves only forward (queued -> running -> succeeded | failed | canceled), atomically (a
Lua script), so a late worker can never resurrect a canceled job.

The poll path reads a ready-made body. Three more fields of the job hash, none of them a
:class:`JobRecord` field: ``rev`` counts the writes to the record (every write increments it in
the same atomic step), ``body`` is the status body (:func:`status_body`, JSON, without a
succeeded job's result document) built at revision ``body_rev``. Whoever writes rebuilds the body
after its write (:meth:`JobRecords.refresh_body`) and stores it only if no write came between
(a compare-and-set on ``rev``), so the body of the last write wins. ``GET /jobs/{id}`` reads
owner, kind, status, both revisions and the body in one HMGET (:meth:`AsyncJobRecords.poll`) and
serves the body as it is when ``body_rev == rev``; otherwise (a writer died between its write and
its rebuild) it reads the whole record.

The encoding is written once, as pure functions; :class:`JobRecords` (synchronous, the workers)
and :class:`AsyncJobRecords` (``redis.asyncio``, the API; its poll on a connection of its own,
:mod:`jobs.poll_connection`) only send the commands.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal

import redis
import redis.asyncio as aredis
from pydantic import BaseModel, Field

from jobs.keys import job_key, progress_key, reply_text
from jobs.poll_connection import PollConnection
from prose.chain import Kind

Status = Literal["queued", "running", "succeeded", "failed", "canceled"]
TERMINAL = ("succeeded", "failed", "canceled")
_JSON_FIELDS = frozenset({"options", "plan", "error", "scans", "digests", "uploads", "keys", "webhook"})
#: Fields of the job hash that belong to the poll path, not to the record (module docstring).
_POLL_ONLY = frozenset({"rev", "body_rev", "body"})

_TRANSITION = """
local cur = redis.call('HGET', KEYS[1], 'status')
if not cur then return false end
local allowed = false
for s in string.gmatch(ARGV[2], '[^,]+') do if s == cur then allowed = true end end
if not allowed then return cur end
redis.call('HSET', KEYS[1], 'status', ARGV[1])
for i = 3, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('HINCRBY', KEYS[1], 'rev', 1)
return ARGV[1]
"""
#: Apply a JSON object of changes to one progress entry, atomically: a worker recording how its
#: stage ended and the API marking the same stage canceled must not overwrite each other.
#: KEYS: the progress hash, the job hash (whose ``rev`` counts the write).
_UPDATE_PROGRESS = """
local raw = redis.call('HGET', KEYS[1], ARGV[1])
if not raw then return false end
local entry = cjson.decode(raw)
for k, v in pairs(cjson.decode(ARGV[2])) do entry[k] = v end
raw = cjson.encode(entry)
redis.call('HSET', KEYS[1], ARGV[1], raw)
if redis.call('EXISTS', KEYS[2]) == 1 then redis.call('HINCRBY', KEYS[2], 'rev', 1) end
return raw
"""
#: Set the fields ARGV of a record that exists and count the write (no half record is made).
_SET_FIELDS = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
for i = 1, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('HINCRBY', KEYS[1], 'rev', 1)
return 1
"""
#: Store the body built at revision ARGV[1] unless the record has been written since.
_STORE_BODY = """
if redis.call('HGET', KEYS[1], 'rev') ~= ARGV[1] then return 0 end
redis.call('HSET', KEYS[1], 'body', ARGV[2], 'body_rev', ARGV[1])
return 1
"""


class StageProgress(BaseModel):
    """One stage of one capture (or of the pair) of a job, with its state and timings."""

    stage: str = Field(
        description="decode, geometry, listing, segmentation, fusion, correspondence, registration, finalize."
    )
    role: str | None = Field(description="reference / source for per-capture stages, null for pair stages.")
    queue: str
    state: Literal["pending", "running", "done", "failed", "canceled"]
    skipped: bool | None = Field(None, description="Disabled by the configuration (done, no artifact).")
    cached: bool | None = Field(None, description="Its artifact existed for the same inputs and configuration.")
    reused: bool | None = Field(None, description="Taken from a stored scan; never ran in this job.")
    attempts: int | None = None
    worker: str | None = Field(
        None, description="The worker that ran its last attempt (the RQ worker name, as GET /readyz lists it)."
    )
    started_at: str | None = None
    finished_at: str | None = None
    duration_s: float | None = None
    error: str | None = None
    info: dict[str, Any] | None = None


class PlanEntry(BaseModel):
    """One stage job of a job's plan (:mod:`jobs.planning`)."""

    stage: str
    role: str | None  # None: a pair stage
    queue: str
    rq_id: str
    key: str | None  # the artifact key; None: the stage is disabled
    enqueue: bool  # False: done at creation (disabled, or reused from a scan)
    depends_on: list[str] = Field(default_factory=list)  # RQ ids


class WebhookDelivery(BaseModel):
    attempts: list[str]  # "2xx", a status code, "error: ...", "refused: ..." per attempt
    delivered: bool


class JobRecord(BaseModel):
    id: str
    kind: Kind
    owner: str
    status: Status
    created_at: str
    created_at_ts: float
    updated_at: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    plan: list[PlanEntry] = Field(default_factory=list)
    callback_url: str | None = None
    error: dict[str, Any] | None = None
    scans: dict[str, str] = Field(default_factory=dict)
    digests: dict[str, str] = Field(default_factory=dict)
    uploads: dict[str, str] = Field(default_factory=dict)
    keys: dict[str, dict[str, str | None]] = Field(default_factory=dict)
    stage: str | None = None
    webhook: WebhookDelivery | None = None
    progress: list[StageProgress] = Field(default_factory=list)  # the second hash, in plan order


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def timestamp() -> float:
    return time.time()


def progress_field(role: str | None, stage: str) -> str:
    return f"{role or 'pair'}/{stage}"


def resource_links(kind: str, job_id: str) -> dict[str, str]:
    """The API paths of a job or scan (status bodies, 202 answers and webhooks)."""
    if kind == "scan":
        return {"self": f"/scans/{job_id}"}
    base = f"/jobs/{job_id}"
    return {"self": base, "result": f"{base}/result", "report": f"{base}/report", "artifacts": f"{base}/artifacts"}


# --------------------------------------------------------------------------- codec


def _model_json(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def encode_field(name: str, value: Any) -> str:
    """One field of the job hash (``value`` in Python form: models, dicts, lists, text)."""
    if name in _JSON_FIELDS:
        return json.dumps(value, default=_model_json)
    return "" if value is None else str(value)


def encode_record(rec: JobRecord) -> tuple[dict[str, str], dict[str, str]]:
    """(job hash, progress hash) of a new record."""
    fields = {
        name: encode_field(name, getattr(rec, name))
        for name in JobRecord.model_fields
        if name != "progress" and not (name in _JSON_FIELDS and getattr(rec, name) is None)
    }
    progress = {progress_field(p.role, p.stage): encode_progress(p) for p in rec.progress}
    return fields, progress


def encode_progress(entry: StageProgress) -> str:
    return entry.model_dump_json(exclude_unset=True)


def _plan_order(plan: list[dict]) -> dict[str, int]:
    """Progress field -> its place in the plan (the order of the progress entries when read)."""
    return {progress_field(p["role"], p["stage"]): i for i, p in enumerate(plan)}


def in_plan_order(rec: JobRecord) -> JobRecord:
    """``rec`` with its progress entries in plan order, as :func:`decode_record` reads them."""
    order = _plan_order([{"role": e.role, "stage": e.stage} for e in rec.plan])
    progress = sorted(rec.progress, key=lambda p: order.get(progress_field(p.role, p.stage), len(order)))
    return rec.model_copy(update={"progress": progress})


def decode_record(raw: dict[bytes, bytes], progress: dict[bytes, bytes]) -> JobRecord | None:
    """A record from its two hashes (None when the job hash is empty: unknown or expired)."""
    if not raw:
        return None
    data: dict[str, Any] = {}
    for k, v in raw.items():
        name = k.decode()
        if name in _POLL_ONLY:
            continue
        text = v.decode()
        data[name] = json.loads(text) if name in _JSON_FIELDS and text else (text or None)
    order = _plan_order(data.get("plan") or [])
    entries = sorted(((k.decode(), v) for k, v in progress.items()), key=lambda kv: order.get(kv[0], len(order)))
    data["progress"] = [json.loads(v) for _, v in entries]
    return JobRecord.model_validate(data)


def status_body(rec: JobRecord, document: dict | None) -> dict:
    """``GET /jobs/{id}`` / ``GET /scans/{id}``; ``document``: the result (registration) or scan
    summary (scan) of a succeeded job."""
    body = {
        "id": rec.id,
        "kind": rec.kind,
        "status": rec.status,
        "stage": rec.stage,
        "progress": [p.model_dump(exclude_unset=True) for p in rec.progress],
        "error": rec.error,
        "created_at": rec.created_at,
        "updated_at": rec.updated_at,
        "links": resource_links(rec.kind, rec.id),
    }
    if rec.status == "succeeded":
        if rec.kind == "scan":
            body.update(document or {})
        else:
            body["result"] = document
    return body


def encode_body(body: dict) -> bytes:
    """A response body as the API sends JSON (Starlette's ``JSONResponse`` encoding)."""
    return json.dumps(body, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")).encode()


def stored_body(raw: dict[bytes, bytes], progress: dict[bytes, bytes]) -> tuple[bytes, bytes] | None:
    """(revision, encoded status body) of a record read by :func:`_read`; None when it is gone."""
    rec = decode_record(raw, progress)
    if rec is None:
        return None
    return raw.get(b"rev", b"0"), encode_body(status_body(rec, None))


@dataclass(frozen=True)
class Poll:
    """What ``GET /jobs/{id}`` needs of a record: ``body`` is the stored status body when it is
    that of the latest write, else None (read the whole record)."""

    owner: str
    kind: str
    status: str
    body: bytes | None


_POLL_FIELDS = ("owner", "kind", "status", "rev", "body_rev", "body")


def decode_poll(reply: list) -> Poll | None:
    """The HMGET of :data:`_POLL_FIELDS` (bytes replies) as a :class:`Poll`."""
    owner, kind, status, rev, body_rev, body = reply
    if owner is None or kind is None or status is None:
        return None
    fresh = body is not None and body_rev is not None and body_rev == (rev or b"0")
    return Poll(reply_text(owner), reply_text(kind), reply_text(status), body if fresh else None)


def set_fields_args(fields: dict[str, Any]) -> list[str]:
    return [x for name, value in fields.items() for x in (name, encode_field(name, value))]


def progress_changes(role: str | None, stage: str, changes: dict[str, Any]) -> list[str]:
    """Arguments of the progress update script: the entry's field and the changes (JSON)."""
    unknown = sorted(set(changes) - set(StageProgress.model_fields))
    if unknown:
        raise ValueError(f"not fields of a progress entry: {unknown}")
    return [progress_field(role, stage), json.dumps(changes)]


def updated_progress(reply: bytes | None, job_id: str, role: str | None, stage: str) -> StageProgress:
    """The entry the progress update script stored (it answers nothing for an unknown entry)."""
    if reply is None:
        raise LookupError(f"job {job_id} has no progress entry {progress_field(role, stage)!r} (expired or deleted)")
    return StageProgress.model_validate_json(reply)


def transition_args(new: str, allowed_from: tuple[str, ...], fields: dict[str, Any]) -> list[str]:
    args = [new, ",".join(allowed_from), "updated_at", now_iso()]
    for name, value in fields.items():
        args += [name, encode_field(name, value)]
    return args


def _decoded(reply: bytes | str | None) -> str | None:
    return None if reply is None else reply_text(reply)


def _read(pipe, job_id: str) -> None:
    """Queue the reads of a record on ``pipe`` (its replies make :func:`decode_record`'s arguments)."""
    pipe.hgetall(job_key(job_id))
    pipe.hgetall(progress_key(job_id))


def _expire(pipe, job_id: str, ttl_s: int) -> None:
    pipe.expire(job_key(job_id), ttl_s)
    pipe.expire(progress_key(job_id), ttl_s)


# --------------------------------------------------------------------------- stores


class JobRecords:
    """Records on a synchronous connection (the workers)."""

    def __init__(self, conn: redis.Redis, ttl_s: int = 7 * 24 * 3600):
        self.conn = conn
        self.ttl_s = ttl_s
        self._transition = conn.register_script(_TRANSITION)
        self._update_progress = conn.register_script(_UPDATE_PROGRESS)
        self._set_fields = conn.register_script(_SET_FIELDS)
        self._store_body = conn.register_script(_STORE_BODY)

    def get(self, job_id: str) -> JobRecord | None:
        with self.conn.pipeline() as pipe:
            _read(pipe, job_id)
            return decode_record(*pipe.execute())

    def refresh_body(self, job_id: str) -> None:
        """Rebuild the stored status body after a write (see the module docstring)."""
        with self.conn.pipeline() as pipe:
            _read(pipe, job_id)
            built = stored_body(*pipe.execute())
        if built is not None:
            self._store_body(keys=[job_key(job_id)], args=list(built))

    def set_fields(self, job_id: str, **fields: Any) -> None:
        """Set record fields of an existing job (an unknown or expired one is left alone)."""
        if self._set_fields(keys=[job_key(job_id)], args=set_fields_args(fields)):
            self.refresh_body(job_id)

    def transition(self, job_id: str, new: str, allowed_from: tuple[str, ...], **fields: Any) -> str | None:
        """Set ``status = new`` when the current status is in ``allowed_from``; returns the status
        now stored (``new`` on success), None for an unknown job. A terminal status starts the TTL."""
        out = _decoded(self._transition(keys=[job_key(job_id)], args=transition_args(new, allowed_from, fields)))
        if out == new:
            self.refresh_body(job_id)
        if new in TERMINAL and out == new:
            with self.conn.pipeline() as pipe:
                _expire(pipe, job_id, self.ttl_s)
                pipe.execute()
        return out

    def status(self, job_id: str) -> str | None:
        return _decoded(self.conn.hget(job_key(job_id), "status"))

    def update_progress(self, job_id: str, role: str | None, stage: str, **changes: Any) -> StageProgress:
        """Apply ``changes`` to the progress entry of ``(role, stage)`` atomically; returns it."""
        keys = [progress_key(job_id), job_key(job_id)]
        reply = self._update_progress(keys=keys, args=progress_changes(role, stage, changes))
        entry = updated_progress(reply, job_id, role, stage)
        self.refresh_body(job_id)
        return entry


class AsyncJobRecords:
    """Records on a ``redis.asyncio`` connection (the API: no thread-pool hop on the poll path);
    ``poll_conn``: the connection :meth:`poll` reads through (:mod:`jobs.poll_connection`), else ``conn``."""

    def __init__(self, conn: aredis.Redis, ttl_s: int = 7 * 24 * 3600, poll_conn: PollConnection | None = None):
        self.conn = conn
        self.ttl_s = ttl_s
        self.poll_conn = poll_conn
        self._transition = conn.register_script(_TRANSITION)
        self._update_progress = conn.register_script(_UPDATE_PROGRESS)
        self._store_body = conn.register_script(_STORE_BODY)

    async def get(self, job_id: str) -> JobRecord | None:
        async with self.conn.pipeline() as pipe:
            _read(pipe, job_id)
            return decode_record(*await pipe.execute())

    async def poll(self, job_id: str) -> Poll | None:
        """The poll path's one round trip (one HMGET); None for an unknown or expired job."""
        if self.poll_conn is not None:
            return decode_poll(await self.poll_conn.execute("HMGET", job_key(job_id), *_POLL_FIELDS))
        return decode_poll(await self.conn.hmget(job_key(job_id), _POLL_FIELDS))

    async def refresh_body(self, job_id: str) -> None:
        """:meth:`JobRecords.refresh_body` on the async connection."""
        async with self.conn.pipeline() as pipe:
            _read(pipe, job_id)
            built = stored_body(*await pipe.execute())
        if built is not None:
            await self._store_body(keys=[job_key(job_id)], args=list(built))

    async def create(self, rec: JobRecord) -> None:
        fields, progress = encode_record(rec)
        # the first revision and its body, in the same transaction as the record
        fields.update(rev="1", body_rev="1", body=encode_body(status_body(in_plan_order(rec), None)).decode())
        async with self.conn.pipeline() as pipe:
            # redis types mapping= with a union key type, and Mapping is invariant in it: dict[str, str] is refused
            pipe.hset(job_key(rec.id), mapping=fields)  # type: ignore[arg-type]
            pipe.hset(progress_key(rec.id), mapping=progress)  # type: ignore[arg-type]
            await pipe.execute()

    async def transition(self, job_id: str, new: str, allowed_from: tuple[str, ...], **fields: Any) -> str | None:
        """:meth:`JobRecords.transition` on the async connection."""
        out = _decoded(await self._transition(keys=[job_key(job_id)], args=transition_args(new, allowed_from, fields)))
        if out == new:
            await self.refresh_body(job_id)
        if new in TERMINAL and out == new:
            async with self.conn.pipeline() as pipe:
                _expire(pipe, job_id, self.ttl_s)
                await pipe.execute()
        return out

    async def update_progress(self, job_id: str, role: str | None, stage: str, **changes: Any) -> StageProgress:
        keys = [progress_key(job_id), job_key(job_id)]
        reply = await self._update_progress(keys=keys, args=progress_changes(role, stage, changes))
        entry = updated_progress(reply, job_id, role, stage)
        await self.refresh_body(job_id)
        return entry
