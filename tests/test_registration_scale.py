"""Sim(3) registration on rendered non-metric pairs (prose.eval.synth ``source_scale``).

Registration alone is under test: the pairs come from the ground-truth instance masks, not from
the appearance matcher (tests/test_pipeline_scale.py runs the whole chain).
"""

import numpy as np
import pytest

from prose.io.capture import load_capture
from prose.config import build_config
from prose.eval.metrics import pair_error
from prose.chain import parse_capture, register_pair
from prose.stages.registration.core import register
from prose.io.result import to_capture_frames
from prose.eval.synth import SynthConfig, render_pair

pytestmark = pytest.mark.slow

#: Small renders keep the test fast. The source's geometry is brought near metres by the
#: camera-height prior (prose.stages.geometry.depth_scale_prior), so the default depth cut-off applies.
SMALL = dict(width=320, height=240, n_frames=20)
CONF = build_config({"segmentation": {"backend": "provided"}})


def gt_pairs(ref, src, gt: dict) -> list[tuple[int, int]]:
    """(reference node, source node) of each static object, by majority of GT mask ids."""
    def owner(parsed):
        out = {}
        masks, fused = parsed.capture.masks.reshape(-1), parsed.fusion.label_maps.reshape(-1)
        for n in parsed.fusion.graph.nodes:
            ids, counts = np.unique(masks[fused == n.id], return_counts=True)
            out.setdefault(int(ids[np.argmax(counts)]), n.id)
        return out

    r, s = owner(ref), owner(src)
    return [(r[k], s[k]) for k in sorted(r) if k in s and k > 0 and k not in gt["moved"]]


@pytest.mark.parametrize("scale", [0.5, 0.75, 1.5, 2.0])
def test_rendered_non_metric_pair_recovers_scale_and_transform(tmp_path, scale):
    gt = render_pair(tmp_path, 3, SynthConfig(**SMALL, source_scale=scale))
    parsed = {role: parse_capture(CONF, load_capture(tmp_path / role, CONF.capture, name=role), role)
              for role in ("reference", "source")}
    ref, src = parsed["reference"], parsed["source"]
    assert ref.geometry.metric and not src.geometry.metric  # the bundle's flag reaches Geometry
    pairs = gt_pairs(ref, src, gt)
    assert len(pairs) >= 3
    result = register(ref.fusion.graph, src.fusion.graph, ref.geometry.down_points, src.geometry.down_points, pairs,
                      CONF.registration, metric=(ref.geometry.metric, src.geometry.metric))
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


def test_pipeline_passes_the_captures_metric_flags(tmp_path, monkeypatch):
    from prose.stages.registration import core as registration

    render_pair(tmp_path, 4, SynthConfig(width=160, height=120, n_frames=8, source_scale=2.0))
    seen = []
    real = registration.register

    def spy(*args, **kwargs):
        seen.append(kwargs.get("metric"))
        return real(*args, **kwargs)

    monkeypatch.setattr(registration, "register", spy)
    doc = register_pair(CONF, tmp_path / "reference", tmp_path / "source").document
    assert seen == [(True, False)]
    assert doc["inputs"]["source"]["metric"] is False and doc["transform"]["scale_estimated"] is True
    if doc["valid"]:  # the block carries the similarity: matrix = [[s R, t], [0, 1]]
        T = np.asarray(doc["transform"]["matrix"])
        assert np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(doc["transform"]["scale"], rel=1e-6)
