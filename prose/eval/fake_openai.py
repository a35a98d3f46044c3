"""A scriptable fake OpenAI-compatible server (tests, benchmarks, the deploy test's VLM container).

It listens on ``127.0.0.1`` at a free port, in a background thread (``http.server``, one thread
per connection, so concurrent requests really are concurrent; a listen backlog of 1024, so a
burst of connections is not dropped and retried by the kernel a second later), and answers
``POST /v1/chat/completions`` with whatever a Python callable decides for each request::

    from prose.eval.fake_openai import FakeOpenAI, Reply

    def script(req):                       # req: a Received (headers, json, index, ...)
        if req.index == 0:
            return Reply(status=503, headers={"Retry-After": "0"})
        return '["chair", "table"]'        # a str is the assistant message text

    with FakeOpenAI(script) as server:     # server.base_url == "http://127.0.0.1:PORT/v1"
        ...                                # point the client at server.base_url
    server.received                        # every request, in arrival order
    server.peak_in_flight                  # most requests being handled at the same time

A script returns one of:

- a ``str``: HTTP 200 with a chat-completion body whose message content is that text;
- a ``dict``: HTTP 200 with that JSON body, verbatim;
- a :class:`Reply`: full control (status, text or JSON or raw bytes, headers, delay before the
  answer, a body cut short on the wire), and the shapes real servers answer with: a
  ``finish_reason`` such as ``"length"``, a ``refusal``, ``reasoning`` text beside a null content
  (as ``reasoning_content``, vLLM / SGLang, or ``reasoning``: ``reasoning_field``).

``script`` may also be a list: the i-th request gets the i-th entry (the last entry repeats).
A script that raises answers HTTP 500 with the exception text (and the test sees it in
``server.errors``). ``GET /v1/models`` lists :attr:`FakeOpenAI.model`; any other path is 404.

As a pytest fixture (the script can be replaced at any time; it is read per request)::

    @pytest.fixture
    def server():
        with FakeOpenAI() as s:
            yield s

    def test_x(server):
        server.script = lambda req: '["lamp"]'

As a process (the deploy test's stand-in for vLLM, ``docker/`` and ``compose.yaml``), every
request answered with the same text, or (``--plausible``) by :func:`plausible_answer`, which
answers each of the pipeline's questions in the shape it asks for::

    python -m prose.eval.fake_openai --host 0.0.0.0 --port 8000 --answer '["chair", "table"]'
    python -m prose.eval.fake_openai --host 0.0.0.0 --port 8000 --plausible

Helpers: :func:`message_text` and :func:`message_images` read back what a client sent;
:func:`free_port` gives a port with nothing listening (for connect-error tests).
"""

from __future__ import annotations

import argparse
import base64
import json
import re
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any


@dataclass
class Reply:
    """What the fake server answers to one request.

    ``status``: HTTP status. Body, first that is set: ``raw`` (bytes sent verbatim, e.g. a
    malformed body), ``json`` (any JSON-able value, sent verbatim), ``text`` (wrapped into a
    chat-completion body with ``usage`` and ``finish_reason``); with none set, a 200 answers an
    empty message and an error status answers an OpenAI-style error object naming ``error``.
    ``refusal``: the message's refusal text (content null unless ``text`` is set);
    ``reasoning``: reasoning text under ``reasoning_field`` (content null unless ``text`` is set).
    ``headers``: extra response headers (e.g. ``{"Retry-After": "1"}``). ``delay_s``: answer this
    long after the request arrived (its headers were read), so reading the body and running the
    script count within it (ends early when the server stops). ``truncate``: announce the full
    Content-Length but send only the first half of the body, then close the connection.
    """

    status: int = 200
    text: str | None = None
    json: Any = None
    raw: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    truncate: bool = False
    error: str = "fake error"
    usage: dict | None = None
    finish_reason: str = "stop"
    refusal: str | None = None
    reasoning: str | None = None
    reasoning_field: str = "reasoning_content"

    def message(self) -> dict:
        """The assistant message of a 200 answer built from ``text`` / ``refusal`` / ``reasoning``."""
        spoken = self.refusal is not None or self.reasoning is not None
        content = self.text if self.text is not None else (None if spoken else "")
        message: dict = {"role": "assistant", "content": content}
        if self.refusal is not None:
            message["refusal"] = self.refusal
        if self.reasoning is not None:
            message[self.reasoning_field] = self.reasoning
        return message


@dataclass
class Received:
    """One request as the server received it. ``index``: 0-based arrival order; ``headers``:
    lower-cased names; ``json``: the parsed body (``None`` when it was not JSON); ``t``: arrival
    time (``time.monotonic()``); ``port``: the client's port (one per connection, so requests
    with the same port came over the same kept-alive connection)."""

    index: int
    method: str
    path: str
    headers: dict[str, str]
    body: bytes
    json: Any
    t: float
    port: int = 0


