"""Stopping the stage jobs of a job that ended early (canceled by the client, or failed).

The job's status is set first (:meth:`jobs.records.JobRecords.transition`), so a stage that
starts meanwhile sees a terminal job and does nothing; then every stage job that has not finished
is canceled (queued, deferred, scheduled) or stopped (running: a forking worker's work-horse is
killed, a GPU worker's stage is interrupted, see ``workers.worker``), and its progress entry is
marked ``canceled``.
"""

from __future__ import annotations

import logging

from redis import Redis
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

from jobs.records import JobRecord, JobRecords, PlanEntry

log = logging.getLogger("prose.jobs")

_CANCELABLE = (JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED, JobStatus.READY_TO_ENQUEUE)


def stop_stage_jobs(conn: Redis, rec: JobRecord, keep: str | None = None) -> list[PlanEntry]:
    """The queue side: cancel or stop every stage job of ``rec`` but ``keep`` (an RQ id); returns
    the plan entries that had not finished (their progress is to be marked canceled)."""
    unfinished = []
    for e in rec.plan:
        if not e.enqueue or e.rq_id == keep:
            continue
        try:
            job = Job.fetch(e.rq_id, connection=conn, serializer=JSONSerializer)
        except NoSuchJobError:  # expired, or never enqueued
            continue
        status = job.get_status(refresh=False)
        if status == JobStatus.STARTED:
            try:
                send_stop_job_command(conn, job.id, serializer=JSONSerializer)
            except (InvalidJobOperation, NoSuchJobError) as exc:  # it finished (or expired) meanwhile
                log.info("stop of %s not sent: %s", job.id, exc)
        elif status in _CANCELABLE:
            job.cancel()
        if status != JobStatus.FINISHED:
            unfinished.append(e)
    return unfinished


def cancel_stage_jobs(records: JobRecords, rec: JobRecord, keep: str | None = None) -> list[PlanEntry]:
    """:func:`stop_stage_jobs`, then the progress of each unfinished stage marked canceled."""
    unfinished = stop_stage_jobs(records.conn, rec, keep)
    for e in unfinished:
        records.update_progress(rec.id, e.role, e.stage, state="canceled")
    return unfinished
