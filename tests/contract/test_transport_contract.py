"""The transport contract (transports/base.py), run over every transport of conftest.TRANSPORTS.

The last section holds checks specific to the built-in memory and UDP transports.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
import random
import socket
import threading
from collections.abc import AsyncIterator, Callable, Sequence

import pytest

from swarmd.errors import ConfigError, TransportError, UnknownTransportError
from swarmd.transports.base import (
    Transport,
    TransportContext,
    open_transport,
    transport_class,
)
from swarmd.transports.memory import MemoryTransport
from swarmd.transports.udp import UdpTransport
from swarmd.wire import MAX_FRAME, Codec, GammaMessage

from .conftest import Members, free_udp_ports

pytestmark = pytest.mark.timeout(30)

WAIT_S = 5.0


async def wait_for(condition: Callable[[], bool], limit_s: float = WAIT_S) -> None:
    """Return as soon as ``condition()`` holds; fail after ``limit_s`` seconds."""
    async with asyncio.timeout(limit_s):
        while not condition():  # noqa: ASYNC110 -- counters have no event to wait on
            await asyncio.sleep(0.001)


async def receive(transport: Transport, n: int, limit_s: float = WAIT_S) -> list[bytes]:
    """The next ``n`` frames of ``transport``, waiting at most ``limit_s`` seconds."""
    frames: list[bytes] = []
    iterator = aiter(transport)
    async with asyncio.timeout(limit_s):
        while len(frames) < n:
            frames.append(await anext(iterator))
    return frames


@contextlib.asynccontextmanager
async def opened(members: Members, transports: Sequence[Transport]) -> AsyncIterator[None]:
    """Open every transport (and let them find each other); close them all on exit."""
    async with contextlib.AsyncExitStack() as stack:
        for t in transports:
            await stack.enter_async_context(t)
        await members.settle(transports)
        yield


async def test_two_members_exchange_frames_both_ways(members: Members) -> None:
    """Frames sent by each of two members reach the other, in order."""
    a, b = members.make(2)
    async with opened(members, (a, b)):
        for i in range(3):
            a.send(b"a%d" % i)
            b.send(b"b%d" % i)
        assert await receive(b, 3) == [b"a0", b"a1", b"a2"]
        assert await receive(a, 3) == [b"b0", b"b1", b"b2"]


async def test_three_members_each_receive_the_two_others(members: Members) -> None:
    """With three members, each receives the frames of both others and never its own."""
    ts = members.make(3)
    async with opened(members, ts):
        for i, t in enumerate(ts):
            t.send(b"from-%d" % i)
        for i, t in enumerate(ts):
            got = await receive(t, 2)
            assert sorted(got) == sorted(b"from-%d" % j for j in range(3) if j != i)


async def test_member_does_not_receive_its_own_frames(members: Members) -> None:
    """A member's own frames never come back to it: the first frame it gets is its peer's."""
    a, b = members.make(2)
    async with opened(members, (a, b)):
        base = a.stats.received
        a.send(b"own-1")
        a.send(b"own-2")
        assert await receive(b, 2) == [b"own-1", b"own-2"]  # they did go out
        b.send(b"peer")
        assert await receive(a, 1) == [b"peer"]
        assert a.stats.received - base == 1


async def test_send_before_any_peer_exists_does_not_raise(members: Members) -> None:
    """Sending while no other member is listening neither raises nor breaks later exchanges."""
    a, b = members.make(2)
    async with a:
        for i in range(5):
            assert a.send(b"early-%d" % i) is None  # type: ignore[func-returns-value]
        await asyncio.sleep(0)  # let asynchronous error reports (ICMP) come in
        async with b:
            await members.settle((a, b))
            a.send(b"late")
            assert b"late" in await receive(b, 1)
            b.send(b"back")
            assert await receive(a, 1) == [b"back"]


async def test_stats_count_sent_and_received_frames(members: Members) -> None:
    """``sent`` counts frames handed over by send(), ``received`` frames that arrived."""
    a, b = members.make(2)
    async with opened(members, (a, b)):
        sent0, bytes0, recv0, rbytes0 = (
            a.stats.sent,
            a.stats.bytes_sent,
            b.stats.received,
            b.stats.bytes_received,
        )
        frames = [b"x" * (i + 1) for i in range(10)]
        for f in frames:
            a.send(f)
        assert await receive(b, 10) == frames
        assert a.stats.sent - sent0 == 10
        assert a.stats.bytes_sent - bytes0 == sum(map(len, frames))
        assert b.stats.received - recv0 == 10
        assert b.stats.bytes_received - rbytes0 == sum(map(len, frames))
        assert b.stats.dropped == 0


async def test_close_is_idempotent_and_ends_iteration(members: Members) -> None:
    """close() may be called repeatedly, wakes a waiting reader, and iteration then stops."""
    a, b = members.make(2)
    async with opened(members, (a, b)):
        got: list[bytes] = []

        async def reader() -> None:
            async for frame in b:
                got.append(frame)

        async with asyncio.TaskGroup() as tg:
            task = tg.create_task(reader())
            a.send(b"one")
            await wait_for(lambda: got == [b"one"])
            await b.close()
            await b.close()
            async with asyncio.timeout(WAIT_S):
                await task
        assert got == [b"one"]
        with pytest.raises(StopAsyncIteration):
            await anext(aiter(b))
        b.send(b"after close")  # must not raise
    await a.close()  # after the context manager closed it too


async def test_send_is_a_plain_function(members: Members) -> None:
    """send() is synchronous: not a coroutine function, and it returns None at once."""
    (a,) = members.make(1)
    assert not inspect.iscoroutinefunction(type(a).send)
    async with a:
        result = a.send(b"x")  # type: ignore[func-returns-value]
        assert result is None
        assert not inspect.isawaitable(result)


async def test_burst_beyond_queue_drops_oldest_and_keeps_newest(members: Members) -> None:
    """A burst larger than the receive queue evicts (and counts) the oldest frames."""
    size, burst = 8, 40
    a, b = members.make(2, queue_size=size)
    async with opened(members, (a, b)):
        recv0, over0 = b.stats.received, b.stats.overflow
        frames = [b"burst-%03d" % i for i in range(burst)]
        for f in frames:
            a.send(f)
        await wait_for(lambda: b.stats.received - recv0 == burst)
        assert b.stats.overflow - over0 == burst - size
        assert b.stats.dropped >= burst - size
        assert await receive(b, size) == frames[-size:]


async def test_frames_are_delivered_intact(members: Members) -> None:
    """Every byte value and every size from 1 to MAX_FRAME arrives unchanged."""
    a, b = members.make(2)
    rng = random.Random(7)
    frames = [bytes(range(256))[:MAX_FRAME], b"\x00", b"\xff" * MAX_FRAME]
    frames += [rng.randbytes(rng.randrange(1, MAX_FRAME + 1)) for _ in range(20)]
    codec = Codec("drone0", "contract", key=b"k" * 32)
    frames.append(codec.encode(GammaMessage("drone0", "contract", 1, 2, 3.0, 4.0, 0.5, 2)))
    async with opened(members, (a, b)):
        for f in frames:
            a.send(f)
        assert await receive(b, len(frames)) == frames


async def test_oversized_and_empty_frames_are_refused_and_counted(members: Members) -> None:
    """send() refuses frames over MAX_FRAME and empty ones without raising, and counts them."""
    a, b = members.make(2)
    async with opened(members, (a, b)):
        a.send(b"x" * (MAX_FRAME + 1))
        a.send(b"")
        a.send(b"fine")
        assert await receive(b, 1) == [b"fine"]
        assert a.stats.oversized == 1
        assert a.stats.dropped >= 2


async def test_send_when_not_open_is_counted_not_raised(members: Members) -> None:
    """send() before opening is dropped and counted, and iterating before opening is an error."""
    (a,) = members.make(1)
    a.send(b"too early")
    assert a.stats.dropped == 1
    assert a.stats.sent == 0
    with pytest.raises(TransportError):
        await anext(aiter(a))


async def test_describe_is_json_serialisable(members: Members) -> None:
    """describe() gives a JSON-able status that includes the counters."""
    (a,) = members.make(1)
    async with a:
        a.send(b"x")
        info = a.describe()
    json.dumps(info)
    assert "stats" in info


async def test_a_transport_cannot_be_reopened(members: Members) -> None:
    """A closed transport refuses to open again (transports are used once)."""
    (a,) = members.make(1)
    async with a:
        pass
    with pytest.raises(TransportError):
        async with a:
            pass


# -- the registry as seen by transports ----------------------------------------------------------


def test_builtin_schemes_resolve_to_their_classes() -> None:
    """udp:// and memory:// resolve to the built-in classes."""
    assert transport_class("udp://127.0.0.1:0") is UdpTransport
    assert transport_class("memory://x") is MemoryTransport


