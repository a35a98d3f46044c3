"""The HTML report of one registration (``report.html``): the result document made readable.

:func:`render` builds one self-contained page from a :class:`~prose.io.result.Result` (the
document, the clouds, the correspondences and registration, the VLM matcher's images) and the
node thumbnails :func:`thumbnails` cuts at finalize from the captures' best frames. Nothing is
fetched when the page is viewed: plotly.js (from the ``plotly`` package) is inlined and every
image is a ``data:`` URI. The page says whether the registration is valid and why (why the
winner won, or why it was refused, in words), shows the top-down view of both scene graphs in
the reference frame with the matches and the changes, the two clouds before and after the
transform (interactive 3-D), the matches with thumbnails (and the VLM's answers and Set-of-Marks
images when it matched), the changes, the hypotheses and their scores, and the stage timings.

Counts shown on the page carry ``data-count="<name>"`` attributes, so a test can compare them
with the document (:func:`counts`).
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from prose.io import report_plots as plots
from prose.io.report_text import hypothesis_rows, timing_rows, verdict
from prose.stages.correspondence.set_of_marks import CaptureView, Renderer
from prose.stages.parsed import ParsedCapture
from prose.stages.registration.scoring import subsample

TEMPLATE = Path(__file__).with_name("templates") / "report.html.j2"
#: Points per capture in the 3-D views and the top-down view (evenly strided).
CLOUD_POINTS = 3000
THUMB_PX = 96
#: At most this many thumbnails per capture (the largest nodes first), to bound the page.
MAX_THUMBS = 80
#: The VLM matcher's images, shrunk to this long side and at most this many.
IMAGE_LONG_SIDE, MAX_IMAGES = 720, 24


def data_uri(rgb: np.ndarray, quality: int = 82) -> str:
    """A ``data:image/jpeg;base64,...`` URI of an (H, W, 3) uint8 image."""
    buf = io.BytesIO()
    PILImage.fromarray(np.asarray(rgb, np.uint8)).save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def thumbnails(parsed: Mapping[str, ParsedCapture], wanted: Mapping[str, set[int]]) -> dict[str, dict[int, str]]:
    """role -> node id -> data URI of the node's outlined crop from its best frame, for the
    ``wanted`` nodes (the largest :data:`MAX_THUMBS` of them per capture)."""
    views = {r: CaptureView.of(p) for r, p in parsed.items()}
    renderer = Renderer(views["reference"], views["source"], cell_px=THUMB_PX)
    out: dict[str, dict[int, str]] = {}
    for role, p in parsed.items():
        sizes = {n.id: n.n_points for n in p.graph.nodes}
        ids = sorted((i for i in wanted.get(role, set()) if i in sizes), key=lambda i: -sizes[i])[:MAX_THUMBS]
        out[role] = {int(i): data_uri(renderer.crop(role, i)) for i in sorted(ids)}
    return out


def shown_nodes(document: dict) -> dict[str, set[int]]:
    """The nodes the report shows a picture of: every matched node and every change."""
    out: dict[str, set[int]] = {"reference": set(), "source": set()}
    for m in document["correspondences"]:
        out["reference"].add(m["reference_node"])
        out["source"].add(m["source_node"])
    ch = document.get("changes") or {}
    for e in ch.get("removed", []):
        out["reference"].add(e["reference_node"])
    for e in ch.get("added", []):
        out["source"].add(e["source_node"])
    return out


def node_status(document: dict) -> dict[str, dict[int, str]]:
    """role -> node id -> "in place" | "moved" | "removed" | "added" | "unobserved" | "matched"
    (a correspondence neither in place nor moved) | "other" (``STATUS_COLOURS`` names them)."""
    ch = document.get("changes") or {}
    out: dict[str, dict[int, str]] = {r: {} for r in ("reference", "source")}
    for m in document["correspondences"]:
        out["reference"][m["reference_node"]] = out["source"][m["source_node"]] = "matched"
    for a, b in ch.get("in_place", []):
        out["reference"][a] = out["source"][b] = "in place"
    for e in ch.get("moved", []):
        out["reference"][e["reference_node"]] = out["source"][e["source_node"]] = "moved"
    for e in ch.get("removed", []):
        out["reference"][e["reference_node"]] = "removed"
    for e in ch.get("added", []):
        out["source"][e["source_node"]] = "added"
    for role in out:
        for i in ch.get("unobserved", {}).get(role, []):
            out[role].setdefault(i, "unobserved")
    return out


def counts(document: dict) -> dict[str, int]:
    """The counts the page shows (``data-count`` attributes), from the document alone."""
    ch = document.get("changes") or {}
    return {
        "reference_nodes": len(document["scene_graphs"]["reference"]["nodes"]),
        "source_nodes": len(document["scene_graphs"]["source"]["nodes"]),
        "correspondences": len(document["correspondences"]),
        "supporting": sum(bool(m["selected"]) for m in document["correspondences"]),
        "moved": len(ch.get("moved", [])),
        "removed": len(ch.get("removed", [])),
        "added": len(ch.get("added", [])),
        "unobserved": sum(len(v) for v in ch.get("unobserved", {}).values()),
        "hypotheses": len(document["registration"].get("hypotheses", [])),
    }


def _to_reference(document: dict, points: np.ndarray | list) -> np.ndarray:
    T = np.asarray(document["transform"]["matrix"], float)
    return np.asarray(points, float) @ T[:3, :3].T + T[:3, 3]


def _scene(document: dict) -> tuple[list[dict], list[dict]]:
    """The top-down view's nodes and correspondence lines, in the reference frame (source nodes
    through the returned transform; identity when the registration is invalid)."""
    status = node_status(document)
    graphs = document["scene_graphs"]
    centroids = {
        "reference": {n["id"]: np.asarray(n["centroid"], float) for n in graphs["reference"]["nodes"]},
        "source": {n["id"]: _to_reference(document, [n["centroid"]])[0] for n in graphs["source"]["nodes"]},
    }
    nodes = [
        {
            "role": role,
            "id": n["id"],
            "label": n["label"],
            "status": status[role].get(n["id"], "other"),
            "centroid": centroids[role][n["id"]],
        }
        for role in ("reference", "source")
        for n in graphs[role]["nodes"]
    ]
    links = [
        {
            "a": centroids["reference"][m["reference_node"]],
            "b": centroids["source"][m["source_node"]],
            "status": status["reference"].get(m["reference_node"], "matched"),
        }
        for m in document["correspondences"]
    ]
    return nodes, links


def figures(document: dict, clouds: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> dict[str, str]:
    """name -> plotly ``<div>`` of every figure of the page."""
    pts = {r: subsample(np.asarray(clouds[r][0], float), CLOUD_POINTS) for r in ("reference", "source")}
    basis = plots.horizontal_basis(document["scene_graphs"]["reference"]["up"])
    nodes, links = _scene(document)
    out = {"topdown": plots.topdown(nodes, links, pts["reference"], basis)}
    out["before"] = plots.clouds_3d(pts, "clouds-before", "before: each capture in its own frame")
    if document["valid"]:
        after = {"reference": pts["reference"], "source": _to_reference(document, pts["source"])}
        out["after"] = plots.clouds_3d(after, "clouds-after", "after: the source moved by the returned transform")
    hyps = hypothesis_rows(document)
    if hyps:
        winner = next((i for i, h in enumerate(hyps) if h["winner"]), None)
        out["hypotheses"] = plots.hypothesis_scores(hyps, winner)
    out["timings"] = plots.stage_timings(timing_rows(document["timings_s"]))
    return out


def vlm_images(images: Mapping[str, bytes]) -> list[dict]:
    """The VLM matcher's Set-of-Marks images, shrunk, as data URIs with their file names."""
    out = []
    for name in sorted(images)[:MAX_IMAGES]:
        img = PILImage.open(io.BytesIO(images[name])).convert("RGB")
        img.thumbnail((IMAGE_LONG_SIDE, IMAGE_LONG_SIDE))
        out.append({"name": name, "uri": data_uri(np.asarray(img), quality=75)})
    return out


def render(
    document: dict,
    clouds: Mapping[str, tuple[np.ndarray, np.ndarray]],
    correspondence_info: dict,
    images: Mapping[str, bytes],
    thumbs: Mapping[str, Mapping[int, str]],
) -> str:
    """The report page (module docstring). ``correspondence_info``: the matcher's ``info``
    (the VLM matcher's candidates and answers); ``images``: its Set-of-Marks JPEGs by name."""
    import jinja2

    env = jinja2.Environment(autoescape=True, undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    template = env.from_string(TEMPLATE.read_text(encoding="utf-8"))
    status = node_status(document)
    return template.render(
        doc=document,
        counts=counts(document),
        verdict=verdict(document),
        figures=figures(document, clouds),
        status=status,
        colours=plots.STATUS_COLOURS,
        thumbs=thumbs,
        hypotheses=hypothesis_rows(document),
        timings=timing_rows(document["timings_s"]),
        candidates=correspondence_info.get("candidates", []),
        vlm_images=vlm_images(images),
        matrix_text="\n".join("".join(f"{v:11.4f}" for v in row) for row in document["transform"]["matrix"]),
        plotly_js=plots.plotly_js(),
    )
