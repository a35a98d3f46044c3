"""Every Redis key the service writes besides RQ's own (``rq:*``), in one place.

- ``prose:job:<id>``, ``prose:job:<id>:progress``: a job or scan record (:mod:`jobs.records`);
- ``prose:job:<id>:runs``: ``"<role>/<stage>"`` -> when that stage of the job first completed (a
  second completion is a repeated run, :func:`jobs.metrics.first_completion`);
- ``prose:idem:<owner>:<kind>:<sha256 of the Idempotency-Key>``: JSON ``{digest, job_id}``, the
  job a key created and the digest of its payload (expires with the job record);
- ``prose:rate:<owner or ip:address>:<minute>``: submissions counted in one minute (expires
  after two);
- ``prose:metrics:*``: the worker-side Prometheus series (:mod:`jobs.metrics`);
- ``prose:workers``: hash, worker name -> JSON :class:`jobs.capabilities.Capabilities` (what the
  worker can run, refreshed by its heartbeat).
- ``prose:artifact:<stage>/<key>:refs``, ``prose:job:<id>:artifacts``, ``prose:artifacts:holders``:
  which jobs and scans use which stage artifacts (:mod:`jobs.retention`).
- ``prose:stage-order``: sorted set, RQ id of a stage job -> the submission time of its job (the
  order in which workers take stage jobs, :mod:`jobs.planning`).

:func:`reply_text` reads a reply of these (and RQ's) keys as text.
"""

from __future__ import annotations

PREFIX = "prose"

#: Hashes of the worker-side metrics (label|bucket -> count, see :mod:`jobs.metrics`).
STAGE_DURATION = f"{PREFIX}:metrics:stage_duration"
STAGE_RUNS = f"{PREFIX}:metrics:stage_runs"
VLM_DURATION = f"{PREFIX}:metrics:vlm_duration"
VLM_ERRORS = f"{PREFIX}:metrics:vlm_errors"
#: Hash of the workers' advertisements (name -> JSON, :mod:`jobs.capabilities`).
WORKERS = f"{PREFIX}:workers"
#: The ids of the jobs and scans holding references to stage artifacts (:mod:`jobs.retention`).
ARTIFACT_HOLDERS = f"{PREFIX}:artifacts:holders"
#: Sorted set of stage jobs by the submission time of their job (:mod:`jobs.planning`).
STAGE_ORDER = f"{PREFIX}:stage-order"


def job_key(job_id: str) -> str:
    return f"{PREFIX}:job:{job_id}"


def progress_key(job_id: str) -> str:
    return f"{job_key(job_id)}:progress"


def runs_key(job_id: str) -> str:
    return f"{job_key(job_id)}:runs"


def held_artifacts_key(job_id: str) -> str:
    """The ``<stage>/<key>`` names of the artifacts a job or scan uses (outlives the record)."""
    return f"{job_key(job_id)}:artifacts"


def artifact_refs_key(name: str) -> str:
    """The ids of the jobs and scans using the artifact ``name`` (``<stage>/<key>``)."""
    return f"{PREFIX}:artifact:{name}:refs"


def idempotency_key(owner: str, kind: str, key_digest: str) -> str:
    return f"{PREFIX}:idem:{owner}:{kind}:{key_digest}"


def rate_key(who: str, minute: int) -> str:
    return f"{PREFIX}:rate:{who}:{minute}"


def reply_text(reply: object) -> str:
    """A Redis key or value reply as text. The service's connections answer bytes (no
    ``decode_responses``), while redis-py types a reply as bytes or str (or, for commands with
    options, more); anything but those two is a caller's mistake."""
    if isinstance(reply, bytes):
        return reply.decode()
    if isinstance(reply, str):
        return reply
    raise TypeError(f"expected a bytes or str reply from Redis, got {type(reply).__name__}")
