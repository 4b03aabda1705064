"""Byte links for MAVLink, on asyncio protocols (never a blocking call on the loop).

Each link delivers received bytes to ``on_data(data, source)`` (``source`` names the peer, so a
parser per source keeps partial frames apart) and reports ``on_state(connected, reason)``.
``send(data)`` never blocks: it returns False (and counts a drop) when there is no peer yet, no
connection, or the kernel's buffer is full. ``run()`` keeps the link up: a TCP client or a
serial port is reopened with a bounded backoff after it fails.

- :class:`UdpLink` binds ``host:port`` (port 0: any free port) and sends to a fixed ``peer``;
  without one it answers whoever sent last (as MAVLink's "udpin" does), and with
  ``fan_out=True`` every source heard so far (the simulated autopilot's side).
- :class:`TcpClientLink` connects to ``host:port`` and reconnects by itself.
- :class:`TcpServerLink` accepts any number of clients (the simulated autopilot's side).
- :class:`SerialLink` opens a serial device (or a pty) raw and non-blocking with ``termios``,
  read through ``loop.add_reader``; it can also wrap an already open descriptor.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import termios
from collections.abc import Callable
from typing import Any

import structlog

log = structlog.get_logger("swarmd.mavlink")

OnData = Callable[[bytes, object], None]
OnState = Callable[[bool, str], None]

MAX_WRITE_BUFFER = 64 * 1024
BACKOFF_MIN_S = 0.2
BACKOFF_MAX_S = 5.0


class Link:
    """The common part: callbacks, counters, and the ``run``/``close`` life cycle."""

    kind = "link"

    def __init__(self, on_data: OnData, on_state: OnState) -> None:
        self.on_data = on_data
        self.on_state = on_state
        self.connected = False
        self.tx_bytes = 0
        self.rx_bytes = 0
        self.dropped = 0
        self.errors = 0
        self._closed = asyncio.Event()

    def _set(self, connected: bool, reason: str) -> None:
        if connected != self.connected:
            self.connected = connected
            self.on_state(connected, reason)

    async def open(self) -> None:
        """Bind or make the first attempt; only a configuration error raises."""

    async def run(self) -> None:
        """Keep the link up until closed."""
        await self._closed.wait()

    def send(self, data: bytes) -> bool:
        raise NotImplementedError

    def close(self) -> None:
        self._closed.set()

    def describe(self) -> str:
        return self.kind

    def stats(self) -> dict[str, Any]:
        return {"link": self.describe(), "tx_bytes": self.tx_bytes, "rx_bytes": self.rx_bytes,
                "tx_dropped": self.dropped, "link_errors": self.errors}


# ------------------------------------------------------------------------------------------ UDP
class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, link: UdpLink) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[Any, ...]) -> None:
        self.link._rx(data, (addr[0], addr[1]))

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        self.link.errors += 1
        log.debug("mavlink_udp_error", error=str(exc))


class UdpLink(Link):
    kind = "udp"

    def __init__(self, host: str, port: int, on_data: OnData, on_state: OnState, *,
                 peer: tuple[str, int] | None = None, fan_out: bool = False) -> None:
        super().__init__(on_data, on_state)
        self.host = host
        self.port = port
        self.peer = peer
        self.fan_out = fan_out
        self.sources: dict[tuple[str, int], None] = {}
        self._last: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            tr, _ = await loop.create_datagram_endpoint(lambda: _UdpProtocol(self),
                                                        local_addr=(self.host, self.port))
        except OSError as exc:
            from swarmd.errors import UnknownPluginError

            raise UnknownPluginError(f"mavlink udp: cannot bind {self.host}:{self.port}: "
                                     f"{exc.strerror or exc}") from exc
        self._transport = tr
        self.port = tr.get_extra_info("sockname")[1]
        self._set(True, "bound")

    def _rx(self, data: bytes, addr: tuple[str, int]) -> None:
        self.rx_bytes += len(data)
        self._last = addr
        if self.fan_out and addr not in self.sources:
            if len(self.sources) >= 16:
                self.sources.pop(next(iter(self.sources)))
            self.sources[addr] = None
        self.on_data(data, addr)

    def send(self, data: bytes) -> bool:
        tr = self._transport
        if tr is None or tr.is_closing():
            self.dropped += 1
            return False
        if self.fan_out:
            targets = list(self.sources)
        else:
            dest = self.peer or self._last
            targets = [dest] if dest is not None else []
        if not targets:
            self.dropped += 1
            return False
        for t in targets:
            tr.sendto(data, t)
            self.tx_bytes += len(data)
        return True

    def close(self) -> None:
        super().close()
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        self._set(False, "closed")

    def describe(self) -> str:
        peer = f" -> {self.peer[0]}:{self.peer[1]}" if self.peer else ""
        return f"udp {self.host}:{self.port}{peer}"


# ------------------------------------------------------------------------------------------ TCP
class _StreamProtocol(asyncio.Protocol):
    def __init__(self, on_data: Callable[[bytes], None], on_lost: Callable[[str], None]) -> None:
        self._on_data = on_data
        self._on_lost = on_lost
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.transport = None
        self._on_lost("connection closed" if exc is None else str(exc))


def _write(tr: asyncio.Transport | None, data: bytes) -> bool:
    if tr is None or tr.is_closing() or tr.get_write_buffer_size() > MAX_WRITE_BUFFER:
        return False
    tr.write(data)
    return True


class TcpClientLink(Link):
    kind = "tcp"

    def __init__(self, host: str, port: int, on_data: OnData, on_state: OnState) -> None:
        super().__init__(on_data, on_state)
        self.host = host
        self.port = port
        self._proto: _StreamProtocol | None = None
        self._lost = asyncio.Event()
        self.connects = 0

    def _data(self, data: bytes) -> None:
        self.rx_bytes += len(data)
        self.on_data(data, ("tcp", self.connects))

    def _on_lost(self, reason: str) -> None:
        self._proto = None
        self._lost.set()
        self._set(False, reason)

    async def _connect(self) -> bool:
        loop = asyncio.get_running_loop()
        try:
            _, proto = await loop.create_connection(
                lambda: _StreamProtocol(self._data, self._on_lost), self.host, self.port)
        except OSError as exc:
            self.errors += 1
            log.debug("mavlink_tcp_connect_failed", host=self.host, port=self.port,
                      error=exc.strerror or str(exc))
            return False
        self.connects += 1
        self._proto = proto
        self._lost.clear()
        self._set(True, "connected")
        return True

    async def open(self) -> None:
        await self._connect()

    async def run(self) -> None:
        backoff = BACKOFF_MIN_S
        while not self._closed.is_set():
            if self._proto is None:
                if await self._connect():
                    backoff = BACKOFF_MIN_S
                    if self.connects > 1:
                        log.info("mavlink_tcp_reconnected", host=self.host, port=self.port,
                                 connects=self.connects)
                else:
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(backoff):
                            await self._closed.wait()
                    backoff = min(BACKOFF_MAX_S, backoff * 2)
                continue
            waiters = [asyncio.ensure_future(self._lost.wait()),
                       asyncio.ensure_future(self._closed.wait())]
            try:
                await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in waiters:
                    w.cancel()

    def send(self, data: bytes) -> bool:
        p = self._proto
        if p is None or not _write(p.transport, data):
            self.dropped += 1
            return False
        self.tx_bytes += len(data)
        return True

    def close(self) -> None:
        super().close()
        p = self._proto
        if p is not None and p.transport is not None:
            p.transport.close()
        self._proto = None
        self._set(False, "closed")

    def describe(self) -> str:
        return f"tcp {self.host}:{self.port}"


class TcpServerLink(Link):
    kind = "tcp-server"

    def __init__(self, host: str, port: int, on_data: OnData, on_state: OnState) -> None:
        super().__init__(on_data, on_state)
        self.host = host
        self.port = port
        self._server: asyncio.Server | None = None
        self._clients: dict[int, _StreamProtocol] = {}
        self._n = 0

    async def open(self) -> None:
        loop = asyncio.get_running_loop()

        def factory() -> _StreamProtocol:
            self._n += 1
            key = self._n

            def lost(reason: str) -> None:
                self._clients.pop(key, None)
                self.on_state(bool(self._clients), f"client {key}: {reason}")

            proto = _StreamProtocol(lambda d: self._data(d, key), lost)
            self._clients[key] = proto
            return proto

        self._server = await loop.create_server(factory, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]
        self.connected = True

    def _data(self, data: bytes, key: int) -> None:
        self.rx_bytes += len(data)
        self.on_data(data, ("tcp", key))

    def send(self, data: bytes) -> bool:
        ok = False
        for p in list(self._clients.values()):
            if _write(p.transport, data):
                ok = True
                self.tx_bytes += len(data)
        if not ok:
            self.dropped += 1
        return ok

    def close(self) -> None:
        super().close()
        if self._server is not None:
            self._server.close()
            self._server = None
        for p in list(self._clients.values()):
            if p.transport is not None:
                p.transport.abort()
        self._clients.clear()
        self.connected = False

    def describe(self) -> str:
        return f"tcp-server {self.host}:{self.port}"


# --------------------------------------------------------------------------------------- serial
_BAUDS = {n: getattr(termios, f"B{n}") for n in (9600, 19200, 38400, 57600, 115200, 230400,
                                                  460800, 500000, 921600, 1000000, 1500000,
                                                  2000000, 3000000)
          if hasattr(termios, f"B{n}")}


def configure_raw(fd: int, baud: int | None) -> None:
    """Raw 8N1 without flow control, at ``baud`` (None: leave the speed as it is)."""
    attrs = termios.tcgetattr(fd)
    iflag, oflag, cflag, lflag, ispeed, ospeed, cc = attrs
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
               | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB)
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    if hasattr(termios, "CRTSCTS"):
        cflag &= ~termios.CRTSCTS
    if baud is not None:
        ispeed = ospeed = _BAUDS[baud]
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, ispeed, ospeed, cc])


class SerialLink(Link):
    kind = "serial"

    def __init__(self, path: str | None, baud: int | None, on_data: OnData, on_state: OnState,
                 *, fd: int | None = None) -> None:
        super().__init__(on_data, on_state)
        if baud is not None and baud not in _BAUDS:
            from swarmd.errors import UnknownPluginError

            raise UnknownPluginError(f"mavlink serial: baud {baud} is not one of "
                                     f"{', '.join(map(str, _BAUDS))}")
        self.path = path
        self.baud = baud
        self._fd: int | None = None
        self._given_fd = fd
        self._out = bytearray()
        self._failed = asyncio.Event()
        self.opens = 0

    def _open_fd(self) -> bool:
        loop = asyncio.get_running_loop()
        try:
            if self._given_fd is not None:
                fd = self._given_fd
                os.set_blocking(fd, False)
            else:
                assert self.path is not None
                fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
                try:
                    configure_raw(fd, self.baud)
                except (termios.error, OSError):
                    os.close(fd)
                    raise
        except (OSError, termios.error) as exc:
            self.errors += 1
            log.debug("mavlink_serial_open_failed", path=self.path, error=str(exc))
            return False
        self._fd = fd
        self.opens += 1
        self._failed.clear()
        loop.add_reader(fd, self._readable)
        self._set(True, "opened")
        return True

    def _readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: the other end of a pty closed, the adapter was unplugged
            self._fail(exc.strerror or str(exc))
            return
        if not data:
            self._fail("end of file")
            return
        self.rx_bytes += len(data)
        self.on_data(data, ("serial", self.opens))

    def _writable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            n = os.write(fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(exc.strerror or str(exc))
            return
        del self._out[:n]
        if not self._out:
            asyncio.get_running_loop().remove_writer(fd)

    def _release(self) -> None:
        fd = self._fd
        if fd is None:
            return
        loop = asyncio.get_running_loop()
        loop.remove_reader(fd)
        loop.remove_writer(fd)
        self._fd = None
        self._out.clear()
        if self._given_fd is None:
            with contextlib.suppress(OSError):
                os.close(fd)

    def _fail(self, reason: str) -> None:
        self.errors += 1
        self._release()
        self._failed.set()
        self._set(False, reason)

    async def open(self) -> None:
        self._open_fd()

    async def run(self) -> None:
        backoff = BACKOFF_MIN_S
        while not self._closed.is_set():
            if self._fd is None and self._given_fd is None and self._open_fd():
                backoff = BACKOFF_MIN_S
                if self.opens > 1:
                    log.info("mavlink_serial_reopened", path=self.path, opens=self.opens)
            if self._fd is not None:
                waiters = [asyncio.ensure_future(self._failed.wait()),
                           asyncio.ensure_future(self._closed.wait())]
                try:
                    await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    for w in waiters:
                        w.cancel()
                continue
            if self._given_fd is not None:  # a wrapped descriptor that failed stays down
                await self._closed.wait()
                return
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(backoff):
                    await self._closed.wait()
            backoff = min(BACKOFF_MAX_S, backoff * 2)

    def send(self, data: bytes) -> bool:
        fd = self._fd
        if fd is None or len(self._out) + len(data) > MAX_WRITE_BUFFER:
            self.dropped += 1
            return False
        if self._out:
            self._out += data
        else:
            try:
                n = os.write(fd, data)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    n = 0
                else:
                    self._fail(exc.strerror or str(exc))
                    self.dropped += 1
                    return False
            if n < len(data):
                self._out += data[n:]
                asyncio.get_running_loop().add_writer(fd, self._writable)
        self.tx_bytes += len(data)
        return True

    def close(self) -> None:
        super().close()
        self._release()
        self._set(False, "closed")

    def describe(self) -> str:
        return f"serial {self.path or f'fd {self._given_fd}'}" + (
            f" @ {self.baud}" if self.baud else "")
