"""``prose serve``: a command of the ``prose`` CLI, registered as the ``prose.commands`` entry
point ``serve`` (pyproject.toml), so that ``prose`` never imports the service."""

from __future__ import annotations

import argparse

from service.serve import serve


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="run the HTTP API (with no PROSE_REDIS_URL: + embedded Redis and a local worker)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return serve(args.host, args.port)
