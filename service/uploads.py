"""Streaming ``multipart/form-data`` reader: file parts go straight to the store (hashed on the
way), text parts are kept in memory up to a small cap; the whole body is capped while it streams.

Nothing is buffered beyond one network chunk, so memory stays bounded whatever the upload size,
and an oversized body is refused as soon as the limit is crossed (not after reading it all).
"""

from __future__ import annotations

import errno
import hashlib
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from python_multipart.multipart import MultipartParser, parse_options_header

#: Suffixes accepted for capture uploads (bundle / image archives, videos).
UPLOAD_SUFFIXES = (".zip", ".mp4", ".mov", ".webm")
MAX_TEXT_FIELD = 64 * 1024


class BadRequest(ValueError):
    """A malformed multipart body (HTTP 400)."""


class TooLarge(ValueError):
    """The body crossed the size limit (HTTP 413)."""


class UnsupportedMedia(ValueError):
    """Not multipart, or a file part of a type the service does not read (HTTP 415)."""


@dataclass
class FilePart:
    name: str
    filename: str
    path: Path
    size: int = 0
    sha256: str = ""


@dataclass
class Form:
    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, FilePart] = field(default_factory=dict)

    def discard(self) -> None:
        """Remove the streamed files, and their folder (``uploads/<job>/``) once empty."""
        for f in self.files.values():
            f.path.unlink(missing_ok=True)
        for folder in {f.path.parent for f in self.files.values()}:
            try:
                folder.rmdir()
            except FileNotFoundError:
                pass
            except OSError as exc:  # not empty: another file of the job is still there
                if exc.errno != errno.ENOTEMPTY:
                    raise


def boundary_of(content_type: str | None) -> bytes:
    kind, params = parse_options_header(content_type or "")
    if kind != b"multipart/form-data":
        raise UnsupportedMedia(f"expected a multipart/form-data body, got {content_type or 'no content type'!r}")
    boundary = params.get(b"boundary")
    if not boundary:
        raise BadRequest("multipart/form-data without a boundary parameter")
    return boundary


@dataclass
class _FileWrite:
    """The file part being received: written to its path and hashed as it comes."""

    part: FilePart
    fh: BinaryIO
    digest: Any  # a hashlib sha256 object


@dataclass
class _TextField:
    """The text part being received, kept in memory (at most MAX_TEXT_FIELD bytes)."""

    name: str
    buf: bytearray


class _Reader:
    def __init__(self, file_fields: tuple[str, ...], text_fields: tuple[str, ...], target: Callable[[str, str], Path]):
        self.file_fields, self.text_fields, self.target = file_fields, text_fields, target
        self.form = Form()
        self.headers: dict[bytes, bytes] = {}
        self._hname = b""
        self._hvalue = b""
        self._current: _FileWrite | _TextField | None = None

    # header callbacks
    def on_part_begin(self) -> None:
        self.headers, self._current = {}, None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._hname += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._hvalue += data[start:end]

    def on_header_end(self) -> None:
        self.headers[self._hname.lower()] = self._hvalue
        self._hname, self._hvalue = b"", b""

    def on_headers_finished(self) -> None:
        _, params = parse_options_header(self.headers.get(b"content-disposition", b""))
        name = params.get(b"name", b"").decode(errors="replace")
        filename = params.get(b"filename")
        if name in self.form.fields or name in self.form.files:
            raise BadRequest(f"field {name!r} appears twice")
        if name in self.file_fields:
            if filename is None:
                raise BadRequest(f"field {name!r} must be a file part (with a filename)")
            fname = filename.decode(errors="replace")
            suffix = Path(fname).suffix.lower()
            if suffix not in UPLOAD_SUFFIXES:
                raise UnsupportedMedia(
                    f"{name}: {fname!r} is not a supported capture upload; send a {', '.join(UPLOAD_SUFFIXES)} file"
                )
            part = FilePart(name, fname, self.target(name, suffix))
            self._current = _FileWrite(part, open(part.path, "wb"), hashlib.sha256())
            self.form.files[name] = part
        elif name in self.text_fields:
            self._current = _TextField(name, bytearray())
        else:
            known = ", ".join(self.file_fields + self.text_fields)
            raise BadRequest(f"unknown form field {name!r}; this endpoint takes {known}")

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        cur = self._part()
        chunk = data[start:end]
        if isinstance(cur, _FileWrite):
            cur.fh.write(chunk)
            cur.digest.update(chunk)
            cur.part.size += len(chunk)
        else:
            cur.buf += chunk
            if len(cur.buf) > MAX_TEXT_FIELD:
                raise BadRequest(f"field {cur.name!r} is longer than {MAX_TEXT_FIELD} bytes")

    def on_part_end(self) -> None:
        cur = self._part()
        if isinstance(cur, _FileWrite):
            cur.fh.close()
            cur.part.sha256 = cur.digest.hexdigest()
        else:
            try:
                self.form.fields[cur.name] = bytes(cur.buf).decode("utf-8")
            except UnicodeDecodeError:
                raise BadRequest(f"field {cur.name!r} is not UTF-8 text") from None
        self._current = None

    def _part(self) -> _FileWrite | _TextField:
        if self._current is None:
            raise BadRequest("part data outside a part (before its headers)")
        return self._current

    def close_open(self) -> None:
        if isinstance(self._current, _FileWrite):
            self._current.fh.close()


async def read_form(
    stream: AsyncIterator[bytes],
    content_type: str | None,
    limit: int,
    file_fields: tuple[str, ...],
    text_fields: tuple[str, ...],
    target: Callable[[str, str], Path],
) -> Form:
    """Parse the body; raises BadRequest / TooLarge / UnsupportedMedia (and removes partial files)."""
    boundary = boundary_of(content_type)
    reader = _Reader(file_fields, text_fields, target)
    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": reader.on_part_begin,
            "on_part_data": reader.on_part_data,
            "on_part_end": reader.on_part_end,
            "on_header_field": reader.on_header_field,
            "on_header_value": reader.on_header_value,
            "on_header_end": reader.on_header_end,
            "on_headers_finished": reader.on_headers_finished,
        },
    )
    received = 0
    try:
        async for chunk in stream:
            received += len(chunk)
            if received > limit:
                raise TooLarge(f"the request body is larger than the {limit}-byte limit (PROSE_MAX_UPLOAD_BYTES)")
            parser.write(chunk)
        parser.finalize()
    except (BadRequest, TooLarge, UnsupportedMedia):
        reader.close_open()
        reader.form.discard()
        raise
    except Exception as exc:  # noqa: BLE001 - python-multipart's MultipartParseError and friends
        reader.close_open()
        reader.form.discard()
        raise BadRequest(f"malformed multipart body: {exc}") from None
    if reader._current is not None:
        reader.close_open()
        reader.form.discard()
        raise BadRequest("the multipart body ended inside a part")
    return reader.form
