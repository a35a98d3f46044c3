"""Stage artifacts live as long as the jobs and scans that use them (``PROSE_RETENTION=delete``).

Every job and scan holds a reference to each stage artifact its plan names (its own, the ones it
shares with other jobs on the same inputs and configuration, and those of a stored scan it
reuses), taken at submission (:func:`retain`, before any stage is enqueued). The references are
released when the job is deleted (``DELETE /jobs/{id}``: :func:`delete_job`) or when its record has
expired (the job TTL: :func:`release_expired`); an artifact whose last reference goes is removed.
A scan's artifacts therefore live as long as the scan, or as a registration still using them.

Redis (:mod:`jobs.keys`): ``prose:artifact:<stage>/<key>:refs`` is the set of the ids holding one
artifact; ``prose:job:<id>:artifacts`` the set of ``<stage>/<key>`` one id holds (no TTL: it
outlives the record, so an expired record's references can still be released), and
``prose:artifacts:holders`` the ids holding any. Taking or releasing the same reference twice
changes nothing, so concurrent sweeps and a DELETE racing a sweep are harmless.

Artifacts written before references existed, or by ``prose register --artifacts``, have none and
are never removed here. :func:`housekeeping` also clears the leftovers of processes that died
(:meth:`jobs.store.LocalStore.clean_tmp`, :meth:`~jobs.store.LocalStore.remove_staging`).
"""

from __future__ import annotations

import logging

from redis import Redis

from jobs.keys import ARTIFACT_HOLDERS, artifact_refs_key, held_artifacts_key, job_key
from jobs.records import JobRecord
from jobs.settings import Settings
from jobs.store import LocalStore
from prose.chain import BY_NAME

log = logging.getLogger("prose.retention")

#: Drop one reference; 1 when it was the artifact's last (the set is then gone).
_RELEASE = """
if redis.call('SREM', KEYS[1], ARGV[1]) == 1 and redis.call('SCARD', KEYS[1]) == 0 then return 1 end
return 0
"""
#: Margin added to a stage's timeout before its staging folder counts as abandoned, seconds.
STAGING_MARGIN_S = 300


def artifact_names(rec: JobRecord) -> list[str]:
    """``<stage>/<key>`` of every stage artifact in the store that ``rec``'s plan uses."""
    return sorted({f"{e.stage}/{e.key}" for e in rec.plan if e.key and BY_NAME[e.stage].shared})


def retain(conn: Redis, rec: JobRecord) -> None:
    """Take ``rec``'s references to its artifacts (at submission, before its stages are enqueued)."""
    names = artifact_names(rec)
    if not names:
        return
    with conn.pipeline() as pipe:
        for name in names:
            pipe.sadd(artifact_refs_key(name), rec.id)
        pipe.sadd(held_artifacts_key(rec.id), *names)
        pipe.sadd(ARTIFACT_HOLDERS, rec.id)
        pipe.execute()


def release(conn: Redis, store: LocalStore, job_id: str) -> list[str]:
    """Drop ``job_id``'s references and remove each artifact it held last; returns those removed."""
    held = sorted(m.decode() if isinstance(m, bytes) else str(m) for m in conn.smembers(held_artifacts_key(job_id)))
    script = conn.register_script(_RELEASE)
    last = [name for name in held if script(keys=[artifact_refs_key(name)], args=[job_id]) == 1]
    with conn.pipeline() as pipe:
        pipe.delete(held_artifacts_key(job_id))
        pipe.srem(ARTIFACT_HOLDERS, job_id)
        pipe.execute()
    removed = []
    for name in last:
        stage, key = name.split("/", 1)
        if store.remove_stage(stage, key):
            removed.append(name)
    if removed:
        log.info("job %s was the last user of %d artifacts: removed %s", job_id, len(removed), removed)
    return removed


def delete_job(conn: Redis, store: LocalStore, job_id: str) -> list[str]:
    """``DELETE /jobs/{id}`` with ``PROSE_RETENTION=delete``: the job's uploads and files, and the
    artifacts no other job or scan uses; returns the artifacts removed."""
    store.delete_job(job_id)
    return release(conn, store, job_id)


def release_expired(conn: Redis, store: LocalStore) -> list[str]:
    """Release the references (and delete the files) of every holder whose record has expired;
    returns their ids."""
    holders = sorted(m.decode() if isinstance(m, bytes) else str(m) for m in conn.smembers(ARTIFACT_HOLDERS))
    with conn.pipeline(transaction=False) as pipe:
        for job_id in holders:
            pipe.exists(job_key(job_id))
        alive = pipe.execute()
    expired = [job_id for job_id, exists in zip(holders, alive) if not exists]
    for job_id in expired:
        delete_job(conn, store, job_id)
    if expired:
        log.info("records expired: released the artifacts and files of %s", expired)
    return expired


def housekeeping(conn: Redis, settings: Settings) -> None:
    """What the workers do now and then (:mod:`workers.worker`): the temporary folders of dead
    processes, staging folders older than their stage's timeout, and (``PROSE_RETENTION=delete``)
    the artifacts and files of expired jobs."""
    store = LocalStore(settings.store_dir)
    store.clean_tmp()
    stale = store.remove_staging(lambda stage: settings.stage_timeout(stage) + STAGING_MARGIN_S)
    if stale:
        log.warning("removed the staging folders of interrupted stages: %s", [str(p) for p in stale])
    if settings.retention == "delete":
        release_expired(conn, store)
