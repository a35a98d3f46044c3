"""Throughput and job latency of the whole service: N concurrent submissions, W worker processes.

    python bench/throughput.py --jobs 20 --workers 1 2 [--width 160 --height 120 --frames 8]

Starts an embedded redis-server, the API (one uvicorn process) and a worker pool of W workers,
each on every queue (gpu, vlm, cpu: the CPU-only deployment ``prose serve`` starts, where every
stage runs on the CPU). One job runs alone first (untimed: warm-up, and the latency of a job with
an empty queue). Then N jobs are submitted at once, each with its own uploads (the same synthetic
pair, a different zip comment: nothing is cached between them), and polled once a second until
all have ended. A job's latency is from the moment its POST was sent to its ``updated_at`` when
it ended (server clock, same host), so the poll interval does not blur it.

Prints, per worker count: pairs per minute, p50 / p95 / first / last job latency, and the CPU
seconds the API, Redis, the workers and this client used over the window, against what the
machine's cores offered (the API, Redis and the client share the cores with the workers), and what
every other process of the machine used meanwhile (/proc/stat: other users of a shared machine).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np
import redis
from rq import Worker

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.api_process import api_on, bench_env  # noqa: E402
from bench.poll_load import cpu_seconds  # noqa: E402
from prose.eval.synth import SynthConfig, render_pair  # noqa: E402
from service.redis_embedded import EmbeddedRedis  # noqa: E402
from workers.pool import WorkerPool  # noqa: E402

QUEUES = ["gpu", "vlm", "cpu"]


@dataclass
class Run:
    workers: int
    jobs: int
    wall_s: float
    latencies_s: list[float]  # in submission order
    alone_s: float  # the warm-up job's latency (empty queue)
    cpu_s: dict[str, float]  # process group -> CPU seconds over the window

    @property
    def pairs_per_min(self) -> float:
        return 60.0 * self.jobs / self.wall_s


def _ts(stamp: str) -> float:
    return datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp()


def uploads(zips: dict[str, bytes], tag: str) -> dict:
    """The pair's archives with ``tag`` as their zip comment: new uploads, so no stage is cached."""
    out = {}
    for role, raw in zips.items():
        out[role] = (f"{role}.zip", raw[:-2] + len(tag).to_bytes(2, "little") + tag.encode(), "application/zip")
    return out


async def submit_and_wait(url: str, zips: dict[str, bytes], tags: list[str]) -> list[float]:
    """Submit one job per tag at once; latency of each (POST sent -> ended), in the order the API
    created them (concurrent POSTs arrive in any order)."""
    async with httpx.AsyncClient(base_url=url, timeout=120) as c:

        async def submit(tag: str) -> tuple[float, str, float]:
            sent = time.time()
            r = await c.post("/register", files=uploads(zips, tag))
            if r.status_code != 202:
                raise RuntimeError(f"submission {tag} refused: {r.status_code} {r.text}")
            return _ts(r.json()["created_at"]), r.json()["id"], sent

        submitted = [(job_id, sent) for _, job_id, sent in sorted(await asyncio.gather(*(submit(t) for t in tags)))]
        ended: dict[str, float] = {}
        while len(ended) < len(submitted):
            await asyncio.sleep(1.0)
            for job_id, _ in submitted:
                if job_id in ended:
                    continue
                body = (await c.get(f"/jobs/{job_id}")).json()
                if body["status"] in ("failed", "canceled"):
                    raise RuntimeError(f"job {job_id} {body['status']}: {body['error']}")
                if body["status"] == "succeeded":
                    ended[job_id] = _ts(body["updated_at"])
        return [ended[job_id] - sent for job_id, sent in submitted]


def _wait_workers(redis_url: str, count: int, timeout_s: float = 120.0) -> None:
    conn = redis.Redis.from_url(redis_url)
    deadline = time.monotonic() + timeout_s
    while len(Worker.all(connection=conn)) < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{count} workers did not register within {timeout_s:.0f} s")
        time.sleep(0.2)


