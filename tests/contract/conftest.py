"""The transports the contract suite runs over.

Adding a transport is one entry in :data:`TRANSPORTS`: a function giving the URLs of ``n``
members that reach each other, the modules it needs (its cases skip when one is missing), and
optionally an availability probe and a ``settle`` coroutine for transports that need time to
discover each other (it must return once every member hears every other, with the receive
queues drained; the tests compare counters from that point on). For example::

    "zenoh": TransportEntry(urls=zenoh_urls, requires=("zenoh",), settle=zenoh_settle),

Every asynchronous test runs on the default asyncio loop and, when installed, on uvloop.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import importlib.util
import random
import select
import socket
import uuid
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass

import pytest

from swarmd.transports.base import Transport, TransportContext, open_transport


@dataclass(frozen=True)
class TransportEntry:
    urls: Callable[[int], list[str]]
    requires: tuple[str, ...] = ()
    available: Callable[[], str | None] = lambda: None  # a reason to skip, or None
    settle: Callable[[Sequence[Transport]], Awaitable[None]] | None = None


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports free on 127.0.0.1 right now (bound at once, then released)."""
    with contextlib.ExitStack() as stack:
        socks = [
            stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            for _ in range(n)
        ]
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]


def memory_urls(n: int) -> list[str]:
    bus = f"contract-{uuid.uuid4().hex}"
    return [f"memory://{bus}"] * n


def udp_unicast_urls(n: int) -> list[str]:
    ports = free_udp_ports(n)
    urls = []
    for port in ports:
        peers = "&".join(f"peer=127.0.0.1:{p}" for p in ports if p != port)
        urls.append(f"udp://127.0.0.1:{port}?{peers}")
    return urls


def _random_group() -> str:
    return f"239.255.{random.randrange(1, 255)}.{random.randrange(1, 255)}"


def udp_multicast_urls(n: int) -> list[str]:
    group = f"{_random_group()}:{free_udp_ports(1)[0]}"
    return [f"udp://127.0.0.1:0?group={group}&iface=127.0.0.1&ttl=0"] * n


def free_tcp_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 right now (bound at once, then released)."""
    with contextlib.ExitStack() as stack:
        socks = [
            stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
            for _ in range(n)
        ]
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]


def zenoh_urls(n: int) -> list[str]:
    """Peers on loopback: each listens on its own port and connects to the ones before it."""
    ports = free_tcp_ports(n)
    urls = []
    for i, port in enumerate(ports):
        connect = "".join(f"&connect=tcp/127.0.0.1:{p}" for p in ports[:i])
        urls.append(f"zenoh://127.0.0.1:{port}?gossip=1{connect}")
    return urls


async def zenoh_settle(transports: Sequence[Transport]) -> None:
    """Wait until every member sees every other's liveliness token, then until one probe
    from each member has reached every other (probes read off the queues: they end drained)."""
    names = [t.drone_id for t in transports]  # type: ignore[attr-defined]
    async with asyncio.timeout(20):
        while not all(  # noqa: ASYNC110 -- liveliness has no event to wait on here
            t.alive_peers >= set(names) - {name}  # type: ignore[attr-defined]
            for t, name in zip(transports, names, strict=True)
        ):
            await asyncio.sleep(0.005)
        tag = uuid.uuid4().hex.encode()
        for i, t in enumerate(transports):
            t.send(b"settle/" + tag + b"/%d" % i)
        for i, t in enumerate(transports):
            pending = {b"settle/" + tag + b"/%d" % j for j in range(len(transports)) if j != i}
            while pending:
                pending.discard(await t._queue.get())  # type: ignore[attr-defined]


def ros2_urls(n: int) -> list[str]:
    """zenoh_urls as ros2:// peers, on a topic of their own (the settle is zenoh's)."""
    topic = f"/contract_{uuid.uuid4().hex[:12]}"
    return [u.replace("zenoh://", "ros2://", 1).replace("?", topic + "?", 1)
            for u in zenoh_urls(n)]


