"""Jobs finish in the order they came (jobs.planning, workers.ready.ProseQueue.dequeue_any): a
worker takes the stage job of the earliest job waiting on any of its queues, with real Redis and
(end to end) real workers."""

from __future__ import annotations

from datetime import datetime

import pytest
from rq.intermediate_queue import IntermediateQueue

from jobs.keys import STAGE_ORDER
from tests.service.conftest import start_service, stop_service, variant, wait_workers
from workers.ready import take_first


def test_take_first_follows_the_rank_across_queues(conn):
    """Ranked ids leave in rank order whatever queue and position they wait at; unranked ones
    (a webhook delivery) first; equal ranks in queue order, then list order."""
    gpu, cpu = "rq:queue:gpu", "rq:queue:cpu"
    conn.zadd(STAGE_ORDER, {"j3-decode": 3.0, "j1-fusion": 1.0, "j2-decode": 2.0, "j1-geometry": 1.0, "j2-geo": 2.0})
    conn.rpush(cpu, "j2-decode", "j3-decode", "webhook", "j1-fusion")
    conn.rpush(gpu, "j2-geo", "j1-geometry")
    taken = []
    while (got := take_first(conn, [gpu, cpu])) is not None:
        taken.append(got)
    assert taken == [
        (cpu, "webhook"),
        (gpu, "j1-geometry"),  # rank 1 on the worker's first queue before rank 1 on the second
        (cpu, "j1-fusion"),
        (gpu, "j2-geo"),
        (cpu, "j2-decode"),
        (cpu, "j3-decode"),
    ]
    assert conn.llen(cpu) == conn.llen(gpu) == 0
    # several queues: nothing kept aside (RQ's BLPOP path); one queue: moved to its intermediate list
    assert not conn.exists(IntermediateQueue.get_intermediate_queue_key(cpu))
    conn.rpush(cpu, "j3-decode", "j2-decode")
    assert take_first(conn, [cpu]) == (cpu, "j2-decode")
    assert conn.lrange(IntermediateQueue.get_intermediate_queue_key(cpu), 0, -1) == [b"j2-decode"]
    assert conn.lrange(cpu, 0, -1) == [b"j3-decode"]


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    """The whole service with a single worker serving every queue (hold: 8 s on the next decode)."""
    s = start_service(tmp_path_factory.mktemp("fifo-svc"), workers=[["gpu", "vlm", "cpu"]], hold_s={"decode": 8.0})
    wait_workers(s)
    yield s
    stop_service(s)


def _ran(body: dict) -> list[dict]:
    """The progress entries of the stages that ran (not disabled, not taken from a scan)."""
    return [p for p in body["progress"] if p.get("started_at") and not p.get("skipped") and not p.get("reused")]


def _t(stamp: str) -> datetime:
    return datetime.fromisoformat(stamp.replace("Z", "+00:00"))


def test_jobs_finish_in_the_order_they_came(one_worker, pair):
    """Three jobs submitted back to back while the only worker is busy with the first job's first
    stage: every stage of job 1 finishes before any stage of job 2 starts, and so on. Without the
    ranks, job 2's decodes (queued at submission) run before job 1's fusion and registration,
    which reach the cpu queue behind them."""
    one_worker.arm("decode")
    with one_worker.client() as c:
        ids = []
        for i in range(3):
            r = c.post("/register", files=variant(pair, f"fifo-{i}"))
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        bodies = [one_worker.wait(c, f"/jobs/{job_id}", timeout=180) for job_id in ids]
    assert [b["status"] for b in bodies] == ["succeeded"] * 3, [b["error"] for b in bodies]
    first_done = min(_t(p["finished_at"]) for p in _ran(bodies[0]))
    assert all(_t(b["created_at"]) < first_done for b in bodies), "submissions came after job 1's first stage ended"
    for earlier, later in zip(bodies, bodies[1:]):
        end = max(_t(p["finished_at"]) for p in _ran(earlier))
        start, stage = min((_t(p["started_at"]), f"{p['role']}/{p['stage']}") for p in _ran(later))
        assert end <= start, f"{later['id']} started {stage} at {start} before {earlier['id']} ended at {end}"
