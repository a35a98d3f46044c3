"""Object listing (method.md §2): frame choice, batching, names, prompt, and full runs against a
fake OpenAI-compatible server."""

import io
import json
import types

import numpy as np
import pytest
from PIL import Image as PILImage

from prose import chain, runner
from prose.config import ConfigError, ListingConfig, VLMConfig, build_config
from prose.eval.fake_openai import FakeOpenAI, Reply, free_port, message_images, message_text
from prose.io.capture import Capture
from prose.stages import listing
from prose.stages.listing import (
    PROMPT_ADDITIONS,
    Listing,
    ListingError,
    build_prompt,
    merge_names,
    normalize_name,
    select_frames,
    sharpness,
    split_batches,
)


def textured(rng, amplitude: float, shape=(48, 64)) -> np.ndarray:
    """A grey frame with uniform noise of ``amplitude`` grey levels (0: flat, i.e. fully blurred)."""
    base = np.full(shape, 120.0) + rng.uniform(-amplitude, amplitude, shape)
    return np.repeat(np.clip(base, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def test_sharpness_ranks_blur_below_detail():
    rng = np.random.default_rng(0)
    sharp = textured(rng, 40)
    blurred = sharp.astype(np.float32)
    for _ in range(3):  # box blur
        blurred = (blurred + np.roll(blurred, 1, 0) + np.roll(blurred, 1, 1) + np.roll(blurred, (1, 1), (0, 1))) / 4
    assert sharpness(sharp) > 10 * sharpness(blurred.astype(np.uint8))
    assert sharpness(textured(rng, 0)) == 0.0


def test_select_frames_sharpest_per_window():
    rng = np.random.default_rng(1)
    amplitude = {2: 40, 5: 60, 6: 30, 9: 20, 11: 50}  # windows of 12 frames into 3: [0,4) [4,8) [8,12)
    images = np.stack([textured(rng, amplitude.get(i, 1)) for i in range(12)])
    assert select_frames(images, 3) == [2, 5, 11]
    assert select_frames(images, 3, prefer_sharp=False) == [0, 6, 11]
    assert select_frames(images, 12) == list(range(12)) == select_frames(images, 20)
    flat = np.stack([textured(rng, 0) for _ in range(12)])
    assert select_frames(flat, 3) == [0, 4, 8]  # ties: the window's first frame
    assert select_frames(images[:7], 2) == [2, 5]  # windows [0,3) [3,7)


def test_split_batches_interleaved_and_balanced():
    frames = list(range(100, 116))
    assert split_batches(frames, 8) == [frames[0::2], frames[1::2]]
    b = split_batches(list(range(17)), 8)
    assert [len(x) for x in b] == [6, 6, 5] and sorted(sum(b, [])) == list(range(17))
    assert split_batches([3, 4], 8) == [[3, 4]]
    assert split_batches([1, 2, 3], 1) == [[1], [2], [3]]
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        split_batches([1], 0)


@pytest.mark.parametrize(
    "raw, name",
    [
        ("Chair", "chair"),
        ("  Coffee   Tables ", "coffee table"),
        ("couches", "couch"),
        ("boxes", "box"),
        ("shelves", "shelf"),
        ("bookshelves", "bookshelf"),
        ("glasses", "glasses"),
        ("wine glass", "wine glass"),
        ("mattresses", "mattress"),
        ("mattress", "mattress"),
        ("batteries", "battery"),
        ("dishes", "dish"),
        ("knives", "knife"),
        ("gloves", "glove"),
        ("shoes", "shoe"),
        ("potatoes", "potato"),
        ("cactus", "cactus"),
        ("people", "person"),
        ("chests of drawers", "chest of drawers"),
        ("2 chairs", "chair"),
        ("the lamps", "lamp"),
        ("a pair of scissors", "scissors"),
        ("Cushion (red)", "cushion"),
        ('"bed"', "bed"),
        ("'rug'.", "rug"),
        ("TVs", "tv"),
        ("floor_lamp", "floor lamp"),
        ("bus", "bus"),
        ("vases", "vase"),
        ("", ""),
        ("the", ""),
    ],
)
def test_normalize_name(raw, name):
    assert normalize_name(raw) == name


def test_merge_orders_by_agreement_then_first_mention_and_removes_structure():
    batches = [
        ["Sofa", "lamp", "Walls", "sofas", "brick wall", "person"],
        ["table", "lamp", "Hands", "ceiling light", "robotic arms"],
        ["plant", "table", "lamp", "floor"],
    ]
    conf = ListingConfig()
    names, dropped = merge_names(batches, 20, conf.excluded_classes, conf.excluded_body_parts)
    assert names == ["lamp", "table", "sofa", "ceiling light", "robotic arm", "plant"]
    assert dropped == [{"name": n, "why": "structural"} for n in ("wall", "brick wall", "person", "hand", "floor")]


@pytest.mark.parametrize(
    "raw, excluded",
    [
        ("walls", True),
        ("brick wall", True),
        ("ceiling", True),
        ("a person", True),
        ("young woman", True),
        ("black cat", True),
        ("small dogs", True),
        ("hands", True),
        ("left hand", True),
        ("human arm", True),
        ("person's hand", True),
        ("hand of a person", True),
        ("feet", True),
        ("robotic arm", False),
        ("arm chair", False),
        ("armchair", False),
        ("chair legs", False),
        ("table leg", False),
        ("arm of a sofa", False),
        ("hand dryer", False),
        ("hand towel", False),
        ("foot stool", False),
        ("cat tree", False),
        ("dog bed", False),
        ("wall clock", False),
        ("floor lamp", False),
    ],
)
def test_only_structure_people_pets_and_a_persons_body_parts_are_excluded(raw, excluded):
    conf = ListingConfig()
    names, dropped = merge_names([[raw]], 20, conf.excluded_classes, conf.excluded_body_parts)
    name = normalize_name(raw)
    assert (names, dropped) == (([], [{"name": name, "why": "structural"}]) if excluded else ([name], []))


def test_merge_caps_and_reports_the_rest():
    names, dropped = merge_names([[f"item {i}" for i in range(25)]], 20)
    assert names == [f"item {i}" for i in range(20)]
    assert dropped == [{"name": f"item {i}", "why": "over the cap"} for i in range(20, 25)]


def test_prompt_switches_each_remove_their_paragraph():
    full = build_prompt(ListingConfig(), 8)
    paragraphs = full.split("\n\n")
    assert len(paragraphs) == 7 and "8 images" in paragraphs[0] and "at most 20 objects" in paragraphs[-1]
    for key, text in PROMPT_ADDITIONS.items():
        assert text in paragraphs
        without = build_prompt(ListingConfig(**{key: False}), 8)
        assert without.split("\n\n") == [p for p in paragraphs if p != text]
    bare = build_prompt(ListingConfig(**{k: False for k in PROMPT_ADDITIONS}, max_objects=12), 3)
    assert bare.split("\n\n") == [
        paragraphs[0].replace("8 images", "3 images"),
        "List at most 12 objects. " + paragraphs[-1].split(". ", 1)[1],
    ]


# -- runs against the fake server ---------------------------------------------------------------


def coded_capture(n: int = 6) -> Capture:
    """``n`` textured frames; frame i carries its index as the red level of a 16x16 corner block."""
    rng = np.random.default_rng(3)
    images = np.stack([textured(rng, 30) for _ in range(n)])
    for i in range(n):
        images[i, :16, :16] = (15 + 25 * i, 0, 0)
    return Capture(
        name="reference", path="memory", kind="images", images=images, frame_names=[f"{i:03d}.jpg" for i in range(n)]
    )


def first_frame(req) -> int:
    """Which capture frame the request's first image is (decoded from the corner block)."""
    _, data = message_images(req.json)[0]
    red = np.asarray(PILImage.open(io.BytesIO(data)).convert("RGB"))[2:14, 2:14, 0].mean()
    return int(round((red - 15) / 25))


def vlm_conf(server_url: str, **kw) -> VLMConfig:
    return VLMConfig(**{"base_url": server_url, "model": "lister", "backoff_s": 0.001, "max_retries": 1, **kw})


def test_full_run_batches_retries_and_reports_failures(tmp_path):
    asked = {}

    def script(req):
        frame = first_frame(req)
        asked[frame] = asked.get(frame, 0) + 1
        if frame == 0:
            return '["Chairs", "table", "wall"]'
        if frame == 1:  # unusable first, fine when asked again
            return "I can see a few things." if asked[frame] == 1 else '```json\n["chair", "lamp"]\n```'
        if frame == 2:
            return Reply(status=500, error="model crashed")
        return "no list here"  # frame 3's batch: unusable twice

    conf = ListingConfig(backend="vlm", frames=8, batch_size=8)
    with FakeOpenAI(script) as server:
        result = listing.run(conf, vlm_conf(server.base_url, max_images_per_request=2), coded_capture(8))
    assert result.frames == list(range(8))
    assert [b["frames"] for b in result.batches] == [[0, 4], [1, 5], [2, 6], [3, 7]]
    assert result.names == ["chair", "table", "lamp"]
    assert asked == {0: 1, 1: 2, 2: 2, 3: 2}  # the 500 batch: client retry; the garbage ones: re-asked once
    assert len(server.received) == 7
    for req in server.received:
        assert len(message_images(req.json)) == 2
        assert message_text(req.json) == build_prompt(conf, 2)
    b1 = result.batches[1]
    assert b1["usable"] and len(b1["calls"]) == 2 and b1["calls"][0]["parse_error"].startswith("no JSON value")
    assert b1["calls"][1]["value"] == ["chair", "lamp"] and b1["calls"][1]["model"] == "lister"
    assert [f["batch"] for f in result.failures] == [2, 3]
    assert result.failures[0]["frames"] == [2, 6]
    assert (
        "failed after 2 attempt(s): HTTP 500" in result.failures[0]["error"]
        and "model crashed" in result.failures[0]["error"]
    )
    assert result.failures[1]["error"].startswith("unusable answer: no JSON value found")
    assert [f["failure"] for f in result.failures] == ["transport", "unparseable"]
    assert result.failed_queries == {"transport": 1, "unparseable": 3}  # batch 1's first call, batch 3's two
    assert {"name": "wall", "why": "structural"} in result.dropped
    assert result.server == server.base_url + "/chat/completions" and result.model == "lister"
    result.save(tmp_path)
    doc = json.loads((tmp_path / "listing.json").read_text())
    assert doc["schema_version"] == 1 and doc["names"] == result.names
    assert doc["failed_queries"] == result.failed_queries
    assert Listing.load(tmp_path).to_json() == result.to_json()


def test_failed_answers_are_named_counted_and_never_listed(tmp_path):
    def script(req):  # one batch per frame
        frame = first_frame(req)
        if frame == 1:
            return Reply(refusal="I can't describe this room.")
        if frame == 2:  # cut off, also with the larger budget
            return Reply(text='["chair", "lamp", "ta', finish_reason="length")
        if frame == 3:  # a thinking model that thinks whatever it is told
            return Reply(reasoning="Let me look at the frames one by one.", finish_reason="length")
        return '["desk", "monitor"]'

    with FakeOpenAI(script) as server:
        result = listing.run(
            ListingConfig(backend="vlm", frames=4, batch_size=1), vlm_conf(server.base_url), coded_capture(4)
        )
    assert result.names == ["desk", "monitor"]  # the cut-off list gave no "chair" or "lamp"
    assert [(f["batch"], f["failure"]) for f in result.failures] == [
        (1, "refusal"),
        (2, "length"),
        (3, "reasoning_only"),
    ]
    assert result.failures[0]["error"] == "unusable answer: the model refused: I can't describe this room."
    assert result.failed_queries == {"length": 1, "reasoning_only": 1, "refusal": 1}
    # the client asked the cut-off batch again with 4x the budget and the thinking one with thinking off;
    # a refusal or a failure the client handled already is not re-asked by the stage
    by_frame = {f: [r.json for r in server.received if first_frame(r) == f] for f in range(4)}
    assert [len(by_frame[f]) for f in range(4)] == [1, 1, 2, 2]
    assert [b["max_tokens"] for b in by_frame[2]] == [512, 2048]
    assert [b.get("chat_template_kwargs") for b in by_frame[3]] == [None, {"enable_thinking": False}]
    assert [c["failure"] for c in result.batches[2]["calls"]] == ["length"]
    result.save(tmp_path)
    assert json.loads((tmp_path / "listing.json").read_text())["failed_queries"] == result.failed_queries


@pytest.mark.parametrize(
    "wrap",
    [
        lambda text: f"```json\n{text}\n```",
        lambda text: f"<think>The frames show an office; I will list what is visible.</think>\n\n{text}",
    ],
    ids=["fenced", "think"],
)
def test_fenced_and_think_prefixed_answers_list_what_plain_json_does(wrap):
    answers = {0: ["Desks", "monitor"], 1: ["desk", "office chair", "wall"], 2: ["monitor", "lamp"], 3: ["desk"]}

    def listed(shape):
        with FakeOpenAI(lambda req: shape(json.dumps(answers[first_frame(req)]))) as server:
            conf = ListingConfig(backend="vlm", frames=4, batch_size=1)
            return listing.run(conf, vlm_conf(server.base_url), coded_capture(4))

    plain, wrapped = listed(lambda text: text), listed(wrap)
    assert plain.names == ["desk", "monitor", "office chair", "lamp"] and plain.failures == []
    assert wrapped.names == plain.names and wrapped.dropped == plain.dropped and wrapped.failures == []
    assert [b["names"] for b in wrapped.batches] == [b["names"] for b in plain.batches]


def test_batch_size_is_bounded_by_the_config_and_one_batch_keeps_mention_order():
    with FakeOpenAI(lambda req: '["Sofa", "lamps", "bookcase"]') as server:
        result = listing.run(
            ListingConfig(backend="vlm", frames=3, batch_size=4), vlm_conf(server.base_url), coded_capture(6)
        )
    assert len(server.received) == 1 and len(message_images(server.received[0].json)) == 3
    assert result.names == ["sofa", "lamp", "bookcase"] and result.failures == []


def test_no_usable_list_fails_naming_server_model_and_last_error():
    with FakeOpenAI(lambda req: Reply(status=503, error="overloaded")) as server:
        with pytest.raises(ListingError) as info:
            listing.run(
                ListingConfig(backend="vlm", frames=4, batch_size=2), vlm_conf(server.base_url), coded_capture(4)
            )
    msg = str(info.value)
    assert msg.startswith(
        f"listing of capture 'reference': the VLM at {server.base_url}/chat/completions (model lister) "
        "gave no usable object list in 2 batch(es); last error: VLM request to"
    )
    assert "HTTP 503" in msg and "overloaded" in msg
    url = f"http://127.0.0.1:{free_port()}/v1"
    with pytest.raises(
        ListingError, match=r"the VLM at http://127\.0\.0\.1:\d+/v1/chat/completions \(model lister\).*ConnectError"
    ):
        listing.run(ListingConfig(backend="vlm", frames=2), vlm_conf(url), coded_capture(2))
    with FakeOpenAI(lambda req: '["walls", "Floor", "a person"]') as server:
        with pytest.raises(ListingError, match=r"listed no objects besides structure \(dropped: wall, floor, person\)"):
            listing.run(ListingConfig(backend="vlm", frames=2), vlm_conf(server.base_url), coded_capture(2))


def test_pipeline_runs_listing_only_when_enabled(tmp_path, monkeypatch):
    class Done:  # stand-ins for the later stages' outputs: this test is about the wiring
        down_points, names, graph = (), {}, types.SimpleNamespace(nodes=())

    monkeypatch.setattr(chain.geometry, "run", lambda conf, capture: Done())
    prompted = []  # the names each segmentation call was prompted with
    monkeypatch.setattr(
        chain.segmentation, "run", lambda conf, capture, geo, names=None: prompted.append(names) or Done()
    )
    monkeypatch.setattr(chain.fusion, "run", lambda conf, geo, seg: Done())
    capture = coded_capture(4)
    with FakeOpenAI(lambda req: '["desk", "monitor"]') as server:
        runner.parse_capture(build_config(), capture)
        assert len(server.received) == 0
        conf = build_config({"listing": {"backend": "vlm", "frames": 4}, "vlm": {"base_url": server.base_url}})
        runner.parse_capture(conf, capture)
    assert len(server.received) == 1
    assert prompted == [None, ["desk", "monitor"]]  # the listed names reach segmentation (SAM 3's prompts)


def test_sam3_without_listing_is_refused_before_any_stage(tmp_path):
    conf = build_config({"segmentation": {"backend": "sam3"}})
    with pytest.raises(
        ConfigError,
        match=r"segmentation.backend = 'sam3' prompts with the listed object names, but listing.backend is 'off'",
    ):
        chain.check(conf, {"reference": tmp_path / "never-read", "source": tmp_path / "never-read"})
