"""The OpenAI-compatible VLM client against a real loopback server, and the answer parser."""

import asyncio
import email.utils
import io

import numpy as np
import pytest
from PIL import Image as PILImage

from prose.config import VLMConfig
from prose.eval.fake_openai import FakeOpenAI, Reply, free_port, message_images, message_text
from prose.models.vlm import POOL_SHARD_CONNECTIONS, OpenAICompatibleVLM, make_vlm, retry_after_s
from prose.models.vlm_parse import parse_json_answer, schema_error, strip_think
from prose.models.vlm_types import FAILURES, Image, Query, VLMError
from prose.models.vlm_types import Reply as VLMReply

LIST_SCHEMA = {"type": "array", "items": {"type": "string"}}
PAIRS_SCHEMA = {
    "type": "array",
    "items": {
        "type": "object",
        "required": ["ref", "src"],
        "properties": {"ref": {"type": "integer"}, "src": {"type": "integer"}},
    },
}


def conf_for(url: str, **kw) -> VLMConfig:
    base = dict(
        base_url=url,
        model="test-model",
        backoff_s=0.001,
        backoff_max_s=3.0,
        max_retries=3,
        connect_timeout_s=1.0,
        timeout_s=5.0,
    )
    return VLMConfig(**{**base, **kw})


def ask(conf: VLMConfig, *queries: Query, **client_kw):
    """Send the queries concurrently through one client; the replies (or exceptions) in order."""
    queries = queries or (listing_query(),)

    async def go():
        async with OpenAICompatibleVLM(conf, **client_kw) as vlm:
            return await asyncio.gather(*(vlm.ask(q) for q in queries), return_exceptions=True)

    return asyncio.run(go())


def listing_query(**kw) -> Query:
    return Query(
        prompt=kw.pop("prompt", "List the objects."), kind="listing", schema=kw.pop("schema", LIST_SCHEMA), **kw
    )


def test_request_shape_and_reply(monkeypatch):
    monkeypatch.setenv("PROSE_TEST_KEY", "sk-secret-123")
    rgb = np.zeros((200, 300, 3), np.uint8)
    rgb[:, :150] = (200, 30, 30)
    images = [Image.from_array(rgb), Image.from_array(rgb[:, ::-1].copy(), long_side=100)]
    reply_text = '```json\n["chair", "table"]\n```'
    with FakeOpenAI(lambda req: Reply(text=reply_text, usage={"prompt_tokens": 321, "completion_tokens": 7})) as server:
        conf = conf_for(server.base_url, api_key_env="PROSE_TEST_KEY", image_long_side=128, temperature=0.0)
        (reply,) = ask(conf, listing_query(images=images, system="You list objects."))
    assert len(server.received) == 1
    req = server.received[0]
    body = req.json
    assert req.path == "/v1/chat/completions"
    assert req.headers["authorization"] == "Bearer sk-secret-123"
    assert body["model"] == "test-model"
    assert body["temperature"] == 0.0
    assert "chat_template_kwargs" not in body  # not configured: hosted APIs answer 400 to it
    assert body["response_format"] == {
        "type": "json_schema",
        "json_schema": {"name": "prose_listing", "schema": LIST_SCHEMA},
    }
    assert [m["role"] for m in body["messages"]] == ["system", "user"]
    assert body["messages"][0]["content"] == "You list objects."
    parts = body["messages"][1]["content"]
    assert [p["type"] for p in parts] == ["text", "image_url", "image_url"]
    assert message_text(body) == "List the objects."
    decoded = [PILImage.open(io.BytesIO(data)) for _, data in message_images(body)]
    assert [media for media, _ in message_images(body)] == ["image/jpeg", "image/jpeg"]
    assert [(im.format, im.size) for im in decoded] == [("JPEG", (128, 85)), ("JPEG", (100, 67))]
    left = np.asarray(decoded[0].convert("RGB"))[40, 20].astype(int)
    assert np.abs(left - (200, 30, 30)).max() < 25  # the pixels survived, in order
    assert reply.value == ["chair", "table"] and reply.parse_error is None
    assert reply.model == "test-model" and reply.attempts == 1 and reply.finish_reason == "stop"
    assert reply.failure is None and reply.record()["failure"] is None
    assert reply.usage == {"prompt_tokens": 321, "completion_tokens": 7}
    assert 0 < reply.latency_s < 5
    assert "sk-secret" not in repr(reply.record()) and "sk-secret" not in repr(make_vlm(conf))


