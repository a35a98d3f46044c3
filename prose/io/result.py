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
 "scene_graphs": {"reference": SceneGraph, "source": SceneGraph},
 "inputs": {"reference": {...}, "source": {...}},
 "timings_s": {"reference": {"load", "geometry", "segmentation", "fusion"}, "source": {...},
               "correspondence", "registration", "total"},
 "backends": {"geometry", "segmentation", "matcher", "descriptor"}}
```
Scene graphs follow ``prose.stages.scene_graph.SceneGraph.to_json``. Node ids are the fused ids.
The transform and the scene graphs are in the captures' own frames: where geometry rescaled a
non-metric RGB-D bundle (``inputs.*.capture_scale`` != 1, the camera-height prior), they are
mapped back (the registration artifact stays in the rescaled geometry frames).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from prose import __version__
from prose.config import PipelineConfig
from prose.stages.registration.descriptors import DESCRIPTOR
from prose.stages.registration.scale import scale_graph

if TYPE_CHECKING:
    from prose.stages.correspondence.matching import Correspondences
    from prose.pipeline import ParsedCapture
    from prose.stages.registration.result import Registration

SCHEMA = "prose.result/1"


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


def _input_json(parsed: "ParsedCapture") -> dict:
    cap, geo = parsed.capture, parsed.geometry
    return {"kind": cap.kind, "n_frames": cap.n_frames, "image_size": list(cap.image_size),
            "metric": bool(geo.metric), "capture_scale": geo.capture_scale, "n_points": int(len(geo.points)),
            "n_points_downsampled": int(len(geo.down_points)), "fusion": parsed.fusion.stats}


def to_capture_frames(matrix: np.ndarray, scale: float, reference_scale: float, source_scale: float) -> tuple[np.ndarray, float]:
    """A source -> reference similarity between the geometries (``[[s R, t], [0, 1]]``) expressed
    between the captures' own frames, given each geometry's ``capture_scale`` f (geometry =
    capture x f): ``diag(1/f_ref) @ T @ diag(f_src)``, scale ``s f_src / f_ref``."""
    out = np.array(matrix, float)
    out[:3, :3] *= source_scale / reference_scale
    out[:3, 3] /= reference_scale
    return out, float(scale) * source_scale / reference_scale


def graph_in_capture_frame(parsed: "ParsedCapture") -> dict:
    """The capture's scene graph JSON in its own frame (lengths divided by ``capture_scale``)."""
    graph, f = parsed.fusion.graph, parsed.geometry.capture_scale
    if f != 1.0:
        graph = scale_graph(graph, 1.0 / f)
    return graph.to_json()


def build_result(conf: PipelineConfig, reference: "ParsedCapture", source: "ParsedCapture",
                 corr: "Correspondences", reg: "Registration", timings: dict) -> dict:
    reg_doc = reg.to_json()
    matrix, scale = reg.transform, reg.scale
    if reg.valid:
        matrix, scale = to_capture_frames(matrix, scale, reference.geometry.capture_scale, source.geometry.capture_scale)
    return {
        "schema": SCHEMA,
        "prose_version": __version__,
        "transform": transform_json(matrix, scale, bool(reg_doc.get("scale_estimated", False))),
        "valid": bool(reg.valid),
        "reason": reg.reason,
        "registration": {k: reg_doc[k] for k in ("method", "score", "winner", "hypotheses") if k in reg_doc},
        "correspondences": [m.to_json() for m in corr.matches],
        "scene_graphs": {"reference": graph_in_capture_frame(reference), "source": graph_in_capture_frame(source)},
        "inputs": {"reference": _input_json(reference), "source": _input_json(source)},
        "timings_s": timings,
        "backends": {"geometry": conf.geometry.backend, "segmentation": conf.segmentation.backend,
                     "matcher": conf.matcher.backend, "descriptor": DESCRIPTOR},
    }
