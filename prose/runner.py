"""The in-process runner of the chain (``prose register``, :func:`register_pair`): the stages of
:data:`prose.chain.STAGES` in table order, their outputs kept in memory and, with an artifact
folder, saved to and reused from ``<folder>/<stage>/<key>/``. The service runs the same table as
queued jobs (``workers.run``)."""

from __future__ import annotations

import os
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from prose.blas import cpu_threads, share_cores
from prose.chain import BY_NAME, CAPTURE_STAGES, Kind, Stage, StageInputs, check, plan_keys, steps, upload_digest
from prose.config import PipelineConfig
from prose.fork import ForkedSteps, LockedHooks
from prose.io.artifacts import ArtifactCache
from prose.io.capture import Capture, CaptureInfo
from prose.io.result import ROLES, Result
from prose.models.availability import model_needs
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.parsed import ParsedCapture
from prose.stages.registration.result import Registration

#: The outputs :func:`register_pair` returns; the others are dropped once read.
RESULT_STAGES = frozenset({"decode", "geometry", "fusion", "correspondence", "registration"})

#: Captures of at most this many frames each are parsed side by side (:func:`side_by_side`). A
#: capture of 300 frames peaks at about 0.7 GB (docs/pipeline.md, "Cost against capture
#: length"), so two at once stay near 1.4 GB; longer ones run one after the other, and the memory
#: bound of one long capture holds for the pair.
SIDE_BY_SIDE_MAX_FRAMES = 300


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

    def scratch(self, name: str) -> Path:
        """A new empty folder ``name`` in this runner's temporary folder."""
        return self._workdir(name, None)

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


def side_by_side(conf: PipelineConfig, infos: Mapping[str, CaptureInfo], cores: int | None = None) -> bool:
    """Whether :func:`register_pair` parses the two captures side by side (the reference's
    stages in a forked child, :mod:`prose.fork`): where ``os.fork`` exists, this process may use
    two cores or more (``cores``, default :func:`prose.blas.cpu_threads`: ``OMP_NUM_THREADS`` where
    set), no stage loads a model (two processes would each load it, on one GPU) and each
    capture's frame count is known (a video's is not before decoding) and at most
    :data:`SIDE_BY_SIDE_MAX_FRAMES`."""
    cores = cpu_threads() if cores is None else cores
    frames = [info.n_frames for info in infos.values()]
    fits = all(n is not None and n <= SIDE_BY_SIDE_MAX_FRAMES for n in frames)
    models = any(model_needs(conf, info.has_depth) for info in infos.values())
    return hasattr(os, "fork") and cores >= 2 and fits and not models


def register_pair(
    conf: PipelineConfig,
    reference: str | Path,
    source: str | Path,
    artifacts: str | Path | None = None,
    hooks: StageHooks | None = None,
    parallel: bool | None = None,
) -> PairResult:
    """Register ``source`` onto ``reference`` here (the reference's capture stages in a forked
    child where they run side by side: ``parallel``). With ``artifacts``, every stage's
    output is kept in ``<artifacts>/<stage>/<key>/`` (and reused from there by a later run on the
    same inputs and configuration), and the result's files are written into ``artifacts``;
    ``hooks`` hear of each of its ``len(steps(conf, "registration"))`` stages. ``parallel``: parse
    the captures side by side (None: where :func:`side_by_side` says so); the result is the same
    either way, and the CPU timings count the child's (its steps', and in ``total`` all of its CPU)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    uploads = {"reference": Path(reference), "source": Path(source)}
    infos = check(conf, uploads)
    keys = plan_keys(conf, {role: upload_digest(p) for role, p in uploads.items()})
    out = Path(artifacts) if artifacts is not None else None
    local = LocalRun(conf, keys, uploads, ArtifactCache(out) if out is not None else None, hooks, keep=RESULT_STAGES)
    *parsing, (finalize, _) = steps(conf, "registration")
    try:
        child_cpu = 0.0
        if side_by_side(conf, infos) if parallel is None else parallel:
            parsing, child_cpu = _parse_side_by_side(local, parsing)
        for stage, role in parsing:
            local.run(stage, role)
        local.timings["total"] = round(time.perf_counter() - start, 4)
        local.cpu_timings["total"] = round(time.process_time() - cpu_start + child_cpu, 4)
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


def _parse_side_by_side(
    local: LocalRun, plan: list[tuple[Stage, str | None]]
) -> tuple[list[tuple[Stage, str | None]], float]:
    """The reference's capture steps of ``plan`` in a forked child, the source's here; returns
    the steps left (the pair's) and the child's CPU seconds."""
    child_steps = [step for step in plan if step[1] == "reference"]
    own = [step for step in plan if step[1] == "source"]
    rest = [step for step in plan if step[1] is None]
    later = {need for stage, _ in rest for need in stage.needs} | RESULT_STAGES
    private = local.cache is None
    cache = ArtifactCache(local.scratch("side-by-side")) if local.cache is None else local.cache
    hooks, lock = local.hooks, threading.Lock()
    child = ForkedSteps(local, child_steps, cache, lambda name: name in later, private, hooks, lock)
    if hooks is not None:
        local.hooks = LockedHooks(hooks, lock)
    try:
        with share_cores(2):
            child.start()
            for stage, role in own:
                local.run(stage, role)
        child.join()
    except BaseException:  # this side failed, or Ctrl-C: the child goes too
        child.kill()
        raise
    finally:
        local.hooks = hooks
    return rest, child.child_cpu_s


def parse_capture(conf: PipelineConfig, capture: Capture, role: str = "reference") -> ParsedCapture:
    """The capture stages of one already decoded capture, in this process (no cache)."""
    local = LocalRun(conf, {role: {}}, {})
    local.outputs[("decode", role)] = capture
    for stage in CAPTURE_STAGES[1:]:
        if stage.enabled(conf):
            local.run(stage, role)
    return ParsedCapture(capture, local.outputs[("geometry", role)], local.outputs[("fusion", role)])
