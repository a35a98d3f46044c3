"""The installed package (as the images install it: ``pip install .``, not editable) carries every
file the code reads beside its modules."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("prose", "jobs", "service", "workers")
#: Files beside the modules that the code does not read.
NOT_READ = {"service/README.md", "workers/README.md"}


@pytest.mark.slow
def test_the_wheel_holds_every_data_file_of_the_packages(tmp_path):
    data = {
        str(f.relative_to(ROOT))
        for pkg in PACKAGES
        for f in (ROOT / pkg).rglob("*")
        if f.is_file() and f.suffix not in (".py", ".pyc") and "__pycache__" not in f.parts
    } - NOT_READ
    assert "prose/io/templates/report.html.j2" in data
    # What docker/Dockerfile copies, into a clean tree (a build in this one leaves an egg-info whose
    # file list a later build would take over).
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(tmp_path), "."]
    subprocess.run(cmd, cwd=src, check=True, capture_output=True)
    (wheel,) = tmp_path.glob("prose-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert data <= names, sorted(data - names)
