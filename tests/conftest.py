"""Fixtures shared by the test modules: a capture bundle on disk and a watched temp folder."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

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