def machine_busy_s() -> float:
    """CPU seconds all processes of the machine have used since boot (Linux /proc/stat: every
    state but idle and iowait), to tell the benchmark's own load from other users'."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return (sum(fields[:8]) - fields[3] - fields[4]) / os.sysconf("SC_CLK_TCK")


def _client_cpu_s() -> float:
    use = resource.getrusage(resource.RUSAGE_SELF)
    return use.ru_utime + use.ru_stime


def measure(workers: int, jobs: int, zips: dict[str, bytes], tmp: Path, threads: int | None) -> Run:
    red = EmbeddedRedis(tmp / "redis")
    redis_url = red.start()
    assert red.proc is not None
    with api_on(redis_url, tmp) as (url, api):
        env = bench_env(tmp, redis_url)
        if threads:
            env.update({v: str(threads) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})
        pool = WorkerPool(redis_url, [QUEUES] * workers, env=env, log_dir=tmp / "logs").start()
        try:
            _wait_workers(redis_url, workers)
            (alone,) = asyncio.run(submit_and_wait(url, zips, ["warm-up"]))
            pids = {"api": [api.pid], "redis": [red.proc.pid], "workers": [p.pid for p, _ in pool.procs.values()]}
            before = {k: sum(cpu_seconds(p) for p in v) for k, v in pids.items()}
            client0, machine0 = _client_cpu_s(), machine_busy_s()
            t0 = time.time()
            lat = asyncio.run(submit_and_wait(url, zips, [f"job-{i}" for i in range(jobs)]))
            wall = max(t0 + x for x in lat) - t0
            cpu = {k: sum(cpu_seconds(p) for p in v) - before[k] for k, v in pids.items()}
            cpu["client"] = _client_cpu_s() - client0
            cpu["other processes"] = machine_busy_s() - machine0 - sum(cpu.values())
        finally:
            pool.stop()
    red.stop()
    return Run(workers, jobs, wall, lat, alone, cpu)


def report(run: Run) -> str:
    lat = np.asarray(run.latencies_s)
    cpu = ", ".join(f"{k} {v:.1f}" for k, v in run.cpu_s.items())
    offered = run.wall_s * (os.cpu_count() or 1)
    return (
        f"workers {run.workers}: {run.jobs} jobs in {run.wall_s:.1f} s = {run.pairs_per_min:.1f} pairs/min; "
        f"latency p50 {np.percentile(lat, 50):.1f} s, p95 {np.percentile(lat, 95):.1f} s, "
        f"first job {lat[0]:.1f} s, last {lat[-1]:.1f} s (a job alone: {run.alone_s:.1f} s); "
        f"CPU s over the window: {cpu} of {offered:.0f} offered by {os.cpu_count()} CPUs "
        f"(the workers ran on {run.cpu_s['workers'] / run.wall_s:.2f} cores on average)"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--jobs", type=int, default=20)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts to measure, in turn")
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--height", type=int, default=120)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--threads", type=int, help="OMP/OpenBLAS/MKL threads per worker (default: the library's)")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="prose-throughput-"))
    try:
        render_pair(
            tmp / "pair", 0, SynthConfig(width=args.width, height=args.height, n_frames=args.frames, overlap=0.8)
        )
        zips = {
            r: Path(shutil.make_archive(str(tmp / r), "zip", tmp / "pair" / r)).read_bytes()
            for r in ("reference", "source")
        }
        print(
            f"{args.jobs} concurrent jobs of a {args.width}x{args.height} x {args.frames}-frame synthetic pair; "
            f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs",
            flush=True,
        )
        runs = []
        for w in args.workers:
            runs.append(measure(w, args.jobs, zips, tmp / f"w{w}", args.threads))
            print(report(runs[-1]), flush=True)
        base = next((r for r in runs if r.workers == 1), None)
        for r in runs:
            if base is not None and r is not base:
                print(f"{r.workers} workers / 1 worker: {r.pairs_per_min / base.pairs_per_min:.2f}x the throughput")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
