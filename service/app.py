"""The HTTP API (FastAPI). ``create_app(settings)`` builds it; ``prose serve`` runs it.

Routes: POST /register, GET|DELETE /jobs/{id}, GET /jobs/{id}/result, GET /jobs/{id}/artifacts[/{name}],
POST /scans, GET /scans/{id}, GET /healthz, /readyz, /metrics. Every error is a problem document
(``service.problems``).
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import time
from typing import Any

import redis
import redis.asyncio as aredis
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from prose.io.capture import CaptureError
from prose.config import ConfigError, build_config, json_object
from service import models
from jobs.records import TERMINAL, JobRecords
from jobs.metrics import RedisCollector
from service.problems import ProblemError, patch_openapi, problem_response, responses
from jobs.settings import Settings
from jobs.store import LocalStore
from jobs.submission import Conflict, NotFound, Upload, create_job, new_id
from service.uploads import BadRequest, TooLarge, UnsupportedMedia, read_form
from jobs.webhooks import CallbackRefused, check_callback_url
from jobs.planning import QUEUES
from workers.run import cancel_stage_jobs

log = logging.getLogger("prose.api")
ANONYMOUS = "anonymous"
_ARTIFACT_TYPES = {".json": "application/json", ".ply": "application/octet-stream", ".png": "image/png",
                   ".jpg": "image/jpeg"}


def _redis(settings: Settings) -> redis.Redis:
    if not settings.redis_url:
        raise RuntimeError("PROSE_REDIS_URL is not set: run `prose serve` (it starts an embedded Redis) or set it")
    return redis.Redis.from_url(settings.redis_url, socket_connect_timeout=2, socket_timeout=10,
                                health_check_interval=10)


def _aredis(app: FastAPI):
    """The app's ``redis.asyncio`` client for the running event loop (a new loop gets a new client:
    its connections belong to the loop that opened them)."""
    loop = asyncio.get_running_loop()
    cached = getattr(app.state, "aredis", None)
    if cached is None or cached[0] is not loop:
        settings: Settings = app.state.settings
        cached = (loop, aredis.Redis.from_url(settings.redis_url, socket_connect_timeout=2, socket_timeout=10,
                                              health_check_interval=10))
        app.state.aredis = cached
    return cached[1]


async def owner_of(request: Request) -> str:
    """The tenant of the request: the API key's hash prefix, or 'anonymous' when auth is off."""
    settings: Settings = request.app.state.settings
    if not settings.api_key_hashes:
        return ANONYMOUS
    key = request.headers.get("x-api-key")
    if not key:
        raise ProblemError(401, "unauthorized", "missing X-API-Key header", {"WWW-Authenticate": "ApiKey"})
    digest = hashlib.sha256(key.encode()).hexdigest()
    if digest not in settings.api_key_hashes:
        raise ProblemError(401, "unauthorized", "invalid API key", {"WWW-Authenticate": "ApiKey"})
    return "key_" + digest[:16]


