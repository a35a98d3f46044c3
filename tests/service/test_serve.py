"""``prose serve`` without ``PROSE_REDIS_URL``: embedded Redis, a worker pool as a child process
and the API; SIGTERM stops all of them."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from prose.client import wait_until_up
from service.redis_embedded import free_port
from tests.service.conftest import ROOT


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


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server is not installed")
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