Script = Callable[[Received], str | dict | Reply] | list


def completion(
    text: str | dict, model: str = "fake-model", usage: dict | None = None, finish_reason: str = "stop"
) -> dict:
    """A chat-completion response body whose single choice has ``text`` as message content (or,
    a dict: that assistant message)."""
    message = text if isinstance(text, dict) else {"role": "assistant", "content": text}
    said = "".join(str(message.get(k) or "") for k in ("content", "refusal", "reasoning_content", "reasoning"))
    usage = usage if usage is not None else {"prompt_tokens": 11, "completion_tokens": max(1, len(said) // 4)}
    usage = {**usage, "total_tokens": usage.get("prompt_tokens", 0) + usage.get("completion_tokens", 0)}
    return {
        "id": "chatcmpl-fake",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "choices": [{"index": 0, "message": message, "finish_reason": finish_reason}],
        "usage": usage,
    }


def message_text(request_json: dict, role: str = "user") -> str:
    """All text of the messages with ``role`` in a chat-completion request, joined by newlines."""
    parts = []
    for msg in request_json.get("messages", []):
        if msg.get("role") != role:
            continue
        content = msg.get("content")
        if isinstance(content, str):
            parts.append(content)
        else:
            parts.extend(p["text"] for p in content or [] if p.get("type") == "text")
    return "\n".join(parts)


def message_images(request_json: dict) -> list[tuple[str, bytes]]:
    """Every ``image_url`` data URL of a request, in order, as (media type, decoded bytes)."""
    out = []
    for msg in request_json.get("messages", []):
        content = msg.get("content")
        for p in content if isinstance(content, list) else []:
            if p.get("type") != "image_url":
                continue
            url = p["image_url"]["url"]
            head, _, data = url.partition(",")
            if not head.startswith("data:") or not head.endswith(";base64"):
                raise ValueError(f"not a base64 data URL: {url[:40]!r}")
            out.append((head[5:-7], base64.b64decode(data, validate=True)))
    return out


def free_port() -> int:
    """A loopback TCP port that nothing listens on (bound once, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server(ThreadingHTTPServer):
    # socketserver's default listen backlog is 5: a burst of concurrent connects (one per
    # request of a round) would overflow it and the kernel would retry the dropped SYNs a second
    # later. The kernel caps the value at net.core.somaxconn.
    request_queue_size = 1024
    daemon_threads = True


class FakeOpenAI:
    """The server. ``script``: see the module docstring (default: every request gets ``"[]"``).
    Start and stop with ``with FakeOpenAI(...) as server`` (or :meth:`start` / :meth:`stop`)."""

    model = "fake-model"

    def __init__(self, script: Script | None = None, host: str = "127.0.0.1", port: int = 0) -> None:
        self.host, self.requested_port = host, port
        self.script: Script = script if script is not None else (lambda req: "[]")
        self.received: list[Received] = []
        self.errors: list[str] = []
        self.in_flight = 0
        self.peak_in_flight = 0
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def port(self) -> int:
        if self._httpd is None:
            raise RuntimeError("FakeOpenAI is not started")
        return self._httpd.server_address[1]

    @property
    def base_url(self) -> str:
        """``http://127.0.0.1:PORT/v1`` (what a client's base URL is set to)."""
        return f"http://{'127.0.0.1' if self.host == '0.0.0.0' else self.host}:{self.port}/v1"

    def start(self) -> FakeOpenAI:
        handler = type("Handler", (_Handler,), {"fake": self})
        self._httpd = _Server((self.host, self.requested_port), handler)
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.05},
            name=f"fake-openai-{self.port}",
            daemon=True,
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stopping.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> FakeOpenAI:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- per request -------------------------------------------------------------------------
    def requests_json(self) -> list[Any]:
        """The JSON bodies of every received chat-completion request, in arrival order."""
        with self._lock:
            return [r.json for r in self.received if r.path.endswith("/chat/completions")]

    def _record(self, handler: BaseHTTPRequestHandler, body: bytes) -> Received:
        try:
            parsed = json.loads(body) if body else None
        except ValueError:
            parsed = None
        with self._lock:
            req = Received(
                len(self.received),
                handler.command,
                handler.path,
                {k.lower(): v for k, v in handler.headers.items()},
                body,
                parsed,
                time.monotonic(),
                handler.client_address[1],
            )
            self.received.append(req)
            self.in_flight += 1
            self.peak_in_flight = max(self.peak_in_flight, self.in_flight)
        return req

    def _answer(self, req: Received) -> Reply:
        script = self.script
        try:
            if isinstance(script, list):
                out = script[min(req.index, len(script) - 1)]
            else:
                out = script(req)
        except Exception as exc:  # noqa: BLE001 — a broken script must show up as a failed request
            self.errors.append(f"request {req.index}: {type(exc).__name__}: {exc}")
            return Reply(status=500, error=f"script raised {type(exc).__name__}: {exc}")
        if isinstance(out, str):
            return Reply(text=out)
        if isinstance(out, dict):
            return Reply(json=out)
        if isinstance(out, Reply):
            return out
        self.errors.append(f"request {req.index}: script returned {type(out).__name__}")
        return Reply(status=500, error=f"script returned {type(out).__name__}")

    def _body(self, reply: Reply, req: Received) -> bytes:
        if reply.raw is not None:
            return reply.raw
        if reply.json is not None:
            return json.dumps(reply.json).encode()
        if reply.text is not None or reply.status < 400:
            model = (req.json or {}).get("model", self.model) if isinstance(req.json, dict) else self.model
            return json.dumps(completion(reply.message(), model, reply.usage, reply.finish_reason)).encode()
        return json.dumps({"error": {"message": reply.error, "type": "fake_error", "code": reply.status}}).encode()


class _Handler(BaseHTTPRequestHandler):
    fake: FakeOpenAI
    protocol_version = "HTTP/1.1"
    # TCP_NODELAY, as real servers (uvicorn, vLLM) set it: http.server writes the headers and
    # the body in separate sends, and with Nagle on, the body waits for the client's delayed
    # ACK of the headers (40 ms on Linux), a per-request cost no real deployment pays.
    disable_nagle_algorithm = True

    def log_message(self, format, *args) -> None:  # keep the test output clean
        pass

    def do_GET(self) -> None:
        if self.path.rstrip("/").endswith("/v1/models"):
            self._send(
                200, json.dumps({"object": "list", "data": [{"id": self.fake.model, "object": "model"}]}).encode(), {}
            )
        else:
            self._send(404, b'{"error": {"message": "not found"}}', {})

    def do_POST(self) -> None:
        arrived = time.monotonic()
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length) if length else b""
        if not self.path.rstrip("/").endswith("/v1/chat/completions"):
            self._send(404, b'{"error": {"message": "not found"}}', {})
            return
        fake = self.fake
        req = fake._record(self, body)
        try:
            reply = fake._answer(req)
            body = fake._body(reply, req)
            wait = arrived + reply.delay_s - time.monotonic()
            if reply.delay_s > 0 and wait > 0:
                fake._stopping.wait(wait)
            self._send(reply.status, body, reply.headers, reply.truncate)
        finally:
            with fake._lock:
                fake.in_flight -= 1

    def _send(self, status: int, body: bytes, headers: dict[str, str], truncate: bool = False) -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            for k, v in headers.items():
                self.send_header(k, v)
            if truncate:
                self.send_header("Connection", "close")
                self.close_connection = True
            self.end_headers()
            self.wfile.write(body[: len(body) // 2] if truncate else body)
            self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError):
            # The client gave up (its timeout): nothing to answer to.
            self.close_connection = True


#: What the process answers by default: an object list, the shape the listing stage asks for.
DEFAULT_ANSWER = '["sofa", "chair", "table", "lamp", "shelf"]'
#: The names :func:`plausible_answer` lists.
PLAUSIBLE_OBJECTS = '["chair", "table", "sofa"]'


def plausible_answer(req: Received) -> str:
    """A VLM that answers each question of the pipeline in its shape: an object list for a listing
    request, the first listed reference and source objects as the pair of a bin question, and
    "the same object" to both verification questions (``same?`` yes, ``different?`` no)."""
    text = message_text(req.json) if isinstance(req.json, dict) else ""
    if "JSON list of strings" in text:
        return PLAUSIBLE_OBJECTS
    if "Reference objects:" in text:
        ref = re.search(r"Reference objects: (\d+)", text)
        src = re.search(r"Source objects: (\d+)", text)
        return json.dumps([{"ref": int(ref.group(1)), "src": int(src.group(1))}] if ref and src else [])
    if '{"same": true}' in text:
        return '{"same": true}'
    return '{"different": false}'


def main(argv: list[str] | None = None) -> None:
    """Serve until SIGTERM / SIGINT, answering every chat completion with ``--answer`` (or, with
    ``--plausible``, by :func:`plausible_answer`)."""
    parser = argparse.ArgumentParser(prog="python -m prose.eval.fake_openai", description=main.__doc__)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    answers = parser.add_mutually_exclusive_group()
    answers.add_argument("--answer", default=DEFAULT_ANSWER, help="the assistant message text of every reply")
    answers.add_argument(
        "--plausible",
        action="store_true",
        help="answer each pipeline question in its shape (listing, bin pairs, verification): plausible_answer",
    )
    args = parser.parse_args(argv)
    script: Script = plausible_answer if args.plausible else (lambda req: args.answer)
    server = FakeOpenAI(script, host=args.host, port=args.port).start()
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(f"fake OpenAI-compatible server on {args.host}:{server.port} (model {server.model!r})", flush=True)
    stop.wait()
    server.stop()


if __name__ == "__main__":
    main()
