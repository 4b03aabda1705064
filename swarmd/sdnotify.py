"""The systemd notification protocol (``sd_notify``), spoken directly: no dependency.

systemd passes ``NOTIFY_SOCKET`` to a ``Type=notify`` service: the path of a Unix datagram
socket, or an abstract one when it starts with ``@``. A message is one datagram of
newline-separated ``KEY=VALUE`` lines. The daemon sends

    READY=1       once its transport, vehicle and control socket are up
    WATCHDOG=1    every WATCHDOG_USEC / 2, *from the tick*: a stalled tick stops the pings and
                  systemd restarts the service after WatchdogSec (``Restart=on-failure``)
    STATUS=...    a one-line human summary (mode, gamma, ticks), shown by ``systemctl status``
    STOPPING=1    when it begins to shut down

When ``NOTIFY_SOCKET`` is unset (not under systemd), :class:`Notifier` is disabled and every
method returns at once without a system call. ``WATCHDOG_USEC`` is honoured only when
``WATCHDOG_PID`` is unset or names this process, as ``sd_watchdog_enabled(3)`` specifies.
Sending never blocks and never raises: the socket is non-blocking, and a failed send (systemd
gone, a full queue) is counted in :attr:`Notifier.errors` and otherwise ignored.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["Notifier", "notify_address", "watchdog_interval"]


def notify_address(value: str | None) -> str | None:
    """The ``sendto`` address for a ``NOTIFY_SOCKET`` value: a filesystem path as it is, an
    abstract name (``@name``) with a leading NUL; None when unset or of a kind we do not speak
    (systemd also knows ``vsock:`` addresses, for virtual machines)."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def watchdog_interval(env: Mapping[str, str], pid: int) -> float | None:
    """The ping interval in seconds (half of ``WATCHDOG_USEC``), or None when the watchdog is
    off, meant for another process (``WATCHDOG_PID``) or malformed."""
    usec = env.get("WATCHDOG_USEC", "")
    wpid = env.get("WATCHDOG_PID", "")
    if wpid:
        try:
            if int(wpid) != pid:
                return None
        except ValueError:
            return None
    try:
        n = int(usec)
    except ValueError:
        return None
    if n <= 0:
        return None
    return n / 2e6


class Notifier:
    """One service's notifications to systemd (see the module docstring).

    ``monotonic`` is the real (unscaled) clock the watchdog is paced by: systemd's watchdog
    runs on real time whatever the daemon's simulated time scale.
    """

    def __init__(self, env: Mapping[str, str] | None = None, *,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if env is None else env
        self.address = notify_address(env.get("NOTIFY_SOCKET"))
        self.watchdog_s = watchdog_interval(env, os.getpid()) if self.address else None
        self._mono = monotonic
        self._next_ping = -float("inf")
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0
        self.last_error = ""

    @property
    def enabled(self) -> bool:
        """True when running under systemd (``NOTIFY_SOCKET`` set to an address we speak)."""
        return self.address is not None

    def notify(self, *lines: str) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines; True if it went out. Never raises."""
        if self.address is None:
            return False
        data = "\n".join(lines).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX,
                                           socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(data, self.address)
        except OSError as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """READY=1 (with a STATUS line when given)."""
        return self.notify("READY=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def status(self, text: str) -> bool:
        """STATUS=text: the line ``systemctl status`` shows."""
        return self.notify(f"STATUS={_one_line(text)}")

    def stopping(self, status: str = "") -> bool:
        """STOPPING=1 (with a STATUS line when given)."""
        return self.notify("STOPPING=1", *((f"STATUS={_one_line(status)}",) if status else ()))

    def watchdog(self) -> bool:
        """Called from every tick: WATCHDOG=1 once per interval, otherwise only a clock read and
        a comparison. True when a ping was sent."""
        interval = self.watchdog_s
        if interval is None:
            return False
        now = self._mono()
        if now < self._next_ping:
            return False
        self._next_ping = now + interval
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _one_line(text: str) -> str:
    return " ".join(text.split())
