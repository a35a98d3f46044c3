"""The in-process runner of the chain (``prose register``, :func:`register_pair`): the stages of
:data:`prose.chain.STAGES` in table order, their outputs kept in memory and, with an artifact
folder, saved to and reused from ``<folder>/<stage>/<key>/``. The service runs the same table as
queued jobs (``workers.run``)."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from prose.chain import BY_NAME, CAPTURE_STAGES, Kind, Stage, StageInputs, check, plan_keys, steps, upload_digest
from prose.config import PipelineConfig
from prose.io.artifacts import ArtifactCache
from prose.io.capture import Capture
from prose.io.result import ROLES, Result
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.parsed import ParsedCapture
from prose.stages.registration.result import Registration

#: The outputs :func:`register_pair` returns; the others are dropped once read.
RESULT_STAGES = frozenset({"decode", "geometry", "fusion", "correspondence", "registration"})


@dataclass
class PairResult:
    """What :func:`register_pair` returns: every stage's output and the result document."""

    reference: ParsedCapture
    source: ParsedCapture
    correspondences: Correspondences
    registration: Registration
    timings: dict
    document: dict
    cpu_timings: dict = field(default_factory=dict)  # CPU seconds (user + system, all threads), as timings
    result: Result | None = None  # the finalize output (its report: ``result.report_html()``)


class StageHooks(Protocol):
    """Told of each stage the in-process runner runs (``prose.progress.StageDisplay`` shows them)."""

    def started(self, stage: str, role: str | None) -> None: ...

    def finished(
        self, stage: str, role: str | None, seconds: float | None, state: str, cached: bool, info: dict
    ) -> None: ...


class LocalRun:
    """Runs the table in this process. Outputs stay in memory (the capture's frames on disk: in
    the cache, or in a temporary folder removed with this runner, whose files stay readable
    while their arrays live); with ``cache`` each shared stage's output is also saved under its
    key, and a key already there is loaded instead of computed; ``hooks`` hear of each stage's
    start and end. With ``keep``, an output of a stage not in it is dropped once no later step
    of ``steps(conf, kind)`` reads it (a long capture's segmentation maps, once fused)."""

    def __init__(
        self,
        conf: PipelineConfig,
        keys: dict[str, dict[str, str | None]],
        uploads: dict[str, Path],
        cache: ArtifactCache | None = None,
        hooks: StageHooks | None = None,
        keep: frozenset[str] | None = None,
        kind: Kind = "registration",
    ):
        self.conf, self.keys, self.uploads, self.cache, self.hooks = conf, keys, uploads, cache, hooks
        self.outputs: dict[tuple[str, str | None], Any] = {}
        self._scratch: tempfile.TemporaryDirectory | None = None
        self._last_use = None if keep is None else _last_uses(steps(conf, kind), keep)
        self.timings: dict = {}
        self.cpu_timings: dict = {}  # the same keys as timings, in process CPU seconds
        self.cached: list[tuple[str, str | None]] = []

    def load(self, stage: str, role: str | None) -> Any:
        return self.outputs[(stage, role)]

    def _workdir(self, stage: str, role: str | None) -> Path:
        if self._scratch is None:
            self._scratch = tempfile.TemporaryDirectory(prefix="prose-run-")
        path = Path(self._scratch.name) / f"{stage}-{role or 'pair'}"
        path.mkdir()
        return path

    def close(self) -> None:
        """Remove the temporary folder (arrays still open read on; their files go with them)."""
        if self._scratch is not None:
            self._scratch.cleanup()
            self._scratch = None

    def _release(self, stage: str, role: str | None) -> None:
        """Drop the outputs whose last reader was this step (``keep``)."""
        if self._last_use is None:
            return
        for output, last in self._last_use.items():
            if last == (stage, role):
                self.outputs.pop(output, None)

    def run(self, stage: Stage, role: str | None, kind: Kind = "registration") -> Any:
        key = self.keys["pair" if role is None else role].get(stage.name)
        start, cpu_start = time.perf_counter(), time.process_time()
        if self.hooks is not None:
            self.hooks.started(stage.name, role)
        inputs = StageInputs(self.conf, role, self.load, kind, self.uploads.get(role or ""), self.timings)
        cache, output = self.cache, stage.output
        cached = False
        if cache is not None and key is not None and output is not None and cache.has(stage.name, key):
            cached = True
            out = output.load(cache.path(stage.name, key))
            self.cached.append((stage.name, role))
        elif cache is not None and key is not None and stage.shared:
            with cache.publish(stage.name, key) as staging:
                inputs.workdir = staging
                out = stage.run(inputs)
                out.save(staging)
        else:
            inputs.workdir = self._workdir(stage.name, role)
            out = stage.run(inputs)
        self.outputs[(stage.name, role)] = out
        self._release(stage.name, role)
        seconds = round(time.perf_counter() - start, 4)
        for table, spent in ((self.timings, seconds), (self.cpu_timings, round(time.process_time() - cpu_start, 4))):
            if stage.scope == "capture":
                table.setdefault(role, {})[stage.name] = spent
            elif stage.name != "finalize":
                table[stage.name] = spent
        if self.hooks is not None:
            self.hooks.finished(stage.name, role, seconds, "done", cached, inputs.info)
        return out


