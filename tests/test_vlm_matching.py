"""VLM correspondence stage (method.md §5) against in-process VLM doubles: shared-namespace
markers, strict answer reading, concurrent rounds, cross-bin pass, two-question verification
(agree only, fail closed), one-to-one resolution and the artifact."""

import asyncio
import json

import pytest

from prose.config import MatcherConfig, VLMConfig
from prose.eval import fake_openai
from prose.eval.fake_openai import FakeOpenAI
from prose.models.vlm import OpenAICompatibleVLM
from prose.models.vlm_types import Reply, VLMError
from prose.stages import correspondence
from prose.stages.correspondence.candidates import Candidate, resolve_one_to_one
from prose.stages.correspondence.prompts import markers_for, read_pairs, read_verdict, verify_prompt
from tests.helpers import marked_scene

RED, GREEN, BLUE, GREY, YELLOW = (200, 30, 30), (30, 180, 40), (40, 60, 200), (120, 120, 120), (230, 220, 40)

# Reference and source scenes: nodes 0-3 at heights spread over 0.2-1.6 m. Truth: r0-s1, r1-s0,
# r2-s3. r3 (1.6 m) and s2 (0.1 m) are the same object seen at very different heights: only the
# cross-bin pass can bring them together. r4 and s4 look alike but are different objects.
REF = [
    (0.2, RED, (20, 30)),
    (0.8, GREEN, (24, 20)),
    (1.2, BLUE, (16, 16)),
    (1.6, YELLOW, (18, 18)),
    (0.5, GREY, (10, 10)),
]
SRC = [
    (0.82, GREEN, (24, 20)),
    (0.21, RED, (20, 30)),
    (0.1, YELLOW, (18, 18)),
    (1.19, BLUE, (16, 16)),
    (0.52, GREY, (10, 10)),
]
TRUTH = {(0, 1), (1, 0), (2, 3), (3, 2)}


class ScriptedVLM:
    """Answers from the query context and a truth set; records every query, with the peak
    number in flight. ``hallucinate``: a wrong pair the bin answers add, which 'same?' accepts
    and 'different?' exposes. ``broken``: kinds answered with unparseable text."""

    name = "scripted"

    def __init__(self, truth, hallucinate=None, broken=(), fail=(), delay=0.01):
        self.truth, self.hallucinate, self.broken, self.fail = set(truth), hallucinate, set(broken), set(fail)
        self.queries, self.in_flight, self.peak, self.delay = [], 0, 0, delay

    async def ask(self, query):
        self.queries.append(query)
        query.sent()
        self.in_flight += 1
        self.peak = max(self.peak, self.in_flight)
        await asyncio.sleep(self.delay)
        self.in_flight -= 1
        if query.kind in self.fail:
            raise VLMError("server down")
        if query.kind in self.broken:
            return Reply("no idea", None, self.name, 0.01, parse_error="no JSON")
        value = self.answer(query.kind, query.context)
        return Reply(json.dumps(value), value, self.name, 0.01)

    def answer(self, kind, context):
        """The JSON value this VLM answers to a query of ``kind`` with ``context``."""
        if kind in ("bin", "cross_bin"):
            m = {int(k): tuple(v) for k, v in context["markers"].items()}
            back = {v: k for k, v in m.items()}
            pairs = [
                p
                for p in sorted(self.truth | ({self.hallucinate} if self.hallucinate else set()))
                if ("reference", p[0]) in back and ("source", p[1]) in back
            ]
            value = [{"ref": back[("reference", r)], "src": back[("source", s)]} for r, s in pairs]
            used = [x for d in value for x in d.values()]
            return [d for d in value if used.count(d["ref"]) == 1 and used.count(d["src"]) == 1]
        pair = (context["reference"], context["source"])
        same = pair in self.truth or (kind == "verify_same" and pair == self.hallucinate)
        return {"same": same} if kind == "verify_same" else {"different": not same}


def captures():
    return marked_scene(REF)[3], marked_scene(SRC)[3]


def run(vlm, **conf):
    ref, src = captures()
    return correspondence.run(
        MatcherConfig(backend="vlm", **conf),
        ref.fusion.graph,
        src.fusion.graph,
        captures=(ref, src),
        vlm_conf=VLMConfig(),
        vlm=vlm,
    )


def final(corr):
    return {(m.reference_node, m.source_node) for m in corr.matches}


def test_markers_share_one_namespace():
    m = markers_for([4, 9], [2, 0, 7])
    assert m == {1: ("reference", 4), 2: ("reference", 9), 3: ("source", 2), 4: ("source", 0), 5: ("source", 7)}