def rate_limited_owner(request: Request, owner: str = Depends(owner_of)) -> str:
    settings: Settings = request.app.state.settings
    if settings.rate_limit_per_minute:
        who = owner if owner != ANONYMOUS else f"ip:{request.client.host if request.client else '-'}"
        window = int(time.time() // 60)
        key = f"prose:rate:{who}:{window}"
        conn = request.app.state.redis
        with conn.pipeline() as pipe:
            pipe.incr(key)
            pipe.expire(key, 120)
            count = pipe.execute()[0]
        if count > settings.rate_limit_per_minute:
            wait = int(60 - time.time() % 60) + 1
            raise ProblemError(429, "rate-limited", f"more than {settings.rate_limit_per_minute} submissions "
                               "per minute; retry later", {"Retry-After": str(wait)})
    return owner


def _links(kind: str, job_id: str) -> dict:
    base = f"/{'scans' if kind == 'scan' else 'jobs'}/{job_id}"
    out = {"self": base}
    if kind == "registration":
        out.update(result=f"{base}/result", artifacts=f"{base}/artifacts")
    return out


def _own(request: Request, job_id: str, owner: str, kind: str) -> dict:
    return _check_own(request.app.state.records.get(job_id), job_id, owner, kind)


async def _aown(request: Request, job_id: str, owner: str, kind: str) -> dict:
    if request.app.state.redis is None:
        raise RuntimeError("PROSE_REDIS_URL is not set: run `prose serve` (it starts an embedded Redis) or set it")
    return _check_own(await JobRecords.aget(_aredis(request.app), job_id), job_id, owner, kind)


def _check_own(rec: dict | None, job_id: str, owner: str, kind: str) -> dict:
    if rec is None or rec.get("owner") != owner or rec.get("kind") != kind:
        raise ProblemError(404, "not-found", f"{'scan' if kind == 'scan' else 'job'} {job_id!r} not found")
    return rec


def _progress(rec: dict) -> list[dict]:
    keep = ("stage", "role", "queue", "state", "skipped", "cached", "reused", "attempts", "started_at",
            "finished_at", "duration_s", "error", "info")
    return [{k: p.get(k) for k in keep if k in p} for p in rec["progress"]]


def _status_body(request: Request, rec: dict) -> dict:
    body = {"id": rec["id"], "kind": rec["kind"], "status": rec["status"], "stage": rec.get("stage"),
            "progress": _progress(rec), "error": rec.get("error"), "created_at": rec["created_at"],
            "updated_at": rec.get("updated_at"), "links": _links(rec["kind"], rec["id"])}
    store: LocalStore = request.app.state.store
    if rec["status"] == "succeeded":
        name = "scan.json" if rec["kind"] == "scan" else "result.json"
        path = store.job_dir(rec["id"]) / name
        doc = json.loads(path.read_text()) if path.is_file() else None
        if rec["kind"] == "scan":
            body.update(doc or {})
        else:
            body["result"] = doc
    return body


def _status_response(request: Request, rec: dict, code: int = 200, extra_headers: dict | None = None) -> JSONResponse:
    headers = dict(extra_headers or {})
    if rec["status"] not in TERMINAL:
        headers["Retry-After"] = str(request.app.state.settings.poll_after_s)
    return JSONResponse(_status_body(request, rec), status_code=code, headers=headers)


async def _astatus_response(request: Request, rec: dict) -> JSONResponse:
    if rec["status"] == "succeeded":
        return await run_in_threadpool(_status_response, request, rec)
    return _status_response(request, rec)


def _payload_digest(form, scans: dict[str, str]) -> str:
    doc = {"options": json.loads(form.fields["options"]) if form.fields.get("options") else {},
           "callback_url": form.fields.get("callback_url"), "files": {n: f.sha256 for n, f in form.files.items()},
           "scans": scans}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


async def _submit(request: Request, owner: str, kind: str) -> JSONResponse:
    """Shared body of POST /register and POST /scans."""
    app = request.app
    settings: Settings = app.state.settings
    job_id = new_id(kind)
    files = ("reference", "source") if kind == "registration" else ("capture",)
    texts = ("options", "callback_url") + (("reference_scan", "source_scan") if kind == "registration" else ())
    role_of = {"capture": "reference"}
    form = await read_form(request.stream(), request.headers.get("content-type"), settings.max_upload_bytes,
                           files, texts, lambda name, suffix: app.state.store.upload_path(job_id, role_of.get(name, name), suffix))
    try:
        return await _accept(request, owner, kind, job_id, form)
    except BaseException:
        form.discard()
        raise


def _inputs(kind: str, form) -> tuple[dict[str, Upload], dict[str, str]]:
    if kind == "scan":
        if "capture" not in form.files:
            raise BadRequest("missing the 'capture' file part")
        f = form.files["capture"]
        return {"reference": Upload(f.path, f.sha256)}, {}
    uploads, scans = {}, {}
    for role in ("reference", "source"):
        has_file, scan = role in form.files, (form.fields.get(f"{role}_scan") or "").strip()
        if has_file and scan:
            raise BadRequest(f"give either the '{role}' file or '{role}_scan', not both")
        if not has_file and not scan:
            raise BadRequest(f"missing '{role}': send a capture file part or a '{role}_scan' id")
        if has_file:
            uploads[role] = Upload(form.files[role].path, form.files[role].sha256)
        else:
            scans[role] = scan
    return uploads, scans


async def _accept(request: Request, owner: str, kind: str, job_id: str, form) -> JSONResponse:
    app = request.app
    settings: Settings = app.state.settings
    uploads, scans = _inputs(kind, form)
    try:
        options = settings.with_default_options(json_object(form.fields.get("options"), "options"))
        conf = build_config(options)
    except ConfigError as exc:
        raise ProblemError(400 if "not valid JSON" in str(exc) or "JSON object" in str(exc) else 422,
                           "invalid-options", str(exc)) from None
    callback = (form.fields.get("callback_url") or "").strip() or None
    if callback:
        if not settings.webhook_secret:
            raise ProblemError(422, "callback-refused", "callback_url given but the server has no webhook secret "
                               "configured (PROSE_WEBHOOK_SECRET)")
        try:
            await run_in_threadpool(check_callback_url, callback, settings.allow_private_callbacks)
        except CallbackRefused as exc:
            raise ProblemError(422, "callback-refused", str(exc)) from None
    idem = request.headers.get("idempotency-key")
    idem_key = None
    if idem is not None:
        if not 1 <= len(idem) <= 255:
            raise ProblemError(400, "bad-idempotency-key", "Idempotency-Key must be 1 to 255 characters")
        idem_key = f"prose:idem:{owner}:{kind}:{hashlib.sha256(idem.encode()).hexdigest()}"
        digest = _payload_digest(form, scans)
        claim = json.dumps({"digest": digest, "job_id": job_id})
        if not app.state.redis.set(idem_key, claim, nx=True, ex=settings.job_ttl_s):
            stored = json.loads(app.state.redis.get(idem_key) or "{}")
            if stored.get("digest") != digest:
                raise ProblemError(422, "idempotency-mismatch", "this Idempotency-Key was used with a different "
                                   "payload; use a new key for a new request")
            form.discard()
            rec = app.state.records.get(stored["job_id"])
            if rec is None:
                raise ProblemError(409, "conflict", "the job of this Idempotency-Key no longer exists")
            return _accepted(rec, replay=True)
    try:
        rec = await run_in_threadpool(create_job, app.state.redis, settings, job_id, kind, owner, conf, options,
                                      uploads, scans, callback)
    except BaseException:
        if idem_key:
            app.state.redis.delete(idem_key)
        raise
    return _accepted(rec)


def _accepted(rec: dict, replay: bool = False) -> JSONResponse:
    body = {"id": rec["id"], "status": rec["status"], "created_at": rec["created_at"],
            "links": _links(rec["kind"], rec["id"])}
    headers = {"Location": body["links"]["self"]}
    if replay:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(body, status_code=202, headers=headers)


_MULTIPART_REGISTER = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "properties": {
        "reference": {"type": "string", "format": "binary", "description": "Reference capture (.zip bundle or images, or a video)."},
        "source": {"type": "string", "format": "binary", "description": "Source capture, registered onto the reference."},
        "reference_scan": {"type": "string", "description": "Id of a stored scan used as the reference (instead of the file)."},
        "source_scan": {"type": "string", "description": "Id of a stored scan used as the source."},
        "options": {"type": "string", "description": "JSON object: any part of the pipeline configuration (backends, thresholds, frame sampling)."},
        "callback_url": {"type": "string", "format": "uri", "description": "Webhook called on completion (Standard Webhooks signature)."}}}}}}}
