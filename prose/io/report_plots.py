"""The figures of the HTML report (:mod:`prose.io.report`), drawn with plotly: the top-down view
of both scene graphs, the clouds before and after registration (3-D), the hypothesis scores and
the stage timings. Each function returns a ``<div>`` with its ``Plotly.newPlot`` call; the page
inlines plotly.js once (:func:`plotly_js`). plotly is imported here only, when a report is made.

Coordinates: everything is drawn in the reference capture's frame; the top-down view projects
onto the plane perpendicular to the reference's up vector (axes ``e1``, ``e2``, metres).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Colour of each node status (the report's legend uses the same words).
STATUS_COLOURS = {
    "in place": "#2e7d32",
    "moved": "#ef6c00",
    "removed": "#c62828",
    "added": "#1565c0",
    "unobserved": "#9e9e9e",
    "matched": "#6a1b9a",
    "other": "#546e7a",
}
CAPTURE_COLOURS = {"reference": "#1f77b4", "source": "#ff7f0e"}
TOP_HYPOTHESES = 15  # bars in the score chart (the table lists every hypothesis)
_CONFIG = {"responsive": True, "displaylogo": False, "scrollZoom": False}
_FONT = {"family": "system-ui, -apple-system, Segoe UI, Roboto, sans-serif", "size": 12}


def plotly_js() -> str:
    """The plotly.js bundle shipped in the ``plotly`` package, to inline in the page."""
    from plotly.offline import get_plotlyjs

    return get_plotlyjs()


def horizontal_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3): two unit vectors spanning the plane perpendicular to ``up`` (right-handed with it)."""
    up = np.asarray(up, float) / np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1)])


def _div(fig: Any, div_id: str, height: int) -> str:
    fig.update_layout(
        template="plotly_white",
        height=height,
        margin={"l": 40, "r": 10, "t": 30, "b": 40},
        font=_FONT,
        legend={"orientation": "h", "y": -0.12},
    )
    return fig.to_html(full_html=False, include_plotlyjs=False, div_id=div_id, config=_CONFIG)


def _link_traces(links: list[dict], basis: np.ndarray) -> list:
    """One line trace per status of the correspondences (solid: in place / moved, else dotted)."""
    import plotly.graph_objects as go

    out = []
    for status in STATUS_COLOURS:
        group = [lk for lk in links if lk["status"] == status]
        if not group:
            continue
        xs, ys = [], []
        for lk in group:
            a, b = np.asarray(lk["a"]) @ basis.T, np.asarray(lk["b"]) @ basis.T
            xs += [a[0], b[0], None]
            ys += [a[1], b[1], None]
        dash = "solid" if status in ("in place", "moved") else "dot"
        out.append(
            go.Scatter(
                x=xs,
                y=ys,
                mode="lines",
                line={"color": STATUS_COLOURS[status], "width": 2, "dash": dash},
                hoverinfo="skip",
                name=f"match: {status}",
                legendgroup=status,
            )
        )
    return out


def topdown(nodes: list[dict], links: list[dict], cloud: np.ndarray, basis: np.ndarray) -> str:
    """Top-down view: the reference cloud in light grey, every node at its centroid (reference:
    circles, source: squares, coloured by status), a line per correspondence (coloured by the
    pair's status). nodes: [{"role", "id", "label", "status", "centroid" (3,)}], links:
    [{"a" (3,), "b" (3,), "status", "text"}], all in the reference frame."""
    import plotly.graph_objects as go

    fig = go.Figure()
    if len(cloud):
        xy = cloud @ basis.T
        fig.add_trace(
            go.Scatter(
                x=xy[:, 0],
                y=xy[:, 1],
                mode="markers",
                marker={"size": 2, "color": "#cfd8dc"},
                hoverinfo="skip",
                name="reference cloud",
            )
        )
    for trace in _link_traces(links, basis):
        fig.add_trace(trace)
    for role, symbol in (("reference", "circle"), ("source", "square")):
        for status, colour in STATUS_COLOURS.items():
            group = [n for n in nodes if n["role"] == role and n["status"] == status]
            if not group:
                continue
            xy = np.array([n["centroid"] for n in group]) @ basis.T
            fig.add_trace(
                go.Scatter(
                    x=xy[:, 0],
                    y=xy[:, 1],
                    mode="markers",
                    marker={"size": 11, "symbol": symbol, "color": colour, "line": {"width": 1, "color": "white"}},
                    text=[f"{role[:3].upper()} #{n['id']} {n['label']}: {status}" for n in group],
                    hoverinfo="text",
                    name=f"{role} · {status}",
                    legendgroup=status,
                )
            )
    fig.update_yaxes(scaleanchor="x", scaleratio=1, title="m")
    fig.update_xaxes(title="m", constrain="domain")
    return _div(fig, "topdown", 560)


