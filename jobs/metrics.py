"""Prometheus metrics. The API process measures its own requests; everything measured in worker
processes (stage durations, stage runs, VLM calls) is accumulated in Redis hashes, so one
``GET /metrics`` on any API replica shows the whole service.

Series:
- ``prose_http_request_duration_seconds{method,route,status}`` (histogram, API process);
- ``prose_queue_depth{queue}`` (jobs waiting on each RQ queue), ``prose_workers{queue}``;
- ``prose_stage_duration_seconds{stage}`` (histogram), ``prose_stage_runs_total{stage,outcome}``
  (outcome computed | cached | repeated | redelivered; see :data:`OUTCOMES`);
- ``prose_vlm_request_duration_seconds`` (histogram), ``prose_vlm_errors_total{kind}``, fed by
  :func:`record_vlm` (to be called by the VLM client of the listing / correspondence backends).
"""

from __future__ import annotations

import logging
import math
import time

import redis
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from rq import Queue, Worker

from jobs.keys import STAGE_DURATION, STAGE_RUNS, VLM_DURATION, VLM_ERRORS, reply_text, runs_key
from jobs.queues import QUEUES

log = logging.getLogger("prose.metrics")
BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, math.inf)


def _observe(pipe, key: str, label: str, seconds: float) -> None:
    for b in BUCKETS:
        if seconds <= b:
            pipe.hincrby(key, f"{label}|{b}", 1)
    pipe.hincrby(key, f"{label}|count", 1)
    pipe.hincrbyfloat(key, f"{label}|sum", seconds)


#: How a stage job ended: ``computed``, ``cached`` (its artifact existed for the same inputs and
#: configuration), ``repeated``: the same stage of the same job (and role) had already completed,
#: so this was a second execution, which exactly-once delivery must never produce (the series is
#: always exported, 0 while it holds), or ``redelivered``: the stage job came again after its stage
#: had completed (Redis lost the job's completion, not the stage's), and was not run.
OUTCOMES = ("computed", "cached", "repeated", "redelivered")


def first_completion(conn: redis.Redis, job_id: str, role: str | None, stage: str, ttl_s: int) -> bool:
    """Mark ``stage`` (of ``role``) of ``job_id`` completed; False when it already was (atomic: of
    two concurrent executions exactly one gets True). The mark expires ``ttl_s`` after the last."""
    key = runs_key(job_id)
    with conn.pipeline() as pipe:
        pipe.hsetnx(key, f"{role or 'pair'}/{stage}", repr(time.time()))
        pipe.expire(key, ttl_s)
        first, _ = pipe.execute()
    return bool(first)


def record_stage(conn: redis.Redis, stage: str, seconds: float, outcome: str) -> None:
    """One stage job done: its wall time and its outcome (one of :data:`OUTCOMES`)."""
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown stage outcome {outcome!r}; use one of {OUTCOMES}")
    with conn.pipeline() as pipe:
        _observe(pipe, STAGE_DURATION, stage, seconds)
        pipe.hincrby(STAGE_RUNS, f"{stage}|{outcome}", 1)
        pipe.execute()


def record_vlm(conn: redis.Redis, seconds: float, error_kind: str | None = None) -> None:
    """One VLM request: its latency and, when it failed, the error kind (timeout, http_5xx, ...)."""
    with conn.pipeline() as pipe:
        _observe(pipe, VLM_DURATION, "all", seconds)
        if error_kind:
            pipe.hincrby(VLM_ERRORS, error_kind, 1)
        pipe.execute()


def stage_runs(conn: redis.Redis, stage: str) -> dict[str, int]:
    """``outcome -> count`` of ``stage``'s runs (every outcome of :data:`OUTCOMES`, 0 when none)."""
    return {**dict.fromkeys(OUTCOMES, 0), **_stage_counts(conn.hgetall(STAGE_RUNS)).get(stage, {})}


def _stage_counts(raw: dict) -> dict[str, dict[str, int]]:
    """``stage -> outcome -> count`` from the stage-runs hash."""
    out: dict[str, dict[str, int]] = {}
    for k, v in raw.items():
        stage, outcome = reply_text(k).split("|")
        out.setdefault(stage, {})[outcome] = int(v)
    return out


def _histograms(raw: dict[bytes | str, bytes | str]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for k, v in raw.items():
        label, field = reply_text(k).rsplit("|", 1)
        h = out.setdefault(label, {"buckets": {}, "count": 0, "sum": 0.0})
        if field == "count":
            h["count"] = int(v)
        elif field == "sum":
            h["sum"] = float(v)
        else:
            h["buckets"][float(field)] = int(v)
    return out


def _hist_family(name: str, doc: str, label_names: list[str], hists: dict[str, dict]) -> HistogramMetricFamily:
    fam = HistogramMetricFamily(name, doc, labels=label_names)
    for label, h in sorted(hists.items()):
        buckets = [("+Inf" if math.isinf(b) else repr(b), h["buckets"].get(b, 0)) for b in BUCKETS]
        fam.add_metric([label] if label_names else [], buckets, h["sum"])
    return fam


class RedisCollector:
    """Reads the Redis-side series at scrape time; a Redis outage drops them, not the scrape."""

    def __init__(self, conn_factory, queues: tuple[str, ...] = QUEUES):
        self.conn_factory = conn_factory
        self.queues = queues

    def collect(self):
        try:
            yield from self._collect(self.conn_factory())
        except redis.RedisError as exc:
            log.warning("metrics: Redis unavailable (%s); queue and stage series omitted", exc)

    def _collect(self, conn: redis.Redis):
        depth = GaugeMetricFamily("prose_queue_depth", "Jobs waiting on each queue.", labels=["queue"])
        workers = GaugeMetricFamily("prose_workers", "Workers listening on each queue.", labels=["queue"])
        all_workers = Worker.all(connection=conn)
        for name in self.queues:
            depth.add_metric([name], Queue(name, connection=conn).count)
            workers.add_metric([name], sum(name in w.queue_names() for w in all_workers))
        runs = CounterMetricFamily(
            "prose_stage_runs",
            "Stage jobs done: computed, reused from the store (cached), a repeated execution (must stay 0), "
            "or a delivery after the stage completed, not run (redelivered).",
            labels=["stage", "outcome"],
        )
        for stage, counts in sorted(_stage_counts(conn.hgetall(STAGE_RUNS)).items()):
            for outcome in OUTCOMES:
                runs.add_metric([stage, outcome], counts.get(outcome, 0))
        errors = CounterMetricFamily("prose_vlm_errors", "Failed VLM requests by kind.", labels=["kind"])
        for k, v in sorted(conn.hgetall(VLM_ERRORS).items()):
            errors.add_metric([reply_text(k)], int(v))
        vlm = _histograms(conn.hgetall(VLM_DURATION))
        yield depth
        yield workers
        yield _hist_family(
            "prose_stage_duration_seconds", "Stage job wall time.", ["stage"], _histograms(conn.hgetall(STAGE_DURATION))
        )
        yield runs
        yield _hist_family(
            "prose_vlm_request_duration_seconds",
            "VLM request latency.",
            [],
            vlm or {"all": {"buckets": {}, "count": 0, "sum": 0.0}},
        )
        yield errors
