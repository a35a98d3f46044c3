"""The service end to end over real HTTP, with a real Redis and real worker processes (one gpu,
one vlm, one forking cpu worker), on a small synthetic pair."""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from rq.exceptions import NoSuchJobError
from rq.job import Job
from rq.serializers import JSONSerializer

from prose.eval.fake_openai import FakeOpenAI
from prose.eval.fake_openai import free_port as fake_free_port
from prose.eval.metrics import pair_error
from service import models
from tests.service.conftest import start_service, stop_service, wait_workers
from tests.service.webhook_receiver import Receiver

SECRET = "whsec_" + base64.b64encode(b"prose-test-webhook-secret-0123456").decode()
LIMIT = 5 * 1024 * 1024


@pytest.fixture(scope="module")
def receiver():
    r = Receiver()
    yield r
    r.server.shutdown()


@pytest.fixture(scope="module")
def vlm_server():
    """The deployment's VLM server, a fake on loopback: endpoint 'fake' ('dead': nothing listens)."""
    with FakeOpenAI(lambda req: "[]") as server:
        yield server


@pytest.fixture(scope="module")
def svc(tmp_path_factory, vlm_server):
    dead = f"http://127.0.0.1:{fake_free_port()}/v1"
    endpoints = {n: {"base_url": u, "max_retries": 0} for n, u in (("fake", vlm_server.base_url), ("dead", dead))}
    env = dict(PROSE_WEBHOOK_SECRET=SECRET, PROSE_ALLOW_PRIVATE_CALLBACKS="true", PROSE_MAX_UPLOAD_BYTES=str(LIMIT))
    env["PROSE_VLM_ENDPOINTS"] = json.dumps(endpoints)
    s = start_service(tmp_path_factory.mktemp("svc"), env, workers=[["gpu"], ["vlm"], ["cpu"]])
    wait_workers(s)
    yield s
    stop_service(s)


def files(pair, variant: str = "", **extra):
    """The pair's uploads; a ``variant`` changes the zip bytes (its comment) so nothing is cached."""

    def data(role):
        raw = pair[role].read_bytes()
        if not variant:
            return raw
        tag = variant.encode()  # a zip comment: the end record's last field (length, then text)
        return raw[:-2] + len(tag).to_bytes(2, "little") + tag

    return {
        "reference": ("reference.zip", data("reference"), "application/zip"),
        "source": ("source.zip", data("source"), "application/zip"),
        **extra,
    }


@pytest.fixture(scope="module")
def done_job(svc, pair, receiver):
    """One registration run to completion (with a webhook to the receiver)."""
    with svc.client() as c:
        r = c.post("/register", files=files(pair), data={"callback_url": receiver.url})
        assert r.status_code == 202, r.text
        body = r.json()
        assert r.headers["location"] == f"/jobs/{body['id']}"
        assert body["status"] == "queued" and set(body) == {"id", "status", "created_at", "links"}
        first = c.get(r.headers["location"])
        assert first.status_code == 200 and first.headers["retry-after"] == "1"
        final = svc.wait(c, r.headers["location"])
    return final


def test_registration_end_to_end(svc, done_job, pair):
    assert done_job["status"] == "succeeded", done_job["error"]
    models.JobStatus.model_validate(done_job)  # the body conforms to the documented schema
    doc = done_job["result"]
    assert doc["schema"] == "prose.result/1" and doc["valid"]
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(pair["gt"]["T_ref_src"]), doc["valid"], 1.0)
    assert err.rre_deg < 1.0 and err.rte_m < 0.05
    states = {(p["role"], p["stage"]): p for p in done_job["progress"]}
    assert len(states) == 13  # 5 stages x 2 captures + 3 pair stages
    assert all(p["state"] == "done" for p in states.values())
    assert states[("reference", "listing")]["skipped"] is True  # no listing section / backend off
    assert states[("reference", "geometry")]["queue"] == "gpu" and states[(None, "registration")]["queue"] == "cpu"
    # Each stage names the worker that ran it: one on the stage's queue (one worker per queue here).
    with svc.client() as c:
        live = c.get("/readyz").json()["capabilities"]
    on_queue = {q: {w["name"] for w in live if q in w["queues"]} for q in ("gpu", "vlm", "cpu")}
    assert all(len(names) == 1 for names in on_queue.values()), on_queue
    for p in states.values():
        assert p.get("worker") == (None if p.get("skipped") else next(iter(on_queue[p["queue"]]))), p
    assert set(doc["timings_s"]) == {"reference", "source", "correspondence", "registration", "total"}
    assert set(doc["timings_s"]["source"]) == {"decode", "geometry", "segmentation", "fusion"}


