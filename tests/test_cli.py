"""prose.cli: subcommands from the ``prose.commands`` entry points (how ``serve`` and ``worker``
reach ``prose`` without prose importing the service or the workers)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tomllib
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

import pytest

from prose import cli

ROOT = Path(__file__).resolve().parents[1]


def declared_commands() -> list[EntryPoint]:
    """The ``prose.commands`` entry points pyproject.toml declares (what an install registers)."""
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return [
        EntryPoint(name, value, cli.COMMANDS_GROUP)
        for name, value in doc["project"]["entry-points"][cli.COMMANDS_GROUP].items()
    ]


def env_with_commands(env: dict, tmp_path: Path) -> dict:
    """``env`` for a ``python -m prose.cli`` subprocess that finds the ``prose.commands`` entry
    points: the installed ones, or (an install that predates them) pyproject.toml's, through a
    stand-in distribution on PYTHONPATH."""
    installed = {ep.name for ep in entry_points(group=cli.COMMANDS_GROUP)}
    if {ep.name for ep in declared_commands()} <= installed:
        return env
    info = tmp_path / "site" / "prose_commands_stand_in-0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: prose-commands-stand-in\nVersion: 0\n")
    (info / "entry_points.txt").write_text(
        f"[{cli.COMMANDS_GROUP}]\n" + "".join(f"{ep.name} = {ep.value}\n" for ep in declared_commands())
    )
    return {**env, "PYTHONPATH": os.pathsep.join(filter(None, [env.get("PYTHONPATH"), str(info.parent)]))}


def add_hello(sub: argparse._SubParsersAction) -> None:
    """A plugin of the test: ``hello --name N`` returns len(N)."""
    p = sub.add_parser("hello")
    p.add_argument("--name", default="")
    p.set_defaults(func=lambda args: len(args.name))


def _parser(entry_points) -> tuple[argparse.ArgumentParser, list[str]]:
    parser = argparse.ArgumentParser(prog="prose")
    names = cli.add_plugin_commands(parser.add_subparsers(dest="command", required=True), entry_points)
    return parser, names


def test_a_plugin_entry_point_adds_its_subcommand():
    parser, names = _parser([EntryPoint("hello", f"{__name__}:add_hello", cli.COMMANDS_GROUP)])
    assert names == ["hello"]
    args = parser.parse_args(["hello", "--name", "abcd"])
    assert args.func(args) == 4


def test_no_plugins_no_subcommands():
    parser, names = _parser([])
    assert names == []
    with pytest.raises(SystemExit):
        parser.parse_args(["serve"])


def test_pyproject_declares_serve_and_worker():
    parser, names = _parser(declared_commands())
    assert names == ["serve", "worker"]
    serve = parser.parse_args(["serve", "--host", "0.0.0.0", "--port", "9"])
    assert (serve.host, serve.port) == ("0.0.0.0", 9)
    worker = parser.parse_args(["worker", "--queues", "gpu"])
    assert (worker.queues, worker.name) == ("gpu", None)


def test_the_cli_finds_the_installed_entry_points(monkeypatch):
    seen = {}

    def entry_points(group):
        seen["group"] = group
        return [EntryPoint("hello", f"{__name__}:add_hello", group)]

    monkeypatch.setattr(cli.importlib.metadata, "entry_points", entry_points)
    assert cli.main(["hello", "--name", "xyz"]) == 3
    assert seen["group"] == "prose.commands"


def test_prose_lists_serve_and_worker(tmp_path):
    env = env_with_commands({**os.environ, "PYTHONPATH": str(ROOT)}, tmp_path)
    out = subprocess.run(
        [sys.executable, "-m", "prose.cli", "worker", "--help"], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("usage: prose worker [-h] [--queues QUEUES] [--name NAME]")


def test_a_built_in_command_does_not_import_the_service():
    code = (
        "import sys; from prose import cli; cli.build_parser('register');"
        "print(sorted(m for m in ('service.app', 'workers.worker', 'fastapi') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_help_and_an_unknown_command_still_list_the_plugins(capsys):
    for argv in (["--help"], ["regster"]):
        with pytest.raises(SystemExit):
            cli.main(argv)
        text = capsys.readouterr()
        assert "serve" in text.out + text.err and "worker" in text.out + text.err, argv
