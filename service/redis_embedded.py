"""A real ``redis-server`` subprocess for one-command local runs and the tests.

Started when no ``PROSE_REDIS_URL`` is configured: loopback only, a free port, AOF on,
``maxmemory-policy noeviction`` (queue state must never be evicted), data under the store.

- Its pid is in ``<data dir>/redis.pid``. A start on a data directory whose Redis still runs (an
  earlier ``prose serve`` killed without the chance to stop it, or a second one) is refused,
  naming that pid: two servers on one AOF would each run the same jobs.
- :meth:`EmbeddedRedis.supervise` restarts it whenever it exits (``kill -9``, out of memory) on
  the same port and data directory, so the queue comes back from the AOF and clients reconnect to
  the address they know. Redis writes the AOF before it replies (the file is fsynced every second),
  so a killed redis-server loses nothing it acknowledged; a crash of the machine can lose the last
  second.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import redis

log = logging.getLogger("prose.serve")


class RedisUnavailable(RuntimeError):
    """No redis-server binary, or it did not come up."""


class RedisStillRunning(RedisUnavailable):
    """A redis-server already runs on this data directory."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def running_redis(data_dir: str | Path) -> int | None:
    """The pid of a redis-server running on ``data_dir`` (from its pid file), or None. Where
    ``/proc`` tells, the process must also have ``data_dir`` as its working directory (Redis
    changes into its ``--dir``), so a reused pid does not count."""
    data_dir = Path(data_dir).resolve()
    try:
        pid = int((data_dir / "redis.pid").read_text().strip())
    except (FileNotFoundError, ValueError):
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass
    try:
        return pid if Path(os.readlink(f"/proc/{pid}/cwd")) == data_dir else None
    except FileNotFoundError:  # it exited meanwhile, or no /proc: trust the pid file
        return pid if Path(f"/proc/{pid}").exists() or not Path("/proc/self").exists() else None
    except PermissionError:
        return pid


class EmbeddedRedis:
    """``with EmbeddedRedis(dir) as url:`` runs redis-server until the block ends."""

    def __init__(self, data_dir: str | Path, port: int | None = None, binary: str = "redis-server"):
        self.data_dir = Path(data_dir)
        self.port = port or free_port()
        self.binary = binary
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self._lock = threading.RLock()
        self._stopping = threading.Event()

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def _args(self, exe: str) -> list[str]:
        data = self.data_dir.resolve()
        return [
            exe,
            "--bind",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--dir",
            str(data),
            "--pidfile",
            str(data / "redis.pid"),
            "--appendonly",
            "yes",
            "--maxmemory-policy",
            "noeviction",
            "--save",
            "",
            "--protected-mode",
            "yes",
            "--logfile",
            str(data / "redis.log"),
        ]

    def start(self, timeout_s: float = 10.0) -> str:
        """Start redis-server and wait until it answers; RedisStillRunning when one already runs on
        the data directory, RedisUnavailable when it cannot start."""
        self._stopping.clear()
        return self._launch(timeout_s)

    def _launch(self, timeout_s: float) -> str:
        exe = shutil.which(self.binary)
        if exe is None:
            raise RedisUnavailable(
                "redis-server not found: install it (apt-get install redis-server) or set "
                "PROSE_REDIS_URL to a running Redis"
            )
        self.data_dir.mkdir(parents=True, exist_ok=True)
        with self._lock:
            other = running_redis(self.data_dir)
            if other is not None:
                raise RedisStillRunning(
                    f"redis-server (pid {other}) is still running on {self.data_dir.resolve()} (left by an earlier "
                    f"prose serve, or another one is running on this store): stop it (kill {other}) and start again"
                )
            # its own session: a Ctrl-C in the terminal reaches `prose serve`, which stops it last
            self.proc = subprocess.Popen(
                self._args(exe), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True
            )
            proc = self.proc
        self._wait_up(proc, timeout_s)
        return self.url

    def _wait_up(self, proc: subprocess.Popen, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        client = redis.Redis.from_url(self.url)
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                raise RedisUnavailable(
                    f"redis-server exited with code {proc.returncode}: {err.strip()} "
                    f"(log: {self.data_dir / 'redis.log'})"
                )
            try:
                if client.ping():
                    return
            except redis.ConnectionError:
                time.sleep(0.05)
        proc.kill()
        proc.wait()
        raise RedisUnavailable(f"redis-server did not answer on port {self.port} within {timeout_s} s")

    def stop(self) -> None:
        self._stopping.set()
        with self._lock:
            if self.proc is not None and self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(10)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            self.proc = None

    def supervise(self, check_s: float = 0.2) -> threading.Thread:
        """Restart redis-server whenever it exits, until :meth:`stop` (a daemon thread)."""
        thread = threading.Thread(target=self._watch, args=(check_s,), name="prose-redis-supervisor", daemon=True)
        thread.start()
        return thread

    def _watch(self, check_s: float) -> None:
        delay = check_s
        while not self._stopping.wait(delay):
            with self._lock:
                proc = self.proc
                if self._stopping.is_set() or proc is None or proc.poll() is None:
                    delay = check_s
                    continue
                log.warning(
                    "embedded redis-server (pid %d) exited with %s; restarting it on port %d (data in %s)",
                    proc.pid,
                    proc.returncode,
                    self.port,
                    self.data_dir,
                )
                try:
                    self._launch(10.0)
                except RedisUnavailable as exc:
                    delay = min(5.0, 2 * delay)
                    log.error("embedded redis-server did not restart (%s); next try in %.1f s", exc, delay)
                    continue
                self.restarts += 1
                delay = check_s
                log.warning("embedded redis-server restarted (pid %d)", self.proc.pid if self.proc else -1)

    def __enter__(self) -> str:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
