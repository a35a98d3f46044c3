"""What a VLM is asked and answers: images, queries, replies, the VLM protocol and its error."""

from __future__ import annotations

import base64
import io
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

#: Query kinds; the simulated VLM dispatches on these.
QUERY_KINDS = ("listing", "bin", "cross_bin", "verify_same", "verify_different")

#: Why a query got no answer (:attr:`Reply.failure`, :attr:`VLMError.failure`):
#: ``length`` the answer was cut off at the token budget (also after one retry with a larger one);
#: ``refusal`` the model refused (the OpenAI ``message.refusal`` field);
#: ``reasoning_only`` the model spent its answer thinking (reasoning, no content; also when asked
#: again with thinking off); ``unparseable`` the text holds no value of the requested schema;
#: ``transport`` no usable HTTP answer after the client's retries (a :class:`VLMError`).
FAILURES = ("length", "refusal", "reasoning_only", "unparseable", "transport")


class VLMError(RuntimeError):
    """A VLM request that failed for good (after the retries); the message names the server,
    the model and the last error. Its :data:`FAILURES` reason is ``transport``."""

    failure = "transport"


@dataclass(frozen=True)
class Image:
    """One JPEG image attached to a query. ``data``: the JPEG bytes; ``width``/``height`` in pixels."""

    data: bytes
    width: int
    height: int
    _url: str | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_array(cls, rgb: np.ndarray, long_side: int | None = None, quality: int = 90) -> Image:
        """Encode an (H, W, 3) uint8 RGB array as JPEG, shrunk so its long side is at most ``long_side``."""
        from PIL import Image as PILImage

        arr = np.asarray(rgb)
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise ValueError(f"Image.from_array wants (H, W, 3) uint8, got {arr.shape} {arr.dtype}")
        img = PILImage.fromarray(arr)
        if long_side is not None and max(img.size) > long_side:
            scale = long_side / max(img.size)
            img = img.resize(
                (max(1, round(img.width * scale)), max(1, round(img.height * scale))), PILImage.Resampling.LANCZOS
            )
        buf = io.BytesIO()
        img.save(buf, format="JPEG", quality=quality)
        return cls(buf.getvalue(), img.width, img.height)

    def capped(self, long_side: int, quality: int = 90) -> Image:
        """This image, or a re-encoded copy whose long side is at most ``long_side`` pixels."""
        if max(self.width, self.height) <= long_side:
            return self
        from PIL import Image as PILImage

        with PILImage.open(io.BytesIO(self.data)) as img:
            rgb = np.asarray(img.convert("RGB"))
        return Image.from_array(rgb, long_side=long_side, quality=quality)

    def data_url(self) -> str:
        """``data:image/jpeg;base64,...`` as the OpenAI ``image_url`` content part expects
        (encoded on the first call, then kept)."""
        url = self._url
        if url is None:
            url = "data:image/jpeg;base64," + base64.b64encode(self.data).decode("ascii")
            object.__setattr__(self, "_url", url)
        return url


@dataclass
class Query:
    """One question to the VLM.

    ``prompt``: the user text; ``images``: attached in order after the text; ``schema``: JSON
    schema of the expected answer (sent as structured output when the server supports it, and
    used to validate the parsed answer); ``kind``: one of :data:`QUERY_KINDS`; ``context``: what a
    simulated VLM needs to answer (for example ``{"markers": {"3": ["source", 12]}}``), JSON-able
    and never sent to a server; ``system``: optional system message. ``on_sent``: optional, called
    (once, with no arguments) as soon as the request is on the wire, so a caller can hold other
    work until then; a VLM without a wire calls it when it starts answering.
    """

    prompt: str
    kind: str
    images: list[Image] = field(default_factory=list)
    schema: dict | None = None
    context: dict = field(default_factory=dict)
    system: str | None = None
    max_tokens: int = 1024
    on_sent: Callable[[], None] | None = field(default=None, repr=False, compare=False)
    _encoded: dict = field(default_factory=dict, init=False, repr=False, compare=False)  # see encoded_body

    def sent(self) -> None:
        """Call ``on_sent`` (the first time only)."""
        callback, self.on_sent = self.on_sent, None
        if callback is not None:
            callback()

    def __post_init__(self) -> None:
        if self.kind not in QUERY_KINDS:
            raise ValueError(f"unknown query kind {self.kind!r}; known: {', '.join(QUERY_KINDS)}")


@dataclass
class Reply:
    """The answer to one :class:`Query`.

    ``text``: the raw completion text; ``value``: the parsed JSON answer, ``None`` when there is
    none (callers fail closed on ``None``); ``failure``: then why, one of :data:`FAILURES` (a reply
    built with ``value=None`` and no reason is ``unparseable``); ``parse_error``: the same in
    words (the parser's reason, the refusal, the token budget that cut the answer off...);
    ``refusal``: the model's refusal text, when it refused; ``usage``: ``{"prompt_tokens",
    "completion_tokens"}`` as the server reported them.
    """

    text: str
    value: Any
    model: str
    latency_s: float
    attempts: int = 1
    usage: dict = field(default_factory=dict)
    parse_error: str | None = None
    finish_reason: str | None = None
    failure: str | None = None
    refusal: str | None = None

    def __post_init__(self) -> None:
        if self.failure is None and self.value is None:
            self.failure = "unparseable"
        if self.failure is not None:
            if self.failure not in FAILURES:
                raise ValueError(f"unknown failure {self.failure!r}; known: {', '.join(FAILURES)}")
            if self.value is not None:
                raise ValueError(f"a failed reply ({self.failure}) carries no value, got {self.value!r}")

    def record(self) -> dict:
        """The JSON-able record a stage stores in its artifact."""
        return {
            "model": self.model,
            "latency_s": round(float(self.latency_s), 4),
            "attempts": int(self.attempts),
            "usage": dict(self.usage),
            "text": self.text,
            "value": self.value,
            "parse_error": self.parse_error,
            "finish_reason": self.finish_reason,
            "failure": self.failure,
            "refusal": self.refusal,
        }


@runtime_checkable
class VLM(Protocol):
    """What the listing and correspondence stages need from a VLM: ask one query, asynchronously.

    Implementations bound their own concurrency, so a stage may ``asyncio.gather`` every query
    of a round at once. ``ask`` raises :class:`VLMError` when the query fails for good at the
    transport; an answer that arrives but gives no value is a :class:`Reply` with ``value=None``
    and its ``failure``.
    """

    name: str

    async def ask(self, query: Query) -> Reply: ...
