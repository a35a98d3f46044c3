"""What each worker can run, advertised in Redis and read by the API.

A worker writes its :class:`Capabilities` into the ``prose:workers`` hash at start (its queues,
the backends it can run, the models whose checks passed there, its device and memory) and
refreshes ``heartbeat_at`` every :data:`HEARTBEAT_S` (``workers.advertise``); a record older than
:data:`LIVE_S` is a worker that is gone. The API imports no model code: it refuses, with 503,
a submission whose models no live worker advertises (:func:`unmet`, :class:`NoWorker`), and
``GET /readyz`` lists the advertisements (:func:`public_view`).
"""

from __future__ import annotations

import json
import time
from typing import Literal

import redis
import redis.asyncio as aredis
from pydantic import BaseModel, ValidationError

from jobs.keys import WORKERS
from jobs.redact import strip_paths
from prose.chain import BY_NAME
from prose.models.availability import ModelNeed

#: Seconds between two heartbeats of a worker, and the age after which its record is ignored.
HEARTBEAT_S = 5.0
LIVE_S = 15.0
#: Retry-After of a submission refused for want of a worker: starting one takes about this.
RETRY_AFTER_S = 30


class ModelCheck(BaseModel):
    """One model a worker checked: weights present (no download), device, packages."""

    stage: str
    backend: str
    model: str
    ok: bool
    reason: str | None = None  # the check's message when not ok

    def runs(self, need: ModelNeed) -> bool:
        return self.ok and (self.stage, self.backend, self.model) == (need.stage, need.backend, need.model)


class Device(BaseModel):
    kind: Literal["cuda", "cpu", "not probed"]
    name: str | None = None  # the GPU's
    memory_gb: float | None = None  # the GPU's
    torch: str | None = None  # version, when imported


class Capabilities(BaseModel):
    name: str
    queues: list[str]
    host: str
    pid: int
    started_at: float
    heartbeat_at: float
    backends: dict[str, list[str]]  # stage -> backends this worker can run
    models: list[ModelCheck] = []
    weights_cache: str | None = None  # the Hugging Face hub cache the checks looked in
    vlm_endpoints: list[str] = []  # names only
    device: Device
    memory_gb: float | None = None
    memory_available_gb: float | None = None

    def live(self, now: float | None = None) -> bool:
        return (now if now is not None else time.time()) - self.heartbeat_at <= LIVE_S

    def can_run(self, need: ModelNeed) -> bool:
        return BY_NAME[need.stage].queue in self.queues and any(m.runs(need) for m in self.models)


def advertise(conn: redis.Redis, caps: Capabilities) -> Capabilities:
    """Write ``caps`` with a fresh heartbeat; returns what was written."""
    caps = caps.model_copy(update={"heartbeat_at": time.time()})
    conn.hset(WORKERS, caps.name, caps.model_dump_json())
    return caps


def withdraw(conn: redis.Redis, name: str) -> None:
    conn.hdel(WORKERS, name)


def prune(conn: redis.Redis, older_than_s: float = 3600.0) -> list[str]:
    """Remove the records of workers silent for ``older_than_s`` (killed ones never withdraw)."""
    cutoff = time.time() - older_than_s
    gone = [c.name for c in parse(conn.hgetall(WORKERS), live_only=False) if c.heartbeat_at < cutoff]
    if gone:
        conn.hdel(WORKERS, *gone)
    return gone


def parse(raw: dict, live_only: bool = True, now: float | None = None) -> list[Capabilities]:
    """The records of ``HGETALL prose:workers`` by name, the live ones only unless ``live_only`` is
    False (a record that does not parse, from another version, is skipped)."""
    now = time.time() if now is None else now
    out = []
    for value in raw.values():
        try:
            caps = Capabilities.model_validate(json.loads(value))
        except (ValueError, ValidationError):
            continue
        if not live_only or caps.live(now):
            out.append(caps)
    return sorted(out, key=lambda c: c.name)


async def read_live(conn: aredis.Redis) -> list[Capabilities]:
    return parse(await conn.hgetall(WORKERS))


def unmet(needs: list[ModelNeed], workers: list[Capabilities]) -> list[ModelNeed]:
    """The needs (in order, once each) that no worker of ``workers`` can run."""
    out: list[ModelNeed] = []
    for need in needs:
        if need not in out and not any(w.can_run(need) for w in workers):
            out.append(need)
    return out


class NoWorker(RuntimeError):
    """No live worker can run a model a submission needs (HTTP 503 with Retry-After)."""

    retry_after_s = RETRY_AFTER_S


def _reasons(need: ModelNeed, workers: list[Capabilities]) -> list[str]:
    return [
        f"{w.name}: {m.reason}"
        for w in workers
        for m in w.models
        if (m.stage, m.backend, m.model) == (need.stage, need.backend, need.model) and m.reason
    ]


def no_worker_detail(missing: list[ModelNeed], workers: list[Capabilities]) -> str:
    """What is missing and what to start: each need, and why each live worker of its queue
    cannot run it (a client reads it: server paths reduced to their last name; the worker logs
    its checks in full)."""
    parts = []
    for need in missing:
        queue = BY_NAME[need.stage].queue
        on_queue = [w for w in workers if queue in w.queues]
        caches = sorted({w.weights_cache for w in on_queue if w.weights_cache})
        where = f" ({', '.join(caches)})" if caches else ""
        if on_queue:
            seen = f"; live workers on {queue}: {'; '.join(_reasons(need, on_queue)) or 'none checked it'}"
        else:
            seen = f"; no worker on queue {queue} has advertised in the last {LIVE_S:g} s"
        parts.append(
            f"no worker on queue {queue} can run {need}: start one (prose worker --queues {queue}) with the "
            f'weights in its Hugging Face cache{where} or at that path (docs/service.md, "Workers advertise what they '
            f'run"){seen}'
        )
    return strip_paths("; ".join(parts))


def public_view(caps: Capabilities, now: float | None = None) -> dict:
    """What ``GET /readyz`` shows of a worker: what it runs, not why not, and no server paths."""
    return {
        "name": caps.name,
        "queues": caps.queues,
        "backends": caps.backends,
        "models": [
            {"stage": m.stage, "backend": m.backend, "model": strip_paths(m.model, ())} for m in caps.models if m.ok
        ],
        "vlm_endpoints": caps.vlm_endpoints,
        "device": caps.device.model_dump(),
        "memory_gb": caps.memory_gb,
        "heartbeat_age_s": round((now if now is not None else time.time()) - caps.heartbeat_at, 1),
    }
