"""``prose serve``: the API, and without ``PROSE_REDIS_URL`` an embedded Redis and a local worker
pool, so one command runs the whole service.

The pool is a child process (``python -m workers.pool``): the service never imports the workers.

- Stopping: SIGTERM and SIGINT are handled from the first line of :func:`serve` to the last, the
  same way: uvicorn shuts down gracefully (or is not started, when the signal came first), then the
  pool is sent SIGTERM and stops its workers, then Redis is stopped; a second signal meanwhile
  does not cut that short. The pool also stops by itself when ``prose serve`` dies
  (``--parent-pid``). Redis and the pool run in sessions of their own, so a Ctrl-C in the terminal
  reaches only ``prose serve``, which stops them in that order.
- One service per store: ``<store>/serve.pid`` is locked while ``prose serve`` runs, and the
  embedded Redis refuses a data directory whose Redis still runs (:mod:`service.redis_embedded`);
  either refusal names the pid.
- Restarts: the embedded Redis is restarted whenever it exits (same port, same AOF); the pool
  restarts its workers. Before the pool starts, what dead processes left in the store is removed:
  their temporary folders and every staging folder of an interrupted stage.
"""

from __future__ import annotations

import fcntl
import ipaddress
import logging
import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import IO

import uvicorn

from jobs.queues import parse_queues
from jobs.settings import Settings
from jobs.store import LocalStore
from service.app import create_app
from service.redis_embedded import EmbeddedRedis, RedisUnavailable

#: The worker pool's module, run as ``python -m`` (a process boundary, not an import).
POOL_MODULE = "workers.pool"
#: How long the pool may take to stop its workers (their warm, then cold shutdown) before SIGKILL.
POOL_STOP_S = 20.0

log = logging.getLogger("prose.serve")


class StopRequest:
    """The SIGTERM / SIGINT handler of ``prose serve``: records the signal and asks uvicorn (once it
    runs) to shut down gracefully. Never raises: a signal must not interrupt a child's start or
    the shutdown half-way (a child started but not recorded would be orphaned)."""

    def __init__(self) -> None:
        self.signal: str | None = None
        self.server: uvicorn.Server | None = None

    def __call__(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.signal is None:
            print(f"prose serve: {name}: stopping", file=sys.stderr)
        else:
            print(f"prose serve: {name}: already stopping", file=sys.stderr)
        self.signal = self.signal or name
        if self.server is not None:
            self.server.should_exit = True


@contextmanager
def handle_stop_signals():
    stop = StopRequest()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_api(settings: Settings, host: str, port: int, stop: StopRequest) -> None:
    """uvicorn until SIGTERM / SIGINT (not at all when one came already). While it runs uvicorn
    handles the signals itself; after its graceful shutdown it raises the signal again for the
    handler it found, :class:`StopRequest`, which records it."""
    config = uvicorn.Config(
        create_app(settings), host=host, port=port, log_level="info", access_log=settings.access_log != "off"
    )
    server = uvicorn.Server(config)
    stop.server = server
    if stop.signal is None:
        server.run()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind_refusal(host: str, settings: Settings) -> str | None:
    """Why ``host`` may not be bound with these settings (None: it may)."""
    if settings.api_key_hashes or is_loopback(host):
        return None
    return (
        f"refusing to listen on {host}: no API keys are configured (PROSE_API_KEYS), so the API has no "
        "authentication and may only bind a loopback address (127.0.0.1, ::1, localhost). Set PROSE_API_KEYS "
        "to the SHA-256 hex digests of your keys to serve other hosts."
    )


class StoreBusy(RuntimeError):
    """Another ``prose serve`` runs on this store."""


def lock_store(store: Path) -> IO[str]:
    """Hold ``<store>/serve.pid`` (an exclusive ``flock``, released when this process ends however
    it ends) with this pid in it; StoreBusy naming the holder's pid when another process holds it."""
    store.mkdir(parents=True, exist_ok=True)
    fh = open(store / "serve.pid", "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "unknown"
        fh.close()
        raise StoreBusy(f"prose serve (pid {holder}) is already running on the store {store}") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def start_pool(redis_url: str, queues: list[str], store: Path, worker_module: str | None = None) -> subprocess.Popen:
    """One local worker on ``queues``, supervised by a ``workers.pool`` child process
    (``worker_module``: what the worker runs, ``workers.worker`` unless a test gives its own)."""
    env = {
        **os.environ,
        "PROSE_REDIS_URL": redis_url,
        "PROSE_STORE_DIR": str(store),
        "PYTHONPATH": os.environ.get("PYTHONPATH", os.getcwd()),
    }
    args = [sys.executable, "-m", POOL_MODULE, "--queues", ",".join(queues), "--log-dir", str(store / "logs")]
    args += ["--parent-pid", str(os.getpid())] + (["--module", worker_module] if worker_module else [])
    return subprocess.Popen(args, env=env, start_new_session=True)


def stop_pool(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(POOL_STOP_S)
        except subprocess.TimeoutExpired:
            print("prose serve: the worker pool did not stop in time; killing it", file=sys.stderr)
            proc.kill()
            proc.wait()


def clean_store(store: Path) -> None:
    """What dead processes left (no worker runs yet): temporary folders, staging folders."""
    local = LocalStore(store)
    leftovers = local.clean_tmp() + local.remove_staging()
    if leftovers:
        print(f"prose serve: removed {len(leftovers)} leftovers of stopped processes from {store}", file=sys.stderr)


def serve(
    host: str = "127.0.0.1", port: int = 8000, settings: Settings | None = None, worker_module: str | None = None
) -> int:
    settings = settings or Settings()
    refusal = bind_refusal(host, settings)
    if refusal:
        print(f"prose serve: error: {refusal}", file=sys.stderr)
        return 2
    try:
        queues = parse_queues(settings.embedded_workers) if settings.embedded_workers.strip() else []
    except ValueError as exc:
        print(f"prose serve: error: PROSE_EMBEDDED_WORKERS: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not settings.api_key_hashes:
        print(
            f"prose serve: no API keys configured: authentication is off; listening on loopback {host} only",
            file=sys.stderr,
        )
    with handle_stop_signals() as stop:
        try:
            _serve(settings, host, port, queues, stop, worker_module)
        except (StoreBusy, RedisUnavailable) as exc:
            print(f"prose serve: error: {exc}", file=sys.stderr)
            return 2
    return 0


def _serve(
    settings: Settings, host: str, port: int, queues: list[str], stop: StopRequest, worker_module: str | None
) -> None:
    if settings.redis_url:
        run_api(settings, host, port, stop)
        return
    store = settings.store_dir.resolve()
    lock = lock_store(store)
    embedded = EmbeddedRedis(store / "redis")
    pool = None
    try:
        url = embedded.start()
        embedded.supervise()
        settings = settings.model_copy(update={"redis_url": url, "store_dir": store})
        print(f"prose serve: embedded redis-server at {url} (data in {store / 'redis'})", file=sys.stderr)
        clean_store(store)
        if queues and stop.signal is None:
            pool = start_pool(url, queues, store, worker_module)
            print(f"prose serve: local worker on queues {', '.join(queues)} (log in {store / 'logs'})", file=sys.stderr)
        run_api(settings, host, port, stop)
    finally:
        if pool is not None:
            stop_pool(pool)
        embedded.stop()
        lock.close()
