"""One stage worker process: ``python -m workers.worker --queues gpu`` (``prose worker``).

- :class:`GpuWorker` (``gpu`` / ``vlm`` queues): runs jobs in its own, already loaded process
  (an RQ ``SimpleWorker``: no fork after CUDA is initialised). A stop command (cancellation)
  interrupts the running stage with SIGUSR1.
- Every worker advertises what it can run (:mod:`workers.advertise`: its queues, backends, the
  models whose checks pass here, device, memory) in Redis with a heartbeat; the API refuses a
  submission whose models no live worker advertises.
- ``cpu`` queues use RQ's forking ``Worker`` (:class:`CpuWorker`): each job in a fresh work-horse,
  which dies with its worker (a SIGKILLed worker leaves no horse running a stage that the pool
  then hands to another worker).
- A worker started while Redis is down waits for it (:func:`wait_for_redis`) instead of exiting;
  its temporary files go to its own folder under the store (:func:`use_store_tmp`), whose
  leftovers the next start removes; its RQ maintenance also runs
  :func:`jobs.retention.housekeeping` (at start, then every 10 minutes).
- Dependents of a finished stage reach their queue through :class:`workers.ready.ProseQueue`
  (RQ's hand-off, retried when another worker touches the same queue at the same moment); every
  non-forking worker also runs :func:`workers.ready.sweep_stalled` as a safety net, as does the
  supervising pool (:mod:`workers.pool`).
"""

from __future__ import annotations

import argparse
import ctypes
import importlib
import logging
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

from redis import Redis
from redis.exceptions import RedisError
from rq import SimpleWorker, Worker
from rq.serializers import JSONSerializer

from jobs.queues import IN_PROCESS_QUEUES, QUEUES, STAGE_FUNC, parse_queues
from jobs.retention import housekeeping
from jobs.settings import get_settings
from jobs.store import LocalStore
from prose.allocator import release_free_memory, reuse_freed_memory
from workers.advertise import Heartbeat, capabilities
from workers.pool import reap_local_workers
from workers.ready import ProseQueue, sweep_stalled

log = logging.getLogger("prose.worker")


class StageStopped(RuntimeError):
    """The running stage was stopped (its job was canceled)."""


class ProseWorker:
    """What both worker classes add to RQ's: RQ's maintenance (registry cleanup), then
    :func:`jobs.retention.housekeeping`; and a wait of at most 5 s between two dequeue attempts
    while Redis is down (RQ doubles it up to 60 s, so a worker idle through a 30 s outage would
    pick work up again only half a minute after Redis is back).

    ``tmp_dir``: this worker's temporary folder under the store (:func:`use_store_tmp`)."""

    connection: Redis
    tmp_dir: Path | None = None
    max_connection_wait_time = 5.0

    def run_maintenance_tasks(self) -> None:
        super().run_maintenance_tasks()  # type: ignore[misc]
        try:
            housekeeping(self.connection, get_settings())
        except (RedisError, OSError) as exc:  # the next round retries
            log.warning("housekeeping failed: %s", exc)


class GpuWorker(ProseWorker, SimpleWorker):
    """Runs every job in this process (models stay loaded, no fork after CUDA init). The heap's
    free memory goes back to the kernel after each job (:mod:`prose.allocator` keeps it during
    one)."""

    def execute_job(self, job, queue) -> None:
        try:
            super().execute_job(job, queue)
        finally:
            release_free_memory()

    def kill_horse(self, sig=None) -> None:
        # SimpleWorker has no horse to kill: interrupt the job running in the main thread.
        os.kill(os.getpid(), signal.SIGUSR1)


class CpuWorker(ProseWorker, Worker):
    """RQ's forking worker. Its work-horse dies with it, and its temporary folder is emptied after
    each job (a horse killed mid-extraction, by a stop or the OOM killer, leaves files there)."""

    def main_work_horse(self, job, queue) -> None:
        die_with_parent(self.pid)
        super().main_work_horse(job, queue)

    def execute_job(self, job, queue) -> None:
        try:
            super().execute_job(job, queue)
        finally:
            if self.tmp_dir is not None:
                empty_folder(self.tmp_dir)