def test_read_pairs_accepts_listed_ids_once():
    m = markers_for([10, 11, 12], [20, 21])  # ref 1..3, src 4..5
    pairs, rejected = read_pairs(
        [
            {"ref": 1, "src": 4},
            {"ref": 2, "src": 9},
            {"ref": 4, "src": 1},
            {"ref": True, "src": 5},
            "1-5",
            {"ref": 3, "src": 5},
        ],
        m,
    )
    assert pairs == [(10, 20), (12, 21)]
    assert [r["why"][:12] for r in rejected] == ["ref must be ", "ref must be ", "not an objec", "not an objec"]
    pairs, rejected = read_pairs([{"ref": 1, "src": 4}, {"ref": 2, "src": 4}, {"ref": 3, "src": 5}], m)
    assert pairs == [(12, 21)] and [r["item"] for r in rejected] == [{"ref": 1, "src": 4}, {"ref": 2, "src": 4}]
    assert read_pairs({"ref": 1, "src": 4}, m) == (
        [],
        [{"item": {"ref": 1, "src": 4}, "why": "answer is not a JSON array"}],
    )
    assert read_pairs([], m) == ([], [])


def test_read_verdict_fails_closed():
    ok = Reply("", {"same": True}, "m", 0.0)
    assert read_verdict(ok, "same") is True
    assert read_verdict(Reply("", {"same": "yes"}, "m", 0.0), "same") is None
    assert read_verdict(Reply("", None, "m", 0.0), "same") is None
    assert read_verdict(ok, "different") is None
    assert read_verdict(None, "same") is None


def test_one_to_one_keeps_best_supported_and_drops_equal_rivals():
    a = Candidate(0, 0, ["bin-0", "bin-1"], 2, verified=True)  # support 1.0
    b = Candidate(0, 1, ["bin-1"], 2, verified=True)  # 0.5, loses node r0 to a
    c = Candidate(1, 2, ["bin-2"], 1, verified=True)  # 1.0, rival of d on s2
    d = Candidate(2, 2, ["bin-2"], 1, verified=True)
    e = Candidate(3, 3, ["bin-3"], 1, verified=False)  # rejected by verification
    resolve_one_to_one([a, b, c, d, e])
    assert [x.kept for x in (a, b, c, d, e)] == [True, False, False, False, False]
    assert b.why == "a node of this pair has a better-supported match"
    assert c.why == d.why == "equally supported rival pairs share a node"


def test_stage_finds_truth_in_four_concurrent_rounds(tmp_path):
    vlm = ScriptedVLM(TRUTH, hallucinate=(4, 4))
    corr = run(vlm)
    assert final(corr) == TRUTH
    info = corr.info
    assert [r["name"] for r in info["rounds"]] == ["bins", "cross_bin", "verify_same", "verify_different"]
    n_bins = sum(b["queried"] for b in info["bins"])
    assert info["rounds"][0]["queries"] == n_bins >= 2
    assert vlm.peak >= n_bins  # every bin query was in flight at the same time
    cross = next(q for q in info["queries"] if q["kind"] == "cross_bin")
    assert {tuple(v) for v in cross["markers"].values()} >= {("reference", 3), ("source", 2)}
    assert cross["candidates"] == [[3, 2]]
    halluc = next(c for c in info["candidates"] if (c["reference_node"], c["source_node"]) == (4, 4))
    assert halluc["same"] is True and halluc["different"] is True and not halluc["kept"]
    assert sorted(map(tuple, info["final"])) == sorted(TRUTH)
    # the saved artifact holds every image a query names, and loads back the same
    corr.save(tmp_path)
    for q in info["queries"]:
        assert q["images"] and all((tmp_path / f).is_file() for f in q["images"])
        assert q["reply"]["text"]
    assert info["images"] == sorted(corr.images) and len(corr.images) >= 3
    loaded = type(corr).load(tmp_path)
    assert loaded.images == corr.images and loaded.to_json() == corr.to_json()
    json.dumps(info, allow_nan=False)


