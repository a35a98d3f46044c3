"""ASGI middleware of the API: the request-latency histogram, and a 413 decided from the declared
Content-Length before any of the body is read."""

from __future__ import annotations

import time

from prometheus_client import Histogram

from service.problems import problem_response


class Instrument:
    def __init__(self, app, latency: Histogram, max_body_bytes: int):
        self.app, self.latency, self.max_body_bytes = app, latency, max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        length = dict(scope.get("headers") or []).get(b"content-length")
        limit = self.max_body_bytes
        try:
            if length is not None and length.isdigit() and int(length) > limit:
                resp = problem_response(
                    413,
                    "too-large",
                    f"the request body ({int(length)} bytes) is larger than the "
                    f"{limit}-byte limit (PROSE_MAX_UPLOAD_BYTES)",
                    scope["path"],
                    {"Connection": "close"},
                )
                await resp(scope, receive, send_wrapper)
            else:
                await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", "unmatched")
            self.latency.labels(scope["method"], label, str(status["code"])).observe(time.perf_counter() - start)
