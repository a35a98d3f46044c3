"""The HTML report's content from the result document alone (prose.io.report, report_text):
counts, node status, the verdict of a valid and of a refused registration; the page of the
registered synthetic pair is self-contained."""

from __future__ import annotations

import re

import pytest

from prose.io import report
from prose.io.report_text import hypothesis_rows, verdict
from prose.stages.changes import not_evaluated


def _doc(valid: bool = True) -> dict:
    nodes = [{"id": i, "label": f"thing{i}", "centroid": [float(i), 0.0, 0.0]} for i in range(3)]
    hyps = [
        {"reference_node": 0, "source_node": 0, "kind": "pair", "score": 0.6, "n_inliers": 50, "n_support": 2},
        {"reference_node": 1, "source_node": 2, "kind": "pair", "score": 0.2, "n_inliers": 9, "n_support": 0},
    ]
    changes = {
        "evaluated": True,
        "reason": None,
        "moved": [{"reference_node": 1, "source_node": 2}],
        "removed": [{"reference_node": 2}],
        "added": [],
        "in_place": [[0, 0]],
        "unobserved": {"reference": [], "source": [1]},
        "small": {"reference": [], "source": []},
    }
    return {
        "valid": valid,
        "reason": None if valid else "no hypothesis reached the minimum score 0.1 (best 0.04)",
        "transform": {
            "matrix": [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
            "scale": 1.0,
            "scale_estimated": False,
        },
        "registration": {"method": "pairs" if valid else "none", "score": 0.6, "winner": [0, 0], "hypotheses": hyps},
        "correspondences": [
            {"reference_node": 0, "source_node": 0, "selected": True},
            {"reference_node": 1, "source_node": 2, "selected": False},
        ],
        "changes": changes if valid else not_evaluated("the registration is invalid"),
        "scene_graphs": {"reference": {"nodes": nodes}, "source": {"nodes": nodes}},
    }


def test_counts_and_node_status():
    doc = _doc()
    assert report.counts(doc) == {
        "reference_nodes": 3,
        "source_nodes": 3,
        "correspondences": 2,
        "supporting": 1,
        "moved": 1,
        "removed": 1,
        "added": 0,
        "unobserved": 1,
        "hypotheses": 2,
    }
    status = report.node_status(doc)
    assert status["reference"] == {0: "in place", 1: "moved", 2: "removed"}
    assert status["source"] == {0: "in place", 2: "moved", 1: "unobserved"}
    assert report.shown_nodes(doc) == {"reference": {0, 1, 2}, "source": {0, 2}}


def test_verdict_of_a_valid_and_a_refused_registration():
    ok = verdict(_doc())
    assert ok["valid"] and ok["headline"].startswith("Registered")
    assert "reference #0 (thing0) ↔ source #0 (thing0)" in ok["paragraphs"][0] and "60%" in ok["paragraphs"][0]
    assert ok["paragraphs"][1].startswith("1 of the 2 correspondences agree with it")
    assert "1 object(s) moved, 1 were removed and 0 added" in ok["paragraphs"][3]
    assert [r["winner"] for r in hypothesis_rows(_doc())] == [True, False]
    refused = verdict(_doc(valid=False))
    assert not refused["valid"] and refused["headline"] == "Refused: no transform is returned"
    text = " ".join(refused["paragraphs"])
    assert "because no hypothesis reached the minimum score 0.1 (best 0.04)" in text
    assert "No placement of the source lays enough of it onto the reference" in text  # the hint for "reached"
    assert not any(r["winner"] for r in hypothesis_rows(_doc(valid=False)))


@pytest.mark.slow
def test_report_page_is_self_contained(pair, registered):
    page = (pair / "report.html").read_text(encoding="utf-8")
    # No external resource: every src/href of the page's elements is a data: URI or a fragment;
    # plotly.js is inlined (its own code holds attribution links, never fetched: not elements).
    markup = re.sub(r"<script[^>]*>.*?</script>", "", page, flags=re.S)
    refs = re.findall(r'(?:src|href)="([^"]*)"', markup)
    assert refs and all(r.startswith(("data:", "#")) for r in refs), {r[:40] for r in refs}
    assert "<script src" not in page and "Plotly.newPlot" in page
    for name, value in report.counts(registered).items():
        assert f'data-count="{name}">{value}<' in page
    n_thumbs = page.count('<img class="thumb" src="data:image/jpeg;base64,')
    assert n_thumbs >= 2 * len(registered["correspondences"])
