"""``python -m workers.pool``: the worker pool as a process of its own (what ``prose serve``
starts). It runs one worker per ``--queues`` and stops them when it is told to stop, or when the
process that started it exits."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from rq import Worker

from tests.service.conftest import ROOT


def env(redis_url: str) -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_REDIS_URL": redis_url}


def registered(conn, count: int, timeout: float = 60.0) -> list[Worker]:
    """The registered workers, once there are ``count`` of them."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        workers = Worker.all(connection=conn)
        if len(workers) == count:
            return workers
        time.sleep(0.1)
    raise AssertionError(f"expected {count} registered workers, have {Worker.all(connection=conn)}")


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_pool_process_stops_its_workers_on_sigterm(conn, redis_url, tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "workers.pool",
            "--queues",
            "cpu",
            "--queues",
            "gpu,vlm",
            "--log-dir",
            str(tmp_path / "logs"),
        ],
        env=env(redis_url),
    )
    try:
        workers = registered(conn, 2)
        assert sorted(tuple(w.queue_names()) for w in workers) == [("cpu",), ("gpu", "vlm")]
        assert len(list((tmp_path / "logs").glob("prose-*.log"))) == 2
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert all(gone(int(w.pid)) for w in workers)
    assert registered(conn, 0, timeout=5) == []  # they unregistered on the way out


def test_pool_process_stops_when_its_parent_exits(conn, redis_url, tmp_path):
    """The parent may die by SIGKILL (no chance to stop anything): the pool notices by itself."""
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import os, subprocess, sys, time\n"
                "subprocess.Popen([sys.executable, '-m', 'workers.pool', '--queues', 'cpu', '--parent-pid', "
                "str(os.getpid())])\n"
                "time.sleep(600)\n"
            ),
        ],
        env=env(redis_url),
    )
    try:
        workers = registered(conn, 1)
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 30
        while not gone(int(workers[0].pid)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert gone(int(workers[0].pid))
    finally:
        if parent.poll() is None:
            parent.kill()


def test_pool_refuses_unknown_queues(redis_url):
    out = subprocess.run(
        [sys.executable, "-m", "workers.pool", "--queues", "cpu,tpu"],
        env=env(redis_url),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == "worker pool: error: unknown queue(s) ['tpu']; use gpu, vlm, cpu"
