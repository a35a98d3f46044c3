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
    redis_url: str, tmp: Path, *uvicorn_args: str, timeout_s: float = 30.0, env: dict[str, str] | None = None
) -> Iterator[tuple[str, subprocess.Popen]]:
    """(base URL, API process) of an API on ``redis_url`` whose store lives under ``tmp``, uvicorn at
    log level warning unless ``uvicorn_args`` say otherwise (``--log-level info``: as ``prose
    serve``), ``env`` added to its environment, its output (the access log among it) written to
    ``tmp/api.log`` as a deployment's goes to its log collector; raises RuntimeError, with that
    log's end, when it exits or does not answer /healthz within ``timeout_s``."""
    port = free_port()
    tmp.mkdir(parents=True, exist_ok=True)
    log_path = tmp / "api.log"
    log = open(log_path, "wb")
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
        env={**bench_env(tmp, redis_url), **(env or {})},
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        try:
            wait_until_up(url, "/healthz", api, timeout_s)
        except RuntimeError as exc:
            tail = log_path.read_text(errors="replace")[-4000:]
            raise RuntimeError(f"{exc}\n--- the API's output ({log_path}) ends:\n{tail}") from None
        yield url, api
    finally:
        api.terminate()
        api.wait(10)
        log.close()


@contextmanager
def api_process(
    tmp: Path, *uvicorn_args: str, timeout_s: float = 30.0, env: dict[str, str] | None = None
) -> Iterator[tuple[str, subprocess.Popen]]:
    """:func:`api_on` an embedded Redis whose data lives under ``tmp``."""
    with (
        EmbeddedRedis(tmp / "redis") as redis_url,
        api_on(redis_url, tmp, *uvicorn_args, timeout_s=timeout_s, env=env) as out,
    ):
        yield out