def test_result_and_artifacts(svc, done_job):
    jid = done_job["id"]
    with svc.client() as c:
        result = c.get(f"/jobs/{jid}/result")
        assert result.status_code == 200 and result.json() == done_job["result"]
        listing = c.get(f"/jobs/{jid}/artifacts").json()["artifacts"]
        names = {a["name"] for a in listing}
        assert {
            "result.json",
            "reference_cloud.ply",
            "source_cloud.ply",
            "reference_scene_graph.json",
            "source_scene_graph.json",
            "correspondence.json",
            "registration.json",
        } <= names
        ply = c.get(f"/jobs/{jid}/artifacts/reference_cloud.ply")
        assert ply.status_code == 200 and ply.content.startswith(b"ply\nformat binary_little_endian 1.0\n")
        n = int(ply.content.split(b"element vertex ")[1].split(b"\n")[0])
        assert n == done_job["result"]["inputs"]["reference"]["n_points_downsampled"]
        sg = c.get(f"/jobs/{jid}/artifacts/source_scene_graph.json").json()
        assert sg == done_job["result"]["scene_graphs"]["source"]
        missing = c.get(f"/jobs/{jid}/artifacts/..%2Fsecret")
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"


def test_webhook_signed_and_retried(svc, done_job, receiver):
    deadline = time.monotonic() + 20
    while len(receiver.calls) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(receiver.calls) == 2  # 500 first, then delivered
    first, second = receiver.calls
    assert first["headers"]["webhook-id"] == second["headers"]["webhook-id"]
    key = base64.b64decode(SECRET[len("whsec_") :])
    for call in receiver.calls:
        h = call["headers"]
        signed = f"{h['webhook-id']}.{h['webhook-timestamp']}.".encode() + call["body"]
        expected = "v1," + base64.b64encode(hmac.new(key, signed, hashlib.sha256).digest()).decode()
        assert h["webhook-signature"] == expected
        assert abs(int(h["webhook-timestamp"]) - time.time()) < 60
    msg = json.loads(second["body"])
    assert msg["type"] == "registration.succeeded" and msg["data"]["id"] == done_job["id"]
    assert msg["data"]["links"]["report"] == f"/jobs/{done_job['id']}/report"  # the status body's links


def test_scan_reused_as_reference(svc, pair, done_job):
    with svc.client() as c:
        r = c.post("/scans", files={"capture": ("ref.zip", pair["reference"].read_bytes(), "application/zip")})
        assert r.status_code == 202 and r.headers["location"].startswith("/scans/scn_")
        scan = svc.wait(c, r.headers["location"])
        assert scan["status"] == "succeeded", scan["error"]
        models.ScanStatus.model_validate(scan)
        assert scan["scene_graph"] == done_job["result"]["scene_graphs"]["reference"]
        # the reference was parsed by done_job already: every stage artifact is reused from the store
        assert all(p["cached"] for p in scan["progress"] if p["stage"] != "finalize" and not p["skipped"])
        r = c.post(
            "/register",
            data={"reference_scan": scan["id"]},
            files={"source": ("source.zip", pair["source"].read_bytes(), "application/zip")},
        )
        assert r.status_code == 202, r.text
        job = svc.wait(c, r.headers["location"])
    assert job["status"] == "succeeded", job["error"]
    ref = [p for p in job["progress"] if p["role"] == "reference"]
    assert ref and all(p["reused"] and p["attempts"] == 0 and p["state"] == "done" for p in ref if not p["skipped"])
    with pytest.raises(NoSuchJobError):  # the reference's stages were never enqueued for this job
        Job.fetch(f"{job['id']}-reference-geometry", connection=svc.conn(), serializer=JSONSerializer)
    assert job["result"]["transform"]["matrix"] == done_job["result"]["transform"]["matrix"]


def test_scan_errors(svc, pair):
    with svc.client() as c:
        r = c.post(
            "/register",
            data={"reference_scan": "scn_doesnotexist"},
            files={"source": ("s.zip", pair["source"].read_bytes(), "application/zip")},
        )
        assert r.status_code == 404 and r.json()["detail"] == "scan 'scn_doesnotexist' not found"
        scan = c.post(
            "/scans", files={"capture": ("ref.zip", pair["reference"].read_bytes(), "application/zip")}
        ).json()
        svc.wait(c, f"/scans/{scan['id']}")
        r = c.post(
            "/register",
            data={"reference_scan": scan["id"], "options": json.dumps({"fusion": {"knn": 3}})},
            files={"source": ("s.zip", pair["source"].read_bytes(), "application/zip")},
        )
        assert r.status_code == 409
        assert r.json()["detail"] == (
            f"scan {scan['id']} was parsed with a different configuration of fusion; submit "
            "with the scan's options for those sections, or create a new scan"
        )