def clouds_3d(clouds: dict[str, np.ndarray], div_id: str, title: str) -> str:
    """Both clouds (role -> (N, 3), one frame) as two coloured point sets in an interactive 3-D view."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for role, pts in clouds.items():
        fig.add_trace(
            go.Scatter3d(
                x=pts[:, 0],
                y=pts[:, 1],
                z=pts[:, 2],
                mode="markers",
                name=role,
                marker={"size": 1.6, "color": CAPTURE_COLOURS[role], "opacity": 0.8},
                hoverinfo="skip",
            )
        )
    fig.update_layout(
        title={"text": title, "x": 0.02, "font": {"size": 13}},
        scene={"aspectmode": "data", "xaxis": {"title": "x"}, "yaxis": {"title": "y"}, "zaxis": {"title": "z"}},
    )
    return _div(fig, div_id, 460)


def hypothesis_scores(hypotheses: list[dict], winner: int | None) -> str:
    """Bar chart of every hypothesis's score (the inlier ratio the vote ranks), the winner marked."""
    import plotly.graph_objects as go

    ranked = sorted(range(len(hypotheses)), key=lambda i: -hypotheses[i]["score"])[:TOP_HYPOTHESES]
    fig = go.Figure(
        go.Bar(
            x=[f"{k + 1}. {hypotheses[i]['name']}" for k, i in enumerate(ranked)],
            y=[hypotheses[i]["score"] for i in ranked],
            marker_color=["#2e7d32" if i == winner else "#90a4ae" for i in ranked],
            text=[f"{hypotheses[i]['score']:.3f}" for i in ranked],
            textposition="outside",
            cliponaxis=False,
        )
    )
    fig.update_yaxes(title="inlier ratio", rangemode="tozero")
    fig.update_xaxes(type="category", tickangle=-40, title=f"the best {len(ranked)} of {len(hypotheses)} hypotheses")
    return _div(fig, "hypotheses", 320)


def stage_timings(rows: list[dict]) -> str:
    """Horizontal bars: seconds per stage, one bar per (stage, capture)."""
    import plotly.graph_objects as go

    fig = go.Figure()
    for who, colour in (("reference", CAPTURE_COLOURS["reference"]), ("source", CAPTURE_COLOURS["source"])):
        group = [r for r in rows if r["who"] == who]
        fig.add_trace(
            go.Bar(
                y=[r["stage"] for r in group],
                x=[r["seconds"] for r in group],
                orientation="h",
                name=who,
                marker_color=colour,
            )
        )
    pair = [r for r in rows if r["who"] == "pair"]
    fig.add_trace(
        go.Bar(
            y=[r["stage"] for r in pair],
            x=[r["seconds"] for r in pair],
            orientation="h",
            name="pair",
            marker_color="#607d8b",
        )
    )
    fig.update_layout(barmode="group")
    fig.update_xaxes(title="seconds")
    fig.update_yaxes(autorange="reversed", type="category")
    return _div(fig, "timings", 300)
