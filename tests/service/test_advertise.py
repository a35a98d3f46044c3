"""What a worker advertises (workers.advertise): its model checks under the deployment's
configuration, its backends, its device, and the heartbeat that keeps the record live."""

from __future__ import annotations

import json
import shutil
import time

import pytest
import redis

from jobs.capabilities import parse
from jobs.keys import WORKERS
from jobs.settings import Settings
from service.redis_embedded import EmbeddedRedis
from workers.advertise import Heartbeat, capabilities


@pytest.fixture
def redis_url(tmp_path):
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    red = EmbeddedRedis(tmp_path / "redis")
    yield red.start()
    red.stop()


def test_a_gpu_worker_without_weights_advertises_only_the_cpu_backends(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty"))
    caps = capabilities("gpu-1", ["gpu"], Settings(redis_url=None))
    assert caps.backends == {"geometry": ["rgbd"], "segmentation": ["geometric", "provided"]}
    assert [(m.stage, m.backend, m.model, m.ok) for m in caps.models] == [
        ("geometry", "vggt", "facebook/VGGT-1B", False),
        ("geometry", "vggt_omega", "facebook/VGGT-Omega/vggt_omega_1b_512.pt", False),
        ("geometry", "mapanything", "facebook/map-anything-apache", False),
        ("geometry", "da3", "depth-anything/DA3-BASE", False),
        ("segmentation", "sam3", "facebook/sam3", False),
    ]
    assert all("not in the local" in m.reason for m in caps.models)
    assert caps.vlm_endpoints == [] and caps.memory_gb and caps.memory_gb > 0


def test_the_deployment_configuration_decides_which_weights_are_checked(tmp_path):
    """PROSE_DEFAULT_OPTIONS' model sections name the weights each backend would load."""
    settings = Settings(
        redis_url=None,
        default_options={
            "geometry": {"model": {"weights": str(tmp_path / "missing.pt")}},
            "segmentation": {"sam3": {"model": str(tmp_path / "no-sam3")}},
        },
        vlm_endpoints={"fast": {"model": "m"}},
    )
    caps = capabilities("w", ["gpu", "vlm"], settings)
    assert {m.model for m in caps.models} == {str(tmp_path / "missing.pt"), str(tmp_path / "no-sam3")}
    assert caps.vlm_endpoints == ["default", "fast"]
    assert caps.backends["correspondence"] == ["appearance", "vlm", "simulated"]


def test_a_cpu_worker_checks_no_model():
    caps = capabilities("cpu-1", ["cpu"], Settings(redis_url=None))
    assert caps.models == [] and caps.backends == {} and caps.device.kind == "cpu"


def test_sam3_weights_present_run_the_full_check_and_probe_the_device(tmp_path):
    """A local SAM 3 checkpoint folder (a tiny config, not a real model): the weights check passes,
    so the worker imports torch for the device and package checks and reports what it found."""
    pytest.importorskip("torch")
    pytest.importorskip("transformers")
    ckpt = tmp_path / "sam3"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"model_type": "sam3_video"}))
    (ckpt / "model.safetensors").write_bytes(b"")
    settings = Settings(
        redis_url=None, default_options={"segmentation": {"sam3": {"model": str(ckpt), "device": "cpu"}}}
    )
    caps = capabilities("gpu-1", ["gpu"], settings)
    sam3 = next(m for m in caps.models if m.stage == "segmentation")
    import torch

    assert caps.device.kind in ("cpu", "cuda") and caps.device.torch == torch.__version__
    if sam3.ok:  # transformers with SAM 3 video
        assert "sam3" in caps.backends["segmentation"]
    else:
        assert "transformers" in sam3.reason or "torchvision" in sam3.reason


def test_the_heartbeat_keeps_the_record_live_and_withdraws_it(redis_url):
    conn = redis.Redis.from_url(redis_url)
    caps = capabilities("cpu-1", ["cpu"], Settings(redis_url=None))
    beat = Heartbeat(redis_url, caps, every_s=0.2).start()
    try:
        first = parse(conn.hgetall(WORKERS))[0].heartbeat_at
        time.sleep(0.7)
        [live] = parse(conn.hgetall(WORKERS))
        assert live.name == "cpu-1" and live.heartbeat_at > first
    finally:
        beat.stop()
    assert conn.hgetall(WORKERS) == {}
