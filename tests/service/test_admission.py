"""Admission: what a submission may ask for, and whether a worker can run it.

A real API, a real gpu worker without any model weights (this machine has none) and a cpu
worker. The workers advertise what they can run (jobs.capabilities); a submission whose models
no live worker advertises is a 503 naming the model; a request that names an endpoint, a
credential, a model or a limit is a 422 naming the field, and no request reaches a host it names.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from jobs.records import JobRecords
from tests.service.conftest import fake_advertisement, start_service, stop_service, wait_workers

DEPLOYMENT_VLM = "http://vlm.internal:8000/v1"
ENDPOINTS = {"fast": {"base_url": "http://vlm-fast.internal:8000/v1", "model": "served-fast"}}


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(
        tmp_path_factory.mktemp("admission"),
        {
            "PROSE_RATE_LIMIT_PER_MINUTE": "0",
            "PROSE_DEFAULT_OPTIONS": json.dumps({"vlm": {"base_url": DEPLOYMENT_VLM}}),
            "PROSE_VLM_ENDPOINTS": json.dumps(ENDPOINTS),
            "HF_HUB_CACHE": str(tmp_path_factory.mktemp("empty-hub-cache")),
        },
        workers=[["gpu"], ["cpu"]],
    )
    wait_workers(s, ("gpu", "cpu"))
    yield s
    stop_service(s)


def uploads(pair, tag: str = "") -> dict:
    return {r: (f"{r}.zip", pair[r].read_bytes() + tag.encode(), "application/zip") for r in ("reference", "source")}


def video_uploads(videos) -> dict:
    return {r: (f"{r}.mp4", videos[r].read_bytes(), "video/mp4") for r in ("reference", "source")}


def problem(r, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    return r.json()


def upload_folders(svc) -> set[str]:
    root = svc.store / "uploads"
    return {p.name for p in root.iterdir()} if root.is_dir() else set()


def test_foundation_videos_without_a_worker_that_has_the_weights_are_503_naming_the_model(svc, videos):
    before = upload_folders(svc)
    with svc.client() as c:
        r = c.post("/register", files=video_uploads(videos), data={"options": '{"preset": "foundation"}'})
    body = problem(r, 503)
    assert body["type"] == "urn:prose:problem:no-worker" and r.headers["retry-after"] == "30"
    detail = body["detail"]
    assert detail.startswith(
        "no worker on queue gpu can run geometry.backend=da3 with weights depth-anything/DA3-BASE: start one "
        "(prose worker --queues gpu) with the weights in its Hugging Face cache (<server>/"
    )
    # The gpu worker's own reason: the weights are not in its (empty) cache; no server path.
    assert "geometry.model.weights = 'depth-anything/DA3-BASE': not in the local hub cache (<server>/" in detail
    assert str(svc.tmp) not in detail
    assert "no worker on queue gpu can run segmentation.backend=sam3 with weights facebook/sam3" in detail
    assert upload_folders(svc) == before  # the refused request left nothing in the store


def test_rgbd_pair_with_sam3_is_503_naming_sam3_only(svc, pair):
    """Geometry needs no model for a capture with depth; SAM 3 does."""
    options = {"listing": {"backend": "vlm"}, "segmentation": {"backend": "sam3"}}
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair), data={"options": json.dumps(options)})
    detail = problem(r, 503)["detail"]
    assert detail.startswith("no worker on queue gpu can run segmentation.backend=sam3 with weights facebook/sam3")
    assert "geometry" not in detail


def test_readyz_lists_what_each_worker_advertises(svc):
    with svc.client() as c:
        r = c.get("/readyz")
    caps = {tuple(w["queues"]): w for w in (r.json().get("capabilities") or [])}
    assert set(caps) == {("gpu",), ("cpu",)}, r.text
    gpu = caps[("gpu",)]
    assert gpu["backends"] == {"geometry": ["rgbd"], "segmentation": ["geometric", "provided"]}
    assert gpu["models"] == [] and gpu["device"]["kind"] == "not probed"  # no weights: torch not imported
    assert caps[("cpu",)]["backends"] == {} and caps[("cpu",)]["device"]["kind"] == "cpu"  # no stage with a backend
    assert gpu["heartbeat_age_s"] < 15 and gpu["memory_gb"] > 0


def test_an_advertised_model_is_admitted_and_checked_again_in_the_stage(svc, pair):
    """A worker that advertised the weights (faked here) lets the job in; the real gpu worker, which
    has none, refuses in the stage, before loading: the job fails naming the setting, and the
    message carries no server path."""
    fake_advertisement(svc.conn(), "fake-gpu", ["gpu"], [("geometry", "vggt", "facebook/VGGT-1B")])
    options = {"geometry": {"backend": "vggt", "model": {"skip_with_depth": False}}}
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair, "stage-check"), data={"options": json.dumps(options)})
        assert r.status_code == 202, r.text
        final = svc.wait(c, r.headers["location"])
    assert final["status"] == "failed"
    error = final["error"]
    assert error["stage"] == "geometry" and error["error_type"] == "ConfigError"
    assert "geometry.model.weights = 'facebook/VGGT-1B': not in the local hub cache (<server>/" in error["detail"]
    assert str(svc.tmp) not in json.dumps(final)


class Listener:
    """A loopback HTTP server that records every request it gets."""

    def __init__(self):
        self.requests: list[str] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                outer.requests.append(self.path)
                self.send_response(200)
                self.send_header("content-length", "0")
                self.end_headers()

            do_GET = do_POST

            def log_message(self, *args):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()


def test_a_request_cannot_point_the_worker_at_its_host_nor_send_a_server_secret(svc, pair):
    """Issue 13, item 1, as it was found: listing on the VLM, base_url at the client's listener,
    the API key read from the webhook secret's variable. Refused at admission; nothing reaches the
    listener."""
    listener = Listener()
    try:
        leak = {
            "listing": {"backend": "vlm"},
            "vlm": {"base_url": listener.url, "api_key_env": "PROSE_WEBHOOK_SECRET"},
        }
        with svc.client() as c:
            r = c.post("/register", files=uploads(pair, "leak"), data={"options": json.dumps(leak)})
            body = problem(r, 422)
            assert body["detail"].startswith("options set vlm.base_url, vlm.api_key_env: chosen by the deployment only")
            r = c.post("/register", files=uploads(pair, "leak"), data={"options": '{"vlm": {"model": "x"}}'})
            assert "vlm.model" in problem(r, 422)["detail"]
        assert listener.requests == []
    finally:
        listener.server.shutdown()


@pytest.mark.parametrize(
    ("options", "field"),
    [
        ({"capture": {"max_archive_bytes": 1e12}}, "capture.max_archive_bytes"),
        ({"capture": {"max_frames": 10**6}}, "capture.max_frames"),
        ({"capture": {"max_archive_entries": 10**7}}, "capture.max_archive_entries"),
        ({"geometry": {"model": {"weights": "/etc/passwd"}}}, "geometry.model.weights"),
        ({"segmentation": {"sam3": {"device": "cpu"}}}, "segmentation.sam3.device"),
        ({"vlm": {"max_concurrency": 10000}}, "vlm.max_concurrency"),
    ],
)
def test_a_request_cannot_raise_a_server_limit_or_choose_a_model_or_device(svc, pair, options, field):
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair), data={"options": json.dumps(options)})
    assert problem(r, 422)["detail"].startswith(f"options set {field}: chosen by the deployment only")


def test_the_vlm_endpoint_is_chosen_by_name(svc, pair):
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair), data={"options": '{"vlm": {"endpoint": "nope"}}'})
        assert problem(r, 422)["detail"] == (
            "vlm.endpoint = 'nope' is not a VLM endpoint of this deployment; known: default, fast"
        )
        fast = c.post("/register", files=uploads(pair, "fast"), data={"options": '{"vlm": {"endpoint": "fast"}}'})
        plain = c.post("/register", files=uploads(pair, "plain"))
        assert fast.status_code == plain.status_code == 202, fast.text + plain.text
        for r in (fast, plain):
            c.delete(r.headers["location"])
    records = JobRecords(svc.conn())
    assert records.get(fast.json()["id"]).options["vlm"] == {"endpoint": "fast", **ENDPOINTS["fast"]}
    assert records.get(plain.json()["id"]).options["vlm"] == {"base_url": DEPLOYMENT_VLM}


def test_presets_over_the_api(svc, pair):
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair, "preset"), data={"options": '{"preset": "method-registration"}'})
        assert r.status_code == 202, r.text
        c.delete(r.headers["location"])
        bad = c.post("/register", files=uploads(pair), data={"options": '{"preset": "nope"}'})
    assert JobRecords(svc.conn()).get(r.json()["id"]).options["registration"]["vote_on"] == "cloud"
    assert problem(bad, 422)["detail"].startswith("unknown preset 'nope'; known: cpu, foundation, ")


@pytest.mark.parametrize(
    ("text", "status", "detail"),
    [
        ('{"fusion": {"knn": ' + "9" * 5000 + "}}", 400, "options: an integer of 5000 digits; at most 18"),
        ("[" * 30_000 + "]" * 30_000, 400, "options: nested deeper than 32 levels"),
        ('{"fusion": {"chamfer_m": 1e400}}', 400, "options: the number 1e400 is out of range"),
        (
            '{"fusion": {"chamfer_m": "1e400"}}',
            422,
            "invalid configuration: fusion.chamfer_m: Input should be a finite",
        ),
        ('{"fusion": {"knn": [1]}}', 422, "invalid configuration: fusion.knn: Input should be a valid integer"),
        ('{"fusion": 3}', 422, "invalid configuration: fusion: Input should be a valid dictionary"),
        ('{"preset": {"a": 1}}', 422, "unknown preset {'a': 1}"),
        (
            '{"registration": {"ransac_iterations": 1000000000000}}',
            422,
            "options ask for registration.ransac_iterations = 1000000000000 (a request may ask for 1 to 200000)",
        ),
        ('{"vlm": {"endpoint": ["x"]}}', 422, "vlm.endpoint = ['x'] is not a VLM endpoint"),
    ],
)
def test_hostile_options_are_4xx_problems(svc, pair, text, status, detail):
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair), data={"options": text})
    assert problem(r, status)["detail"].startswith(detail)


def test_no_upload_folder_is_left_for_a_refused_request(svc, pair):
    before = upload_folders(svc)
    with svc.client() as c:
        for data in ({"options": "{nope"}, {"options": '{"vlm": {"base_url": "x"}}'}, {"reference_scan": "scn_x"}):
            assert c.post("/register", files=uploads(pair), data=data).status_code in (400, 404, 422)
        truncated = {"reference": ("r.zip", b"PK\x03\x04 broken", "application/zip"), "source": uploads(pair)["source"]}
        assert c.post("/register", files=truncated).status_code == 422
    assert upload_folders(svc) == before


def test_configuration_and_capture_errors_at_admission_are_422_naming_the_setting(svc, pair, videos):
    """Issue 12 item 1: what was a 500 (a ConfigError / CaptureError escaping admission) is a 422
    problem naming the setting, before anything is recorded or stored."""
    before = upload_folders(svc)
    sam3_unlisted = {"segmentation": {"backend": "sam3"}, "listing": {"backend": "off"}}
    with svc.client() as c:
        r = c.post("/register", files=uploads(pair), data={"options": json.dumps(sam3_unlisted)})
        body = problem(r, 422)
        assert body["type"] == "urn:prose:problem:invalid-options"
        assert body["detail"].startswith("segmentation.backend = 'sam3' prompts with the listed object names")
        r = c.post("/register", files=video_uploads(videos))  # RGB-only videos, the CPU rgbd geometry
        body = problem(r, 422)
        assert body["type"] == "urn:prose:problem:invalid-capture"
        assert body["detail"].startswith("this video capture is RGB-only (no depth, intrinsics and poses)")
        assert "(geometry.backend = 'vggt' or 'vggt_omega' or 'mapanything' or 'da3') on a GPU worker" in body["detail"]
        assert str(svc.tmp) not in body["detail"]
    assert upload_folders(svc) == before


def test_prose_submit_sends_the_preset(svc, videos, capsys, monkeypatch):
    """``prose submit --preset foundation``: options.preset reaches the API, which answers the 503
    of a gpu worker without the weights (the client exits 1 with the problem's detail)."""
    from prose import cli

    monkeypatch.delenv("PROSE_API_KEY", raising=False)
    argv = ["submit", str(videos["reference"]), str(videos["source"]), "--preset", "foundation", "--url", svc.url]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("prose: error: POST /register: 503 no worker on queue gpu can run geometry.backend=da3 ")
