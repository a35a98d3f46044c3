"""Restarts under a worker pool (issue 13): Redis killed mid-stage, a worker killed mid-extraction.
Real redis-server, real worker processes; each job must still end ``succeeded`` with one run per
stage (``prose_stage_runs_total{outcome="repeated"}`` stays 0)."""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from jobs.metrics import stage_runs
from prose.chain import STAGES
from tests.service.conftest import Service, start_service, stop_service, variant, wait_for, wait_workers


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(
        tmp_path_factory.mktemp("restarts"), workers=[["gpu"], ["vlm"], ["cpu"]], hold_s={"extract": 60.0}
    )
    wait_workers(s)
    yield s
    stop_service(s)


def no_repeated_runs(svc: Service) -> dict[str, int]:
    return {s.name: stage_runs(svc.conn(), s.name)["repeated"] for s in STAGES}


def test_workers_restarted_through_a_redis_outage(svc, pair):
    """kill -9 of redis-server while geometry runs: the gpu worker dies when it reports the stage,
    the pool restarts it while Redis is still down (once: the new worker waits for Redis instead
    of dying again; so does any other worker that Redis' absence killed), and once Redis is back
    (same port, same AOF) the job ends succeeded, the lost stage taken from the store (it had been
    published before Redis went away)."""
    arm = svc.arm("geometry")
    gpu = svc.pool.pids("gpu")
    with svc.client() as c:
        jid = c.post("/register", files=variant(pair, "outage")).json()["id"]
        svc.wait_held(c, jid, arm, "geometry", timeout=120)
        assert svc.redis.proc is not None
        svc.redis.proc.kill()
        svc.redis.proc.wait()
        wait_for("the gpu worker restarted", lambda: svc.pool.pids("gpu") not in ([], gpu), timeout=60)
        restarts = svc.pool.restarts  # the gpu worker's, and the cpu worker's if it died between jobs
        time.sleep(5.0)  # Redis still down: the restarted workers wait for it, they do not die again
        assert svc.pool.restarts == restarts <= 3
        svc.redis.start()  # same port and data directory: the queue comes back from the AOF
        job = svc.wait(c, f"/jobs/{jid}", timeout=180)
        ready = wait_for("/readyz", lambda: c.get("/readyz").status_code == 200, timeout=60)
    assert job["status"] == "succeeded", job["error"]
    assert ready and job["result"]["valid"]
    geometry = sorted((p["role"], p["attempts"], p["cached"]) for p in job["progress"] if p["stage"] == "geometry")
    assert geometry[0] == ("reference", 2, True)  # the lost run again, its artifact found in the store
    assert no_repeated_runs(svc) == {s.name: 0 for s in STAGES}


def test_worker_killed_mid_extraction(svc, pair):
    """kill -9 of the cpu worker while decode has the archive extracted: its work-horse dies with
    it, the stage is retried on the restarted worker, and the extracted files (in the worker's
    folder under the store, not in /tmp) are removed when the new worker starts."""
    arm = svc.arm("extract")
    worker = svc.pool.pids("cpu")[0]
    tmp = svc.store / "tmp" / f"{socket.gethostname()}-{worker}"
    with svc.client() as c:
        jid = c.post("/register", files=variant(pair, "extract")).json()["id"]
        extracted = wait_for("the extraction", lambda: not arm.exists() and list(tmp.glob("prose-capture-*/*")))
        horses = children(worker)
        assert len(horses) == 1, horses  # the work-horse running decode
        os.kill(worker, signal.SIGKILL)
        wait_for("the work-horse gone", lambda: not alive(horses[0]), timeout=10)
        wait_for("the dead worker's files removed", lambda: not tmp.exists(), timeout=90)
        job = svc.wait(c, f"/jobs/{jid}", timeout=180)
    assert extracted and job["status"] == "succeeded", job["error"]
    decode = sorted(p["attempts"] for p in job["progress"] if p["stage"] == "decode")
    assert decode == [1, 2]
    assert not list((svc.store / "tmp").glob("*/prose-capture-*"))  # the retry cleaned up after itself
    assert no_repeated_runs(svc) == {s.name: 0 for s in STAGES}


def children(pid: int) -> list[int]:
    out = []
    for stat in os.listdir("/proc"):
        if not stat.isdigit():
            continue
        try:
            with open(f"/proc/{stat}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat))
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def artifact_dirs(svc: Service) -> set[str]:
    root = svc.store / "artifacts"
    return {f"{p.parent.name}/{p.name}" for p in root.glob("*/*") if not p.name.startswith(".")}


def test_artifacts_removed_with_the_last_job_using_them(svc, pair):
    """Two jobs on the same inputs share every stage artifact (the second reuses them all):
    DELETE of the first keeps them, DELETE of the second removes them (PROSE_RETENTION=delete)."""
    before = artifact_dirs(svc)
    with svc.client() as c:
        first = svc.wait(c, f"/jobs/{c.post('/register', files=variant(pair, 'shared')).json()['id']}", timeout=180)
        second = svc.wait(c, f"/jobs/{c.post('/register', files=variant(pair, 'shared')).json()['id']}", timeout=180)
        assert [first["status"], second["status"]] == ["succeeded", "succeeded"]
        assert all(p.get("cached") or p.get("skipped") or p["stage"] == "finalize" for p in second["progress"])
        theirs = artifact_dirs(svc) - before
        assert {name.split("/")[0] for name in theirs} >= {"decode", "geometry", "segmentation", "registration"}
        assert c.delete(f"/jobs/{first['id']}").status_code == 200
        assert artifact_dirs(svc) - before == theirs  # the second job still uses every one of them
        assert c.delete(f"/jobs/{second['id']}").status_code == 200
    assert artifact_dirs(svc) & theirs == set()
    assert artifact_dirs(svc) >= before  # those of the other jobs stay
