"""RFC 9457 problem details (``application/problem+json``)."""

from __future__ import annotations

from collections.abc import Mapping
from http import HTTPStatus

from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

MEDIA_TYPE = "application/problem+json"


class Problem(BaseModel):
    type: str = Field(description="URI naming the kind of problem (urn:prose:problem:<slug>).")
    title: str = Field(description="Short summary of the kind of problem.")
    status: int = Field(description="HTTP status code.")
    detail: str = Field(description="What went wrong with this request and what to do about it.")
    instance: str | None = Field(None, description="The request path.")


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(self, status: int, slug: str, detail: str, headers: dict[str, str] | None = None, **extra):
        super().__init__(detail)
        self.status, self.slug, self.detail, self.headers, self.extra = status, slug, detail, headers or {}, extra


def problem_response(
    status: int, slug: str, detail: str, instance: str | None = None, headers: Mapping[str, str] | None = None, **extra
) -> JSONResponse:
    body = {
        "type": f"urn:prose:problem:{slug}",
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
        "instance": instance,
        **extra,
    }
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def responses(*codes: int) -> dict:
    """OpenAPI ``responses`` entries for the given error codes."""
    return {
        c: {
            "description": HTTPStatus(c).phrase,
            "content": {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for c in codes
    }


def patch_openapi(spec: dict) -> dict:
    """Add the Problem schema, and document FastAPI's default 422 as the problem document it is."""
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    schemas["Problem"] = Problem.model_json_schema()
    for methods in spec.get("paths", {}).values():
        for op in methods.values():
            r422 = op.get("responses", {}).get("422")
            if r422 and "application/json" in r422.get("content", {}):
                op["responses"]["422"] = responses(422)[422]
    schemas.pop("HTTPValidationError", None)
    schemas.pop("ValidationError", None)
    return spec
