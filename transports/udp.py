"""UDP transport: unicast to a peer list and/or an IPv4 multicast group.

URL: ``udp://HOST:PORT?peer=H:P&peer=H:P&group=239.x.y.z:PORT&ttl=1&iface=A.B.C.D&rcvbuf=N``

``HOST:PORT``   where the unicast socket binds; frames are sent from it too. An empty host
                (``udp://:47000``) binds 127.0.0.1; say ``0.0.0.0`` (or ``[::]``) to listen on
                every interface. Port 0 picks a free port: read it back from
                :attr:`UdpTransport.local_address` once open. IPv6 literals go in brackets.
``peer=H:P``    (repeatable) a unicast destination; every frame is sent to each. Host names are
                resolved once, when the transport opens, never per frame. A peer equal to our own
                address is skipped, so every drone of a swarm can share one peer list.
``group=G:P``   an IPv4 multicast group: frames are also sent to it, and a second socket bound to
                ``G:P`` (SO_REUSEADDR, so several daemons on one host can share it) joins it and
                receives. Our own looped-back datagrams are recognised by their source address
                and dropped (when bound to a wildcard address without ``iface``, the codec's
                ``own_message`` check is the backstop).
``ttl=N``       multicast TTL, 0..255 (default 1: the local link; 0 keeps it on the host)
``iface=A``     IPv4 address of the interface used for multicast (IP_MULTICAST_IF and the
                membership); default: the bound address, or the kernel's choice if wildcard.
                For multi-drone tests on one machine: ``iface=127.0.0.1``.
``rcvbuf=N``,   SO_RCVBUF / SO_SNDBUF in bytes (the kernel may double or cap them)
``sndbuf=N``

With neither peers nor a group the transport only receives (frames sent count as dropped).
Any other query key is a ConfigError naming it. Sending never blocks: ``sendto`` on a
non-blocking socket, and when the kernel buffer is full and asyncio's own backlog exceeds
``max_backlog`` bytes, frames are dropped and counted in ``send_errors``. Errors reported by the
kernel (ECONNREFUSED from an ICMP port-unreachable for a peer that is down, ENETUNREACH...) are
counted in ``send_errors`` and ``dropped`` (on Linux the socket sets IP_RECVERR, without which
an unconnected socket never hears of them, and drains its error queue); received datagrams
larger than ``wire.MAX_FRAME`` count in ``oversized``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import ipaddress
import socket
import sys
from collections.abc import Callable
from typing import Any

from swarmd.errors import ConfigError, TransportError

from .base import (
    DEFAULT_QUEUE_SIZE,
    QueuedTransport,
    TransportContext,
    parse_host_port,
    single,
    split_url,
)

__all__ = ["UdpTransport"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_TTL = 1
DEFAULT_MAX_BACKLOG = 64 * 1024
_LINUX = sys.platform.startswith("linux")
# Linux option numbers that the socket module does not export.
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IP_RECVERR = getattr(socket, "IP_RECVERR", 11)
_IPV6_RECVERR = getattr(socket, "IPV6_RECVERR", 25)
_MAX_DRAIN = 256
_CLOSE_TIMEOUT = 2.0

Address = tuple[str, int]


def _is_wildcard(host: str) -> bool:
    return host in ("0.0.0.0", "::", "")


class _Endpoint(asyncio.DatagramProtocol):
    """One socket's callbacks; ``sending`` marks the socket whose errors are send errors."""

    def __init__(self, owner: UdpTransport, sending: bool) -> None:
        self._owner = owner
        self._sending = sending
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        owner = self._owner
        if (addr[0], addr[1]) in owner._own_sources:
            return  # our own multicast datagram, looped back
        owner._deliver(data)

    def error_received(self, exc: Exception) -> None:
        owner = self._owner
        owner._last_error = f"{type(exc).__name__}: {exc}"
        if self._sending:
            count = max(1, owner._drain_error_queue())
            owner.stats.send_errors += count
            owner.stats.dropped += count
        else:
            owner.receive_errors += 1

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.closed.done():
            self.closed.set_result(None)
        if exc is not None:
            self._owner._fail(TransportError(f"UDP socket failed: {exc}"))