def test_unknown_transport_scheme_lists_known_schemes() -> None:
    """An unknown scheme raises UnknownTransportError naming the built-in schemes."""
    with pytest.raises(UnknownTransportError) as info:
        open_transport("carrier-pigeon://loft", TransportContext("a", "m"))
    for scheme in ("memory", "ros", "udp", "zenoh"):
        assert scheme in str(info.value)


# -- memory specifics ----------------------------------------------------------------------------


async def test_memory_loss_injection_is_reproducible_with_a_seed() -> None:
    """memory://?loss=P&seed=N drops the same deliveries on every run, and counts them."""

    async def run() -> tuple[list[bytes], int]:
        ctx = TransportContext("a", "m")
        a = MemoryTransport.from_url("memory://lossy?loss=0.5&seed=3", ctx)
        b = MemoryTransport.from_url("memory://lossy", ctx)
        async with a, b:
            for i in range(100):
                a.send(b"%d" % i)
            got = [await anext(aiter(b)) for _ in range(b.stats.received)]
            return got, a.lost

    first, second = await run(), await run()
    assert first == second
    assert 20 < first[1] < 80
    assert len(first[0]) + first[1] == 100


async def test_memory_delay_postpones_delivery() -> None:
    """memory://?delay=S delivers after about S seconds, not in send()."""
    ctx = TransportContext("a", "m")
    a = MemoryTransport.from_url("memory://slow?delay=0.05", ctx)
    b = MemoryTransport.from_url("memory://slow", ctx)
    async with a, b:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        a.send(b"x")
        assert b.stats.received == 0
        assert await receive(b, 1) == [b"x"]
        assert loop.time() - t0 >= 0.04


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("memory://x?los=0.1", "'los'"),
        ("memory://x?loss=2", "loss"),
        ("memory://x?loss=abc", "loss"),
        ("memory://x?seed=1.5", "seed"),
        ("memory://x?delay=-1", "delay"),
    ],
)
def test_memory_bad_query_is_a_config_error(url: str, needle: str) -> None:
    """A bad memory:// query raises ConfigError naming the key."""
    with pytest.raises(ConfigError, match=needle):
        MemoryTransport.from_url(url, TransportContext("a", "m"))


