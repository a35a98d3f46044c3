"""Supervised worker processes, and the recovery of stages whose worker died.

- :class:`WorkerPool`: starts worker subprocesses (``python -m workers.worker``), restarts any
  that dies and recovers its stages, reaps dead workers of this host that it did not start (pid
  gone), and runs :func:`workers.ready.sweep_stalled` (the safety net of the dependents' hand-off).
  A worker is restarted at once whatever Redis is doing (a worker that keeps dying is restarted
  after a growing delay, up to 30 s); the recovery of its stages needs Redis, so it is retried at
  every check until Redis answers.
- :func:`recover_dead_worker`: the stage jobs a dead worker held (state STARTED in its queues'
  StartedJobRegistry) are expired at once and handed to RQ's abandoned-job cleanup, which
  retries them while ``retries_left`` (``PROSE_STAGE_RETRIES``) and fails them otherwise.
  Without it RQ notices a dead worker only when its heartbeat expires (60 s or more).
- ``python -m workers.pool --queues gpu,vlm,cpu [--queues ...]``: a pool as a process of its
  own (what ``prose serve`` starts), until SIGTERM or SIGINT, or until the process that started
  it exits (``--parent-pid``); it then stops its workers.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from redis import Redis
from rq import Worker
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from jobs.keys import reply_text
from jobs.queues import QUEUES, parse_queues
from workers.ready import sweep_stalled

log = logging.getLogger("prose.worker")

#: The module a pool runs for each worker (``python -m <module> --queues ... --name ...``).
WORKER_MODULE = "workers.worker"


def recover_dead_worker(conn: Redis, worker_name: str) -> list[str]:
    """Expire the executions of ``worker_name`` and let RQ retry (or fail) them; returns job ids."""
    recovered = []
    for qname in QUEUES:
        registry = StartedJobRegistry(qname, connection=conn, serializer=JSONSerializer)
        mine = []
        for job_id, execution_id in registry.get_job_and_execution_ids(cleanup=False):
            raw = conn.hget(f"rq:execution:{job_id}:{execution_id}", "worker_name")
            if raw is not None and reply_text(raw) == worker_name:
                mine.append(f"{job_id}:{execution_id}")
                recovered.append(job_id)
        if mine:
            conn.zadd(registry.key, {m: 1 for m in mine}, xx=True)
            registry.cleanup()
    worker = Worker.find_by_key(f"rq:worker:{worker_name}", connection=conn)
    if worker is not None:
        worker.register_death()
    if recovered:
        log.warning("worker %s died; stage jobs handed to retry: %s", worker_name, recovered)
    return recovered


def reap_local_workers(conn: Redis, my_pid: int | None = None) -> list[str]:
    """Recover workers registered from this host whose process no longer exists.

    ``my_pid``: the caller's pid, given by a worker before it registers. A worker registered from
    this host with that pid is then a previous life of the caller: a container restarted after
    its worker was killed keeps its hostname and runs the worker as pid 1 again, so the pid check
    alone would take the dead worker for alive and its stage would wait for RQ's heartbeat expiry."""
    host = socket.gethostname()
    recovered = []
    for w in Worker.all(connection=conn):
        if w.hostname != host or not w.pid:
            continue
        if my_pid is not None and int(w.pid) == my_pid:
            recovered += recover_dead_worker(conn, w.name)
            continue
        try:
            os.kill(int(w.pid), 0)
        except ProcessLookupError:
            recovered += recover_dead_worker(conn, w.name)
        except PermissionError:
            continue
    return recovered


