"""The GPU worker (an RQ SimpleWorker, one process for every job) gives the heap's free memory
back after each job, finished or failed (prose.allocator keeps it during a job)."""

from __future__ import annotations

from rq import Queue
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

import workers.worker
from workers.worker import GpuWorker, make_worker


def test_gpu_worker_releases_free_memory_after_each_job(conn, monkeypatch):
    released: list[str] = []
    monkeypatch.setattr(workers.worker, "release_free_memory", lambda: released.append("trim"))
    gpu = Queue("gpu", connection=conn, serializer=JSONSerializer)
    ok = gpu.enqueue("time.sleep", args=(0,), job_id="finishes")
    bad = gpu.enqueue("json.loads", args=("{",), job_id="fails")  # raises JSONDecodeError
    worker = make_worker(conn, ["gpu"], name="test-gpu-memory")
    assert isinstance(worker, GpuWorker)
    worker.work(burst=True, with_scheduler=False)
    statuses = [Job.fetch(j.id, connection=conn, serializer=JSONSerializer).get_status() for j in (ok, bad)]
    assert statuses == [JobStatus.FINISHED, JobStatus.FAILED]
    assert released == ["trim", "trim"]
