"""The foundation chain through the service, on this machine: two short .mp4 files uploaded to
``POST /register`` with ``{"preset": "foundation"}``. The ``gpu`` worker runs the real Depth
Anything 3 and SAM 3 code (loading from disk, preprocessing, inference, postprocessing) on CPU,
with tiny randomly initialised networks written the way released checkpoints are
(:mod:`prose.eval.tiny_models`); listing and correspondence talk HTTP to the fake OpenAI server;
decode, fusion, registration and finalize run on the ``cpu`` worker.

Random networks give depth and masks of no meaning, but the same network on two renderings of
one room gives two point clouds with a common structure, so the chain has something to work on:
the job must *succeed* (not fail in a stage) with a complete result document, cameras included.
Whether its registration is valid is the registration's own verdict on those clouds (measured
here: valid, from the one pair the fake VLM confirms); either way the document must say how it
got there."""

from __future__ import annotations

import importlib.util
import json

import pytest

from prose.eval import tiny_models
from prose.eval.fake_openai import FakeOpenAI, message_text, plausible_answer
from prose.eval.synth import SynthConfig, render_pair
from prose.eval.synth.video import bundle_to_mp4
from tests.service.conftest import start_service, stop_service, wait_workers

pytestmark = pytest.mark.slow

NEEDS = ("torch", "torchvision", "transformers", "depth_anything_3", "av")
missing = [m for m in NEEDS if importlib.util.find_spec(m) is None]
needs_models = pytest.mark.skipif(
    bool(missing), reason=f"{', '.join(missing)} not installed (make test installs them: Makefile, TORCH_PINS)"
)
#: 8 frames at 160 x 120: one DA3 window and one SAM 3 window per capture.
CLIP = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8)
STAGES = ("decode", "geometry", "listing", "segmentation", "fusion", "correspondence", "registration", "finalize")


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    out = tmp_path_factory.mktemp("videos")
    render_pair(out / "pair", 3, CLIP)
    return {role: bundle_to_mp4(out / "pair" / role, out / f"{role}.mp4") for role in ("reference", "source")}


@pytest.fixture(scope="module")
def vlm():
    with FakeOpenAI(plausible_answer) as server:
        yield server


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, vlm):
    """What a deployment puts under every submission: the model checkpoints and their device,
    the VLM endpoint."""
    models = tmp_path_factory.mktemp("models")
    options = tiny_models.write_all(models)
    options["vlm"] = {"base_url": vlm.base_url, "model": "fake-model"}
    return {"PROSE_DEFAULT_OPTIONS": json.dumps(options)}


@needs_models
def test_two_videos_with_the_foundation_preset_run_every_stage(tmp_path, videos, vlm, deployment):
    svc = start_service(tmp_path / "svc", deployment, workers=[["gpu"], ["vlm"], ["cpu"]])
    try:
        wait_workers(svc)
        files = {r: (f"{r}.mp4", videos[r].read_bytes(), "video/mp4") for r in videos}
        with svc.client() as c:
            r = c.post("/register", files=files, data={"options": json.dumps({"preset": "foundation"})})
            assert r.status_code == 202, r.text
            job = svc.wait(c, f"/jobs/{r.json()['id']}", timeout=900)
            assert job["status"] == "succeeded", job
            doc = c.get(f"/jobs/{job['id']}/result").json()
    finally:
        stop_service(svc)
    ran = {(p["stage"], p["role"]): p for p in job["progress"]}
    assert {s for s, _ in ran} == set(STAGES) and all(p["state"] == "done" for p in ran.values())
    assert not any(p.get("skipped") or p.get("cached") for p in ran.values())
    assert {p["queue"] for (s, _), p in ran.items() if s in ("geometry", "segmentation")} == {"gpu"}
    # The VLM was asked over HTTP: listing of both captures, then correspondence questions.
    assert sum("JSON list of strings" in message_text(q.json) for q in vlm.received) >= 2
    # The result: complete, in the model frames, with the estimated cameras; the random networks
    # give no geometry to trust, and the registration says so instead of inventing a transform.
    for role in ("reference", "source"):
        assert doc["inputs"][role]["kind"] == "video" and doc["inputs"][role]["frame"] == "model"
        assert doc["inputs"][role]["metric"] is False
        cams = doc["scene_graphs"][role]["cameras"]
        assert [c["index"] for c in cams] == list(range(CLIP.n_frames))
        assert all(len(c["cam_to_world"]) == 4 and len(c["intrinsics"]) == 3 for c in cams)
    assert doc["backends"]["geometry"] == "da3" and doc["backends"]["segmentation"] == "sam3"
    if doc["valid"]:
        assert doc["reason"] is None and doc["registration"]["method"] in ("pairs", "fallback")
        assert any(c["selected"] for c in doc["correspondences"]) or doc["registration"]["method"] == "fallback"
        assert len(doc["transform"]["matrix"]) == 4 and doc["transform"]["scale_estimated"] is True  # model frames
    else:
        assert doc["reason"], "a refused registration names its reason"


@needs_models
def test_the_same_submission_without_a_gpu_worker_is_503_naming_the_model(tmp_path, videos, deployment):
    """The vlm and cpu workers are up, the gpu worker is not: refused at once (nothing queued to
    wait for a worker that may never come), naming the stage, the backend and its weights."""
    svc = start_service(tmp_path / "svc", deployment, workers=[["vlm"], ["cpu"]])
    try:
        wait_workers(svc, queues=("vlm", "cpu"))
        files = {r: (f"{r}.mp4", videos[r].read_bytes(), "video/mp4") for r in videos}
        with svc.client() as c:
            r = c.post("/register", files=files, data={"options": json.dumps({"preset": "foundation"})})
        jobs = svc.conn().keys("prose:job:*")
    finally:
        stop_service(svc)
    assert r.status_code == 503 and r.headers["retry-after"] == "30", r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["detail"].startswith("no worker on queue gpu can run geometry.backend=da3 with weights ")
    assert str(tmp_path) not in r.text  # the weights' server path is not shown to the client
    assert jobs == []  # no job was created