def test_queries_pipeline_along_the_longest_chain():
    # Bins, then the cross-bin query first; the bin candidates' verification goes out while it is
    # out, and each "different?" follows its own "same?" without waiting for the others.
    corr = run(ScriptedVLM(TRUTH, hallucinate=(4, 4), delay=0.25))
    assert final(corr) == TRUTH
    q = {a["name"]: a for a in corr.info["queries"]}
    bins = [a for a in q.values() if a["kind"] == "bin"]
    cross = q["cross-bin-0"]
    assert cross["sent_s"] >= max(a["answered_s"] for a in bins)
    from_bins = [c for c in corr.info["candidates"] if c["proposed_by"] != ["cross-bin-0"]]
    assert {(c["reference_node"], c["source_node"]) for c in from_bins} == TRUTH - {(3, 2)} | {(4, 4)}
    for c in from_bins:
        same = q[f"verify_same-r{c['reference_node']}-s{c['source_node']}"]
        different = q[f"verify_different-r{c['reference_node']}-s{c['source_node']}"]
        assert cross["sent_s"] <= same["sent_s"] < cross["answered_s"]
        assert same["answered_s"] <= different["sent_s"] < q["verify_same-r3-s2"]["answered_s"]
    assert q["verify_same-r3-s2"]["sent_s"] >= cross["answered_s"]
    assert cross["after"] == sorted(a["name"] for a in bins) and all(a["after"] == [] for a in bins)
    assert q["verify_same-r3-s2"]["after"] == ["cross-bin-0"]
    assert q["verify_different-r3-s2"]["after"] == ["verify_same-r3-s2"]
    assert all(len(q[f"verify_same-r{c['reference_node']}-s{c['source_node']}"]["after"]) == 1 for c in from_bins)
    assert q["verify_different-r3-s2"]["sent_s"] >= q["verify_same-r3-s2"]["answered_s"]
    phases = {p["name"]: p for p in corr.info["rounds"]}
    assert [p["queries"] for p in phases.values()] == [len(bins), 1, 5, 5]
    assert phases["verify_same"]["first_sent_s"] < phases["cross_bin"]["last_answered_s"]  # they overlap
    # the recorded order does not depend on which answer came first
    assert [a["name"] for a in corr.info["queries"]][-2:] == ["verify_different-r3-s2", "verify_different-r4-s4"]


def test_bin_prompt_lists_ids_and_rules():
    vlm = ScriptedVLM(TRUTH)
    run(vlm, cross_bin=False)
    q = next(q for q in vlm.queries if q.kind == "bin")
    m = q.context["markers"]
    n_ref = sum(v[0] == "reference" for v in m.values())
    ids = ", ".join(str(i) for i in range(1, n_ref + 1))
    assert f"Reference objects: {ids}." in q.prompt
    assert f"Source objects: {n_ref + 1}" in q.prompt
    assert "same narrow band of height" in q.prompt and "each number at most once" in q.prompt
    assert len(q.images) == 3 and q.schema["type"] == "array"


def test_verification_prompts_set_opposite_biases():
    same, different = verify_prompt("verify_same"), verify_prompt("verify_different")
    # "same?" leans to no (yes only when confident), "different?" leans to yes (yes when in doubt)
    assert "Say true only when you are confident that it is the very same item; when you are unsure, say false." in same
    assert "When you are in any doubt, say true." in different
    assert "doubt" not in same and "confident" not in different
    assert same.endswith('Answer with JSON only: {"same": true} or {"same": false}.')
    assert different.endswith('Answer with JSON only: {"different": true} or {"different": false}.')
    vlm = ScriptedVLM(TRUTH)
    run(vlm)
    asked = {q.kind: q.prompt for q in vlm.queries if q.kind.startswith("verify")}
    assert asked == {"verify_same": same, "verify_different": different}


def test_ablation_switches():
    corr = run(ScriptedVLM(TRUTH - {(1, 0)}, hallucinate=(1, 0)), verify="same")  # yes-biased 'same?' keeps it
    assert (1, 0) in final(corr)
    corr = run(ScriptedVLM(TRUTH - {(1, 0)}, hallucinate=(1, 0)), verify="both")
    assert (1, 0) not in final(corr)
    corr = run(ScriptedVLM(TRUTH - {(1, 0)}, hallucinate=(1, 0)), verify="none")
    assert (1, 0) in final(corr) and [r["name"] for r in corr.info["rounds"]] == ["bins", "cross_bin"]
    assert final(run(ScriptedVLM(TRUTH), cross_bin=False)) == TRUTH - {(3, 2)}
    one = run(ScriptedVLM(TRUTH), use_bins=False, cross_bin=False)
    assert one.info["rounds"][0]["queries"] == 1 and final(one) == TRUTH
    ctx = ScriptedVLM(TRUTH)
    run(ctx, views="context")
    assert all(len(q.images) == 1 for q in ctx.queries if q.kind == "bin")


def test_unparseable_answers_are_rejected():
    assert final(run(ScriptedVLM(TRUTH, broken={"verify_different"}))) == set()
    assert final(run(ScriptedVLM(TRUTH, broken={"verify_same"}))) == set()
    corr = run(ScriptedVLM(TRUTH, broken={"bin"}))
    assert final(corr) <= TRUTH
    assert all(q["candidates"] == [] for q in corr.info["queries"] if q["kind"] == "bin")


