"""The stage table: what each RQ stage job reads, runs and writes.

Adding a stage is one :class:`StageSpec` in :data:`STAGES` (plus its runner): the chain, the
artifact keys, the queues, the progress report and the timeouts all follow from the table.

- ``scope="capture"`` stages run once per capture (reference and source in parallel) and read
  their ``needs`` of the same capture; ``scope="pair"`` stages read ``needs`` of both captures
  (capture stages) and earlier pair stages.
- ``config`` names the :class:`~prose.config.PipelineConfig` sections whose fingerprint enters the
  artifact key; with the input keys this makes the key, so the same inputs and configuration
  reuse the artifact.
- ``enabled(conf)`` False: the stage is marked done with no artifact and not enqueued.

Runners get a :class:`StageContext` and write their artifact into ``ctx.out``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from prose.stages import fusion, geometry, listing, segmentation

from prose.stages.correspondence import matching

import prose.stages.registration.register as registration
from prose.io.capture import load_capture
from prose.config import PipelineConfig
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.stages.listing import Listing
from prose.pipeline import ParsedCapture
from prose.stages.segmentation import Segmentation
from prose.io.stage_io import (load_capture_artifact, load_correspondences, save_capture,
                            save_correspondences)

ROLES = ("reference", "source")
#: Bump when a runner's output format changes, so old artifacts are not reused.
KEY_VERSION = "1"


class StageError(RuntimeError):
    """A stage that cannot run with this configuration (the message says why and what to do)."""


@dataclass
class StageContext:
    conf: PipelineConfig
    role: str | None                      # None for pair stages
    out: Path                             # staging folder of this stage's artifact
    inputs: Callable[[str, str | None], Path]   # (stage, role) -> artifact folder
    upload: Path | None = None            # decode only: the streamed upload
    job: dict = field(default_factory=dict)   # the job record, with "progress" (finalize)
    info: dict = field(default_factory=dict)  # written into the progress entry


@dataclass(frozen=True)
class StageSpec:
    name: str
    queue: str                            # "gpu" | "vlm" | "cpu"
    scope: str                            # "capture" | "pair"
    needs: tuple[str, ...]
    config: tuple[str, ...]
    run: Callable[[StageContext], None]
    enabled: Callable[[PipelineConfig], bool] = lambda conf: True
    shared: bool = True                   # False: writes into the job's own folder, never reused


# --------------------------------------------------------------------------- runners


def run_decode(ctx: StageContext) -> None:
    capture = load_capture(ctx.upload, ctx.conf.capture, name=ctx.role)
    geometry.check(capture.kind, capture.has_depth, ctx.conf.geometry)
    segmentation.check(str(ctx.upload), capture.masks is not None, ctx.conf.segmentation)
    save_capture(capture, ctx.out)
    ctx.info.update(n_frames=capture.n_frames, kind=capture.kind)


def run_geometry(ctx: StageContext) -> None:
    capture = load_capture_artifact(ctx.inputs("decode", ctx.role))
    geo = geometry.run(ctx.conf.geometry, capture)
    geo.save(ctx.out)
    ctx.info.update(n_points=int(len(geo.down_points)))


def listing_enabled(conf: PipelineConfig) -> bool:
    return conf.listing.backend != "off"


def run_listing(ctx: StageContext) -> None:
    capture = load_capture_artifact(ctx.inputs("decode", ctx.role))
    listed = listing.run(ctx.conf.listing, ctx.conf.vlm, capture)
    listed.save(ctx.out)
    ctx.info.update(n_names=len(listed.names), failed_batches=len(listed.failures))


def run_segmentation(ctx: StageContext) -> None:
    capture = load_capture_artifact(ctx.inputs("decode", ctx.role))
    geo = Geometry.load(ctx.inputs("geometry", ctx.role))
    names = Listing.load(ctx.inputs("listing", ctx.role)).names if listing_enabled(ctx.conf) else None
    seg = segmentation.run(ctx.conf.segmentation, capture, geo, names=names)
    seg.save(ctx.out)
    ctx.info.update(n_instances=len(seg.names))


def run_fusion(ctx: StageContext) -> None:
    geo = Geometry.load(ctx.inputs("geometry", ctx.role))
    seg = Segmentation.load(ctx.inputs("segmentation", ctx.role))
    fused = fusion.run(ctx.conf.fusion, geo, seg)
    fused.save(ctx.out)
    ctx.info.update(n_nodes=len(fused.graph.nodes))


def run_correspondence(ctx: StageContext) -> None:
    fused = [Fusion.load(ctx.inputs("fusion", r)) for r in ROLES]
    captures = None
    if ctx.conf.matcher.backend != "appearance":
        # The VLM matchers render crops and context frames from the captures' images and fused
        # label maps (the simulated one also reads the capture's ground-truth masks).
        captures = tuple(ParsedCapture(load_capture_artifact(ctx.inputs("decode", r)),
                                       Geometry.load(ctx.inputs("geometry", r)), None, f)
                         for r, f in zip(ROLES, fused))
    metric = tuple(bool(json.loads((ctx.inputs("geometry", r) / "geometry.json").read_text())["metric"]) for r in ROLES)
    corr = matching.run(ctx.conf.matcher, fused[0].graph, fused[1].graph, captures=captures,
                        vlm_conf=ctx.conf.vlm, metric=metric)
    corr.save(ctx.out)
    ctx.info.update(n_matches=len(corr.matches))


def run_registration(ctx: StageContext) -> None:
    graphs = [Fusion.load(ctx.inputs("fusion", r)).graph for r in ROLES]
    geos = [Geometry.load(ctx.inputs("geometry", r)) for r in ROLES]
    corr = load_correspondences(ctx.inputs("correspondence", None))
    reg = registration.register(graphs[0], graphs[1], geos[0].down_points, geos[1].down_points,
                                corr.candidate_pairs, ctx.conf.registration,
                                metric=(geos[0].metric, geos[1].metric))
    corr.mark_selected(reg.supporting_pairs if reg.valid else [])
    save_correspondences(corr, ctx.out)
    from prose.io.artifacts import write_json

    write_json(ctx.out / "registration.json", reg.to_json())
    ctx.info.update(valid=bool(reg.valid), method=reg.method)


def run_finalize(ctx: StageContext) -> None:
    """The job's own outputs, in ``ctx.out`` (the job folder): a scan's ``scan.json``, or a
    registration's ``result.json`` (the ``prose register`` document) and PLY clouds."""
    from workers.results import finalize_registration, finalize_scan

    (finalize_scan if ctx.job["kind"] == "scan" else finalize_registration)(ctx)


