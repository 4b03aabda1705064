"""The transport interface: how gamma frames travel between drones.

A transport moves opaque frames (``bytes``, at most :data:`swarmd.wire.MAX_FRAME` long) between
the daemons of a swarm. It knows nothing of their content: decoding, validation and the neighbour
table are the daemon's job. It is chosen by URL scheme (``udp://``, ``memory://``, ``zenoh://``,
``ros://``, or any scheme an installed package registers in the entry-point group
``swarmd.transports``), see :func:`open_transport`.

Writing a transport: one module with one class that satisfies :class:`Transport`. The easiest way
is to subclass :class:`QueuedTransport`, which does the state, the receive queue, the counters
and the iteration; you then write ``from_url``, ``_open``, ``_close`` and ``_send`` (and
optionally ``_describe``). Rules every transport follows (the contract suite in
``tests/contract`` checks them):

* ``from_url(url, context)`` only parses and validates: no I/O, no socket. Unknown query keys and
  bad values raise :class:`~swarmd.errors.ConfigError` naming the key (:func:`split_url` helps).
* ``async with transport:`` opens (binds, connects, subscribes); leaving the block closes.
  ``await transport.close()`` is idempotent. A transport is used once: it cannot be reopened.
* ``send(frame)`` is a plain, synchronous function: it never awaits, never blocks the loop and
  never raises because of the network (or because the transport is not open): failures are
  counted in :attr:`stats`. Frames larger than ``MAX_FRAME``, and empty ones, are refused and
  counted.
* ``async for frame in transport:`` yields every frame received from the *other* members, as
  ``bytes``, in arrival order, never the transport's own frames. Received frames wait in a
  bounded queue (``context.queue_size``); when it is full the *oldest* frame is dropped and
  counted, so a slow reader always gets the newest data. After ``close()`` the iteration ends
  (``StopAsyncIteration``), also for a reader waiting at that moment; queued frames are dropped.
* Libraries that call back on their own threads (Zenoh, rospy) hand frames to the event loop with
  ``loop.call_soon_threadsafe`` (:meth:`QueuedTransport._deliver_threadsafe` does it).
* A failure the daemon cannot recover from raises :class:`~swarmd.errors.TransportError`:
  from ``__aenter__`` (the socket cannot be bound...), or from the iteration if the transport
  dies later (the daemon then stops: a dead transport is fatal).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import ipaddress
from collections import deque
from collections.abc import AsyncIterator, Collection, Mapping
from dataclasses import dataclass
from types import MappingProxyType, TracebackType
from typing import ClassVar, Protocol, Self, cast, runtime_checkable
from urllib.parse import SplitResult, parse_qs, urlsplit

from swarmd import registry
from swarmd.errors import ConfigError, TransportError, UnknownTransportError
from swarmd.wire import MAX_FRAME

__all__ = [
    "BUILTIN_TRANSPORTS",
    "DEFAULT_QUEUE_SIZE",
    "ENTRY_POINT_GROUP",
    "FrameQueue",
    "QueuedTransport",
    "Transport",
    "TransportContext",
    "TransportStats",
    "open_transport",
    "parse_host_port",
    "single",
    "split_url",
    "transport_class",
]

DEFAULT_QUEUE_SIZE = 1024

BUILTIN_TRANSPORTS: Mapping[str, str] = MappingProxyType(
    {
        "udp": "swarmd.transports.udp:UdpTransport",
        "memory": "swarmd.transports.memory:MemoryTransport",
        "zenoh": "swarmd.transports.zenoh:ZenohTransport",
        "ros": "swarmd.transports.ros:RosTransport",
        "ros2": "swarmd.transports.ros2:Ros2Transport",
    }
)
"""Built-in schemes and their ``"module:Class"``; each module is imported only when chosen."""

ENTRY_POINT_GROUP = "swarmd.transports"

_INSTALL_HINTS: Mapping[str, str] = MappingProxyType(
    {
        "zenoh": "install it with: pip install 'eclipse-zenoh>=1.0,<2' (or reinstall swarmd)",
        "ros": "ROS 1's rospy is not on PyPI: install Debian's python3-rospy (see the README), "
        "then: pip install 'swarmd[ros]'",
    }
)


@dataclass(slots=True)
class TransportStats:
    """Counters of one transport; mutable, updated in place, read by status and tests.

    ``dropped`` is every frame this side knows it lost, for any reason; the other counters say
    why. A send error reported late (an ICMP "port unreachable" surfacing as ECONNREFUSED) counts
    in ``send_errors`` and ``dropped`` although that frame already counted in ``sent``.
    """

    sent: int = 0  # frames send() handed to the network (once per call, whatever the fan-out)
    received: int = 0  # frames accepted into the receive queue (including ones evicted later)
    dropped: int = 0  # total of: overflow + oversized + send_errors + sends while not open
    send_errors: int = 0  # network errors while sending, one per failing destination
    overflow: int = 0  # received frames evicted (oldest first) from the full receive queue
    oversized: int = 0  # frames over MAX_FRAME, refused by send() or discarded on receipt
    bytes_sent: int = 0
    bytes_received: int = 0

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


@dataclass(frozen=True, slots=True)
class TransportContext:
    """What a transport may need to know about the daemon that opens it."""

    drone_id: str
    mission_id: str
    queue_size: int = DEFAULT_QUEUE_SIZE  # received frames buffered before the oldest is dropped

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ConfigError(f"transport queue_size must be >= 1, got {self.queue_size}")


@runtime_checkable
class Transport(Protocol):
    """What the daemon needs from a transport (the rules are in the module docstring).

    Typical use::

        async with open_transport("udp://127.0.0.1:47000?peer=127.0.0.1:47001", ctx) as t:
            t.send(frame)                # synchronous, never raises on network errors
            async for frame in t:        # frames from the other drones, as bytes
                ...
    """

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> Self:
        """A closed transport configured from ``url``; ConfigError names a bad query key."""
        ...

    @property
    def stats(self) -> TransportStats:
        """The live counters (the same object for the transport's whole life)."""
        ...

    async def __aenter__(self) -> Self:
        """Open: bind, connect or subscribe; TransportError if that is impossible."""
        ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        """Close (as :meth:`close`)."""
        ...

    async def close(self) -> None:
        """Release everything and end any iteration; a second call does nothing."""
        ...

    def send(self, frame: bytes) -> None:
        """Hand ``frame`` to every other member without waiting; failures only count."""
        ...

    def __aiter__(self) -> AsyncIterator[bytes]:
        """Iterate over received frames until the transport is closed."""
        ...

    def describe(self) -> dict[str, object]:
        """A JSON-able status snapshot: scheme, addresses, state and counters."""
        ...


class FrameQueue:
    """A bounded FIFO of received frames for a single reader; when full, the oldest goes.

    ``put`` is synchronous and must run on the event loop's thread. ``get`` waits for a frame and
    raises StopAsyncIteration once the queue is closed (pending frames are discarded), or the
    error it was closed with.
    """

    __slots__ = ("_closed", "_error", "_frames", "_maxsize", "_stats", "_waiter")

    def __init__(self, maxsize: int, stats: TransportStats) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize}")
        self._frames: deque[bytes] = deque()
        self._maxsize = maxsize
        self._stats = stats
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self._error: BaseException | None = None

    @property
    def maxsize(self) -> int:
        return self._maxsize

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        return len(self._frames)

    def put(self, frame: bytes) -> None:
        """Queue ``frame``, evicting (and counting) the oldest one when full; no-op once closed."""
        if self._closed:
            return
        frames = self._frames
        stats = self._stats
        if len(frames) >= self._maxsize:
            frames.popleft()
            stats.overflow += 1
            stats.dropped += 1
        frames.append(frame)
        stats.received += 1
        stats.bytes_received += len(frame)
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def get(self) -> bytes:
        """The oldest queued frame, waiting for one; StopAsyncIteration once closed."""
        while True:
            if self._closed:
                if self._error is not None:
                    raise self._error
                raise StopAsyncIteration
            if self._frames:
                return self._frames.popleft()
            if self._waiter is not None:
                raise RuntimeError("FrameQueue supports a single reader at a time")
            waiter: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._waiter = waiter
            try:
                await waiter
            finally:
                self._waiter = None

    def close(self, error: BaseException | None = None) -> None:
        """Discard pending frames and wake the reader, whose ``get`` then stops.

        With ``error`` (a transport that died), ``get`` raises it instead of stopping.
        """
        if self._closed:
            return
        self._closed = True
        self._error = error
        self._frames.clear()
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)


