"""The result document (schema ``prose.result/1``), returned by the CLI and by the service.

```
{"schema": "prose.result/1", "prose_version": str,
 "transform": {"matrix": 4x4 row-major (maps source-capture points into the reference frame),
               "rotation_quat_xyzw": [x, y, z, w], "translation": [x, y, z], "scale": float,
               "scale_estimated": bool},
 "valid": bool, "reason": str | null,
 "registration": {"method": "pairs" | "fallback" | "none", "score": float, "winner": [ref, src] | null,
                  "hypotheses": [...]},
 "correspondences": [{"reference_node", "source_node", "reference_label", "source_label",
                      "score", "consistent", "selected"}],
 "changes": {"evaluated": bool, "reason": str | null,
             "moved": [{"reference_node", "source_node", "reference_label", "source_label",
                        "translation": [x, y, z], "displacement_m", "rotation_deg": float | null,
                        "fit", "confidence", "matched_by": "matcher" | "changes",
                        "parts": {"reference": [id], "source": [id]},
                        "reference_place": Place, "source_place": Place}],
             "removed": [{"reference_node", "label", "centroid": [x, y, z], "confidence", "place": Place}],
             "added": [{"source_node", "label", "centroid", "confidence", "place": Place}],
             "in_place": [[ref, src]], "unobserved": {"reference": [id], "source": [id]},
             "small": {"reference": [id], "source": [id]}},
 "scene_graphs": {"reference": SceneGraph + {"cameras": [Camera]}, "source": ...},
 "inputs": {"reference": {"kind", "n_frames", "image_size", "metric", "frame", "capture_scale",
                          "n_points", "n_points_downsampled", "fusion"}, "source": {...}},
 "timings_s": {"reference": {"decode", "geometry", ["listing",] "segmentation", "fusion"},
               "source": {...}, "correspondence", "registration", "total"},
 "backends": {"geometry", "segmentation", "matcher", "descriptor"}}
```
Scene graphs follow ``prose.stages.scene_graph.SceneGraph.to_json``. Node ids are the fused ids.
Each scene graph also carries ``cameras``: one ``{"frame": name, "index": i, "timestamp": s | null,
"cam_to_world": 4x4 (OpenCV camera axes), "intrinsics": 3x3 (pixels of the decoded frame)}`` per
frame the geometry used, in the same frame as the graph: for an RGB-only capture these are the
geometry model's estimated poses. ``inputs.<role>.frame`` says which frame that is: ``"capture"``
(the capture's own world frame: its depth and poses, or a model aligned to the device's poses) or
``"model"`` (the geometry model's frame: its first camera, at the scale of the camera-height
prior); ``inputs.<role>.metric`` whether its lengths are metres. ``transform`` maps the source's
frame into the reference's, so with two ``"capture"`` frames it relates the devices' own world
frames.
``changes`` (:mod:`prose.stages.changes`, whose docstring defines every rule): which objects moved,
were removed (reference only) or added (source only) between the captures, positions and
translations in the reference capture's frame, confidences in [0, 1]. ``Place`` is ``{"observed":
share of the node's points the other capture's depth saw, "free": share of those seen empty}``;
a node the other capture did not see enough of is ``unobserved`` (never removed or added), one
too small to judge is ``small``. With an invalid registration ``evaluated`` is false, ``reason``
says why and every list is empty.
The transform and the scene graphs are in the captures' own frames: where geometry rescaled a
non-metric RGB-D bundle (``inputs.*.capture_scale`` != 1, the camera-height prior), they are
mapped back (the registration artifact stays in the rescaled geometry frames).

The finalize stage's output is a :class:`Result` (a registration) or a :class:`ScanResult` (one
capture parsed for reuse); ``save`` writes the files a job folder (or ``prose register
--artifacts``) holds: ``result.json``, ``<role>_scene_graph.json``, ``<role>_cloud.ply`` (the
downsampled cloud in the capture's own frame), ``correspondence.json`` and ``registration.json``
(with ``selected`` marks), the VLM matcher's ``set_of_marks_*.jpg`` and ``report.html`` (the
HTML report, :mod:`prose.io.report`); a scan writes
``scan.json``, ``reference_scene_graph.json`` and ``reference_cloud.ply``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from prose import __version__
from prose.config import PipelineConfig
from prose.io import report
from prose.io.artifacts import write_bytes, write_json
from prose.io.ply import read_ply, write_ply
from prose.stages import changes
from prose.stages.correspondence.correspondences import ARTIFACT as CORRESPONDENCE_FILE
from prose.stages.correspondence.correspondences import Correspondences
from prose.stages.parsed import ParsedCapture
from prose.stages.registration.descriptors import DESCRIPTOR
from prose.stages.registration.result import Registration
from prose.stages.registration.scale import scale_graph

SCHEMA = "prose.result/1"
ROLES = ("reference", "source")
#: Name prefix of the VLM matcher's images in a job folder (their names inside the correspondence artifact follow it).
IMAGE_PREFIX = "set_of_marks_"
#: The HTML report in a job folder (:mod:`prose.io.report`).
REPORT = "report.html"


def transform_json(matrix: np.ndarray, scale: float = 1.0, scale_estimated: bool = False) -> dict:
    """The ``transform`` block; ``matrix`` is [[sR, t], [0, 1]] with a proper rotation R."""
    matrix = np.asarray(matrix, float)
    rot = matrix[:3, :3] / scale
    return {
        "matrix": np.round(matrix, 8).tolist(),
        "rotation_quat_xyzw": np.round(Rotation.from_matrix(rot).as_quat(), 8).tolist(),
        "translation": np.round(matrix[:3, 3], 8).tolist(),
        "scale": float(scale),
        "scale_estimated": bool(scale_estimated),
    }


def input_json(parsed: ParsedCapture) -> dict:
    """The ``inputs.<role>`` block: what the capture was and how much geometry it gave."""
    cap, geo = parsed.capture, parsed.geometry
    return {
        "kind": cap.kind,
        "n_frames": cap.n_frames,
        "image_size": list(cap.image_size),
        "metric": bool(geo.metric),
        "frame": geo.info.get("frame", "capture"),
        "capture_scale": geo.capture_scale,
        "n_points": int(geo.n_points),
        "n_points_downsampled": int(len(geo.down_points)),
        "fusion": parsed.fusion.stats,
    }


def to_capture_frames(
    matrix: np.ndarray, scale: float, reference_scale: float, source_scale: float
) -> tuple[np.ndarray, float]:
    """A source -> reference similarity between the geometries (``[[s R, t], [0, 1]]``) expressed
    between the captures' own frames, given each geometry's ``capture_scale`` f (geometry =
    capture x f): ``diag(1/f_ref) @ T @ diag(f_src)``, scale ``s f_src / f_ref``."""
    out = np.array(matrix, float)
    out[:3, :3] *= source_scale / reference_scale
    out[:3, 3] /= reference_scale
    return out, float(scale) * source_scale / reference_scale


def graph_in_capture_frame(parsed: ParsedCapture) -> dict:
    """The capture's scene graph JSON in its own frame (lengths divided by ``capture_scale``),
    with the cameras of its frames."""
    graph, f = parsed.graph, parsed.geometry.capture_scale
    return {**(graph if f == 1.0 else scale_graph(graph, 1.0 / f)).to_json(), "cameras": cameras_json(parsed)}


def cameras_json(parsed: ParsedCapture) -> list[dict]:
    """Every frame's camera in the capture's own frame: camera-to-world (OpenCV axes) and K."""
    geo, cap = parsed.geometry, parsed.capture
    c2w = np.array(geo.cam_to_world, float)
    c2w[:, :3, 3] /= geo.capture_scale
    stamps = cap.timestamps if cap.timestamps is not None else [None] * cap.n_frames
    return [
        {
            "frame": name,
            "index": i,
            "timestamp": None if t is None or not np.isfinite(t) else round(float(t), 6),
            "cam_to_world": np.round(c2w[i], 8).tolist(),
            "intrinsics": np.round(geo.intrinsics[i], 6).tolist(),
        }
        for i, (name, t) in enumerate(zip(cap.frame_names, stamps))
    ]


def cloud_in_capture_frame(parsed: ParsedCapture) -> tuple[np.ndarray, np.ndarray]:
    """The downsampled cloud (points, colours) in the capture's own frame."""
    geo = parsed.geometry
    return geo.down_points / np.float32(geo.capture_scale), geo.down_colors