def test_switches_off_no_key_no_thinking_flag(monkeypatch):
    monkeypatch.delenv("PROSE_VLM_API_KEY", raising=False)
    with FakeOpenAI() as server:
        conf = conf_for(server.base_url, structured_output="off", temperature=0.7)
        (reply,) = ask(conf, listing_query())
    body = server.received[0].json
    assert "authorization" not in server.received[0].headers
    assert "chat_template_kwargs" not in body and "response_format" not in body
    assert body["temperature"] == 0.7 and body["messages"][0]["role"] == "user"
    assert reply.value == []


def test_too_many_images_refused():
    conf = conf_for("http://127.0.0.1:9/v1", max_images_per_request=2)
    img = Image.from_array(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="max_images_per_request=2"):
        OpenAICompatibleVLM(conf).request_body(listing_query(images=[img] * 3))


def test_retries_on_5xx_and_429_then_succeeds():
    script = [Reply(status=500), Reply(status=503), Reply(status=429), '["lamp"]']
    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url))
    assert len(server.received) == 4
    assert reply.attempts == 4 and reply.value == ["lamp"]


def test_gives_up_after_max_retries():
    with FakeOpenAI(lambda req: Reply(status=502, error="bad gateway")) as server:
        (err,) = ask(conf_for(server.base_url, max_retries=2))
    assert len(server.received) == 3
    assert isinstance(err, VLMError)
    assert (
        f"VLM request to {server.base_url}/chat/completions (model test-model) failed after 3 attempt(s): HTTP 502"
        in str(err)
    )
    assert "bad gateway" in str(err)


def test_retry_after_seconds_is_waited():
    script = [Reply(status=429, headers={"Retry-After": "1"}), '["sofa"]']
    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url))
    gap = server.received[1].t - server.received[0].t
    assert reply.attempts == 2
    assert 0.95 <= gap < 2.5  # backoff_s is 1 ms: only Retry-After explains a one-second wait


def test_retry_after_parsing():
    now = 1_700_000_000.0
    assert retry_after_s("7", now) == 7.0
    assert retry_after_s("0.25", now) == 0.25
    assert retry_after_s(email.utils.formatdate(now + 30, usegmt=True), now) == pytest.approx(30.0)
    assert retry_after_s(email.utils.formatdate(now - 30, usegmt=True), now) == 0.0
    assert retry_after_s("-3", now) == 0.0
    assert retry_after_s("soon", now) is None
    assert retry_after_s(None, now) is None


def test_backoff_is_exponential_full_jitter_capped():
    class Top:  # the top of each jitter interval
        def uniform(self, a, b):
            return b

    vlm = OpenAICompatibleVLM(conf_for("http://x/v1", backoff_s=0.5, backoff_max_s=3.0), rng=Top())
    assert [vlm.backoff_s(k) for k in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert vlm.backoff_s(0, retry_after=10.0) == 3.0 and vlm.backoff_s(4, retry_after=0.2) == 0.2
    jittered = OpenAICompatibleVLM(conf_for("http://x/v1", backoff_s=0.5, backoff_max_s=3.0))
    waits = [jittered.backoff_s(2) for _ in range(200)]
    assert min(waits) >= 0 and max(waits) <= 2.0 and np.std(waits) > 0.3  # uniform on [0, 2]


def test_connect_error_retried_then_fails_naming_server_and_model():
    url = f"http://127.0.0.1:{free_port()}/v1"
    waits = []

    async def fake_sleep(s):
        waits.append(s)

    (err,) = ask(conf_for(url, max_retries=2), listing_query(), sleep=fake_sleep)
    assert isinstance(err, VLMError)
    assert str(err).startswith(
        f"VLM request to {url}/chat/completions (model test-model) failed after 3 attempt(s): ConnectError"
    )
    assert len(waits) == 2


@pytest.mark.parametrize("status", [400, 401, 404, 422])
def test_no_retry_on_other_4xx(status, monkeypatch):
    monkeypatch.setenv("PROSE_VLM_API_KEY", "sk-leak-me")

    def echo_auth(req):  # a server that echoes the key back must not get it into the message
        return Reply(status=status, error=f"denied for {req.headers.get('authorization')}")

    with FakeOpenAI(echo_auth) as server:
        (err,) = ask(conf_for(server.base_url), listing_query(schema=None))
    assert len(server.received) == 1
    assert isinstance(err, VLMError) and f"failed after 1 attempt(s): HTTP {status}" in str(err)
    assert "sk-leak-me" not in str(err) and "Bearer ***" in str(err)


def test_timeout_retried_then_fails():
    script = [Reply(text='["x"]', delay_s=3.0), '["bed"]']
    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url, timeout_s=0.3))
        assert reply.value == ["bed"] and reply.attempts == 2
    with FakeOpenAI(lambda req: Reply(text="[]", delay_s=3.0)) as server:
        (err,) = ask(conf_for(server.base_url, timeout_s=0.2, max_retries=1))
    assert isinstance(err, VLMError) and "failed after 2 attempt(s): no answer within vlm.timeout_s=0.2 s" in str(err)
    assert len(server.received) == 2


