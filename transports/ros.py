"""``ros://``: gamma over ROS 1 topics (rospy, a real master), compatible with the thesis's nodes.

    ros://127.0.0.1:11311/consensus/gamma?ns=drone1&ip=127.0.0.1

The URL's host and port are the ROS master's (default 127.0.0.1:11311), its path the gamma topic
(default ``/consensus/gamma``). Every drone publishes each gamma twice:

* on the topic, the thesis's message (figure 3.3: ``Header header, string owner, float64 gamma``,
  MD5 784fcd3ba0928e6ec15ab9e6dc6f431d) so the thesis's own consensus nodes hear swarmd;
* on ``RICH_TOPIC`` (default: the topic + ``_swarmd``), ``swarmd_msgs/SwarmdGamma`` with epoch,
  sequence, gamma_dot, mode, mission and the swarmd wire frame itself (which may be signed).

On receipt a drone's SwarmdGamma frame is used as it is. A thesis message becomes a swarmd frame
for that owner (epoch 0, a sequence counted here, sent_at from the header stamp or the receive
time, gamma_dot 0, mode consensus), unless the same owner sent a SwarmdGamma within the last
``prefer_s`` seconds: swarmd prefers the richer message. Thesis frames are never signed, so a
swarm with a key (``transport.key_file``) refuses them (``missing_tag``).

The thesis's services (figure 3.2: request ``bool cmd``; response ``bool success, uint8
exit_code``) are served as ``/NS/trajectory`` and ``/NS/consensus`` (NS defaults to the drone id;
``services=0`` turns them off) once the daemon hands over its control handler.

Query keys:

``ns``          service namespace (default: the drone id)
``name``        the process's ROS node name (default ``swarmd_<drone id>``)
``ip``          the address this node binds and announces (default 127.0.0.1)
``rich_topic``  the SwarmdGamma topic (default: topic + ``_swarmd``)
``thesis``      1 (default) also publish the thesis message; 0 publish SwarmdGamma only
``thesis_type`` the ROS type name given to the thesis message (default
                ``swarmd_msgs/ConsensusGamma``; only the MD5 must match the thesis's nodes)
``srv_type``    the type name of the services (default ``swarmd_msgs/ConsensusCommand``)
``services``    1 (default) serve the start/stop services; 0 do not
``queue``       rospy's publisher and subscriber queue length (default 64)
``prefer_s``    how long a SwarmdGamma shadows the same owner's thesis messages (default 2 s)

Subscriptions ask for ``tcp_nodelay``: with Nagle on, ROS 1 delivers small 50 Hz messages in
pairs, 15+ ms late. rospy calls back on its own threads; callbacks only hand plain values to the
event loop (``call_soon_threadsafe``). Registering with the master blocks, so it runs in a
worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import threading
import time
from collections.abc import Callable, Coroutine
from typing import Any, Self

import rospy

from swarmd import rosmsg
from swarmd.core.modes import ExitCode, Mode
from swarmd.errors import ConfigError, TransportError, WireError
from swarmd.transports.base import QueuedTransport, TransportContext, single, split_url
from swarmd.transports.ros_node import ensure_node, master_of
from swarmd.wire import MAX_FRAME, Codec, GammaMessage, peek

__all__ = ["RosTransport", "parse_frame_header"]

ControlHandler = Callable[[dict[str, Any]], Coroutine[Any, Any, dict[str, Any]]]

_KEYS = frozenset({"ns", "name", "ip", "rich_topic", "thesis", "thesis_type", "srv_type",
                   "services", "queue", "prefer_s"})
DEFAULT_TOPIC = "/consensus/gamma"
THESIS_TYPE = "swarmd_msgs/ConsensusGamma"
RICH_TYPE = "swarmd_msgs/SwarmdGamma"
SRV_TYPE = "swarmd_msgs/ConsensusCommand"
SERVICE_TIMEOUT_S = 5.0
_NAME_RE_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_/")

def parse_frame_header(frame: bytes) -> GammaMessage | None:
    """The fields of a swarmd frame without checking its tag, or None if it is not one."""
    return peek(frame)


def _topic(value: str, what: str, url: str) -> str:
    if not value.startswith("/") or not set(value) <= _NAME_RE_CHARS or "//" in value \
            or value.endswith("/") or len(value) < 2:
        raise ConfigError(f"transport URL {url!r}: {what} {value!r} is not a ROS graph name")
    return value


def _flag(query: dict[str, list[str]], key: str, url: str, default: bool) -> bool:
    text = single(query, key, url)
    if text is None:
        return default
    if text not in ("0", "1"):
        raise ConfigError(f"transport URL {url!r}: {key} must be 0 or 1, got {text!r}")
    return text == "1"


class RosTransport(QueuedTransport):
    """Gamma over ROS 1 topics (see the module docstring)."""

    scheme = "ros"

    def __init__(self, context: TransportContext, *, master_uri: str, topic: str,
                 rich_topic: str, ns: str, node: str, ip: str, thesis: bool = True,
                 thesis_type: str = THESIS_TYPE, srv_type: str = SRV_TYPE,
                 services: bool = True, queue: int = 64, prefer_s: float = 2.0) -> None:
        super().__init__(queue_size=context.queue_size)
        self.context = context
        self.master_uri = master_uri
        self.topic = topic
        self.rich_topic = rich_topic
        self.ns = ns
        self.node = node
        self.ip = ip
        self.thesis = thesis
        self.thesis_type = thesis_type
        self.srv_type = srv_type
        self.services = services
        self.queue = queue
        self.prefer_s = prefer_s
        self._codec = Codec(context.drone_id, context.mission_id)
        self._thesis_cls: Any = None
        self._rich_cls: Any = None
        self._handles: list[Any] = []  # publishers, subscribers and services to unregister
        self._pub_thesis: Any = None
        self._pub_rich: Any = None
        self._handler: ControlHandler | None = None
        self._rich_seen: dict[str, float] = {}  # owner -> monotonic time of its last SwarmdGamma
        self._thesis_seq: dict[str, int] = {}
        self._pub_seq: dict[str, tuple[int, float]] = {}  # publisher -> (header seq, when)
        self._lock = threading.Lock()
        self.superseded = 0  # thesis messages ignored because the owner sends SwarmdGamma
        self.thesis_rx = 0
        self.rich_rx = 0
        self.bad_thesis = 0
        self.service_calls = 0
        self._last_error = ""

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> Self:
        parts, query = split_url(url, "ros", _KEYS)
        master = master_of(url)
        topic = _topic(parts.path or DEFAULT_TOPIC, "topic", url)
        rich = _topic(single(query, "rich_topic", url) or topic + "_swarmd", "rich_topic", url)
        if rich == topic:
            raise ConfigError(f"transport URL {url!r}: rich_topic must differ from the topic")
        ns = _topic("/" + (single(query, "ns", url) or context.drone_id).strip("/"), "ns", url)
        queue_text = single(query, "queue", url) or "64"
        prefer_text = single(query, "prefer_s", url) or "2"
        try:
            queue = int(queue_text)
            prefer = float(prefer_text)
        except ValueError:
            raise ConfigError(f"transport URL {url!r}: queue must be an integer and prefer_s a "
                              "number") from None
        if not 1 <= queue <= 100_000:
            raise ConfigError(f"transport URL {url!r}: queue must be within 1..100000")
        if not (math.isfinite(prefer) and prefer >= 0.0):
            raise ConfigError(f"transport URL {url!r}: prefer_s must be >= 0")
        for key in ("thesis_type", "srv_type"):
            value = single(query, key, url)
            if value is not None and (value.count("/") != 1 or not value.replace("/", "")
                                      .replace("_", "").isalnum()):
                raise ConfigError(f"transport URL {url!r}: {key} must be pkg/Name")
        return cls(context, master_uri=master, topic=topic, rich_topic=rich, ns=ns,
                   node=single(query, "name", url) or f"swarmd_{context.drone_id}",
                   ip=single(query, "ip", url) or "127.0.0.1",
                   thesis=_flag(query, "thesis", url, True),
                   thesis_type=single(query, "thesis_type", url) or THESIS_TYPE,
                   srv_type=single(query, "srv_type", url) or SRV_TYPE,
                   services=_flag(query, "services", url, True), queue=queue, prefer_s=prefer)

    # -- daemon hooks ----------------------------------------------------------------------------

    def set_control_handler(self, handler: ControlHandler) -> None:
        """Serve the thesis's start/stop services with the daemon's control handler."""
        self._handler = handler

    # -- life cycle ------------------------------------------------------------------------------

    async def _open(self) -> None:
        await asyncio.to_thread(self._open_blocking)

    def _open_blocking(self) -> None:
        ensure_node(self.master_uri, self.ip, self.node)
        self._thesis_cls = rosmsg.message_class(self.thesis_type,
                                                rosmsg.MSGS["swarmd_msgs/ConsensusGamma"])
        self._rich_cls = rosmsg.message_class(RICH_TYPE)
        q = self.queue
        try:
            with self._lock:
                self._pub_rich = rospy.Publisher(self.rich_topic, self._rich_cls, queue_size=q)
                self._handles.append(self._pub_rich)
                if self.thesis:
                    self._pub_thesis = rospy.Publisher(self.topic, self._thesis_cls, queue_size=q)
                    self._handles.append(self._pub_thesis)
                self._handles.append(rospy.Subscriber(
                    self.rich_topic, self._rich_cls, self._on_rich, queue_size=q,
                    tcp_nodelay=True))
                self._handles.append(rospy.Subscriber(
                    self.topic, self._thesis_cls, self._on_thesis, queue_size=q,
                    tcp_nodelay=True))
                if self.services and self._handler is not None:
                    if self.srv_type not in rosmsg.SRVS:
                        rosmsg.SRVS[self.srv_type] = rosmsg.SRVS[SRV_TYPE]
                    srv_cls = rosmsg.service_class(self.srv_type)
                    for service in ("trajectory", "consensus"):
                        self._handles.append(rospy.Service(
                            f"{self.ns}/{service}", srv_cls, self._service_callback(service)))
        except (rospy.ROSException, ValueError, OSError) as exc:
            raise TransportError(f"ros: cannot register with {self.master_uri}: {exc}") from exc

    async def _close(self) -> None:
        with self._lock:
            handles, self._handles = self._handles, []
            self._pub_rich = self._pub_thesis = None
        if handles:
            await asyncio.to_thread(self._unregister, handles)

    @staticmethod
    def _unregister(handles: list[Any]) -> None:
        for h in handles:
            with contextlib.suppress(Exception):  # the master may already be gone
                if isinstance(h, rospy.Service):
                    h.shutdown("transport closed")
                else:
                    h.unregister()

    # -- sending ---------------------------------------------------------------------------------

    def _send(self, frame: bytes) -> bool:
        pub = self._pub_rich
        if pub is None:
            self.stats.dropped += 1
            return False
        info = parse_frame_header(frame)
        now = time.time()
        try:
            msg = self._rich_cls(owner=self.context.drone_id, frame=frame)
            stamp = info.sent_at if info is not None and 0 <= info.sent_at < 4e9 else now
            msg.header.stamp = rospy.Time.from_sec(stamp)
            if info is not None:
                msg.mission = info.mission
                msg.epoch, msg.seq = info.epoch, info.seq
                msg.gamma, msg.gamma_dot, msg.mode = info.gamma, info.gamma_dot, info.mode
            pub.publish(msg)
            thesis = self._pub_thesis
            if thesis is not None and info is not None:
                tmsg = self._thesis_cls(owner=self.context.drone_id, gamma=info.gamma)
                tmsg.header.stamp = msg.header.stamp
                thesis.publish(tmsg)
        except Exception as exc:  # rospy raises ROSException / ROSSerializationException
            self.stats.send_errors += 1
            self.stats.dropped += 1
            self._last_error = f"{type(exc).__name__}: {exc}"
            return False
        return True

    # -- receiving (rospy threads) ---------------------------------------------------------------

    def _on_rich(self, msg: Any) -> None:
        if msg.owner == self.context.drone_id:
            return
        # rospy can open two connections to one publisher in a reconnect race; each message
        # then arrives twice, with the same publisher and header seq: keep the first.
        caller = msg._connection_header.get("callerid", "") if msg._connection_header else ""
        seq, now = msg.header.seq, time.monotonic()
        with self._lock:
            last = self._pub_seq.get(caller)
            if last is not None and seq <= last[0] and now - last[1] < 1.0:
                return
            self._pub_seq[caller] = (seq, now)
        frame = bytes(msg.frame)
        loop = self._loop
        if loop is None or self._state != "open":
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._rich_in, msg.owner, frame)

    def _rich_in(self, owner: str, frame: bytes) -> None:
        self.rich_rx += 1
        self._rich_seen[owner] = time.monotonic()
        self._deliver(frame)

    def _on_thesis(self, msg: Any) -> None:
        owner = msg.owner
        if owner == self.context.drone_id:
            return
        stamp = msg.header.stamp.to_sec()
        loop = self._loop
        if loop is None or self._state != "open":
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._thesis_in, owner, float(msg.gamma), stamp)

    def _thesis_in(self, owner: str, gamma: float, stamp: float) -> None:
        if self._state != "open":
            return
        self.thesis_rx += 1
        seen = self._rich_seen.get(owner)
        if seen is not None and time.monotonic() - seen <= self.prefer_s:
            self.superseded += 1
            return
        seq = self._thesis_seq.get(owner, 0) + 1
        self._thesis_seq[owner] = seq
        sent_at = stamp if stamp > 0.0 else time.time()
        try:
            frame = self._codec.encode(GammaMessage(owner, self.context.mission_id, 0, seq,
                                                    sent_at, gamma, 0.0, int(Mode.CONSENSUS)))
        except WireError as exc:  # a bad owner id, a non-finite gamma: the daemon never sees it
            self.bad_thesis += 1
            self.stats.dropped += 1
            self._last_error = f"thesis message from {owner!r}: {exc.reason}"
            return
        if len(frame) <= MAX_FRAME:
            self._deliver(frame)

    def _service_callback(self, service: str) -> Callable[[Any], Any]:
        srv_cls = rosmsg.service_class(self.srv_type)
        resp_cls = srv_cls._response_class

        def callback(req: Any) -> Any:
            self.service_calls += 1
            loop, handler = self._loop, self._handler
            request = {"op": "start" if req.cmd else "stop", "service": service}
            if loop is None or handler is None or self._state != "open":
                return resp_cls(success=False, exit_code=int(ExitCode.FAILURE))
            try:
                reply = asyncio.run_coroutine_threadsafe(handler(request), loop).result(
                    SERVICE_TIMEOUT_S)
                return resp_cls(success=bool(reply.get("success")),
                                exit_code=int(reply.get("exit_code", ExitCode.FAILURE)))
            except Exception as exc:
                self._last_error = f"service {service}: {type(exc).__name__}: {exc}"
                return resp_cls(success=False, exit_code=int(ExitCode.FAILURE))

        return callback

    def _describe(self) -> dict[str, object]:
        return {
            "master": self.master_uri, "topic": self.topic, "rich_topic": self.rich_topic,
            "services": [f"{self.ns}/trajectory", f"{self.ns}/consensus"]
            if self.services and self._handler is not None else [],
            "node": self.node, "ip": self.ip, "thesis_publish": self.thesis,
            "thesis_rx": self.thesis_rx, "rich_rx": self.rich_rx,
            "thesis_superseded": self.superseded, "thesis_rejected": self.bad_thesis,
            "service_calls": self.service_calls, "last_error": self._last_error,
        }
