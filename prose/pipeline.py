"""The PROSE chain, in process: each capture is parsed independently (geometry → segmentation →
fusion), then correspondence and registration produce the result document (``prose.io.result``).

Both uploads are probed and checked against the configured backends before any stage runs, so
an input the configuration cannot handle fails at once, never half-way.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import prose.stages.registration.register as registration

from prose.stages import fusion, geometry, listing, segmentation

from prose.stages.correspondence import matching
from prose.io.capture import Capture, load_capture, probe_capture
from prose.config import ConfigError, PipelineConfig
from prose.stages.fusion import Fusion
from prose.stages.geometry import Geometry
from prose.stages.listing import Listing
from prose.stages.correspondence.matching import Correspondences
from prose.stages.registration.result import Registration
from prose.io.result import build_result
from prose.stages.segmentation import Segmentation

ROLES = ("reference", "source")


@dataclass
class ParsedCapture:
    """Everything one capture produced; ``fusion.graph`` is its scene graph."""

    capture: Capture
    geometry: Geometry
    segmentation: Segmentation
    fusion: Fusion
    listing: Listing | None = None  # the VLM's object names (listing.backend 'vlm'), else None


@dataclass
class PairResult:
    reference: ParsedCapture
    source: ParsedCapture
    correspondences: Correspondences
    registration: Registration
    timings: dict
    document: dict


class Timer:
    """Wall time per named stage, in seconds."""

    def __init__(self) -> None:
        self.timings: dict = {}

    @contextmanager
    def stage(self, *keys: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            node = self.timings
            for k in keys[:-1]:
                node = node.setdefault(k, {})
            node[keys[-1]] = round(time.perf_counter() - start, 4)


def check_inputs(conf: PipelineConfig, paths: dict[str, str | Path]) -> None:
    """Probe every upload and refuse those the configured backends cannot use (raises CaptureError),
    and a configuration whose stages do not fit together or cannot run here (ConfigError)."""
    if conf.segmentation.backend == "sam3" and conf.listing.backend == "off":
        raise ConfigError("segmentation.backend = 'sam3' prompts with the listed object names, but listing.backend "
                          "is 'off'; set listing.backend to 'vlm' (and the vlm section to your server)")
    for path in paths.values():
        info = probe_capture(path, conf.capture)
        geometry.check(info.kind, info.has_depth, conf.geometry)
        segmentation.check(str(path), info.has_masks, conf.segmentation)


def parse_capture(conf: PipelineConfig, capture: Capture, timer: Timer, role: str,
                  artifacts: Path | None = None) -> ParsedCapture:
    """Geometry, object listing (when enabled), segmentation and fusion of one capture."""
    with timer.stage(role, "geometry"):
        geo = geometry.run(conf.geometry, capture)
    listed = None
    if conf.listing.backend == "vlm":
        with timer.stage(role, "listing"):
            listed = listing.run(conf.listing, conf.vlm, capture)
    with timer.stage(role, "segmentation"):
        seg = segmentation.run(conf.segmentation, capture, geo, names=listed.names if listed else None)
    with timer.stage(role, "fusion"):
        fused = fusion.run(conf.fusion, geo, seg)
    if artifacts is not None:
        with timer.stage(role, "write_artifacts"):
            for artifact in (geo, listed, seg, fused):
                if artifact is not None:
                    artifact.save(artifacts / role)
    return ParsedCapture(capture, geo, seg, fused, listed)


def register_pair(conf: PipelineConfig, reference: str | Path, source: str | Path,
                  artifacts: str | Path | None = None) -> PairResult:
    """Register ``source`` onto ``reference``; returns every stage's output and the result document."""
    timer = Timer()
    paths = {"reference": reference, "source": source}
    out = Path(artifacts) if artifacts is not None else None
    with timer.stage("total"):
        check_inputs(conf, paths)
        parsed = {}
        for role in ROLES:
            with timer.stage(role, "load"):
                capture = load_capture(paths[role], conf.capture, name=role)
            parsed[role] = parse_capture(conf, capture, timer, role, out)
        ref, src = parsed["reference"], parsed["source"]
        with timer.stage("correspondence"):
            corr = matching.run(conf.matcher, ref.fusion.graph, src.fusion.graph, captures=(ref, src),
                                vlm_conf=conf.vlm, metric=(ref.geometry.metric, src.geometry.metric))
        with timer.stage("registration"):
            reg = registration.register(ref.fusion.graph, src.fusion.graph, ref.geometry.down_points,
                                        src.geometry.down_points, corr.candidate_pairs, conf.registration,
                                        metric=(ref.geometry.metric, src.geometry.metric))
        corr.mark_selected(reg.supporting_pairs if reg.valid else [])
    document = build_result(conf, ref, src, corr, reg, timer.timings)
    if out is not None:
        from prose.io.artifacts import write_json

        corr.save(out)
        write_json(out / "registration.json", reg.to_json())
        write_json(out / "result.json", document)
    return PairResult(ref, src, corr, reg, timer.timings, document)
