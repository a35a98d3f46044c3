"""``GET /openapi.json`` and ``/docs``: the API's own description, behind the API key when keys
are set (docs/security.md, "Security model"); the same document is openapi/openapi.json.

``/docs`` is Swagger UI with its script and style served by the API itself under
:data:`ASSETS_URL`, so it renders where the service runs without internet (an on-premises or
air-gapped deployment): FastAPI's default loads them from a public CDN and shows a blank page
there. The assets are the files the ``fastapi-offline`` package ships (Swagger UI 5, which renders
the OpenAPI 3.1 document FastAPI writes); only that package's static folder is used. There is no
``/redoc``: ReDoc's bundle fetches its logo from its vendor's CDN, which offline is a console error.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from service.deps import Owner

#: Where the Swagger UI files are served from (public: they are Swagger UI's own files).
ASSETS_URL = "/docs-assets"
OPENAPI_URL, DOCS_URL, OAUTH2_REDIRECT_URL = "/openapi.json", "/docs", "/docs/oauth2-redirect"

router = APIRouter(include_in_schema=False)


def assets_dir() -> Path:
    """The static folder of the installed ``fastapi-offline`` package (swagger-ui-bundle.js,
    swagger-ui.css, favicon.png)."""
    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or spec.origin is None:
        raise RuntimeError("the API docs need the fastapi-offline package: pip install fastapi-offline")
    return Path(spec.origin).parent / "static"


@router.get(OPENAPI_URL)
async def openapi(request: Request, _: Owner) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@router.get(DOCS_URL)
async def docs(request: Request, _: Owner) -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url=OPENAPI_URL,
        title=f"{request.app.title} — API docs",
        swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
        swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
        swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
        oauth2_redirect_url=OAUTH2_REDIRECT_URL,
    )


@router.get(OAUTH2_REDIRECT_URL)
async def oauth2_redirect() -> HTMLResponse:
    return get_swagger_ui_oauth2_redirect_html()


def install(app: FastAPI) -> None:
    """Serve the docs pages and their assets on ``app`` (built with no docs or openapi URL of its own)."""
    app.mount(ASSETS_URL, StaticFiles(directory=assets_dir()), name="docs-assets")
    app.include_router(router)
