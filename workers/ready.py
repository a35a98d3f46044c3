"""Getting the dependents of finished stage jobs onto their queues.

RQ 3.1 hands a finished job's dependents over in two steps. Inside the job's success transaction,
every dependent whose dependencies are now all met moves to its queue's ``ReadyJobRegistry``
(status ``ready_to_enqueue``). After the commit, ``ReadyJobRegistry.enqueue_jobs`` moves each one
onto the queue list in a transaction that WATCHes the job and the *whole per-queue* ready
registry. A WatchError there is not retried: RQ logs "Ready job ... changed while enqueueing;
skipping for now" and leaves the job to the registry cleanup of its maintenance pass, which runs
every 10 minutes (and not while a worker sits in its blocking dequeue). So two workers handing
dependents to the same queue at the same moment (the cpu worker finishing the source ``decode``
while the gpu worker finishes the reference ``geometry``: both have a ``gpu`` dependent) make one
of them give up, and that stage stays pending while its worker is idle.

- :class:`ProseQueue` (the queue class of our workers) retries that hand-off until each dependent
  has left the ready registry (enqueued by this worker or by anyone else: ``enqueue_jobs`` claims
  each entry under WATCH, so a retry never enqueues a job twice).
- :func:`sweep_stalled` is the safety net, run by the worker pool and by non-forking workers:
  it enqueues ready jobs left in a registry for more than a second and deferred jobs whose
  dependencies have all finished, with a warning naming them, and (:mod:`workers.stranded`)
  queued jobs that a worker dequeued when its Redis connection dropped.

A Redis restart also strands a job inside a dequeue: RQ moves the job id off the queue list
(BLMOVE into the intermediate list), then fetches the job; when that fetch hits the restart, RQ's
worker logs the connection error and dequeues again, taking the *next* job, while the first stays
``queued`` in the intermediate list, run by nobody. :class:`ProseQueue` keeps retrying the fetch of
a job it has moved until Redis answers, so the worker runs that job.

Jobs finish in the order they came (:mod:`jobs.planning`): :meth:`ProseQueue.dequeue_any` takes,
of all the stage jobs waiting on the worker's queues, the one of the earliest job (its rank in
:data:`jobs.keys.STAGE_ORDER`), not the head of the first non-empty queue; unranked jobs (webhook
deliveries) first, ties in queue order, then list order. The choice and the move off the queue
are one Lua script (:data:`_TAKE_FIRST`), so two workers never take the same job; it reads each
waiting id's rank, which costs O(jobs waiting) in Redis per dequeue (a few microseconds each).
Only when every queue is empty does the worker block, as RQ does, and take the first job to
arrive.
"""

from __future__ import annotations

import logging
import random
import time

from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import RedisError, WatchError
from redis.exceptions import TimeoutError as RedisTimeoutError
from rq import Queue
from rq.intermediate_queue import IntermediateQueue
from rq.job import Job, JobStatus
from rq.registry import DeferredJobRegistry, ReadyJobRegistry
from rq.serializers import JSONSerializer, Serializer
from rq.timeouts import BaseDeathPenalty

from jobs.keys import STAGE_ORDER, reply_text
from jobs.queues import QUEUES
from workers.stranded import StrandedTracker

log = logging.getLogger("prose.worker")

#: Hand-off attempts before a dependent is left to :func:`sweep_stalled` (each WatchError means
#: another worker changed the registry meanwhile, so contention clears within a few attempts).
HANDOFF_ATTEMPTS = 50


def _still_ready(conn: Redis, registry: ReadyJobRegistry, job_ids: list[str]) -> list[str]:
    with conn.pipeline(transaction=False) as pipe:
        for job_id in job_ids:
            pipe.zscore(registry.key, job_id)
        scores = pipe.execute()
    return [job_id for job_id, score in zip(job_ids, scores) if score is not None]


def enqueue_ready(queue: Queue, job_ids: list[str], attempts: int = HANDOFF_ATTEMPTS) -> list[str]:
    """Move ``job_ids`` from ``queue``'s ready registry onto the queue, retrying the entries that a
    concurrent change of the registry made RQ skip. Returns the ids still in the registry after
    ``attempts`` (normally none)."""
    registry = queue.ready_job_registry
    pending = list(job_ids)
    for attempt in range(attempts):
        registry.enqueue_jobs(pending)
        pending = _still_ready(queue.connection, registry, pending)
        if not pending:
            if attempt:
                log.info(
                    "queue %s: dependents %s enqueued after %d retries of a contended hand-off",
                    queue.name,
                    list(job_ids),
                    attempt,
                )
            return []
        time.sleep(random.uniform(0, min(0.05, 0.002 * 2**attempt)))
    log.warning(
        "queue %s: dependents %s still not enqueued after %d attempts; the stall sweep will enqueue them",
        queue.name,
        pending,
        attempts,
    )
    return pending