def test_truncated_and_malformed_bodies_are_retried():
    script = [
        Reply(text='["chair"]', truncate=True),
        Reply(raw=b'{"choices": [{"mess'),
        Reply(json={"no": "choices"}),
        '["desk"]',
    ]
    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url))
    assert reply.attempts == 4 and reply.value == ["desk"]
    with FakeOpenAI(lambda req: Reply(raw=b"<html>oops</html>")) as server:
        (err,) = ask(conf_for(server.base_url, max_retries=1))
    assert isinstance(err, VLMError) and "unreadable response body" in str(err) and "oops" in str(err)


def test_on_sent_fires_once_when_the_request_is_on_the_wire():
    # The server answers 0.4 s after the request arrived: on_sent must come before that, and
    # only once although the first attempt is answered 503 and retried.
    events = []

    async def go(url):
        async with OpenAICompatibleVLM(conf_for(url)) as vlm:
            t0 = asyncio.get_running_loop().time()
            query = listing_query(on_sent=lambda: events.append(asyncio.get_running_loop().time() - t0))
            reply = await vlm.ask(query)
            return reply, asyncio.get_running_loop().time() - t0

    script = [Reply(status=503, headers={"Retry-After": "0"}), Reply(text='["lamp"]', delay_s=0.4)]
    with FakeOpenAI(script) as server:
        reply, answered = asyncio.run(go(server.base_url))
    assert reply.attempts == 2 and reply.value == ["lamp"]
    assert len(events) == 1 and events[0] < 0.3 and answered >= 0.4
    with FakeOpenAI() as server:  # a query without on_sent is fine too
        (reply,) = ask(conf_for(server.base_url))
    assert reply.value == []


def test_concurrency_cap():
    with FakeOpenAI(lambda req: Reply(text='["x"]', delay_s=0.15)) as server:
        replies = ask(conf_for(server.base_url, max_concurrency=3), *[listing_query() for _ in range(10)])
    assert all(r.value == ["x"] for r in replies)
    assert len(server.received) == 10
    assert server.peak_in_flight == 3


def test_concurrency_beyond_one_pool_shard_and_keep_alive():
    # One httpx pool holds at most POOL_SHARD_CONNECTIONS connections; 20 requests at once still
    # all reach the server together, and the next round reuses the same 20 connections.
    assert POOL_SHARD_CONNECTIONS < 20

    async def go(conf):
        async with OpenAICompatibleVLM(conf) as vlm:
            for _ in range(2):
                await asyncio.gather(*(vlm.ask(listing_query()) for _ in range(20)))

    with FakeOpenAI(lambda req: Reply(text='["x"]', delay_s=0.5)) as server:
        asyncio.run(go(conf_for(server.base_url, max_concurrency=20)))
    assert len(server.received) == 40 and server.peak_in_flight == 20
    first, second = {r.port for r in server.received[:20]}, {r.port for r in server.received[20:]}
    assert len(first) == 20 and second == first


