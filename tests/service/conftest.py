"""Fixtures of the service tests: a real redis-server, real worker processes and a real HTTP API
(uvicorn in a subprocess), one set per test module; one small synthetic pair per session."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
from rq import Worker

from jobs.capabilities import Capabilities, Device, ModelCheck, advertise
from jobs.queues import QUEUES
from prose.client import wait_until_up
from prose.eval.synth import SynthConfig, render_pair
from service.redis_embedded import EmbeddedRedis, free_port
from workers.pool import WorkerPool

ROOT = Path(__file__).resolve().parents[2]

#: The worker module of the test services: workers.worker with holds (tests/service/slow_worker.py).
SLOW_WORKER = "tests.service.slow_worker"
#: Small enough for a whole job in seconds, large enough to register (RRE ~0.1 deg, RTE ~1 cm).
SMALL_PAIR = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8)


@pytest.fixture(scope="session")
def pair(tmp_path_factory) -> dict:
    """Zipped reference / source bundles of synthetic pair seed 0, and its gt.json."""
    out = tmp_path_factory.mktemp("pair")
    gt = render_pair(out / "pair", 0, SMALL_PAIR)
    zips = {}
    for role in ("reference", "source"):
        zips[role] = Path(shutil.make_archive(str(out / role), "zip", out / "pair" / role))
    return {"gt": gt, **zips}


def tiny_mp4(path: Path, frames: int = 6, size: tuple[int, int] = (64, 48)) -> Path:
    """A real MPEG-4 video (PyAV; the test skips without it): ``frames`` frames at 2 fps."""
    av = pytest.importorskip("av")
    w, h = size
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=2)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for i in range(frames):
            image = np.full((h, w, 3), 30 * i, np.uint8)
            image[: h // 2, : w // 2] = (200, 40, 10)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


@pytest.fixture(scope="session")
def videos(tmp_path_factory) -> dict:
    """Two short .mp4 uploads (reference, source)."""
    out = tmp_path_factory.mktemp("videos")
    return {role: tiny_mp4(out / f"{role}.mp4", frames=6 + i) for i, role in enumerate(("reference", "source"))}


def fake_advertisement(conn: redis.Redis, name: str, queues: list[str], models: list[tuple[str, str, str]]) -> None:
    """Advertise, as a worker would (jobs.capabilities), that ``name`` on ``queues`` runs ``models``
    ((stage, backend, weights) each); fresh for jobs.capabilities.LIVE_S."""
    checks = [ModelCheck(stage=s, backend=b, model=m, ok=True) for s, b, m in models]
    caps = Capabilities(
        name=name,
        queues=queues,
        host="test",
        pid=0,
        started_at=time.time(),
        heartbeat_at=time.time(),
        backends={},
        models=checks,
        device=Device(kind="cpu"),
    )
    advertise(conn, caps)


@dataclass
class Service:
    url: str
    redis_url: str
    store: Path
    tmp: Path
    pool: WorkerPool | None
    env: dict
    api: subprocess.Popen
    redis: EmbeddedRedis
    headers: dict = field(default_factory=dict)

    def client(self, headers: dict | None = None) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, headers={**self.headers, **(headers or {})})

    def conn(self) -> redis.Redis:
        return redis.Redis.from_url(self.redis_url)

    def arm(self, stage: str) -> Path:
        """Arm the hold of ``stage``: its next run sleeps (see tests/service/slow_worker.py)."""
        path = self.tmp / f"arm-{stage}"
        path.write_text("armed")
        return path

    def wait(
        self,
        client: httpx.Client,
        path: str,
        until=lambda b: b["status"] in ("succeeded", "failed", "canceled"),
        timeout: float = 90.0,
    ) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            body = client.get(path).json()
            if until(body):
                return body
            if time.monotonic() > deadline:
                raise AssertionError(f"{path} did not reach the expected state in {timeout} s: {body}")
            time.sleep(0.1)

    def wait_held(self, client: httpx.Client, job_id: str, arm: Path, stage: str, timeout: float = 90.0) -> dict:
        """The job's status body once a worker took the hold armed by :meth:`arm` (the arm file is
        gone) and ``stage`` is running: the moment to kill or cancel something mid-stage."""
        return self.wait(
            client,
            f"/jobs/{job_id}",
            until=lambda b: (
                not arm.exists() and any(p["stage"] == stage and p["state"] == "running" for p in b["progress"])
            ),
            timeout=timeout,
        )


def start_service(
    tmp: Path, env: dict | None = None, workers: list[list[str]] | None = None, hold_s: dict[str, float] | None = None
) -> Service:
    """Redis + API subprocess (+ a worker pool when ``workers``), all sharing one store. The
    workers are :mod:`tests.service.slow_worker`: ``hold_s`` (stage -> seconds) is how long an
    armed stage sleeps (:meth:`Service.arm`)."""
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    tmp.mkdir(parents=True, exist_ok=True)
    store = tmp / "store"
    red = EmbeddedRedis(tmp / "redis")
    redis_url = red.start()
    hold_s = {"decode": 6.0, "geometry": 6.0, "registration": 6.0, **(hold_s or {})}
    holds = ",".join(f"{s}:{t}:{tmp / ('arm-' + s)}" for s, t in hold_s.items())
    full_env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "PROSE_REDIS_URL": redis_url,
        "PROSE_STORE_DIR": str(store),
        "PROSE_TEST_HOLD": holds,
        "PROSE_WEBHOOK_BACKOFF_S": "0.2",
        **(env or {}),
    }
    pool = (
        WorkerPool(redis_url, workers, env=full_env, log_dir=tmp / "logs", module=SLOW_WORKER).start()
        if workers
        else None
    )
    port = free_port()
    api_log = open(tmp / "api.log", "ab")
    api = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "service.app:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--log-level",
            "warning",
        ],
        env=full_env,
        cwd=ROOT,
        stdout=api_log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_up(url, "/healthz", api, timeout_s=120.0, interval_s=0.1)
    except RuntimeError:
        stop_service_parts(api, pool, red)
        raise
    return Service(url, redis_url, store, tmp, pool, full_env, api, red)


def stop_service_parts(api, pool, red) -> None:
    api.terminate()
    try:
        api.wait(10)
    except subprocess.TimeoutExpired:
        api.kill()
    if pool is not None:
        pool.stop()
    red.stop()


def stop_service(svc: Service) -> None:
    stop_service_parts(svc.api, svc.pool, svc.redis)


def wait_workers(svc: Service, queues=QUEUES, timeout: float = 90.0) -> None:
    conn = svc.conn()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        names = [q for w in Worker.all(connection=conn) for q in w.queue_names()]
        if all(q in names for q in queues):
            return
        time.sleep(0.1)
    raise RuntimeError(f"workers for {queues} did not register")


def variant(pair: dict, tag: str) -> dict:
    """The pair's archives with ``tag`` as their zip comment: new uploads, so no stage is cached."""
    out = {}
    for role in ("reference", "source"):
        raw = pair[role].read_bytes()
        assert raw[-2:] == b"\x00\x00"  # no comment yet: the end of the archive is its length
        out[role] = (f"{role}.zip", raw[:-2] + len(tag).to_bytes(2, "little") + tag.encode(), "application/zip")
    return out


def wait_for(what: str, check, timeout: float = 60.0, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while not (value := check()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(interval)
    return value
