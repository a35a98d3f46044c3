"""`make deploy-test`: the compose deployment built and run with podman on this machine.

Phases, each timed and printed:
  wheels     a host-side wheelhouse of every pinned dependency (cached, keyed by the lists), so
             the image builds install with `--no-index` and reach no index themselves;
  build      the images on the local Debian base (scripts/podman_setup.sh makes it): cpu (also
             runs Redis), gpu (CPU_SMOKE=1: torch + torchvision that run on the CPU, no git-only
             model packages);
  up         `prose tiny-models` in the gpu image writes tiny random DA3 / SAM 3 checkpoints into
             the test's models volume and prints the options that point at them, which become the
             deployment's (PROSE_DEFAULT_OPTIONS, in a compose override file: where the weights
             are, never which backend); then `podman-compose --profile cpu --profile fake-vlm
             up -d` on a loopback port, one cpu and one vlm worker; every container's health
             check is run and must pass;
  register   `prose submit` of a synthetic RGB-D pair with the VLM listing on (the fake VLM
             answers); RRE < 5 deg and RTE < 0.2 m against the ground truth;
  kill       a second pair; the cpu worker container is SIGKILLed while it runs a stage and
             started again; the job still succeeds, within the same bounds;
  redis      the cpu worker stopped, a third pair queued, the Redis container restarted (AOF on
             its volume), the worker started: the job still completes;
  foundation the cpu profile's gpu-queue worker stopped and the gpu profile's `worker-gpu` (the
             gpu image) started in its place; `prose submit ref.mp4 src.mp4 --preset foundation`
             of two short videos: the job succeeds with every stage run (DA3 geometry and SAM 3
             segmentation on the CPU, listing and correspondence against the fake VLM), and each
             stage ran in the container of the worker its queue names (GET /jobs/{id}: the
             worker of every stage, against the worker names each container's health check prints);
  down       containers, networks and the test's volumes removed; its images too unless KEEP=1.

Before the build, the free space on podman's storage is checked against what the builds take at
their peak (DISK_GB). Too little for the gpu image: the cpu image is built and every phase but
foundation runs, and the last line says that foundation was skipped and why. Too little for the
cpu image: the test fails at once, saying how much it needs and has.

usage: python scripts/deploy_test.py [--keep] [--skip-build]   (run as root, after podman_setup.sh)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from prose.client import Client, wait_until_up
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.eval.synth.video import bundle_to_mp4
from service.redis_embedded import free_port

sys.path.insert(0, str(Path(__file__).resolve().parent))
from deploy_images import IMAGES, SKIPPED, build, images_that_fit, sh, wheelhouse  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "prose-deploy-test"
API_KEY = "deploy-test-key"
MAX_RRE_DEG, MAX_RTE_M = 5.0, 0.2
MODELS_VOLUME = f"{PROJECT}-models"
#: The listing through the fake VLM (it answers a listing with an object list): the vlm queue's
#: worker container really calls the fake-vlm container.
OPTIONS = {"listing": {"backend": "vlm", "frames": 2}}
#: The foundation phase's videos: 8 frames at 160 x 120 (tests/service/test_foundation_e2e.py).
CLIP = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8)
STAGES = ("decode", "geometry", "listing", "segmentation", "fusion", "correspondence", "registration", "finalize")
#: The compose service whose containers serve each queue in the foundation phase.
QUEUE_SERVICE = {"cpu": "worker-cpu", "vlm": "worker-vlm", "gpu": "worker-gpu"}

TIMES: list[tuple[str, float]] = []


@contextmanager
def phase(name: str) -> Iterator[None]:
    start = time.monotonic()
    print(f"== {name}", flush=True)
    try:
        yield
    finally:
        TIMES.append((name, time.monotonic() - start))
        print(f"== {name}: {TIMES[-1][1]:.1f} s", flush=True)


def tiny_models() -> dict:
    """``prose tiny-models`` in the gpu image: tiny random DA3 / SAM 3 checkpoints into the test's
    models volume (at /models/tiny, where worker-gpu mounts it); returns the options it prints."""
    cmd = ["podman", "run", "--rm", "-v", f"{MODELS_VOLUME}:/models", IMAGES["gpu"], "tiny-models", "/models/tiny"]
    options = json.loads(sh(*cmd, quiet=True).stdout)
    print(
        f"tiny models in volume {MODELS_VOLUME}: {options['geometry']['model']['weights']}, "
        f"{options['segmentation']['sam3']['model']}"
    )
    return options


def deployment_options(models: dict | None) -> dict:
    """PROSE_DEFAULT_OPTIONS of the test's deployment: compose.yaml's VLM section (the fake VLM), and
    from ``prose tiny-models``' options where the weights are and on which device, not the backends:
    a client chooses what runs (``--preset foundation``), the deployment which weights it uses.
    ``models`` None (no gpu image): the VLM section only."""
    vlm = {"base_url": "http://fake-vlm:8000/v1", "model": "fake-model", "max_images_per_request": 8}
    if models is None:
        return {"vlm": {**vlm, "disable_thinking": True}}
    geometry = {k: v for k, v in models["geometry"].items() if k != "backend"}
    segmentation = {k: v for k, v in models["segmentation"].items() if k != "backend"}
    return {"vlm": {**vlm, "disable_thinking": True}, "geometry": geometry, "segmentation": segmentation}


class Deployment:
    """The compose project, driven through podman-compose with a generated env file and a compose
    override file (compose.yaml unchanged): the deployment options of every API and worker
    container, and the gpu profile's worker without its GPU reservation (this machine has none)."""

    def __init__(self, tmp: Path, port: int, options: dict):
        self.port = port
        self.url = f"http://127.0.0.1:{port}"
        self.env_file = tmp / "deploy.env"
        values = {
            "PROSE_API_KEYS": hashlib.sha256(API_KEY.encode()).hexdigest(),
            "PROSE_API_PORT": str(port),
            "PROSE_API_BIND": "127.0.0.1",
            "PROSE_REDIS_IMAGE": IMAGES["cpu"],  # it has redis-server; no registry to pull redis from
            "PROSE_CPU_IMAGE": IMAGES["cpu"],
            "PROSE_GPU_IMAGE": IMAGES["gpu"],
            "PROSE_MODELS_VOLUME": MODELS_VOLUME,
            "PROSE_VLM_BASE_URL": "http://fake-vlm:8000/v1",
            "PROSE_VLM_MODEL": "fake-model",
            "PROSE_CPU_WORKERS": "1",
            "PROSE_VLM_WORKERS": "1",
        }
        self.env_file.write_text("".join(f"{k}={v}\n" for k, v in values.items()))
        self.env = {**os.environ, **values}
        self.override = tmp / "compose.deploy-test.yaml"
        env = f"    environment: {{PROSE_DEFAULT_OPTIONS: {json.dumps(json.dumps(options))}}}\n"
        services = ("api", "worker-cpu", "worker-vlm", "worker-gpu-on-cpu", "worker-gpu")
        text = "services:\n" + "".join(f"  {name}:\n{env}" for name in services)
        self.override.write_text(text + "    deploy: !reset {}\n")  # worker-gpu: no GPU to reserve

    def compose(
        self, *args: str, check: bool = True, profiles: tuple[str, ...] = ("cpu", "fake-vlm")
    ) -> subprocess.CompletedProcess:
        cmd = [str(Path(sys.executable).parent / "podman-compose"), "--env-file", str(self.env_file), "-p", PROJECT]
        cmd += ["-f", str(ROOT / "compose.yaml"), "-f", str(self.override)]
        cmd += [arg for name in profiles for arg in ("--profile", name)]
        return sh(*cmd, *args, env=self.env, check=check, quiet=True)

    def container(self, service: str) -> str:
        """The name of the (single) container of ``service``."""
        labels = ["--filter", f"label=io.podman.compose.project={PROJECT}"]
        labels += ["--filter", f"label=com.docker.compose.service={service}"]
        names = sh("podman", "ps", "-a", *labels, "--format", "{{.Names}}", quiet=True).stdout.split()
        if len(names) != 1:
            raise RuntimeError(f"expected one container of {service}, found {names}")
        return names[0]

    def services(self) -> list[str]:
        filt = ["--filter", f"label=io.podman.compose.project={PROJECT}"]
        return sorted(sh("podman", "ps", *filt, "--format", "{{.Names}}", quiet=True).stdout.split())

    def wait_healthy(self, timeout_s: float = 180.0) -> None:
        """Run every container's health check until all pass (podman runs them on a systemd timer,
        which this machine lacks, so they are run here)."""
        deadline = time.monotonic() + timeout_s
        pending = self.services()
        while pending:
            pending = [c for c in pending if sh("podman", "healthcheck", "run", c, check=False, quiet=True).returncode]
            if pending and time.monotonic() > deadline:
                raise RuntimeError(f"health checks still failing after {timeout_s:.0f} s: {pending}")
            time.sleep(2.0 if pending else 0)
        print(f"healthy: {', '.join(self.services())}")

    def logs(self) -> str:
        return "\n".join(
            f"--- {c}\n" + sh("podman", "logs", "--tail", "25", c, check=False, quiet=True).stderr[-4000:]
            for c in self.services()
        )


