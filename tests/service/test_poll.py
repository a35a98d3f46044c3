"""The poll path (service.poll.PollShortcut in front of GET /jobs/{id}): the stored body it sends
is the body the route builds from the whole record, and everything it does not answer (a wrong
key, another tenant's job, a stale body) gets the route's answer. No workers: the job stays queued."""

from __future__ import annotations

import hashlib
import re

import pytest

from jobs.keys import job_key
from jobs.poll_connection import CLIENT_NAME
from jobs.records import JobRecords
from tests.service.conftest import start_service, stop_service

KEY_A, KEY_B = "key-alpha-0123456789", "key-bravo-9876543210"


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    keys = ", ".join(hashlib.sha256(k.encode()).hexdigest() for k in (KEY_A, KEY_B))
    s = start_service(tmp_path_factory.mktemp("poll"), {"PROSE_API_KEYS": keys})
    yield s
    stop_service(s)


def _polls_counted(text: str) -> float:
    pattern = r'prose_http_request_duration_seconds_count\{method="GET",route="/jobs/\{job_id\}",status="200"\} (\S+)'
    found = re.search(pattern, text)
    return float(found.group(1)) if found else 0.0


def test_stored_body_is_the_route_body(svc, pair):
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    with svc.client(headers={"X-API-Key": KEY_A}) as a, svc.client(headers={"X-API-Key": KEY_B}) as b:
        job_id = a.post("/register", files=files).json()["id"]
        before = _polls_counted(a.get("/metrics").text)
        fast = a.get(f"/jobs/{job_id}")
        assert fast.status_code == 200 and fast.headers["retry-after"] == "1"
        assert fast.headers["content-type"] == "application/json"
        assert fast.json()["status"] == "queued" and fast.json()["links"]["self"] == f"/jobs/{job_id}"
        assert _polls_counted(a.get("/metrics").text) == before + 1  # timed and labelled like the route
        # another tenant's job, an unknown one, a wrong key: the route's problem documents
        other = b.get(f"/jobs/{job_id}")
        assert other.status_code == 404 and other.json()["detail"] == f"job {job_id!r} not found"
        assert a.get("/jobs/job_nope").json()["detail"] == "job 'job_nope' not found"
        assert a.get(f"/jobs/{job_id}", headers={"X-API-Key": "wrong"}).status_code == 401
        assert b.get(f"/scans/{job_id}").status_code == 404  # a job is not a scan
        # a write whose body was not rebuilt: the route reads the whole record, same answer
        svc.conn().hincrby(job_key(job_id), "rev", 1)
        slow = a.get(f"/jobs/{job_id}")
        assert slow.status_code == 200 and slow.headers["retry-after"] == "1"
        assert slow.content == fast.content  # byte for byte: the same body, the same encoding


def test_polls_survive_redis_dropping_the_poll_connection(svc, pair):
    """The API's own poll connection (jobs.poll_connection), killed by Redis as a restart would:
    every poll is still answered, the same, and the API connects again."""
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    conn = svc.conn()

    def poll_connections() -> list[int]:
        return [int(c["id"]) for c in conn.client_list() if c["name"] == CLIENT_NAME]

    with svc.client(headers={"X-API-Key": KEY_A}) as a:
        job_id = a.post("/register", files=files).json()["id"]
        first = a.get(f"/jobs/{job_id}")
        (old,) = poll_connections()
        assert conn.client_kill_filter(_id=old) == 1
        after = [a.get(f"/jobs/{job_id}") for _ in range(3)]
    assert [r.status_code for r in after] == [200] * 3 and {r.content for r in after} == {first.content}
    (new,) = poll_connections()
    assert new != old


def test_every_write_is_seen_by_the_next_poll(svc, pair):
    """A worker's write (the synchronous records, as workers write) is in the very next poll's
    body: nothing between Redis and the answer keeps an old status."""
    files = {r: (f"{r}.zip", pair[r].read_bytes(), "application/zip") for r in ("reference", "source")}
    records = JobRecords(svc.conn())
    with svc.client(headers={"X-API-Key": KEY_A}) as a:
        job_id = a.post("/register", files=files).json()["id"]
        a.get(f"/jobs/{job_id}")
        for attempt in range(1, 21):
            records.update_progress(job_id, "reference", "decode", attempts=attempt)
            body = a.get(f"/jobs/{job_id}").json()
            assert body["progress"][0]["stage"] == "decode" and body["progress"][0]["attempts"] == attempt
        assert records.transition(job_id, "canceled", ("queued",)) == "canceled"
        last = a.get(f"/jobs/{job_id}")
    assert last.json()["status"] == "canceled" and "retry-after" not in last.headers
