"""``prose serve``: the API, and without ``PROSE_REDIS_URL`` an embedded Redis and a local worker
pool, so one command runs the whole service.

The pool is a child process (``python -m workers.pool``): the service never imports the workers.
It stops when ``prose serve`` stops (SIGTERM / SIGINT end uvicorn, then the pool is sent SIGTERM
and stops its workers), or by itself when ``prose serve`` dies (``--parent-pid``).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import uvicorn

from jobs.queues import parse_queues
from jobs.settings import Settings
from service.app import create_app
from service.redis_embedded import EmbeddedRedis, RedisUnavailable

#: The worker pool's module, run as ``python -m`` (a process boundary, not an import).
POOL_MODULE = "workers.pool"
#: How long the pool may take to stop its workers (their warm, then cold shutdown) before SIGKILL.
POOL_STOP_S = 20.0


class Stopped(Exception):
    """SIGTERM or SIGINT, after uvicorn's graceful shutdown."""


def _stopped(signum, frame):
    raise Stopped(signal.Signals(signum).name)


def run_api(settings: Settings, host: str, port: int) -> None:
    """uvicorn until SIGTERM / SIGINT. uvicorn shuts down gracefully, then raises the signal again
    for the handler it found: with the default one that would kill the process before ``serve``
    stops the pool and Redis, so the handler found is :func:`_stopped`."""
    previous = {sig: signal.signal(sig, _stopped) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        uvicorn.run(create_app(settings), host=host, port=port, log_level="info")
    except Stopped as exc:
        print(f"prose serve: {exc}: stopping", file=sys.stderr)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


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


def start_pool(redis_url: str, queues: list[str], store: Path) -> subprocess.Popen:
    """One local worker on ``queues``, supervised by a ``workers.pool`` child process."""
    env = {
        **os.environ,
        "PROSE_REDIS_URL": redis_url,
        "PROSE_STORE_DIR": str(store),
        "PYTHONPATH": os.environ.get("PYTHONPATH", os.getcwd()),
    }
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            POOL_MODULE,
            "--queues",
            ",".join(queues),
            "--log-dir",
            str(store / "logs"),
            "--parent-pid",
            str(os.getpid()),
        ],
        env=env,
    )


def stop_pool(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(POOL_STOP_S)
        except subprocess.TimeoutExpired:
            print("prose serve: the worker pool did not stop in time; killing it", file=sys.stderr)
            proc.kill()
            proc.wait()


def serve(host: str = "127.0.0.1", port: int = 8000, settings: Settings | None = None) -> int:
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
    store = settings.store_dir.resolve()
    embedded = pool = None
    try:
        if not settings.redis_url:
            embedded = EmbeddedRedis(store / "redis")
            try:
                url = embedded.start()
            except RedisUnavailable as exc:
                print(f"prose serve: error: {exc}", file=sys.stderr)
                return 2
            settings = settings.model_copy(update={"redis_url": url, "store_dir": store})
            print(f"prose serve: embedded redis-server at {url} (data in {store / 'redis'})", file=sys.stderr)
            if queues:
                pool = start_pool(url, queues, store)
                print(
                    f"prose serve: local worker on queues {', '.join(queues)} (log in {store / 'logs'})",
                    file=sys.stderr,
                )
        run_api(settings, host, port)
    finally:
        if pool is not None:
            stop_pool(pool)
        if embedded is not None:
            embedded.stop()
    return 0