def test_structured_output_auto_falls_back_once():
    def script(req):
        if "response_format" in req.json:
            return Reply(status=400, error="response_format of type json_schema is not supported by this server")
        return '["tv"]'

    async def go(conf):
        async with OpenAICompatibleVLM(conf) as vlm:
            first = await vlm.ask(listing_query())
            second = await vlm.ask(listing_query())
            return first, second, vlm.structured

    with FakeOpenAI(script) as server:
        first, second, structured = asyncio.run(go(conf_for(server.base_url, max_retries=0)))
    assert [("response_format" in r.json) for r in server.received] == [True, False, False]
    assert first.value == second.value == ["tv"] and first.attempts == 2 and second.attempts == 1
    assert structured is False
    with FakeOpenAI(script) as server:  # forced json_schema: the rejection is final
        (err,) = ask(conf_for(server.base_url, structured_output="json_schema"))
    assert isinstance(err, VLMError) and "HTTP 400" in str(err) and len(server.received) == 1
    with FakeOpenAI(lambda req: Reply(status=400, error="messages: bad role")) as server:  # other 400s: no fallback
        (err,) = ask(conf_for(server.base_url))
    assert isinstance(err, VLMError) and len(server.received) == 1


def test_unparseable_answer_is_a_reply_with_parse_error():
    with FakeOpenAI(lambda req: "I cannot help with that.") as server:
        (garbage,) = ask(conf_for(server.base_url), listing_query())
    assert garbage.value is None and garbage.parse_error.startswith("no JSON value found")
    assert garbage.failure == "unparseable" and len(server.received) == 1
    assert garbage.record()["parse_error"] == garbage.parse_error and garbage.record()["failure"] == "unparseable"


def test_chat_template_kwargs_only_when_configured():
    sent = {}
    for setting in (None, True, False):
        with FakeOpenAI() as server:
            (reply,) = ask(conf_for(server.base_url, disable_thinking=setting))
        assert reply.value == []
        sent[setting] = server.received[0].json.get("chat_template_kwargs", "absent")
    assert sent == {None: "absent", True: {"enable_thinking": False}, False: {"enable_thinking": True}}


def test_length_is_asked_again_with_four_times_the_budget_then_fails():
    def script(req):  # cut off unless the budget is large enough for the whole list
        if req.json["max_tokens"] < 400:
            return Reply(text='["chair", "lamp", "ta', finish_reason="length", usage={"completion_tokens": 100})
        return Reply(text='["chair", "lamp", "table"]', usage={"prompt_tokens": 50, "completion_tokens": 9})

    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url), listing_query(max_tokens=100))
    assert [r.json["max_tokens"] for r in server.received] == [100, 400]
    assert reply.value == ["chair", "lamp", "table"] and reply.failure is None and reply.attempts == 2
    assert reply.usage == {"prompt_tokens": 50, "completion_tokens": 109}  # both answers were paid for
    with FakeOpenAI(script) as server:  # cut off twice: a failure, not the salvaged ["chair", "lamp"]
        (reply,) = ask(conf_for(server.base_url, length_retry_max_tokens=300), listing_query(max_tokens=100))
    assert [r.json["max_tokens"] for r in server.received] == [100, 300]  # 4x, capped
    assert reply.value is None and reply.failure == "length" and reply.finish_reason == "length"
    assert reply.parse_error == (
        "the answer was cut off at max_tokens=300 (finish_reason 'length') (before: the answer was cut off at "
        "max_tokens=100 (finish_reason 'length'); asked again with max_tokens=300)"
    )
    with FakeOpenAI(script) as server:  # already at the cap: no larger budget to ask with
        (reply,) = ask(conf_for(server.base_url, length_retry_max_tokens=300), listing_query(max_tokens=300))
    assert len(server.received) == 1 and reply.failure == "length"