def _problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["status"] == status and body["type"].startswith("urn:prose:problem:")
    return body


def test_bad_requests(svc, pair):
    with svc.client() as c:
        assert (
            _problem(c.post("/register", files={"reference": ("r.zip", b"x", "application/zip")}), 400)["detail"]
            == "missing 'source': send a capture file part or a 'source_scan' id"
        )
        assert _problem(c.post("/register", files=files(pair), data={"options": "{not json"}), 400)[
            "detail"
        ].startswith("options: not valid JSON")
        assert (
            _problem(c.post("/register", files=files(pair), data={"bogus": "1"}), 400)["detail"]
            == "unknown form field 'bogus'; this endpoint takes reference, source, options, callback_url, "
            "reference_scan, source_scan"
        )
        d = _problem(c.post("/register", files=files(pair), data={"options": '{"fusion": {"knn": 0}}'}), 422)["detail"]
        assert d == "invalid configuration: fusion.knn: Input should be greater than or equal to 1"
        d = _problem(c.post("/register", files=files(pair, source=("s.zip", b"not a zip", "application/zip"))), 422)
        assert "s" in d["detail"] and "zip" in d["detail"].lower()
        assert (
            _problem(c.post("/register", content=b"{}", headers={"content-type": "application/json"}), 415)["detail"]
            == "expected a multipart/form-data body, got 'application/json'"
        )
        d = _problem(c.post("/register", files=files(pair, source=("s.tar", b"x", "application/x-tar"))), 415)["detail"]
        assert d == "source: 's.tar' is not a supported capture upload; send a .zip, .mp4, .mov, .webm file"
        assert _problem(c.get("/jobs/job_unknown"), 404)["detail"] == "job 'job_unknown' not found"
        assert _problem(c.get("/scans/job_unknown"), 404)["detail"] == "scan 'job_unknown' not found"
        d = _problem(c.post("/register", files=files(pair), data={"callback_url": "ftp://example.com/x"}), 422)[
            "detail"
        ]
        assert d == "callback_url must be an absolute http(s) URL, got 'ftp://example.com/x'"


def _read_all(s: socket.socket) -> bytes:
    """The server's whole answer (it closes the connection after a 413)."""
    s.settimeout(10)
    data = b""
    while True:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
    return data


def test_declared_length_over_limit_is_refused_before_reading(svc):
    with socket.create_connection(("127.0.0.1", int(svc.url.rsplit(":", 1)[1]))) as s:
        s.sendall(
            b"POST /register HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
            b"Content-Length: 10000000000\r\n\r\n"
        )
        head = _read_all(s)
    assert head.startswith(b"HTTP/1.1 413 ")
    assert b"the request body (10000000000 bytes) is larger than the 5242880-byte limit" in head


def test_streamed_upload_over_limit_stops_early(svc):
    """A chunked body (no Content-Length) is cut off once it crosses the limit, not read to the end."""
    import select

    total, chunk = 100 * 1024 * 1024, b"0" * 65536
    sent = 0
    pre = (
        b'--b\r\nContent-Disposition: form-data; name="reference"; filename="r.zip"\r\n'
        b"Content-Type: application/zip\r\n\r\n"
    )
    with socket.create_connection(("127.0.0.1", int(svc.url.rsplit(":", 1)[1]))) as s:
        s.sendall(
            b"POST /register HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n" + b"%x\r\n%s\r\n" % (len(pre), pre)
        )
        try:
            while sent < total:
                if select.select([s], [], [], 0)[0]:
                    break  # the server answered
                s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        head = _read_all(s)
    assert head.startswith(b"HTTP/1.1 413 ")
    assert b"the request body is larger than the 5242880-byte limit (PROSE_MAX_UPLOAD_BYTES)" in head
    assert sent < 4 * LIMIT  # stopped near the limit, far from the 100 MB offered
    leftovers = list((svc.store / "uploads").glob("*/reference.zip")) if (svc.store / "uploads").exists() else []
    assert all(p.stat().st_size < LIMIT for p in leftovers) and not any(p.stat().st_size >= LIMIT for p in leftovers)


