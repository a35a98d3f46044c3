"""Prometheus metrics. The API process measures its own requests; everything measured in worker
processes (stage durations, stage runs, VLM calls) is accumulated in Redis hashes, so one
``GET /metrics`` on any API replica shows the whole service.

Series:
- ``prose_http_request_duration_seconds{method,route,status}`` (histogram, API process);
- ``prose_queue_depth{queue}`` (jobs waiting on each RQ queue), ``prose_workers{queue}``;
- ``prose_stage_duration_seconds{stage}`` (histogram), ``prose_stage_runs_total{stage,outcome}``
  (outcome computed | cached);
- ``prose_vlm_request_duration_seconds`` (histogram), ``prose_vlm_errors_total{kind}``, fed by
  :func:`record_vlm` (to be called by the VLM client of the listing / correspondence backends).
"""

from __future__ import annotations

import logging
import math

import redis
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from rq import Queue, Worker

from jobs.keys import STAGE_DURATION, STAGE_RUNS, VLM_DURATION, VLM_ERRORS, reply_text
from jobs.queues import QUEUES

log = logging.getLogger("prose.metrics")
BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, math.inf)


def _observe(pipe, key: str, label: str, seconds: float) -> None:
    for b in BUCKETS:
        if seconds <= b:
            pipe.hincrby(key, f"{label}|{b}", 1)
    pipe.hincrby(key, f"{label}|count", 1)
    pipe.hincrbyfloat(key, f"{label}|sum", seconds)


def record_stage(conn: redis.Redis, stage: str, seconds: float, cached: bool) -> None:
    with conn.pipeline() as pipe:
        _observe(pipe, STAGE_DURATION, stage, seconds)
        pipe.hincrby(STAGE_RUNS, f"{stage}|{'cached' if cached else 'computed'}", 1)
        pipe.execute()


def record_vlm(conn: redis.Redis, seconds: float, error_kind: str | None = None) -> None:
    """One VLM request: its latency and, when it failed, the error kind (timeout, http_5xx, ...)."""
    with conn.pipeline() as pipe:
        _observe(pipe, VLM_DURATION, "all", seconds)
        if error_kind:
            pipe.hincrby(VLM_ERRORS, error_kind, 1)
        pipe.execute()


def stage_runs(conn: redis.Redis, stage: str) -> dict[str, int]:
    raw = conn.hgetall(STAGE_RUNS)
    out = {"computed": 0, "cached": 0}
    for k, v in raw.items():
        name, outcome = reply_text(k).split("|")
        if name == stage:
            out[outcome] = int(v)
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
            "prose_stage_runs", "Stage jobs done, computed or reused from the store.", labels=["stage", "outcome"]
        )
        for k, v in sorted(conn.hgetall(STAGE_RUNS).items()):
            runs.add_metric(reply_text(k).split("|"), int(v))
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
