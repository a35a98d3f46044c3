"""The HTTP API (FastAPI). ``create_app(settings)`` builds it; ``prose serve`` runs it.

Routes (``service.routes``): POST /register, POST /scans, GET|DELETE /jobs/{id},
GET /jobs/{id}/result, GET /jobs/{id}/report, GET /jobs/{id}/artifacts[/{name}], GET /scans/{id},
GET /healthz, /readyz, /metrics, and the API's description (/openapi.json, /docs with its assets
served by the API itself; behind the key when keys are set: ``service.routes.docs``). Their
dependencies (settings, Redis, records, the caller's key, ownership) are in ``service.deps``;
every error is a problem document (``service.handlers``).
"""

from __future__ import annotations

from fastapi import FastAPI
from prometheus_client import CollectorRegistry, Histogram

import prose
from jobs.settings import Settings
from jobs.store import LocalStore
from service import deps, handlers
from service.middleware import Instrument
from service.poll import PollShortcut, get_route
from service.problems import patch_openapi
from service.routes import docs, health, jobs, report, scans, submissions

_LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = CollectorRegistry()
    latency = Histogram(
        "prose_http_request_duration_seconds",
        "HTTP request latency.",
        ["method", "route", "status"],
        registry=metrics,
        buckets=_LATENCY_BUCKETS,
    )
    app = FastAPI(
        title="PROSE",
        version=prose.__version__,
        lifespan=deps.lifespan(settings, metrics),
        # Served by service.routes.docs instead: behind the API key, without a CDN.
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        description="Registers two captures of the same indoor space: the rigid transform, the object "
        "correspondences and a scene graph per capture. Errors are application/problem+json.",
    )
    handlers.install(app, LocalStore(settings.store_dir).root)
    for router in (submissions.router, jobs.router, report.router, scans.router, health.router):
        app.include_router(router)
    routes = {"jobs": get_route(jobs.router, "/jobs/{job_id}"), "scans": get_route(scans.router, "/scans/{scan_id}")}
    app.add_middleware(PollShortcut, routes=routes)  # inside Instrument: its answers are timed too
    app.add_middleware(Instrument, latency=latency, max_body_bytes=settings.max_upload_bytes)
    docs.install(app)
    base_openapi = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            app.openapi_schema = patch_openapi(base_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend the schema
    return app
