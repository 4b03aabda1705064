"""ROS 2 transport: ``ros2://``, gamma as a ROS 2 topic over Zenoh in rmw_zenoh's wire format.

No ROS 2 is needed or used: the daemon speaks rmw_zenoh's format itself with the Zenoh Python
binding (:mod:`.ros2_wire` holds the format and says which details are NOT verified). Every
drone publishes ``swarmd_msgs/msg/SwarmdGamma`` (``msg/SwarmdGamma.msg``) on one topic, by
default ``/swarmd/gamma`` in domain 0, as a ROS 2 node ``swarmd_<drone>``, and subscribes to
the same topic. It declares rmw_zenoh's liveliness tokens for the node (``NN``), its publisher
(``MP``) and its subscription (``MS``), so a ROS 2 graph (``ros2 node list``, ``ros2 topic
info``) should see it; the ``MP`` tokens of the other swarmd nodes are how it knows its peers
(:attr:`Ros2Transport.alive_peers`, and the daemon's peer listener).

URL::

    ros2://[HOST:PORT][/TOPIC][?domain=N&namespace=/NS&node=NAME
                               &mode=peer|client&listen=EP&connect=EP&multicast=0|1
                               &gossip=0|1&config=FILE]

``HOST:PORT``   shorthand for ``listen=tcp/HOST:PORT``, as for ``zenoh://``
``/TOPIC``      the topic (default ``/swarmd/gamma``), relative to ``namespace``
``domain``      the ROS domain id (default 0; rmw_zenoh's ``ROS_DOMAIN_ID``)
``namespace``   the node's namespace (default none)
``node``        the node name (default ``swarmd_<drone id>``, made a valid ROS name)
the rest        as for ``zenoh://`` (:mod:`.zenoh_config`), with its defaults: a peer listening
                on ``tcp/127.0.0.1:0``, multicast scouting off. rmw_zenoh's sessions instead
                connect to a router on ``tcp/localhost:7447`` (``ros2 run rmw_zenoh_cpp
                rmw_zenohd``): add ``connect=tcp/127.0.0.1:7447`` to join such a graph.

Each message carries swarmd's frame (``frame``) and the frame's fields for ROS 2 tools. On
receipt the frame is used as it is; a SwarmdGamma with an empty ``frame`` (from a node that is
not swarmd) becomes an unsigned swarmd frame built from its fields, which a daemon with a
swarm key then refuses (``unexpected_tag`` does not apply: it fails as ``missing_tag``).

Threads: as :mod:`.zenoh`, Zenoh's callbacks only hand data to the loop with
``call_soon_threadsafe`` (through :meth:`QueuedTransport._deliver_threadsafe`).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlencode

import structlog
import zenoh

from swarmd.errors import ConfigError, TransportError, WireError
from swarmd.wire import Codec, GammaMessage

from . import ros2_wire as rw
from .base import DEFAULT_QUEUE_SIZE, QueuedTransport, TransportContext, single, split_url
from .zenoh import close_session, open_session
from .zenoh_config import ZenohOptions
from .zenoh_config import parse_url as parse_zenoh_url

__all__ = ["DEFAULT_TOPIC", "Ros2Options", "Ros2Transport", "parse_url"]

log = structlog.get_logger("swarmd.transports.ros2")

DEFAULT_TOPIC = "/swarmd/gamma"
_ZENOH_KEYS = frozenset({"mode", "listen", "connect", "multicast", "gossip", "config"})
_KEYS = _ZENOH_KEYS | {"domain", "namespace", "node"}
_NAME_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
PeerListener = Callable[[str, bool], None]

TYPE_HASH = rw.type_hash(rw.TYPE_NAME, rw.MSG_TEXT)
DDS_TYPE = rw.dds_type_name(rw.TYPE_NAME)


@dataclass(frozen=True)
class Ros2Options:
    """What a ``ros2://`` URL asks for (see the module docstring)."""

    zenoh: ZenohOptions
    domain: int = 0
    topic: str = DEFAULT_TOPIC  # fully qualified
    namespace: str = ""  # "" or "/a/b"
    node: str | None = None  # None: swarmd_<drone>


def _ros_name(value: str, what: str, url: str, *, absolute: bool) -> str:
    """``value`` if it is a ROS name made of tokens (absolute: starting with '/')."""
    body = value[1:] if value.startswith("/") else value
    if (absolute and not value.startswith("/")) or not body or \
            not all(_NAME_TOKEN.match(t) for t in body.split("/")):
        raise ConfigError(f"transport URL {url!r}: {what} {value!r} is not a ROS 2 name "
                          "(tokens of letters, digits and '_', not starting with a digit)")
    return value


def node_name_for(drone_id: str) -> str:
    """The default node name of a drone: ``swarmd_`` and its id with other characters as '_'."""
    return "swarmd_" + re.sub(r"[^A-Za-z0-9_]", "_", drone_id)


