"""jobs.poll_connection on a real Redis: replies reach their own callers under concurrency and after
a cancellation, the connection comes back after Redis drops it, failures are RedisErrors (the poll
path's signal to hand the request to the route), and the URL's credentials and database are used."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
import redis
import redis.asyncio as aredis

from jobs.keys import job_key
from jobs.poll_connection import CLIENT_NAME, PollConnection
from jobs.records import AsyncJobRecords
from service.redis_embedded import free_port
from tests.jobs.test_records import record


def run(url: str, work: Callable[[PollConnection], Awaitable[Any]], **options: Any) -> Any:
    async def main() -> Any:
        poll = PollConnection.for_url(url, **options)
        assert poll is not None
        try:
            return await work(poll)
        finally:
            poll.close()

    return asyncio.run(main())


def test_concurrent_commands_get_their_own_replies(conn, redis_url):
    for i in range(300):
        conn.hset(f"k{i}", mapping={"v": f"value-{i}", "n": i})

    async def work(poll: PollConnection) -> tuple:
        # all sent before the first connects: they share its one attempt and its one socket
        replies = await asyncio.gather(*(poll.execute("HMGET", f"k{i}", "v", "n", "missing") for i in range(300)))
        return replies, [c["name"] for c in conn.client_list()].count(CLIENT_NAME)

    replies, sockets = run(redis_url, work)
    assert replies == [[f"value-{i}".encode(), str(i).encode(), None] for i in range(300)]
    assert sockets == 1


def test_a_cancelled_caller_leaves_the_others_in_step(conn, redis_url):
    conn.set("a", "1")
    conn.set("b", "2")
    conn.set("c", "3")

    async def work(poll: PollConnection) -> tuple:
        await poll.execute("PING")  # connected
        conn.client_pause(300)  # Redis holds the next commands: they are all in flight at once
        first = asyncio.ensure_future(poll.execute("GET", "a"))
        second = asyncio.ensure_future(poll.execute("GET", "b"))
        await asyncio.sleep(0.05)
        first.cancel()
        got_b = await second
        return first.cancelled(), got_b, await poll.execute("GET", "c")

    assert run(redis_url, work) == (True, b"2", b"3")


def test_reconnects_after_redis_drops_it(conn, redis_url):
    conn.set("a", "1")

    async def work(poll: PollConnection) -> tuple:
        before = await poll.execute("GET", "a")
        names = [c["name"] for c in conn.client_list()]
        killed = conn.client_kill_filter(_type="normal", skipme=True)  # what a Redis restart does to it
        await asyncio.sleep(0.1)  # the end of stream arrives
        return before, names, killed, await poll.execute("GET", "a")

    before, names, killed, after = run(redis_url, work)
    assert before == after == b"1" and CLIENT_NAME in names and killed >= 1


def test_no_reply_in_time_is_a_timeout_and_the_next_command_reconnects(conn, redis_url):
    conn.set("a", "1")

    async def work(poll: PollConnection) -> bytes:
        await poll.execute("PING")
        conn.client_pause(500)
        with pytest.raises(redis.TimeoutError, match="did not answer the poll connection within 0.1 s"):
            await poll.execute("GET", "a")
        await asyncio.sleep(0.5)
        return await poll.execute("GET", "a")

    assert run(redis_url, work, reply_timeout_s=0.1) == b"1"


def test_redis_down_and_error_replies_are_redis_errors(redis_url):
    async def refused(poll: PollConnection) -> None:
        for _ in range(2):  # a failed attempt is not remembered: each command tries again
            with pytest.raises(redis.ConnectionError, match="cannot connect to Redis at 127.0.0.1:"):
                await poll.execute("PING")

    run(f"redis://127.0.0.1:{free_port()}/0", refused)

    async def wrong_type(poll: PollConnection) -> None:
        await poll.execute("SET", "text", "x")
        with pytest.raises(redis.ResponseError, match="WRONGTYPE"):
            await poll.execute("HMGET", "text", "a")
        assert await poll.execute("GET", "text") == b"x"  # an error reply does not break the stream

    run(redis_url, wrong_type)


def test_credentials_and_database_come_from_the_url(conn, redis_url):
    conn.acl_setuser("poller", enabled=True, passwords=["+s3cret"], keys=["*"], commands=["+@all"])
    host_port = redis_url.split("//", 1)[1].split("/", 1)[0]
    db3 = redis.Redis.from_url(f"redis://{host_port}/3")
    try:
        db3.set("where", "db3")

        async def read(poll: PollConnection) -> bytes:
            return await poll.execute("GET", "where")

        assert run(f"redis://poller:s3cret@{host_port}/3", read) == b"db3"
        with pytest.raises(redis.ConnectionError, match="refused AUTH"):
            run(f"redis://poller:wrong@{host_port}/3", read)
    finally:
        conn.acl_deluser("poller")
        db3.flushdb()
        db3.close()
    assert PollConnection.for_url("rediss://h:6380/0") is None  # TLS: the pooled client
    unix = PollConnection.for_url("unix:///run/redis.sock?db=2")
    assert unix is not None and (unix.path, unix.db) == ("/run/redis.sock", 2)


def test_records_poll_reads_the_same_through_either_connection(conn, redis_url):
    async def work(poll: PollConnection) -> tuple:
        pooled = aredis.Redis.from_url(redis_url)
        try:
            await AsyncJobRecords(pooled).create(record())
            direct = AsyncJobRecords(pooled, poll_conn=poll)
            conn.hincrby(job_key("job_abc"), "rev", 1)
            stale = await direct.poll("job_abc")
            conn.hincrby(job_key("job_abc"), "rev", -1)
            return await AsyncJobRecords(pooled).poll("job_abc"), await direct.poll("job_abc"), stale
        finally:
            await pooled.aclose()

    via_pool, direct, stale = run(redis_url, work)
    assert via_pool is not None and via_pool.body is not None
    assert direct == via_pool
    assert stale is not None and stale.body is None and stale.status == "queued"