def test_idempotency(svc, pair):
    with svc.client() as c:
        h = {"Idempotency-Key": "idem-1"}
        a = c.post("/register", files=files(pair), headers=h)
        b = c.post("/register", files=files(pair), headers=h)
        assert a.status_code == b.status_code == 202
        assert a.json()["id"] == b.json()["id"] and b.headers["idempotent-replayed"] == "true"
        other = c.post("/register", files=files(pair), headers=h, data={"options": '{"fusion": {"knn": 4}}'})
        assert _problem(other, 422)["detail"] == (
            "this Idempotency-Key was used with a different payload; use a new key for a new request"
        )
        c.delete(f"/jobs/{a.json()['id']}")


def test_cancel_queued_and_running(svc, pair):
    svc.arm("decode")  # the next decode holds the (single) cpu worker for a few seconds
    with svc.client() as c:
        running = c.post("/register", files=files(pair, "cancel-running")).json()["id"]
        svc.wait(c, f"/jobs/{running}", until=lambda b: b["status"] == "running")
        queued = c.post("/register", files=files(pair, "cancel-queued")).json()["id"]
        assert c.get(f"/jobs/{queued}").json()["status"] == "queued"
        q = c.delete(f"/jobs/{queued}")
        assert q.status_code == 200 and q.json()["status"] == "canceled"
        assert {p["state"] for p in q.json()["progress"] if not p.get("skipped")} == {"canceled"}
        r = c.delete(f"/jobs/{running}")
        assert r.status_code == 200 and r.json()["status"] == "canceled"
        time.sleep(2.0)  # the held decode would have finished and the chain gone on by now
        after = c.get(f"/jobs/{running}").json()
        assert after["status"] == "canceled"
        assert not [p for p in after["progress"] if p["state"] == "done" and not p.get("skipped")]
        assert (
            _problem(c.get(f"/jobs/{running}/result"), 409)["detail"]
            == f"job {running} is canceled: the job was canceled by DELETE /jobs/{{id}}"
        )
        assert not (svc.store / "uploads" / running).exists()  # retention 'delete' freed the uploads
        conn = svc.conn()
        for role in ("reference", "source"):
            status = Job.fetch(f"{queued}-{role}-decode", connection=conn, serializer=JSONSerializer).get_status()
            assert status == "canceled"


def test_metrics_and_health(svc, done_job):
    with svc.client() as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        ready = c.get("/readyz")
        assert ready.status_code == 200 and ready.json()["workers"] == {"gpu": 1, "vlm": 1, "cpu": 1}
        text = c.get("/metrics").text
    advertised = {tuple(w["queues"]): w for w in models.Ready.model_validate(ready.json()).model_dump()["capabilities"]}
    assert set(advertised) == {("gpu",), ("vlm",), ("cpu",)}
    assert advertised[("vlm",)]["vlm_endpoints"] == ["dead", "default", "fake"]  # names, never URLs
    assert advertised[("vlm",)]["backends"]["listing"] == ["off", "vlm"]
    for series in (
        "prose_http_request_duration_seconds_bucket",
        'prose_queue_depth{queue="gpu"}',
        'prose_stage_duration_seconds_count{stage="registration"}',
        "prose_stage_runs_total{",
        "prose_vlm_request_duration_seconds_count",
        'prose_workers{queue="cpu"} 1.0',
    ):
        assert series in text, series
    assert 'route="/jobs/{job_id}"' in text


def test_python_client_and_cli(svc, pair, done_job, tmp_path):
    from prose.client import Client, ServiceError

    with Client(svc.url) as client:
        job = client.submit(pair["reference"], pair["source"])
        status = client.wait(job["id"], timeout_s=90)
        assert status["status"] == "succeeded"
        assert client.result(job["id"])["transform"] == done_job["result"]["transform"]
        with pytest.raises(ServiceError) as err:
            client.status("job_nope")
        assert err.value.status == 404 and err.value.problem["detail"] == "job 'job_nope' not found"
    out = tmp_path / "result.json"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "prose.cli",
            "submit",
            str(pair["reference"]),
            str(pair["source"]),
            "--url",
            svc.url,
            "-o",
            str(out),
        ],
        env=svc.env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == f"valid; wrote {out}"
    assert json.loads(out.read_text())["transform"] == done_job["result"]["transform"]


