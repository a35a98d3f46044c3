"""Simulated VLM: ground truth by mask overlap, and every rate of the documented error model
measured on many queries (binomial tolerances of about 4 standard deviations)."""

import asyncio
import math

import numpy as np
import pytest

from prose.config import SimulatorConfig
from prose.eval.vlm_sim import NodeTruth, SimulatedVLM, node_objects
from prose.models.vlm_types import Query
from tests.helpers import marked_scene

N = 1500  # queries per measured rate


def tol(p, n=N):
    return 4 * math.sqrt(max(p * (1 - p), 0.01) / n) + 1e-3


def truth_pairs(n, twins_differ: bool, dh: float = 0.0, seed=0):
    """n (reference, source) node pairs with identical looks; the same GT object unless twins_differ."""
    rng = np.random.default_rng(seed)
    ref, src = {}, {}
    for i in range(n):
        colour, extent = rng.uniform(0, 1, 3), np.sort(rng.uniform(0.2, 1.0, 3))
        ref[i] = NodeTruth(i, colour, extent, 1.0)
        src[i] = NodeTruth(n + i if twins_differ else i, colour.copy(), extent.copy(), 1.0 + dh)
    return {"reference": ref, "source": src}


def ask_all(vlm, queries):
    async def go():
        return await asyncio.gather(*(vlm.ask(q) for q in queries))

    return asyncio.run(go())


def bin_query(pairs, views="crops+context"):
    """A bin query over reference nodes then source nodes (shared namespace markers)."""
    refs, srcs = [r for r, _ in pairs], [s for _, s in pairs]
    markers = {str(k + 1): ["reference", r] for k, r in enumerate(refs)}
    markers.update({str(len(refs) + k + 1): ["source", s] for k, s in enumerate(srcs)})
    return Query("", "bin", context={"markers": markers, "views": views})


def returned_rate(vlm, n_pairs_per_query=1, n=N, views="crops+context"):
    queries = [
        bin_query([(i * n_pairs_per_query + k, i * n_pairs_per_query + k) for k in range(n_pairs_per_query)], views)
        for i in range(n)
    ]
    replies = ask_all(vlm, queries)
    hits = 0
    for q, r in zip(queries, replies):
        back = {int(m): node for m, (_, node) in q.context["markers"].items()}
        hits += sum(back[d["ref"]] == back[d["src"]] for d in r.value or [])
    return hits / (n * n_pairs_per_query)


def quiet(**kw):
    return SimulatorConfig(unparseable_rate=0.0, **kw)


def test_miss_rate_on_true_pairs():
    conf = quiet()
    rate = returned_rate(SimulatedVLM(conf, truth_pairs(N, False)))
    expect = (1 - conf.hard_rate) * (1 - conf.miss_rate)
    assert abs(rate - expect) < tol(expect)


def test_crowded_queries_miss_more():
    conf = quiet()
    k = 15  # 30 objects: 20 beyond crowd_free
    rate = returned_rate(SimulatedVLM(conf, truth_pairs(200 * k, False)), k, n=200)
    expect = (1 - conf.hard_rate) * (1 - conf.miss_rate) * math.exp(-conf.crowd_miss * (2 * k - conf.crowd_free))
    assert abs(rate - expect) < tol(expect, 200 * k)


def test_context_only_views_miss_more():
    conf = quiet()
    rate = returned_rate(SimulatedVLM(conf, truth_pairs(N, False)), views="context")
    expect = (1 - conf.hard_rate) * (1 - conf.miss_rate) * (1 - conf.context_only_miss)
    assert abs(rate - expect) < tol(expect)


def test_hallucination_grows_with_similarity_and_height_difference():
    conf = quiet(hallucination_rate=0.4, height_growth=1.0)
    twins = returned_rate(SimulatedVLM(conf, truth_pairs(N, True)))
    assert abs(twins - 0.4) < tol(0.4)
    apart = returned_rate(SimulatedVLM(conf, truth_pairs(N, True, dh=conf.height_scale_m)))
    expect = 0.4 * (1 + 1.0 * (1 - math.exp(-1)))  # 0.653
    assert abs(apart - expect) < tol(expect) and apart > twins
    far = returned_rate(SimulatedVLM(conf, truth_pairs(N, True, dh=10 * conf.height_scale_m)))
    assert abs(far - 0.8) < tol(0.8)  # the height term saturates at 1 + height_growth
    flat = returned_rate(
        SimulatedVLM(quiet(hallucination_rate=0.4, height_growth=0.0), truth_pairs(N, True, dh=conf.height_scale_m))
    )
    assert abs(flat - 0.4) < tol(0.4)
    unlike = truth_pairs(N, True)
    for node in unlike["source"].values():
        node.colour = 1.0 - node.colour  # very different colour
    assert returned_rate(SimulatedVLM(conf, unlike)) < 0.02


def verify(vlm, kind, n=N):
    replies = ask_all(vlm, [Query("", kind, context={"reference": i, "source": i}) for i in range(n)])
    key = "same" if kind == "verify_same" else "different"
    return np.array([r.value[key] for r in replies])


