"""``GET|DELETE /jobs/{id}``, ``GET /jobs/{id}/result``, ``GET /jobs/{id}/artifacts[/{name}]``.

The poll path (``GET /jobs/{id}``) is async end to end: one HMGET, and the stored status body sent
as it is (:func:`service.views.poll_response`), unless the job succeeded, when its record and
result file are read (the file in the thread pool).
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import FileResponse, JSONResponse
from starlette.concurrency import run_in_threadpool

from jobs.cancel import stop_stage_jobs
from jobs.records import TERMINAL
from jobs.retention import delete_job
from jobs.webhooks import enqueue_delivery
from service import models
from service.deps import OwnedJob, Owner, QueueDep, RecordsDep, SettingsDep, StoreDep
from service.problems import ProblemError, responses
from service.views import artifact_list, poll_response, read_json, require_succeeded, status_response

router = APIRouter(prefix="/jobs")

CANCELED = {
    "type": "urn:prose:problem:canceled",
    "title": "Canceled",
    "status": 409,
    "detail": "the job was canceled by DELETE /jobs/{id}",
}


@router.get("/{job_id}", response_model=models.JobStatus, responses=responses(401, 404, 503))
async def job(job_id: str, owner: Owner, records: RecordsDep, store: StoreDep, settings: SettingsDep):
    return await poll_response(records, store, job_id, owner, "registration", settings.poll_after_s)


@router.get(
    "/{job_id}/result",
    response_model=dict[str, Any],
    responses=responses(401, 404, 409, 503),
    summary="The result document (prose.result/1) of a succeeded job",
)
async def result(rec: OwnedJob, store: StoreDep):
    require_succeeded(rec)
    doc = await run_in_threadpool(read_json, store.job_dir(rec.id) / "result.json")
    if doc is None:
        raise ProblemError(404, "not-found", f"the result of job {rec.id} was deleted (retention)")
    return JSONResponse(doc)


@router.get("/{job_id}/artifacts", response_model=models.ArtifactList, responses=responses(401, 404, 503))
async def artifacts(rec: OwnedJob, store: StoreDep):
    return {"artifacts": await run_in_threadpool(artifact_list, store, rec.id)}


@router.get(
    "/{job_id}/artifacts/{name}",
    responses={200: {"content": {"application/octet-stream": {}}}, **responses(401, 404, 503)},
)
async def artifact(job_id: str, name: str, rec: OwnedJob, store: StoreDep):
    known = {a["name"]: a for a in await run_in_threadpool(artifact_list, store, rec.id)}
    if name not in known:
        raise ProblemError(404, "not-found", f"job {job_id} has no artifact {name!r}; see /jobs/{job_id}/artifacts")
    return FileResponse(store.job_dir(job_id) / name, media_type=known[name]["media_type"])


@router.delete(
    "/{job_id}",
    response_model=models.JobStatus,
    responses=responses(401, 404, 503),
    summary="Cancel a job (queued stages removed, the running one stopped) and free its storage",
)
async def delete(rec: OwnedJob, records: RecordsDep, queue_conn: QueueDep, store: StoreDep, settings: SettingsDep):
    if (
        rec.status not in TERMINAL
        and await records.transition(rec.id, "canceled", ("queued", "running"), error=CANCELED) == "canceled"
    ):
        for e in await run_in_threadpool(stop_stage_jobs, queue_conn, rec):
            await records.update_progress(rec.id, e.role, e.stage, state="canceled")
        await run_in_threadpool(enqueue_delivery, queue_conn, rec, settings)
    if settings.retention == "delete":
        await run_in_threadpool(delete_job, queue_conn, store, rec.id)  # + the artifacts no other job uses
    now = await records.get(rec.id)
    if now is None:
        raise ProblemError(404, "not-found", f"job {rec.id} expired while it was being canceled")
    return await status_response(now, store, settings.poll_after_s)
