"""Fixtures shared by the test modules: a capture bundle on disk, a watched temp folder, and one
rendered synthetic pair registered by ``prose register`` (its result, artifacts and report)."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
import redis

from prose import cli
from service.redis_embedded import EmbeddedRedis
from tests.capture_bundles import write_bundle


@pytest.fixture
def system_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Route tempfile to a watched folder; it must be empty after every test (cleanup, no leaks).
    The capture tests use it on every test (``pytestmark``)."""
    folder = tmp_path / "system-tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    yield folder
    assert list(folder.iterdir()) == []


@pytest.fixture
def bundle(tmp_path: Path) -> Path:
    root = tmp_path / "room"
    write_bundle(root)
    return root


@pytest.fixture(scope="session")
def pair(tmp_path_factory) -> Path:
    """Synthetic pair seed 7 (default SynthConfig): reference/, source/, gt.json."""
    out = tmp_path_factory.mktemp("pair")
    assert cli.main(["synth", str(out), "--seed", "7"]) == 0
    return out


@pytest.fixture(scope="session")
def registered(pair: Path) -> dict:
    """``prose register`` of :func:`pair` with ``--artifacts pair/artifacts --report
    pair/report.html``: the result document."""
    result = pair / "result.json"
    argv = ["register", str(pair / "reference"), str(pair / "source"), "-o", str(result)]
    argv += ["--artifacts", str(pair / "artifacts"), "--report", str(pair / "report.html"), "--quiet"]
    assert cli.main(argv) == 0
    return json.loads(result.read_text())


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    """A real redis-server for the module's tests (embedded: its own port and folder)."""
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    red = EmbeddedRedis(tmp_path_factory.mktemp("redis") / "redis")
    yield red.start()
    red.stop()


@pytest.fixture
def conn(redis_url):
    """A client of :func:`redis_url`, its database emptied first."""
    c = redis.Redis.from_url(redis_url)
    c.flushdb()
    yield c
    c.close()
