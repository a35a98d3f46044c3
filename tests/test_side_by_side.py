"""The two captures parsed side by side (prose/fork.py, prose.runner.side_by_side): the reference's
stages in a forked child, the source's in the process. The same result as one after the other,
every stage heard once, the child's errors raised as themselves, no child left behind; when it
is used; and what it changes around it (decode threads, uncompressed hand-over)."""

from __future__ import annotations

import os
import shutil
import signal
import zipfile
from pathlib import Path

import numpy as np
import pytest

from prose import blas, fork, runner
from prose.chain import steps
from prose.config import PipelineConfig
from prose.config.pipeline import build_config
from prose.eval.synth import SynthConfig, render_pair
from prose.fork import ChildFailed
from prose.io import artifacts
from prose.io.capture import CaptureError, CaptureInfo

SMALL = SynthConfig(width=160, height=120, n_frames=8, overlap=0.8)


@pytest.fixture(scope="module")
def small_pair(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("side-by-side")
    render_pair(out, 3, SMALL)
    return out


@pytest.fixture(autouse=True)
def forked(monkeypatch) -> list[int]:
    """The pid of every child the runner forks (other tests' servers may be children too)."""
    pids: list[int] = []
    real = fork.ForkedSteps.start

    def start(self):
        real(self)
        pids.append(self.pid)

    monkeypatch.setattr(fork.ForkedSteps, "start", start)
    return pids


def reaped(pids: list[int]) -> bool:
    """Every one of ``pids`` has ended and been waited for (none left running or a zombie)."""
    for pid in pids:
        try:
            os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            continue
        return False
    return bool(pids)


class Hooks:
    def __init__(self):
        self.started_steps: list = []
        self.finished_steps: list = []
        self.cached: list = []

    def started(self, stage, role):
        self.started_steps.append((stage, role))

    def finished(self, stage, role, seconds, state, cached, info):
        assert seconds is not None and seconds >= 0
        self.finished_steps.append((stage, role, state))
        if cached:
            self.cached.append((stage, role))


def test_side_by_side_gives_the_bits_of_one_after_the_other(small_pair, forked):
    conf = build_config(None)
    one = runner.register_pair(conf, small_pair / "reference", small_pair / "source", parallel=False)
    hooks = Hooks()
    two = runner.register_pair(conf, small_pair / "reference", small_pair / "source", hooks=hooks, parallel=True)
    assert reaped(forked)
    assert two.document["transform"] == one.document["transform"]
    assert two.document["scene_graphs"] == one.document["scene_graphs"]
    assert two.document["correspondences"] == one.document["correspondences"]
    np.testing.assert_array_equal(two.reference.geometry.down_points, one.reference.geometry.down_points)
    np.testing.assert_array_equal(two.reference.fusion.graph.points, one.reference.fusion.graph.points)
    np.testing.assert_array_equal(two.reference.capture.images[:], one.reference.capture.images[:])
    plan = [(stage.name, role) for stage, role in steps(conf, "registration")]
    assert sorted(hooks.started_steps, key=str) == sorted(plan, key=str)
    assert sorted(hooks.finished_steps, key=str) == sorted(((s, r, "done") for s, r in plan), key=str)
    for role in ("reference", "source"):  # the child's steps are timed too, in seconds and CPU seconds
        assert set(two.timings[role]) == set(one.timings[role]) == set(two.cpu_timings[role])
        assert all(v > 0 for v in two.cpu_timings[role].values())
    assert two.cpu_timings["total"] > sum(two.cpu_timings["source"].values()) + sum(
        two.cpu_timings["reference"].values()
    )


def test_side_by_side_with_an_artifact_folder_keeps_every_output_there(small_pair, tmp_path):
    conf = build_config(None)
    folder = tmp_path / "artifacts"
    runner.register_pair(conf, small_pair / "reference", small_pair / "source", artifacts=folder, parallel=True)
    assert len(list((folder / "segmentation").iterdir())) == 2  # both captures', the child's compressed as ever
    hooks = Hooks()
    runner.register_pair(conf, small_pair / "reference", small_pair / "source", artifacts=folder, hooks=hooks)
    capture_steps = {(s.name, r) for s, r in steps(conf, "registration") if r is not None}
    assert capture_steps <= set(hooks.cached)  # the second run read every capture stage back


def _break_first_image(capture: Path) -> None:
    first = sorted((capture / "images").iterdir())[0]
    data = first.read_bytes()
    first.write_bytes(data[: len(data) // 2])  # a truncated JPEG: its header probes, its pixels do not decode


@pytest.mark.parametrize("role", ["reference", "source"])
def test_a_capture_that_fails_to_decode_raises_the_same_error_either_way(small_pair, tmp_path, role, forked):
    broken = tmp_path / "pair"
    shutil.copytree(small_pair, broken)
    _break_first_image(broken / role)
    conf = build_config(None)
    with pytest.raises(CaptureError) as one:
        runner.register_pair(conf, broken / "reference", broken / "source", parallel=False)
    with pytest.raises(CaptureError) as two:  # the reference's in the child, the source's here
        runner.register_pair(conf, broken / "reference", broken / "source", parallel=True)
    assert str(two.value) == str(one.value)
    assert role in str(two.value) or "images" in str(two.value)
    assert reaped(forked)


def test_a_child_that_dies_without_a_word_is_reported(small_pair, monkeypatch, forked):
    parent = os.getpid()
    real = runner.LocalRun.run

    def dies_in_the_child(self, stage, role, kind="registration"):
        if os.getpid() != parent and stage.name == "geometry":
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, stage, role, kind)

    monkeypatch.setattr(runner.LocalRun, "run", dies_in_the_child)
    with pytest.raises(ChildFailed, match=r"^the process parsing a capture was killed by SIGKILL and said nothing"):
        runner.register_pair(build_config(None), small_pair / "reference", small_pair / "source", parallel=True)
    assert reaped(forked)


def _infos(frames: int | None, depth: bool = True) -> dict[str, CaptureInfo]:
    kind = "bundle" if frames is not None else "video"
    return {r: CaptureInfo(f"/{r}", kind, depth, frames) for r in ("reference", "source")}


def test_when_the_captures_are_parsed_side_by_side():
    conf = PipelineConfig()
    assert runner.side_by_side(conf, _infos(30), cores=2)
    assert runner.side_by_side(conf, _infos(runner.SIDE_BY_SIDE_MAX_FRAMES), cores=2)
    assert not runner.side_by_side(conf, _infos(runner.SIDE_BY_SIDE_MAX_FRAMES + 1), cores=2)  # memory bound
    assert not runner.side_by_side(conf, _infos(30), cores=1)
    assert not runner.side_by_side(conf, _infos(None), cores=2)  # a video: its length is not known yet
    sam3 = build_config({"segmentation": {"backend": "sam3"}, "listing": {"backend": "vlm"}})
    assert not runner.side_by_side(sam3, _infos(30), cores=2)  # a model: two processes would load it


def test_omp_num_threads_one_keeps_the_captures_in_one_process(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert not runner.side_by_side(PipelineConfig(), _infos(30))
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert runner.side_by_side(PipelineConfig(), _infos(30))


def test_shared_cores_halve_the_decode_threads(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert blas.cpu_threads() == 4
    with blas.share_cores(2):
        assert blas.cpu_threads() == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    with blas.share_cores(2):
        assert blas.cpu_threads() == 1
    assert blas.cpu_threads() == 1


def test_uncompressed_hand_over_writes_stored_members(tmp_path, monkeypatch):
    data = np.zeros((50, 50), np.int16)
    artifacts.write_npz(tmp_path / "a.npz", compress=True, x=data)
    monkeypatch.setattr(artifacts, "COMPRESS", False)
    artifacts.write_npz(tmp_path / "b.npz", compress=True, x=data)
    with zipfile.ZipFile(tmp_path / "a.npz") as a, zipfile.ZipFile(tmp_path / "b.npz") as b:
        assert a.infolist()[0].compress_type == zipfile.ZIP_DEFLATED
        assert b.infolist()[0].compress_type == zipfile.ZIP_STORED
    np.testing.assert_array_equal(artifacts.read_npz(tmp_path / "b.npz")["x"], data)


def test_an_interrupt_on_this_side_ends_the_child(small_pair, monkeypatch, forked):
    parent = os.getpid()
    real = runner.LocalRun.run

    def interrupted_here(self, stage, role, kind="registration"):
        if os.getpid() == parent and stage.name == "geometry" and role == "source":
            raise KeyboardInterrupt
        return real(self, stage, role, kind)

    monkeypatch.setattr(runner.LocalRun, "run", interrupted_here)
    with pytest.raises(KeyboardInterrupt):
        runner.register_pair(build_config(None), small_pair / "reference", small_pair / "source", parallel=True)
    assert reaped(forked)


def test_the_child_writes_nothing_to_stdout(small_pair, monkeypatch, capfd):
    """stdout may carry the result document (`prose register -o -`)."""
    parent = os.getpid()
    real = runner.LocalRun.run

    def chatty(self, stage, role, kind="registration"):
        if os.getpid() != parent:
            print(f"child noise {stage.name}", flush=True)
        return real(self, stage, role, kind)

    monkeypatch.setattr(runner.LocalRun, "run", chatty)
    runner.register_pair(build_config(None), small_pair / "reference", small_pair / "source", parallel=True)
    assert "child noise" not in capfd.readouterr().out