def build_result(
    conf: PipelineConfig,
    reference: ParsedCapture,
    source: ParsedCapture,
    corr: Correspondences,
    reg: Registration,
    timings: dict,
) -> dict:
    """The ``prose.result/1`` document (module docstring)."""
    reg_doc = reg.to_json()
    matrix, scale = reg.transform, reg.scale
    if reg.valid:
        matrix, scale = to_capture_frames(
            matrix, scale, reference.geometry.capture_scale, source.geometry.capture_scale
        )
    return {
        "schema": SCHEMA,
        "prose_version": __version__,
        "transform": transform_json(matrix, scale, bool(reg_doc.get("scale_estimated", False))),
        "valid": bool(reg.valid),
        "reason": reg.reason,
        "registration": {k: reg_doc[k] for k in ("method", "score", "winner", "hypotheses") if k in reg_doc},
        "correspondences": [m.to_json() for m in corr.matches],
        "changes": changes.detect(conf, reference, source, corr, reg),
        "scene_graphs": {"reference": graph_in_capture_frame(reference), "source": graph_in_capture_frame(source)},
        "inputs": {"reference": input_json(reference), "source": input_json(source)},
        "timings_s": timings,
        "backends": {
            "geometry": conf.geometry.backend,
            "segmentation": conf.segmentation.backend,
            "matcher": conf.matcher.backend,
            "descriptor": DESCRIPTOR,
        },
    }


