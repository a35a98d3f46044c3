"""The root of an upload as bundle-relative paths (:class:`_Source`): a folder, a ``.zip`` read in
place (probing), or a ``.zip`` checked whole and extracted to a temporary directory (loading).

Archive safety lives here: entries escaping the root, symbolic links, encryption, entry count and
expanded size (declared, then counted while decompressing, :func:`copy_capped`).
"""

from __future__ import annotations

import os
import re
import stat
import tempfile
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, BinaryIO, Literal, cast, overload

from prose.config import CaptureConfig
from prose.io.capture.model import CaptureError, _why

_COPY_CHUNK = 1 << 20
#: Files that archivers and desktops add; never part of a capture.
_JUNK_DIRS = ("__MACOSX",)
_JUNK_FILES = (".DS_Store", "Thumbs.db")
#: What reading a damaged archive member raises.
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError)


def _member_parts(name: str) -> tuple[str, ...] | None:
    """Components of a relative path, or None when it is absolute or climbs out with '..'.

    Backslashes count as separators so that ``..\\evil`` from Windows archivers is caught too.
    """
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        return None
    parts = tuple(p for p in name.replace("\\", "/").split("/") if p not in ("", "."))
    return None if ".." in parts else parts


def _is_junk(parts: Sequence[str]) -> bool:
    return parts[0] in _JUNK_DIRS or parts[-1] in _JUNK_FILES


class _Source:
    """The root of an upload (folder, archive, or extracted archive) as bundle-relative paths.

    ``show(rel)`` is how messages name a file: ``room/images/0.jpg`` in a folder,
    ``room.zip!images/0.jpg`` in an archive (even once extracted to a temporary directory).
    """

    def __init__(self, shown_prefix: str, root_label: str) -> None:
        self.shown_prefix = shown_prefix
        self.root_label = root_label

    def show(self, rel: str) -> str:
        return self.shown_prefix + rel

    def is_file(self, rel: str) -> bool:
        raise NotImplementedError

    def read_bytes(self, rel: str, limit: int) -> bytes:
        """The whole file, refused above ``limit`` bytes (``capture.max_metadata_bytes``: only small
        metadata files are read so, and their size is checked before a byte is read)."""
        raise NotImplementedError

    def open(self, rel: str) -> BinaryIO:
        """The file, opened for reading (image and depth headers)."""
        raise NotImplementedError

    def _too_big(self, rel: str, size: int, limit: int) -> CaptureError:
        return CaptureError(f"{self.show(rel)}: {size} bytes, more than capture.max_metadata_bytes = {limit}")

    def top_files(self) -> list[str]:
        raise NotImplementedError


class _DirSource(_Source):
    def __init__(self, root: Path, shown_prefix: str, root_label: str) -> None:
        super().__init__(shown_prefix, root_label)
        self.root = root
        self._resolved = root.resolve()
        self._plain: set[str] | None = None

    def _plain_files(self) -> set[str]:
        """Bundle-relative paths of the regular files reached through real folders only (no
        symbolic link on the way): these need no resolving. One walk instead of a ``resolve()``
        per referenced file (the probe of a 2 000-frame bundle opens 6 000 files)."""
        if self._plain is None:
            plain = set()
            for folder, _, files in os.walk(self.root):
                prefix = Path(folder).relative_to(self.root).as_posix()
                for name in files:
                    rel = name if prefix == "." else f"{prefix}/{name}"
                    if not os.path.islink(os.path.join(folder, name)):
                        plain.add(rel)
            self._plain = plain
        return self._plain

    def path(self, rel: str) -> Path:
        """The file of ``rel``; refuses symbolic links that lead out of the upload."""
        p = self.root / rel
        if rel not in self._plain_files() and not p.resolve().is_relative_to(self._resolved):
            raise CaptureError(f"{self.show(rel)}: resolves outside the upload (symbolic link); refused")
        return p

    def is_file(self, rel: str) -> bool:
        return rel in self._plain_files() or self.path(rel).is_file()

    def read_bytes(self, rel: str, limit: int) -> bytes:
        try:
            path = self.path(rel)
            if (size := path.stat().st_size) > limit:
                raise self._too_big(rel, size, limit)
            return path.read_bytes()
        except OSError as exc:
            raise CaptureError(f"{self.show(rel)}: cannot read ({_why(exc)})") from None

    def open(self, rel: str) -> BinaryIO:
        try:
            return open(self.path(rel), "rb")
        except OSError as exc:
            raise CaptureError(f"{self.show(rel)}: cannot read ({_why(exc)})") from None

    def top_files(self) -> list[str]:
        return [p.name for p in self.root.iterdir() if p.is_file() and p.name not in _JUNK_FILES]


class _ZipSource(_Source):
    """An archive read in place (probing): names and small JSON members only, no extraction."""

    def __init__(self, zf: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo], prefix: str, label: str) -> None:
        super().__init__(f"{label}!{prefix}", f"{label}!{prefix}" if prefix else label)
        self.zf, self.members, self.prefix = zf, members, prefix

    def is_file(self, rel: str) -> bool:
        return self.prefix + rel in self.members

    def read_bytes(self, rel: str, limit: int) -> bytes:
        info = self.members[self.prefix + rel]
        if info.file_size > limit:  # zipfile never returns more than the declared size
            raise self._too_big(rel, info.file_size, limit)
        try:
            return self.zf.read(info)
        except _ZIP_ERRORS as exc:
            raise CaptureError(f"{self.show(rel)}: corrupt archive member ({_why(exc)})") from None

    def open(self, rel: str) -> BinaryIO:
        try:
            return cast(BinaryIO, self.zf.open(self.members[self.prefix + rel]))
        except _ZIP_ERRORS as exc:
            raise CaptureError(f"{self.show(rel)}: corrupt archive member ({_why(exc)})") from None

    def top_files(self) -> list[str]:
        tails = (name[len(self.prefix) :] for name in self.members if name.startswith(self.prefix))
        return [tail for tail in tails if "/" not in tail]


