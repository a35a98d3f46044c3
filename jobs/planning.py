"""From the stage table (``prose.chain.STAGES``) to RQ jobs: one job per stage and capture,
chained with dependencies.

:func:`build_plan` gives one :class:`~jobs.records.PlanEntry` per stage job and its first
:class:`~jobs.records.StageProgress`. Entries whose stage is disabled, or whose artifacts come
from a stored scan, are not enqueued (their progress starts ``done``). Jobs carry ids only:
``workers.run.run_stage(job_id, stage, role)`` with the JSON serializer; the stage reads
everything else from the job record and the store.

Jobs finish in the order they came: every stage job is ranked by the submission time of its job
(``order``, kept in the :data:`~jobs.keys.STAGE_ORDER` sorted set), and a worker takes the
lowest-ranked stage job waiting on any of its queues, not the head of a queue
(:class:`workers.ready.ProseQueue`). A per-job rank rather than RQ's ``at_front`` for dependents:
at the front, the dependent readied *last* runs first, so two workers finishing stages of jobs 1
and 2 put job 2's next stage ahead of job 1's; and a stage that reaches its queue another way (a
retry, the stall sweep, the stranded-job requeue) would lose its place. A rank holds whichever
way a stage job got onto its queue, and is decided in one place, the dequeue.
"""

from __future__ import annotations

from typing import Any

from redis import Redis
from rq import Queue, Retry

from jobs.keys import STAGE_ORDER
from jobs.queues import QUEUES, STAGE_FUNC, queue
from jobs.records import PlanEntry, StageProgress
from prose.chain import BY_NAME, CAPTURE_STAGES, PAIR_STAGES, ROLES, Kind, Stage, capture_keys, pair_keys
from prose.config import PipelineConfig

Keys = dict[str, dict[str, str | None]]

#: How long a stage job keeps its rank (seconds after its job's submission). Older ranks are
#: dropped at the next submission; a stage job without a rank is taken first (as a webhook
#: delivery is), so a job older than this is not starved.
ORDER_KEEP_S = 7 * 24 * 3600


def rq_id(job_id: str, stage: str, role: str | None) -> str:
    return f"{job_id}-{role or 'pair'}-{stage}"


def _entry(
    job_id: str, stage: Stage, role: str | None, key: str | None, state: str, **progress: Any
) -> tuple[PlanEntry, StageProgress]:
    entry = PlanEntry(
        stage=stage.name,
        role=role,
        queue=stage.queue,
        rq_id=rq_id(job_id, stage.name, role),
        key=key,
        enqueue=state == "pending",
    )
    first = StageProgress(
        stage=stage.name,
        role=role,
        queue=stage.queue,
        state=state,
        attempts=0,
        skipped=key is None and stage.shared,
        **progress,
    )
    return entry, first


def _dependencies(stage: Stage, role: str | None, by_id: dict[tuple[str, str | None], PlanEntry]) -> list[str]:
    """RQ ids this stage waits for: its needs that are enqueued; a disabled or reused need passes
    its own needs on."""
    out: list[str] = []
    roles = [role] if stage.scope == "capture" else list(ROLES)
    for need in stage.needs:
        need_stage = BY_NAME[need]
        for r in roles if need_stage.scope == "capture" else [None]:
            entry = by_id.get((need, r))
            if entry is None:
                continue
            out += [entry.rq_id] if entry.enqueue else _dependencies(need_stage, r, by_id)
    return sorted(set(out))


def _capture_entries(
    job_id: str, role: str, keys: dict[str, str | None], reused: bool
) -> list[tuple[PlanEntry, StageProgress]]:
    out = []
    for stage in CAPTURE_STAGES:
        key = keys[stage.name]
        if key is None:
            out.append(_entry(job_id, stage, role, None, "done"))
        elif reused:
            out.append(_entry(job_id, stage, role, key, "done", reused=True, cached=True))
        else:
            out.append(_entry(job_id, stage, role, key, "pending"))
    return out


def build_plan(
    job_id: str, kind: Kind, conf: PipelineConfig, digests: dict[str, str], scan_keys: Keys | None = None
) -> tuple[list[PlanEntry], list[StageProgress], Keys]:
    """The plan of a registration (both roles + pair stages) or a scan (``reference`` only + finalize).

    ``digests``: role -> upload sha256 (or the scan's digest); ``scan_keys``: role -> the stored
    scan's capture keys, which must equal the keys this configuration gives (checked by the API).
    Returns (plan, first progress entries, keys) with keys = {role: {stage: key}, "pair": {stage: key}}.
    """
    scan_keys = scan_keys or {}
    roles = ["reference"] if kind == "scan" else list(ROLES)
    keys: Keys = {r: capture_keys(conf, digests[r]) for r in roles}
    rows = [row for r in roles for row in _capture_entries(job_id, r, keys[r], r in scan_keys)]
    if kind == "scan":
        rows.append(_entry(job_id, BY_NAME["finalize"], "reference", None, "pending"))
    else:
        keys["pair"] = pair_keys(conf, keys)
        rows += [_entry(job_id, stage, None, keys["pair"][stage.name], "pending") for stage in PAIR_STAGES]
    plan = [entry for entry, _ in rows]
    by_id = {(e.stage, e.role): e for e in plan}
    for e in plan:
        if not e.enqueue:
            continue
        if kind == "scan" and e.stage == "finalize":  # a scan ends on its capture stages
            e.depends_on = sorted(x.rq_id for x in plan if x.enqueue and x is not e)
        else:
            e.depends_on = _dependencies(BY_NAME[e.stage], e.role, by_id)
    return plan, [progress for _, progress in rows], keys


def enqueue_plan(
    conn: Redis, job_id: str, plan: list[PlanEntry], timeouts: dict[str, int], retries: int, order: float
) -> None:
    """Enqueue every pending entry, dependencies first (the plan is in table order), each ranked
    ``order`` (the job's submission time, Unix seconds: earlier jobs' stages are taken first)."""
    pending = {e.rq_id: order for e in plan if e.enqueue}
    with conn.pipeline() as pipe:
        pipe.zremrangebyscore(STAGE_ORDER, "-inf", f"({order - ORDER_KEEP_S}")
        if pending:
            pipe.zadd(STAGE_ORDER, pending)
        pipe.execute()
    queues: dict[str, Queue] = {name: queue(conn, name) for name in QUEUES}  # PlanEntry.queue is a str
    for e in plan:
        if not e.enqueue:
            continue
        queues[e.queue].enqueue(
            STAGE_FUNC,
            args=(job_id, e.stage, e.role),
            job_id=e.rq_id,
            depends_on=e.depends_on or None,
            job_timeout=timeouts[e.stage],
            retry=Retry(max=retries) if retries else None,
            result_ttl=3600,
            failure_ttl=24 * 3600,
            description=f"{e.stage} {e.role or 'pair'} of {job_id}",
        )