#: Longest wait between two fetches of a dequeued job while Redis does not answer.
FETCH_RETRY_CAP_S = 1.0

#: Take the waiting job of the lowest rank. KEYS[1]: the rank sorted set; KEYS[2..]: the queue
#: lists in the worker's order, then (ARGV[1] == "1") the intermediate list to move the job to,
#: as RQ's LMOVE does for a worker on one queue. Returns {queue key, job id}, or nil.
_TAKE_FIRST = """
local last = #KEYS
if ARGV[1] == '1' then last = last - 1 end
local best_key, best_id, best_rank = nil, nil, nil
for i = 2, last do
  for _, id in ipairs(redis.call('LRANGE', KEYS[i], 0, -1)) do
    local rank = redis.call('ZSCORE', KEYS[1], id)
    rank = rank and tonumber(rank) or -1
    if best_rank == nil or rank < best_rank then best_key, best_id, best_rank = KEYS[i], id, rank end
  end
end
if best_id == nil then return nil end
redis.call('LREM', best_key, 1, best_id)
if ARGV[1] == '1' then redis.call('RPUSH', KEYS[#KEYS], best_id) end
return {best_key, best_id}
"""


def take_first(conn: Redis, queue_keys: list[str]) -> tuple[str, str] | None:
    """(queue key, job id) of the waiting job of the earliest job across ``queue_keys``, taken off
    its queue (into the intermediate list when there is one queue key); None when all are empty."""
    keys = [STAGE_ORDER, *queue_keys]
    single = len(queue_keys) == 1
    if single:
        keys.append(IntermediateQueue.get_intermediate_queue_key(queue_keys[0]))
    reply = conn.eval(_TAKE_FIRST, len(keys), *keys, "1" if single else "0")
    if not reply:
        return None
    key, job_id = reply
    return reply_text(key), reply_text(job_id)


class ProseQueue(Queue):
    """RQ's queue, with a hand-off of ready dependents that does not give up on contention, and a
    dequeue that does not drop a job it has taken off the queue when Redis goes away."""

    @classmethod
    def _fetch_dequeued_job(
        cls,
        connection: Redis,
        queue_key: str,
        job_id: str,
        job_class: type[Job] | None = None,
        serializer: Serializer | str | None = None,
        death_penalty_class: type[BaseDeathPenalty] | None = None,
    ) -> tuple[Job, Queue] | None:
        """RQ's fetch of a job just moved off ``queue_key``, retried (0.1 s doubling to 1 s) while
        Redis is unreachable: the id is already off the queue list, so giving up strands it."""
        delay, failures = 0.1, 0
        while True:
            try:
                found = super()._fetch_dequeued_job(
                    connection, queue_key, job_id, job_class, serializer, death_penalty_class
                )
            except (RedisConnectionError, RedisTimeoutError) as exc:
                if not failures:
                    log.warning(
                        "dequeued job %s from %s, then lost Redis (%s); holding it until Redis answers",
                        job_id,
                        queue_key,
                        exc,
                    )
                failures += 1
                time.sleep(delay)
                delay = min(FETCH_RETRY_CAP_S, 2 * delay)
                continue
            if failures:
                log.info("dequeued job %s fetched after %d failed attempts; running it", job_id, failures)
            return found

    @classmethod
    def dequeue_any(
        cls,
        queues,
        timeout: int | None,
        connection: Redis,
        job_class: type[Job] | None = None,
        serializer: Serializer | str | None = None,
        death_penalty_class: type[BaseDeathPenalty] | None = None,
    ) -> tuple[Job, Queue] | None:
        """The waiting job of the earliest job on ``queues`` (:func:`take_first`); when all are
        empty, RQ's blocking dequeue (``timeout`` None: None at once)."""
        queues = list(queues)
        while True:
            taken = take_first(connection, [q.key for q in queues])
            if taken is None:
                if timeout is None:
                    return None
                return super().dequeue_any(queues, timeout, connection, job_class, serializer, death_penalty_class)
            found = cls._fetch_dequeued_job(connection, *taken, job_class, serializer, death_penalty_class)
            if found is not None:
                return found

    def enqueue_ready_jobs_by_queue(self, job_ids_by_queue_name: dict[str, list[str]]) -> None:
        for name, ids in job_ids_by_queue_name.items():
            target = self.__class__(
                name, connection=self.connection, job_class=self.job_class, serializer=self.serializer
            )
            try:
                enqueue_ready(target, ids)
            except RedisError as exc:
                log.warning(
                    "queue %s: enqueue of ready dependents %s failed (%s); the stall sweep will enqueue them",
                    name,
                    ids,
                    exc,
                )


