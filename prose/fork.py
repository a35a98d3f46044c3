"""One capture's stages in a forked child process, beside the other capture's in this one
(``prose register`` where two cores are free: :func:`prose.runner.register_pair`).

The two captures' stages are independent until ``correspondence``. Threads do not run them side
by side: they hold the GIL for most of their time (many small numpy operations; two threads gave
the same wall time as one, measured on pair default-1004: 5.36 s against 5.37 s). A child
process does, and forked after the imports it costs no second import.

The child runs its steps on a copy of the parent's :class:`~prose.runner.LocalRun` with an
artifact cache, which saves each output under its key (as the service's workers do), and tells
the parent of each step over a pipe, one JSON object per line: ``started`` / ``finished`` (the
step's seconds, CPU seconds, info), then ``done``, or ``error`` (the exception's class and
message). No pickles cross the boundary. The parent forwards the events to its stage hooks,
loads from the cache the outputs that later steps read, and raises the child's error as the same
class where it is one of PROSE's (:data:`ERRORS`).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from prose.config import ConfigError, MalformedDocument
from prose.io import artifacts
from prose.io.artifacts import ArtifactCache
from prose.io.capture import CaptureError
from prose.models.vlm_types import VLMError
from prose.stages.tracking import SegmentationError

if TYPE_CHECKING:
    from prose.chain import Stage

#: What runs the steps: a :class:`prose.runner.LocalRun` (not imported: the runner imports this).
LocalRun = Any


def _with_subclasses(*classes: type[BaseException]) -> list[type[BaseException]]:
    out: list[type[BaseException]] = []
    todo = list(classes)
    while todo:
        cls = todo.pop()
        out.append(cls)
        todo += cls.__subclasses__()
    return out


#: The exceptions a child's error is raised again as, by class name (each takes the message);
#: any other becomes a RuntimeError naming the child's class.
ERRORS: dict[str, type[BaseException]] = {
    cls.__name__: cls
    for cls in _with_subclasses(CaptureError, ConfigError, MalformedDocument, SegmentationError, VLMError)
    + [ValueError, RuntimeError, MemoryError, KeyboardInterrupt]
}


class ChildFailed(RuntimeError):
    """The child process ended without saying why (killed, or it crashed)."""


class _PipeHooks:
    """The child's stage hooks: each event as one JSON line on the pipe."""

    def __init__(self, fd: int, local: LocalRun):
        self.fd, self.local = fd, local

    def send(self, **event: Any) -> None:
        data = (json.dumps(event, default=str) + "\n").encode()
        while data:
            data = data[os.write(self.fd, data) :]

    def started(self, stage: str, role: str | None) -> None:
        self.send(event="started", stage=stage, role=role)

    def finished(
        self, stage: str, role: str | None, seconds: float | None, state: str, cached: bool, info: dict
    ) -> None:
        cpu = self.local.cpu_timings.get(role, {}).get(stage)
        self.send(
            event="finished", stage=stage, role=role, seconds=seconds, cpu=cpu, state=state, cached=cached, info=info
        )


