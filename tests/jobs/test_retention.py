"""Artifact reference counting (:mod:`jobs.retention`) on a real Redis and a store on disk: a stage
artifact is removed with the last job or scan that uses it, never before."""

from __future__ import annotations

from jobs.keys import ARTIFACT_HOLDERS, artifact_refs_key, held_artifacts_key
from jobs.records import JobRecord, PlanEntry
from jobs.retention import artifact_names, delete_job, release_expired, retain
from jobs.store import LocalStore


def entry(stage: str, role: str | None, key: str | None) -> PlanEntry:
    return PlanEntry(stage=stage, role=role, queue="cpu", rq_id=f"{stage}-{role}", key=key, enqueue=True)


def record(job_id: str, source_key: str) -> JobRecord:
    """A registration whose reference capture is shared with every other (key ``ref``)."""
    plan = [
        entry("decode", "reference", "ref"),
        entry("decode", "source", source_key),
        entry("listing", "source", None),  # disabled: no artifact
        entry("finalize", None, f"{job_id}-final"),  # the job's own output, not in the artifact store
    ]
    return JobRecord(
        id=job_id, kind="registration", owner="o", status="queued", created_at="now", created_at_ts=0.0, plan=plan
    )


def publish(store: LocalStore, stage: str, key: str) -> None:
    with store.publish_stage(stage, key) as out:
        (out / "capture.npz").write_bytes(b"x")


def test_artifact_names_are_the_shared_stages_of_the_plan():
    assert artifact_names(record("a", "src-a")) == ["decode/ref", "decode/src-a"]


def test_shared_artifact_outlives_the_first_job(conn, tmp_path):
    store = LocalStore(tmp_path)
    a, b = record("a", "src-a"), record("b", "src-b")
    for key in ("ref", "src-a", "src-b", "unreferenced"):
        publish(store, "decode", key)
    retain(conn, a)
    retain(conn, b)
    assert conn.smembers(artifact_refs_key("decode/ref")) == {b"a", b"b"}
    assert delete_job(conn, store, "a") == ["decode/src-a"]  # its own artifact; "ref" is b's too
    assert sorted(p.name for p in (tmp_path / "artifacts" / "decode").iterdir()) == ["ref", "src-b", "unreferenced"]
    assert delete_job(conn, store, "a") == []  # releasing twice changes nothing
    assert delete_job(conn, store, "b") == ["decode/ref", "decode/src-b"]
    assert sorted(p.name for p in (tmp_path / "artifacts" / "decode").iterdir()) == ["unreferenced"]  # no refs: kept
    assert not conn.exists(artifact_refs_key("decode/ref"), held_artifacts_key("b"), ARTIFACT_HOLDERS)


def test_expired_records_release_their_artifacts(conn, tmp_path):
    """The references outlive the record; once the record has expired (here: it never existed,
    like a record past its TTL) the sweep releases them, and keeps those of live records."""
    store = LocalStore(tmp_path)
    gone, live = record("gone", "src-gone"), record("live", "src-live")
    for key in ("ref", "src-gone", "src-live"):
        publish(store, "decode", key)
    retain(conn, gone)
    retain(conn, live)
    conn.set("prose:job:live", "{}")  # only its existence is checked
    (tmp_path / "uploads" / "gone").mkdir(parents=True)
    assert release_expired(conn, store) == ["gone"]
    assert sorted(p.name for p in (tmp_path / "artifacts" / "decode").iterdir()) == ["ref", "src-live"]
    assert not (tmp_path / "uploads" / "gone").exists()
    assert conn.smembers(ARTIFACT_HOLDERS) == {b"live"}
