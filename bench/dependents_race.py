"""Stress of the hand-off of finished jobs' dependents to their queues (workers/ready.py).

    python bench/dependents_race.py [--rounds 150]

Starts an embedded redis-server, one cpu worker (forking) and one gpu worker (no fork) from this
checkout, and enqueues per round two tiny chains whose dependents are both on the ``gpu`` queue:
cpu ``a`` -> gpu ``b`` and gpu ``g`` -> gpu ``h``. The two workers then hand dependents to the
same ready registry at nearly the same moment many times. Prints how many dependents never ran
(RQ alone leaves a few of every hundred ``ready_to_enqueue`` until its 10-minute maintenance),
how many hand-offs needed a retry and how many the stall sweep had to rescue. Exit code 1 when
a dependent never ran.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from redis import Redis

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from rq import Queue  # noqa: E402
from rq.job import Job, JobStatus  # noqa: E402
from rq.serializers import JSONSerializer  # noqa: E402

from service.redis_embedded import EmbeddedRedis  # noqa: E402


def enqueue_rounds(conn: Redis, rounds: int) -> list[str]:
    """Enqueue the chains; returns the dependents' ids."""
    cpu, gpu = (Queue(n, connection=conn, serializer=JSONSerializer) for n in ("cpu", "gpu"))
    dependents = []
    for i in range(rounds):
        a = cpu.enqueue("time.sleep", args=(0.002,), job_id=f"a{i}")
        dependents.append(gpu.enqueue("time.sleep", args=(0,), job_id=f"b{i}", depends_on=a.id).id)
        g = gpu.enqueue("time.sleep", args=(0.02,), job_id=f"g{i}")
        dependents.append(gpu.enqueue("time.sleep", args=(0,), job_id=f"h{i}", depends_on=g.id).id)
    return dependents


def wait_idle(conn: Redis, ids: list[str], timeout_s: float) -> list[str]:
    """Wait until every dependent finished, or nothing moved for 5 s; returns those not finished."""
    deadline, last, since = time.monotonic() + timeout_s, None, time.monotonic()
    while time.monotonic() < deadline:
        jobs = Job.fetch_many(ids, connection=conn, serializer=JSONSerializer)
        left = [j.id for j in jobs if j.get_status() != JobStatus.FINISHED]
        if not left:
            return []
        if left != last:
            last, since = left, time.monotonic()
        elif time.monotonic() - since > 5.0:
            return left
        time.sleep(0.25)
    return last or []


def stop(procs: list[subprocess.Popen]) -> None:
    for _ in range(2):  # RQ's warm shutdown, then its cold one for a worker idle in BLPOP
        for p in procs:
            if p.poll() is None:
                p.terminate()
        end = time.monotonic() + 3
        while any(p.poll() is None for p in procs) and time.monotonic() < end:
            time.sleep(0.05)
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=150, help="chains of each kind (default 150)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="prose-dependents-"))
    with EmbeddedRedis(tmp / "redis") as url:
        conn = Redis.from_url(url)
        env = {**os.environ, "PYTHONPATH": str(ROOT), "PROSE_REDIS_URL": url}
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "workers.worker", "--queues", q, "--name", f"bench-{q}"],
                env=env,
                stdout=open(tmp / f"{q}.log", "wb"),
                stderr=subprocess.STDOUT,
            )
            for q in ("cpu", "gpu")
        ]
        try:
            time.sleep(3.0)  # both workers listening
            ids = enqueue_rounds(conn, args.rounds)
            left = wait_idle(conn, ids, timeout_s=60 + args.rounds * 0.5)
        finally:
            stop(procs)
    logs = "".join((tmp / f"{q}.log").read_text() for q in ("cpu", "gpu"))
    print(
        f"dependents: {len(ids)}; never ran: {len(left)} {left[:10]}; contended hand-offs: "
        f"{logs.count('skipping for now')}; retried: {logs.count('retries of a contended hand-off')}; "
        f"rescued by the stall sweep: {logs.count('stall sweep: stage jobs')} (logs in {tmp})"
    )
    return 1 if left else 0


if __name__ == "__main__":
    sys.exit(main())
