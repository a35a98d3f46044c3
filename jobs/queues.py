"""The RQ queues of the service and the functions their jobs run (by name: jobs carry ids only).

- ``gpu``: stages that run a model on the accelerator (geometry, segmentation);
- ``vlm``: stages bound by requests to the VLM server (listing, correspondence);
- ``cpu``: everything else (decode, fusion, registration, finalize, webhook delivery).
"""

from __future__ import annotations

from redis import Redis
from rq import Queue, get_current_job
from rq.job import Job
from rq.serializers import JSONSerializer

from prose.chain import QUEUES

#: Queues whose workers run stages in their own process (no fork after CUDA is initialised, models
#: stay loaded; see ``workers.worker.GpuWorker``); the others fork a work-horse per job.
IN_PROCESS_QUEUES = ("gpu", "vlm")
#: The RQ function of every stage job: ``run_stage(job_id, stage, role)``.
STAGE_FUNC = "workers.run.run_stage"
#: The RQ function of a completion webhook: ``deliver(job_id)``.
WEBHOOK_FUNC = "jobs.webhooks.deliver"


def queue(conn: Redis, name: str) -> Queue:
    return Queue(name, connection=conn, serializer=JSONSerializer)


def current_job() -> Job:
    """The RQ job running this code; job functions read their Redis connection from it."""
    job = get_current_job()
    if job is None:
        raise RuntimeError("not inside an RQ job: job functions take their Redis connection from the running job")
    return job


def parse_queues(text: str) -> list[str]:
    """``"gpu,cpu"`` -> ``["gpu", "cpu"]``; ValueError naming unknown queues (or none given)."""
    names = [q.strip() for q in text.split(",") if q.strip()]
    unknown = sorted(set(names) - set(QUEUES))
    if unknown or not names:
        raise ValueError(f"unknown queue(s) {unknown}; use {', '.join(QUEUES)}")
    return names
