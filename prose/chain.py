"""The PROSE chain, declared once: every stage, what it reads, what it writes, which queue runs
it and which configuration sections it depends on (:data:`STAGES`).

Two runners execute this one table:

- in process (``prose register``, :func:`prose.runner.register_pair`): the stages in table order,
  their outputs kept in memory and, with an artifact folder, saved to and reused from
  ``<folder>/<stage>/<key>/``;
- as queued jobs (the service): one RQ job per stage and capture (``workers.run.run_stage``),
  reading and writing the same keys in the shared store.

Each stage's runner takes a :class:`StageInputs` and returns its output object, which has
``save(directory)`` / ``load(directory)`` (``docs/artifacts.md``). ``scope="capture"`` stages run
once per capture and read the same capture's earlier outputs; ``scope="pair"`` stages read both
captures' outputs and earlier pair stages. A stage's key hashes its name, its configuration
sections and its inputs' keys (an upload's digest for ``decode``), so the same inputs and
configuration give the same key, wherever they ran.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

from prose.blas import single_threaded
from prose.config import ConfigError, PipelineConfig
from prose.io.capture import Capture, CaptureInfo, load_capture, probe_capture
from prose.io.result import ROLES, Result, ScanResult
from prose.models.availability import check_models
from prose.stages import correspondence, fusion, geometry, listing, segmentation
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.stages.listing import Listing
from prose.stages.parsed import ParsedCapture
from prose.stages.registration import register as registration
from prose.stages.registration.result import Registration
from prose.stages.segmentation import Segmentation

Queue = Literal["gpu", "vlm", "cpu"]
#: The queues of the table: ``gpu`` (geometry and segmentation models), ``vlm`` (stages that wait
#: on the VLM server), ``cpu`` (everything else).
QUEUES: tuple[Queue, ...] = ("gpu", "vlm", "cpu")
Kind = Literal["registration", "scan"]
#: Bump when a runner's output format changes, so older artifacts are not reused.
KEY_VERSION = "2"


@dataclass
class StageInputs:
    """What a runner sees: the configuration, its capture (``role``; None for pair stages), the
    outputs of earlier stages (``get``), and, for ``decode``, the upload; ``info`` is reported
    with the stage's progress; ``timings`` (finalize) are the seconds each stage took;
    ``workdir`` is an empty folder where the stage may write its large arrays as it makes them
    (the output's staging folder where it is saved, so its ``save`` keeps them in place)."""

    conf: PipelineConfig
    role: str | None
    load: Callable[[str, str | None], Any]
    kind: Kind = "registration"
    upload: Path | None = None
    timings: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    workdir: Path | None = None

    def get(self, stage: str, role: str | None = None) -> Any:
        """The output of ``stage`` for ``role`` (default: this stage's own capture)."""
        return self.load(stage, role or self.role)

    def parsed(self, role: str) -> ParsedCapture:
        return ParsedCapture(self.get("decode", role), self.get("geometry", role), self.get("fusion", role))


class Artifact(Protocol):
    """What a stage's output class has (docs/artifacts.md): saved to and loaded from a folder."""

    def save(self, directory: str | Path) -> None: ...

    @classmethod
    def load(cls, directory: str | Path) -> Any: ...


@dataclass(frozen=True)
class Stage:
    name: str
    queue: Queue
    scope: Literal["capture", "pair"]
    needs: tuple[str, ...]
    config: tuple[str, ...]  # PipelineConfig sections whose fingerprint enters the key
    output: type[Artifact] | None  # None: never read by a later stage
    run: Callable[[StageInputs], Any]
    enabled: Callable[[PipelineConfig], bool] = lambda conf: True
    shared: bool = True  # False: the job's own outputs, never reused by another job


# --------------------------------------------------------------------------- runners


def run_decode(i: StageInputs) -> Capture:
    """The capture, checked against the configured backends (not their models: decode runs on a
    CPU worker; each model is checked by the stage that loads it). Its frames are decoded into
    the workdir's ``.npy`` files one at a time, so a long capture is never in memory whole."""
    if i.upload is None:
        raise ValueError(f"decode of {i.role}: no upload to decode")
    capture = load_capture(i.upload, i.conf.capture, name=i.role, into=i.workdir)
    geometry.check(capture.kind, capture.has_depth, i.conf.geometry, models=False)
    segmentation.check(str(i.upload), capture.masks is not None, i.conf.segmentation, models=False)
    i.info.update(n_frames=capture.n_frames, kind=capture.kind)
    return capture


@single_threaded
def run_geometry(i: StageInputs) -> Geometry:
    capture = i.get("decode")
    check_models(i.conf, capture.has_depth, "geometry")
    geo = geometry.run(i.conf.geometry, capture)
    i.info.update(n_points=int(len(geo.down_points)))
    return geo


def listing_enabled(conf: PipelineConfig) -> bool:
    return conf.listing.backend != "off"


def run_listing(i: StageInputs) -> Listing:
    listed = listing.run(i.conf.listing, i.conf.vlm, i.get("decode"))
    i.info.update(n_names=len(listed.names), failed_batches=len(listed.failures))
    return listed


@single_threaded
def run_segmentation(i: StageInputs) -> Segmentation:
    names = i.get("listing").names if listing_enabled(i.conf) else None
    check_models(i.conf, i.get("decode").has_depth, "segmentation")
    seg = segmentation.run(i.conf.segmentation, i.get("decode"), i.get("geometry"), names=names)
    i.info.update(n_instances=len(seg.names))
    return seg


@single_threaded
def run_fusion(i: StageInputs) -> Fusion:
    fused = fusion.run(i.conf.fusion, i.get("geometry"), i.get("segmentation"))
    i.info.update(n_nodes=len(fused.graph.nodes))
    return fused


def run_correspondence(i: StageInputs) -> Correspondences:
    ref, src = (i.parsed(r) for r in ROLES)
    corr = correspondence.run(
        i.conf.matcher,
        ref.graph,
        src.graph,
        captures=(ref, src),
        vlm_conf=i.conf.vlm,
        metric=(ref.geometry.metric, src.geometry.metric),
    )
    i.info.update(n_matches=len(corr.matches))
    return corr


@single_threaded
def run_registration(i: StageInputs) -> Registration:
    geos = [i.get("geometry", r) for r in ROLES]
    reg = registration.register(
        i.get("fusion", "reference").graph,
        i.get("fusion", "source").graph,
        geos[0].down_points,
        geos[1].down_points,
        i.get("correspondence").candidate_pairs,
        registration.noise_scaled(i.conf.registration, max(g.noise_scale for g in geos)),
        metric=(geos[0].metric, geos[1].metric),
    )
    i.info.update(valid=bool(reg.valid), method=reg.method)
    return reg


def run_finalize(i: StageInputs) -> Result | ScanResult:
    """The job's own outputs (:mod:`prose.io.result`): a registration's result document, or a
    scan's summary of the reference capture."""
    if i.kind == "scan":
        return ScanResult.build(i.parsed("reference"))
    result = Result.build(
        i.conf, {r: i.parsed(r) for r in ROLES}, i.get("correspondence"), i.get("registration"), i.timings
    )
    i.info.update(valid=result.document["valid"])
    return result


STAGES: tuple[Stage, ...] = (
    Stage("decode", "cpu", "capture", (), ("capture",), Capture, run_decode),
    Stage("geometry", "gpu", "capture", ("decode",), ("geometry",), Geometry, run_geometry),
    Stage(
        "listing",
        "vlm",
        "capture",
        ("decode", "geometry"),
        ("listing", "vlm"),
        Listing,
        run_listing,
        enabled=listing_enabled,
    ),
    Stage(
        "segmentation",
        "gpu",
        "capture",
        ("decode", "geometry", "listing"),
        ("segmentation",),
        Segmentation,
        run_segmentation,
    ),
    Stage("fusion", "cpu", "capture", ("geometry", "segmentation"), ("fusion",), Fusion, run_fusion),
    Stage(
        "correspondence",
        "vlm",
        "pair",
        ("decode", "geometry", "fusion"),
        ("matcher", "vlm"),
        Correspondences,
        run_correspondence,
    ),
    Stage(
        "registration",
        "cpu",
        "pair",
        ("geometry", "fusion", "correspondence"),
        ("registration",),
        Registration,
        run_registration,
    ),
    Stage(
        "finalize",
        "cpu",
        "pair",
        ("decode", "geometry", "fusion", "correspondence", "registration"),
        (),
        None,
        run_finalize,
        shared=False,
    ),
)
BY_NAME = {s.name: s for s in STAGES}
CAPTURE_STAGES = tuple(s for s in STAGES if s.scope == "capture")
PAIR_STAGES = tuple(s for s in STAGES if s.scope == "pair")


# --------------------------------------------------------------------------- admission and keys


def check(conf: PipelineConfig, paths: Mapping[str, str | Path], models: bool = True) -> dict[str, CaptureInfo]:
    """Probe every upload and refuse, before any stage runs, one the configured backends cannot
    use (CaptureError), a configuration whose stages do not fit together (ConfigError), and
    (``models``: ``prose register``, its own worker) a model that cannot run here (ConfigError).
    The service's admission checks with ``models=False``: its workers check the models and
    advertise them. Returns each role's probe."""
    if conf.segmentation.backend == "sam3" and not listing_enabled(conf):
        raise ConfigError(
            "segmentation.backend = 'sam3' prompts with the listed object names, but listing.backend "
            "is 'off'; set listing.backend to 'vlm' (and the vlm section to your server)"
        )
    correspondence.check(conf.matcher)
    infos = {}
    for role, path in paths.items():
        info = infos[role] = probe_capture(path, conf.capture)
        geometry.check(info.kind, info.has_depth, conf.geometry, models=False)
        segmentation.check(str(path), info.has_masks, conf.segmentation, models=False)
        if models:
            check_models(conf, info.has_depth)
    return infos


def stage_key(stage: Stage, conf: PipelineConfig, input_keys: list[str]) -> str:
    """Hash of the stage, its configuration sections and its inputs' keys."""
    sections = [getattr(conf, s).fingerprint() for s in stage.config]
    blob = json.dumps([stage.name, KEY_VERSION, sections, input_keys])
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def capture_keys(conf: PipelineConfig, upload_digest: str) -> dict[str, str | None]:
    """Key of every capture stage of one capture (None: the stage is disabled)."""
    keys: dict[str, str | None] = {}
    for stage in CAPTURE_STAGES:
        if not stage.enabled(conf):
            keys[stage.name] = None
            continue
        inputs = [upload_digest] if stage.name == "decode" else [keys[n] or f"off:{n}" for n in stage.needs]
        keys[stage.name] = stage_key(stage, conf, inputs)
    return keys


def pair_keys(conf: PipelineConfig, role_keys: dict[str, dict[str, str | None]]) -> dict[str, str | None]:
    """Key of every pair stage, from both captures' keys (None: disabled, or not shared)."""
    keys: dict[str, str | None] = {}
    for stage in PAIR_STAGES:
        inputs: list[str] = []
        for need in stage.needs:
            if BY_NAME[need].scope == "capture":
                inputs += [role_keys[r][need] or f"off:{need}" for r in ROLES]
            else:
                inputs.append(keys[need] or f"off:{need}")
        keys[stage.name] = stage_key(stage, conf, inputs) if stage.enabled(conf) and stage.shared else None
    return keys


def upload_digest(path: str | Path) -> str:
    """sha256 of an upload as the service computes it while streaming (a file's bytes); a folder
    hashes its files' relative paths and contents, in sorted order."""
    path = Path(path)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        if file is not path:
            digest.update(file.relative_to(path).as_posix().encode() + b"\0")
        with open(file, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()


def steps(conf: PipelineConfig, kind: Kind) -> list[tuple[Stage, str | None]]:
    """The (stage, role) runs of a ``kind`` job in table order: each enabled capture stage per
    capture (the reference only for a scan), then the pair stages once (role None); a scan ends
    with finalize, run for its reference."""
    roles = ("reference",) if kind == "scan" else ROLES
    out: list[tuple[Stage, str | None]] = []
    for stage in STAGES:
        if not stage.enabled(conf):
            continue
        if stage.scope == "capture":
            out += [(stage, role) for role in roles]
        elif kind == "registration":
            out.append((stage, None))
        elif stage.name == "finalize":
            out.append((stage, "reference"))
    return out


def plan_keys(conf: PipelineConfig, digests: dict[str, str]) -> dict[str, dict[str, str | None]]:
    """Every stage's key of a registration of the uploads with these digests."""
    keys = {role: capture_keys(conf, digests[role]) for role in digests}
    if set(digests) == set(ROLES):
        keys["pair"] = pair_keys(conf, keys)
    return keys
