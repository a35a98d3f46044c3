"""One stage worker process: ``python -m workers.worker --queues gpu`` (``prose worker``).

- :class:`GpuWorker` (``gpu`` / ``vlm`` queues): runs jobs in its own, already loaded process
  (an RQ ``SimpleWorker``: no fork after CUDA is initialised). A stop command (cancellation)
  interrupts the running stage with SIGUSR1.
- ``cpu`` queues use RQ's forking ``Worker``: each job in a fresh work-horse.
- Dependents of a finished stage reach their queue through :class:`workers.ready.ProseQueue`
  (RQ's hand-off, retried when another worker touches the same queue at the same moment); every
  non-forking worker also runs :func:`workers.ready.sweep_stalled` as a safety net, as does the
  supervising pool (:mod:`workers.pool`).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
import threading
import time
import uuid

from redis import Redis
from redis.exceptions import BusyLoadingError
from redis.exceptions import ConnectionError as RedisConnectionError
from rq import SimpleWorker, Worker
from rq.serializers import JSONSerializer

from jobs.queues import IN_PROCESS_QUEUES, QUEUES, STAGE_FUNC, parse_queues
from workers.pool import reap_local_workers
from workers.ready import ProseQueue, sweep_stalled

log = logging.getLogger("prose.worker")


class StageStopped(RuntimeError):
    """The running stage was stopped (its job was canceled)."""


class GpuWorker(SimpleWorker):
    """Runs every job in this process (models stay loaded, no fork after CUDA init)."""

    def kill_horse(self, sig=None) -> None:
        # SimpleWorker has no horse to kill: interrupt the job running in the main thread.
        os.kill(os.getpid(), signal.SIGUSR1)


def _raise_stopped(signum, frame):
    raise StageStopped("stage stopped: the job was canceled")


def make_worker(conn: Redis, queues: list[str], name: str | None = None) -> GpuWorker | Worker:
    cls = GpuWorker if set(queues) & set(IN_PROCESS_QUEUES) else Worker
    qs = [ProseQueue(q, connection=conn, serializer=JSONSerializer) for q in queues]
    return cls(
        qs,
        connection=conn,
        serializer=JSONSerializer,
        queue_class=ProseQueue,
        name=name or f"prose-{'-'.join(queues)}-{uuid.uuid4().hex[:8]}",
    )


def start_stall_sweep(redis_url: str, every_s: float = 2.0) -> threading.Event:
    """Run :func:`workers.ready.sweep_stalled` every ``every_s`` in a daemon thread (own Redis
    connection) until the returned event is set. Only for workers that do not fork: a forking
    worker's work-horse must not inherit a thread that may hold a lock."""
    stop = threading.Event()

    def loop() -> None:
        conn = Redis.from_url(redis_url)
        while not stop.wait(every_s):
            try:
                sweep_stalled(conn)
            except Exception as exc:  # noqa: BLE001 - Redis down: the next round retries
                log.warning("stall sweep failed: %s", exc)

    threading.Thread(target=loop, name="prose-stall-sweep", daemon=True).start()
    return stop


def preload_stages() -> None:
    """Import the stage code once, before the first job, so forked work-horses inherit it (no
    per-job import cost). RQ imports the job function by its name; this does the same, earlier.
    Model backends load their weights on first use in GPU workers, which never fork, so the
    weights stay resident; the CPU backends have nothing to load."""
    importlib.import_module(STAGE_FUNC.rpartition(".")[0])  # prose's stages, numpy / scipy / open3d


def wait_for_redis(conn: Redis, timeout_s: float = 60.0) -> None:
    """Wait until Redis answers: containers start together, and Redis may still be loading its AOF."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            conn.ping()
            return
        except (RedisConnectionError, BusyLoadingError) as exc:
            if time.monotonic() > deadline:
                raise
            log.info("waiting for Redis: %s", exc)
            time.sleep(1.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prose worker", description="Run one PROSE stage worker.")
    p.add_argument("--queues", default=",".join(QUEUES), help=f"comma-separated queues ({', '.join(QUEUES)})")
    p.add_argument("--name", help="worker name (default: generated)")
    p.add_argument("--burst", action="store_true", help="exit when the queues are empty")
    args = p.parse_args(argv)
    try:
        queues = parse_queues(args.queues)
    except ValueError as exc:
        print(f"prose worker: error: {exc}", file=sys.stderr)
        return 2
    url = os.environ.get("PROSE_REDIS_URL")
    if not url:
        print("prose worker: error: PROSE_REDIS_URL is not set (a worker needs the service's Redis)", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    signal.signal(signal.SIGUSR1, _raise_stopped)
    preload_stages()
    conn = Redis.from_url(url)
    wait_for_redis(conn)
    # A restarted container (same hostname, pid 1 again): hand its dead worker's stages to retry
    # now rather than when RQ's heartbeat expires.
    reap_local_workers(conn, my_pid=os.getpid())
    worker = make_worker(conn, queues, args.name)
    if isinstance(worker, GpuWorker):
        start_stall_sweep(url)
    worker.work(burst=args.burst, with_scheduler=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
