"""Fixtures shared by the test modules: a capture bundle on disk, a watched temp folder, and one
rendered synthetic pair registered by ``prose register`` (its result, artifacts and report)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest

from prose import cli
from tests.capture_bundles import write_bundle


@pytest.fixture
def system_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """Route tempfile to a watched folder; it must be empty after every test (cleanup, no leaks).
    The capture tests use it on every test (``pytestmark``)."""
    folder = tmp_path / "system-tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    yield folder
    assert list(folder.iterdir()) == []


@pytest.fixture
def bundle(tmp_path: Path) -> Path:
    root = tmp_path / "room"
    write_bundle(root)
    return root


@pytest.fixture(scope="session")
def pair(tmp_path_factory) -> Path:
    """Synthetic pair seed 7 (default SynthConfig): reference/, source/, gt.json."""
    out = tmp_path_factory.mktemp("pair")
    assert cli.main(["synth", str(out), "--seed", "7"]) == 0
    return out


@pytest.fixture(scope="session")
def registered(pair: Path) -> dict:
    """``prose register`` of :func:`pair` with ``--artifacts pair/artifacts --report
    pair/report.html``: the result document."""
    result = pair / "result.json"
    argv = ["register", str(pair / "reference"), str(pair / "source"), "-o", str(result)]
    argv += ["--artifacts", str(pair / "artifacts"), "--report", str(pair / "report.html"), "--quiet"]
    assert cli.main(argv) == 0
    return json.loads(result.read_text())