def _peer_name(node: str) -> str:
    return node[len("swarmd_"):] if node.startswith("swarmd_") else node


def parse_url(url: str) -> Ros2Options:
    """The options of a ``ros2://`` URL; ConfigError naming the key that is wrong. No I/O."""
    parts, query = split_url(url, "ros2", _KEYS)
    zquery = [(k, v) for k, values in query.items() if k in _ZENOH_KEYS for v in values]
    zurl = f"zenoh://{parts.netloc}" + (f"?{urlencode(zquery)}" if zquery else "")
    try:
        zopts = parse_zenoh_url(zurl)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace(repr(zurl), repr(url))) from None
    domain_text = single(query, "domain", url)
    domain = 0
    if domain_text is not None:
        if not domain_text.isdigit() or int(domain_text) > 232:
            raise ConfigError(f"transport URL {url!r}: domain={domain_text!r} must be 0..232")
        domain = int(domain_text)
    ns = single(query, "namespace", url) or ""
    if ns in ("", "/"):
        ns = ""
    else:
        _ros_name(ns.rstrip("/"), "namespace", url, absolute=True)
        ns = ns.rstrip("/")
    node = single(query, "node", url)
    if node is not None:
        if "/" in node:
            raise ConfigError(f"transport URL {url!r}: node={node!r} must not contain '/'")
        _ros_name(node, "node", url, absolute=False)
    path = parts.path
    topic = DEFAULT_TOPIC if path in ("", "/") else _ros_name(path, "topic", url, absolute=True)
    if path not in ("", "/") and ns:
        topic = ns + topic  # relative to the namespace, as a ROS 2 node's topic would be
    return Ros2Options(zenoh=zopts, domain=domain, topic=topic, namespace=ns, node=node)