@functools.cache
def loopback_multicast_problem() -> str | None:
    """Why IPv4 multicast on 127.0.0.1 does not work on this machine, or None if it does."""
    group = _random_group()
    try:
        with (
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx,
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx,
        ):
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            rx.bind((group, 0))
            port = rx.getsockname()[1]
            rx.setsockopt(
                socket.IPPROTO_IP,
                socket.IP_ADD_MEMBERSHIP,
                socket.inet_aton(group) + socket.inet_aton("127.0.0.1"),
            )
            tx.bind(("127.0.0.1", 0))
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
            tx.sendto(b"probe", (group, port))
            if not select.select([rx], [], [], 1.0)[0]:
                return "multicast on the loopback interface delivers nothing on this machine"
            rx.recv(64)
    except OSError as exc:
        return f"multicast on the loopback interface fails on this machine: {exc}"
    return None


# -- ros: one loopback rosmaster for the whole test process (rospy has one node per process) ---


def ros_problem() -> str | None:
    """Why ros:// cannot run here (no rospy, no rosmaster), or None."""
    if importlib.util.find_spec("rospy") is None:
        return "rospy is not importable (apt-get install python3-rospy; see the README)"
    import shutil

    if shutil.which("rosmaster") is None:
        return "rosmaster is not installed (apt-get install python3-rosmaster)"
    return None


def ros_urls(n: int) -> list[str]:
    from swarmd.transports.ros_node import session_master

    port = session_master().port
    topic = f"/contract_{uuid.uuid4().hex[:12]}"
    return [f"ros://127.0.0.1:{port}{topic}?services=0"] * n


async def ros_settle(transports: Sequence[Transport]) -> None:
    """Probe until every member hears every other, then drain up to a last probe from each."""
    import time

    queues = [t._queue for t in transports]  # type: ignore[attr-defined]
    n = len(transports)

    async def drain_until(fences: set[bytes], limit_s: float) -> None:
        deadline = time.monotonic() + limit_s
        for i, q in enumerate(queues):
            pending = fences - {b"settle/" + tag + b"/%d" % i}
            while pending:
                async with asyncio.timeout(max(0.01, deadline - time.monotonic())):
                    pending.discard(await q.get())

    tag = uuid.uuid4().hex.encode()
    async with asyncio.timeout(20):
        while True:  # one probe per member per round, until a whole round gets through
            probes = {b"settle/" + tag + b"/%d" % i for i in range(n)}
            for i, t in enumerate(transports):
                t.send(b"settle/" + tag + b"/%d" % i)
            try:
                await drain_until(probes, 0.5)
                break
            except TimeoutError:
                tag = uuid.uuid4().hex.encode()


TRANSPORTS: dict[str, TransportEntry] = {
    "memory": TransportEntry(urls=memory_urls),
    "udp": TransportEntry(urls=udp_unicast_urls),
    "udp-multicast": TransportEntry(urls=udp_multicast_urls, available=loopback_multicast_problem),
    "zenoh": TransportEntry(urls=zenoh_urls, requires=("zenoh",), settle=zenoh_settle),
    "ros2": TransportEntry(urls=ros2_urls, requires=("zenoh",), settle=zenoh_settle),
    "ros": TransportEntry(urls=ros_urls, requires=("rospy",), available=ros_problem,
                          settle=ros_settle),
}


def pytest_asyncio_loop_factories(
    config: pytest.Config, item: pytest.Item
) -> Mapping[str, Callable[[], asyncio.AbstractEventLoop]]:
    """Run each asynchronous contract test on asyncio's loop and on uvloop (if installed)."""
    factories: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
        "asyncio": asyncio.new_event_loop
    }
    try:
        import uvloop
    except ImportError:
        return factories
    factories["uvloop"] = uvloop.new_event_loop
    return factories


@dataclass(frozen=True)
class Members:
    """Makes the (unopened) transports of one test, from the chosen entry."""

    entry: TransportEntry

    def make(self, n: int, queue_size: int = 1024) -> list[Transport]:
        return [
            open_transport(url, TransportContext(f"drone{i}", "contract", queue_size))
            for i, url in enumerate(self.entry.urls(n))
        ]

    async def settle(self, transports: Sequence[Transport]) -> None:
        if self.entry.settle is not None:
            await self.entry.settle(transports)


@pytest.fixture(params=sorted(TRANSPORTS))
def members(request: pytest.FixtureRequest) -> Members:
    """The transport under test (one test case per entry of TRANSPORTS)."""
    entry = TRANSPORTS[request.param]
    for module in entry.requires:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{request.param}: module {module!r} is not installed")
    reason = entry.available()
    if reason is not None:
        pytest.skip(f"{request.param}: {reason}")
    return Members(entry)
