"""From the stage table to RQ jobs: one job per stage and capture, chained with dependencies.

:func:`build_plan` gives one entry ``{stage, role, queue, rq_id, key, enqueue, depends_on,
progress}`` per stage job; :func:`typed_plan` makes them the record's
:class:`~jobs.records.PlanEntry` list and first :class:`~jobs.records.StageProgress` entries.
Entries whose stage is disabled, or whose artifacts come from a stored scan, are not enqueued
(their progress starts ``done``). Jobs carry ids only: ``workers.run.run_stage(job_id, stage, role)`` with the JSON
serializer; the stage reads everything else from the job record and the store.
"""

from __future__ import annotations

from typing import Any

from redis import Redis
from rq import Retry

from prose.config import PipelineConfig
from jobs.queues import QUEUES, STAGE_FUNC, queue
from jobs.records import PlanEntry, StageProgress
from workers.stages import BY_NAME, CAPTURE_STAGES, PAIR_STAGES, ROLES, StageSpec, capture_keys, pair_keys


def rq_id(job_id: str, stage: str, role: str | None) -> str:
    return f"{job_id}-{role or 'pair'}-{stage}"


def _entry(job_id: str, spec: StageSpec, role: str | None, key: str | None, state: str, **progress: Any) -> dict:
    return {"stage": spec.name, "role": role, "queue": spec.queue, "rq_id": rq_id(job_id, spec.name, role),
            "key": key, "enqueue": state == "pending", "depends_on": [],
            "progress": {"stage": spec.name, "role": role, "queue": spec.queue, "state": state, "attempts": 0,
                         "skipped": key is None and spec.shared, **progress}}


def _dependencies(spec: StageSpec, role: str | None, by_id: dict[tuple[str, str | None], dict]) -> list[str]:
    """RQ ids this stage waits for: its needs that are enqueued; a disabled or reused need passes
    its own needs on."""
    out: list[str] = []
    roles = [role] if spec.scope == "capture" else list(ROLES)
    for need in spec.needs:
        need_spec = BY_NAME[need]
        for r in (roles if need_spec.scope == "capture" else [None]):
            entry = by_id.get((need, r))
            if entry is None:
                continue
            if entry["enqueue"]:
                out.append(entry["rq_id"])
            else:
                out += _dependencies(need_spec, r, by_id)
    return sorted(set(out))


def build_plan(job_id: str, kind: str, conf: PipelineConfig, digests: dict[str, str],
               scan_keys: dict[str, dict[str, str | None]] | None = None) -> tuple[list[dict], dict]:
    """The plan of a registration (both roles + pair stages) or a scan (``reference`` only + finalize).

    ``digests``: role -> upload sha256 (or the scan's digest); ``scan_keys``: role -> the stored
    scan's capture keys, which must equal the keys this configuration gives (checked by the API).
    Returns (plan, keys) with keys = {role: {stage: key}, "pair": {stage: key}}.
    """
    scan_keys = scan_keys or {}
    roles = ["reference"] if kind == "scan" else list(ROLES)
    keys: dict[str, dict[str, str | None]] = {r: capture_keys(conf, digests[r]) for r in roles}
    plan: list[dict] = []
    for role in roles:
        for spec in CAPTURE_STAGES:
            key = keys[role][spec.name]
            if key is None:
                plan.append(_entry(job_id, spec, role, None, "done"))
            elif role in scan_keys:
                plan.append(_entry(job_id, spec, role, key, "done", reused=True, cached=True))
            else:
                plan.append(_entry(job_id, spec, role, key, "pending"))
    if kind == "scan":
        plan.append(_entry(job_id, BY_NAME["finalize"], "reference", None, "pending"))
    else:
        keys["pair"] = pair_keys(conf, keys)
        for spec in PAIR_STAGES:
            plan.append(_entry(job_id, spec, None, keys["pair"][spec.name], "pending"))
    by_id = {(e["stage"], e["role"]): e for e in plan}
    for e in plan:
        if e["enqueue"]:
            spec = BY_NAME[e["stage"]]
            e["depends_on"] = (sorted(x["rq_id"] for x in plan if x["enqueue"] and x["role"] == "reference"
                                      and x is not e) if kind == "scan" and spec.name == "finalize"
                               else _dependencies(spec, e["role"], by_id))
    return plan, keys


def typed_plan(plan: list[dict]) -> tuple[list[PlanEntry], list[StageProgress]]:
    """The entries of :func:`build_plan` as records: the plan, and each entry's first progress."""
    return ([PlanEntry.model_validate(e) for e in plan],
            [StageProgress.model_validate(e["progress"]) for e in plan])


def enqueue_plan(conn: Redis, job_id: str, plan: list[PlanEntry], timeouts: dict[str, int], retries: int) -> None:
    """Enqueue every pending entry, dependencies first (the plan is in table order)."""
    queues = {name: queue(conn, name) for name in QUEUES}
    for e in plan:
        if not e.enqueue:
            continue
        queues[e.queue].enqueue(
            STAGE_FUNC, args=(job_id, e.stage, e.role), job_id=e.rq_id,
            depends_on=e.depends_on or None, job_timeout=timeouts[e.stage],
            retry=Retry(max=retries) if retries else None, result_ttl=3600, failure_ttl=24 * 3600,
            description=f"{e.stage} {e.role or 'pair'} of {job_id}")