# -- UDP specifics -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("udp://127.0.0.1:0?peeer=127.0.0.1:1", "unknown query key 'peeer'"),
        ("udp://127.0.0.1:0?peer=127.0.0.1", "peer"),
        ("udp://127.0.0.1:0?peer=127.0.0.1:0", "peer"),
        ("udp://127.0.0.1:99999", "port"),
        ("udp://127.0.0.1:0?group=10.0.0.1:5000", "multicast"),
        ("udp://127.0.0.1:0?group=239.1.1.1:5000&ttl=300", "ttl"),
        ("udp://127.0.0.1:0?ttl=2", "group"),
        ("udp://127.0.0.1:0?group=239.1.1.1:5000&group=239.1.1.2:5000", "2 times"),
        ("udp://127.0.0.1:0?rcvbuf=x", "rcvbuf"),
        ("udp://0.0.0.0:5000?group=239.1.1.1:5000", "twice"),
        ("udp://127.0.0.1:0/path", "path"),
    ],
)
def test_udp_bad_url_is_a_config_error(url: str, needle: str) -> None:
    """A bad udp:// URL raises ConfigError whose message names the culprit."""
    with pytest.raises(ConfigError, match=needle):
        UdpTransport.from_url(url, TransportContext("a", "m"))


def test_udp_empty_host_binds_loopback() -> None:
    """udp://:PORT binds 127.0.0.1 (never every interface unless asked)."""
    t = UdpTransport.from_url("udp://:0", TransportContext("a", "m"))
    assert t.host == "127.0.0.1"


