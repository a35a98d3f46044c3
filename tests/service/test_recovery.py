"""A worker process SIGKILLed mid-stage: the stage is retried and the job still succeeds."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from jobs.metrics import stage_runs
from prose.chain import STAGES
from prose.eval.metrics import pair_error
from tests.service.conftest import start_service, stop_service, wait_workers


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(
        tmp_path_factory.mktemp("recovery"),
        workers=[["gpu"], ["vlm"], ["cpu"]],
        hold_s={"geometry": 30.0, "decode": 8.0},
    )
    wait_workers(s)
    yield s
    stop_service(s)


def test_gpu_worker_killed_mid_stage(svc, pair):
    arm = svc.arm("geometry")  # the next geometry run sleeps 30 s: long enough to be killed in it
    victim = svc.pool.pids("gpu")
    assert len(victim) == 1
    with svc.client() as c:
        files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
        jid = c.post("/register", files=files).json()["id"]
        svc.wait_held(c, jid, arm, "geometry", timeout=60)
        os.kill(victim[0], signal.SIGKILL)
        start = time.monotonic()
        svc.wait(c, f"/jobs/{jid}", until=lambda b: geometry_attempts(b) == [1, 2], timeout=90)
        retried_after = time.monotonic() - start
        job = svc.wait(c, f"/jobs/{jid}", timeout=180)
    assert job["status"] == "succeeded", job["error"]
    assert retried_after < 30  # recovered at once, not after the 30 s hold or RQ's heartbeat expiry
    assert geometry_attempts(job) == [1, 2]  # the killed one ran twice, the other once
    ran = [p for p in job["progress"] if not p["skipped"]]
    assert {(p["stage"], p["role"]): p["attempts"] for p in ran if p["attempts"] != 1} == {
        ("geometry", "reference"): 2
    }  # only the stage that was lost is run again
    assert svc.pool.restarts == 1 and svc.pool.pids("gpu") and svc.pool.pids("gpu") != victim
    doc = job["result"]
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(pair["gt"]["T_ref_src"]), doc["valid"], 1.0)
    assert doc["valid"] and err.rre_deg < 1.0 and err.rte_m < 0.05
    assert stage_runs(svc.conn(), "finalize") == {"computed": 1, "cached": 0, "repeated": 0, "redelivered": 0}
    assert {s.name: stage_runs(svc.conn(), s.name)["repeated"] for s in STAGES} == {s.name: 0 for s in STAGES}


def geometry_attempts(job: dict) -> list[int]:
    return sorted(p["attempts"] or 0 for p in job["progress"] if p["stage"] == "geometry")


def test_redis_restarted_while_jobs_are_queued(svc, pair):
    """Jobs queued when Redis goes down survive its restart (AOF) and then run to completion."""
    svc.arm("decode")  # holds the cpu worker 8 s, so the other stages stay queued through the restart
    with svc.client() as c:
        raw = {r: pair[r].read_bytes()[:-2] + b"\x07\x00restart" for r in ("reference", "source")}
        jid = c.post("/register", files={r: (f"{r}.zip", raw[r], "application/zip") for r in raw}).json()["id"]
        queued = [p for p in c.get(f"/jobs/{jid}").json()["progress"] if p["state"] == "pending"]
        assert len(queued) >= 10
        port = svc.redis.port
        svc.redis.stop()
        svc.redis.port = port
        svc.redis.start()
        job = svc.wait(c, f"/jobs/{jid}", timeout=120)
    assert job["status"] == "succeeded", job["error"]
    assert job["result"]["valid"]