class UdpTransport(QueuedTransport):
    """Gamma frames over UDP unicast and/or IPv4 multicast (see the module docstring)."""

    scheme = "udp"
    _QUERY_KEYS = frozenset({"peer", "group", "ttl", "iface", "rcvbuf", "sndbuf"})

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        *,
        peers: tuple[Address, ...] = (),
        group: Address | None = None,
        ttl: int = DEFAULT_TTL,
        iface: str | None = None,
        rcvbuf: int | None = None,
        sndbuf: int | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        max_backlog: int = DEFAULT_MAX_BACKLOG,
    ) -> None:
        super().__init__(queue_size=queue_size)
        if not 0 <= port <= 65535:
            raise ConfigError(f"udp transport: port {port} out of range")
        if group is not None:
            try:
                group_ip = ipaddress.ip_address(group[0])
            except ValueError:
                raise ConfigError(f"udp transport: group {group[0]!r} is not an IP") from None
            if group_ip.version != 4 or not group_ip.is_multicast:
                raise ConfigError(
                    f"udp transport: group {group[0]!r} is not an IPv4 multicast address "
                    "(224.0.0.0/4; use 239.x.y.z for a private group)"
                )
            if not 1 <= group[1] <= 65535:
                raise ConfigError("udp transport: group port must be 1..65535")
            if _is_wildcard(host) and port == group[1]:
                raise ConfigError(
                    "udp transport: a socket bound to a wildcard address on the group port would "
                    "receive the group twice; bind another port"
                )
            if ":" in host:
                raise ConfigError("udp transport: multicast groups need an IPv4 bind address")
        elif iface is not None or ttl != DEFAULT_TTL:
            raise ConfigError("udp transport: iface and ttl only apply with a multicast group")
        if iface is not None:
            try:
                ipaddress.IPv4Address(iface)
            except ValueError:
                raise ConfigError(
                    f"udp transport: iface {iface!r} must be an IPv4 address"
                ) from None
        if not 0 <= ttl <= 255:
            raise ConfigError(f"udp transport: ttl {ttl} must be 0..255")
        for what, size in (("rcvbuf", rcvbuf), ("sndbuf", sndbuf)):
            if size is not None and size <= 0:
                raise ConfigError(f"udp transport: {what} must be > 0 bytes")
        self.host = host or DEFAULT_HOST
        self.port = port
        self.peers = peers
        self.group = group
        self.ttl = ttl
        self.iface = iface
        self.rcvbuf = rcvbuf
        self.sndbuf = sndbuf
        self.max_backlog = max_backlog
        self.receive_errors = 0
        self._last_error = ""
        self._local: Address | None = None
        self._mcast_iface = "0.0.0.0"
        self._dests: list[tuple[Any, ...]] = []
        self._own_sources: frozenset[Address] = frozenset()
        self._endpoints: list[tuple[asyncio.DatagramTransport, _Endpoint]] = []
        self._sender: asyncio.DatagramTransport | None = None
        self._errqueue_sock: socket.socket | None = None
        self._backlog: Callable[[], int] | None = None  # bytes asyncio holds, not yet sent

    @classmethod
    def from_url(cls, url: str, context: TransportContext) -> UdpTransport:
        parts, query = split_url(url, cls.scheme, cls._QUERY_KEYS)
        if parts.path not in ("", "/"):
            raise ConfigError(f"transport URL {url!r}: no path expected after HOST:PORT")
        if parts.username is not None or parts.password is not None:
            raise ConfigError(f"transport URL {url!r}: no user or password expected")
        if not parts.netloc:
            raise ConfigError(f"transport URL {url!r}: want udp://HOST:PORT")
        host, port = parse_host_port(parts.netloc, "bind address", url, DEFAULT_HOST)
        peers = tuple(parse_host_port(p, "peer", url) for p in query.get("peer", []))
        for peer_host, peer_port in peers:
            if not peer_host or peer_port == 0:
                raise ConfigError(f"transport URL {url!r}: peer needs a host and a port > 0")
        group_text = single(query, "group", url)
        group = parse_host_port(group_text, "group", url) if group_text is not None else None

        def integer(key: str) -> int | None:
            text = single(query, key, url)
            if text is None:
                return None
            try:
                return int(text)
            except ValueError:
                raise ConfigError(f"transport URL {url!r}: {key}={text!r} is not an int") from None

        ttl = integer("ttl")
        if group is None and ("ttl" in query or "iface" in query):
            raise ConfigError(f"transport URL {url!r}: ttl and iface need a group")
        try:
            return cls(
                host,
                port,
                peers=peers,
                group=group,
                ttl=DEFAULT_TTL if ttl is None else ttl,
                iface=single(query, "iface", url),
                rcvbuf=integer("rcvbuf"),
                sndbuf=integer("sndbuf"),
                queue_size=context.queue_size,
            )
        except ConfigError as exc:
            raise ConfigError(f"transport URL {url!r}: {exc}") from None

    @property
    def local_address(self) -> Address:
        """The bound ``(host, port)`` of the unicast socket (the port is real, even for 0)."""
        if self._local is None:
            raise TransportError("UdpTransport.local_address: not open")
        return self._local

    def add_peer(self, host: str, port: int) -> None:
        """Also send to ``host:port`` (a numeric IP of the socket's family) from now on."""
        try:
            ip = ipaddress.ip_address(host)
        except ValueError:
            raise ConfigError(f"udp transport: add_peer needs a numeric IP, got {host!r}") from None
        if not 1 <= port <= 65535:
            raise ConfigError(f"udp transport: peer port {port} out of range")
        self.peers = (*self.peers, (host, port))
        if self.is_open:
            family = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
            sock_family = self._sock_family()
            if family != sock_family:
                raise ConfigError(f"udp transport: peer {host!r} is not of the socket's family")
            dest: tuple[Any, ...] = (str(ip), port)
            if family == socket.AF_INET6:
                dest = (str(ip), port, 0, 0)
            if (str(ip), port) not in self._own_sources and dest not in self._dests:
                self._dests.append(dest)

    def _sock_family(self) -> int:
        sender = self._sender
        sock = sender.get_extra_info("socket") if sender is not None else None
        return int(sock.family) if sock is not None else socket.AF_INET

    async def _open(self) -> None:
        loop = self._loop
        assert loop is not None
        try:
            infos = await loop.getaddrinfo(
                self.host, self.port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE
            )
        except OSError as exc:
            raise TransportError(f"udp: cannot resolve bind host {self.host!r}: {exc}") from None
        # Prefer IPv4 when a name has both (the usual peers are IPv4 literals).
        infos.sort(key=lambda info: info[0] != socket.AF_INET)
        family, _, proto, _, bind_addr = infos[0]
        if self.group is not None and family != socket.AF_INET:
            raise TransportError(f"udp: bind host {self.host!r} is not IPv4 (multicast needs it)")
        dests: list[tuple[Any, ...]] = []
        for peer_host, peer_port in self.peers:
            try:
                peer_infos = await loop.getaddrinfo(
                    peer_host, peer_port, family=family, type=socket.SOCK_DGRAM
                )
            except OSError as exc:
                raise TransportError(
                    f"udp: cannot resolve peer {peer_host}:{peer_port} as "
                    f"{socket.AddressFamily(family).name}: {exc}"
                ) from None
            dests.append(tuple(peer_infos[0][4]))
        sock = socket.socket(family, socket.SOCK_DGRAM, proto)
        try:
            sock.setblocking(False)
            self._set_buffers(sock)
            sock.bind(bind_addr)
            if self.group is not None:
                bound_ip = str(bind_addr[0])
                iface = self.iface or ("0.0.0.0" if _is_wildcard(bound_ip) else bound_ip)
                self._mcast_iface = iface
                sock.setsockopt(
                    socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(iface)
                )
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
        except OSError as exc:
            sock.close()
            raise TransportError(f"udp: cannot bind {self.host}:{self.port}: {exc}") from None
        if _LINUX:
            # Linux reports ICMP errors (ECONNREFUSED...) on an unconnected socket only with
            # IP_RECVERR; they then also queue on the error queue, which we drain on each report.
            level, option = (
                (socket.IPPROTO_IPV6, _IPV6_RECVERR)
                if family == socket.AF_INET6
                else (socket.IPPROTO_IP, _IP_RECVERR)
            )
            with contextlib.suppress(OSError):
                sock.setsockopt(level, option, 1)
                self._errqueue_sock = sock
        local = sock.getsockname()
        self._local = (local[0], local[1])
        own = {self._local}
        if _is_wildcard(local[0]):
            for alias in (self.iface, "127.0.0.1" if family == socket.AF_INET else "::1"):
                if alias:
                    own.add((alias, local[1]))
        self._own_sources = frozenset(own)
        self._dests = [d for d in dests if (d[0], d[1]) not in own]
        try:
            transport, endpoint = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self, sending=True), sock=sock
            )
        except BaseException:
            sock.close()
            raise
        self._endpoints.append((transport, endpoint))
        self._sender = transport
        self._backlog = getattr(transport, "get_write_buffer_size", None)
        if self.group is not None:
            self._dests.append(self.group)
            await self._join_group(loop)

    async def _join_group(self, loop: asyncio.AbstractEventLoop) -> None:
        assert self.group is not None
        group_ip, group_port = self.group
        iface = self._mcast_iface
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._set_buffers(sock)
            try:  # receive only this group's datagrams on this port
                sock.bind((group_ip, group_port))
            except OSError:  # some systems refuse binding a multicast address
                sock.bind(("", group_port))
            sock.setsockopt(
                socket.IPPROTO_IP,
                socket.IP_ADD_MEMBERSHIP,
                socket.inet_aton(group_ip) + socket.inet_aton(iface),
            )
            if _LINUX:
                with contextlib.suppress(OSError):  # no datagrams of groups joined elsewhere
                    sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        except OSError as exc:
            sock.close()
            hint = " (is multicast routed on that interface?)" if exc.errno == errno.ENODEV else ""
            raise TransportError(
                f"udp: cannot join group {group_ip}:{group_port} on {iface}: {exc}{hint}"
            ) from None
        try:
            transport, endpoint = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self, sending=False), sock=sock
            )
        except BaseException:
            sock.close()
            raise
        self._endpoints.append((transport, endpoint))

    def _drain_error_queue(self) -> int:
        """Read (and count) the queued ICMP error reports, so they do not eat receive memory."""
        sock = self._errqueue_sock
        if sock is None:
            return 0
        drained = 0
        while drained < _MAX_DRAIN:
            try:
                sock.recvmsg(1, 1024, socket.MSG_ERRQUEUE)
            except OSError:  # EAGAIN: empty (or the socket is gone)
                break
            drained += 1
        return drained

    def _set_buffers(self, sock: socket.socket) -> None:
        if self.rcvbuf is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.rcvbuf)
        if self.sndbuf is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf)

    async def _close(self) -> None:
        endpoints, self._endpoints = self._endpoints, []
        self._sender = None
        self._backlog = None
        self._errqueue_sock = None
        for transport, _ in endpoints:
            transport.close()
        for _, endpoint in endpoints:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(_CLOSE_TIMEOUT):
                    await endpoint.closed

    def _send(self, frame: bytes) -> bool:
        sender = self._sender
        stats = self.stats
        dests = self._dests
        if sender is None or sender.is_closing():
            stats.dropped += 1
            return False
        if not dests:  # neither peers nor group: the frame goes nowhere
            stats.dropped += 1
            return False
        backlog = self._backlog
        if backlog is not None and backlog() > self.max_backlog:
            stats.send_errors += len(dests)
            stats.dropped += 1
            self._last_error = "send backlog full"
            return False
        for dest in dests:
            try:
                sender.sendto(frame, dest)
            except (OSError, RuntimeError, ValueError) as exc:
                stats.send_errors += 1
                stats.dropped += 1
                self._last_error = f"{type(exc).__name__}: {exc}"
        return True

    def _describe(self) -> dict[str, object]:
        return {
            "local_address": f"{self._local[0]}:{self._local[1]}" if self._local else None,
            "peers": [f"{h}:{p}" for h, p in self.peers],
            "group": f"{self.group[0]}:{self.group[1]}" if self.group else None,
            "ttl": self.ttl if self.group else None,
            "iface": self.iface,
            "receive_errors": self.receive_errors,
            "last_error": self._last_error,
        }
