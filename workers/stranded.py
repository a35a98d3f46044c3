"""Stage jobs stranded between their queue and a worker (a Redis restart, a dropped connection).

A worker on one queue dequeues with BLMOVE (queue list -> ``<queue>:intermediate``), then fetches
the job and marks it started (``prepare_job_execution``, which also removes the intermediate
copy). A worker on several queues dequeues with BLPOP and keeps no copy. When the connection
drops between the move and the start, RQ's worker retries its dequeue and takes the *next* job:
the moved one stays ``queued`` in the intermediate list (RQ's maintenance, every 10 minutes,
then fails it as "stuck") or, after a BLPOP, in no list at all, and nothing runs it.

:class:`StrandedTracker` finds both: a ``queued`` job whose id is in an intermediate list, or in
no list of its queue (found by a SCAN of the job hashes), and puts it back at the front of its
queue, with a warning. Only once the same enqueue (job id and ``enqueued_at``) has been found
stranded at consecutive sweeps spanning ``min_age_s``: a live worker holds a job between its
dequeue and its start for milliseconds (``workers.ready.ProseQueue`` holds one through a Redis
outage, and starts it within a second of Redis answering again: so sightings separated by a gap in
the sweeps, as an outage makes, start over). The move is a transaction that watches the job hash
and both lists, so a worker starting the job meanwhile wins.
"""

from __future__ import annotations

import logging
import threading
import time

from redis import Redis
from redis.exceptions import WatchError
from rq import Queue
from rq.job import JobStatus
from rq.utils import now as rq_now
from rq.utils import utcformat

from jobs.keys import reply_text
from jobs.queues import QUEUES

log = logging.getLogger("prose.worker")

JOB_PREFIX = "rq:job:"


def _queued(conn: Redis, job_ids: list[str]) -> dict[str, tuple[str, bytes]]:
    """``job_id -> (origin, enqueued_at)`` for the jobs of ``job_ids`` whose status is queued."""
    with conn.pipeline(transaction=False) as pipe:
        for job_id in job_ids:
            pipe.hmget(JOB_PREFIX + job_id, "status", "origin", "enqueued_at")
        rows = pipe.execute()
    return {
        job_id: (origin.decode(), enqueued or b"")
        for job_id, (status, origin, enqueued) in zip(job_ids, rows)
        if status is not None and status.decode() == JobStatus.QUEUED and origin is not None
    }


def _scan_job_ids(conn: Redis) -> list[str]:
    """Ids of every RQ job hash (``rq:job:<id>``; the job's other keys are not hashes)."""
    return [key.decode()[len(JOB_PREFIX) :] for key in conn.scan_iter(JOB_PREFIX + "*", count=1000, _type="hash")]


def find_stranded(conn: Redis, queues: tuple[str, ...] = QUEUES) -> dict[str, tuple[str, bytes]]:
    """Queued jobs of ``queues`` that no worker will dequeue: in an intermediate list, or in no
    list. Returns ``job_id -> (queue, enqueued_at)``."""
    on_list: dict[str, set[str]] = {}
    intermediate: list[str] = []
    for name in queues:
        q = Queue(name, connection=conn)
        on_list[name] = {reply_text(x) for x in conn.lrange(q.key, 0, -1)}
        intermediate += [reply_text(x) for x in conn.lrange(q.intermediate_queue_key, 0, -1)]
    candidates = sorted(set(intermediate) | set(_scan_job_ids(conn)))
    return {
        job_id: (origin, enqueued)
        for job_id, (origin, enqueued) in _queued(conn, candidates).items()
        if origin in on_list and job_id not in on_list[origin]
    }


def requeue_stranded(conn: Redis, job_id: str, queue: str, enqueued_at: bytes) -> bool:
    """Put ``job_id`` back at the front of ``queue`` (and out of its intermediate list, with a new
    ``enqueued_at``) if it is still the same stranded enqueue; False when anything changed (a
    worker took it meanwhile)."""
    q = Queue(queue, connection=conn)
    job_key = JOB_PREFIX + job_id
    with conn.pipeline() as pipe:
        try:
            pipe.watch(job_key, q.key, q.intermediate_queue_key)
            status, enqueued = pipe.hmget(job_key, "status", "enqueued_at")
            if (
                reply_text(status or b"") != JobStatus.QUEUED
                or (enqueued or b"") != enqueued_at
                or pipe.lpos(q.key, job_id) is not None
            ):
                pipe.unwatch()
                return False
            pipe.multi()
            pipe.lrem(q.intermediate_queue_key, 0, job_id)
            pipe.lpush(q.key, job_id)
            # a new enqueue: any other sweeper's sighting of the old one no longer matches
            pipe.hset(job_key, "enqueued_at", utcformat(rq_now()))
            pipe.execute()
            return True
        except WatchError:
            return False


class StrandedTracker:
    """Sightings of stranded jobs across sweeps (one tracker per sweeping process).

    ``min_age_s``: how long an enqueue must have been seen stranded before it is put back;
    ``every_s``: the least time between two sweeps (the SCAN reads every job hash); ``max_gap_s``:
    when two successful sweeps are further apart (Redis was down in between, or this process
    stalled), the sightings before the gap are forgotten: a worker holding a job through an outage
    had no chance to start it."""

    def __init__(self, min_age_s: float = 10.0, every_s: float = 2.0, max_gap_s: float | None = None):
        self.min_age_s = min_age_s
        self.every_s = every_s
        self.max_gap_s = max_gap_s if max_gap_s is not None else max(3 * every_s, 5.0)
        self._seen: dict[tuple[str, bytes], float] = {}
        self._last = float("-inf")
        self._last_ok = float("-inf")
        self._lock = threading.Lock()

    def sweep(self, conn: Redis, queues: tuple[str, ...] = QUEUES) -> list[str]:
        """Requeue the jobs stranded since ``min_age_s`` or more; returns their ids."""
        with self._lock:
            now = time.monotonic()
            if now - self._last < self.every_s:
                return []
            self._last = now
            stranded = find_stranded(conn, queues)
            if now - self._last_ok > self.max_gap_s:
                self._seen = {}
            self._last_ok = now
            seen = {(job_id, enq): self._seen.get((job_id, enq), now) for job_id, (_, enq) in stranded.items()}
            self._seen = seen
            moved = [
                job_id
                for job_id, (queue, enq) in stranded.items()
                if seen[(job_id, enq)] < now
                and now - seen[(job_id, enq)] >= self.min_age_s
                and requeue_stranded(conn, job_id, queue, enq)
            ]
            for job_id in moved:
                self._seen.pop((job_id, stranded[job_id][1]), None)
        if moved:
            log.warning(
                "stranded-job sweep: stage jobs %s were queued but on no queue list (dequeued by a "
                "worker whose Redis connection dropped); put them back at the front of their queue",
                moved,
            )
        return moved