class QueuedTransport:
    """Base class doing the bookkeeping of :class:`Transport`; subclasses do the I/O.

    A subclass sets ``scheme``, implements ``from_url`` and:

    * ``async _open()``: acquire resources; ``self._loop`` is the running loop by then.
    * ``async _close()``: release them. Called once, also when ``_open`` failed half-way, so it
      must cope with whatever ``_open`` did not get to.
    * ``_send(frame) -> bool``: hand the frame over without blocking and without raising; True
      if it reached the network for at least one destination (``stats.sent`` counts it), False
      if not (count the reason in ``stats.send_errors`` and ``stats.dropped`` first).
    * ``_describe() -> dict``: extra status fields (addresses, options).

    and calls ``self._deliver(frame)`` (loop thread) or ``self._deliver_threadsafe(frame)`` (any
    thread) for every frame received from another member, and ``self._fail(TransportError(...))``
    if the transport dies on its own: the reader then gets that error instead of a frame.
    """

    scheme: ClassVar[str] = ""

    def __init__(self, *, queue_size: int = DEFAULT_QUEUE_SIZE) -> None:
        self.stats = TransportStats()
        self._queue = FrameQueue(queue_size, self.stats)
        self._state = "new"  # -> "open" -> "closed"; or "new" -> "closed"
        self._loop: asyncio.AbstractEventLoop | None = None

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> Self:
        raise NotImplementedError

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    async def __aenter__(self) -> Self:
        if self._state != "new":
            raise TransportError(f"{type(self).__name__} is {self._state}: it can be opened once")
        self._loop = asyncio.get_running_loop()
        try:
            await self._open()
        except BaseException:
            self._state = "closed"
            self._queue.close()
            with contextlib.suppress(Exception):  # keep the original error
                await self._close()
            raise
        self._state = "open"
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    async def close(self) -> None:
        if self._state == "closed":
            return
        was_open = self._state == "open"
        self._state = "closed"
        self._queue.close()
        if was_open:
            await self._close()

    def send(self, frame: bytes) -> None:
        stats = self.stats
        if self._state != "open":
            stats.dropped += 1
            return
        size = len(frame)
        if size > MAX_FRAME:
            stats.oversized += 1
            stats.dropped += 1
            return
        if not size:  # not a frame (and UDP would not carry it reliably)
            stats.dropped += 1
            return
        if self._send(frame):
            stats.sent += 1
            stats.bytes_sent += len(frame)

    def __aiter__(self) -> AsyncIterator[bytes]:
        return self

    async def __anext__(self) -> bytes:
        if self._state == "new":
            raise TransportError(f"{type(self).__name__}: iterate inside 'async with'")
        return await self._queue.get()

    def describe(self) -> dict[str, object]:
        info: dict[str, object] = {
            "scheme": self.scheme,
            "state": self._state,
            "queued": len(self._queue),
            "queue_size": self._queue.maxsize,
        }
        info.update(self._describe())
        info["stats"] = self.stats.as_dict()
        return info

    # -- for subclasses -------------------------------------------------------------------------

    def _deliver(self, frame: bytes) -> None:
        """Queue a frame received from another member (event-loop thread only)."""
        if len(frame) > MAX_FRAME:
            self.stats.oversized += 1
            self.stats.dropped += 1
            return
        self._queue.put(frame)

    def _fail(self, error: TransportError) -> None:
        """The transport died on its own (socket error...): the reader gets ``error`` raised."""
        self._queue.close(error)

    def _deliver_threadsafe(self, frame: bytes) -> None:
        """:meth:`_deliver` from a foreign thread (a library's callback); ignored once closed."""
        loop = self._loop
        if loop is None or self._state != "open":
            return
        with contextlib.suppress(RuntimeError):  # the loop closed under us during shutdown
            loop.call_soon_threadsafe(self._deliver, frame)

    async def _open(self) -> None:
        raise NotImplementedError

    async def _close(self) -> None:
        raise NotImplementedError

    def _send(self, frame: bytes) -> bool:
        raise NotImplementedError

    def _describe(self) -> dict[str, object]:
        return {}


