"""``prose worker``: a command of the ``prose`` CLI, registered as the ``prose.commands`` entry
point ``worker`` (pyproject.toml), so that ``prose`` never imports the workers."""

from __future__ import annotations

import argparse

from jobs.queues import QUEUES
from workers.worker import main


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("worker", help="run one stage worker (needs PROSE_REDIS_URL)")
    p.add_argument("--queues", default=",".join(QUEUES), help=f"comma-separated: {', '.join(QUEUES)}")
    p.add_argument("--name", help="worker name (default: generated)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    return main(["--queues", args.queues] + (["--name", args.name] if args.name else []))
