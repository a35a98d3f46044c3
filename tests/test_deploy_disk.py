"""The deploy test's disk check (scripts/deploy_images.py, `images_that_fit`): which images it builds
for the free space on podman's storage, and what it says when the space is short. The builds
themselves run in `make deploy-test`."""

import importlib.util
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "deploy_images.py"
spec = importlib.util.spec_from_file_location("deploy_images", SCRIPT)
deploy = importlib.util.module_from_spec(spec)
spec.loader.exec_module(deploy)


@pytest.fixture
def disk(monkeypatch, tmp_path):
    """podman's storage at tmp_path/storage; the free space reported there is set by each test."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.setattr(deploy, "SKIPPED", [])
    monkeypatch.setattr(deploy, "requirement_lines", lambda: (["numpy"], ["torch"]))

    def sh(*cmd, **_):
        assert cmd[:2] == ("podman", "info"), cmd
        return subprocess.CompletedProcess(cmd, 0, stdout=f"{tmp_path / 'storage'}\n", stderr="")

    monkeypatch.setattr(deploy, "sh", sh)
    free = {"gb": 0.0}
    monkeypatch.setattr(deploy, "free_gb", lambda path: free["gb"])
    return free


def test_both_images_when_the_gpu_build_fits(disk):
    disk["gb"] = deploy.DISK_GB["gpu"] + deploy.WHEELS_GB
    assert deploy.images_that_fit() == ("cpu", "gpu")
    assert deploy.SKIPPED == []


def test_only_the_cpu_image_and_the_foundation_phase_named_skipped_when_the_gpu_build_does_not_fit(disk):
    disk["gb"] = deploy.DISK_GB["gpu"] + deploy.WHEELS_GB - 0.1
    assert deploy.images_that_fit() == ("cpu",)
    (why,) = deploy.SKIPPED
    assert why.startswith("foundation (the gpu image's build needs 25.5 GB free on ")
    assert why.endswith("which has 25.4 GB)")


def test_a_cached_wheelhouse_needs_no_room_of_its_own(disk):
    house = deploy.wheelhouse_path()
    house.mkdir(parents=True)
    (house / ".complete").touch()
    disk["gb"] = deploy.DISK_GB["gpu"]
    assert deploy.images_that_fit() == ("cpu", "gpu")


def test_too_little_for_the_cpu_image_fails_saying_what_it_needs_and_has(disk):
    disk["gb"] = 3.0
    with pytest.raises(RuntimeError, match=r"^3\.0 GB free on .*; the cpu image's build needs 11\.5 GB \(25\.5 GB"):
        deploy.images_that_fit()


def test_free_space_of_a_path_not_made_yet_is_its_parents(tmp_path):
    assert deploy.free_gb(tmp_path / "not" / "yet") == pytest.approx(deploy.free_gb(tmp_path), abs=0.5)