def test_refusal_is_a_failed_reply_with_its_text():
    with FakeOpenAI(lambda req: Reply(refusal="I can't help with identifying these objects.")) as server:
        (reply,) = ask(conf_for(server.base_url), listing_query())
    assert len(server.received) == 1 and server.received[0].json["max_tokens"] == 1024
    assert reply.value is None and reply.failure == "refusal"
    assert reply.refusal == "I can't help with identifying these objects."
    assert reply.parse_error == "the model refused: I can't help with identifying these objects."
    assert reply.record()["refusal"] == reply.refusal
    with FakeOpenAI(lambda req: Reply(text='["sofa"]', refusal="No.")) as server:  # a refusal wins over content
        (reply,) = ask(conf_for(server.base_url), listing_query())
    assert reply.failure == "refusal" and reply.value is None


@pytest.mark.parametrize("field", ["reasoning_content", "reasoning"])
def test_reasoning_only_is_asked_again_with_thinking_off(field):
    def script(req):
        if req.json.get("chat_template_kwargs") == {"enable_thinking": False}:
            return '{"same": true}'
        return Reply(
            reasoning="The left crop shows a red chair, the right one " * 5,
            reasoning_field=field,
            finish_reason="length",
        )

    schema = {"type": "object", "required": ["same"]}
    with FakeOpenAI(script) as server:
        (reply,) = ask(conf_for(server.base_url), listing_query(schema=schema, max_tokens=32))
    assert [r.json.get("chat_template_kwargs") for r in server.received] == [None, {"enable_thinking": False}]
    assert [r.json["max_tokens"] for r in server.received] == [32, 32]  # the budget goes to the answer now
    assert reply.value == {"same": True} and reply.failure is None and reply.attempts == 2
    with FakeOpenAI(lambda req: Reply(reasoning="hmm", reasoning_field=field)) as server:  # thinks anyway
        (reply,) = ask(conf_for(server.base_url), listing_query(schema=schema))
    assert len(server.received) == 2 and reply.value is None and reply.failure == "reasoning_only"
    assert reply.parse_error.startswith("the answer is all reasoning (3 characters) and no content")
    assert reply.parse_error.endswith("asked again with thinking off)")


def test_reasoning_in_think_tags_and_configured_thinking_off():
    with FakeOpenAI(lambda req: "<think>first the room type: a kitchen, then") as server:
        (reply,) = ask(conf_for(server.base_url), listing_query())
    assert reply.failure == "reasoning_only" and len(server.received) == 2
    assert server.received[1].json["chat_template_kwargs"] == {"enable_thinking": False}
    with FakeOpenAI(lambda req: Reply(reasoning="hmm")) as server:  # thinking was off already: no re-ask
        (reply,) = ask(conf_for(server.base_url, disable_thinking=True), listing_query())
    assert reply.failure == "reasoning_only" and len(server.received) == 1


def test_reply_failures_are_named():
    assert VLMReply("", None, "m", 0.0).failure == "unparseable" and VLMReply("", [], "m", 0.0).failure is None
    with pytest.raises(ValueError, match="unknown failure 'timeout'"):
        VLMReply("", None, "m", 0.0, failure="timeout")
    with pytest.raises(ValueError, match=r"a failed reply \(refusal\) carries no value"):
        VLMReply("", ["x"], "m", 0.0, failure="refusal")
    assert VLMError("down").failure == "transport" and set(FAILURES) == {
        "length",
        "refusal",
        "reasoning_only",
        "unparseable",
        "transport",
    }


def test_client_survives_a_second_event_loop():
    with FakeOpenAI() as server:
        vlm = OpenAICompatibleVLM(conf_for(server.base_url))
        assert asyncio.run(vlm.ask(listing_query())).value == []
        assert asyncio.run(vlm.ask(listing_query())).value == []
        asyncio.run(vlm.close())
    assert len(server.received) == 2


