"""service.deps: the caller's key and the ownership of jobs and scans, on a real Redis through
the app (TestClient: the lifespan opens its Redis clients) and as plain dependencies."""

from __future__ import annotations

import asyncio
import hashlib
import shutil

import pytest
import redis.asyncio as aredis
from fastapi.testclient import TestClient

from jobs.records import AsyncJobRecords, JobRecord, PlanEntry, StageProgress
from jobs.settings import Settings
from service import deps
from service.app import create_app
from service.problems import ProblemError
from service.redis_embedded import EmbeddedRedis

KEY_A, KEY_B = "key-alpha-0123456789", "key-bravo-9876543210"


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


OWNER_A = "key_" + digest(KEY_A)[:16]


def job(job_id: str, kind: str, owner: str = OWNER_A) -> JobRecord:
    plan = [
        PlanEntry(
            stage="decode", role="reference", queue="cpu", rq_id=f"{job_id}-reference-decode", key="k", enqueue=True
        )
    ]
    progress = [
        StageProgress(stage="decode", role="reference", queue="cpu", state="pending", attempts=0, skipped=False)
    ]
    return JobRecord(
        id=job_id,
        kind=kind,
        owner=owner,
        status="queued",
        created_at="2026-01-01T00:00:00.000Z",
        created_at_ts=0.0,
        updated_at="2026-01-01T00:00:00.000Z",
        plan=plan,
        progress=progress,
    )


def with_records(redis_url: str, work):
    async def run():
        conn = aredis.Redis.from_url(redis_url)
        try:
            return await work(AsyncJobRecords(conn))
        finally:
            await conn.aclose()

    return asyncio.run(run())


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    red = EmbeddedRedis(tmp_path_factory.mktemp("deps") / "redis")
    url = red.start()

    async def create(records: AsyncJobRecords) -> None:
        await records.create(job("job_a", "registration"))
        await records.create(job("scn_a", "scan"))

    with_records(url, create)
    yield url
    red.stop()


@pytest.fixture
def client(redis_url, tmp_path):
    settings = Settings(redis_url=redis_url, store_dir=tmp_path, api_keys=f"{digest(KEY_A)},{digest(KEY_B)}")
    with TestClient(create_app(settings)) as c:
        yield c


def test_the_owner_sees_its_job(client):
    r = client.get("/jobs/job_a", headers={"X-API-Key": KEY_A})
    assert r.status_code == 200 and r.headers["retry-after"] == "1"
    assert r.json() == {
        "id": "job_a",
        "kind": "registration",
        "status": "queued",
        "stage": None,
        "error": None,
        "progress": [
            {
                "stage": "decode",
                "role": "reference",
                "queue": "cpu",
                "state": "pending",
                "attempts": 0,
                "skipped": False,
            }
        ],
        "created_at": "2026-01-01T00:00:00.000Z",
        "updated_at": "2026-01-01T00:00:00.000Z",
        "links": {
            "self": "/jobs/job_a",
            "result": "/jobs/job_a/result",
            "report": "/jobs/job_a/report",
            "artifacts": "/jobs/job_a/artifacts",
        },
    }
    assert client.get("/scans/scn_a", headers={"X-API-Key": KEY_A}).json()["links"] == {"self": "/scans/scn_a"}


@pytest.mark.parametrize(
    "method,path",
    [
        ("GET", "/jobs/job_a"),
        ("GET", "/jobs/job_a/result"),
        ("GET", "/jobs/job_a/artifacts"),
        ("GET", "/jobs/job_a/artifacts/result.json"),
        ("DELETE", "/jobs/job_a"),
    ],
)
def test_another_tenants_job_is_not_found(client, method, path):
    r = client.request(method, path, headers={"X-API-Key": KEY_B})
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["detail"] == "job 'job_a' not found"
    assert client.get("/jobs/job_a", headers={"X-API-Key": KEY_A}).json()["status"] == "queued"  # B changed nothing


def test_a_scan_is_not_a_job_and_a_job_not_a_scan(client):
    a = {"X-API-Key": KEY_A}
    assert client.get("/jobs/scn_a", headers=a).json()["detail"] == "job 'scn_a' not found"
    assert client.get("/scans/job_a", headers=a).json()["detail"] == "scan 'job_a' not found"
    assert client.get("/scans/scn_a", headers={"X-API-Key": KEY_B}).status_code == 404


def test_ownership_dependencies(redis_url):
    async def check(records: AsyncJobRecords) -> None:
        assert (await deps.owned_job("job_a", OWNER_A, records)).id == "job_a"
        assert (await deps.owned_scan("scn_a", OWNER_A, records)).kind == "scan"
        for call in (
            deps.owned_job("job_a", "key_other", records),
            deps.owned_job("job_gone", OWNER_A, records),
            deps.owned_scan("job_a", OWNER_A, records),
        ):
            with pytest.raises(ProblemError) as err:
                await call
            assert err.value.status == 404 and err.value.slug == "not-found"

    with_records(redis_url, check)


def test_the_app_does_not_start_without_redis(tmp_path):
    with pytest.raises(RuntimeError, match="PROSE_REDIS_URL is not set"):
        with TestClient(create_app(Settings(redis_url=None, store_dir=tmp_path))):
            pass
