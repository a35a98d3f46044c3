"""A Redis connection of the API's own for the poll path's one command (``HMGET``, see
:meth:`jobs.records.AsyncJobRecords.poll`): one socket, commands pipelined, replies parsed by hiredis.

Why: at 100 polls/s, a command through the ``redis.asyncio`` client costs the API more CPU than
the rest of the poll. The client takes a connection from its pool under a lock, checks it is
ready, encodes each argument in Python, reads the reply under a timeout and records connection
metrics (``cProfile`` of ``bench/poll_load.py``, docs/service.md). Here a command is one
``hiredis.pack_command`` and one socket write, and its reply resolves one future.

How it stays correct:

- Redis answers the commands of a connection in the order they came. Each caller appends a future
  to a FIFO and writes its command; :meth:`_Replies.data_received` hands each reply to the oldest
  future. There is no lock, so concurrent polls share the socket. A caller cancelled while it
  waits (its client went away) leaves its future in the FIFO: its reply is read and dropped and
  the stream stays in step.
- It connects on first use. Callers that arrive during the attempt share it. AUTH and SELECT
  come from the URL, that is from the deployment (``PROSE_REDIS_URL``); a request never chooses
  where this connects or with which credentials.
- Any failure fails every command in flight with a :class:`redis.RedisError` and drops the socket:
  refused, closed by Redis (a restart, ``CLIENT KILL``), no reply within ``reply_timeout_s``, a
  protocol error. The next command connects again. The poll path answers a RedisError by handing
  the request to the route, which reads through the pooled client (503 while Redis is down).
- Only ``redis://`` and ``unix://`` URLs. :func:`PollConnection.for_url` returns None for
  ``rediss://`` (TLS and its certificate options), and the caller keeps the pooled client.
"""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Any, cast

import hiredis
import redis
from redis.connection import SSLConnection, parse_url

#: What this connection is called in ``CLIENT LIST`` (an operator can tell it from the pool's).
CLIENT_NAME = "prose-api-poll"


def _pack(args: tuple[str | bytes, ...]) -> bytes:
    # hiredis's stub types the argument as a 1-tuple; it takes any number of arguments
    return hiredis.pack_command(args)  # type: ignore[arg-type]


class _Replies(asyncio.Protocol):
    """One socket's replies, handed in order to the futures of the commands sent on it."""

    def __init__(self) -> None:
        self.reader = hiredis.Reader()
        self.waiting: deque[asyncio.Future[Any]] = deque()
        self.transport: asyncio.WriteTransport | None = None
        self.failed: redis.RedisError | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.WriteTransport, transport)  # uvloop's transports do not subclass asyncio's

    def data_received(self, data: bytes) -> None:
        self.reader.feed(data)
        try:
            while (reply := self.reader.gets()) is not False:
                if not self.waiting:
                    raise hiredis.ProtocolError("a reply to no command")
                waiter = self.waiting.popleft()
                if not waiter.done():  # done: its caller was cancelled
                    waiter.set_result(reply)
        except hiredis.ProtocolError as e:
            self.fail(redis.ConnectionError(f"Redis poll connection: {e}"))

    def connection_lost(self, exc: Exception | None) -> None:
        self.fail(redis.ConnectionError(f"Redis closed the poll connection ({exc or 'end of stream'})"))

    def fail(self, error: redis.RedisError) -> None:
        """Drop the socket and fail every command still waiting for a reply on it."""
        if self.failed is None:
            self.failed = error
        if self.transport is not None:
            self.transport.abort()
        while self.waiting:
            waiter = self.waiting.popleft()
            if not waiter.done():
                waiter.set_exception(error)

    def send(self, command: bytes) -> asyncio.Future[Any]:
        assert self.transport is not None
        self.transport.write(command)  # first: a write that raises leaves no future behind
        waiter = asyncio.get_running_loop().create_future()
        self.waiting.append(waiter)
        return waiter

    def expire(self, waiter: asyncio.Future[Any], timeout_s: float) -> None:
        if not waiter.done():
            self.fail(redis.TimeoutError(f"Redis did not answer the poll connection within {timeout_s} s"))


