"""`make demo` (also `make service-demo`): the whole service from one command, exercised over HTTP.

Starts `prose serve` (embedded redis-server + a local worker + the API) on a free loopback port
with a temporary store, renders a synthetic pair, submits it with prose.client, polls, prints
the transform and its error against the ground truth, and stops the service (and with it the
redis-server and worker it started). The service's own log goes to a file, printed on failure.
The in-process equivalent without the service is `prose demo`.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from prose.client import Client, ServiceError, ServiceUnavailable, wait_until_up
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from service.redis_embedded import free_port

ROOT = Path(__file__).resolve().parents[1]


def stop(proc: subprocess.Popen, grace_s: float = 30.0) -> None:
    """SIGTERM `prose serve` (it stops its worker and redis-server itself); SIGKILL after the grace."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        print(f"prose serve did not stop within {grace_s:.0f} s: killing it", file=sys.stderr)
        proc.kill()
        proc.wait()


def main() -> int:
    if shutil.which("redis-server") is None:
        print(
            "service demo: error: redis-server is not installed; install it with `sudo apt-get install "
            "redis-server` (scripts/sysdeps.sh does it when run as root), or run the in-process demo "
            "without the service: `prose demo`",
            file=sys.stderr,
        )
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="prose-service-demo-"))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "PROSE_STORE_DIR": str(tmp / "store"),
        "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    }
    env.pop("PROSE_REDIS_URL", None)
    log_path = tmp / "serve.log"
    log = open(log_path, "wb")
    print(f"starting prose serve on {url} (embedded redis-server + local worker; log {log_path})")
    serve = subprocess.Popen(
        [sys.executable, "-m", "prose.cli", "serve", "--port", str(port)],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        gt = render_pair(tmp / "pair", 0, SynthConfig(width=320, height=240, n_frames=12))
        zips = {r: shutil.make_archive(str(tmp / r), "zip", tmp / "pair" / r) for r in ("reference", "source")}
        try:
            wait_until_up(url, "/readyz", serve, timeout_s=120.0, interval_s=0.5)
        except ServiceUnavailable as exc:
            log.flush()
            tail = log_path.read_text(errors="replace").splitlines()[-20:]
            print(f"service demo: error: {exc}; the last lines of its log:\n" + "\n".join(tail), file=sys.stderr)
            return 1
        return submit_and_report(url, zips, gt)
    finally:
        stop(serve)
        log.close()
        shutil.rmtree(tmp, ignore_errors=True)


def submit_and_report(url: str, zips: dict[str, str], gt: dict) -> int:
    """Submit the pair over HTTP, wait, and print the transform, its error and the stage times."""
    with Client(url) as client:
        job = client.submit(zips["reference"], zips["source"])
        print(f"submitted {job['id']} (POST /register); polling GET /jobs/{job['id']}")
        try:
            status = client.wait(job["id"], timeout_s=600)
        except ServiceError as exc:
            print(f"job failed: {exc}")
            return 1
        doc = client.result(job["id"])
    err = pair_error(np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"], 1.0)
    print(np.array2string(np.asarray(doc["transform"]["matrix"]), precision=4, suppress_small=True))
    print(f"valid={doc['valid']} RRE {err.rre_deg:.3f} deg  RTE {err.rte_m * 100:.2f} cm")
    print(
        "stages: "
        + ", ".join(
            f"{p['role'] or 'pair'}/{p['stage']} {p.get('duration_s') or 0:.2f}s"
            for p in status["progress"]
            if not p.get("skipped")
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
