"""Progress on the CLI (prose.progress): plain lines off a terminal, a rich bar on one, nothing
with --quiet; a service job's polled progress turned into the same events; `prose register`."""

from __future__ import annotations

import io

import pytest

from prose import cli
from prose.progress import JobFollower, StageDisplay


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_off_a_terminal():
    out = io.StringIO()
    display = StageDisplay(3, out)
    assert display.mode == "plain"
    display.started("geometry", "reference")
    display.finished("geometry", "reference", 1.234, info={"n_points": 120, "kind": "rgbd", "valid": True})
    display.started("registration", None)
    display.finished("registration", None, 0.5, cached=True)
    display.close("valid")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("[1/3] geometry (reference) ... (") and lines[0].endswith(" s elapsed)")
    assert lines[1] == "[1/3] geometry (reference) done in 1.23 s: points 120"
    assert lines[3] == "[2/3] registration done in 0.50 s (cached)"
    assert lines[4].startswith("valid (") and len(lines) == 5


def test_quiet_prints_nothing_and_a_terminal_gets_a_bar():
    quiet = io.StringIO()
    display = StageDisplay(2, quiet, mode="quiet")
    display.started("decode", "source")
    display.finished("decode", "source", 0.1)
    display.close("done")
    assert quiet.getvalue() == "" and display.done == 1
    tty = _Terminal()
    bar = StageDisplay(2, tty)
    assert bar.mode == "rich"
    bar.started("decode", "source")
    bar.finished("decode", "source", 0.1)
    bar.close()
    assert "[1/2] decode (source) done in 0.10 s" in tty.getvalue()


def test_job_follower_reports_each_stage_once():
    out = io.StringIO()
    follow = JobFollower(StageDisplay(0, out))

    def body(*states):
        names = [("decode", "reference"), ("decode", "source"), ("registration", None)]
        return {
            "progress": [{"stage": s, "role": r, "state": st, "duration_s": 0.2} for (s, r), st in zip(names, states)]
        }

    follow(body("pending", "pending", "pending"))
    follow(body("running", "pending", "pending"))
    follow(body("running", "pending", "pending"))  # no change: nothing new
    follow(body("done", "done", "pending"))  # source went from pending to done between two polls
    follow(body("done", "done", "failed"))
    lines = out.getvalue().splitlines()
    assert [line.split(" ... ")[0] if " ... " in line else line for line in lines] == [
        "[1/3] decode (reference)",
        "[1/3] decode (reference) done in 0.20 s",
        "[2/3] decode (source)",
        "[2/3] decode (source) done in 0.20 s",
        "[3/3] registration",
        "[3/3] registration FAILED in 0.20 s",
    ]


@pytest.mark.slow
def test_register_shows_every_stage_and_quiet_silences_it(pair, registered, capsys, tmp_path):
    argv = ["register", str(pair / "reference"), str(pair / "source"), "-o", str(tmp_path / "r.json")]
    argv += ["--artifacts", str(pair / "artifacts")]
    assert cli.main(argv) == 0
    err = capsys.readouterr().err.splitlines()
    done = [line for line in err if " done in " in line]
    # 4 capture stages x 2 (listing off), correspondence, registration, finalize; numbered as they end
    # (the two captures may be parsed side by side, so theirs interleave)
    assert [line.split("/", 1)[0] for line in done] == [f"[{i}" for i in range(1, 12)]
    names = sorted(line.split("] ", 1)[1].split(" done in ")[0] for line in done)
    capture = [f"{s} ({r})" for s in ("decode", "geometry", "segmentation", "fusion") for r in ("reference", "source")]
    assert names == sorted([*capture, "correspondence", "registration", "finalize"])
    assert all("(cached)" in line for line in done if line.split("] ", 1)[1].startswith("decode"))
    assert done[-1].startswith("[11/11] finalize done in ")
    assert cli.main([*argv, "--quiet", "--report", str(tmp_path / "r.html")]) == 0
    captured = capsys.readouterr()
    assert captured.err == f"wrote the report {tmp_path / 'r.html'}\n"
    assert (tmp_path / "r.html").read_text().startswith("<!DOCTYPE html>")
