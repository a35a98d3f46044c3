"""prose.allocator: freed blocks kept for the next temporary (fewer page faults), the environment's
own allocator settings respected, and the processes that run stages making the setting."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from prose import allocator

glibc = pytest.mark.skipif(
    not (hasattr(os, "confstr") and os.confstr("CS_GNU_LIBC_VERSION")), reason="glibc's mallopt only"
)

#: Temporaries of 3 to 22 MB made and dropped as the stages do; prints what reuse_freed_memory
#: returned (or "-" when not called) and the minor page faults of the loop.
CHURN = """
import resource, sys
import numpy as np
from prose.allocator import reuse_freed_memory
made = reuse_freed_memory() if sys.argv[1] == "on" else "-"
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for i in range(40):
    a = np.ones(1_500_000 + (i % 5) * 300_000)
    b = np.ones(400_000)
    del a
    c = np.ones(2_000_000)
    del b, c
print(made, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def churn(mode: str, **env: str) -> tuple[str, int]:
    clean = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES" and not k.startswith("MALLOC_")}
    out = subprocess.run(
        [sys.executable, "-c", CHURN, mode], env={**clean, **env}, capture_output=True, text=True, check=True
    ).stdout.split()
    return out[0], int(out[1])


@glibc
def test_freed_blocks_are_reused_instead_of_faulted_in_again():
    made, faults_on = churn("on")
    assert made == "True"
    _, faults_off = churn("off")
    # 40 rounds of ~40 MB: glibc's defaults fault most of it in again (~30 000 faults of 4 KiB)
    assert faults_off > 10_000
    assert faults_on * 4 < faults_off


@glibc
@pytest.mark.parametrize(
    "env",
    [{"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1000000"}, {"MALLOC_MMAP_THRESHOLD_": "1000000"}],
)
def test_the_environments_own_settings_win(env):
    made, _ = churn("on", **env)
    assert made == "False"


def test_environment_sets_allocator():
    assert not allocator.environment_sets_allocator({})
    assert not allocator.environment_sets_allocator({"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2"})
    assert allocator.environment_sets_allocator({"GLIBC_TUNABLES": "glibc.cpu.x=1:glibc.malloc.arena_max=2"})
    assert allocator.environment_sets_allocator({"MALLOC_TRIM_THRESHOLD_": "0"})


def test_the_cli_and_the_worker_make_the_setting(monkeypatch):
    import prose.cli
    import workers.worker

    calls: list[str] = []
    monkeypatch.setattr(prose.cli, "reuse_freed_memory", lambda: calls.append("cli"))
    monkeypatch.setattr(workers.worker, "reuse_freed_memory", lambda: calls.append("worker"))
    with pytest.raises(SystemExit):
        prose.cli.main(["--help"])
    assert workers.worker.main(["--queues", "no-such-queue"]) == 2
    assert calls == ["cli", "worker"]
