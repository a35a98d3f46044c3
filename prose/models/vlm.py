"""Vision-language model access, shared by the listing (method.md §2) and correspondence (§5) stages.

The stages build :class:`Query` objects and send them through anything that implements the
:class:`VLM` protocol:

- :class:`OpenAICompatibleVLM` — one async client for any OpenAI-compatible
  ``/v1/chat/completions`` server (vLLM, SGLang, llama.cpp server, hosted APIs), on httpx;
- the simulated VLM of the correspondence stage, which answers the *same* queries from ground
  truth (it reads :attr:`Query.context`, which is never sent to a server).

Answers are read by :func:`prose.models.vlm_parse.read_completion`. Every answer is a :class:`Reply`:
its value, or its failure (``length``, ``refusal``, ``reasoning_only``, ``unparseable``;
``transport`` is a :class:`VLMError`); :meth:`Reply.record` is what a stage writes into its
artifact (model, latency, token usage, attempts, failure — never the API key).
"""

from __future__ import annotations

import asyncio
import email.utils
import functools
import json
import logging
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC
from typing import TYPE_CHECKING, Any

from prose.config import VLMConfig
from prose.models.vlm_parse import completion_text, read_completion
from prose.models.vlm_types import Query, Reply, VLMError

if TYPE_CHECKING:
    import httpx

log = logging.getLogger("prose.models.vlm")


# ---------------------------------------------------------------------------------------------
# The OpenAI-compatible client
# ---------------------------------------------------------------------------------------------


