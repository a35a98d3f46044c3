"""Container health check of a stage worker: ``python -m workers.health``.

Exits 0 when Redis answers and a worker registered from this host (the container's hostname)
is alive in RQ's registry, printing the names of this host's workers (the names a job's progress
gives for the stages they ran); else 1 with the reason on stderr. It reads ``PROSE_REDIS_URL`` as the
worker does. A worker still loading its stages, or one whose heartbeat lapsed, is not healthy.
"""

from __future__ import annotations

import os
import socket
import sys

from redis import Redis
from rq import Worker
from rq.serializers import JSONSerializer


def main() -> int:
    url = os.environ.get("PROSE_REDIS_URL")
    if not url:
        print("unhealthy: PROSE_REDIS_URL is not set", file=sys.stderr)
        return 1
    try:
        workers = Worker.all(connection=Redis.from_url(url, socket_timeout=2), serializer=JSONSerializer)
    except Exception as exc:  # noqa: BLE001 - any Redis failure is "not healthy", said why
        print(f"unhealthy: Redis at {url} did not answer: {exc}", file=sys.stderr)
        return 1
    host = socket.gethostname()
    names = sorted(w.name for w in workers if w.hostname == host)
    if not names:
        print(f"unhealthy: no worker of host {host} is registered", file=sys.stderr)
        return 1
    print(f"healthy: {' '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
