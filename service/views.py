"""The JSON answers about a job or scan: its status body, the 202 of a submission, its artifacts.

Files of the store are read in the thread pool; everything else here is pure but the poll path
(:func:`poll_response`), which reads the stored body of :mod:`jobs.records`.
"""

from __future__ import annotations

import json
from pathlib import Path

from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from jobs.records import TERMINAL, AsyncJobRecords, JobRecord, resource_links, status_body
from jobs.store import LocalStore
from service.deps import not_found
from service.problems import ProblemError


def require_succeeded(rec: JobRecord) -> None:
    """409 (with ``Retry-After`` while it may still succeed) unless the job succeeded: what its
    result, report and other outputs answer before then."""
    if rec.status != "succeeded":
        why = f": {rec.error['detail']}" if rec.error else ""
        raise ProblemError(
            409,
            "not-ready",
            f"job {rec.id} is {rec.status}{why}",
            {"Retry-After": "1"} if rec.status not in TERMINAL else None,
        )


ARTIFACT_TYPES = {
    ".json": "application/json",
    ".ply": "application/octet-stream",
    ".png": "image/png",
    ".jpg": "image/jpeg",
}


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


async def status_response(rec: JobRecord, store: LocalStore, poll_after_s: int) -> JSONResponse:
    """The status body, with ``Retry-After`` while the job runs. Only a succeeded job's document
    is read (in the thread pool): the poll of a running job stays on the event loop."""
    document = None
    if rec.status == "succeeded":
        name = "scan.json" if rec.kind == "scan" else "result.json"
        document = await run_in_threadpool(read_json, store.job_dir(rec.id) / name)
    headers = {} if rec.status in TERMINAL else {"Retry-After": str(poll_after_s)}
    return JSONResponse(status_body(rec, document), headers=headers)


async def poll_response(
    records: AsyncJobRecords, store: LocalStore, job_id: str, owner: str, kind: str, poll_after_s: int
) -> Response:
    """``GET /jobs/{id}`` / ``GET /scans/{id}``: the stored body as it is (one HMGET, nothing
    parsed, nothing serialised) while the job has not succeeded and the body is that of the
    latest write; otherwise the whole record is read and the body built (:func:`status_response`)."""
    poll = await records.poll(job_id)
    if poll is None or poll.owner != owner or poll.kind != kind:
        raise not_found(kind, job_id)
    if poll.body is not None and poll.status != "succeeded":
        headers = {} if poll.status in TERMINAL else {"Retry-After": str(poll_after_s)}
        return Response(poll.body, media_type="application/json", headers=headers)
    rec = await records.get(job_id)
    if rec is None or rec.owner != owner or rec.kind != kind:
        raise not_found(kind, job_id)
    return await status_response(rec, store, poll_after_s)


def accepted_response(rec: JobRecord, replay: bool = False) -> JSONResponse:
    """202 of ``POST /register`` / ``POST /scans`` (``replay``: an Idempotency-Key seen before)."""
    links = resource_links(rec.kind, rec.id)
    body = {"id": rec.id, "status": rec.status, "created_at": rec.created_at, "links": links}
    headers = {"Location": links["self"]}
    if replay:
        headers["Idempotent-Replayed"] = "true"
    return JSONResponse(body, status_code=202, headers=headers)


def artifact_list(store: LocalStore, job_id: str) -> list[dict]:
    """The job's downloadable files (hidden and unknown types left out); reads the folder."""
    folder = store.job_dir(job_id)
    out = []
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        if path.is_file() and not path.name.startswith(".") and path.suffix in ARTIFACT_TYPES:
            out.append(
                {
                    "name": path.name,
                    "media_type": ARTIFACT_TYPES[path.suffix],
                    "size": path.stat().st_size,
                    "href": f"/jobs/{job_id}/artifacts/{path.name}",
                }
            )
    return out