@dataclass
class ForkedSteps:
    """``steps`` of ``local`` (one capture's, in table order) run in a forked child
    (:meth:`start`), their events forwarded to ``hooks`` under ``lock`` as they come
    (:meth:`join` waits for the end, then loads the outputs of the steps for which
    ``needed(stage name)``). ``cache``: where the child saves its outputs: ``local``'s own cache
    where it has one, every output, as ever; else a ``private`` folder, where only the needed
    outputs go, uncompressed."""

    local: LocalRun
    steps: list[tuple[Stage, str | None]]
    cache: ArtifactCache
    needed: Callable[[str], bool]
    private: bool
    hooks: Any = None  # the parent's stage hooks (not a LockedHooks over them: the lock is taken here)
    lock: threading.Lock = field(default_factory=threading.Lock)
    pid: int | None = None
    error: dict | None = None
    finished: list[dict] = field(default_factory=list)
    child_cpu_s: float = 0.0
    _reader: threading.Thread | None = None

    def start(self) -> None:
        read_fd, write_fd = os.pipe()
        with warnings.catch_warnings():
            # Python 3.12+ warns of a fork beside other threads (a terminal's progress bar): the
            # child touches none of their locks, only its own stages and the pipe.
            warnings.filterwarnings("ignore", "This process .* is multi-threaded", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the child: never returns
            os.close(read_fd)
            self._child(write_fd)
        os.close(write_fd)
        self.pid = pid
        self._reader = threading.Thread(target=self._read, args=(read_fd,), name="prose-fork-events", daemon=True)
        self._reader.start()

    def _child(self, fd: int) -> None:
        code = 1
        hooks = _PipeHooks(fd, self.local)
        try:
            signal.signal(signal.SIGINT, signal.SIG_DFL)  # the parent's Ctrl-C ends the child at once
            # Fresh stream objects: another thread of the parent may have held the old ones' locks
            # at the fork; and stdout may carry the parent's result document, so nothing goes there.
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - this process ends with os._exit
            sys.stderr = os.fdopen(os.dup(2), "w", buffering=1)
            self.local.hooks = hooks
            if self.private:
                artifacts.COMPRESS = False  # this process only
            for stage, role in self.steps:
                keep = not self.private or self.needed(stage.name)
                self.local.cache = self.cache if keep else None
                self.local.run(stage, role)
            hooks.send(event="done")
            code = 0
        except BaseException as exc:  # noqa: BLE001 - every failure goes to the parent, which raises it
            try:
                hooks.send(event="error", type=type(exc).__name__, message=str(exc))
            except BaseException:  # noqa: BLE001, S110 - the parent then reports a child that died
                pass
        finally:
            os._exit(code)  # no atexit handlers, buffers or temporary folders of the parent's

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "rb") as pipe:
            for line in pipe:
                try:
                    event = json.loads(line)
                except ValueError:  # the last line of a child killed while writing it
                    break
                kind = event.pop("event")
                if kind == "error":
                    self.error = event
                elif kind == "finished":
                    self.finished.append(event)
                if kind in ("started", "finished") and self.hooks is not None:
                    with self.lock:
                        if kind == "started":
                            self.hooks.started(event["stage"], event["role"])
                        else:
                            self.hooks.finished(
                                event["stage"],
                                event["role"],
                                event["seconds"],
                                event["state"],
                                event["cached"],
                                event["info"],
                            )

    def kill(self) -> None:
        """End the child now (the parent's own steps failed) and reap it; nothing where it was
        reaped already."""
        if self.pid is not None:
            pid, self.pid = self.pid, None
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
        if self._reader is not None:
            self._reader.join()

    def join(self) -> None:
        """Wait for the child; raise its error; else record its steps' timings in ``local`` and
        load the needed outputs from the cache."""
        assert self.pid is not None and self._reader is not None
        _, status, usage = os.wait4(self.pid, 0)
        self.pid = None
        self._reader.join()
        self.child_cpu_s = usage.ru_utime + usage.ru_stime
        if self.error is not None:
            cls = ERRORS.get(self.error["type"])
            message = self.error["message"]
            raise cls(message) if cls is not None else RuntimeError(f"{self.error['type']}: {message}")
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            how = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with status {code}"
            raise ChildFailed(f"the process parsing a capture {how} and said nothing (out of memory?)")
        local = self.local
        for event in self.finished:
            stage, role = event["stage"], event["role"]
            local.timings.setdefault(role, {})[stage] = event["seconds"]
            local.cpu_timings.setdefault(role, {})[stage] = event["cpu"]
            if event["cached"]:
                local.cached.append((stage, role))
        for stage, role in self.steps:
            key = local.keys[role or "pair"][stage.name]
            if self.needed(stage.name) and stage.output is not None and key is not None:
                local.outputs[(stage.name, role)] = stage.output.load(self.cache.path(stage.name, key))


class LockedHooks:
    """Stage hooks called under a lock (the parent's own steps, while the child's events come in)."""

    def __init__(self, hooks: Any, lock: threading.Lock):
        self.hooks, self.lock = hooks, lock

    def started(self, stage: str, role: str | None) -> None:
        with self.lock:
            self.hooks.started(stage, role)

    def finished(
        self, stage: str, role: str | None, seconds: float | None, state: str, cached: bool, info: dict
    ) -> None:
        with self.lock:
            self.hooks.finished(stage, role, seconds, state, cached, info)