def _sweep_ready(queue: ProseQueue, cutoff: float) -> list[str]:
    registry = queue.ready_job_registry
    stale = [reply_text(x) for x in queue.connection.zrangebyscore(registry.key, 0, cutoff)]
    if not stale:
        return []
    left = set(enqueue_ready(queue, stale, attempts=5))
    return [job_id for job_id in stale if job_id not in left]


def _all_finished(conn: Redis, job_ids: list[str]) -> bool:
    """Every job of ``job_ids`` exists and has finished (an expired one does not count)."""
    with conn.pipeline(transaction=False) as pipe:
        for job_id in job_ids:
            pipe.hget(Job.key_for(job_id), "status")
        statuses = pipe.execute()
    return bool(job_ids) and all(s is not None and s.decode() == JobStatus.FINISHED for s in statuses)


def _move_deferred(queue: ProseQueue, job: Job) -> bool:
    """Move ``job`` from deferred to ``queue``'s ready registry if it is still deferred and every
    dependency has finished, in one transaction watching the job and its dependencies.

    Not RQ's ``enqueue_dependents`` replayed from a dependency: a parent's dependents set still
    names a child that another parent's hand-off has moved (RQ removes the child only from the set
    of the parent whose hand-off moved it), and RQ moves whatever the set names without checking
    that it is still deferred, so a replay enqueued stages that a worker had just started."""
    conn = queue.connection
    with conn.pipeline() as pipe:
        try:
            pipe.watch(job.key)
            if reply_text(pipe.hget(job.key, "status") or b"") != JobStatus.DEFERRED:
                pipe.unwatch()
                return False
            deps = [Job.key_for(reply_text(x)) for x in pipe.smembers(job.dependencies_key)]
            if not deps:
                pipe.unwatch()
                return False
            pipe.watch(*deps)
            if any(reply_text(pipe.hget(dep, "status") or b"") != JobStatus.FINISHED for dep in deps):
                pipe.unwatch()
                return False
            pipe.multi()
            queue.ready_job_registry.register_jobs([job], pipeline=pipe)
            pipe.execute()
            return True
        except WatchError:  # a hand-off (or another sweep) moved it meanwhile: theirs stands
            return False


def _sweep_deferred(queue: ProseQueue, cutoff: float) -> list[str]:
    """Deferred jobs of ``queue`` (deferred before ``cutoff``) whose dependencies all finished:
    each moved to the ready registry atomically (:func:`_move_deferred`), then enqueued from there
    by the claim-checked hand-off."""
    conn = queue.connection
    ids = [reply_text(x) for x in conn.zrangebyscore(DeferredJobRegistry(queue=queue).key, 0, cutoff)]
    moved: list[str] = []
    for job in filter(None, Job.fetch_many(ids, connection=conn, serializer=queue.serializer)):
        if job.get_status(refresh=False) != JobStatus.DEFERRED or not _all_finished(conn, job.dependency_ids):
            continue
        if _move_deferred(queue, job):
            moved.append(job.id)
    left = set(enqueue_ready(queue, moved, attempts=5)) if moved else set()
    return [job_id for job_id in moved if job_id not in left]


#: The stranded-job sightings of this process's sweeps.
STRANDED = StrandedTracker()


def sweep_stalled(
    conn: Redis, min_age_s: float = 1.0, deferred: bool = True, stranded: StrandedTracker | None = STRANDED
) -> list[str]:
    """Enqueue stage jobs stuck between a finished dependency and their queue: ready jobs left in a
    ready registry for more than ``min_age_s`` and (``deferred``) deferred jobs, deferred more than
    ``min_age_s`` ago, whose dependencies have all finished; then (``stranded``) requeue queued jobs
    on no queue list (see :mod:`workers.stranded`). Returns the ids enqueued."""
    cutoff = time.time() - min_age_s
    found: list[str] = []
    for name in QUEUES:
        queue = ProseQueue(name, connection=conn, serializer=JSONSerializer)
        found += _sweep_ready(queue, cutoff)
        if deferred:
            found += _sweep_deferred(queue, cutoff)
    if found:
        log.warning(
            "stall sweep: stage jobs %s had finished dependencies but were not on their queue; enqueued them now", found
        )
    if stranded is not None:
        found += stranded.sweep(conn)
    return found