def test_verification_rates_yes_bias_and_independence():
    conf = quiet()
    same_true = verify(SimulatedVLM(conf, truth_pairs(N, False)), "verify_same")
    assert abs(same_true.mean() - conf.same_yes_true) < tol(conf.same_yes_true)
    diff_true = verify(SimulatedVLM(conf, truth_pairs(N, False)), "verify_different")
    assert abs((~diff_true).mean() - conf.different_no_true) < tol(conf.different_no_true)
    twins = SimulatedVLM(conf, truth_pairs(N, True))
    yes = verify(twins, "verify_same")
    no = ~verify(twins, "verify_different")
    assert abs(yes.mean() - conf.same_yes_false) < tol(conf.same_yes_false)  # the yes-bias
    assert abs(no.mean() - conf.different_no_false) < tol(conf.different_no_false)
    joint = conf.same_yes_false * conf.different_no_false  # independent answers: the product
    assert abs((yes & no).mean() - joint) < tol(joint)
    unlike = truth_pairs(N, True)
    for node in unlike["source"].values():
        node.colour = 1.0 - node.colour
    floor = verify(SimulatedVLM(conf, unlike), "verify_same").mean()
    assert abs(floor - conf.same_yes_floor) < tol(conf.same_yes_floor) + 0.02


def test_unparseable_answers_and_determinism():
    conf = SimulatorConfig(unparseable_rate=0.2)
    vlm = SimulatedVLM(conf, truth_pairs(N, False))
    queries = [bin_query([(i, i)]) for i in range(N)]
    first = ask_all(vlm, queries)
    broken = np.mean([r.value is None for r in first])
    assert abs(broken - 0.2) < tol(0.2)
    assert all(r.parse_error for r in first if r.value is None)
    again = ask_all(vlm, list(reversed(queries)))[::-1]  # order and concurrency do not matter
    assert [r.text for r in first] == [r.text for r in again]
    other = ask_all(SimulatedVLM(SimulatorConfig(unparseable_rate=0.2, seed=1), truth_pairs(N, False)), queries)
    assert sum(a.text != b.text for a, b in zip(first, other)) > N // 10


def test_answers_are_one_to_one_and_use_listed_markers():
    conf = quiet(hallucination_rate=0.9)
    truth = truth_pairs(6, True)
    for node in list(truth["source"].values()) + list(truth["reference"].values()):
        node.colour, node.extent = np.full(3, 0.5), np.full(3, 0.5)  # all twins: many proposals
    replies = ask_all(SimulatedVLM(conf, truth), [bin_query([(i, i) for i in range(6)])])
    value = replies[0].value
    refs, srcs = [d["ref"] for d in value], [d["src"] for d in value]
    assert len(set(refs)) == len(refs) and len(set(srcs)) == len(srcs) and len(value) >= 3
    assert set(refs) <= set(range(1, 7)) and set(srcs) <= set(range(7, 13))


def test_node_objects_by_mask_overlap():
    labels = np.full((2, 4, 4), -1, np.int32)
    gt = np.full((2, 4, 4), -1, np.int32)
    labels[0, :2] = 0  # node 0: 8 px, 6 of GT 5, 2 of GT 6 -> 5
    gt[0, :2] = 5
    gt[0, 0, :2] = 6
    labels[1, :, 0] = 1  # node 1: 4 px, 2 of GT 7, 2 of nothing -> under 0.6: None
    gt[1, :2, 0] = 7
    labels[1, :, 3] = 2  # node 2: no GT at all
    assert node_objects(gt, labels, 0.6) == {0: 5, 1: None, 2: None}
    assert node_objects(gt, labels, 0.5) == {0: 5, 1: 7, 2: None}
    with pytest.raises(ValueError, match="differ"):
        node_objects(gt[:1], labels, 0.5)


def test_from_captures_needs_gt_masks():
    _, _, _, parsed = marked_scene([(0.5, (200, 0, 0), (8, 8))])
    with pytest.raises(ValueError, match="needs ground-truth instance masks"):
        SimulatedVLM.from_captures(SimulatorConfig(), parsed, parsed)
    parsed.capture.masks = np.where(parsed.fusion.label_maps >= 0, 9, -1).astype(np.int32)
    vlm = SimulatedVLM.from_captures(SimulatorConfig(), parsed, parsed)
    assert vlm.truth["reference"][0].gt == 9 and vlm.same(vlm.truth["reference"][0], vlm.truth["source"][0])


def test_hard_pairs_stay_missed_across_queries():
    conf = quiet()
    n, repeats = 600, 4
    truth = truth_pairs(n + repeats, False)
    queries = []
    for i in range(n):  # pair i asked in `repeats` different queries (with a different extra pair each)
        queries += [bin_query([(i, i), (n + k, n + k)]) for k in range(repeats)]
    replies = ask_all(SimulatedVLM(conf, truth), queries)
    found = np.zeros(n, bool)
    for q, r in zip(queries, replies):
        back = {int(m): node for m, (_, node) in q.context["markers"].items()}
        for d in r.value:
            if back[d["ref"]] == back[d["src"]] < n:
                found[back[d["ref"]]] = True
    never = 1 - found.mean()
    expect = conf.hard_rate + (1 - conf.hard_rate) * conf.miss_rate**repeats
    assert abs(never - expect) < tol(expect, n)
