"""``prose.io.capture`` refusals of archives: hostile entries, sizes declared and real, corrupt
archives, and the temporary extraction always removed."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path
from typing import Any

import pytest

from prose.config import CaptureConfig
from prose.io.capture import copy_capped, load_capture, probe_capture
from tests.capture_bundles import fails, write_bundle, zip_dir

pytestmark = pytest.mark.usefixtures("system_tmp")  # tempfile is left empty after every test


# --------------------------------------------------------------------------- refusals: archives


def evil_zip(path: Path, entry: zipfile.ZipInfo | str, data: bytes = b"owned") -> Path:
    """An otherwise valid bundle archive plus one hostile entry, written last."""
    src = path.parent / "evil-src"
    write_bundle(src)
    zip_dir(src, path)
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr(entry, data)
    return path


def symlink_entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3  # Unix: the high 16 bits of external_attr are st_mode
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return info


@pytest.mark.parametrize(
    ("entry", "problem"),
    [
        ("../evil.txt", r"entry '\.\./evil\.txt' escapes the archive"),
        ("/tmp/evil.txt", r"entry '/tmp/evil\.txt' escapes the archive"),
        ("images/..\\..\\evil.txt", "escapes the archive"),
        (symlink_entry("images/evil.txt"), "is a symbolic link"),
    ],
    ids=["dotdot", "absolute", "backslash-dotdot", "symlink"],
)
def test_hostile_zip_refused_before_extracting(tmp_path: Path, system_tmp: Path, entry: Any, problem: str) -> None:
    archive = evil_zip(tmp_path / "up" / "evil.zip", entry, b"/etc/passwd")
    for fn in (probe_capture, load_capture):
        with fails("evil.zip", problem + ".*archive refused"):
            fn(archive)
    assert not any(p.name == "evil.txt" for p in tmp_path.rglob("*"))
    assert list(system_tmp.iterdir()) == []  # nothing was extracted, not even the good entries


def test_zip_declared_size_over_limit(bundle: Path, tmp_path: Path) -> None:
    archive = zip_dir(bundle, tmp_path / "big.zip")
    declared = sum(i.file_size for i in zipfile.ZipFile(archive).infolist())
    with fails("big.zip", rf"expands to {declared} bytes, more than capture.max_archive_bytes = 1000"):
        probe_capture(archive, CaptureConfig(max_archive_bytes=1000))


def test_zip_too_many_entries(bundle: Path, tmp_path: Path) -> None:
    archive = zip_dir(bundle, tmp_path / "many.zip")
    with fails("many.zip", "more than capture.max_archive_entries = 3"):
        load_capture(archive, CaptureConfig(max_archive_entries=3))


def test_zip_header_lying_about_size(tmp_path: Path) -> None:
    # The central directory claims 10 bytes for a 5000-byte member: the declared total passes
    # the limit, but extraction must not trust it.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("payload.bin", bytes(5000))
        zf.writestr("a.png", b"x")
    data = bytearray(buf.getvalue())
    central = data.index(b"PK\x01\x02")
    data[central + 24 : central + 28] = (10).to_bytes(4, "little")  # uncompressed size field
    (tmp_path / "liar.zip").write_bytes(bytes(data))
    assert zipfile.ZipFile(tmp_path / "liar.zip").getinfo("payload.bin").file_size == 10
    with fails("liar.zip!payload.bin", "CRC|expands past"):
        load_capture(tmp_path / "liar.zip", CaptureConfig(max_archive_bytes=1000))


def test_copy_capped_stops_at_budget() -> None:
    out = io.BytesIO()
    assert copy_capped(io.BytesIO(bytes(100)), out, 100, "a.zip!x") == 100
    with fails("a.zip!x", "expands past capture.max_archive_bytes"):
        copy_capped(io.BytesIO(bytes(101)), io.BytesIO(), 100, "a.zip!x")


def test_not_a_zip(tmp_path: Path) -> None:
    (tmp_path / "broken.zip").write_bytes(b"PK but not really")
    with fails("broken.zip", "not a readable .zip archive"):
        probe_capture(tmp_path / "broken.zip")


def test_error_inside_zip_names_the_member_and_cleans_up(bundle: Path, tmp_path: Path, system_tmp: Path) -> None:
    (bundle / "depth/0001.png").write_bytes(b"garbage")
    archive = zip_dir(bundle, tmp_path / "up.zip", "room/")
    with fails("up.zip!room/depth/0001.png", "cannot decode depth image"):
        load_capture(archive)
    assert list(system_tmp.iterdir()) == []