STAGES: tuple[StageSpec, ...] = (
    StageSpec("decode", "cpu", "capture", (), ("capture",), run_decode),
    StageSpec("geometry", "gpu", "capture", ("decode",), ("geometry",), run_geometry),
    StageSpec("listing", "vlm", "capture", ("decode", "geometry"), ("listing", "vlm"), run_listing,
              enabled=listing_enabled),
    StageSpec("segmentation", "gpu", "capture", ("decode", "geometry", "listing"), ("segmentation",),
              run_segmentation),
    StageSpec("fusion", "cpu", "capture", ("geometry", "segmentation"), ("fusion",), run_fusion),
    StageSpec("correspondence", "vlm", "pair", ("decode", "geometry", "fusion"), ("matcher", "vlm"),
              run_correspondence),
    StageSpec("registration", "cpu", "pair", ("geometry", "fusion", "correspondence"), ("registration",),
              run_registration),
    StageSpec("finalize", "cpu", "pair", ("decode", "geometry", "fusion", "correspondence", "registration"), (), run_finalize,
              shared=False),
)
BY_NAME = {s.name: s for s in STAGES}
CAPTURE_STAGES = tuple(s for s in STAGES if s.scope == "capture")
PAIR_STAGES = tuple(s for s in STAGES if s.scope == "pair")


def section_fingerprint(conf: PipelineConfig, section: str) -> str:
    value = getattr(conf, section, None)
    return "absent" if value is None else value.fingerprint()


def stage_key(spec: StageSpec, conf: PipelineConfig, input_keys: list[str]) -> str:
    """Hash of the stage, its config sections and its inputs' keys (an upload digest for decode)."""
    blob = json.dumps([spec.name, KEY_VERSION, [section_fingerprint(conf, s) for s in spec.config], input_keys])
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def capture_keys(conf: PipelineConfig, upload_digest: str) -> dict[str, str | None]:
    """Artifact key of every capture stage of one capture (None: stage disabled)."""
    keys: dict[str, str | None] = {}
    for spec in CAPTURE_STAGES:
        if not spec.enabled(conf):
            keys[spec.name] = None
            continue
        inputs = [upload_digest] if spec.name == "decode" else [keys[n] or f"off:{n}" for n in spec.needs]
        keys[spec.name] = stage_key(spec, conf, inputs)
    return keys


def pair_keys(conf: PipelineConfig, role_keys: dict[str, dict[str, str | None]]) -> dict[str, str | None]:
    keys: dict[str, str | None] = {}
    for spec in PAIR_STAGES:
        inputs = []
        for n in spec.needs:
            if BY_NAME[n].scope == "capture":
                inputs += [role_keys[r][n] or f"off:{n}" for r in ROLES]
            else:
                inputs.append(keys[n] or f"off:{n}")
        keys[spec.name] = stage_key(spec, conf, inputs) if spec.enabled(conf) else None
    return keys
