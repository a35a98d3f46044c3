"""Where the API's CPU goes on the poll path: the load of ``bench/poll_load.py``, API under cProfile.

    python bench/poll_profile.py [--pollers 100] [--seconds 10] [--top 30] [-o api.prof]

The API runs as in ``poll_load.py`` (one uvicorn process on an embedded Redis, one queued job).
The profiler inside it starts on SIGUSR1, once the pollers' first requests are answered, and is
written to ``-o`` on SIGUSR2 at the end of the window. Its clock is the thread's CPU time
(``time.thread_time``): on a busy machine, wall time would charge a socket write for the other
processes it wakes. The profiler costs CPU itself, most in functions with many small calls, so
read the shares of the printed table, not its milliseconds.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import os
import pstats
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import FrameType

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.api_process import bench_env  # noqa: E402
from bench.poll_load import load, submit_small_job  # noqa: E402
from prose.client import wait_until_up  # noqa: E402
from service.redis_embedded import EmbeddedRedis, free_port  # noqa: E402


def serve_profiled(port: int, out: str) -> None:
    """The child: the API on ``port``, profiled between SIGUSR1 and SIGUSR2 (written to ``out``)."""
    import uvicorn

    profile = cProfile.Profile(time.thread_time)

    def start(signum: int, frame: FrameType | None) -> None:
        profile.enable()

    def stop(signum: int, frame: FrameType | None) -> None:
        profile.disable()
        profile.dump_stats(out)

    signal.signal(signal.SIGUSR1, start)
    signal.signal(signal.SIGUSR2, stop)
    uvicorn.run("service.app:create_app", factory=True, port=port, log_level="warning")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--pollers", type=int, default=100)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--top", type=int, default=30, help="rows of the table (by own CPU time)")
    p.add_argument("-o", "--output", type=Path, help="keep the profile (pstats file) here")
    p.add_argument("--child", nargs=2, metavar=("PORT", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        serve_profiled(int(args.child[0]), args.child[1])
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="prose-poll-profile-"))
    out = args.output or tmp / "api.prof"
    with EmbeddedRedis(tmp / "redis") as redis_url:
        port = free_port()
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(port), str(out)]
        api = subprocess.Popen(cmd, env=bench_env(tmp, redis_url), cwd=ROOT)
        url = f"http://127.0.0.1:{port}"
        try:
            wait_until_up(url, "/healthz", api, 30)
            path = f"/jobs/{submit_small_job(url, tmp)}"
            start = lambda: os.kill(api.pid, signal.SIGUSR1)  # noqa: E731
            lat, cpu_s = asyncio.run(load(url, path, args.pollers, args.seconds, True, api.pid, on_start=start))
            os.kill(api.pid, signal.SIGUSR2)
            deadline = time.monotonic() + 10
            while not out.exists() and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            api.terminate()
            api.wait(10)
    print(f"{len(lat)} polls, API CPU {cpu_s * 1000 / len(lat):.2f} ms/request with the profiler on")
    pstats.Stats(str(out)).sort_stats("tottime").print_stats(args.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