def _last_uses(
    plan: list[tuple[Stage, str | None]], keep: frozenset[str]
) -> dict[tuple[str, str | None], tuple[str, str | None]]:
    """For every output of ``plan`` not in ``keep``: the last step that reads it (a capture
    stage reads its own capture's outputs, a pair stage both captures')."""
    last: dict[tuple[str, str | None], tuple[str, str | None]] = {}
    for stage, role in plan:
        for need in stage.needs:
            if need in keep:
                continue
            readers = [role] if BY_NAME[need].scope == "pair" or stage.scope == "capture" else list(ROLES)
            for r in readers:
                last[(need, None if BY_NAME[need].scope == "pair" else r)] = (stage.name, role)
    return last


def register_pair(
    conf: PipelineConfig,
    reference: str | Path,
    source: str | Path,
    artifacts: str | Path | None = None,
    hooks: StageHooks | None = None,
) -> PairResult:
    """Register ``source`` onto ``reference`` in this process. With ``artifacts``, every stage's
    output is kept in ``<artifacts>/<stage>/<key>/`` (and reused from there by a later run on the
    same inputs and configuration), and the result's files are written into ``artifacts``;
    ``hooks`` hear of each of its ``len(steps(conf, "registration"))`` stages."""
    start, cpu_start = time.perf_counter(), time.process_time()
    uploads = {"reference": Path(reference), "source": Path(source)}
    check(conf, uploads)
    keys = plan_keys(conf, {role: upload_digest(p) for role, p in uploads.items()})
    out = Path(artifacts) if artifacts is not None else None
    local = LocalRun(conf, keys, uploads, ArtifactCache(out) if out is not None else None, hooks, keep=RESULT_STAGES)
    *parsing, (finalize, _) = steps(conf, "registration")
    try:
        for stage, role in parsing:
            local.run(stage, role)
        local.timings["total"] = round(time.perf_counter() - start, 4)
        local.cpu_timings["total"] = round(time.process_time() - cpu_start, 4)
        result: Result = local.run(finalize, None)
    finally:
        local.close()
    if out is not None:
        result.save(out)
    ref, src = (
        ParsedCapture(local.load("decode", r), local.load("geometry", r), local.load("fusion", r)) for r in ROLES
    )
    return PairResult(
        ref,
        src,
        result.correspondences,
        result.registration,
        local.timings,
        result.document,
        cpu_timings=local.cpu_timings,
        result=result,
    )


def parse_capture(conf: PipelineConfig, capture: Capture, role: str = "reference") -> ParsedCapture:
    """The capture stages of one already decoded capture, in this process (no cache)."""
    local = LocalRun(conf, {role: {}}, {})
    local.outputs[("decode", role)] = capture
    for stage in CAPTURE_STAGES[1:]:
        if stage.enabled(conf):
            local.run(stage, role)
    return ParsedCapture(capture, local.outputs[("geometry", role)], local.outputs[("fusion", role)])
