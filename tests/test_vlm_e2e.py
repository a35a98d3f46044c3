"""End to end through real HTTP: the pipeline with the ``vlm`` matcher against the fake
OpenAI-compatible server on loopback. The server's script is derived from the stage's own
deterministic queries (bins, markers, rendered images) and the pair's ground truth: it returns
the true pairs of each bin and of the cross-bin query and confirms them in verification."""

import json

import numpy as np
import pytest

from prose.chain import ROLES
from prose.config import build_config
from prose.eval.fake_openai import FakeOpenAI, message_images, message_text
from prose.eval.metrics import pair_error
from prose.eval.synth import SynthConfig, render_pair
from prose.eval.vlm_sim import node_objects
from prose.io.capture import load_capture
from prose.runner import parse_capture, register_pair
from prose.stages.correspondence.candidates import Candidate
from prose.stages.correspondence.set_of_marks import CaptureView
from prose.stages.correspondence.vlm_matcher import VLMMatcher

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    out = tmp_path_factory.mktemp("vlm-pair")
    gt = render_pair(out, 11, SynthConfig(width=320, height=240, n_frames=16))
    return out, gt


def true_pairs(parsed, gt) -> set[tuple[int, int]]:
    """Node pairs showing the same GT object that did not move."""
    moved = set(gt["moved"])
    objs = [node_objects(p.geometry.to_grid(p.capture.masks), p.fusion.label_maps, 0.5) for p in parsed]
    return {
        (r, s) for r, g in objs[0].items() for s, h in objs[1].items() if g is not None and g == h and g not in moved
    }


def build_script(conf, parsed, truth):
    """{key of a request's images: answer text} for every query the stage will send, and the
    pairs the script makes the stage find."""
    views = [CaptureView.of(p) for p in parsed]
    stage = VLMMatcher(conf.matcher, None, *views, conf.vlm.image_long_side, conf.vlm.jpeg_quality)
    answers, found = {}, set()

    def answer(ask):
        back = {v: k for k, v in ask.markers.items()}
        hits = [(r, s) for r, s in sorted(truth) if ("reference", r) in back and ("source", s) in back]
        answers[tuple(i.data for i in ask.query.images)] = json.dumps(
            [{"ref": back[("reference", r)], "src": back[("source", s)]} for r, s in hits]
        )
        found.update(hits)

    ref_ids = np.array([n.id for n in views[0].graph.nodes])
    src_ids = np.array([n.id for n in views[1].graph.nodes])
    for b in stage.bins():
        if b.queried:
            answer(stage.group_ask(f"bin-{b.index}", "bin", ref_ids[b.reference].tolist(), src_ids[b.source].tolist()))
    for cross in stage.cross_bin_asks(ref_ids, src_ids, {p: None for p in found}):
        answer(cross)
    for r, s in found:
        image = stage.verify_ask(Candidate(r, s), "verify_same").query.images[0].data
        answers[(image,)] = "verdict"
    return answers, found


def test_pipeline_with_the_vlm_matcher_over_http(pair, tmp_path):
    out, gt = pair
    conf = build_config({"matcher": {"backend": "vlm"}, "segmentation": {"backend": "provided"}})
    parsed = [parse_capture(conf, load_capture(out / role, conf.capture, name=role), role) for role in ROLES]
    truth = true_pairs(parsed, gt)
    answers, found = build_script(conf, parsed, truth)
    assert len(found) >= 3

    def script(req):
        key = tuple(data for _, data in message_images(req.json))
        text = answers[key]  # KeyError -> HTTP 500 and a test failure: an unexpected query
        if text != "verdict":
            return text
        return '{"same": true}' if "the same physical object" in message_text(req.json) else '{"different": false}'

    with FakeOpenAI(script) as server:
        conf = build_config(
            {
                "matcher": {"backend": "vlm"},
                "segmentation": {"backend": "provided"},
                "vlm": {"base_url": server.base_url, "max_retries": 0},
            }
        )
        result = register_pair(conf, out / "reference", out / "source", artifacts=tmp_path)
    assert server.errors == []
    corr = result.correspondences
    assert {(m.reference_node, m.source_node) for m in corr.matches} == found
    rounds = [r["name"] for r in corr.info["rounds"]]
    assert rounds[0] == "bins" and rounds[-2:] == ["verify_same", "verify_different"] and len(rounds) <= 4
    assert len(server.received) == sum(r["queries"] for r in corr.info["rounds"])
    err = pair_error(result.registration.transform, np.asarray(gt["T_ref_src"]), result.registration.valid)
    assert err.registered, err
    doc = json.loads((tmp_path / "correspondence.json").read_text())
    assert sorted(map(tuple, doc["info"]["final"])) == sorted(found)
    (stage_dir,) = (tmp_path / "correspondence").iterdir()  # the stage's artifact, under its key
    assert all((stage_dir / f).is_file() for q in doc["info"]["queries"] for f in q["images"])
    # the result's folder carries the Set-of-Marks images too
    assert {f"set_of_marks_{f.split('/')[-1]}" for q in doc["info"]["queries"] for f in q["images"]} == {
        p.name for p in tmp_path.glob("set_of_marks_*.jpg")
    }
    assert all(q["reply"]["model"] for q in doc["info"]["queries"])
