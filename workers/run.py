"""The RQ entry point of every stage job: ``run_stage(job_id, stage, role)``.

It loads the job record, skips the stage when its artifact already exists for the same inputs
and configuration (a retry, a repeated scan), otherwise runs the stage's runner into a staging
folder that is published atomically. Progress and timings go to the job record; a stage error
fails the job with that error, cancels the job's other stage jobs and is not retried (only a
worker that died mid-stage is, see ``workers.pool``).

Each stage runs once per job: a stage job delivered again after its stage completed is not run
(outcome ``redelivered``), and a second completion of the same stage (two executions at once) is counted as outcome
``repeated`` of ``prose_stage_runs_total`` (:func:`jobs.metrics.first_completion`), which stays 0
while delivery is exactly once.
"""

from __future__ import annotations

import logging
import time
import traceback
from pathlib import Path

from rq.job import Job

from jobs.cancel import cancel_stage_jobs
from jobs.metrics import first_completion, record_stage
from jobs.queues import current_job
from jobs.records import TERMINAL, JobRecord, JobRecords, PlanEntry, now_iso
from jobs.redact import strip_paths
from jobs.settings import Settings, get_settings
from jobs.store import LocalStore
from jobs.webhooks import enqueue_delivery
from prose.chain import BY_NAME, Stage, StageInputs
from prose.config import build_config

log = logging.getLogger("prose.worker")


class JobGone(RuntimeError):
    """The job record is missing (deleted or expired)."""


def _loader(store: LocalStore, plan: list[PlanEntry]):
    """``(stage, role) -> output`` of a job's earlier stages, read from the store by their keys
    (each artifact loaded once per stage run)."""
    keys = {(e.stage, e.role): e.key for e in plan}
    loaded: dict[tuple[str, str | None], object] = {}

    def load(stage: str, role: str | None):
        if (stage, role) not in loaded:
            key = keys.get((stage, role))
            if key is None:
                raise RuntimeError(f"stage {stage!r} ({role or 'pair'}) has no artifact in this job")
            path = store.stage_dir(stage, key)
            if not path.is_dir():
                raise RuntimeError(f"the artifact of stage {stage!r} ({role or 'pair'}) is missing from the store")
            output = BY_NAME[stage].output
            if output is None:
                raise RuntimeError(f"stage {stage!r} has no artifact type; no later stage reads its output")
            loaded[(stage, role)] = output.load(path)
        return loaded[(stage, role)]

    return load, keys


def run_stage(job_id: str, stage: str, role: str | None) -> dict:
    settings = get_settings()
    rq_job = current_job()
    records = JobRecords(rq_job.connection, settings.job_ttl_s)
    rec = records.get(job_id)
    if rec is None:
        raise JobGone(f"job {job_id} no longer exists")
    if rec.status in TERMINAL:
        return {"skipped": f"job is {rec.status}"}
    if any(p.stage == stage and p.role == role and p.state == "done" for p in rec.progress):
        # a second delivery of a stage that completed: counted, never run again
        log.warning("job %s: stage %s (%s) delivered again after it completed; not run again", job_id, stage, role)
        record_stage(records.conn, stage, 0.0, "redelivered")
        return {"skipped": "stage already done"}
    records.transition(job_id, "running", ("queued",))
    records.set_fields(job_id, stage=stage)
    entry = records.update_progress(
        job_id, role, stage, state="running", started_at=now_iso(), worker=rq_job.worker_name
    )
    records.update_progress(job_id, role, stage, attempts=(entry.attempts or 0) + 1)
    start = time.perf_counter()
    try:
        info, cached = _execute(BY_NAME[stage], rec, role, LocalStore(settings.store_dir), settings)
    except Exception as exc:  # noqa: BLE001 - every stage error fails the job, with its message
        if records.status(job_id) == "canceled":
            rq_job.retries_left = 0
            records.update_progress(job_id, role, stage, state="canceled", finished_at=now_iso())
        else:
            _fail(records, settings, rq_job, rec, stage, role, exc)
        raise
    duration = round(time.perf_counter() - start, 4)
    records.update_progress(
        job_id, role, stage, state="done", finished_at=now_iso(), duration_s=duration, cached=cached, info=info
    )
    first = first_completion(records.conn, job_id, role, stage, settings.job_ttl_s)
    record_stage(records.conn, stage, duration, ("cached" if cached else "computed") if first else "repeated")
    if stage == "finalize" and records.transition(job_id, "succeeded", ("queued", "running")) == "succeeded":
        enqueue_delivery(records.conn, rec, settings)
    return {"stage": stage, "role": role, "cached": cached, "duration_s": duration}