def retry_after_s(value: str | None, now: float | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header: delta-seconds or an HTTP date; None when
    absent or unreadable. ``now``: the current Unix time (defaults to the clock)."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError, IndexError):
        return None
    if when.tzinfo is None:  # RFC 9110: HTTP dates are GMT
        when = when.replace(tzinfo=UTC)
    return max(0.0, when.timestamp() - (time.time() if now is None else now))


#: An answer cut off at its token budget is asked once more with this many times the budget
#: (at most ``vlm.length_retry_max_tokens``).
LENGTH_RETRY_FACTOR = 4

#: Most connections of one httpx pool of :class:`OpenAICompatibleVLM` (see ``OpenAICompatibleVLM._shard``).
POOL_SHARD_CONNECTIONS = 8


@functools.lru_cache(maxsize=1)
def _ssl_context():
    """One TLS context, httpx's default one (certifi's CA bundle, or SSL_CERT_FILE / SSL_CERT_DIR),
    shared by every client of this process."""
    import httpx

    return httpx.create_ssl_context()


@dataclass
class _Outcome:
    """One HTTP attempt: ``payload`` on success, else why it failed and what to do about it."""

    payload: dict | None = None
    error: str = ""
    retryable: bool = False
    retry_after: float | None = None
    fallback: bool = False
    latency_s: float = 0.0


class OpenAICompatibleVLM:
    """Async client of an OpenAI-compatible ``/chat/completions`` endpoint (:class:`VLM`).

    ``conf``: the ``vlm`` config section. ``client``: an ``httpx.AsyncClient`` to use (default:
    one owned by this object, created in the running event loop, closed by :meth:`close`).
    ``sleep`` / ``rng``: the backoff clock and jitter source (tests replace them).

    Requests carry the system message and the user content parts (text, then each image as a
    base64 JPEG data URL, long side capped at ``conf.image_long_side``). At most
    ``conf.max_concurrency`` requests are in flight, spread over small connection pools that
    keep their connections alive between rounds (:meth:`_shard`). Connect errors, timeouts, broken or
    unreadable bodies, 429 and 5xx are retried up to ``conf.max_retries`` times with exponential
    backoff and full jitter (a server's ``Retry-After`` replaces the backoff); other 4xx fail at
    once. ``structured_output='auto'`` sends ``response_format`` until the server rejects it with
    a 400 that names it, then uses the plain-text path for the rest of this client's life.
    The API key comes from ``os.environ[conf.api_key_env]`` and appears in no message or record.
    ``chat_template_kwargs`` is sent only as ``conf.disable_thinking`` asks (:meth:`template_kwargs`).
    An answer that arrives is judged by :func:`~prose.models.vlm_parse.read_completion`; one cut
    off at its token budget is asked once more with :data:`LENGTH_RETRY_FACTOR` times the budget,
    one that is all reasoning once more with thinking off (:meth:`ask`).
    A reply's ``latency_s`` is the duration of its successful attempt; ``attempts`` counts every
    HTTP attempt (retries, the structured-output fallback and those re-asks included).
    """

    def __init__(
        self,
        conf: VLMConfig,
        *,
        client: httpx.AsyncClient | None = None,
        sleep: Callable[[float], Any] = asyncio.sleep,
        rng: random.Random | None = None,
    ) -> None:
        self.conf = conf
        self.name = conf.model
        self.url = conf.base_url.rstrip("/") + "/chat/completions"
        self.structured = conf.structured_output != "off"
        self._api_key = os.environ.get(conf.api_key_env) or None
        self._client = client
        self._owns_client = client is None
        self._clients: list[httpx.AsyncClient] = []  # the pool shards (see _shard)
        self._load: list[int] = []  # requests in flight per shard
        self._sleep = sleep
        self._rng = rng or random.Random()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._semaphore: asyncio.Semaphore | None = None

    def __repr__(self) -> str:
        return f"OpenAICompatibleVLM(url={self.url!r}, model={self.conf.model!r})"

    async def __aenter__(self) -> OpenAICompatibleVLM:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the HTTP client this object created (a client passed in stays open)."""
        if self._owns_client and self._clients:
            clients, self._clients, self._client = self._clients, [], None
            if self._loop is asyncio.get_running_loop():
                for client in clients:
                    await client.aclose()
            # else: their connections belonged to an event loop that has ended with them
        self._loop = None

    def _bind_loop(self) -> None:
        # asyncio primitives and httpx connections belong to one event loop; a client used from
        # a new loop (a second asyncio.run) gets fresh ones instead of failing deep inside httpx.
        loop = asyncio.get_running_loop()
        if loop is self._loop:
            return
        self._loop = loop
        self._semaphore = asyncio.Semaphore(self.conf.max_concurrency)
        self._clients = [] if self._owns_client or self._client is None else [self._client]
        self._load = [0] * len(self._clients)

    def _shard(self) -> int:
        """Index of the client (pool shard) the next request goes to, creating one when needed.

        httpcore's pool scans every open connection for every queued request each time a
        request starts or ends, so one pool of n connections costs O(n^2) per request: about
        0.3 s per round of 48 requests on a 2-core machine. Small pools (shards) keep that flat:
        a request goes to the least loaded shard, and a new shard opens when every shard has
        ``per`` requests in flight (the semaphore bounds the total by ``max_concurrency``)."""
        import httpx

        cap = self.conf.max_concurrency
        shards = -(-cap // POOL_SHARD_CONNECTIONS)
        per = -(-cap // shards)
        best = min(range(len(self._load)), key=self._load.__getitem__, default=None)
        if best is not None and (self._load[best] < per or not self._owns_client):
            return best
        # The CA store costs ~40 ms to load: built once per process, and only for https (an
        # http:// base URL never opens a TLS connection; redirects are not followed).
        verify = _ssl_context() if self.url.startswith("https:") else False
        self._clients.append(
            httpx.AsyncClient(
                timeout=httpx.Timeout(self.conf.timeout_s, connect=self.conf.connect_timeout_s),
                limits=httpx.Limits(max_connections=per),
                verify=verify,
            )
        )
        self._client = self._clients[0]
        self._load.append(0)
        return len(self._clients) - 1

    def template_kwargs(self, thinking_off: bool = False) -> dict | None:
        """The ``chat_template_kwargs`` of a request: none unless ``conf.disable_thinking`` is set
        (hosted APIs answer 400 to the field), or ``thinking_off`` (the re-ask of an answer that
        was all reasoning)."""
        if thinking_off or self.conf.disable_thinking:
            return {"enable_thinking": False}
        if self.conf.disable_thinking is False:
            return {"enable_thinking": True}
        return None

    def request_body(self, query: Query, max_tokens: int | None = None, thinking_off: bool = False) -> dict:
        """The JSON body of ``query`` (images capped, structured output as currently enabled);
        ``max_tokens`` replaces the query's budget, ``thinking_off`` asks for no thinking."""
        conf = self.conf
        if len(query.images) > conf.max_images_per_request:
            raise ValueError(
                f"query {query.kind!r} has {len(query.images)} images; the server takes at most "
                f"vlm.max_images_per_request={conf.max_images_per_request} (batch them)"
            )
        content: list[dict] = [{"type": "text", "text": query.prompt}]
        for image in query.images:
            url = image.capped(conf.image_long_side, conf.jpeg_quality).data_url()
            content.append({"type": "image_url", "image_url": {"url": url}})
        messages: list[dict[str, Any]] = [{"role": "system", "content": query.system}] if query.system else []
        messages.append({"role": "user", "content": content})
        body: dict[str, Any] = {
            "model": conf.model,
            "messages": messages,
            "temperature": conf.temperature,
            "max_tokens": max_tokens or query.max_tokens,
        }
        kwargs = self.template_kwargs(thinking_off)
        if kwargs:
            body["chat_template_kwargs"] = kwargs
        if self.structured and query.schema is not None:
            body["response_format"] = {
                "type": "json_schema",
                "json_schema": {"name": f"prose_{query.kind}", "schema": query.schema},
            }
        return body

    def encoded_body(self, query: Query, max_tokens: int | None = None, thinking_off: bool = False) -> bytes:
        """The request body of ``query`` as sent: :meth:`request_body` as UTF-8 JSON, encoded once
        per client setting and kept on the query. A stage may call it before a round (the
        correspondence stage does, while rendering) so that the round only sends."""
        key = (self.conf, self.structured, max_tokens or query.max_tokens, thinking_off)
        raw = query._encoded.get(key)
        if raw is None:
            body = self.request_body(query, max_tokens, thinking_off)
            raw = json.dumps(body, ensure_ascii=False, separators=(",", ":")).encode()
            query._encoded[key] = raw
        return raw

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        if self._api_key:
            headers["Authorization"] = f"Bearer {self._api_key}"
        return headers

    def _redact(self, text: str) -> str:
        return text.replace(self._api_key, "***") if self._api_key else text

    async def ask(self, query: Query) -> Reply:
        """Send ``query``; its :class:`Reply` (VLMError when no attempt gets an HTTP answer).

        An answer cut off at the token budget (``length``) is asked once more with
        :data:`LENGTH_RETRY_FACTOR` times the budget, at most ``conf.length_retry_max_tokens``; an
        answer that is all reasoning (``reasoning_only``) once more with ``enable_thinking: false``,
        whatever ``conf.disable_thinking`` says. When that does not help, the reply carries the
        failure, with what was tried in its ``parse_error``."""
        self._bind_loop()
        budget, thinking_off, attempts = query.max_tokens, False, 0
        longer = min(query.max_tokens * LENGTH_RETRY_FACTOR, self.conf.length_retry_max_tokens)
        tried: list[str] = []
        spent: dict[str, int] = {}  # token usage of every answer, re-asks included
        while True:
            outcome, attempts = await self._send(query, budget, thinking_off, attempts)
            reply = self._reply(query, outcome, attempts, budget)
            for k, n in reply.usage.items():
                spent[k] = spent.get(k, 0) + n
            # (with thinking off already, the same request would get the same answer)
            if reply.failure == "reasoning_only" and not thinking_off and self.conf.disable_thinking is not True:
                thinking_off, again = True, "with thinking off"
            elif reply.failure == "length" and budget < longer:
                budget, again = longer, f"with max_tokens={longer}"
            else:
                if reply.failure is not None and tried:
                    reply.parse_error = f"{reply.parse_error} (before: {'; '.join(tried)})"
                reply.usage = spent
                return reply
            tried.append(f"{reply.parse_error}; asked again {again}")
            log.warning("VLM %s: %s", self.url, tried[-1])

    async def _send(self, query: Query, budget: int, thinking_off: bool, attempts: int) -> tuple[_Outcome, int]:
        """HTTP attempts until one gets a chat-completion body: (its outcome, attempts so far,
        ``attempts`` before included); VLMError when the retries run out or the error is final."""
        retries = 0
        while True:
            attempts += 1
            with_format = self.structured and query.schema is not None
            body = self.encoded_body(query, budget, thinking_off)
            outcome = await self._attempt(body, with_format, query)
            if outcome.payload is not None:
                return outcome, attempts
            if outcome.fallback:
                self.structured = False
                log.warning("%s rejected response_format; using the plain-text path from now on", self.url)
                continue
            if not outcome.retryable or retries >= self.conf.max_retries:
                raise VLMError(
                    f"VLM request to {self.url} (model {self.conf.model}) failed after {attempts} "
                    f"attempt(s): {outcome.error}"
                )
            delay = self.backoff_s(retries, outcome.retry_after)
            retries += 1
            log.warning("VLM %s attempt %d failed (%s); retrying in %.2f s", self.url, attempts, outcome.error, delay)
            await self._sleep(delay)

    def backoff_s(self, retry: int, retry_after: float | None = None) -> float:
        """Wait before retry number ``retry`` (0-based): the server's Retry-After when given, else
        full jitter, uniform in [0, backoff_s * 2**retry]; both capped at ``backoff_max_s``."""
        if retry_after is not None:
            return min(retry_after, self.conf.backoff_max_s)
        return self._rng.uniform(0.0, min(self.conf.backoff_max_s, self.conf.backoff_s * 2.0**retry))

    async def _attempt(self, body: bytes, with_format: bool, query: Query | None = None) -> _Outcome:
        """One HTTP attempt with the encoded ``body``; ``with_format``: it carries response_format;
        ``query.sent()`` is called once the body is written (httpcore's trace extension)."""
        import httpx

        async def tracer(event: str, info: dict) -> None:
            if event == "http11.send_request_body.complete" and query is not None:
                query.sent()

        # traced only when someone waits for the send: httpcore calls the hook on every event
        extensions = {"trace": tracer} if query is not None and query.on_sent is not None else {}

        if self._semaphore is None:
            raise RuntimeError("an HTTP attempt before _bind_loop: no request semaphore for this event loop")
        async with self._semaphore:
            shard = self._shard()
            self._load[shard] += 1
            start = time.monotonic()
            try:
                async with asyncio.timeout(self.conf.timeout_s):
                    resp = await self._clients[shard].post(
                        self.url, content=body, headers=self._headers(), extensions=extensions
                    )
            except TimeoutError:
                return _Outcome(error=f"no answer within vlm.timeout_s={self.conf.timeout_s} s", retryable=True)
            except httpx.TimeoutException as exc:
                return _Outcome(
                    error=f"{type(exc).__name__} (connect_timeout_s={self.conf.connect_timeout_s})", retryable=True
                )
            except httpx.TransportError as exc:
                return _Outcome(error=self._redact(f"{type(exc).__name__}: {exc}"), retryable=True)
            finally:
                self._load[shard] -= 1
            latency = time.monotonic() - start
        return self._judge(resp, with_format, latency)

    def _judge(self, resp: httpx.Response, with_format: bool, latency: float) -> _Outcome:
        status = resp.status_code
        snippet = self._redact(resp.text[:300].strip())
        if status == 200:
            try:
                payload = resp.json()
                completion_text(payload)
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                return _Outcome(
                    error=f"unreadable response body ({type(exc).__name__}): {snippet[:120]!r}", retryable=True
                )
            return _Outcome(payload=payload, latency_s=latency)
        error = f"HTTP {status}: {snippet}"
        if status == 429 or status >= 500:
            return _Outcome(error=error, retryable=True, retry_after=retry_after_s(resp.headers.get("retry-after")))
        if (
            status == 400
            and with_format
            and self.conf.structured_output == "auto"
            and ("response_format" in resp.text or "json_schema" in resp.text)
        ):
            return _Outcome(error=error, fallback=True)
        return _Outcome(error=error)

    def _reply(self, query: Query, outcome: _Outcome, attempts: int, budget: int) -> Reply:
        """The :class:`Reply` of a chat-completion body asked with ``budget`` tokens."""
        payload = outcome.payload or {}
        read = read_completion(payload, query.schema, budget)
        usage = payload.get("usage") or {}
        usage = {
            k: int(usage[k]) for k in ("prompt_tokens", "completion_tokens") if isinstance(usage.get(k), (int, float))
        }
        return Reply(
            text=read.text,
            value=read.value,
            model=str(payload.get("model") or self.conf.model),
            latency_s=outcome.latency_s,
            attempts=attempts,
            usage=usage,
            parse_error=read.why,
            finish_reason=read.finish_reason,
            failure=read.failure,
            refusal=read.refusal,
        )


def make_vlm(conf: VLMConfig) -> OpenAICompatibleVLM:
    """The VLM client the ``vlm`` config section describes (close it, or use ``async with``)."""
    return OpenAICompatibleVLM(conf)
