"""A real redis-server for the jobs-layer tests (one per module)."""

from __future__ import annotations

import shutil

import pytest
import redis

from service.redis_embedded import EmbeddedRedis


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (make test installs it with apt: scripts/sysdeps.sh)")
    red = EmbeddedRedis(tmp_path_factory.mktemp("redis") / "redis")
    yield red.start()
    red.stop()


@pytest.fixture
def conn(redis_url):
    c = redis.Redis.from_url(redis_url)
    c.flushdb()
    yield c
    c.close()