def make_pair(tmp: Path, seed: int) -> tuple[dict[str, str], np.ndarray]:
    gt = render_pair(tmp / f"pair{seed}", seed, SynthConfig(width=320, height=240, n_frames=12))
    zips = {
        role: shutil.make_archive(str(tmp / f"{role}{seed}"), "zip", tmp / f"pair{seed}" / role)
        for role in ("reference", "source")
    }
    return zips, np.asarray(gt["T_ref_src"])


def check_error(doc: dict, truth: np.ndarray, what: str) -> None:
    err = pair_error(np.asarray(doc["transform"]["matrix"]), truth, doc["valid"], 1.0)
    print(f"{what}: valid={doc['valid']} RRE {err.rre_deg:.3f} deg, RTE {err.rte_m:.4f} m")
    if not (doc["valid"] and err.rre_deg < MAX_RRE_DEG and err.rte_m < MAX_RTE_M):
        raise RuntimeError(f"{what}: registration off: RRE {err.rre_deg:.2f} deg, RTE {err.rte_m:.3f} m")


def register_with_cli(dep: Deployment, tmp: Path) -> None:
    """`prose submit` (the command a user runs) of a synthetic RGB-D pair; checked against its truth,
    and the listing must have run on the vlm queue (the fake VLM container answered)."""
    zips, truth = make_pair(tmp, 0)
    out = tmp / "result0.json"
    cmd = [sys.executable, "-m", "prose.cli", "submit", zips["reference"], zips["source"], "--url", dep.url]
    run = sh(*cmd, "--options", json.dumps(OPTIONS), "-o", str(out), env={**os.environ, "PROSE_API_KEY": API_KEY})
    job_id = run.stderr.split("submitted ", 1)[1].split(";", 1)[0]
    check_error(json.loads(out.read_text()), truth, "prose submit")
    with Client(dep.url, API_KEY) as client:
        progress = client.status(job_id)["progress"]
    listed = [p for p in progress if p["stage"] == "listing" and p["state"] == "done" and not p.get("skipped")]
    if len(listed) != 2:
        raise RuntimeError(f"the listing did not run through the fake VLM for both captures: {progress}")
    print(
        "stages: " + ", ".join(f"{p['role'] or 'pair'}/{p['stage']} {p.get('duration_s') or 0:.2f}s" for p in progress)
    )


