"""The API's access log (``PROSE_ACCESS_LOG``, :mod:`service.access_log`): ``prose serve`` writes
uvicorn's line per request, without the polls answered 200 by default, all of them with ``all``,
none with ``off``."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from prose.client import wait_until_up
from service.access_log import AccessLogFilter
from service.redis_embedded import EmbeddedRedis, free_port
from tests.service.conftest import ROOT
from tests.service.test_serve import needs_redis


def access_record(method: str, path: str, status: int) -> logging.LogRecord:
    """A record as uvicorn's access logger makes it."""
    args = ("127.0.0.1:5000", method, path, "1.1", status)
    return logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d', args, None)


@pytest.mark.parametrize(
    ("method", "path", "status", "written"),
    [
        ("GET", "/jobs/0b7c", 200, False),  # a poll
        ("GET", "/scans/0b7c?x=1", 200, False),  # a scan's poll, with a query
        ("GET", "/jobs/0b7c", 404, True),  # an unknown job
        ("GET", "/jobs/0b7c", 401, True),  # a wrong key
        ("GET", "/jobs/0b7c", 503, True),  # Redis down
        ("GET", "/jobs/0b7c/result", 200, True),  # the result, not a poll
        ("DELETE", "/jobs/0b7c", 200, True),
        ("POST", "/register", 202, True),
        ("GET", "/healthz", 200, True),
    ],
)
def test_no_polls_drops_only_the_polls_answered_200(method, path, status, written):
    assert AccessLogFilter("no-polls").filter(access_record(method, path, status)) is written
    assert AccessLogFilter("all").filter(access_record(method, path, status)) is True
    assert AccessLogFilter("off").filter(access_record(method, path, status)) is False


def test_a_line_not_of_the_access_form_is_written_and_a_bad_mode_refused():
    other = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, "something else %s", ("x",), None)
    assert AccessLogFilter("no-polls").filter(other) is True
    with pytest.raises(ValueError, match="access log mode 'polls': expected all, no-polls or off"):
        AccessLogFilter("polls")


def serve_and_poll(tmp: Path, pair: dict, mode: str | None) -> str:
    """The output of ``prose serve`` (API only: on an embedded Redis, no workers) after a
    submission, three polls of its job, a poll of an unknown job and a health check."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_STORE_DIR": str(tmp / "store")}
    env.pop("PROSE_API_KEYS", None)
    env.pop("PROSE_ACCESS_LOG", None)
    if mode is not None:
        env["PROSE_ACCESS_LOG"] = mode
    with EmbeddedRedis(tmp / "redis") as redis_url:
        env["PROSE_REDIS_URL"] = redis_url
        port = free_port()
        log_path = tmp / f"serve-{mode}.log"
        with open(log_path, "wb") as log:
            serve = subprocess.Popen(
                [sys.executable, "-m", "prose.cli", "serve", "--port", str(port)],
                env=env,
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            try:
                url = f"http://127.0.0.1:{port}"
                wait_until_up(url, "/healthz", serve, timeout_s=60.0, interval_s=0.1)
                with httpx.Client(base_url=url, timeout=30) as c:
                    files = {r: (f"{r}.zip", pair[r].read_bytes()) for r in ("reference", "source")}
                    job_id = c.post("/register", files=files).json()["id"]
                    for _ in range(3):
                        assert c.get(f"/jobs/{job_id}").status_code == 200
                    assert c.get("/jobs/no-such-job").status_code == 404
            finally:
                serve.send_signal(signal.SIGTERM)
                serve.wait(30)
    return log_path.read_text()


@needs_redis
def test_prose_serve_writes_every_request_but_the_polls_unless_told(tmp_path, pair):
    default = serve_and_poll(tmp_path, pair, None)
    assert '"POST /register HTTP/1.1" 202' in default, default
    assert '"GET /jobs/no-such-job HTTP/1.1" 404' in default, default
    assert '"GET /healthz HTTP/1.1" 200' in default, default
    assert "GET /jobs/" in default and default.count('"GET /jobs/') == 1, default  # the 404 only

    everything = serve_and_poll(tmp_path, pair, "all")
    assert everything.count('"GET /jobs/') == 4, everything  # three polls and the 404
    assert '"POST /register HTTP/1.1" 202' in everything, everything

    none = serve_and_poll(tmp_path, pair, "off")
    assert "HTTP/1.1" not in none, none
    assert "Application startup complete" in none, none  # the server's own log stays
