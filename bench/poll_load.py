"""Load test of `GET /jobs/{id}`: N concurrent pollers against one API process.

    python bench/poll_load.py [--pollers 100] [--seconds 10] [--model retry-after|closed]

Starts an embedded redis-server and the API (uvicorn, one process, no workers: the job stays
queued, which is what pollers see most of the time; at log level info with the access log
``PROSE_ACCESS_LOG`` chooses, as ``prose serve`` runs it, its output in ``api.log``), submits
one small synthetic pair, then polls with N concurrent clients and prints the latency
percentiles. Target (issue 5): p99 < 20 ms at 100 pollers on the development machine.

Load models:
- ``retry-after`` (default): each poller behaves like ``prose.client`` and any well-behaved
  client: it starts at a random moment of the first interval and waits the ``Retry-After`` the
  API answers (1 s) between polls, so 100 pollers offer ~100 requests/s;
- ``closed``: each poller sends its next request as soon as the previous answer arrives (no
  think time). That measures the saturation throughput; its latency is N / throughput.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.api_process import api_process  # noqa: E402
from prose.client import wait_until_up  # noqa: E402
from prose.eval.synth import SynthConfig, render_pair  # noqa: E402
from service.redis_embedded import free_port  # noqa: E402


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` (Linux /proc): the server's cost, whatever the machine load."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def poll(c: httpx.AsyncClient, path: str, until: float, lat: list[float], honour_retry_after: bool) -> None:
    if honour_retry_after:
        await asyncio.sleep(random.random())
    while time.monotonic() < until:
        t = time.perf_counter()
        r = await c.get(path)
        lat.append(time.perf_counter() - t)
        assert r.status_code == 200, r.text
        if honour_retry_after:
            await asyncio.sleep(float(r.headers.get("retry-after", 1)))


async def load(
    url: str,
    path: str,
    pollers: int,
    seconds: float,
    honour_retry_after: bool,
    pid: int,
    on_start: Callable[[], None] | None = None,
) -> tuple[list[float], float]:
    """(latencies, server CPU seconds) of ``seconds`` of polling. One client (one keep-alive
    connection) per poller, created and connected before the timed window: creating an httpx
    client costs milliseconds of client CPU, which would otherwise stall the other pollers' event
    loop and be counted as server latency; and the server's CPU is counted from the end of those
    first requests (accepting 100 connections is not the cost of a poll). ``on_start`` is called
    there, when the window opens (``bench/poll_profile.py`` starts the API's profiler)."""
    clients = [httpx.AsyncClient(base_url=url, timeout=10) for _ in range(pollers)]
    try:
        for c in clients:
            (await c.get(path)).raise_for_status()
        lat: list[float] = []
        if on_start is not None:
            on_start()
        cpu0 = cpu_seconds(pid)
        until = time.monotonic() + seconds
        await asyncio.gather(*(poll(c, path, until, lat, honour_retry_after) for c in clients))
        return lat, cpu_seconds(pid) - cpu0
    finally:
        for c in clients:
            await c.aclose()


#: What the floor app answers: the size of a queued job's status body (about 2.4 kB).
FLOOR_BODY = b'{"status":"queued","progress":[' + b",".join([b'{"stage":"decode","state":"pending"}'] * 64) + b"]}"


async def floor_app(scope, receive, send) -> None:
    """A bare ASGI app answering every request with :data:`FLOOR_BODY` (``--floor``): what uvicorn
    and the client cost without FastAPI, Redis or the service."""
    if scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            await send({"type": "lifespan.startup.complete"})
        await send({"type": "lifespan.shutdown.complete"})
        return
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(FLOOR_BODY)).encode())]
    await send({"type": "http.response.start", "status": 200, "headers": headers + [(b"retry-after", b"1")]})
    await send({"type": "http.response.body", "body": FLOOR_BODY})


@contextmanager
def floor_process(*uvicorn_args: str) -> Iterator[tuple[str, subprocess.Popen]]:
    port = free_port()
    cmd = [sys.executable, "-m", "uvicorn", "bench.poll_load:floor_app", "--port", str(port), "--log-level", "warning"]
    proc = subprocess.Popen([*cmd, *uvicorn_args], env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_until_up(url, "/", proc, 30)
        yield url, proc
    finally:
        proc.terminate()
        proc.wait(10)


def submit_small_job(url: str, tmp: Path) -> str:
    render_pair(tmp / "pair", 0, SynthConfig(width=96, height=72, n_frames=4))
    files = {
        r: (f"{r}.zip", Path(shutil.make_archive(str(tmp / r), "zip", tmp / "pair" / r)).read_bytes())
        for r in ("reference", "source")
    }
    return httpx.post(url + "/register", files=files, timeout=60).json()["id"]


def measure(url: str, pid: int, path: str, args: argparse.Namespace) -> str:
    times, cpu_s = asyncio.run(load(url, path, args.pollers, args.seconds, args.model == "retry-after", pid))
    lat = np.asarray(times) * 1000
    cpu_ms = cpu_s * 1000 / len(lat)
    return (
        f"{args.model} model: {len(lat)} requests from {args.pollers} pollers in {args.seconds:.0f} s "
        f"({len(lat) / args.seconds:.0f} req/s): p50 {np.percentile(lat, 50):.1f} ms, "
        f"p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms; API CPU {cpu_ms:.2f} ms/request; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--pollers", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument(
        "--model",
        choices=("retry-after", "closed"),
        default="retry-after",
        help="pollers wait Retry-After between polls (default), or poll back to back",
    )
    p.add_argument(
        "--path",
        help="poll this path instead of the job (e.g. /healthz: the cost of the HTTP stack and routing alone)",
    )
    p.add_argument(
        "--floor", action="store_true", help="poll a bare ASGI app instead of the API (uvicorn's cost alone)"
    )
    p.add_argument("--http", default="auto", help="uvicorn --http (auto: httptools when installed, else h11)")
    p.add_argument("--loop", default="auto", help="uvicorn --loop (auto: uvloop when installed, else asyncio)")
    p.add_argument(
        "--log-level",
        default="info",
        help="uvicorn --log-level of the API (info, as `prose serve`: its access log is on, as deployed; "
        "the floor runs at warning)",
    )
    p.add_argument(
        "--access-log",
        choices=("all", "no-polls", "off"),
        help="PROSE_ACCESS_LOG of the API (default: the service's default, no-polls)",
    )
    args = p.parse_args()
    uvicorn_args = ("--http", args.http, "--loop", args.loop)
    if args.floor:  # uvicorn alone: at log level warning, no access log
        with floor_process(*uvicorn_args) as (url, proc):
            print("GET, bare ASGI app (floor):", measure(url, proc.pid, "/", args))
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="prose-poll-"))
    env = {"PROSE_ACCESS_LOG": args.access_log} if args.access_log else {}
    with api_process(tmp, *uvicorn_args, "--log-level", args.log_level, env=env) as (url, api):
        path = args.path or f"/jobs/{submit_small_job(url, tmp)}"
        print(f"GET {args.path or '/jobs/{id}'}:", measure(url, api.pid, path, args))
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
