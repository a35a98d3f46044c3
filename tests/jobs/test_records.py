"""jobs.records: typed records, their Redis layout (one field per record field, JSON where the
docstring says so, progress in a second hash) and the sync and async stores on a real Redis."""

from __future__ import annotations

import asyncio
import json

import pytest
import redis.asyncio as aredis

from jobs.keys import job_key, progress_key
from jobs.records import (
    AsyncJobRecords,
    JobRecord,
    JobRecords,
    PlanEntry,
    Poll,
    StageProgress,
    WebhookDelivery,
    decode_record,
    encode_body,
    encode_record,
    status_body,
)


def record(job_id: str = "job_abc", owner: str = "key_0123") -> JobRecord:
    plan = [
        PlanEntry(
            stage="decode", role="reference", queue="cpu", rq_id=f"{job_id}-reference-decode", key="k1", enqueue=True
        ),
        PlanEntry(
            stage="listing", role="reference", queue="vlm", rq_id=f"{job_id}-reference-listing", key=None, enqueue=False
        ),
        PlanEntry(
            stage="finalize",
            role=None,
            queue="cpu",
            rq_id=f"{job_id}-pair-finalize",
            key="k3",
            enqueue=True,
            depends_on=[f"{job_id}-reference-decode"],
        ),
    ]
    progress = [
        StageProgress(stage="finalize", role=None, queue="cpu", state="pending", attempts=0, skipped=False),
        StageProgress(stage="decode", role="reference", queue="cpu", state="pending", attempts=0, skipped=False),
        StageProgress(stage="listing", role="reference", queue="vlm", state="done", attempts=0, skipped=True),
    ]
    return JobRecord(
        id=job_id,
        kind="registration",
        owner=owner,
        status="queued",
        created_at="2026-01-01T00:00:00.000Z",
        created_at_ts=1767225600.25,
        updated_at="2026-01-01T00:00:00.000Z",
        options={"fusion": {"knn": 4}},
        plan=plan,
        callback_url=None,
        scans={"source": "scn_1"},
        digests={"reference": "d" * 64},
        uploads={"reference": "/store/uploads/job_abc/reference.zip"},
        keys={"reference": {"decode": "k1", "listing": None}, "pair": {"finalize": "k3"}},
        progress=progress,
    )


def test_encoding_is_the_documented_layout():
    fields, progress = encode_record(record())
    assert set(fields) == {
        "id",
        "kind",
        "owner",
        "status",
        "created_at",
        "created_at_ts",
        "updated_at",
        "options",
        "plan",
        "callback_url",
        "scans",
        "digests",
        "uploads",
        "keys",
        "stage",
    }  # no error, webhook yet
    assert fields["callback_url"] == "" and fields["stage"] == "" and fields["created_at_ts"] == "1767225600.25"
    assert json.loads(fields["options"]) == {"fusion": {"knn": 4}}
    assert json.loads(fields["plan"])[2] == {
        "stage": "finalize",
        "role": None,
        "queue": "cpu",
        "rq_id": "job_abc-pair-finalize",
        "key": "k3",
        "enqueue": True,
        "depends_on": ["job_abc-reference-decode"],
    }
    assert set(progress) == {"pair/finalize", "reference/decode", "reference/listing"}
    # only the fields set so far: a pending stage has no timings
    assert json.loads(progress["reference/decode"]) == {
        "stage": "decode",
        "role": "reference",
        "queue": "cpu",
        "state": "pending",
        "attempts": 0,
        "skipped": False,
    }


def in_plan_order(rec: JobRecord) -> JobRecord:
    """``rec`` as it reads back: its progress in plan order."""
    order = [(e.role, e.stage) for e in rec.plan]
    return rec.model_copy(update={"progress": sorted(rec.progress, key=lambda p: order.index((p.role, p.stage)))})


def test_decode_round_trip_orders_progress_by_plan():
    fields, progress = encode_record(record())
    raw = {k.encode(): v.encode() for k, v in fields.items()}
    back = decode_record(raw, {k.encode(): v.encode() for k, v in progress.items()})
    assert [(p.role, p.stage) for p in back.progress] == [
        ("reference", "decode"),
        ("reference", "listing"),
        (None, "finalize"),
    ]
    assert back == in_plan_order(record())
    assert back.progress[0].model_dump(exclude_unset=True) == {
        "stage": "decode",
        "role": "reference",
        "queue": "cpu",
        "state": "pending",
        "attempts": 0,
        "skipped": False,
    }
    assert decode_record({}, {}) is None  # unknown or expired


def test_async_create_sync_read_and_transitions(conn, redis_url):
    async def create() -> None:
        aconn = aredis.Redis.from_url(redis_url)
        try:
            await AsyncJobRecords(aconn).create(record())
            assert await AsyncJobRecords(aconn).get("job_abc") == in_plan_order(record())
        finally:
            await aconn.aclose()

    asyncio.run(create())
    records = JobRecords(conn, ttl_s=50)
    rec = records.get("job_abc")
    assert rec.owner == "key_0123" and rec.plan[2].depends_on == ["job_abc-reference-decode"]
    assert rec.created_at_ts == 1767225600.25 and rec.callback_url is None and rec.error is None
    assert conn.hget(job_key("job_abc"), "error") is None and conn.hlen(progress_key("job_abc")) == 3
    assert records.transition("job_abc", "running", ("queued",)) == "running"
    assert records.transition("job_abc", "queued", ("succeeded",)) == "running"  # refused: status stays
    assert conn.ttl(job_key("job_abc")) == -1  # not finished: no expiry
    problem = {"type": "urn:prose:problem:canceled", "detail": "x"}
    assert records.transition("job_abc", "canceled", ("queued", "running"), error=problem) == "canceled"
    assert 0 < conn.ttl(job_key("job_abc")) <= 50 and 0 < conn.ttl(progress_key("job_abc")) <= 50
    assert records.get("job_abc").error == problem
    assert records.transition("job_nope", "running", ("queued",)) is None