_MULTIPART_SCAN = {"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
    "type": "object", "required": ["capture"], "properties": {
        "capture": {"type": "string", "format": "binary", "description": "The capture to parse into a scene graph."},
        "options": {"type": "string", "description": "JSON object: pipeline configuration."},
        "callback_url": {"type": "string", "format": "uri"}}}}}}}


def _install_handlers(app: FastAPI) -> None:
    def instance(request: Request) -> str:
        return request.url.path

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError):
        return problem_response(exc.status, exc.slug, exc.detail, instance(request), exc.headers, **exc.extra)

    @app.exception_handler(BadRequest)
    async def _bad(request: Request, exc: BadRequest):
        return problem_response(400, "bad-request", str(exc), instance(request))

    @app.exception_handler(TooLarge)
    async def _large(request: Request, exc: TooLarge):
        return problem_response(413, "too-large", str(exc), instance(request), {"Connection": "close"})

    @app.exception_handler(UnsupportedMedia)
    async def _media(request: Request, exc: UnsupportedMedia):
        return problem_response(415, "unsupported-media-type", str(exc), instance(request))

    @app.exception_handler(CaptureError)
    async def _capture(request: Request, exc: CaptureError):
        # The reader names the stored file; the client knows it by its part name only.
        uploads = re.escape(str(app.state.store.root / "uploads")) + r"/[^/\s]+/"
        return problem_response(422, "invalid-capture", re.sub(uploads, "", str(exc)), instance(request))

    @app.exception_handler(NotFound)
    async def _nf(request: Request, exc: NotFound):
        return problem_response(404, "not-found", str(exc), instance(request))

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict):
        return problem_response(409, "conflict", str(exc), instance(request))

    @app.exception_handler(redis.RedisError)
    async def _redis_down(request: Request, exc: redis.RedisError):
        log.error("Redis error on %s: %s", request.url.path, exc)
        return problem_response(503, "queue-unavailable", f"the job queue (Redis) is unavailable: {exc}; retry later",
                                instance(request), {"Retry-After": "5"})

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return problem_response(422, "invalid-request", detail, instance(request))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        headers = exc.headers
        if exc.status_code == 405:
            headers = {**(headers or {}), "Allow": ", ".join(_allowed_methods(app, request.scope))}
        return problem_response(exc.status_code, "http-error", str(exc.detail), instance(request), headers)