class WorkerPool:
    """Worker subprocesses (``python -m <module>``) kept alive, with recovery of any that dies.

    ``groups``: the queues of each worker; ``module``: what each runs (a module taking
    ``--queues`` and ``--name``, :data:`WORKER_MODULE` unless a test gives its own)."""

    def __init__(
        self,
        redis_url: str,
        groups: list[list[str]],
        env: dict[str, str] | None = None,
        log_dir: str | Path | None = None,
        check_s: float = 0.5,
        module: str = WORKER_MODULE,
    ):
        self.redis_url = redis_url
        self.groups = groups
        self.env = {**os.environ, **(env or {}), "PROSE_REDIS_URL": redis_url}
        self.log_dir = Path(log_dir) if log_dir else None
        self.check_s = check_s
        self.module = module
        self.procs: dict[str, tuple[subprocess.Popen, list[str]]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.restarts = 0
        #: dead workers whose stages are still to be recovered (needs Redis: retried every check)
        self.unrecovered: set[str] = set()
        #: (not before, queues) of each worker to start again
        self._pending: list[tuple[float, list[str]]] = []
        #: consecutive deaths within 10 s of their start, per set of queues
        self._quick_deaths: dict[tuple[str, ...], int] = {}
        self._started: dict[str, float] = {}

    def _spawn(self, queues: list[str]) -> None:
        name = f"prose-{'-'.join(queues)}-{uuid.uuid4().hex[:8]}"
        out = open(self.log_dir / f"{name}.log", "ab") if self.log_dir else subprocess.DEVNULL
        proc = subprocess.Popen(
            [sys.executable, "-m", self.module, "--queues", ",".join(queues), "--name", name],
            env=self.env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
        self.procs[name] = (proc, queues)
        self._started[name] = time.monotonic()

    def start(self) -> WorkerPool:
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for queues in self.groups:
            self._spawn(queues)
        self._thread = threading.Thread(target=self._watch, name="prose-worker-pool", daemon=True)
        self._thread.start()
        return self

    def pids(self, queue: str) -> list[int]:
        return [p.pid for p, qs in self.procs.values() if queue in qs and p.poll() is None]

    def _watch(self) -> None:
        conn = Redis.from_url(self.redis_url)
        failing = 0  # consecutive failed checks: logged at the first, and when they end
        while not self._stop.wait(self.check_s):
            try:
                self._restart_dead()
            except OSError as exc:  # e.g. no log file, no process slot: the next check tries again
                log.error("worker pool: could not restart a worker: %s", exc)
            try:
                self._recover(conn)
                reap_local_workers(conn)
                sweep_stalled(conn)
            except Exception as exc:  # noqa: BLE001 - Redis down: keep watching, retry next tick
                if not failing:
                    log.warning("worker pool check failed (retried every %.1f s): %s", self.check_s, exc)
                failing += 1
                continue
            if failing:
                log.info("worker pool checks work again after %d failures", failing)
            failing = 0

    def _restart_dead(self) -> None:
        """Start again every worker that exited (no Redis needed): one that lived less than 10 s
        after a delay doubling from 0.5 s to 30 s, so that a crash loop does not spin."""
        now = time.monotonic()
        for name, (proc, queues) in list(self.procs.items()):
            if proc.poll() is None or self._stop.is_set():
                continue
            log.warning("worker %s exited with %s; restarting it and recovering its stages", name, proc.returncode)
            del self.procs[name]
            self.unrecovered.add(name)
            group = tuple(queues)
            quick = now - self._started.pop(name, now) < 10.0
            deaths = self._quick_deaths[group] = self._quick_deaths.get(group, 0) + 1 if quick else 0
            self._pending.append((now + (min(30.0, 0.5 * 2 ** (deaths - 1)) if deaths else 0.0), queues))
        due = [queues for when, queues in self._pending if when <= now]
        self._pending = [(when, queues) for when, queues in self._pending if when > now]
        for queues in due:
            if not self._stop.is_set():
                self._spawn(queues)
                self.restarts += 1

    def _recover(self, conn: Redis) -> None:
        """Hand the stages of every dead worker to retry; a worker stays listed until this worked."""
        for name in sorted(self.unrecovered):
            recover_dead_worker(conn, name)
            self.unrecovered.discard(name)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Warm shutdown (SIGTERM: finish the current job), then a second SIGTERM (RQ's cold
        shutdown) for workers still waiting after 2 s, then SIGKILL at ``timeout_s``."""
        self._stop.set()
        if self._thread:
            self._thread.join(timeout_s)
        procs = [p for p, _ in self.procs.values()]
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        second = time.monotonic() + 2.0
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            if second and time.monotonic() > second:
                for proc in procs:
                    if proc.poll() is None:
                        proc.send_signal(signal.SIGTERM)
                second = 0.0
            time.sleep(0.05)
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        self.procs.clear()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m workers.pool", description="Run supervised PROSE stage workers.")
    p.add_argument(
        "--queues",
        action="append",
        required=True,
        help=f"comma-separated queues of one worker ({', '.join(QUEUES)}); repeat for more workers",
    )
    p.add_argument("--log-dir", help="one log file per worker here (default: no worker logs)")
    p.add_argument("--module", default=WORKER_MODULE, help="the worker module to run")
    p.add_argument(
        "--parent-pid",
        type=int,
        help="stop when this process is no longer the pool's parent (it exited, even by SIGKILL)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        groups = [parse_queues(text) for text in args.queues]
    except ValueError as exc:
        print(f"worker pool: error: {exc}", file=sys.stderr)
        return 2
    url = os.environ.get("PROSE_REDIS_URL")
    if not url:
        print("worker pool: error: PROSE_REDIS_URL is not set (the workers need the service's Redis)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    pool = WorkerPool(url, groups, log_dir=args.log_dir, module=args.module).start()
    try:
        while not stop.wait(0.5):
            if args.parent_pid and os.getppid() != args.parent_pid:
                log.warning("worker pool: parent %d exited; stopping the workers", args.parent_pid)
                break
    finally:
        pool.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