async def test_udp_port_zero_exposes_the_bound_address() -> None:
    """With port 0 the real bound port is readable from local_address once open."""
    t = UdpTransport.from_url("udp://127.0.0.1:0", TransportContext("a", "m"))
    with pytest.raises(TransportError):
        _ = t.local_address
    async with t:
        host, port = t.local_address
        assert host == "127.0.0.1"
        assert port > 0


async def test_udp_connection_refused_counts_send_errors() -> None:
    """Datagrams to a closed port come back as ECONNREFUSED, counted as send errors."""
    (port,) = free_udp_ports(1)
    url = f"udp://127.0.0.1:0?peer=127.0.0.1:{port}"
    t = UdpTransport.from_url(url, TransportContext("a", "m"))
    async with t:
        t.send(b"hello?")
        await wait_for(lambda: t.stats.send_errors > 0)
        assert t.stats.dropped >= t.stats.send_errors


async def test_udp_oversized_datagram_is_dropped_and_counted() -> None:
    """A received datagram larger than MAX_FRAME is discarded and counted as oversized."""
    t = UdpTransport.from_url("udp://127.0.0.1:0", TransportContext("a", "m"))
    async with t:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.sendto(b"x" * (MAX_FRAME + 1), t.local_address)
            raw.sendto(b"ok", t.local_address)
        assert await receive(t, 1) == [b"ok"]
        assert t.stats.oversized == 1
        assert t.stats.received == 1


async def test_udp_skips_itself_in_a_shared_peer_list() -> None:
    """A peer list that includes the transport's own address does not send to itself."""
    a_port, b_port = free_udp_ports(2)
    peers = f"peer=127.0.0.1:{a_port}&peer=127.0.0.1:{b_port}"
    ctx = TransportContext("a", "m")
    a = UdpTransport.from_url(f"udp://127.0.0.1:{a_port}?{peers}", ctx)
    b = UdpTransport.from_url(f"udp://127.0.0.1:{b_port}?{peers}", ctx)
    async with a, b:
        a.send(b"a")
        assert await receive(b, 1) == [b"a"]
        b.send(b"b")
        assert await receive(a, 1) == [b"b"]
        assert a.stats.received == 1


async def test_udp_add_peer_at_runtime() -> None:
    """add_peer() makes an open transport send to one more address."""
    async with UdpTransport(port=0) as a, UdpTransport(port=0) as b:
        a.add_peer(*b.local_address)
        a.send(b"hi")
        assert await receive(b, 1) == [b"hi"]


async def test_udp_over_ipv6_loopback() -> None:
    """udp://[::1]:0 exchanges frames over IPv6 loopback."""
    if not socket.has_ipv6:
        pytest.skip("no IPv6 support")
    ctx = TransportContext("a", "m")
    try:
        b = UdpTransport.from_url("udp://[::1]:0", ctx)
        await b.__aenter__()
    except TransportError as exc:
        pytest.skip(f"IPv6 loopback unusable: {exc}")
    try:
        host, port = b.local_address
        async with UdpTransport.from_url(f"udp://[::1]:0?peer=[{host}]:{port}", ctx) as a:
            a.send(b"v6")
            assert await receive(b, 1) == [b"v6"]
    finally:
        await b.close()



# -- QueuedTransport helpers for implementers -------------------------------------------------


async def test_deliver_threadsafe_hands_frames_from_another_thread() -> None:
    """_deliver_threadsafe() called on a foreign thread queues the frame on the loop."""
    b = MemoryTransport("threads")
    async with b:
        thread = threading.Thread(target=b._deliver_threadsafe, args=(b"from a thread",))
        thread.start()
        thread.join()
        assert await receive(b, 1) == [b"from a thread"]


async def test_a_failed_transport_raises_from_the_iteration() -> None:
    """After _fail(error) a waiting reader gets that TransportError instead of a frame."""
    b = MemoryTransport("failing")
    async with b:

        async def reader() -> list[bytes]:
            return [frame async for frame in b]

        task = asyncio.create_task(reader())
        await asyncio.sleep(0)  # let the reader start waiting
        b._fail(TransportError("socket died"))
        with pytest.raises(TransportError, match="socket died"):
            async with asyncio.timeout(WAIT_S):
                await task
