"""A worker container restarted after a kill (same hostname, pid 1 again): its dead worker's record
is recognised at start (workers.pool.reap_local_workers with my_pid), and the container health
check (workers.health) says whether a worker of this host is registered."""

from __future__ import annotations

import os
import socket

from rq import Queue, Worker
from rq.serializers import JSONSerializer

from workers import health
from workers.pool import reap_local_workers
from workers.worker import limit_cpu_threads


def previous_life(conn) -> Worker:
    """A worker registered from this host with this process's pid, as a killed container's was."""
    queue = Queue("cpu", connection=conn, serializer=JSONSerializer)
    worker = Worker([queue], connection=conn, serializer=JSONSerializer, name="prose-cpu-killed")
    worker.register_birth()
    assert (worker.hostname, int(worker.pid)) == (socket.gethostname(), os.getpid())
    return worker


def test_a_record_with_my_pid_is_a_dead_previous_life(conn):
    previous_life(conn)
    # Without my_pid the pid check finds the process alive (it is this one): nothing is reaped.
    reap_local_workers(conn)
    assert [w.name for w in Worker.all(connection=conn)] == ["prose-cpu-killed"]
    reap_local_workers(conn, my_pid=os.getpid())
    assert Worker.all(connection=conn) == []


def test_a_record_of_another_live_pid_is_kept(conn):
    previous_life(conn)
    reap_local_workers(conn, my_pid=os.getpid() + 1_000_000)
    assert [w.name for w in Worker.all(connection=conn)] == ["prose-cpu-killed"]


def test_health_needs_a_worker_of_this_host(conn, redis_url, monkeypatch, capsys):
    monkeypatch.setenv("PROSE_REDIS_URL", redis_url)
    assert health.main() == 1
    assert f"no worker of host {socket.gethostname()} is registered" in capsys.readouterr().err
    previous_life(conn)
    assert health.main() == 0
    assert capsys.readouterr().out == "healthy: prose-cpu-killed\n"  # the names a job's progress gives


def test_health_without_redis(monkeypatch, capsys):
    monkeypatch.setenv("PROSE_REDIS_URL", "redis://127.0.0.1:1/0")
    assert health.main() == 1
    assert "Redis at redis://127.0.0.1:1/0 did not answer" in capsys.readouterr().err
    monkeypatch.delenv("PROSE_REDIS_URL")
    assert health.main() == 1
    assert "PROSE_REDIS_URL is not set" in capsys.readouterr().err


def test_worker_threads_default_to_one_unless_the_environment_says(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert limit_cpu_threads(0) is None and "OMP_NUM_THREADS" not in os.environ  # 0: the libraries' default
    assert limit_cpu_threads(1) == "1" and os.environ["OMP_NUM_THREADS"] == "1"
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert limit_cpu_threads(1) is None and os.environ["OMP_NUM_THREADS"] == "3"  # the operator's choice stays
