"""The hand-off of a finished stage's dependents to their queue (workers.ready), with real Redis
and real RQ workers.

The race: RQ moves each ready dependent onto its queue in a transaction that WATCHes the queue's
whole ready registry, and gives up (leaving the job ``ready_to_enqueue`` for a maintenance pass
10 minutes later) when anything changed that registry meanwhile, such as another worker handing
over a dependent of its own on the same queue. The tests make that other worker's write happen
exactly between the WATCH and the EXEC, so they are deterministic.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time

import pytest
import redis
from rq import Queue
from rq.job import Job, JobStatus
from rq.registry import ReadyJobRegistry
from rq.serializers import JSONSerializer

from tests.service.conftest import ROOT
from workers.pool import WorkerPool
from workers.ready import sweep_stalled
from workers.worker import make_worker

NOOP = "time.sleep"  # a real importable function: time.sleep(0) does nothing


def _queue(conn, name: str) -> Queue:
    return Queue(name, connection=conn, serializer=JSONSerializer)


def _status(conn, job_id: str) -> str:
    return Job.fetch(job_id, connection=conn, serializer=JSONSerializer).get_status()


@pytest.fixture
def concurrent_handoff(conn, redis_url, monkeypatch):
    """While RQ moves ``target`` from a ready registry onto its queue (after its WATCH, before its
    EXEC), another client hands a dependent of its own to the same ready registry once, as a
    second worker finishing a job at the same moment does. Returns a setter for ``target``."""
    other = redis.Redis.from_url(redis_url)
    state = {"target": None, "fired": 0}
    original = redis.client.Pipeline.hget

    def hget(self, name, key, *args, **kwargs):
        target = state["target"]
        if self.watching and target and name == Job.key_for(target) and key == "status" and not state["fired"]:
            state["fired"] += 1
            origin = Job.fetch(target, connection=other, serializer=JSONSerializer).origin
            other.zadd(ReadyJobRegistry(origin, connection=other).key, {"other-workers-dependent": time.time()})
            other.zrem(ReadyJobRegistry(origin, connection=other).key, "other-workers-dependent")
        return original(self, name, key, *args, **kwargs)

    monkeypatch.setattr(redis.client.Pipeline, "hget", hget)

    def arm(target: str) -> dict:
        state["target"] = target
        return state

    return arm


def test_dependent_enqueued_despite_a_concurrent_handoff(conn, concurrent_handoff):
    """A gpu worker finishes the dependency while another worker hands over a gpu dependent of its
    own: the dependent still runs in the same burst (RQ alone leaves it ready_to_enqueue)."""
    gpu = _queue(conn, "gpu")
    parent = gpu.enqueue(NOOP, args=(0,), job_id="decode-src")
    child = gpu.enqueue(NOOP, args=(0,), job_id="geometry-src", depends_on=parent.id)
    assert _status(conn, child.id) == JobStatus.DEFERRED
    state = concurrent_handoff(child.id)
    worker = make_worker(conn, ["gpu"], name="test-gpu")
    worker.work(burst=True, with_scheduler=False)
    assert state["fired"] == 1  # the concurrent write did land inside the hand-off's transaction
    assert _status(conn, parent.id) == JobStatus.FINISHED
    assert _status(conn, child.id) == JobStatus.FINISHED
    assert conn.zcard(ReadyJobRegistry("gpu", connection=conn).key) == 0
    assert gpu.count == 0


def test_dependent_on_another_queue_enqueued_despite_a_concurrent_handoff(conn, concurrent_handoff):
    """The evidence's shape: a vlm-queue job finishes (SimpleWorker), its dependent is on gpu."""
    parent = _queue(conn, "vlm").enqueue(NOOP, args=(0,), job_id="listing-src")
    child = _queue(conn, "gpu").enqueue(NOOP, args=(0,), job_id="segmentation-src", depends_on=parent.id)
    state = concurrent_handoff(child.id)
    make_worker(conn, ["vlm"], name="test-vlm").work(burst=True, with_scheduler=False)
    assert state["fired"] == 1
    assert _status(conn, child.id) == JobStatus.QUEUED
    assert _queue(conn, "gpu").get_job_ids() == [child.id]


def _stuck_ready(conn, concurrent_handoff, queue: str = "gpu") -> Job:
    """A dependent on ``queue`` left ready_to_enqueue by RQ's own hand-off (a plain Queue)."""
    q = _queue(conn, queue)
    parent = q.enqueue(NOOP, args=(0,), job_id="parent")
    child = q.enqueue(NOOP, args=(0,), job_id="child", depends_on=parent.id)
    concurrent_handoff(child.id)
    with conn.pipeline() as pipe:
        pipe.watch(parent.dependents_key)
        moved = q.move_dependents_to_ready(parent, pipeline=pipe)
        pipe.execute()
    assert moved == {queue: [child.id]}
    q.ready_job_registry.enqueue_jobs([child.id])  # RQ's step 2: skips the contended job
    assert _status(conn, child.id) == JobStatus.READY_TO_ENQUEUE and q.get_job_ids() == [parent.id]
    return child


def test_sweep_enqueues_a_ready_job_left_behind(conn, concurrent_handoff, caplog):
    child = _stuck_ready(conn, concurrent_handoff)
    assert sweep_stalled(conn, min_age_s=60) == []  # younger than min_age: the hand-off may still run
    with caplog.at_level(logging.WARNING, logger="prose.worker"):
        assert sweep_stalled(conn, min_age_s=0) == [child.id]
    assert _status(conn, child.id) == JobStatus.QUEUED
    assert _queue(conn, "gpu").get_job_ids() == ["parent", child.id]
    assert f"stage jobs ['{child.id}'] had finished dependencies but were not on their queue" in caplog.text
    assert sweep_stalled(conn, min_age_s=0) == []  # enqueued once, not twice
    assert _queue(conn, "gpu").get_job_ids() == ["parent", child.id]


