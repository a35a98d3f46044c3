"""Memory of a large upload: `POST /register` streams file parts to disk, so the API's RSS must not
grow with the upload size (issue 5 target: a 1 GB capture with < 100 MB RSS growth).

    python bench/upload_memory.py [--mb 1024]

Starts an embedded redis-server and the API (uvicorn, one process, no workers), warms it with one
small request, then streams a generated multipart body (a ``reference`` part of ``--mb`` MiB, a
small ``source`` part) from a chunked generator, so the client never holds the body either.
A thread samples the API's VmRSS (/proc/<pid>/status) every 10 ms during the upload and prints
the peak growth over the warmed baseline. The payload is not a capture: once stored and hashed,
the service answers 422 and deletes it, which is after the streaming this measures.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.api_process import api_process  # noqa: E402

MIB = 1 << 20
BOUNDARY = "prose-upload-bench-boundary"


def rss_bytes(pid: int) -> int:
    """Resident set size of ``pid`` (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no VmRSS line in /proc/{pid}/status")


def _part_head(name: str, filename: str) -> bytes:
    return (
        f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
        "Content-Type: application/zip\r\n\r\n"
    ).encode()


def multipart_body(size: int, chunk: int = MIB) -> tuple[Iterator[bytes], int]:
    """A generator of a ``reference`` part of ``size`` bytes and a 1 KiB ``source`` part, and its
    total length (sent as Content-Length, like a client uploading a file)."""
    block = os.urandom(chunk)
    parts = [(_part_head("reference", "reference.zip"), size), (_part_head("source", "source.zip"), 1024)]
    tail = f"--{BOUNDARY}--\r\n".encode()
    total = sum(len(h) + n + 2 for h, n in parts) + len(tail)

    def gen() -> Iterator[bytes]:
        for head, n in parts:
            yield head
            left = n
            while left > 0:
                yield block[: min(chunk, left)]
                left -= chunk
            yield b"\r\n"
        yield tail

    return gen(), total


def measure_upload(url: str, pid: int, size: int, headers: dict | None = None) -> dict:
    """Stream a ``size``-byte upload to ``url``/register while sampling the RSS of ``pid``.

    Returns {baseline, peak, growth (bytes), seconds, status (HTTP code of the answer)}.
    """
    baseline = rss_bytes(pid)
    peak = [baseline]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            try:
                peak[0] = max(peak[0], rss_bytes(pid))
            except (FileNotFoundError, ProcessLookupError):
                return
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    body, total = multipart_body(size)
    hdrs = {
        "content-type": f"multipart/form-data; boundary={BOUNDARY}",
        "content-length": str(total),
        **(headers or {}),
    }
    start = time.perf_counter()
    sampler.start()
    try:
        r = httpx.post(url + "/register", content=body, headers=hdrs, timeout=600)
    finally:
        done.set()
        sampler.join()
    return {
        "baseline": baseline,
        "peak": peak[0],
        "growth": peak[0] - baseline,
        "seconds": time.perf_counter() - start,
        "status": r.status_code,
        "detail": r.text,
    }


def warm(url: str) -> None:
    """One small upload first, so imports and first-request allocations are in the baseline."""
    body, total = multipart_body(64 * 1024)
    httpx.post(
        url + "/register",
        content=b"".join(body),
        timeout=60,
        headers={"content-type": f"multipart/form-data; boundary={BOUNDARY}", "content-length": str(total)},
    )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--mb", type=int, default=1024, help="size of the uploaded file part, MiB")
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="prose-upload-"))
    try:
        with api_process(tmp, timeout_s=30) as (url, api):
            warm(url)
            m = measure_upload(url, api.pid, args.mb * MIB)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"uploaded {args.mb} MiB in {m['seconds']:.1f} s ({args.mb / m['seconds']:.0f} MiB/s), answer {m['status']}; "
        f"API RSS {m['baseline'] / MIB:.0f} MiB -> peak {m['peak'] / MIB:.0f} MiB: growth {m['growth'] / MIB:.1f} MiB "
        f"(target < 100 MiB); {m['detail'][:160]}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
