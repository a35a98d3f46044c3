"""Requirement lines for the images, read from pyproject.toml (the one place they are declared).

usage: python docker/requirements.py runtime              # [project].dependencies
       python docker/requirements.py gpu --without torch  # an extra, minus the named packages

The Dockerfile installs the runtime dependencies before it copies the source, so a change to the
code does not reinstall them; the deploy test's host-side wheelhouse downloads the same lists.
Standard library only: it runs in the bare image before anything is installed.
"""

from __future__ import annotations

import argparse
import re
import tomllib
from pathlib import Path

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def requirement_name(line: str) -> str:
    """The normalised project name of a requirement line (PEP 503: lower case, runs of -_. as -)."""
    match = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", line)
    if match is None:
        raise ValueError(f"not a requirement: {line!r}")
    return re.sub(r"[-_.]+", "-", match.group(1)).lower()


def requirements(group: str, without: set[str], pyproject: Path = PYPROJECT) -> list[str]:
    """``group``'s requirement lines ("runtime" or an optional-dependencies extra), minus ``without``."""
    project = tomllib.loads(pyproject.read_text())["project"]
    lines = project["dependencies"] if group == "runtime" else project["optional-dependencies"][group]
    skip = {requirement_name(name) for name in without}
    return [line for line in lines if requirement_name(line) not in skip]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("group", help="'runtime' or the name of an extra")
    parser.add_argument("--without", default="", help="comma-separated packages to leave out")
    args = parser.parse_args()
    print("\n".join(requirements(args.group, {n for n in args.without.split(",") if n})))


if __name__ == "__main__":
    main()