def poll_until(client: Client, job_id: str, done: Callable[[dict], bool], timeout_s: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = client.status(job_id)
        if done(body):
            return body
        if body["status"] in ("failed", "canceled"):
            raise RuntimeError(f"job {job_id} {body['status']}: {body.get('error')}")
        time.sleep(0.1)
    raise TimeoutError(f"job {job_id}: condition not met in {timeout_s:.0f} s")


def kill_worker_mid_stage(dep: Deployment, tmp: Path) -> None:
    """SIGKILL the cpu worker's container while it runs a stage, start it again: the job succeeds."""
    zips, truth = make_pair(tmp, 1)
    worker = dep.container("worker-cpu")
    with Client(dep.url, API_KEY) as client:
        job = client.submit(zips["reference"], zips["source"], options=OPTIONS)

        def cpu_stage_running(body: dict) -> bool:
            return any(p["queue"] == "cpu" and p["state"] == "running" for p in body["progress"])

        body = poll_until(client, job["id"], cpu_stage_running)
        running = [f"{p['role'] or 'pair'}/{p['stage']}" for p in body["progress"] if p["state"] == "running"]
        sh("podman", "kill", worker, quiet=True)
        print(f"killed {worker} while running {running}")
        time.sleep(1.0)
        sh("podman", "start", worker, quiet=True)
        client.wait(job["id"], timeout_s=600)
        doc = client.result(job["id"])
        retried = [
            f"{p['role'] or 'pair'}/{p['stage']}" for p in client.status(job["id"])["progress"] if p["attempts"] > 1
        ]
    print(f"job {job['id']} succeeded after the kill; stages run more than once: {retried}")
    check_error(doc, truth, "after the worker kill")


def restart_redis_with_job_queued(dep: Deployment, tmp: Path) -> None:
    """Stop the cpu worker, queue a job, restart Redis (AOF), start the worker: the job completes."""
    zips, truth = make_pair(tmp, 2)
    worker, redis = dep.container("worker-cpu"), dep.container("redis")
    sh("podman", "stop", "-t", "10", worker, quiet=True)
    with Client(dep.url, API_KEY) as client:
        job = client.submit(zips["reference"], zips["source"], options=OPTIONS)
        body = client.status(job["id"])
        print(f"job {job['id']} {body['status']}; restarting {redis}")
        sh("podman", "restart", redis, quiet=True)
        sh("podman", "start", worker, quiet=True)
        client.wait(job["id"], timeout_s=600)
        doc = client.result(job["id"])
    print(f"job {job['id']} completed after the Redis restart")
    check_error(doc, truth, "after the Redis restart")


def worker_names(dep: Deployment, service: str) -> set[str]:
    """The RQ names of the workers in ``service``'s container, as its health check prints them."""
    out = sh("podman", "exec", dep.container(service), "python", "-m", "workers.health", quiet=True).stdout
    return set(out.split(":", 1)[1].split())


def foundation_through_the_gpu_profile(dep: Deployment, tmp: Path) -> None:
    """The gpu profile's worker (the gpu image) in place of the cpu profile's on the gpu queue; two
    short videos with ``--preset foundation``: every stage runs, each in its queue's container."""
    sh("podman", "stop", "-t", "10", dep.container("worker-gpu-on-cpu"), quiet=True)
    dep.compose("up", "-d", "--no-deps", "worker-gpu", profiles=("gpu",))
    dep.wait_healthy()
    render_pair(tmp / "clip", 3, CLIP)
    videos = [str(bundle_to_mp4(tmp / "clip" / role, tmp / f"{role}.mp4")) for role in ("reference", "source")]
    out = tmp / "foundation.json"
    cmd = [sys.executable, "-m", "prose.cli", "submit", *videos, "--preset", "foundation", "--url", dep.url]
    run = sh(*cmd, "-o", str(out), env={**os.environ, "PROSE_API_KEY": API_KEY})
    job_id = run.stderr.split("submitted ", 1)[1].split(";", 1)[0]
    doc = json.loads(out.read_text())
    with Client(dep.url, API_KEY) as client:
        job = client.status(job_id)
    if job["status"] != "succeeded":
        raise RuntimeError(f"foundation job {job_id} {job['status']}: {job.get('error')}")
    progress = job["progress"]
    unrun = [p for p in progress if p["state"] != "done" or p.get("skipped") or p.get("cached")]
    if unrun or {p["stage"] for p in progress} != set(STAGES):
        raise RuntimeError(f"foundation job {job_id}: not every stage ran: {progress}")
    backends = {k: doc["backends"][k] for k in ("geometry", "segmentation", "matcher")}
    if backends != {"geometry": "da3", "segmentation": "sam3", "matcher": "vlm"}:
        raise RuntimeError(f"foundation job {job_id}: backends {backends}")
    names = {queue: worker_names(dep, service) for queue, service in QUEUE_SERVICE.items()}
    wrong = [p for p in progress if p.get("worker") not in names[p["queue"]]]
    if wrong:
        raise RuntimeError(f"stages not run in their queue's container ({names}): {wrong}")
    ran_in = {f"{p['role'] or 'pair'}/{p['stage']}": QUEUE_SERVICE[p["queue"]] for p in progress}
    how = doc.get("reason") or doc.get("registration", {}).get("method")
    print(f"job {job_id} succeeded, valid={doc['valid']} ({how})")
    print("ran in: " + ", ".join(f"{k} {v}" for k, v in ran_in.items()))
    print(
        "stages: " + ", ".join(f"{p['role'] or 'pair'}/{p['stage']} {p.get('duration_s') or 0:.2f}s" for p in progress)
    )


def dangling_images() -> set[str]:
    return set(sh("podman", "images", "-q", "--filter", "dangling=true", check=False, quiet=True).stdout.split())


def teardown(dep: Deployment | None, keep: bool, dangling_before: set[str]) -> None:
    """Containers (killed at once: nothing here tests a graceful stop), networks, the test's
    volumes; unless ``keep``, its images and the stage images its builds left untagged."""
    label = f"label=io.podman.compose.project={PROJECT}"
    containers = sh("podman", "ps", "-aq", "--filter", label, check=False, quiet=True).stdout.split()
    if containers:
        sh("podman", "rm", "-f", "-t", "0", *containers, check=False, quiet=True)
    if dep is not None:
        dep.compose("down", "-t", "0", check=False, profiles=("cpu", "fake-vlm", "gpu"))
    volumes = sh("podman", "volume", "ls", "-q", "--filter", label, check=False, quiet=True).stdout.split()
    for vol in {*volumes, MODELS_VOLUME}:
        sh("podman", "volume", "rm", "-f", vol, check=False, quiet=True)
    if not keep:
        sh("podman", "rmi", "-f", *IMAGES.values(), check=False, quiet=True)
        left = dangling_images() - dangling_before  # e.g. the Dockerfile's requirements stage
        if left:
            sh("podman", "rmi", "-f", *left, check=False, quiet=True)
        print(f"removed {', '.join(IMAGES.values())} and {len(left)} untagged stage image(s) of the build")


def run(args: argparse.Namespace, tmp: Path) -> None:
    dangling_before = dangling_images()
    dep = None
    try:  # a failed build is torn down too: its image and stage images are no use
        images: tuple[str, ...] = tuple(IMAGES)
        if not args.skip_build:
            images = images_that_fit()
            with phase("wheels"):
                wheels = wheelhouse()
            with phase("build"):
                build(wheels, images)
        with phase("up"):
            models = tiny_models() if "gpu" in images else None
            dep = Deployment(tmp, free_port(), deployment_options(models))
            dep.compose("up", "-d")
            wait_until_up(dep.url, "/readyz", timeout_s=180.0, interval_s=1.0)
            dep.wait_healthy()
        with phase("register"):
            register_with_cli(dep, tmp)
        with phase("kill"):
            kill_worker_mid_stage(dep, tmp)
        with phase("redis"):
            restart_redis_with_job_queued(dep, tmp)
        if "gpu" in images:
            with phase("foundation"):
                foundation_through_the_gpu_profile(dep, tmp)
    except BaseException:
        if dep is not None:
            print(dep.logs(), file=sys.stderr)
        raise
    finally:
        with phase("down"):
            teardown(dep, args.keep, dangling_before)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", action="store_true", default=os.environ.get("KEEP") == "1", help="keep the images")
    parser.add_argument("--skip-build", action="store_true", help="use the images of an earlier --keep run")
    args = parser.parse_args()
    if shutil.which("podman") is None:
        print("deploy test: error: podman is not installed (scripts/podman_setup.sh installs it)", file=sys.stderr)
        return 2
    start = time.monotonic()
    tmp = Path(tempfile.mkdtemp(prefix="prose-deploy-test-"))
    try:
        run(args, tmp)
    except Exception as exc:  # noqa: BLE001 - the phase that failed, said once, as the exit status
        print(f"deploy test: FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        print("phase times: " + ", ".join(f"{name} {s:.0f} s" for name, s in TIMES), flush=True)
    skipped = f" (SKIPPED: {'; '.join(SKIPPED)})" if SKIPPED else ""
    print(f"deploy test: passed in {time.monotonic() - start:.0f} s{skipped}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
