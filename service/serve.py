"""``prose serve``: the API, and without ``PROSE_REDIS_URL`` an embedded Redis and a local worker,
so one command runs the whole service."""

from __future__ import annotations

import ipaddress
import logging
import os
import sys

from jobs.settings import Settings


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def bind_refusal(host: str, settings: Settings) -> str | None:
    """Why ``host`` may not be bound with these settings (None: it may)."""
    if settings.api_key_hashes or is_loopback(host):
        return None
    return (f"refusing to listen on {host}: no API keys are configured (PROSE_API_KEYS), so the API has no "
            "authentication and may only bind a loopback address (127.0.0.1, ::1, localhost). Set PROSE_API_KEYS "
            "to the SHA-256 hex digests of your keys to serve other hosts.")


def serve(host: str = "127.0.0.1", port: int = 8000, settings: Settings | None = None) -> int:
    import uvicorn

    from service.app import create_app
    from service.redis_embedded import EmbeddedRedis, RedisUnavailable
    from workers.worker import WorkerPool

    settings = settings or Settings()
    refusal = bind_refusal(host, settings)
    if refusal:
        print(f"prose serve: error: {refusal}", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if not settings.api_key_hashes:
        print(f"prose serve: no API keys configured: authentication is off; listening on loopback {host} only",
              file=sys.stderr)
    store = settings.store_dir.resolve()
    embedded = pool = None
    try:
        if not settings.redis_url:
            embedded = EmbeddedRedis(store / "redis")
            try:
                url = embedded.start()
            except RedisUnavailable as exc:
                print(f"prose serve: error: {exc}", file=sys.stderr)
                return 2
            settings = settings.model_copy(update={"redis_url": url, "store_dir": store})
            print(f"prose serve: embedded redis-server at {url} (data in {store / 'redis'})", file=sys.stderr)
            queues = [q.strip() for q in settings.embedded_workers.split(",") if q.strip()]
            if queues:
                env = {"PROSE_STORE_DIR": str(store), "PYTHONPATH": os.environ.get("PYTHONPATH", os.getcwd())}
                pool = WorkerPool(url, [queues], env=env, log_dir=store / "logs").start()
                print(f"prose serve: local worker on queues {', '.join(queues)} (log in {store / 'logs'})",
                      file=sys.stderr)
        uvicorn.run(create_app(settings), host=host, port=port, log_level="info")
    finally:
        if pool is not None:
            pool.stop()
        if embedded is not None:
            embedded.stop()
    return 0