def test_sweep_enqueues_a_deferred_job_whose_dependencies_finished(conn):
    cpu, gpu = _queue(conn, "cpu"), _queue(conn, "gpu")
    done = cpu.enqueue(NOOP, args=(0,), job_id="decode")
    running = cpu.enqueue(NOOP, args=(0,), job_id="decode-other")
    ready = gpu.enqueue(NOOP, args=(0,), job_id="geometry", depends_on=done.id)
    waiting = gpu.enqueue(NOOP, args=(0,), job_id="geometry-other", depends_on=[done.id, running.id])
    done.set_status(JobStatus.FINISHED)  # finished, but its dependents were never handed over
    assert sweep_stalled(conn, min_age_s=0) == [ready.id]
    assert _status(conn, ready.id) == JobStatus.QUEUED and gpu.get_job_ids() == [ready.id]
    assert _status(conn, waiting.id) == JobStatus.DEFERRED  # one dependency still queued: untouched
    assert sweep_stalled(conn, min_age_s=0) == []


def _wait_status(conn, job_id: str, status: str, proc_ok, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while _status(conn, job_id) != status and time.monotonic() < deadline:
        proc_ok()
        time.sleep(0.2)


def _stop(proc: subprocess.Popen) -> None:
    """RQ's warm shutdown, then its cold one (a second SIGTERM) for a worker idle in its dequeue."""
    proc.terminate()
    try:
        proc.wait(2)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_gpu_worker_process_sweeps_stalled_jobs(conn, redis_url, concurrent_handoff, tmp_path):
    """A `prose worker --queues gpu` process (non-forking) runs the stall sweep over every queue.
    The stuck job is on the cpu queue, which this worker's own RQ maintenance never cleans."""
    child = _stuck_ready(conn, concurrent_handoff, queue="cpu")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_REDIS_URL": redis_url}
    log_path = tmp_path / "worker.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "workers.worker", "--queues", "gpu", "--name", "test-sweep"],
        env=env,
        stdout=open(log_path, "wb"),
        stderr=subprocess.STDOUT,
    )

    def alive() -> None:
        assert proc.poll() is None, log_path.read_text()

    try:
        _wait_status(conn, child.id, JobStatus.QUEUED, alive)
    finally:
        _stop(proc)
    assert _status(conn, child.id) == JobStatus.QUEUED, log_path.read_text()
    assert _queue(conn, "cpu").get_job_ids() == ["parent", child.id]
    assert f"stall sweep: stage jobs ['{child.id}']" in log_path.read_text()


def test_worker_pool_sweeps_stalled_jobs(conn, redis_url, concurrent_handoff, tmp_path):
    """The pool's watch loop sweeps too (here its only worker forks, so has no sweep of its own;
    the stuck job is on the gpu queue, which that worker's RQ maintenance never cleans)."""
    child = _stuck_ready(conn, concurrent_handoff, queue="gpu")
    pool = WorkerPool(redis_url, [["cpu"]], env={"PYTHONPATH": str(ROOT)}, log_dir=tmp_path / "logs").start()
    try:
        _wait_status(conn, child.id, JobStatus.QUEUED, lambda: None, timeout=20)
    finally:
        pool.stop()
    assert _status(conn, child.id) == JobStatus.QUEUED
    assert _queue(conn, "gpu").get_job_ids() == ["parent", child.id]


def test_sweep_never_enqueues_a_deferred_job_handed_off_meanwhile(conn, redis_url, monkeypatch):
    """Issue 13's double runs: D waits for A and B. A finished earlier, and its dependents set still
    names D (RQ takes D out of a parent's set only when that parent's hand-off moves D). The sweep
    sees D deferred, then, as it checks the dependencies, B finishes, B's hand-off enqueues D and a
    worker starts it. The sweep must not enqueue D a second time."""
    cpu = _queue(conn, "cpu")
    a = cpu.enqueue(NOOP, args=(0,), job_id="fusion-reference")
    b = cpu.enqueue(NOOP, args=(0,), job_id="fusion-source")
    d = cpu.enqueue(NOOP, args=(0,), job_id="correspondence", depends_on=[a.id, b.id])
    conn.delete(cpu.key)  # both taken by workers
    a.set_status(JobStatus.FINISHED)  # its hand-off found D still waiting for B: D stays in its set
    assert conn.sismember(a.dependents_key, d.id) and _status(conn, d.id) == JobStatus.DEFERRED
    other = redis.Redis.from_url(redis_url)
    fired = []
    original = redis.client.Pipeline.hget

    def hget(self, name, key, *args, **kwargs):
        if name == b.key and key == "status" and not fired:  # the sweep checks B: B finishes now
            fired.append(True)
            parent = Job.fetch(b.id, connection=other, serializer=JSONSerializer)
            parent.set_status(JobStatus.FINISHED)
            assert _queue(other, "cpu").enqueue_dependents(parent) == {"cpu": [d.id]}
            assert other.lpop(cpu.key) == d.id.encode()  # a worker dequeues D and starts it
            Job.fetch(d.id, connection=other, serializer=JSONSerializer).set_status(JobStatus.STARTED)
        return original(self, name, key, *args, **kwargs)

    monkeypatch.setattr(redis.client.Pipeline, "hget", hget)
    assert sweep_stalled(conn, min_age_s=0, stranded=None) == []
    assert fired
    assert _status(conn, d.id) == JobStatus.STARTED  # still the worker's: not enqueued again
    assert cpu.count == 0 and conn.zcard(ReadyJobRegistry("cpu", connection=conn).key) == 0
