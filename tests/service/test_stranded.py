"""Stage jobs stranded by a Redis restart between a worker's dequeue and the job's start, with real
Redis and real RQ workers (workers.ready.ProseQueue, workers.stranded).

The failure: a worker's BLMOVE takes job A off the queue list (into ``<queue>:intermediate``),
Redis stops before the worker has fetched A, the fetch fails; RQ's worker then dequeues again and
runs B, while A stays ``queued`` in the intermediate list. The first test makes that happen
exactly: the worker is SIGSTOPped while blocked in BLMOVE, so A is moved for it but it reads the
reply only after Redis has gone.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import redis
from rq import Queue, Worker
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

from service.redis_embedded import EmbeddedRedis
from tests.service.conftest import ROOT
from workers.pool import WorkerPool
from workers.stranded import StrandedTracker, find_stranded

NOOP = "time.sleep"


@pytest.fixture(scope="module")
def red(tmp_path_factory):
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    r = EmbeddedRedis(tmp_path_factory.mktemp("stranded") / "redis")
    r.start()
    yield r
    r.stop()


@pytest.fixture
def conn(red):
    c = redis.Redis.from_url(red.url)
    c.flushdb()
    return c


def _queue(conn, name: str = "cpu") -> Queue:
    return Queue(name, connection=conn, serializer=JSONSerializer)


def _status(conn, job_id: str) -> str:
    return Job.fetch(job_id, connection=conn, serializer=JSONSerializer).get_status()


def _wait(cond, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {timeout} s")
        time.sleep(0.05)


def test_worker_runs_the_job_it_dequeued_when_redis_restarted(red, conn, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_REDIS_URL": red.url}
    log_path = tmp_path / "worker.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "workers.worker", "--queues", "cpu", "--name", "test-restart"],
        env=env,
        stdout=open(log_path, "wb"),
        stderr=subprocess.STDOUT,
    )
    try:
        _wait(
            lambda: any(w.name == "test-restart" and w.get_state() == "idle" for w in Worker.all(connection=conn)),
            "the worker did not register",
        )
        time.sleep(0.3)  # in its BLMOVE now
        os.kill(proc.pid, signal.SIGSTOP)
        q = _queue(conn)
        a = q.enqueue(NOOP, args=(0,), job_id="decode-reference")
        b = q.enqueue(NOOP, args=(0,), job_id="decode-source")
        inter = q.intermediate_queue_key
        _wait(lambda: conn.lrange(inter, 0, -1) == [a.id.encode()], "Redis did not serve the blocked BLMOVE")
        red.stop()  # clean stop: the AOF keeps A in the intermediate list, B on the queue
        os.kill(proc.pid, signal.SIGCONT)  # the worker reads A's id, then its fetch finds no Redis
        time.sleep(6.0)  # longer than redis-py's own retries (10, 10 ms doubling to 1 s, jittered)
        red.start()
        conn = redis.Redis.from_url(red.url)
        _wait(
            lambda: _status(conn, b.id) == JobStatus.FINISHED and _status(conn, a.id) == JobStatus.FINISHED,
            f"A and B did not both finish: A {_status(conn, a.id)}, B {_status(conn, b.id)}, "
            f"intermediate {conn.lrange(inter, 0, -1)}; log:\n{log_path.read_text()}",
        )
    finally:
        os.kill(proc.pid, signal.SIGCONT)
        proc.terminate()
        try:
            proc.wait(2)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = log_path.read_text()
    assert f"dequeued job {a.id} from rq:queue:cpu, then lost Redis" in text
    assert "running it" in text
    assert text.index(f"cpu: time.sleep(0) ({a.id})") < text.index(f"cpu: time.sleep(0) ({b.id})")  # A first
    assert conn.llen(inter) == 0


def _strand_in_intermediate(conn, queue: str = "cpu") -> list[Job]:
    """Two queued jobs; the first moved into the intermediate list as a dropped worker leaves it."""
    q = _queue(conn, queue)
    jobs = [q.enqueue(NOOP, args=(0,), job_id=f"{queue}-{i}") for i in range(2)]
    assert conn.lmove(q.key, q.intermediate_queue_key) == jobs[0].id.encode()
    return jobs


def test_sweep_requeues_a_job_left_in_the_intermediate_list(conn, caplog):
    a, b = _strand_in_intermediate(conn)
    enqueued = conn.hget(a.key, "enqueued_at")
    assert find_stranded(conn) == {a.id: ("cpu", enqueued)}
    tracker = StrandedTracker(min_age_s=0.2, every_s=0)
    assert tracker.sweep(conn) == []  # first sighting: a worker may be starting it right now
    assert tracker.sweep(conn) == []  # seen for less than min_age_s
    time.sleep(0.25)
    with caplog.at_level(logging.WARNING, logger="prose.worker"):
        assert tracker.sweep(conn) == [a.id]
    assert f"stranded-job sweep: stage jobs ['{a.id}'] were queued but on no queue list" in caplog.text
    q = _queue(conn)
    assert q.get_job_ids() == [a.id, b.id] and conn.llen(q.intermediate_queue_key) == 0
    assert _status(conn, a.id) == JobStatus.QUEUED
    assert conn.hget(a.key, "enqueued_at") != enqueued  # a new enqueue: other sweepers' sightings are void
    assert tracker.sweep(conn) == [] and tracker.sweep(conn) == []  # requeued once, not twice
    assert q.get_job_ids() == [a.id, b.id]


def test_sweep_forgets_sightings_across_a_gap(conn):
    """Sweeps that stopped for a while (Redis was down) start their sightings over: a worker that
    held its dequeued job through the outage starts it within a second of Redis answering, before
    a second sighting can put the job back on its queue (which would run it twice)."""
    a, _ = _strand_in_intermediate(conn)
    tracker = StrandedTracker(min_age_s=0.2, every_s=0, max_gap_s=0.5)
    assert tracker.sweep(conn) == []
    time.sleep(0.6)  # no sweep for longer than max_gap_s
    assert tracker.sweep(conn) == []  # seen "long ago", but across the gap: a first sighting again
    time.sleep(0.25)
    assert tracker.sweep(conn) == [a.id]


def test_sweep_requeues_a_queued_job_in_no_list(conn):
    """A worker on several queues dequeues with BLPOP (no intermediate copy): the job is in no list."""
    gpu = _queue(conn, "gpu")
    job = gpu.enqueue(NOOP, args=(0,), job_id="geometry-source")
    assert conn.lpop(gpu.key) == job.id.encode()
    tracker = StrandedTracker(min_age_s=0, every_s=0)
    assert tracker.sweep(conn) == []
    assert tracker.sweep(conn) == [job.id]
    assert gpu.get_job_ids() == [job.id]


def test_sweep_leaves_started_finished_and_requeued_jobs_alone(conn):
    a, b = _strand_in_intermediate(conn)
    tracker = StrandedTracker(min_age_s=0, every_s=0)
    assert tracker.sweep(conn) == []
    a.set_status(JobStatus.STARTED)  # the worker did start it (between the sightings)
    assert tracker.sweep(conn) == [] and find_stranded(conn) == {}
    a.set_status(JobStatus.QUEUED)
    conn.hset(a.key, "enqueued_at", "2026-01-01T00:00:00.000000Z")  # a later enqueue of the same id
    assert tracker.sweep(conn) == []  # a new sighting, not the old one
    assert tracker.sweep(conn) == [a.id]
    done = _queue(conn).enqueue(NOOP, args=(0,), job_id="done")
    conn.lrem(_queue(conn).key, 0, done.id)
    done.set_status(JobStatus.FINISHED)
    assert tracker.sweep(conn) == [] and tracker.sweep(conn) == []
    assert _queue(conn).get_job_ids() == [a.id, b.id]


def test_worker_pool_sweep_runs_a_stranded_job(red, conn, tmp_path):
    """End to end: the pool's watch loop requeues the stranded job and its worker runs it."""
    a, b = _strand_in_intermediate(conn)
    pool = WorkerPool(red.url, [["cpu"]], env={"PYTHONPATH": str(ROOT)}, log_dir=tmp_path / "logs").start()
    try:
        _wait(lambda: _status(conn, a.id) == JobStatus.FINISHED, "the stranded job did not run", timeout=30)
    finally:
        pool.stop()
    assert _status(conn, b.id) == JobStatus.FINISHED
    assert conn.llen(_queue(conn).intermediate_queue_key) == 0
