"""Tests of prose.stages.registration.scale: Sim(3) registration of non-metric pairs.

First on point-cloud scenes (tests/registration_scenes.py), then on rendered non-metric pairs
(prose.eval.synth ``source_scale``, marked slow). There registration alone is under test: the
pairs come from the ground-truth instance masks, not from the appearance matcher
(tests/test_pipeline_scale.py runs the whole chain).
"""

import numpy as np
import pytest

import prose.stages.registration.register as registration
from prose.config import RegistrationConfig, build_config
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.io.capture import load_capture
from prose.io.result import to_capture_frames
from prose.runner import parse_capture, register_pair
from prose.stages.registration.register import register
from prose.stages.registration.result import Registration
from prose.stages.registration.scale import estimate_scale
from tests.registration_scenes import correct_pairs, make_graph, make_pair, run_metric, similarity_errors

# --------------------------------------------------------------------------- point-cloud scenes


@pytest.mark.parametrize("scale", [0.5, 0.75, 1.5, 2.0])
def test_non_metric_source_recovers_scale_and_transform(scale):
    pair = make_pair(0, source_scale=scale)
    pairs = correct_pairs([3, 6, 1]) + [(2, 104)]  # one wrong pair among them
    result = run_metric(pair, pairs, (True, False))
    assert result.valid and result.scale_estimated and result.scale_info["from"] == "pairs"
    rre, rte, scale_err = similarity_errors(result, pair.T_gt)
    assert rre < 0.5 and rte < 0.02 and scale_err < 0.005, (rre, rte, scale_err)
    assert result.to_json()["scale"] == result.scale and result.to_json()["scale_estimated"] is True
    # Every hypothesis is reported for the original (unscaled) source.
    best = max(result.hypotheses, key=lambda h: h.score)
    assert (
        similarity_errors(Registration(best.transform, result.scale, True, None, "pairs", None, 0, [], []), pair.T_gt)[
            2
        ]
        < 0.05
    )


def test_no_pairs_non_metric_scale_from_the_clouds_then_refined():
    pair = make_pair(1, source_scale=2.0)
    result = run_metric(pair, [], (False, True))  # either capture non-metric triggers Sim(3)
    assert result.valid and result.method == "fallback" and result.scale_info["from"] == "clouds"
    assert abs(result.scale_info["initial"] * 2.0 - 1.0) > 0.02  # the cloud spreads are only a rough start ...
    rre, rte, scale_err = similarity_errors(result, pair.T_gt)
    assert (
        result.scale_info["refined"] == "scaled ICP" and scale_err < 0.005 and rre < 0.5 and rte < 0.02
    )  # ... the scaled ICP fixes it


def test_metric_pair_keeps_scale_exactly_one():
    room = make_pair(0)
    result = run_metric(room, correct_pairs([3, 6]), (True, True))
    assert result.valid and result.scale == 1.0 and not result.scale_estimated and result.scale_info == {}
    doc = result.to_json()
    assert doc["scale"] == 1.0 and doc["scale_estimated"] is False
    # 'never' keeps the rigid path even for non-metric flags.
    never = run_metric(room, correct_pairs([3, 6]), (True, False), RegistrationConfig(estimate_scale="never"))
    assert never.scale == 1.0 and not never.scale_estimated
    assert never.transform.tobytes() == result.transform.tobytes()


def test_estimate_scale_ignores_wrong_pairs():
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 6, (12, 3))

    def graph(cs, s, offset):
        objs = {offset + i: (rng.uniform(-0.3, 0.3, (60, 3)) * [1.0, 0.6, 1.4] + c) * s for i, c in enumerate(cs)}
        return make_graph(objs, np.zeros((0, 3)))[0]

    reference, source = graph(centres, 1.0, 0), graph(centres, 1.0 / 1.8, 100)
    pairs = [(i, 100 + i) for i in range(8)] + [(8, 109), (9, 110), (10, 111), (11, 108)]  # 4 of 12 wrong
    s, info = estimate_scale(reference, source, pairs, reference.points, source.points)
    assert s == pytest.approx(1.8, rel=0.03) and info["from"] == "pairs" and info["n_agreeing"] >= 28
    only_wrong = estimate_scale(reference, source, [(8, 109)], reference.points, source.points)[1]
    assert only_wrong["n_ratios"] == 3  # one pair: its extents only