class PollConnection:
    """A pipelined connection to the Redis at ``host:port`` or the unix socket ``path``, database
    ``db``; see the module docstring."""

    def __init__(
        self,
        *,
        host: str = "localhost",
        port: int = 6379,
        path: str | None = None,
        db: int = 0,
        username: str | None = None,
        password: str | None = None,
        connect_timeout_s: float = 2.0,
        reply_timeout_s: float = 10.0,
    ):
        self.host, self.port, self.path, self.db = host, port, path, db
        self.username, self.password = username, password
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self._replies: _Replies | None = None
        self._opening: asyncio.Future[_Replies] | None = None

    @classmethod
    def for_url(cls, url: str, connect_timeout_s: float = 2.0, reply_timeout_s: float = 10.0) -> PollConnection | None:
        """The connection of a ``redis://`` or ``unix://`` URL (the deployment's); None for TLS."""
        parts = parse_url(url)
        if parts.get("connection_class") is SSLConnection:
            return None
        return cls(
            host=parts.get("host", "localhost"),
            port=int(parts.get("port", 6379)),
            path=parts.get("path"),
            db=int(parts.get("db", 0)),
            username=parts.get("username"),
            password=parts.get("password"),
            connect_timeout_s=connect_timeout_s,
            reply_timeout_s=reply_timeout_s,
        )

    async def execute(self, *args: str | bytes) -> Any:
        """Send one command and return its reply (hiredis types: bytes, int, list, None)."""
        replies = self._replies
        if replies is None or replies.failed is not None:
            replies = await self._connect()
        reply = await self._round_trip(replies, _pack(args))
        if isinstance(reply, hiredis.ReplyError):
            raise redis.ResponseError(str(reply))
        return reply

    async def _round_trip(self, replies: _Replies, command: bytes) -> Any:
        waiter = replies.send(command)
        timeout_s = self.reply_timeout_s
        timer = asyncio.get_running_loop().call_later(timeout_s, replies.expire, waiter, timeout_s)
        try:
            return await waiter
        finally:
            timer.cancel()

    async def _connect(self) -> _Replies:
        if self._opening is None:
            self._opening = asyncio.ensure_future(self._open())
            self._opening.add_done_callback(self._opened)
        return await asyncio.shield(self._opening)  # one caller cancelled does not cancel the others' attempt

    def _opened(self, attempt: asyncio.Future[_Replies]) -> None:
        self._opening = None
        if not attempt.cancelled() and attempt.exception() is None:
            self._replies = attempt.result()

    async def _open(self) -> _Replies:
        loop = asyncio.get_running_loop()
        where = self.path or f"{self.host}:{self.port}"
        try:
            async with asyncio.timeout(self.connect_timeout_s):
                if self.path:
                    _, replies = await loop.create_unix_connection(_Replies, self.path)
                else:
                    _, replies = await loop.create_connection(_Replies, self.host, self.port)
                try:
                    for command in self._handshake():
                        reply = await self._round_trip(replies, _pack(command))
                        if isinstance(reply, hiredis.ReplyError):
                            raise redis.ConnectionError(f"Redis at {where} refused {command[0]}: {reply}")
                except BaseException:
                    replies.fail(redis.ConnectionError("handshake failed"))
                    raise
        except TimeoutError as e:
            raise redis.TimeoutError(f"no connection to Redis at {where} within {self.connect_timeout_s} s") from e
        except OSError as e:
            raise redis.ConnectionError(f"cannot connect to Redis at {where}: {e}") from e
        return replies

    def _handshake(self) -> list[tuple[str, ...]]:
        commands: list[tuple[str, ...]] = []
        if self.password is not None:
            user = (self.username,) if self.username else ()
            commands.append(("AUTH", *user, self.password))
        if self.db:
            commands.append(("SELECT", str(self.db)))
        commands.append(("CLIENT", "SETNAME", CLIENT_NAME))
        return commands

    def close(self) -> None:
        """Drop the socket (the API's shutdown); a later command would connect again."""
        if self._replies is not None:
            self._replies.fail(redis.ConnectionError("poll connection closed"))
            self._replies = None
