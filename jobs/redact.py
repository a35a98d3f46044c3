"""Server paths out of the messages a client reads (stage errors, capture and option errors).

A message may name a file of the server: an upload (``<store>/uploads/<job>/reference.zip``), a
stage artifact, a temporary extraction folder (``/tmp/prose-capture-x1/images/0001.png``), a
checkpoint or a cache. The client knows its files by their names inside what it sent, and
needs nothing of the server's layout: :func:`strip_paths` keeps the first and drops the rest.
Applied where stage errors are recorded (``workers.run``) and where the API answers a capture
or configuration error (``service.handlers``).
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Iterable
from pathlib import Path

#: An absolute path of two or more components not inside a URL or a longer token.
_ABSOLUTE = re.compile(r"(?<![\w.:/~-])/[^\s'\"()\[\],;:/]+(?:/[^\s'\"()\[\],;:/]*)+")
#: What stands for the part of a path that was removed.
HIDDEN = "<server>"


def _roots(paths: Iterable[str | Path]) -> list[str]:
    """Each path as given and resolved, longest first (a symlinked /tmp is seen both ways)."""
    out = set()
    for p in paths:
        text = str(p).rstrip("/")
        if text:
            out.add(text)
            out.add(str(Path(text).resolve()))
    return sorted(out, key=len, reverse=True)


def strip_paths(
    text: str, store_roots: Iterable[str | Path] = (), temp_dirs: Iterable[str | Path] | None = None
) -> str:
    """``text`` without server paths: ``<store>/uploads/<job>/`` and ``<temp>/prose-*/`` (an
    extraction folder) removed, what remains being the client's own file names; other store paths
    made relative to the store; any other absolute path reduced to ``<server>/<file name>``.
    ``temp_dirs`` default: the system's temporary folder."""
    temp_dirs = [tempfile.gettempdir()] if temp_dirs is None else temp_dirs
    for root in _roots(store_roots):
        text = re.sub(re.escape(root) + r"/uploads/[^/\s]+/", "", text)
    for root in _roots(temp_dirs):  # the project's own temporary folders: prose-capture-*, ...
        text = re.sub(re.escape(root) + r"/prose-[^/\s]+/", "", text)
    for root in _roots(store_roots):
        text = re.sub(re.escape(root) + r"/", "", text)
    return _ABSOLUTE.sub(lambda m: f"{HIDDEN}/{m.group(0).rstrip('/').rsplit('/', 1)[-1]}", text)
