"""Exception handlers: every error the API answers is a problem document (:mod:`service.problems`)."""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import Scope

from jobs.capabilities import NoWorker
from jobs.redact import strip_paths
from jobs.submission import Conflict, NotFound
from prose.config import ConfigError
from prose.io.capture import CaptureError
from service.problems import ProblemError, problem_response
from service.uploads import BadRequest, TooLarge, UnsupportedMedia

log = logging.getLogger("prose.api")


async def _problem(request: Request, exc: ProblemError):
    return problem_response(exc.status, exc.slug, exc.detail, request.url.path, exc.headers, **exc.extra)


async def _bad_request(request: Request, exc: BadRequest):
    return problem_response(400, "bad-request", str(exc), request.url.path)


async def _too_large(request: Request, exc: TooLarge):
    return problem_response(413, "too-large", str(exc), request.url.path, {"Connection": "close"})


async def _unsupported(request: Request, exc: UnsupportedMedia):
    return problem_response(415, "unsupported-media-type", str(exc), request.url.path)


async def _invalid_capture(store: Path, request: Request, exc: CaptureError):
    # The reader names the stored file; the client knows it by its part name only.
    return problem_response(422, "invalid-capture", strip_paths(str(exc), [store]), request.url.path)


async def _invalid_options(store: Path, request: Request, exc: ConfigError):
    """A configuration error that no route turned into its own problem: still the client's (422)."""
    return problem_response(422, "invalid-options", strip_paths(str(exc), [store]), request.url.path)


async def _no_worker(request: Request, exc: NoWorker):
    return problem_response(503, "no-worker", str(exc), request.url.path, {"Retry-After": str(exc.retry_after_s)})


async def _not_found(request: Request, exc: NotFound):
    return problem_response(404, "not-found", str(exc), request.url.path)


async def _conflict(request: Request, exc: Conflict):
    return problem_response(409, "conflict", str(exc), request.url.path)


async def _redis_down(request: Request, exc: redis.RedisError):
    log.error("Redis error on %s: %s", request.url.path, exc)
    return problem_response(
        503,
        "queue-unavailable",
        f"the job queue (Redis) is unavailable: {exc}; retry later",
        request.url.path,
        {"Retry-After": "5"},
    )


async def _invalid_request(request: Request, exc: RequestValidationError):
    detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
    return problem_response(422, "invalid-request", detail, request.url.path)


def allowed_methods(app: FastAPI, scope: Scope) -> list[str]:
    """Every method of every route matching the path: Starlette's 405 lists only the first route's
    (GET /jobs/{id} and DELETE /jobs/{id} are two routes)."""
    methods: set[str] = set()
    for route in app.router.routes:
        if route.matches(scope)[0] != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


async def _http_error(request: Request, exc: StarletteHTTPException):
    headers = exc.headers
    if exc.status_code == 405:
        headers = {**(headers or {}), "Allow": ", ".join(allowed_methods(request.app, request.scope))}
    return problem_response(exc.status_code, "http-error", str(exc.detail), request.url.path, headers)


def install(app: FastAPI, store: Path) -> None:
    """Register the handlers; ``store``: the store's root, kept out of error messages."""
    for exc, handler in (
        (ProblemError, _problem),
        (BadRequest, _bad_request),
        (TooLarge, _too_large),
        (UnsupportedMedia, _unsupported),
        (CaptureError, partial(_invalid_capture, store)),
        (ConfigError, partial(_invalid_options, store)),
        (NoWorker, _no_worker),
        (NotFound, _not_found),
        (Conflict, _conflict),
        (redis.RedisError, _redis_down),
        (RequestValidationError, _invalid_request),
        (StarletteHTTPException, _http_error),
    ):
        # Starlette types a handler as taking any Exception; each of these takes the class it is registered for
        app.add_exception_handler(exc, handler)  # type: ignore[arg-type]
