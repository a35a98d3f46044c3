"""``prose serve`` without ``PROSE_REDIS_URL``: embedded Redis, a worker pool as a child process
and the API; SIGTERM stops all of them, a restart on the same store finishes what was in flight,
and the embedded Redis is restarted when it dies (issue 13)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import redis

from jobs.metrics import stage_runs
from prose.chain import STAGES
from prose.client import wait_until_up
from service.redis_embedded import EmbeddedRedis, free_port
from tests.service.conftest import ROOT, SLOW_WORKER, variant, wait_for

needs_redis = pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server is not installed")


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (from /proc)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


@needs_redis
def test_serve_runs_the_whole_service_and_stops_it(tmp_path):
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_STORE_DIR": str(tmp_path / "store")}
    env.pop("PROSE_REDIS_URL", None)
    env.pop("PROSE_API_KEYS", None)
    log = open(tmp_path / "serve.log", "wb")
    serve = subprocess.Popen(
        [sys.executable, "-c", f"import sys; from service.serve import serve; sys.exit(serve(port={port}))"],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    children: set[int] = set()
    try:
        wait_until_up(
            f"http://127.0.0.1:{port}", "/readyz", serve, timeout_s=120.0, interval_s=0.2
        )  # a worker on every queue
        children = descendants(serve.pid)
        assert len(children) >= 3, children  # redis-server, the pool, its worker
        serve.send_signal(signal.SIGTERM)
        assert serve.wait(60) == 0, (tmp_path / "serve.log").read_text()
        assert not [p for p in children if alive(p)], (tmp_path / "serve.log").read_text()
    finally:
        for pid in [serve.pid, *children]:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@dataclass
class Serve:
    """One ``prose serve`` process (workers: :mod:`tests.service.slow_worker`) on ``store``."""

    proc: subprocess.Popen
    url: str
    store: Path
    log: Path

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30)

    def redis_pid(self) -> int:
        return int((self.store / "redis" / "redis.pid").read_text())

    def repeated_runs(self) -> dict[str, int]:
        """``prose_stage_runs_total{outcome="repeated"}`` per stage, from the embedded Redis."""
        url = re.findall(r"embedded redis-server at (redis://\S+)", self.log.read_text())[-1]
        conn = redis.Redis.from_url(url)
        return {s.name: stage_runs(conn, s.name)["repeated"] for s in STAGES}


def serve_command(tmp: Path, port: int, hold_s: float) -> tuple[list[str], dict]:
    """``prose serve`` on ``tmp/store`` whose next geometry run sleeps ``hold_s`` once ``tmp/arm``
    exists (argv, environment)."""
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "PROSE_STORE_DIR": str(tmp / "store"),
        "PROSE_TEST_HOLD": f"geometry:{hold_s}:{tmp / 'arm'}",
    }
    env.pop("PROSE_REDIS_URL", None)
    env.pop("PROSE_API_KEYS", None)
    code = f"import sys; from service.serve import serve; sys.exit(serve(port={port}, worker_module={SLOW_WORKER!r}))"
    return [sys.executable, "-c", code], env


def start_serve(tmp: Path, name: str, hold_s: float = 8.0) -> Serve:
    """:func:`serve_command` started; waits for /readyz (a worker on every queue)."""
    port = free_port()
    argv, env = serve_command(tmp, port, hold_s)
    log = tmp / f"{name}.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(argv, env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    svc = Serve(proc, f"http://127.0.0.1:{port}", tmp / "store", log)
    try:
        wait_until_up(svc.url, "/readyz", proc, timeout_s=180.0, interval_s=0.2)
    except RuntimeError:
        kill_all(proc.pid, descendants(proc.pid))
        raise
    return svc


def kill_all(pid: int, children: set[int]) -> None:
    for p in [pid, *children]:
        if alive(p):
            os.kill(p, signal.SIGKILL)


def held_job(svc: Serve, tmp: Path, pair: dict, tag: str) -> str:
    """A new job whose geometry is held (running) when this returns."""
    (tmp / "arm").write_text("armed")
    with svc.client() as c:
        jid = c.post("/register", files=variant(pair, tag)).json()["id"]
        wait_for(
            "geometry running",
            lambda: (
                not (tmp / "arm").exists()
                and any(
                    p["stage"] == "geometry" and p["state"] == "running"
                    for p in c.get(f"/jobs/{jid}").json()["progress"]
                )
            ),
            timeout=120,
        )
    return jid


def finished(svc: Serve, jid: str, timeout: float = 180.0) -> dict:
    with svc.client() as c:
        return wait_for(
            f"job {jid} finished",
            lambda: (b := c.get(f"/jobs/{jid}").json())["status"] in ("succeeded", "failed", "canceled") and b,
            timeout=timeout,
            interval=0.2,
        )


def serve_refusal(tmp: Path) -> subprocess.CompletedProcess:
    """A ``prose serve`` on ``tmp/store`` that is expected to refuse to start."""
    argv, env = serve_command(tmp, free_port(), 0.0)
    return subprocess.run(argv, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)


def stop_serve(svc: Serve) -> set[int]:
    """SIGTERM, then the children that outlived it (none, when all is well)."""
    children = descendants(svc.proc.pid)
    svc.proc.send_signal(signal.SIGTERM)
    assert svc.proc.wait(90) == 0, svc.log.read_text()
    return {p for p in children if alive(p)}


@needs_redis
def test_serve_restarts_its_redis_and_refuses_a_second_serve(tmp_path, pair):
    """kill -9 of the embedded redis-server mid-stage: serve restarts it (same port, same AOF), the
    job ends succeeded with one run per stage. A second serve on the store refuses, naming the pid."""
    svc = start_serve(tmp_path, "serve")
    children = descendants(svc.proc.pid)
    try:
        busy = serve_refusal(tmp_path)
        assert busy.returncode == 2, busy.stderr
        assert f"prose serve: error: prose serve (pid {svc.proc.pid}) is already running on the store" in busy.stderr
        jid = held_job(svc, tmp_path, pair, "redis-killed")
        first = svc.redis_pid()
        os.kill(first, signal.SIGKILL)
        second = wait_for("a new redis-server", lambda: (p := svc.redis_pid()) != first and alive(p) and p, timeout=30)
        job = finished(svc, jid)
        assert job["status"] == "succeeded", job["error"]
        assert svc.repeated_runs() == {s.name: 0 for s in STAGES}
        assert f"embedded redis-server restarted (pid {second})" in svc.log.read_text()
        assert stop_serve(svc) == set()
    finally:
        kill_all(svc.proc.pid, children)


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


@needs_redis
def test_sigterm_mid_stage_stops_every_child_and_a_restart_finishes_the_job(tmp_path, pair):
    """SIGTERM while geometry runs: serve, its pool, its worker and its Redis all exit. Started
    again on the same store, serve first removes what killed processes leave (staging folders,
    temporary folders of dead pids), and the job in flight ends succeeded, the lost stage run again."""
    svc = start_serve(tmp_path, "first", hold_s=120.0)
    children = descendants(svc.proc.pid)
    try:
        jid = held_job(svc, tmp_path, pair, "sigterm")
        children = descendants(svc.proc.pid)
        assert len(children) >= 3, children  # redis-server, the pool, its worker
        assert stop_serve(svc) == set()
    finally:
        kill_all(svc.proc.pid, children)
    staging = svc.store / "artifacts" / "decode" / ".0123abcd.5e6f.tmp"
    staging.mkdir(parents=True)
    (staging / "capture.npz").write_bytes(b"half written")
    dead = svc.store / "tmp" / f"{socket.gethostname()}-{dead_pid()}"
    (dead / "prose-capture-x").mkdir(parents=True)
    again = start_serve(tmp_path, "second")
    children = descendants(again.proc.pid)
    try:
        job = finished(again, jid)
        assert job["status"] == "succeeded", job["error"]
        assert not staging.exists() and not dead.exists()
        geometry = sorted((p["role"], p["attempts"]) for p in job["progress"] if p["stage"] == "geometry")
        assert geometry == [("reference", 2), ("source", 1)]  # only the stage that was running is run again
        assert again.repeated_runs() == {s.name: 0 for s in STAGES}
        assert stop_serve(again) == set()
    finally:
        kill_all(again.proc.pid, children)


@needs_redis
def test_serve_refuses_a_store_whose_redis_still_runs(tmp_path):
    """A redis-server left running on the store (an earlier serve killed with -9) is not joined
    by a second one on the same AOF: serve refuses, naming its pid."""
    orphan = EmbeddedRedis(tmp_path / "store" / "redis")
    orphan.start()
    assert orphan.proc is not None
    pid = orphan.proc.pid
    try:
        out = serve_refusal(tmp_path)
    finally:
        orphan.stop()
    assert out.returncode == 2, out.stderr
    assert (
        f"prose serve: error: redis-server (pid {pid}) is still running on {tmp_path / 'store' / 'redis'}" in out.stderr
    )