def test_every_bin_query_failing_raises():
    with pytest.raises(VLMError, match="every bin query failed"):
        run(ScriptedVLM(TRUTH, fail={"bin"}))
    corr = run(ScriptedVLM(TRUTH, fail={"verify_different"}))  # a failed verification rejects
    assert final(corr) == set()


def test_vlm_backends_need_the_captures():
    ref, src = captures()
    with pytest.raises(ValueError, match="pass captures"):
        correspondence.run(MatcherConfig(backend="simulated"), ref.fusion.graph, src.fusion.graph)


def test_stage_runs_inside_a_running_event_loop():
    async def inside():
        return run(ScriptedVLM(TRUTH))

    assert final(asyncio.run(inside())) == TRUTH


# -- the cross-bin pass covers every unmatched node ---------------------------------------------

# Nine reference and seven source objects, all of different colours, at heights spread so that
# the true pairs r8-s0 and r0-s6 (1.4 m apart) share no height bin: only the cross-bin pass shows them.
MANY_REF = [(0.1 + 0.2 * i, (20 + 25 * i, 200 - 20 * i, 60), (10, 12)) for i in range(9)]
MANY_SRC = [(0.1 + 0.25 * j, (60, 25 + 30 * j, 210 - 25 * j), (12, 10)) for j in range(7)]


def run_many(vlm, **conf):
    ref, src = marked_scene(MANY_REF, n_frames=3)[3], marked_scene(MANY_SRC, n_frames=3)[3]
    return correspondence.run(
        MatcherConfig(backend="vlm", **conf),
        ref.fusion.graph,
        src.fusion.graph,
        captures=(ref, src),
        vlm_conf=VLMConfig(),
        vlm=vlm,
    )


def cross_queries(vlm):
    return [q for q in vlm.queries if q.kind == "cross_bin"]


def test_cross_bin_batches_cover_every_unmatched_node_within_the_image_limit():
    vlm = ScriptedVLM({(8, 0), (0, 6)})
    corr = run_many(vlm, cross_bin_max_nodes=4)
    assert final(corr) == {(8, 0), (0, 6)}
    cross = cross_queries(vlm)
    assert len(cross) == 3 * 2  # nine reference nodes in batches of 3, seven source nodes in 4 + 3
    shown = []
    for q in cross:
        markers = {int(k): tuple(v) for k, v in q.context["markers"].items()}
        refs = [n for r, n in markers.values() if r == "reference"]
        srcs = [n for r, n in markers.values() if r == "source"]
        assert sorted(markers) == list(range(1, len(markers) + 1))  # unique, REF 1..N then SRC N+1..N+M
        assert [markers[m][0] for m in sorted(markers)] == ["reference"] * len(refs) + ["source"] * len(srcs)
        assert len(refs) <= 4 and len(srcs) <= 4 and len(q.images) == 3 <= VLMConfig().max_images_per_request
        assert all(i.width * i.height <= MatcherConfig().image_pixels for i in q.images)
        shown += [(r, s) for r in refs for s in srcs]
    assert sorted(shown) == [(r, s) for r in range(9) for s in range(7)]  # every unmatched pair, once
    names = [q["name"] for q in corr.info["queries"] if q["kind"] == "cross_bin"]
    assert names == [f"cross-bin-{k}" for k in range(6)]
    assert corr.info["rounds"][1] == {**corr.info["rounds"][1], "name": "cross_bin", "queries": 6, "failed": 0}


def test_cross_bin_batches_shrink_to_what_a_crop_grid_holds():
    # 10 000 pixels hold a grid of two readable crops, not three (set_of_marks.grid_capacity)
    vlm = ScriptedVLM(set())
    run_many(vlm, image_pixels=10_000)
    cross = cross_queries(vlm)
    sides = [sorted(r for r, _ in q.context["markers"].values()) for q in cross]
    assert len(cross) == 5 * 4 and all(s.count("reference") <= 2 and s.count("source") <= 2 for s in sides)
    # the nodes a bin query matched are left out: r4-s3 share a bin
    vlm = ScriptedVLM({(4, 3)})
    run_many(vlm, cross_bin_max_nodes=12)
    (cross,) = cross_queries(vlm)
    assert {("reference", 4), ("source", 3)}.isdisjoint(map(tuple, cross.context["markers"].values()))
    assert len(cross.context["markers"]) == 8 + 6


# -- through the real client and the fake server on loopback ------------------------------------