@dataclass
class Result:
    """A registration's outputs: the document and the files beside it (module docstring).
    ``clouds``: role -> (points, colours) in the capture's own frame."""

    document: dict
    clouds: dict[str, tuple[np.ndarray, np.ndarray]]
    correspondences: Correspondences
    registration: Registration
    images: dict[str, bytes] = field(default_factory=dict, repr=False)
    #: role -> node id -> data URI of the node's crop (:func:`prose.io.report.thumbnails`).
    thumbnails: dict[str, dict[int, str]] = field(default_factory=dict, repr=False)
    #: ``report.html`` as loaded from a job folder (None: rendered on demand by :meth:`report_html`).
    html: str | None = field(default=None, repr=False)

    @classmethod
    def build(
        cls,
        conf: PipelineConfig,
        parsed: dict[str, ParsedCapture],
        corr: Correspondences,
        reg: Registration,
        timings: dict,
    ) -> Result:
        """``selected`` marks the correspondences that support the returned transform."""
        corr.mark_selected(reg.supporting_pairs if reg.valid else [])
        document = build_result(conf, parsed["reference"], parsed["source"], corr, reg, timings)
        images = {f"{IMAGE_PREFIX}{Path(name).name}": data for name, data in corr.images.items()}
        thumbs = report.thumbnails(parsed, report.shown_nodes(document))
        return cls(document, {r: cloud_in_capture_frame(parsed[r]) for r in ROLES}, corr, reg, images, thumbs)

    def report_html(self) -> str:
        """The HTML report of this registration (:mod:`prose.io.report`)."""
        if self.html is None:
            self.html = report.render(
                self.document, self.clouds, self.correspondences.info, self.images, self.thumbnails
            )
        return self.html

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        for role in ROLES:
            write_ply(directory / f"{role}_cloud.ply", *self.clouds[role])
            write_json(directory / f"{role}_scene_graph.json", self.document["scene_graphs"][role])
        write_json(directory / CORRESPONDENCE_FILE, self.correspondences.to_json())
        self.registration.save(directory)
        for name, data in self.images.items():
            write_bytes(directory / name, data)
        write_bytes(directory / REPORT, self.report_html().encode("utf-8"))
        write_json(directory / "result.json", self.document)

    @classmethod
    def load(cls, directory: str | Path) -> Result:
        directory = Path(directory)
        corr = Correspondences.from_json(json.loads((directory / CORRESPONDENCE_FILE).read_text()))
        images = {p.name: p.read_bytes() for p in sorted(directory.glob(f"{IMAGE_PREFIX}*.jpg"))}
        page = directory / REPORT
        return cls(
            json.loads((directory / "result.json").read_text()),
            {r: read_ply(directory / f"{r}_cloud.ply") for r in ROLES},
            corr,
            Registration.load(directory),
            images,
            html=page.read_text(encoding="utf-8") if page.is_file() else None,
        )


@dataclass
class ScanResult:
    """A scan's outputs: ``scan.json`` (the scene graph and what the capture was) and the cloud."""

    document: dict
    cloud: tuple[np.ndarray, np.ndarray]

    @classmethod
    def build(cls, parsed: ParsedCapture) -> ScanResult:
        info = {k: v for k, v in input_json(parsed).items() if k not in ("n_points", "capture_scale")}
        return cls({"scene_graph": graph_in_capture_frame(parsed), "input": info}, cloud_in_capture_frame(parsed))

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        write_ply(directory / "reference_cloud.ply", *self.cloud)
        write_json(directory / "reference_scene_graph.json", self.document["scene_graph"])
        write_json(directory / "scan.json", self.document)

    @classmethod
    def load(cls, directory: str | Path) -> ScanResult:
        directory = Path(directory)
        return cls(json.loads((directory / "scan.json").read_text()), read_ply(directory / "reference_cloud.ply"))