def _execute(
    stage: Stage, rec: JobRecord, role: str | None, store: LocalStore, settings: Settings
) -> tuple[dict, bool]:
    # The VLM endpoint the job names is this worker's deployment's (its URL, key variable, model).
    conf = build_config(settings.resolve_endpoint(rec.options) if "vlm" in stage.config else rec.options)
    load, keys = _loader(store, rec.plan)
    key = keys[(stage.name, role)]
    if stage.shared and store.has_stage(stage.name, key):
        return {}, True
    upload = Path(_upload_path(rec, role)) if stage.name == "decode" else None
    if stage.shared:
        inputs = StageInputs(conf, role, load, rec.kind, upload)
        with store.publish_stage(stage.name, key) as out:
            inputs.workdir = out  # large arrays (decoded frames) are written where they are published
            stage.run(inputs).save(out)
    else:
        rec = JobRecords(current_job().connection).get(rec.id) or rec  # fresh timings
        inputs = StageInputs(conf, role, load, rec.kind, upload, timings(rec))
        stage.run(inputs).save(store.job_dir(rec.id, create=True))
    return inputs.info, False


def timings(rec: JobRecord) -> dict:
    """Seconds per stage from the job's progress (``timings_s`` of the result document):
    ``{role: {stage: s}}`` for capture stages, ``{stage: s}`` for pair stages, and ``total``
    (since submission)."""
    out: dict = {}
    for entry in rec.progress:
        if entry.duration_s is None or entry.skipped or entry.stage == "finalize":
            continue
        if entry.role is None:
            out[entry.stage] = entry.duration_s
        else:
            out.setdefault(entry.role, {})[entry.stage] = entry.duration_s
    out["total"] = round(time.time() - rec.created_at_ts, 4)
    return out


def _upload_path(rec: JobRecord, role: str | None) -> str:
    path = rec.uploads.get(role) if role is not None else None
    if not path:
        raise RuntimeError(f"job {rec.id} has no upload for {role}")
    return path


def _fail(
    records: JobRecords, settings: Settings, rq_job: Job, rec: JobRecord, stage: str, role: str | None, exc: Exception
) -> None:
    """Record the stage error, fail the job, cancel its other stage jobs; no retry of this error."""
    rq_job.retries_left = 0  # the stage's own error: retrying would fail the same way
    where = f"{stage}" + (f" ({role})" if role else "")
    message = strip_paths(str(exc), [settings.store_dir])  # what the client reads: no server paths
    detail = f"stage {where} failed: {message}"
    log.error("job %s: stage %s failed: %s\n%s", rec.id, where, exc, traceback.format_exc())
    records.update_progress(rec.id, role, stage, state="failed", finished_at=now_iso(), error=message)
    problem = {
        "type": "https://prose.dev/problems/stage-failed",
        "title": "A stage failed",
        "status": 500,
        "detail": detail,
        "stage": stage,
        "role": role,
        "error_type": type(exc).__name__,
    }
    if records.transition(rec.id, "failed", ("queued", "running"), error=problem) == "failed":
        cancel_stage_jobs(records, rec, keep=rq_job.id)
        enqueue_delivery(records.conn, rec, settings)
