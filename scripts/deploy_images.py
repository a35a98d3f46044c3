"""The images of `make deploy-test` (scripts/deploy_test.py): the wheelhouse, the disk check and
the podman builds of docker/Dockerfile's `cpu` and `gpu` (CPU_SMOKE=1) targets."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections import deque
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASE_IMAGE = os.environ.get("PROSE_BASE_IMAGE", "localhost/debian-base:bookworm")
IMAGES = {name: f"localhost/prose-{name}:deploy-test" for name in ("cpu", "gpu")}
#: The gpu image's torch + torchvision with CPU_SMOKE=1 (docker/Dockerfile SMOKE_TORCH_SPEC): the
#: pair that imports together on this machine (a CUDA build, which runs on the CPU; pip takes both
#: from this machine's disk). Depth Anything 3 is installed with --no-deps. The package markers
#: the host's Python 3.11.7 would skip but bookworm's 3.11.2 needs (redis: async-timeout).
SMOKE_TORCH = ["torch==2.14.1", "torchvision==0.29.1"]
GPU_SMOKE_EXTRA = ["depth-anything-3==0.1.1"]
BOOKWORM_EXTRA = ["async-timeout>=4.0.3", "setuptools>=77", "wheel"]
#: Disk the builds take on podman's storage at their peak, over the free space before them
#: (`make deploy-test` with the wheelhouse cached, no image of an earlier run, the free space of /
#: sampled every 2 s, 2026-12-18): 7.4 GB while the cpu image builds, 20.8 GB (cpu image included)
#: while the gpu image commits its torch layer, which podman then holds three times (the
#: container's files, the layer's tar blob, the layer). Rounded up; the wheelhouse, when it is
#: not cached yet, adds WHEELS_GB (3.4 GB measured).
DISK_GB = {"cpu": 8.0, "gpu": 22.0}
WHEELS_GB = 3.5

#: Why a part of the test was skipped (the last line says it).
SKIPPED: list[str] = []


def sh(*cmd: str, env: dict | None = None, check: bool = True, quiet: bool = False) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, env=env, text=True, capture_output=True)
    if check and out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {out.returncode}:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    if not quiet and out.stdout.strip():
        print(out.stdout.strip()[-2000:], flush=True)
    return out


def requirement_lines() -> tuple[list[str], list[str]]:
    """(runtime + bookworm lines, gpu-smoke lines), from pyproject.toml through docker/requirements.py."""

    def group(name: str, without: str = "") -> list[str]:
        cmd = [sys.executable, str(ROOT / "docker/requirements.py"), name, "--without", without]
        return sh(*cmd, quiet=True).stdout.splitlines()

    runtime = [*group("runtime"), *BOOKWORM_EXTRA]
    gpu = [*group("gpu", "torch,torchvision"), *group("da3"), *SMOKE_TORCH]
    return runtime, gpu


def wheelhouse_path() -> Path:
    """The wheelhouse of the current requirement lists (``wheels-<hash of the lists>``)."""
    runtime, gpu = requirement_lines()
    key = hashlib.sha256(json.dumps([runtime, gpu, GPU_SMOKE_EXTRA]).encode()).hexdigest()[:12]
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "prose-deploy" / f"wheels-{key}"


def wheelhouse() -> Path:
    """Download (once per requirement set) every wheel the two images install; wheelhouses of
    earlier lists are removed."""
    cache = wheelhouse_path()
    for old in cache.parent.glob("wheels-*"):
        if old != cache:
            shutil.rmtree(old, ignore_errors=True)
            print(f"removed the wheelhouse of earlier lists {old}")
    if (cache / ".complete").exists():
        print(f"wheelhouse {cache} (cached)")
        return cache
    runtime, gpu = requirement_lines()
    cache.mkdir(parents=True, exist_ok=True)
    pip = [sys.executable, "-m", "pip", "download", "-q", "-d", str(cache)]
    sh(*pip, *runtime, *gpu)
    sh(*pip, "--no-deps", "depth-anything-3==0.1.1")
    (cache / ".complete").touch()
    print(f"wheelhouse {cache}: {sum(1 for _ in cache.glob('*.whl'))} wheels")
    return cache


def timed_build(*cmd: str) -> list[tuple[str, float]]:
    """Run ``podman build``; returns each step (its instruction, shortened) with its seconds."""
    proc = subprocess.Popen(cmd, text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout is not None
    tail: deque[str] = deque(maxlen=40)
    starts: list[tuple[str, float]] = []
    for line in proc.stdout:
        tail.append(line)
        step = re.match(r"(?:\[\d+/\d+\] )?STEP \d+/\d+: (.*)", line)
        if step:
            starts.append((step.group(1)[:48], time.monotonic()))
    end = time.monotonic()
    if proc.wait() != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{''.join(tail)}")
    ends = [t for _, t in starts[1:]] + [end]
    return [(what, stop - begin) for (what, begin), stop in zip(starts, ends, strict=True)]


def free_gb(path: Path) -> float:
    """Free space of the filesystem of ``path`` (or of its nearest existing parent), in GB."""
    while not path.exists():
        path = path.parent
    return shutil.disk_usage(path).free / 1e9


def images_that_fit() -> tuple[str, ...]:
    """The images whose builds fit the free disk (DISK_GB; WHEELS_GB more while the wheelhouse is
    not cached): ("cpu", "gpu"), or ("cpu",) with the reason recorded in SKIPPED. Raises when not
    even the cpu image fits. The need is checked on podman's storage and on its blob folder
    (TMPDIR, else /var/tmp), which are one filesystem on a default install."""
    graph = sh("podman", "info", "--format", "{{.Store.GraphRoot}}", quiet=True).stdout.strip()
    places = {Path(graph), Path(os.environ.get("TMPDIR", "/var/tmp"))}
    wheels = 0.0 if (wheelhouse_path() / ".complete").exists() else WHEELS_GB
    free = min(free_gb(place) for place in places)
    where = " and ".join(sorted(str(p) for p in places))
    if free < DISK_GB["cpu"] + wheels:
        raise RuntimeError(
            f"{free:.1f} GB free on {where}; the cpu image's build needs {DISK_GB['cpu'] + wheels:.1f} GB "
            f"({DISK_GB['gpu'] + wheels:.1f} GB with the gpu image): free disk space and run it again"
        )
    if free < DISK_GB["gpu"] + wheels:
        SKIPPED.append(
            f"foundation (the gpu image's build needs {DISK_GB['gpu'] + wheels:.1f} GB free on {where}, "
            f"which has {free:.1f} GB)"
        )
        print(f"SKIPPING the gpu image and the foundation phase: {SKIPPED[-1]}", flush=True)
        return ("cpu",)
    print(f"disk: {free:.1f} GB free on {where}, the builds need {DISK_GB['gpu'] + wheels:.1f} GB")
    return ("cpu", "gpu")


def build(wheels: Path, images: tuple[str, ...]) -> None:
    common = ["podman", "build", "--network", "host", "--build-arg", f"BASE_IMAGE={BASE_IMAGE}"]
    pip = ["--build-arg", "PIP_OPTS=--no-index --find-links /wheels", "-v", f"{wheels}:/wheels:ro"]
    targets = {
        "cpu": ["-f", "docker/Dockerfile", "--target", "cpu", *pip],
        "gpu": [
            *("-f", "docker/Dockerfile", "--target", "gpu", "--build-arg", "CPU_SMOKE=1"),
            *("--build-arg", f"SMOKE_TORCH_SPEC={' '.join(SMOKE_TORCH)}", *pip),
        ],
    }
    for name in images:  # one at a time: the machine has two cores
        args = targets[name]
        start = time.monotonic()
        steps = timed_build(*common, *args, "-t", IMAGES[name], str(ROOT))
        size = sh("podman", "image", "inspect", "--format", "{{.Size}}", IMAGES[name], quiet=True).stdout.strip()
        print(f"built {IMAGES[name]} in {time.monotonic() - start:.0f} s ({int(size) / 1e9:.2f} GB)", flush=True)
        slow = ", ".join(f"{what} {s:.0f} s" for what, s in steps if s >= 5) or "none (cached)"
        print(f"  its steps over 5 s (each with its layer's commit): {slow}", flush=True)
    if "gpu" not in images:
        return
    sh("podman", "run", "--rm", IMAGES["gpu"], "--help", quiet=True)
    probe = "import torch, torchvision, transformers, depth_anything_3.cfg, workers.pool; print(torch.__version__)"
    out = sh("podman", "run", "--rm", "--entrypoint", "python", IMAGES["gpu"], "-c", probe, quiet=True)
    print(f"gpu image (cpu-smoke) imports torch {out.stdout.strip()}, torchvision, transformers, depth_anything_3")
