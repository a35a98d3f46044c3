"""Progress of a registration where a person waits (``prose register``, ``prose submit``): the stage
running, how many of the job's stages are done and the elapsed time.

:class:`StageDisplay` receives stage events (:meth:`~StageDisplay.started`,
:meth:`~StageDisplay.finished`), from the in-process runner (``register_pair(hooks=...)``) or from
the polled ``GET /jobs/{id}`` (:class:`JobFollower`), and writes them to stderr (stdout may carry
the result document): on a terminal a live ``rich`` progress bar with one line per finished
stage, elsewhere one plain line per event, and nothing with ``mode="quiet"`` (``--quiet``).
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any, Literal

Mode = Literal["auto", "rich", "plain", "quiet"]


def stage_name(stage: str, role: str | None) -> str:
    return f"{stage} ({role})" if role else stage


def _details(info: dict | None) -> str:
    """``n_points 1234, n_nodes 12`` from a stage's info (its counts only)."""
    items = [(k, v) for k, v in (info or {}).items() if isinstance(v, int | float) and not isinstance(v, bool)]
    return ", ".join(f"{k.removeprefix('n_')} {v}" for k, v in items)


class StageDisplay:
    """Shows ``total`` stages as they run (module docstring). ``stream``: where (stderr);
    ``mode``: ``auto`` picks ``rich`` on a terminal, ``plain`` elsewhere."""

    def __init__(self, total: int, stream: IO[str] | None = None, mode: Mode = "auto", title: str = "registering"):
        self.stream = stream if stream is not None else sys.stderr
        if mode == "auto":
            mode = "rich" if getattr(self.stream, "isatty", lambda: False)() else "plain"
        self.mode, self.total, self.done, self.title = mode, total, 0, title
        self.start = time.monotonic()
        self._bar: Any = None
        self._task: Any = None
        if mode == "rich":
            self._open_bar()

    def _open_bar(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

        console = Console(file=self.stream, force_terminal=True)
        self._bar = Progress(
            SpinnerColumn(),
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=console,
            transient=True,
        )
        self._bar.start()
        self._task = self._bar.add_task(self.title, total=self.total)

    def _line(self, text: str) -> None:
        if self._bar is not None:
            self._bar.console.print(text, highlight=False, markup=False)
        else:
            print(text, file=self.stream, flush=True)

    def started(self, stage: str, role: str | None) -> None:
        if self.mode == "quiet":
            return
        name = stage_name(stage, role)
        if self._bar is not None:
            self._bar.update(self._task, description=f"{self.title}: {name}")
        else:
            self._line(f"[{self.done + 1}/{self.total}] {name} ... ({time.monotonic() - self.start:.1f} s elapsed)")

    def finished(
        self,
        stage: str,
        role: str | None,
        seconds: float | None,
        state: str = "done",
        cached: bool = False,
        info: dict | None = None,
    ) -> None:
        self.done += 1
        if self.mode == "quiet":
            return
        how = " (cached)" if cached else ""
        took = f" in {seconds:.2f} s" if seconds is not None else ""
        extra = _details(info)
        mark = "done" if state == "done" else state.upper()
        self._line(
            f"[{self.done}/{self.total}] {stage_name(stage, role)} {mark}{took}{how}" + (f": {extra}" if extra else "")
        )
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done)

    def close(self, summary: str | None = None) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
        if summary and self.mode != "quiet":
            self._line(f"{summary} ({time.monotonic() - self.start:.1f} s)")


class JobFollower:
    """Turns the polled status bodies of a service job (``GET /jobs/{id}``: its ``progress``
    entries, one per stage and capture) into :class:`StageDisplay` events, each event once."""

    def __init__(self, display: StageDisplay):
        self.display = display
        self.seen: dict[tuple[str, str | None], str] = {}

    def __call__(self, body: dict) -> None:
        entries = body.get("progress") or []
        self.display.total = max(self.display.total, len(entries))
        for p in entries:
            key, state = (p["stage"], p.get("role")), p["state"]
            before = self.seen.get(key, "pending")
            if state == before:
                continue
            if state == "running" or (before == "pending" and state != "pending"):
                self.display.started(*key)
            if state in ("done", "failed", "canceled"):
                self.display.finished(
                    *key,
                    p.get("duration_s"),
                    state=state,
                    cached=bool(p.get("cached") or p.get("reused")),
                    info=p.get("info"),
                )
            self.seen[key] = state
