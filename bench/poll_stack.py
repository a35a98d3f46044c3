"""In-process CPU of one poll through the API's ASGI layers, the Redis reply stubbed.

    python bench/poll_stack.py [--polls 20000]

No network and no Redis. The app comes from ``create_app``, its lifespan runs, and the poll
connection of its records is replaced by one that answers at once with the HMGET reply of a
queued job whose body is ready. The script prints the CPU per poll (``time.process_time``, warm
caches) through three entry points: the whole app (what uvicorn calls), the latency middleware
(``service.middleware.Instrument``) and the short cut alone (``service.poll.PollShortcut``).
The differences are what FastAPI's and Starlette's layers and the histogram cost per poll.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.poll_load import FLOOR_BODY  # noqa: E402
from jobs.settings import Settings  # noqa: E402
from service.app import create_app  # noqa: E402
from service.deps import ANONYMOUS  # noqa: E402
from service.middleware import Instrument  # noqa: E402
from service.poll import PollShortcut  # noqa: E402

#: owner, kind, status, rev, body_rev, body (jobs.records._POLL_FIELDS)
REPLY = [ANONYMOUS.encode(), b"registration", b"queued", b"3", b"3", FLOOR_BODY]
PATH = "/jobs/job_cafee603faa14f2dbe5e"


class StubPollConnection:
    async def execute(self, *args: str | bytes) -> list:
        return REPLY


def poll_scope(resources: Any) -> dict:
    """The scope uvicorn passes for an httpx client's ``GET /jobs/{id}``."""
    headers = [(b"host", b"127.0.0.1:8000"), (b"accept", b"*/*"), (b"accept-encoding", b"gzip, deflate")]
    headers += [(b"connection", b"keep-alive"), (b"user-agent", b"python-httpx/0.28.1")]
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": PATH,
        "raw_path": PATH.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": headers,
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
        "state": {"resources": resources},
    }


def inner(app: Any, kind: type) -> Any:
    """The middleware of type ``kind`` in ``app``'s stack (each layer's ``.app`` is the next)."""
    while not isinstance(app, kind):
        app = app.app
    return app


async def measure(polls: int) -> None:
    app = create_app(Settings(redis_url="redis://127.0.0.1:1/0"))
    lifespan = app.router.lifespan_context(app)
    state = await lifespan.__aenter__()
    resources = state["resources"]
    resources.records.poll_conn = StubPollConnection()
    sent: list[int] = []

    async def receive() -> dict:
        return {"type": "http.request", "body": b""}

    async def send(message: dict) -> None:
        if message["type"] == "http.response.start":
            sent.append(message["status"])

    stack = app.build_middleware_stack()
    for name, target in (
        ("whole app", app),
        ("latency middleware in", inner(stack, Instrument)),
        ("short cut alone", inner(stack, PollShortcut)),
    ):
        for _ in range(1000):
            await target(poll_scope(resources), receive, send)
        start = time.process_time()
        for _ in range(polls):
            await target(poll_scope(resources), receive, send)
        print(f"{name}: {(time.process_time() - start) / polls * 1e6:.1f} µs CPU per poll")
    await lifespan.__aexit__(None, None, None)
    if set(sent) != {200}:
        raise SystemExit(f"the polls were not all answered 200 by the short cut: {sorted(set(sent))}")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--polls", type=int, default=20000)
    asyncio.run(measure(p.parse_args().polls))
    return 0


if __name__ == "__main__":
    sys.exit(main())
