"""The API's access log (uvicorn's ``uvicorn.access`` logger, a line per request) as
``PROSE_ACCESS_LOG`` asks: ``all``; ``no-polls`` (the default), every request but the polls
answered 200; ``off``.

Why the polls: a client waiting for a job polls ``GET /jobs/{id}`` at its ``Retry-After`` (1 s),
so 100 waiting clients write 100 lines a second that say only that the job is not done, and
writing them costs 0.1 to 0.2 ms of the API's CPU per poll, of 0.5 to 0.7 ms in all
(docs/service.md, "The access log"). A poll answered otherwise (401, 404, 503, ...) is written;
every poll is counted in the latency histogram of ``/metrics`` either way.
"""

from __future__ import annotations

import logging
import re

#: A job's or a scan's status path, without its query string (groups: the collection, the id);
#: :mod:`service.poll` answers the same paths.
POLL_PATH = re.compile(r"/(jobs|scans)/([^/]+)")


class AccessLogFilter(logging.Filter):
    """Lets through the access lines (``client - "METHOD path HTTP/v" status``) ``mode`` keeps."""

    def __init__(self, mode: str) -> None:
        super().__init__()
        if mode not in ("all", "no-polls", "off"):
            raise ValueError(f"access log mode {mode!r}: expected all, no-polls or off")
        self.mode = mode

    def filter(self, record: logging.LogRecord) -> bool:
        if self.mode != "no-polls":
            return self.mode == "all"
        args = record.args
        if not isinstance(args, tuple) or len(args) != 5:
            return True  # not an access line of the form above: written
        _, method, path, _, status = args
        return not (method == "GET" and status == 200 and POLL_PATH.fullmatch(str(path).split("?", 1)[0]) is not None)
