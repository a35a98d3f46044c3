"""Leftovers of dead processes in the local store (:class:`jobs.store.LocalStore`): temporary
folders of dead pids, staging folders of interrupted stages, artifacts removed whole."""

from __future__ import annotations

import os
import socket
import subprocess
import time

from jobs.store import LocalStore


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_clean_tmp_removes_only_the_folders_of_dead_processes(tmp_path):
    store = LocalStore(tmp_path)
    host = socket.gethostname()
    mine = store.process_tmp(create=True)
    dead = tmp_path / "tmp" / f"{host}-{dead_pid()}"
    (dead / "prose-capture-abc").mkdir(parents=True)
    other_host = tmp_path / "tmp" / f"another-host-{dead_pid()}"  # its pids are not ours to judge
    other_host.mkdir()
    assert mine == tmp_path / "tmp" / f"{host}-{os.getpid()}"
    assert store.clean_tmp() == [dead]
    assert mine.is_dir() and other_host.is_dir() and not dead.exists()


def staging(store: LocalStore, stage: str, name: str, age_s: float = 0.0):
    path = store.artifacts.root / stage / name
    path.mkdir(parents=True)
    (path / "part").write_bytes(b"half written")
    then = time.time() - age_s
    os.utime(path, (then, then))
    return path


def test_remove_staging_at_startup_removes_every_interrupted_stage(tmp_path):
    store = LocalStore(tmp_path)
    with store.publish_stage("decode", "done") as out:
        (out / "capture.npz").write_bytes(b"x")
    left = [staging(store, "decode", ".k1.aa.tmp"), staging(store, "geometry", ".k2.bb.deleting")]
    assert sorted(store.remove_staging()) == sorted(left)
    assert [p.name for p in (tmp_path / "artifacts" / "decode").iterdir()] == ["done"]


def test_remove_staging_while_running_keeps_stages_within_their_timeout(tmp_path):
    store = LocalStore(tmp_path)
    fresh = staging(store, "geometry", ".k1.aa.tmp", age_s=10)
    stale = staging(store, "geometry", ".k2.bb.tmp", age_s=100)
    assert store.remove_staging(lambda stage: {"geometry": 60.0}[stage]) == [stale]
    assert fresh.is_dir()


def test_remove_stage_removes_the_artifact_whole(tmp_path):
    store = LocalStore(tmp_path)
    with store.publish_stage("decode", "k") as out:
        (out / "capture.npz").write_bytes(b"x")
    assert store.has_stage("decode", "k")
    assert store.remove_stage("decode", "k") is True
    assert not store.has_stage("decode", "k") and list((tmp_path / "artifacts" / "decode").iterdir()) == []
    assert store.remove_stage("decode", "k") is False
