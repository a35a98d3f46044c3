"""The API as a benchmark target: a real uvicorn subprocess on an embedded redis-server (the load
scripts measure the HTTP side; ``bench/throughput.py`` adds a worker pool on the same Redis)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from prose.client import wait_until_up  # noqa: E402
from service.redis_embedded import EmbeddedRedis, free_port  # noqa: E402


def bench_env(tmp: Path, redis_url: str) -> dict[str, str]:
    """The environment of the benchmark's processes: this checkout, its Redis, a store under ``tmp``."""
    return {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_REDIS_URL": redis_url, "PROSE_STORE_DIR": str(tmp / "store")}


@contextmanager
def api_on(
    redis_url: str, tmp: Path, *uvicorn_args: str, timeout_s: float = 30.0
) -> Iterator[tuple[str, subprocess.Popen]]:
    """(base URL, API process) of an API on ``redis_url`` whose store lives under ``tmp``; raises
    RuntimeError when it exits or does not answer /healthz within ``timeout_s``."""
    port = free_port()
    api = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "service.app:create_app",
            "--port",
            str(port),
            "--log-level",
            "warning",
            *uvicorn_args,
        ],
        env=bench_env(tmp, redis_url),
        cwd=ROOT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_up(url, "/healthz", api, timeout_s)
        yield url, api
    finally:
        api.terminate()
        api.wait(10)


@contextmanager
def api_process(tmp: Path, *uvicorn_args: str, timeout_s: float = 30.0) -> Iterator[tuple[str, subprocess.Popen]]:
    """:func:`api_on` an embedded Redis whose data lives under ``tmp``."""
    with EmbeddedRedis(tmp / "redis") as redis_url, api_on(redis_url, tmp, *uvicorn_args, timeout_s=timeout_s) as out:
        yield out