def test_cancel_running_stage_on_gpu_worker(svc, pair):
    """The GPU worker runs stages in its own process: DELETE interrupts the stage (SIGUSR1) and
    the worker lives on to serve the next job."""
    arm = svc.arm("geometry")
    gpu_pids = svc.pool.pids("gpu")
    with svc.client() as c:
        jid = c.post("/register", files=files(pair, "cancel-gpu")).json()["id"]
        svc.wait_held(c, jid, arm, "geometry")
        started = time.monotonic()
        assert c.delete(f"/jobs/{jid}").json()["status"] == "canceled"
        stopped = svc.wait(
            c,
            f"/jobs/{jid}",
            until=lambda b: any(
                p["stage"] == "geometry" and p["state"] == "canceled" and p.get("finished_at") for p in b["progress"]
            ),
        )
        assert time.monotonic() - started < 5.0  # interrupted, not left to finish its 6 s hold
        rq_job = Job.fetch(f"{jid}-reference-geometry", connection=svc.conn(), serializer=JSONSerializer)
        other = Job.fetch(f"{jid}-source-geometry", connection=svc.conn(), serializer=JSONSerializer)
        assert {rq_job.get_status(), other.get_status()} <= {"stopped", "canceled"}
        assert stopped["status"] == "canceled"
        assert svc.pool.pids("gpu") == gpu_pids and svc.pool.restarts == 0  # the same worker process
        follow = c.post("/register", files=files(pair)).json()["id"]
        assert svc.wait(c, f"/jobs/{follow}")["status"] == "succeeded"


def test_listing_runs_on_the_vlm_queue_and_a_dead_vlm_fails_the_job(svc, pair, vlm_server):
    """listing.backend 'vlm': the stage asks the deployment's VLM server, chosen by endpoint name
    (a fake on loopback), once per capture and its names reach segmentation; an unreachable
    server fails the job with the server named."""
    vlm_server.script = lambda req: '["sofa", "Chairs", "wall"]'
    before = len(vlm_server.received)
    options = {"listing": {"backend": "vlm", "frames": 2}, "vlm": {"endpoint": "fake"}}
    with svc.client() as c:
        r = c.post("/register", files=files(pair, "listing"), data={"options": json.dumps(options)})
        assert r.status_code == 202, r.text
        final = svc.wait(c, r.headers["location"])
    assert final["status"] == "succeeded", final["error"]
    states = {(p["role"], p["stage"]): p for p in final["progress"]}
    for role in ("reference", "source"):
        listed = states[(role, "listing")]
        assert listed["queue"] == "vlm" and listed["state"] == "done" and not listed["skipped"]
        assert listed["info"]["n_names"] == 2  # "sofa", "chair"; the wall is structure
    assert len(vlm_server.received) - before == 2

    options = {"listing": {"backend": "vlm", "frames": 2}, "vlm": {"endpoint": "dead"}}
    with svc.client() as c:
        r = c.post("/register", files=files(pair, "listing-dead"), data={"options": json.dumps(options)})
        assert r.status_code == 202, r.text
        final = svc.wait(c, r.headers["location"])
    assert final["status"] == "failed"
    assert final["error"]["stage"] == "listing" and final["error"]["error_type"] == "ListingError"
    assert json.loads(svc.env["PROSE_VLM_ENDPOINTS"])["dead"]["base_url"] in final["error"]["detail"]


def test_simulated_vlm_matcher_through_the_service(svc, pair):
    """matcher.backend 'simulated' (the VLM correspondence stage answered from ground truth):
    the correspondence stage gets the captures' frames and label maps, the job registers, and
    the Set-of-Marks images are artifacts of the job."""
    options = {"matcher": {"backend": "simulated"}}
    with svc.client() as c:
        r = c.post("/register", files=files(pair, "simulated"), data={"options": json.dumps(options)})
        assert r.status_code == 202, r.text
        final = svc.wait(c, r.headers["location"])
        assert final["status"] == "succeeded", final["error"]
        names = {a["name"] for a in c.get(f"/jobs/{final['id']}/artifacts").json()["artifacts"]}
        grids = sorted(n for n in names if n.startswith("set_of_marks_"))
        assert grids, names
        image = c.get(f"/jobs/{final['id']}/artifacts/{grids[0]}")
        assert image.status_code == 200 and image.headers["content-type"] == "image/jpeg"
        assert image.content[:2] == b"\xff\xd8"  # a JPEG
    doc = final["result"]
    assert any(m["selected"] for m in doc["correspondences"])
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(pair["gt"]["T_ref_src"]), doc["valid"], 1.0)
    assert err.registered