def _allowed_methods(app: FastAPI, scope: dict) -> list[str]:
    """Every method of every route matching the path: Starlette's 405 lists only the first route's
    (GET /jobs/{id} and DELETE /jobs/{id} are two routes)."""
    methods: set[str] = set()
    for route in app.router.routes:
        if route.matches(scope)[0] != Match.NONE:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


class _Instrument:
    """ASGI middleware: request latency histogram, and a 413 from Content-Length before reading."""

    def __init__(self, app, state):
        self.app, self.state = app, state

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
        limit = self.state.settings.max_upload_bytes
        try:
            if length is not None and length.isdigit() and int(length) > limit:
                resp = problem_response(413, "too-large", f"the request body ({int(length)} bytes) is larger than the "
                                        f"{limit}-byte limit (PROSE_MAX_UPLOAD_BYTES)", scope["path"], {"Connection": "close"})
                await resp(scope, receive, send_wrapper)
            else:
                await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", "unmatched")
            self.state.latency.labels(scope["method"], label, str(status["code"])).observe(time.perf_counter() - start)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    app = FastAPI(title="PROSE", version=__import__("prose").__version__,
                  description="Registers two captures of the same indoor space: the rigid transform, the object "
                              "correspondences and a scene graph per capture. Errors are application/problem+json.")
    app.state.settings = settings
    app.state.redis = _redis(settings) if settings.redis_url else None
    app.state.records = JobRecords(app.state.redis, settings.job_ttl_s) if app.state.redis else None
    app.state.store = LocalStore(settings.store_dir)
    app.state.registry = CollectorRegistry()
    app.state.latency = Histogram("prose_http_request_duration_seconds", "HTTP request latency.",
                                  ["method", "route", "status"], registry=app.state.registry,
                                  buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30))
    if app.state.redis is not None:
        app.state.registry.register(RedisCollector(lambda: app.state.redis))
    _install_handlers(app)
    app.add_middleware(_Instrument, state=app.state)
    _routes(app)
    base_openapi = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = patch_openapi(base_openapi())
        return app.openapi_schema

    app.openapi = openapi
    return app


