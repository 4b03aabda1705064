"""Zenoh transport: ``zenoh://`` (eclipse-zenoh 1.x), peer or client mode.

Each drone publishes its gamma frames on ``<prefix>/<mission>/gamma/<drone>`` and receives the
others' with one wildcard subscription, ``<prefix>/<mission>/gamma/*``. It also declares a
liveliness token ``<prefix>/<mission>/alive/<drone>``: the other drones' tokens appearing and
disappearing are reported to the daemon (``set_peer_listener``) as a faster signal that a
neighbour is gone, and the control services answer as queryables on
``<prefix>/<mission>/ctl/<drone>/...`` (``set_control_handler``). The URL, its defaults
(loopback only, no multicast) and the key space are described in :mod:`.zenoh_config`.

Threads: Zenoh calls back on its own threads. Those callbacks never block and never touch an
asyncio object: a received frame goes into a small lock-protected inbox that keeps the newest
``queue_size`` frames, and the first frame of a batch schedules one drain on the event loop with
``call_soon_threadsafe``; the drain moves the batch into the transport's receive queue. Frames the
inbox had to evict count as received and then overflowed, exactly as if the receive queue had
evicted them. Liveliness changes and control queries are handed over the same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

import structlog
import zenoh

from swarmd.control import MAX_REQUEST, ControlError, failure, parse_request
from swarmd.errors import ConfigError, TransportError
from swarmd.wire import MAX_FRAME

from .base import DEFAULT_QUEUE_SIZE, QueuedTransport, TransportContext
from .zenoh_config import (
    ZenohOptions,
    alive_key,
    check_chunk,
    control_key,
    gamma_key,
    parse_url,
    session_config,
)

__all__ = ["ZenohTransport"]

log = structlog.get_logger("swarmd.transports.zenoh")

CLOSE_TIMEOUT_S = 5.0
CONTROL_TIMEOUT_S = 5.0
PeerListener = Callable[[str, bool], None]
ControlHandler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]


async def open_session(options: ZenohOptions, what: str) -> Any:
    """A Zenoh session for ``options`` (loopback-only defaults), opened off the loop.

    TransportError, naming ``what``, when the config is invalid or the session cannot open.
    """
    try:
        config = session_config(options, zenoh)
    except ConfigError as exc:
        raise TransportError(str(exc)) from None
    try:
        return await asyncio.to_thread(zenoh.open, config)
    except zenoh.ZError as exc:
        raise TransportError(f"{what}: cannot open the Zenoh session: {exc}") from None


async def close_session(session: Any, entities: list[Any], event: str) -> None:
    """Undeclare ``entities`` (newest first) and close ``session`` off the loop, bounded.

    Zenoh's close blocks while it tears links down, so it runs in a thread under
    :data:`CLOSE_TIMEOUT_S`; a failure is logged as ``event`` and never raised.
    """

    def close() -> None:
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
        session.close()

    try:
        async with asyncio.timeout(CLOSE_TIMEOUT_S):
            await asyncio.to_thread(close)
    except (TimeoutError, zenoh.ZError) as exc:
        log.warning(event, error=str(exc) or type(exc).__name__)


def _last_chunk(key: str) -> str:
    return key.rpartition("/")[2]


class ZenohTransport(QueuedTransport):
    """A member of a swarm over Zenoh (see the module docstring)."""

    scheme = "zenoh"

    def __init__(
        self,
        options: ZenohOptions,
        drone_id: str,
        mission_id: str,
        *,
        queue_size: int = DEFAULT_QUEUE_SIZE,
    ) -> None:
        super().__init__(queue_size=queue_size)
        self.options = options
        self.drone_id = check_chunk(drone_id, "drone id")
        self.mission_id = check_chunk(mission_id, "mission id")
        prefix = options.prefix
        self.key = gamma_key(prefix, mission_id, drone_id)
        self.subscription = gamma_key(prefix, mission_id)
        self.token_key = alive_key(prefix, mission_id, drone_id)
        self.control_space = control_key(prefix, mission_id, drone_id, "**")
        self._session: Any = None
        self._entities: list[Any] = []
        self._publisher: Any = None
        self._peer_listener: PeerListener | None = None
        self._control_handler: ControlHandler | None = None
        self._control_tasks: set[asyncio.Task[None]] = set()
        self._alive: set[str] = set()
        self._last_error: str | None = None
        # the inbox: filled on Zenoh's threads, drained on the loop; guarded by _lock
        self._lock = threading.Lock()
        self._inbox: deque[bytes] = deque()
        self._inbox_max = queue_size
        self._drain_pending = False
        self._evicted = 0
        self._evicted_bytes = 0
        self._oversized_in = 0
        self.liveliness_events = 0
        self.control_requests = 0

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> ZenohTransport:
        opts = parse_url(url)
        try:
            return cls(opts, context.drone_id, context.mission_id, queue_size=context.queue_size)
        except ConfigError as exc:
            raise ConfigError(f"transport URL {url!r}: {exc}") from None

    # -- the daemon's hooks (see swarmd.daemon.Daemon._hook_transport) ---------------------------

    def set_peer_listener(self, callback: PeerListener | None) -> None:
        """Call ``callback(peer, alive)`` on the loop when a peer's liveliness token changes."""
        self._peer_listener = callback

    def set_control_handler(self, handler: ControlHandler | None) -> None:
        """Serve control queries with ``handler`` (set before opening; ``control=0`` ignores it)."""
        self._control_handler = handler

    @property
    def alive_peers(self) -> frozenset[str]:
        """The drones whose liveliness token this member sees now."""
        return frozenset(self._alive)

    # -- opening and closing ---------------------------------------------------------------------

    async def _open(self) -> None:
        self._session = await open_session(self.options, "zenoh")
        try:
            await asyncio.to_thread(self._declare)
        except zenoh.ZError as exc:
            raise TransportError(f"zenoh: cannot declare on the session: {exc}") from None

    def _declare(self) -> None:
        """Declare everything (in a worker thread: Zenoh calls may wait on the network)."""
        session = self._session
        entities = self._entities
        self._publisher = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        entities.append(self._publisher)
        entities.append(
            session.declare_subscriber(
                self.subscription, self._on_sample, allowed_origin=zenoh.Locality.REMOTE
            )
        )
        if self._control_handler is not None and self.options.control:
            entities.append(
                session.declare_queryable(
                    self.control_space, self._on_query, allowed_origin=zenoh.Locality.ANY
                )
            )
        liveliness = session.liveliness()
        # the subscriber before the token: a peer that sees our token already knows our
        # subscriber (declarations travel in order), so its first frames reach us
        entities.append(
            liveliness.declare_subscriber(
                alive_key(self.options.prefix, self.mission_id), self._on_liveliness, history=True
            )
        )
        entities.append(liveliness.declare_token(self.token_key))

    async def _close(self) -> None:
        for task in list(self._control_tasks):
            task.cancel()
        self._publisher = None
        session, self._session = self._session, None
        entities, self._entities = self._entities, []
        with self._lock:
            self._inbox.clear()
        if session is None:
            return
        await close_session(session, entities, "zenoh_close_failed")

    # -- sending ---------------------------------------------------------------------------------

    def _send(self, frame: bytes) -> bool:
        publisher = self._publisher
        stats = self.stats
        if publisher is None:
            stats.dropped += 1
            return False
        try:
            publisher.put(frame)
        except Exception as exc:  # zenoh.ZError: the session is closing or broken
            stats.send_errors += 1
            stats.dropped += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            return False
        return True

    # -- Zenoh's threads: never block, never touch asyncio objects -------------------------------

    def _schedule(self, callback: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is None or self._state == "closed":  # "new": history arrives while opening
            return
        with contextlib.suppress(RuntimeError):  # the loop closed under us during shutdown
            loop.call_soon_threadsafe(callback, *args)

    def _on_sample(self, sample: Any) -> None:
        try:
            if _last_chunk(str(sample.key_expr)) == self.drone_id:
                return  # our own frames (a second session with our name) never come back
            frame = sample.payload.to_bytes()
        except Exception:  # a callback must not raise into Zenoh
            return
        with self._lock:
            if len(frame) > MAX_FRAME:
                self._oversized_in += 1
            else:
                inbox = self._inbox
                if len(inbox) >= self._inbox_max:
                    self._evicted += 1
                    self._evicted_bytes += len(inbox.popleft())
                inbox.append(frame)
            if self._drain_pending:
                return
            self._drain_pending = True
        self._schedule(self._drain)

    def _on_liveliness(self, sample: Any) -> None:
        try:
            peer = _last_chunk(str(sample.key_expr))
            alive = sample.kind == zenoh.SampleKind.PUT
        except Exception:
            return
        if peer != self.drone_id:
            self._schedule(self._peer_changed, peer, alive)

    def _on_query(self, query: Any) -> None:
        try:
            key = str(query.key_expr)
            payload = query.payload
            body = payload.to_bytes() if payload is not None else b""
        except Exception:
            return
        self._schedule(self._start_control, query, key, body)

    # -- the loop's side -------------------------------------------------------------------------

    def _drain(self) -> None:
        with self._lock:
            frames = list(self._inbox)
            self._inbox.clear()
            evicted, self._evicted = self._evicted, 0
            evicted_bytes, self._evicted_bytes = self._evicted_bytes, 0
            oversized, self._oversized_in = self._oversized_in, 0
            self._drain_pending = False
        if self._state == "closed":
            return
        stats = self.stats
        if evicted:
            stats.received += evicted
            stats.bytes_received += evicted_bytes
            stats.overflow += evicted
            stats.dropped += evicted
        if oversized:
            stats.oversized += oversized
            stats.dropped += oversized
        deliver = self._deliver
        for frame in frames:
            deliver(frame)

    def _peer_changed(self, peer: str, alive: bool) -> None:
        if self._state == "closed":
            return
        self.liveliness_events += 1
        if alive:
            self._alive.add(peer)
        else:
            self._alive.discard(peer)
        listener = self._peer_listener
        if listener is not None:
            try:
                listener(peer, alive)
            except Exception as exc:  # the daemon's bug must not kill the transport
                log.error("peer_listener_failed", peer=peer, error=str(exc))

    def _start_control(self, query: Any, key: str, body: bytes) -> None:
        if self._state == "closed":
            return
        task = asyncio.get_running_loop().create_task(self._serve_control(query, key, body))
        self._control_tasks.add(task)
        task.add_done_callback(self._control_tasks.discard)

    def _control_request(self, key: str, body: bytes) -> tuple[dict[str, Any], list[str]]:
        """The request a control query asks for, and the op chunks of its reply key."""
        chunks = key.split("/")
        ops = chunks[4:]  # <prefix>/<mission>/ctl/<drone or wildcard>/<op>[/<arg>]
        if not ops or any("*" in c or "$" in c for c in ops):
            raise ControlError(f"a control key ends with OP[/ARG], got {key!r}")
        if len(body) > MAX_REQUEST:
            raise ControlError("request too long")
        extra: dict[str, Any] = {}
        if body:
            try:
                extra = json.loads(body)
            except ValueError as exc:
                raise ControlError(f"the payload is not JSON: {exc}") from None
            if not isinstance(extra, dict):
                raise ControlError("the payload must be a JSON object")
        op = ops[0]
        req: dict[str, Any] = {**extra, "op": op}
        if op in ("start", "stop"):
            if len(ops) != 2:
                raise ControlError(f"{op} takes one service: {op}/consensus or {op}/trajectory")
            req["service"] = ops[1]
        elif op == "disturb":
            if len(ops) != 2:
                raise ControlError("disturb takes one kind: disturb/stop, disturb/reverse ...")
            req["kind"] = ops[1]
        elif len(ops) != 1:
            raise ControlError(f"{op} takes no argument")
        return parse_request(req), ops

    async def _serve_control(self, query: Any, key: str, body: bytes) -> None:
        self.control_requests += 1
        handler = self._control_handler
        ops = ["error"]
        try:
            req, ops = self._control_request(key, body)
            if handler is None:
                reply = failure("control is not served here")
            else:
                async with asyncio.timeout(CONTROL_TIMEOUT_S):
                    reply = dict(await handler(req))
        except ControlError as exc:
            reply = failure(f"bad request: {exc}")
        except TimeoutError:
            reply = failure("the daemon did not answer in time")
        except asyncio.CancelledError:
            with contextlib.suppress(Exception):
                query.drop()
            raise
        except Exception as exc:  # never leave a query unanswered
            log.error("zenoh_control_failed", key=key, error=str(exc))
            reply = failure(f"internal error: {type(exc).__name__}")
        reply.setdefault("drone", self.drone_id)
        reply_key = control_key(self.options.prefix, self.mission_id, self.drone_id, *ops)
        try:
            query.reply(reply_key, json.dumps(reply).encode())
        except Exception as exc:  # zenoh.ZError: the querier is gone, or a disjoint key
            log.warning("zenoh_control_reply_failed", key=key, error=str(exc))
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _describe(self) -> dict[str, object]:
        o = self.options
        return {
            "mode": o.mode or "peer",
            "listen": list(o.listen) if o.listen is not None else None,
            "connect": list(o.connect) if o.connect is not None else [],
            "multicast": bool(o.multicast),
            "config": o.config,
            "key": self.key,
            "subscription": self.subscription,
            "zid": str(self._session.zid()) if self._session is not None else None,
            "alive_peers": sorted(self._alive),
            "liveliness_events": self.liveliness_events,
            "control": self.control_space if self._control_handler and o.control else None,
            "control_requests": self.control_requests,
            "last_error": self._last_error,
        }
