"""API keys, tenant isolation, rate limits, callback restrictions, bind refusal, Redis outages.

Submissions are only accepted here (no workers run): everything checked happens in the API."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time

import pytest
from fastapi.testclient import TestClient

from jobs.settings import Settings
from prose import cli
from service.app import create_app
from service.redis_embedded import free_port
from tests.service.conftest import ROOT, start_service, stop_service
from tests.test_cli import declared_commands, env_with_commands

KEY_A, KEY_B = "key-alpha-0123456789", "key-bravo-9876543210"
RATE = 6


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = start_service(
        tmp_path_factory.mktemp("auth"),
        {
            "PROSE_API_KEYS": f"{digest(KEY_A)}, {digest(KEY_B)}",
            "PROSE_RATE_LIMIT_PER_MINUTE": str(RATE),
            "PROSE_WEBHOOK_SECRET": "test-secret",
        },
    )
    yield s
    stop_service(s)


def files(pair):
    return {role: (f"{role}.zip", pair[role].read_bytes(), "application/zip") for role in ("reference", "source")}


def test_missing_and_invalid_key(svc, pair):
    with svc.client() as c:
        r = c.get("/jobs/job_x")
        assert r.status_code == 401 and r.json()["detail"] == "missing X-API-Key header"
        assert r.headers["www-authenticate"] == "ApiKey"
        r = c.post("/register", files=files(pair), headers={"X-API-Key": "wrong"})
        assert r.status_code == 401 and r.json()["detail"] == "invalid API key"
        assert c.get("/healthz").status_code == 200  # probes need no key


def test_a_key_sees_only_its_own_jobs(svc, pair):
    with svc.client(headers={"X-API-Key": KEY_A}) as a, svc.client(headers={"X-API-Key": KEY_B}) as b:
        r = a.post("/register", files=files(pair))
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        assert a.get(f"/jobs/{jid}").status_code == 200
        for path in (f"/jobs/{jid}", f"/jobs/{jid}/result", f"/jobs/{jid}/artifacts"):
            r = b.get(path)
            assert r.status_code == 404 and r.json()["detail"] == f"job {jid!r} not found"
        assert b.delete(f"/jobs/{jid}").status_code == 404
        assert a.get(f"/jobs/{jid}").json()["status"] == "queued"  # B's DELETE did nothing
        # an Idempotency-Key is per tenant: B reusing A's key gets its own job
        h = {"Idempotency-Key": "shared"}
        ja = a.post("/register", files=files(pair), headers=h).json()["id"]
        jb = b.post("/register", files=files(pair), headers=h).json()["id"]
        assert ja != jb


def test_callback_urls_restricted(svc, pair):
    with svc.client(headers={"X-API-Key": KEY_A}) as c:
        for url, addr in (
            ("http://127.0.0.1:9/hook", "127.0.0.1"),
            ("http://10.1.2.3/hook", "10.1.2.3"),
            ("http://169.254.169.254/latest", "169.254.169.254"),
        ):
            r = c.post("/register", files=files(pair), data={"callback_url": url})
            assert r.status_code == 422
            host = url.split("/")[2].split(":")[0]
            assert r.json()["detail"] == (
                f"callback_url host {host!r} resolves to {addr}, a loopback/private/reserved "
                "address; such callbacks are refused unless PROSE_ALLOW_PRIVATE_CALLBACKS=true"
            )


def test_rate_limit(svc):
    if time.time() % 60 > 50:  # the limit counts per clock minute: stay inside one
        time.sleep(61 - time.time() % 60)
    with svc.client(headers={"X-API-Key": KEY_B}) as c:
        codes = [
            c.post("/register", content=b"", headers={"content-type": "text/plain"}).status_code
            for _ in range(RATE + 2)
        ]
        assert 429 in codes
        r = c.post("/register", content=b"", headers={"content-type": "text/plain"})
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 61
        assert r.json()["detail"] == f"more than {RATE} submissions per minute; retry later"


def test_metrics_and_the_api_description_need_a_key_when_keys_are_set(svc):
    with svc.client() as c:
        for path in ("/metrics", "/openapi.json", "/docs", "/redoc"):
            r = c.get(path)
            assert r.status_code == 401 and r.headers["content-type"] == "application/problem+json", path
            assert c.get(path, headers={"X-API-Key": KEY_A}).status_code == 200, path
        assert c.get("/metrics", headers={"Authorization": f"Bearer {KEY_B}"}).status_code == 200  # Prometheus
        assert c.get("/metrics", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/openapi.json", headers={"X-API-Key": KEY_A}).json()["info"]["title"] == "PROSE"


def test_metrics_on_their_own_key(tmp_path):
    dead = f"redis://127.0.0.1:{free_port()}/0"
    settings = Settings(redis_url=dead, store_dir=tmp_path, api_keys=digest(KEY_A), metrics_keys=digest("scraper"))
    with TestClient(create_app(settings)) as c:
        assert c.get("/metrics", headers={"X-API-Key": KEY_A}).status_code == 401  # an API key is not enough
        assert c.get("/metrics", headers={"Authorization": "Bearer scraper"}).status_code == 200
        assert c.get("/docs", headers={"X-API-Key": KEY_A}).status_code == 200
    with TestClient(create_app(Settings(redis_url=dead, store_dir=tmp_path))) as c:
        assert c.get("/metrics").status_code == c.get("/docs").status_code == 200  # no keys: open (loopback only)


def test_readyz_without_workers(svc):
    with svc.client() as c:
        r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["detail"] == "no worker listens on queue(s) gpu, vlm, cpu"


REFUSAL = "prose serve: error: refusing to listen on 0.0.0.0: no API keys are configured"


def test_serve_refuses_public_bind_without_keys(tmp_path, monkeypatch, capsys):
    """`prose serve --host 0.0.0.0` (the command as pyproject.toml declares it), in process."""
    monkeypatch.setenv("PROSE_STORE_DIR", str(tmp_path))
    monkeypatch.delenv("PROSE_API_KEYS", raising=False)
    monkeypatch.delenv("PROSE_REDIS_URL", raising=False)
    monkeypatch.setattr(cli.importlib.metadata, "entry_points", lambda group: declared_commands())
    assert cli.main(["serve", "--host", "0.0.0.0"]) == 2
    assert capsys.readouterr().err.startswith(REFUSAL)
    assert not (tmp_path / "redis").exists()  # refused before starting anything


def test_prose_serve_command_refuses_public_bind_without_keys(tmp_path):
    env = env_with_commands(
        {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "PROSE_STORE_DIR": str(tmp_path)}, tmp_path
    )
    out = subprocess.run(
        [sys.executable, "-m", "prose.cli", "serve", "--host", "0.0.0.0"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.startswith(REFUSAL)
    assert not (tmp_path / "redis").exists()


def test_queue_unavailable_is_503(tmp_path):
    dead = f"redis://127.0.0.1:{free_port()}/0"
    with TestClient(create_app(Settings(redis_url=dead, store_dir=tmp_path))) as c:
        r = c.post("/register", files={"reference": ("r.zip", b"x", "application/zip")})
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert r.json()["detail"].startswith("the job queue (Redis) is unavailable: ")
        assert c.get("/jobs/job_x").status_code == 503
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["detail"].startswith("Redis is unreachable: ")
        assert c.get("/healthz").status_code == 200
        assert c.get("/metrics").status_code == 200  # Redis-side series are dropped, the scrape is not


def test_readyz_fails_when_redis_stops(svc):
    svc.redis.stop()
    with svc.client() as c:
        r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["detail"].startswith("Redis is unreachable: ")