# Extracting always yields a folder (files with paths, for the pixel readers); probing may read a .zip in place.
@overload
@contextmanager
def _open_source(
    path: Path, conf: CaptureConfig, extract: Literal[True], tmp_dir: Path | None = None
) -> Iterator[_DirSource]: ...
@overload
@contextmanager
def _open_source(
    path: Path, conf: CaptureConfig, extract: Literal[False], tmp_dir: Path | None = None
) -> Iterator[_Source]: ...


@contextmanager
def _open_source(path: Path, conf: CaptureConfig, extract: bool, tmp_dir: Path | None = None) -> Iterator[_Source]:
    """The upload's root; an archive is checked whole first, then read in place or extracted.

    Extraction goes to a temporary directory under ``tmp_dir`` (default: ``tempfile``'s) removed
    when the block exits, error or not.
    """
    if path.is_dir():
        yield _DirSource(path, f"{path}/", str(path))
        return
    label = str(path)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise CaptureError(f"{label}: not a readable .zip archive ({_why(exc)})") from None
    with zf:
        members = _checked_members(zf, label, conf)
        prefix = _archive_root(members)
        if not extract:
            yield _ZipSource(zf, members, prefix, label)
            return
        with tempfile.TemporaryDirectory(prefix="prose-capture-", dir=tmp_dir) as tmp:
            _extract_members(zf, members, Path(tmp), conf.max_archive_bytes, label)
            yield _DirSource(Path(tmp) / prefix, f"{label}!{prefix}", f"{label}!{prefix}" if prefix else label)


def _checked_members(zf: zipfile.ZipFile, label: str, conf: CaptureConfig) -> dict[str, zipfile.ZipInfo]:
    """Normalised name -> entry of every file worth extracting; refuses the whole archive first.

    Refused: too many entries, entries escaping the root (absolute, '..'), symbolic links,
    encrypted entries, a declared expanded size above ``conf.max_archive_bytes``.
    """
    infos = zf.infolist()
    if len(infos) > conf.max_archive_entries:
        raise CaptureError(
            f"{label}: {len(infos)} entries, more than capture.max_archive_entries = {conf.max_archive_entries}"
        )
    members: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in infos:
        parts = _member_parts(info.filename)
        if parts is None:
            raise CaptureError(
                f"{label}: entry {info.filename!r} escapes the archive (absolute path or '..'); archive refused"
            )
        if stat.S_ISLNK(info.external_attr >> 16):
            raise CaptureError(f"{label}: entry {info.filename!r} is a symbolic link; archive refused")
        if info.flag_bits & 0x1:
            raise CaptureError(f"{label}: entry {info.filename!r} is encrypted; upload an unencrypted .zip")
        total += info.file_size
        if parts and not info.is_dir() and not _is_junk(parts):
            members["/".join(parts)] = info
    if total > conf.max_archive_bytes:
        raise CaptureError(
            f"{label}: expands to {total} bytes, more than capture.max_archive_bytes = {conf.max_archive_bytes}"
        )
    return members


def _archive_root(names: Iterable[str]) -> str:
    """'' when files sit at the archive root, else 'top/' for a single top-level folder."""
    names = list(names)
    tops = {name.split("/", 1)[0] for name in names}
    if len(tops) == 1 and all("/" in name for name in names):
        return f"{tops.pop()}/"
    return ""


def _extract_members(
    zf: zipfile.ZipFile, members: dict[str, zipfile.ZipInfo], dest: Path, max_bytes: int, label: str
) -> None:
    """Write each member under ``dest`` (names already checked by ``_checked_members``).

    Bytes are counted as they are decompressed: the declared sizes were checked before, but a
    header can lie, so the real total is capped at ``max_bytes`` too.
    """
    budget = max_bytes
    for name, info in members.items():
        target = dest.joinpath(*name.split("/"))
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            with zf.open(info) as src, open(target, "wb") as dst:
                budget -= copy_capped(src, dst, budget, f"{label}!{name}")
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError) as exc:
            raise CaptureError(f"{label}!{name}: corrupt archive member, cannot extract ({_why(exc)})") from None
        except OSError as exc:  # e.g. a file and a folder of the same name, or a full disk
            raise CaptureError(f"{label}!{name}: cannot extract ({_why(exc)})") from None


def copy_capped(src: IO[bytes], dst: IO[bytes], budget: int, label: str) -> int:
    """Copy ``src`` to ``dst``, raising :class:`CaptureError` once more than ``budget`` bytes came."""
    copied = 0
    while chunk := src.read(_COPY_CHUNK):
        copied += len(chunk)
        if copied > budget:
            raise CaptureError(
                f"{label}: expands past capture.max_archive_bytes while extracting "
                "(the archive's declared sizes are wrong); archive refused"
            )
        dst.write(chunk)
    return copied