# -- URL helpers for implementers -------------------------------------------------------------


def split_url(
    url: str, scheme: str, allowed: Collection[str]
) -> tuple[SplitResult, dict[str, list[str]]]:
    """``url`` split, and its query as ``{key: [values...]}``; ConfigError on an unknown key."""
    try:
        parts = urlsplit(url)
        query = parse_qs(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError as exc:
        raise ConfigError(f"transport URL {url!r}: {exc}") from None
    if parts.scheme.lower() != scheme:
        raise ConfigError(f"transport URL {url!r}: scheme must be {scheme!r}")
    if parts.fragment:
        raise ConfigError(f"transport URL {url!r}: a fragment ('#...') is not allowed")
    for key in query:
        if key not in allowed:
            known = ", ".join(sorted(allowed)) or "none"
            raise ConfigError(f"transport URL {url!r}: unknown query key {key!r} (known: {known})")
    return parts, query


def single(query: Mapping[str, list[str]], key: str, url: str) -> str | None:
    """The one value of ``key`` in ``query``, None if absent; ConfigError if repeated."""
    values = query.get(key)
    if not values:
        return None
    if len(values) > 1:
        raise ConfigError(f"transport URL {url!r}: query key {key!r} given {len(values)} times")
    return values[0]


def parse_host_port(text: str, what: str, url: str, default_host: str = "") -> tuple[str, int]:
    """``"host:port"`` or ``"[v6]:port"`` as ``(host, port)``; ConfigError naming ``what``."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        raise ConfigError(f"transport URL {url!r}: {what} {text!r} must be HOST:PORT")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ConfigError(f"transport URL {url!r}: {what} {text!r}: bad IPv6") from None
    elif ":" in host:
        raise ConfigError(f"transport URL {url!r}: {what} {text!r}: write IPv6 as [addr]:port")
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"transport URL {url!r}: {what} {text!r}: bad port") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"transport URL {url!r}: {what} {text!r}: port out of range")
    return host or default_host, port


# -- choosing a transport ---------------------------------------------------------------------


def transport_class(url: str) -> type[Transport]:
    """The transport class for the scheme of ``url`` (built-in, else entry point).

    Raises UnknownTransportError listing the known schemes, or naming what to install when a
    built-in's optional dependency is missing.
    """
    cls = registry.resolve(
        url,
        BUILTIN_TRANSPORTS,
        ENTRY_POINT_GROUP,
        UnknownTransportError,
        "transport",
        hints=_INSTALL_HINTS,
    )
    if not callable(getattr(cls, "from_url", None)):
        raise UnknownTransportError(f"transport class {cls.__qualname__} has no from_url()")
    return cast("type[Transport]", cls)


def open_transport(url: str, context: TransportContext) -> Transport:
    """A transport for ``url``, configured but not yet open: use it with ``async with``."""
    return transport_class(url).from_url(url, context)