# --------------------------------------------------------------------------- rendered pairs


#: Small renders keep the test fast. The source's geometry is brought near metres by the
#: camera-height prior (prose.stages.geometry.depth_scale_prior), so the default depth cut-off applies.
SMALL = dict(width=320, height=240, n_frames=20)
CONF = build_config({"segmentation": {"backend": "provided"}})


def gt_pairs(ref, src, gt: dict) -> list[tuple[int, int]]:
    """(reference node, source node) of each static object, by majority of GT mask ids."""

    def owner(parsed):
        out = {}
        masks = np.ascontiguousarray(parsed.geometry.to_grid(parsed.capture.masks)).reshape(-1)
        fused = parsed.fusion.label_maps.reshape(-1)
        for n in parsed.fusion.graph.nodes:
            ids, counts = np.unique(masks[fused == n.id], return_counts=True)
            out.setdefault(int(ids[np.argmax(counts)]), n.id)
        return out

    r, s = owner(ref), owner(src)
    return [(r[k], s[k]) for k in sorted(r) if k in s and k > 0 and k not in gt["moved"]]


@pytest.mark.slow
@pytest.mark.parametrize("scale", [0.5, 0.75, 1.5, 2.0])
def test_rendered_non_metric_pair_recovers_scale_and_transform(tmp_path, scale):
    gt = render_pair(tmp_path, 3, SynthConfig(**SMALL, source_scale=scale))
    parsed = {
        role: parse_capture(CONF, load_capture(tmp_path / role, CONF.capture, name=role), role)
        for role in ("reference", "source")
    }
    ref, src = parsed["reference"], parsed["source"]
    assert ref.geometry.metric and not src.geometry.metric  # the bundle's flag reaches Geometry
    pairs = gt_pairs(ref, src, gt)
    assert len(pairs) >= 3
    result = register(
        ref.fusion.graph,
        src.fusion.graph,
        ref.geometry.down_points,
        src.geometry.down_points,
        pairs,
        CONF.registration,
        metric=(ref.geometry.metric, src.geometry.metric),
    )
    assert result.valid and result.scale_estimated
    # The registration is between the geometries; the source's is its capture x capture_scale.
    assert ref.geometry.capture_scale == 1.0 and 0.6 / scale < src.geometry.capture_scale < 1.4 / scale
    T, s = to_capture_frames(result.transform, result.scale, ref.geometry.capture_scale, src.geometry.capture_scale)
    err = pair_error(T, np.asarray(gt["T_ref_src"]), result.valid, s)
    # Measured on this seed: scale 1.8 %, 2.0 %, 3.1 %, 2.4 % low at 0.5x-2x (the matched
    # instances are partial views; the scaled ICP does not fit better here, so it is not taken).
    # RTE carries the scale error times the distance of the source origin from the room.
    assert abs(s * scale - 1.0) < 0.04, (s, 1 / scale)
    assert err.rre_deg < 2.0 and err.rte_m < 0.3, err


@pytest.mark.slow
def test_pipeline_passes_the_captures_metric_flags(tmp_path, monkeypatch):
    # The pair of tests/test_pipeline_scale.py (the source at 2x), which registers end to end.
    gt = render_pair(tmp_path, 0, SynthConfig(width=160, height=120, n_frames=8, overlap=0.8, source_scale=2.0))
    seen = []
    real = registration.register

    def spy(*args, **kwargs):
        seen.append(kwargs.get("metric"))
        return real(*args, **kwargs)

    monkeypatch.setattr(registration, "register", spy)
    doc = register_pair(CONF, tmp_path / "reference", tmp_path / "source").document
    assert seen == [(True, False)]
    assert doc["inputs"]["source"]["metric"] is False and doc["transform"]["scale_estimated"] is True
    assert doc["valid"] is True and doc["registration"]["method"] == "pairs"
    # The block carries the similarity: matrix = [[s R, t], [0, 1]], in the captures' own frames.
    T = np.asarray(doc["transform"]["matrix"])
    assert np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(doc["transform"]["scale"], rel=1e-6)
    assert doc["transform"]["scale"] == pytest.approx(0.5, rel=0.02)
    err = pair_error(T, np.asarray(gt["T_ref_src"]), doc["valid"], doc["transform"]["scale"])
    assert err.registered, err
