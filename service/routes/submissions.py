"""``POST /register`` and ``POST /scans``: accept a job after checking everything checkable."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from jobs.submission import create_job, new_id
from prose.chain import Kind
from prose.config import PRESETS, ConfigError
from service import models
from service.deps import Resources, ResourcesDep, Submitter
from service.problems import ProblemError, responses
from service.submissions import IdempotencyClaim, options_problem, payload_digest, read_submission_form, submission
from service.views import accepted_response

router = APIRouter()
_ERRORS = responses(400, 401, 404, 409, 413, 415, 422, 429, 503)
_OPTIONS = (
    "JSON object: the stage parameters of the pipeline configuration (backends, thresholds, frame sampling) "
    'and optionally a named preset, {"preset": "foundation", ...}: '
    + ", ".join(sorted(PRESETS))
    + " (the presets of `prose register --preset`; the request's values win over its preset). Endpoints, "
    "credentials, model weights, devices and resource limits are the deployment's: setting one is a 422 "
    '(docs/security.md, "Security model"); the VLM server is chosen by name, vlm.endpoint. At most 64 KiB, 32 levels '
    "deep, integers of at most 18 digits, finite numbers."
)

_MULTIPART_REGISTER = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "reference": {
                            "type": "string",
                            "format": "binary",
                            "description": "Reference capture (.zip bundle or images, or a video).",
                        },
                        "source": {
                            "type": "string",
                            "format": "binary",
                            "description": "Source capture, registered onto the reference.",
                        },
                        "reference_scan": {
                            "type": "string",
                            "description": "Id of a stored scan used as the reference (instead of the file).",
                        },
                        "source_scan": {"type": "string", "description": "Id of a stored scan used as the source."},
                        "options": {"type": "string", "description": _OPTIONS},
                        "callback_url": {
                            "type": "string",
                            "format": "uri",
                            "description": "Webhook called on completion (Standard Webhooks signature).",
                        },
                    },
                }
            }
        },
    }
}
_MULTIPART_SCAN = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["capture"],
                    "properties": {
                        "capture": {
                            "type": "string",
                            "format": "binary",
                            "description": "The capture to parse into a scene graph.",
                        },
                        "options": {"type": "string", "description": _OPTIONS},
                        "callback_url": {"type": "string", "format": "uri"},
                    },
                }
            }
        },
    }
}


async def _submit(request: Request, kind: Kind, owner: str, res: Resources) -> JSONResponse:
    job_id = new_id(kind)
    form = await read_submission_form(request, kind, job_id, res.store, res.settings.max_upload_bytes)
    try:
        sub = await submission(form, kind, job_id, owner, res.settings)
        header = request.headers.get("idempotency-key")
        idem = None if header is None else IdempotencyClaim(res.redis, header, owner, kind, res.settings.job_ttl_s)
        if idem is not None and (earlier := await idem.claim(payload_digest(form, sub.scans), job_id)):
            form.discard()
            rec = await res.records.get(earlier)
            if rec is None:
                raise ProblemError(409, "conflict", "the job of this Idempotency-Key no longer exists")
            return accepted_response(rec, replay=True)
        try:
            rec = await create_job(res.records, res.queue_conn, res.settings, sub)
        except BaseException as exc:
            if idem is not None:
                await idem.release()
            if isinstance(exc, ConfigError):  # the configured stages do not fit together
                raise options_problem(exc, res.settings) from None
            raise
    except BaseException:
        form.discard()
        raise
    return accepted_response(rec)


@router.post(
    "/register",
    status_code=202,
    response_model=models.Accepted,
    responses=_ERRORS,
    openapi_extra=_MULTIPART_REGISTER,
    summary="Submit a registration of two captures",
)
async def register(request: Request, owner: Submitter, res: ResourcesDep):
    return await _submit(request, "registration", owner, res)


@router.post(
    "/scans",
    status_code=202,
    response_model=models.Accepted,
    responses=_ERRORS,
    openapi_extra=_MULTIPART_SCAN,
    summary="Parse one capture into a reusable scan",
)
async def scans(request: Request, owner: Submitter, res: ResourcesDep):
    return await _submit(request, "scan", owner, res)