def _routes(app: FastAPI) -> None:
    sub_errors = responses(400, 401, 404, 409, 413, 415, 422, 429, 503)

    @app.post("/register", status_code=202, response_model=models.Accepted, responses=sub_errors,
              openapi_extra=_MULTIPART_REGISTER, summary="Submit a registration of two captures")
    async def register(request: Request, owner: str = Depends(rate_limited_owner)):
        return await _submit(request, owner, "registration")

    @app.post("/scans", status_code=202, response_model=models.Accepted, responses=sub_errors,
              openapi_extra=_MULTIPART_SCAN, summary="Parse one capture into a reusable scan")
    async def scans(request: Request, owner: str = Depends(rate_limited_owner)):
        return await _submit(request, owner, "scan")

    # The poll path: async end to end (one pipelined Redis read, no thread-pool hop) unless the job
    # succeeded, when its result file is read in the thread pool.
    @app.get("/jobs/{job_id}", response_model=models.JobStatus, responses=responses(401, 404, 503))
    async def job(request: Request, job_id: str, owner: str = Depends(owner_of)):
        return await _astatus_response(request, await _aown(request, job_id, owner, "registration"))

    @app.get("/scans/{scan_id}", response_model=models.ScanStatus, responses=responses(401, 404, 503))
    async def scan(request: Request, scan_id: str, owner: str = Depends(owner_of)):
        return await _astatus_response(request, await _aown(request, scan_id, owner, "scan"))

    @app.get("/jobs/{job_id}/result", response_model=dict[str, Any], responses=responses(401, 404, 409, 503),
             summary="The result document (prose.result/1) of a succeeded job")
    def result(request: Request, job_id: str, owner: str = Depends(owner_of)):
        rec = _own(request, job_id, owner, "registration")
        if rec["status"] != "succeeded":
            why = f": {rec['error']['detail']}" if rec.get("error") else ""
            raise ProblemError(409, "not-ready", f"job {job_id} is {rec['status']}{why}",
                               {"Retry-After": "1"} if rec["status"] not in TERMINAL else None)
        path = app.state.store.job_dir(job_id) / "result.json"
        if not path.is_file():
            raise ProblemError(404, "not-found", f"the result of job {job_id} was deleted (retention)")
        return JSONResponse(json.loads(path.read_text()))

    @app.get("/jobs/{job_id}/artifacts", response_model=models.ArtifactList, responses=responses(401, 404, 503))
    def artifacts(request: Request, job_id: str, owner: str = Depends(owner_of)):
        _own(request, job_id, owner, "registration")
        return {"artifacts": _artifact_list(app, job_id)}

    @app.get("/jobs/{job_id}/artifacts/{name}", responses={200: {"content": {"application/octet-stream": {}}},
                                                           **responses(401, 404, 503)})
    def artifact(request: Request, job_id: str, name: str, owner: str = Depends(owner_of)):
        _own(request, job_id, owner, "registration")
        known = {a["name"]: a for a in _artifact_list(app, job_id)}
        if name not in known:
            raise ProblemError(404, "not-found", f"job {job_id} has no artifact {name!r}; see /jobs/{job_id}/artifacts")
        return FileResponse(app.state.store.job_dir(job_id) / name, media_type=known[name]["media_type"])

    @app.delete("/jobs/{job_id}", response_model=models.JobStatus, responses=responses(401, 404, 503),
                summary="Cancel a job (queued stages removed, the running one stopped) and free its storage")
    async def delete(request: Request, job_id: str, owner: str = Depends(owner_of)):
        rec = _own(request, job_id, owner, "registration")
        records: JobRecords = app.state.records
        if rec["status"] not in TERMINAL:
            records.transition(job_id, "canceled", ("queued", "running"),
                               error={"type": "urn:prose:problem:canceled", "title": "Canceled", "status": 409,
                                      "detail": "the job was canceled by DELETE /jobs/{id}"})
            await run_in_threadpool(cancel_stage_jobs, app.state.redis, rec)
            from jobs.webhooks import enqueue_delivery

            enqueue_delivery(app.state.redis, job_id)
        if app.state.settings.retention == "delete":
            app.state.store.delete_job(job_id)
        return _status_response(request, records.get(job_id))

    @app.get("/healthz", response_model=models.Health)
    async def healthz():
        return {"status": "ok"}

    @app.get("/readyz", response_model=models.Ready, responses=responses(503))
    def readyz(request: Request):
        try:
            conn = app.state.redis
            conn.ping()
            from rq import Worker

            workers = Worker.all(connection=conn)
            counts = {q: sum(q in w.queue_names() for w in workers) for q in QUEUES}
        except (redis.RedisError, AttributeError) as exc:
            return problem_response(503, "not-ready", f"Redis is unreachable: {exc}", "/readyz")
        missing = [q for q, n in counts.items() if n == 0]
        if missing:
            return problem_response(503, "not-ready", f"no worker listens on queue(s) {', '.join(missing)}",
                                    "/readyz", workers=counts)
        return {"status": "ready", "redis": "ok", "workers": counts}

    @app.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
    async def metrics():
        data = await run_in_threadpool(generate_latest, app.state.registry)
        return Response(data, media_type=CONTENT_TYPE_LATEST)


def _artifact_list(app: FastAPI, job_id: str) -> list[dict]:
    folder = app.state.store.job_dir(job_id)
    out = []
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        if path.is_file() and not path.name.startswith(".") and path.suffix in _ARTIFACT_TYPES:
            out.append({"name": path.name, "media_type": _ARTIFACT_TYPES[path.suffix], "size": path.stat().st_size,
                        "href": f"/jobs/{job_id}/artifacts/{path.name}"})
    return out