class ContextClient(OpenAICompatibleVLM):
    """The real client, which also sends each query's kind and context (never sent to a real
    server) so that the fake server can answer as ScriptedVLM does."""

    def request_body(self, query, max_tokens=None, thinking_off=False):
        body = super().request_body(query, max_tokens, thinking_off)
        body["x_query"] = {"kind": query.kind, "context": query.context}
        return body


def run_http(script, **conf):
    with FakeOpenAI(script) as server:
        vconf = VLMConfig(base_url=server.base_url, backoff_s=0.001, max_retries=0)
        client = ContextClient(vconf)
        corr = run(client, **conf)
        asyncio.run(client.close())
    return corr, server


def scripted_answer(vlm, shape=lambda text, kind: text):
    """A fake-server script answering as ``vlm`` (a ScriptedVLM), the JSON text passed through ``shape``."""

    def answer(req):
        q = req.json["x_query"]
        return shape(json.dumps(vlm.answer(q["kind"], q["context"])), q["kind"])

    return answer


@pytest.mark.parametrize(
    "shape",
    [
        lambda text, kind: f"```json\n{text}\n```",
        lambda text, kind: f"<think>The crops show a {kind} question; comparing colour and shape.</think>\n{text}",
    ],
    ids=["fenced", "think"],
)
def test_fenced_and_think_prefixed_answers_match_what_plain_json_does(shape):
    truth = ScriptedVLM(TRUTH, hallucinate=(4, 4))
    plain, _ = run_http(scripted_answer(truth))
    wrapped, server = run_http(scripted_answer(truth, shape))
    assert server.errors == [] and final(plain) == TRUTH
    assert final(wrapped) == final(plain) and wrapped.matches == plain.matches

    def fates(corr):  # (proposers in the order their answers came in, which may differ between runs)
        return [{**c, "proposed_by": sorted(c["proposed_by"])} for c in corr.info["candidates"]]

    assert fates(wrapped) == fates(plain) and wrapped.info["final"] == plain.info["final"]
    assert wrapped.info["failed_queries"] == plain.info["failed_queries"] == {}
    assert all(q["reply"]["text"].startswith(("```json", "<think>")) for q in wrapped.info["queries"])


def test_failed_queries_fail_closed_and_are_counted_by_reason():
    truth = ScriptedVLM(TRUTH, hallucinate=(4, 4))
    plain = scripted_answer(truth)

    def script(req):
        q = req.json["x_query"]
        pair = (q["context"].get("reference"), q["context"].get("source"))
        if q["kind"] == "cross_bin":  # cut off, also with the larger budget: r3-s2 is never proposed
            return fake_openai.Reply(text='[{"ref": 4, "src": 9}, {"ref"', finish_reason="length")
        if q["kind"] == "verify_same" and pair == (1, 0):
            return fake_openai.Reply(reasoning="Both crops show a green box of the same ...", finish_reason="length")
        if q["kind"] == "verify_different" and pair == (0, 1):
            return fake_openai.Reply(refusal="I cannot compare these images.")
        return plain(req)

    corr, server = run_http(script)
    assert final(corr) == {(2, 3)}  # r0-s1, r1-s0 lost their verification, r3-s2 the cross-bin answer
    info = corr.info
    assert info["failed_queries"] == {"length": 1, "reasoning_only": 1, "refusal": 1}
    q = {a["name"]: a for a in info["queries"]}
    cross = q["cross-bin-0"]
    assert cross["failure"] == "length" and cross["candidates"] == [] and cross["reply"]["attempts"] == 2
    assert cross["error"].startswith("the answer was cut off at max_tokens=2048 (finish_reason 'length')")
    assert q["verify_same-r1-s0"]["failure"] == "reasoning_only" and q["verify_same-r1-s0"]["answer"] is None
    assert q["verify_different-r0-s1"]["failure"] == "refusal"
    assert q["verify_different-r0-s1"]["error"] == "the model refused: I cannot compare these images."
    assert q["verify_different-r0-s1"]["reply"]["refusal"] == "I cannot compare these images."
    why = {(c["reference_node"], c["source_node"]): c["why"] for c in info["candidates"]}
    assert why[(1, 0)] == "'same?' gave no answer (reasoning_only): rejected"
    assert why[(0, 1)] == "'different?' gave no answer (refusal): rejected"
    assert {r["name"]: r["failed"] for r in info["rounds"]} == {
        "bins": 0,
        "cross_bin": 1,
        "verify_same": 1,
        "verify_different": 1,
    }
    assert len(server.received) == sum(r["queries"] for r in info["rounds"]) + 2  # two re-asked by the client
