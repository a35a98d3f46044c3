"""The dependencies of the routes (``Annotated[..., Depends(...)]``) and the resources behind them.

:func:`lifespan` opens the app's Redis clients at startup and closes them at shutdown; every
request reaches them through :class:`Resources` (the lifespan state):

- one ``redis.asyncio`` client for the records, the rate limit and idempotency keys (the poll
  path stays on the event loop);
- one connection of its own for the poll's HMGET (:mod:`jobs.poll_connection`: pipelined, no
  pool), except on a TLS URL, where the poll uses the client above;
- one synchronous client for RQ (enqueueing, cancelling, listing workers), which has no async
  API; it is only used in the thread pool.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from dataclasses import dataclass
from typing import Annotated, Any

import redis
import redis.asyncio as aredis
from fastapi import Depends, FastAPI, Request
from prometheus_client import CollectorRegistry

from jobs.keys import rate_key
from jobs.metrics import RedisCollector
from jobs.poll_connection import PollConnection
from jobs.records import AsyncJobRecords, JobRecord
from jobs.settings import Settings
from jobs.store import LocalStore
from service.access_log import AccessLogFilter
from service.problems import ProblemError

ANONYMOUS = "anonymous"
#: Keyword arguments of both clients' ``from_url`` (passed on to their connection pools).
_CLIENT_OPTIONS: dict[str, Any] = {"socket_connect_timeout": 2, "socket_timeout": 10, "health_check_interval": 10}
#: The synchronous client class (inside :class:`Resources`, ``redis`` names its async client field).
_SyncRedis = redis.Redis


@dataclass(frozen=True)
class Resources:
    settings: Settings
    store: LocalStore
    metrics: CollectorRegistry
    redis: aredis.Redis  # records, rate limit, idempotency keys
    queue_conn: _SyncRedis  # RQ, synchronous: thread pool only
    records: AsyncJobRecords


def lifespan(
    settings: Settings, metrics: CollectorRegistry
) -> Callable[[FastAPI], AbstractAsyncContextManager[dict[str, Any]]]:
    """The app's lifespan handler: opens the clients (they connect on first use), registers the
    Redis-side metrics and filters the server's access log (``PROSE_ACCESS_LOG``,
    :mod:`service.access_log`); refuses to start without ``PROSE_REDIS_URL``."""

    @asynccontextmanager
    async def run(app: FastAPI) -> AsyncIterator[dict[str, Any]]:
        if not settings.redis_url:
            raise RuntimeError("PROSE_REDIS_URL is not set: run `prose serve` (it starts an embedded Redis) or set it")
        async_conn = aredis.Redis.from_url(settings.redis_url, **_CLIENT_OPTIONS)
        queue_conn = redis.Redis.from_url(settings.redis_url, **_CLIENT_OPTIONS)
        poll_conn = PollConnection.for_url(
            settings.redis_url, _CLIENT_OPTIONS["socket_connect_timeout"], _CLIENT_OPTIONS["socket_timeout"]
        )
        collector = RedisCollector(lambda: queue_conn)
        metrics.register(collector)
        access, access_filter = logging.getLogger("uvicorn.access"), AccessLogFilter(settings.access_log)
        access.addFilter(access_filter)
        try:
            yield {
                "resources": Resources(
                    settings,
                    LocalStore(settings.store_dir),
                    metrics,
                    async_conn,
                    queue_conn,
                    AsyncJobRecords(async_conn, settings.job_ttl_s, poll_conn),
                )
            }
        finally:
            access.removeFilter(access_filter)
            metrics.unregister(collector)
            if poll_conn is not None:
                poll_conn.close()
            await async_conn.aclose()
            queue_conn.close()

    return run


async def resources(request: Request) -> Resources:
    # async, as every dependency here: FastAPI runs a plain ``def`` dependency in the thread pool,
    # a hop per dependency per request (the poll path's largest cost before)
    return request.state.resources


ResourcesDep = Annotated[Resources, Depends(resources)]


async def settings(res: ResourcesDep) -> Settings:
    return res.settings


async def store(res: ResourcesDep) -> LocalStore:
    return res.store


async def async_redis(res: ResourcesDep) -> aredis.Redis:
    return res.redis


async def queue_conn(res: ResourcesDep) -> redis.Redis:
    return res.queue_conn


async def records(res: ResourcesDep) -> AsyncJobRecords:
    return res.records


SettingsDep = Annotated[Settings, Depends(settings)]
StoreDep = Annotated[LocalStore, Depends(store)]
RedisDep = Annotated[aredis.Redis, Depends(async_redis)]
QueueDep = Annotated[redis.Redis, Depends(queue_conn)]
RecordsDep = Annotated[AsyncJobRecords, Depends(records)]


def _key_digest(key: str | None, accepted: frozenset[str], header: str = "X-API-Key") -> str:
    """SHA-256 hex of ``key`` when it is one of ``accepted``; 401 otherwise."""
    if not key:
        raise ProblemError(401, "unauthorized", f"missing {header} header", {"WWW-Authenticate": "ApiKey"})
    digest = hashlib.sha256(key.encode()).hexdigest()
    if digest not in accepted:
        raise ProblemError(401, "unauthorized", "invalid API key", {"WWW-Authenticate": "ApiKey"})
    return digest


def owner_of(api_key: str | None, settings: Settings) -> str:
    """The tenant of a request sending ``api_key`` (X-API-Key): the key's hash prefix, or
    'anonymous' when auth is off; 401 (ProblemError) for a missing or unknown key."""
    if not settings.api_key_hashes:
        return ANONYMOUS
    return "key_" + _key_digest(api_key, settings.api_key_hashes)[:16]


async def owner(request: Request, settings: SettingsDep) -> str:
    """The tenant of the request (:func:`owner_of`)."""
    return owner_of(request.headers.get("x-api-key"), settings)


Owner = Annotated[str, Depends(owner)]


async def metrics_reader(request: Request, settings: SettingsDep) -> None:
    """A scraper of ``/metrics``: a key of PROSE_METRICS_KEYS (else an API key), sent as X-API-Key
    or ``Authorization: Bearer`` (what Prometheus' ``authorization`` setting sends); open when no
    key is configured."""
    if not settings.metrics_key_hashes:
        return
    key = request.headers.get("x-api-key")
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if not key and scheme.lower() == "bearer":
        key = token.strip()
    _key_digest(key, settings.metrics_key_hashes, "X-API-Key or Authorization: Bearer")


MetricsReader = Annotated[None, Depends(metrics_reader)]


async def submitter(request: Request, owner: Owner, settings: SettingsDep, conn: RedisDep) -> str:
    """The owner of a submission, counted against ``PROSE_RATE_LIMIT_PER_MINUTE`` (429 beyond)."""
    limit = settings.rate_limit_per_minute
    if limit:
        who = owner if owner != ANONYMOUS else f"ip:{request.client.host if request.client else '-'}"
        key = rate_key(who, int(time.time() // 60))
        async with conn.pipeline() as pipe:
            pipe.incr(key)
            pipe.expire(key, 120)
            count, _ = await pipe.execute()
        if count > limit:
            wait = int(60 - time.time() % 60) + 1
            raise ProblemError(
                429,
                "rate-limited",
                f"more than {limit} submissions per minute; retry later",
                {"Retry-After": str(wait)},
            )
    return owner


Submitter = Annotated[str, Depends(submitter)]


def not_found(kind: str, job_id: str) -> ProblemError:
    """The 404 of an unknown, expired or another tenant's job or scan: the same detail for all,
    so ids cannot be probed."""
    return ProblemError(404, "not-found", f"{'scan' if kind == 'scan' else 'job'} {job_id!r} not found")


async def _owned(records: AsyncJobRecords, job_id: str, owner: str, kind: str) -> JobRecord:
    """The record of ``job_id`` when it is the caller's ``kind`` (else :func:`not_found`)."""
    rec = await records.get(job_id)
    if rec is None or rec.owner != owner or rec.kind != kind:
        raise not_found(kind, job_id)
    return rec


async def owned_job(job_id: str, owner: Owner, records: RecordsDep) -> JobRecord:
    return await _owned(records, job_id, owner, "registration")


async def owned_scan(scan_id: str, owner: Owner, records: RecordsDep) -> JobRecord:
    return await _owned(records, scan_id, owner, "scan")


OwnedJob = Annotated[JobRecord, Depends(owned_job)]
OwnedScan = Annotated[JobRecord, Depends(owned_scan)]