class Ros2Transport(QueuedTransport):
    """A member of a swarm on a ROS 2 topic over rmw_zenoh's format (see the module docstring)."""

    scheme = "ros2"

    def __init__(self, options: Ros2Options, context: TransportContext, *,
                 queue_size: int = DEFAULT_QUEUE_SIZE) -> None:
        super().__init__(queue_size=queue_size)
        self.options = options
        self.context = context
        self.drone_id = context.drone_id
        self.node = options.node or node_name_for(context.drone_id)
        self.key = rw.topic_key(options.domain, options.topic, DDS_TYPE, TYPE_HASH)
        self._codec = Codec(context.drone_id, context.mission_id)
        self._session: Any = None
        self._entities: list[Any] = []
        self._publisher: Any = None
        self._tokens: dict[str, str] = {}
        self._gid = b"\x00" * 16
        self._seq = itertools.count(1)
        self._peer_listener: PeerListener | None = None
        self._alive: dict[str, str] = {}  # liveliness key -> owner node name
        self._last_error: str | None = None
        self.bad_payloads = 0
        self.foreign_rx = 0  # SwarmdGamma without a frame, from a node that is not swarmd

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> Ros2Transport:
        return cls(parse_url(url), context, queue_size=context.queue_size)

    def set_peer_listener(self, callback: PeerListener | None) -> None:
        """Call ``callback(node, alive)`` on the loop when another publisher's token changes."""
        self._peer_listener = callback

    @property
    def alive_peers(self) -> frozenset[str]:
        """The other publishers on our topic seen alive now, as the peer listener names them
        (the node name without its ``swarmd_`` prefix)."""
        return frozenset(_peer_name(n) for n in self._alive.values())

    @property
    def tokens(self) -> dict[str, str]:
        """Our liveliness keys: ``{"NN": ..., "MP": ..., "MS": ...}`` (empty until open)."""
        return dict(self._tokens)

    # -- opening and closing ---------------------------------------------------------------------

    async def _open(self) -> None:
        self._session = await open_session(self.options.zenoh, "ros2")
        try:
            await asyncio.to_thread(self._declare)
        except zenoh.ZError as exc:
            raise TransportError(f"ros2: cannot declare on the Zenoh session: {exc}") from None

    def _declare(self) -> None:
        o = self.options
        session = self._session
        zid = str(session.zid())
        ns = o.namespace or "/"
        self._tokens = {
            "NN": rw.node_token(o.domain, zid, 0, ns, self.node),
            "MP": rw.entity_token(o.domain, zid, 0, 1, "MP", ns, self.node, o.topic, DDS_TYPE,
                                  TYPE_HASH),
            "MS": rw.entity_token(o.domain, zid, 0, 2, "MS", ns, self.node, o.topic, DDS_TYPE,
                                  TYPE_HASH),
        }
        self._gid = rw.gid_of(self._tokens["MP"])
        entities = self._entities
        self._publisher = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP, express=True)
        entities.append(self._publisher)
        entities.append(session.declare_subscriber(
            self.key, self._on_sample, allowed_origin=zenoh.Locality.REMOTE))
        liveliness = session.liveliness()
        # every publisher of our topic and type, in any node of the domain
        peers = "/".join(("@ros2_lv", str(o.domain), "*", "*", "*", "MP", "**",
                          rw.mangle(o.topic), DDS_TYPE, TYPE_HASH, "*"))
        entities.append(liveliness.declare_subscriber(peers, self._on_liveliness, history=True))
        for kind in ("NN", "MS", "MP"):
            entities.append(liveliness.declare_token(self._tokens[kind]))

    async def _close(self) -> None:
        self._publisher = None
        session, self._session = self._session, None
        entities, self._entities = self._entities, []
        if session is None:
            return
        await close_session(session, entities, "ros2_close_failed")

    # -- sending ---------------------------------------------------------------------------------

    def payload(self, frame: bytes) -> bytes:
        """The CDR payload that carries ``frame`` (its fields filled in if it is a swarmd frame)."""
        info = rw.frame_fields(frame)
        now = time.time()
        stamp = info.sent_at if info is not None and 0 <= info.sent_at < 2**31 else now
        sec = int(stamp)
        nanosec = min(int((stamp - sec) * 1e9), 999_999_999)
        if info is None:
            return rw.encode_gamma(rw.GammaFields(sec, nanosec, self.drone_id,
                                                  self.context.mission_id, 0, 0, 0.0, 0.0, 0,
                                                  frame))
        return rw.encode_gamma(rw.GammaFields(
            sec, nanosec, self.drone_id, info.mission, info.epoch, info.seq, info.gamma,
            info.gamma_dot, info.mode, frame))

    def _send(self, frame: bytes) -> bool:
        publisher = self._publisher
        stats = self.stats
        if publisher is None:
            stats.dropped += 1
            return False
        try:
            att = rw.attachment(next(self._seq), time.time_ns(), self._gid)
            publisher.put(self.payload(frame), attachment=att)
        except Exception as exc:  # zenoh.ZError: the session is closing or broken
            stats.send_errors += 1
            stats.dropped += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            return False
        return True

    # -- Zenoh's threads: never block, never touch asyncio objects -------------------------------

    def _on_sample(self, sample: Any) -> None:
        try:
            data = sample.payload.to_bytes()
        except Exception:  # a callback must not raise into Zenoh
            return
        loop = self._loop
        if loop is None or self._state != "open":
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._sample_in, data)

    def _on_liveliness(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            alive = sample.kind == zenoh.SampleKind.PUT
        except Exception:
            return
        loop = self._loop
        if loop is None or self._state == "closed":
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._liveliness_in, key, alive)

    # -- the loop's side -------------------------------------------------------------------------

    def _sample_in(self, data: bytes) -> None:
        if self._state != "open":
            return
        try:
            msg = rw.decode_gamma(data)
        except rw.WireFormatError as exc:
            self.bad_payloads += 1
            self.stats.dropped += 1
            self._last_error = f"bad payload: {exc}"
            return
        if msg.owner == self.drone_id:
            return  # our own (a second session with our name): never delivered
        frame = msg.frame
        if not frame:
            self.foreign_rx += 1
            try:
                frame = self._codec.encode(GammaMessage(
                    msg.owner, msg.mission or self.context.mission_id, msg.epoch, msg.seq,
                    msg.sec + msg.nanosec * 1e-9, msg.gamma, msg.gamma_dot, msg.mode))
            except WireError as exc:
                self.bad_payloads += 1
                self.stats.dropped += 1
                self._last_error = f"SwarmdGamma from {msg.owner!r}: {exc.reason}"
                return
        self._deliver(frame)

    def _liveliness_in(self, key: str, alive: bool) -> None:
        if self._state == "closed" or key == self._tokens.get("MP"):
            return
        chunks = key.split("/")
        if len(chunks) < 9:
            return
        node = chunks[8]
        if alive:
            if key in self._alive:
                return
            self._alive[key] = node
        elif self._alive.pop(key, None) is None:
            return
        listener = self._peer_listener
        if listener is not None:
            peer = _peer_name(node)
            try:
                listener(peer, alive)
            except Exception as exc:  # the daemon's bug must not kill the transport
                log.error("peer_listener_failed", peer=peer, error=str(exc))

    def _describe(self) -> dict[str, object]:
        o = self.options
        z = o.zenoh
        return {
            "mode": z.mode or "peer",
            "listen": list(z.listen) if z.listen is not None else None,
            "connect": list(z.connect) if z.connect is not None else [],
            "multicast": bool(z.multicast),
            "domain": o.domain,
            "topic": o.topic,
            "node": (o.namespace or "") + "/" + self.node,
            "type": rw.TYPE_NAME,
            "key": self.key,
            "zid": str(self._session.zid()) if self._session is not None else None,
            "alive_peers": sorted(self.alive_peers),
            "bad_payloads": self.bad_payloads,
            "foreign_rx": self.foreign_rx,
            "last_error": self._last_error,
        }
