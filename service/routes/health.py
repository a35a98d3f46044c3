"""``GET /healthz`` (liveness), ``GET /readyz`` (Redis and a worker on every queue, and what the
workers advertise they can run), ``GET /metrics`` (behind the metrics or API key when set)."""

from __future__ import annotations

import redis
from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from rq import Worker
from starlette.concurrency import run_in_threadpool

from jobs.capabilities import public_view, read_live
from jobs.queues import QUEUES
from service import models
from service.deps import MetricsReader, QueueDep, RedisDep, ResourcesDep
from service.problems import problem_response, responses

router = APIRouter()


def worker_counts(conn: redis.Redis) -> dict[str, int]:
    """Workers listening on each queue (RQ's registry; raises RedisError when Redis is down)."""
    conn.ping()
    workers = Worker.all(connection=conn)
    return {q: sum(q in w.queue_names() for w in workers) for q in QUEUES}


@router.get("/healthz", response_model=models.Health)
async def healthz():
    return {"status": "ok"}


@router.get("/readyz", response_model=models.Ready, responses=responses(503))
async def readyz(conn: QueueDep, aconn: RedisDep):
    try:
        counts = await run_in_threadpool(worker_counts, conn)
        capabilities = [public_view(c) for c in await read_live(aconn)]
    except redis.RedisError as exc:
        return problem_response(503, "not-ready", f"Redis is unreachable: {exc}", "/readyz")
    missing = [q for q, n in counts.items() if n == 0]
    if missing:
        return problem_response(
            503,
            "not-ready",
            f"no worker listens on queue(s) {', '.join(missing)}",
            "/readyz",
            workers=counts,
            capabilities=capabilities,
        )
    return {"status": "ready", "redis": "ok", "workers": counts, "capabilities": capabilities}


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}, **responses(401)},
)
async def metrics(res: ResourcesDep, _: MetricsReader):
    data = await run_in_threadpool(generate_latest, res.metrics)
    return Response(data, media_type=CONTENT_TYPE_LATEST)