def test_progress_updates_merge(conn, redis_url):
    async def create_and_cancel() -> StageProgress:
        aconn = aredis.Redis.from_url(redis_url)
        try:
            await AsyncJobRecords(aconn).create(record())
            return await AsyncJobRecords(aconn).update_progress("job_abc", "reference", "decode", state="canceled")
        finally:
            await aconn.aclose()

    records = JobRecords(conn)
    canceled = asyncio.run(create_and_cancel())
    assert canceled.state == "canceled" and canceled.attempts == 0
    # the worker that ran the stage records how it ended: neither write loses the other's fields
    done = records.update_progress(
        "job_abc",
        "reference",
        "decode",
        finished_at="2026-01-01T00:00:01.000Z",
        info={"n_frames": 8, "kind": "bundle"},
        duration_s=0.1188,
    )
    assert done.model_dump(exclude_unset=True) == {
        "stage": "decode",
        "role": "reference",
        "queue": "cpu",
        "state": "canceled",
        "attempts": 0,
        "skipped": False,
        "finished_at": "2026-01-01T00:00:01.000Z",
        "info": {"n_frames": 8, "kind": "bundle"},
        "duration_s": 0.1188,
    }
    assert records.get("job_abc").progress[0] == done
    pair = records.update_progress("job_abc", None, "finalize", error="boom / failed")
    assert pair.role is None and pair.error == "boom / failed"
    with pytest.raises(LookupError, match="job job_abc has no progress entry 'source/decode'"):
        records.update_progress("job_abc", "source", "decode", state="done")
    with pytest.raises(ValueError, match=r"not fields of a progress entry: \['colour'\]"):
        records.update_progress("job_abc", "reference", "decode", colour="red")


def test_set_fields_webhook(conn, redis_url):
    async def create() -> None:
        aconn = aredis.Redis.from_url(redis_url)
        try:
            await AsyncJobRecords(aconn).create(record())
        finally:
            await aconn.aclose()

    asyncio.run(create())
    records = JobRecords(conn)
    records.set_fields("job_abc", stage="decode", webhook=WebhookDelivery(attempts=["500", "2xx"], delivered=True))
    assert json.loads(conn.hget(job_key("job_abc"), "webhook")) == {"attempts": ["500", "2xx"], "delivered": True}
    rec = records.get("job_abc")
    assert rec.stage == "decode" and rec.webhook == WebhookDelivery(attempts=["500", "2xx"], delivered=True)


def test_poll_reads_the_body_of_the_latest_write(conn, redis_url):
    """Every write (sync or async) leaves the stored body equal to the body built from the whole
    record; a write whose rebuild did not happen (its writer died) makes the poll read the record."""

    def built(records: JobRecords) -> bytes:
        rec = records.get("job_abc")
        assert rec is not None
        return encode_body(status_body(rec, None))

    async def poll() -> Poll | None:
        aconn = aredis.Redis.from_url(redis_url)
        try:
            return await AsyncJobRecords(aconn).poll("job_abc")
        finally:
            await aconn.aclose()

    async def create_and_cancel_one() -> None:
        aconn = aredis.Redis.from_url(redis_url)
        try:
            await AsyncJobRecords(aconn).create(record())
            first = await AsyncJobRecords(aconn).poll("job_abc")
            assert first is not None and first.status == "queued" and first.owner == "key_0123"
            assert first.body is not None and json.loads(first.body)["progress"][0]["stage"] == "decode"
            await AsyncJobRecords(aconn).update_progress("job_abc", None, "finalize", state="canceled")
        finally:
            await aconn.aclose()

    asyncio.run(create_and_cancel_one())
    records = JobRecords(conn)
    assert asyncio.run(poll()).body == built(records)
    records.transition("job_abc", "running", ("queued",))
    records.set_fields("job_abc", stage="decode")
    records.update_progress("job_abc", "reference", "decode", state="running", started_at="2026-01-01T00:00:01.000Z")
    now = asyncio.run(poll())
    assert now.status == "running" and now.body == built(records)
    body = json.loads(now.body)
    assert body["stage"] == "decode" and body["progress"][0]["state"] == "running"
    assert body["progress"][2]["state"] == "canceled"
    conn.hincrby(job_key("job_abc"), "rev", 1)  # a write whose writer died before rebuilding the body
    assert asyncio.run(poll()).body is None
    assert asyncio.run(AsyncJobRecords(aredis.Redis.from_url(redis_url)).poll("job_nope")) is None
    records.set_fields("job_nope", stage="decode")  # no half record of an unknown job
    assert not conn.exists(job_key("job_nope"))
    assert records.get("job_abc") == in_plan_order(records.get("job_abc"))  # the poll fields are not record fields