def test_fake_server_scripts_and_records():
    import httpx

    def broken(req):
        raise KeyError("oops")

    with FakeOpenAI(['["a"]', Reply(status=429, headers={"Retry-After": "2"}), '["b"]']) as server:
        url = server.base_url + "/chat/completions"
        texts = [httpx.post(url, json={"model": "m", "n": i}, headers={"X-Test": str(i)}) for i in range(4)]
        assert [r.status_code for r in texts] == [200, 429, 200, 200]
        assert [r.json()["choices"][0]["message"]["content"] for r in texts if r.status_code == 200] == [
            '["a"]',
            '["b"]',
            '["b"]',
        ]
        assert texts[1].headers["retry-after"] == "2" and texts[0].json()["model"] == "m"
        assert httpx.get(server.base_url + "/models").json()["data"][0]["id"] == "fake-model"
        assert httpx.post(server.base_url + "/embeddings", json={}).status_code == 404
        server.script = broken
        assert httpx.post(url, json={}).status_code == 500
    assert [r.headers["x-test"] for r in server.received[:4]] == ["0", "1", "2", "3"]
    assert [r.json["n"] for r in server.received[:4]] == [0, 1, 2, 3] and server.peak_in_flight == 1
    assert server.errors == ["request 4: KeyError: 'oops'"]
    assert len(server.requests_json()) == 5


# -- the parser -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, schema, value",
    [
        ('["chair", "table"]', LIST_SCHEMA, ["chair", "table"]),
        ('```json\n["chair", "table"]\n```', LIST_SCHEMA, ["chair", "table"]),
        ('```\n["a"]\n```\nThese are all.', LIST_SCHEMA, ["a"]),
        ('Sure! Here is the list:\n["sofa", "lamp"]\nLet me know if you need more.', LIST_SCHEMA, ["sofa", "lamp"]),
        ("['glasses', \"couch\"]", LIST_SCHEMA, ["glasses", "couch"]),
        ('<think>The room has [a bed].</think>\n["bed"]', LIST_SCHEMA, ["bed"]),
        ('reasoning without an opening tag</think>["bed"]', LIST_SCHEMA, ["bed"]),
        ('["chair", "table", "flo', LIST_SCHEMA, ["chair", "table"]),
        ('```json\n["chair", "table",\n  "lamp"', LIST_SCHEMA, ["chair", "table", "lamp"]),
        ('[{"ref": 1, "src": 5}, {"ref": 2, "src"', PAIRS_SCHEMA, [{"ref": 1, "src": 5}]),
        ('{"objects": ["mug", "kettle"]}', LIST_SCHEMA, ["mug", "kettle"]),
        ('{"answer": "yes"}', {"type": "object", "required": ["answer"]}, {"answer": "yes"}),
        ('Answer: {"same": true} because the colour matches', {"type": "object"}, {"same": True}),
        ("[]", PAIRS_SCHEMA, []),
        ('[3, "x"]', None, [3, "x"]),
    ],
)
def test_parser_accepts(text, schema, value):
    assert parse_json_answer(text, schema) == (value, None)


@pytest.mark.parametrize(
    "text, schema, error",
    [
        ("", LIST_SCHEMA, "empty answer"),
        ("I see a chair and a table.", LIST_SCHEMA, "no JSON value found in the answer ('I see a chair and a table.')"),
        ('<think>first, the room type is ["kit', LIST_SCHEMA, "the answer ends inside an unterminated <think> block"),
        ("<think>done</think>", LIST_SCHEMA, "the answer holds only a <think> block"),
        ('["chair", 3]', LIST_SCHEMA, "answer[1] is int, expected string"),
        ('{"ref": 1}', PAIRS_SCHEMA, "answer is dict, expected array"),
        ('[{"ref": 1}]', PAIRS_SCHEMA, "answer[0] lacks src"),
        ('[{"ref": true, "src": 2}]', PAIRS_SCHEMA, "answer[0].ref is bool, expected integer"),
    ],
)
def test_parser_rejects(text, schema, error):
    value, why = parse_json_answer(text, schema)
    assert value is None and why.startswith(error)


def test_strip_think_and_schema_subset():
    assert strip_think("<think>a</think>x<THINK>b</THINK>y") == ("xy", False)
    assert strip_think("keep <think>cut") == ("keep", True)
    assert schema_error("yes", {"enum": ["yes", "no"]}) is None
    assert schema_error("maybe", {"enum": ["yes", "no"]}) == "answer = 'maybe' is not one of ['yes', 'no']"
    assert schema_error(None, {"type": ["string", "null"]}) is None
