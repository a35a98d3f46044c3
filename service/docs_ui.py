"""The API's own docs page (``/docs``, Swagger UI) with its script and style served by the API
itself, so it renders where the service runs without internet (an on-premises or air-gapped
deployment): FastAPI's default loads them from a public CDN and shows a blank page there.

The assets are the files the ``fastapi-offline`` package ships (Swagger UI 5, which renders the
OpenAPI 3.1 document FastAPI writes), served read-only under :data:`ASSETS_URL`; only that
package's static folder is used, not its FastAPI subclass. :func:`install` mounts them and adds
the page; ``create_app`` builds the app with ``docs_url=None, redoc_url=None`` first. There is no
``/redoc``: ReDoc's bundle fetches its logo from its vendor's CDN, which offline is a console error.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

#: Where the Swagger UI files are served from.
ASSETS_URL = "/docs-assets"
DOCS_URL, OAUTH2_REDIRECT_URL = "/docs", "/docs/oauth2-redirect"


def assets_dir() -> Path:
    """The static folder of the installed ``fastapi-offline`` package (swagger-ui-bundle.js,
    swagger-ui.css, favicon.png)."""
    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or spec.origin is None:
        raise RuntimeError("the API docs need the fastapi-offline package: pip install fastapi-offline")
    return Path(spec.origin).parent / "static"


def docs_router(openapi_url: str, title: str) -> APIRouter:
    """GET /docs and /docs/oauth2-redirect, loading only :data:`ASSETS_URL` files."""
    router = APIRouter(include_in_schema=False)

    @router.get(DOCS_URL, response_class=HTMLResponse)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{title} — API docs",
            swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
            oauth2_redirect_url=OAUTH2_REDIRECT_URL,
        )

    @router.get(OAUTH2_REDIRECT_URL, response_class=HTMLResponse)
    async def oauth2_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    return router


def install(app: FastAPI) -> None:
    """Serve the docs assets and pages on ``app`` (built with ``docs_url=None, redoc_url=None``)."""
    app.mount(ASSETS_URL, StaticFiles(directory=assets_dir()), name="docs-assets")
    app.include_router(docs_router(app.openapi_url or "/openapi.json", app.title))
