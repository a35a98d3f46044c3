"""The poll path's short cut: ``GET /jobs/{id}`` and ``GET /scans/{id}`` answered from the stored
status body (:mod:`jobs.records`) before FastAPI's routing and dependency resolution.

Why: on the development machine FastAPI's request handling alone costs ~0.45 ms of CPU per
request (``GET /healthz``, which does nothing, 0.70 ms in all against 0.24 ms for uvicorn with a
bare ASGI app), more than the poll's whole budget (0.5 ms). This middleware answers only the
common case, the one :func:`service.views.poll_response` answers with the stored body: a known
caller (:func:`service.deps.owner_of`), its own job of that kind, a body of the record's latest
write, a job that has not succeeded. Anything else (a missing or wrong key, an unknown job, a
stale body, a succeeded job, Redis unreachable) goes on to the route unchanged, which answers it
the documented way (problem details, the result document, 503). The route stays the definition
of the endpoint (OpenAPI, validation, errors); this is its cache in front.
"""

from __future__ import annotations

import redis
from fastapi import APIRouter
from starlette.routing import BaseRoute
from starlette.types import ASGIApp, Receive, Scope, Send

from jobs.records import TERMINAL
from service.access_log import POLL_PATH
from service.deps import Resources, owner_of
from service.problems import ProblemError

_KIND = {"jobs": "registration", "scans": "scan"}


def get_route(router: APIRouter, path: str) -> BaseRoute:
    """The GET route of ``path`` in ``router``."""
    return next(r for r in router.routes if getattr(r, "path", None) == path and "GET" in getattr(r, "methods", ()))


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope["headers"]:
        if key == name:
            return value.decode("latin-1")
    return None


class PollShortcut:
    """ASGI middleware; ``routes``: ``"jobs"`` / ``"scans"`` -> the route it stands in front of
    (set as ``scope["route"]``, so the latency histogram labels both paths alike)."""

    def __init__(self, app: ASGIApp, routes: dict[str, BaseRoute]):
        self.app, self.routes = app, routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET":
            match = POLL_PATH.fullmatch(scope["path"])
            if match is not None and await self._answer(scope, send, match[1], match[2]):
                return
        await self.app(scope, receive, send)

    async def _answer(self, scope: Scope, send: Send, collection: str, job_id: str) -> bool:
        """Send the stored body and return True, or send nothing and return False."""
        res: Resources | None = scope.get("state", {}).get("resources")
        if res is None:
            return False
        try:
            caller = owner_of(_header(scope, b"x-api-key"), res.settings)
            poll = await res.records.poll(job_id)
        except (ProblemError, redis.RedisError):
            return False
        if poll is None or poll.body is None or poll.status == "succeeded":
            return False
        if poll.owner != caller or poll.kind != _KIND[collection]:
            return False
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(poll.body)).encode())]
        if poll.status not in TERMINAL:
            headers.append((b"retry-after", str(res.settings.poll_after_s).encode()))
        scope["route"] = self.routes[collection]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": poll.body})
        return True