def die_with_parent(parent_pid: int | None) -> None:
    """SIGKILL this process when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``): a work-horse
    left running by a killed worker would run its stage again beside the retry."""
    if sys.platform != "linux":
        return
    if ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL, 0, 0, 0) != 0:  # 1: PR_SET_PDEATHSIG
        log.warning("work-horse %d: prctl(PR_SET_PDEATHSIG) failed (errno %d)", os.getpid(), ctypes.get_errno())
    if parent_pid and os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def empty_folder(path: Path) -> None:
    for child in path.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)


def _raise_stopped(signum, frame):
    raise StageStopped("stage stopped: the job was canceled")


def make_worker(conn: Redis, queues: list[str], name: str | None = None) -> GpuWorker | CpuWorker:
    cls = GpuWorker if set(queues) & set(IN_PROCESS_QUEUES) else CpuWorker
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


def wait_for_redis(conn: Redis, cap_s: float = 5.0) -> None:
    """Return once Redis answers, trying every 0.1 s doubling to ``cap_s``: a worker that the pool
    restarts while Redis is down (or restarting) waits for it instead of exiting at once."""
    delay, failures = 0.1, 0
    while True:
        try:
            conn.ping()
        except RedisError as exc:
            if not failures:
                log.warning("Redis does not answer (%s); waiting for it", exc)
            failures += 1
            time.sleep(delay)
            delay = min(cap_s, 2 * delay)
            continue
        if failures:
            log.info("Redis answers again after %d failed attempts", failures)
        return


def use_store_tmp(store: LocalStore) -> Path:
    """Send this process's temporary files (``tempfile``: the extraction of uploaded archives, and
    ``TMPDIR`` for its children) to its own folder under the store, first removing the folders of
    this host's processes that no longer run: what a worker killed mid-extraction left there."""
    store.clean_tmp()
    path = store.process_tmp()
    shutil.rmtree(path, ignore_errors=True)  # a previous process with the same pid
    path.mkdir(parents=True)
    tempfile.tempdir = os.environ["TMPDIR"] = str(path)
    return path


def limit_cpu_threads(threads: int) -> str | None:
    """The worker's OpenMP code (Open3D in registration, torch on the CPU) runs on ``threads``
    threads (``PROSE_CPU_THREADS``): OMP_NUM_THREADS, unless the environment sets it or ``threads``
    is 0. Open3D and torch load after this (in the stage, or the work-horse) and read it then; BLAS
    is already held to one thread inside the CPU stages (``prose.blas``). The value set, or None."""
    if threads == 0 or "OMP_NUM_THREADS" in os.environ:
        return None
    os.environ["OMP_NUM_THREADS"] = str(threads)
    return os.environ["OMP_NUM_THREADS"]


def preload_stages() -> None:
    """Import the stage code once, before the first job, so forked work-horses inherit it (no
    per-job import cost). RQ imports the job function by its name; this does the same, earlier.
    Model backends load their weights on first use in GPU workers, which never fork, so the
    weights stay resident; the CPU backends have nothing to load."""
    importlib.import_module(STAGE_FUNC.rpartition(".")[0])  # prose's stages, numpy, scipy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prose worker", description="Run one PROSE stage worker.")
    p.add_argument("--queues", default=",".join(QUEUES), help=f"comma-separated queues ({', '.join(QUEUES)})")
    p.add_argument("--name", help="worker name (default: generated)")
    p.add_argument("--burst", action="store_true", help="exit when the queues are empty")
    args = p.parse_args(argv)
    reuse_freed_memory()  # the stages' temporaries (prose.allocator); the GPU worker trims after each job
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
    tmp = use_store_tmp(LocalStore(get_settings().store_dir))
    limit_cpu_threads(get_settings().cpu_threads)
    preload_stages()
    conn = Redis.from_url(url)
    wait_for_redis(conn)
    # A restarted container (same hostname, pid 1 again): hand its dead worker's stages to retry
    # now rather than when RQ's heartbeat expires.
    reap_local_workers(conn, my_pid=os.getpid())
    worker = make_worker(conn, queues, args.name)
    worker.tmp_dir = tmp
    heartbeat = Heartbeat(url, capabilities(worker.name, queues, get_settings())).start()
    if isinstance(worker, GpuWorker):
        start_stall_sweep(url)
    try:
        worker.work(burst=args.burst, with_scheduler=False)
    finally:
        heartbeat.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
