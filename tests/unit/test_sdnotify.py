"""sd_notify: the datagrams systemd would receive, on a real Unix datagram socket."""

from __future__ import annotations

import asyncio
import itertools
import os
import shutil
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from swarmd.config import build_config
from swarmd.core.generators import thesis_preset
from swarmd.core.mission import mission_to_toml
from swarmd.daemon import Daemon
from swarmd.sdnotify import Notifier, notify_address, watchdog_interval

pytestmark = pytest.mark.timeout(30)


class FakeSystemd:
    """A bound AF_UNIX datagram socket standing in for systemd's notification socket."""

    def __init__(self, address: str, env_value: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.setblocking(False)
        self.env_value = env_value

    def messages(self) -> list[str]:
        out = []
        while True:
            try:
                out.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fake_systemd() -> Iterator[FakeSystemd]:
    """A fake NOTIFY_SOCKET at a filesystem path (short: sun_path is ~108 bytes)."""
    d = tempfile.mkdtemp(prefix="sd")
    path = os.path.join(d, "notify")
    fs = FakeSystemd(path, path)
    yield fs
    fs.close()
    shutil.rmtree(d, ignore_errors=True)


class StepClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.mark.parametrize(("value", "expected"), [
    (None, None), ("", None), ("/run/systemd/notify", "/run/systemd/notify"),
    ("@abstract/name", "\0abstract/name"), ("vsock:2:1234", None), ("relative", None),
])
def test_notify_address(value: str | None, expected: str | None) -> None:
    """NOTIFY_SOCKET is a path, or an abstract name after '@'; anything else is not spoken."""
    assert notify_address(value) == expected


@pytest.mark.parametrize(("env", "expected"), [
    ({}, None), ({"WATCHDOG_USEC": "5000000"}, 2.5), ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "x"}, None), ({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}, None),
    ({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "4242"}, 0.5),
    ({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "?"}, None),
])
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    """The ping interval is half of WATCHDOG_USEC, and only for the process WATCHDOG_PID names."""
    assert watchdog_interval(env, 4242) == expected


def test_unset_notify_socket_sends_nothing() -> None:
    """Without NOTIFY_SOCKET every call returns False and no socket is ever opened."""
    n = Notifier({"WATCHDOG_USEC": "1000"})
    assert not n.enabled and n.watchdog_s is None
    assert not n.ready("x") and not n.status("x") and not n.watchdog() and not n.stopping()
    assert n._sock is None and n.sent == 0


def test_messages_arrive_in_order(fake_systemd: FakeSystemd) -> None:
    """READY, STATUS and STOPPING arrive as one datagram each, in the order sent, one line per
    key, with a multi-line status folded onto one line."""
    n = Notifier({"NOTIFY_SOCKET": fake_systemd.env_value})
    assert n.ready("up")
    assert n.status("mode idle\ngamma 0.00")
    assert n.stopping()
    n.close()
    assert fake_systemd.messages() == ["READY=1\nSTATUS=up", "STATUS=mode idle gamma 0.00",
                                       "STOPPING=1"]


def test_abstract_socket() -> None:
    """An abstract NOTIFY_SOCKET ('@name') receives the datagrams too."""
    name = f"swarmd-test-{uuid.uuid4().hex}"
    fs = FakeSystemd("\0" + name, "@" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": fs.env_value})
        assert n.ready()
        n.close()
        assert fs.messages() == ["READY=1"]
    finally:
        fs.close()


def test_watchdog_is_paced_at_half_the_timeout(fake_systemd: FakeSystemd) -> None:
    """With WATCHDOG_USEC=1 s, calls from every tick send WATCHDOG=1 at most every 0.5 s."""
    clock = StepClock()
    n = Notifier({"NOTIFY_SOCKET": fake_systemd.env_value, "WATCHDOG_USEC": "1000000"},
                 monotonic=clock)
    sent = []
    for _ in range(32):  # 2 s of 16 Hz ticks (1/16 s: exact in binary)
        sent.append(n.watchdog())
        clock.t += 0.0625
    n.close()
    assert [i for i, s in enumerate(sent) if s] == [0, 8, 16, 24]
    assert fake_systemd.messages() == ["WATCHDOG=1"] * 4


def test_a_vanished_socket_is_counted_not_raised(fake_systemd: FakeSystemd) -> None:
    """When systemd's socket is gone, sends fail quietly and are counted."""
    n = Notifier({"NOTIFY_SOCKET": fake_systemd.env_value})
    fake_systemd.close()
    os.unlink(fake_systemd.env_value)
    assert not n.ready() and not n.status("x")
    n.close()
    assert n.errors == 2 and n.sent == 0 and "FileNotFoundError" in n.last_error


# ------------------------------------------------------------------ in a daemon
def _daemon(tmp_path: Path, sock_dir: Path, notifier: Notifier) -> Daemon:
    mission = tmp_path / "mission.toml"
    mission.write_text(mission_to_toml(thesis_preset()))
    raw: dict[str, Any] = {
        "drone": {"id": "drone1", "mission": str(mission)},
        "transport": {"url": f"memory://sd-{uuid.uuid4().hex}"},
        "vehicle": {"url": "sim://?rate=50"},
        "tick": {"rate_hz": 50.0, "time_scale": 5.0},
        "recording": {"enabled": False},
        "control": {"socket": str(sock_dir / "d.sock")},
    }
    return Daemon(build_config(raw, source="test_sdnotify", base_dir=str(tmp_path), env={}),
                  notifier=notifier)


async def _until(cond: Any, what: str, limit_s: float = 10.0) -> None:
    async with asyncio.timeout(limit_s):
        while not cond():  # noqa: ASYNC110 - polls state another task changes
            await asyncio.sleep(0.01)


async def test_daemon_stalled_tick_stops_the_watchdog(tmp_path: Path,
                                                      fake_systemd: FakeSystemd) -> None:
    """A daemon sends READY, then WATCHDOG from its tick every WATCHDOG_USEC/2; when the tick
    task stalls (the event loop still running, STATUS still sent) the pings stop, and STOPPING
    comes last."""
    sock_dir = Path(tempfile.mkdtemp(prefix="sw"))
    n = Notifier({"NOTIFY_SOCKET": fake_systemd.env_value, "WATCHDOG_USEC": "200000"})
    d = _daemon(tmp_path, sock_dir, n)
    stall = asyncio.Event()
    real_tick = d.tick

    def tick(now: float, lateness: float) -> None:
        real_tick(now, lateness)
        if stall.is_set():
            # stall the tick task, not the loop: its next sleep never ends (the status loop
            # sleeps with clock.sleep, untouched)
            d.clock.sleep_until = _forever  # type: ignore[method-assign]

    d.tick = tick  # type: ignore[method-assign]
    got: list[tuple[float, str]] = []

    def drain() -> None:
        got.extend((time.monotonic(), m) for m in fake_systemd.messages())

    task = asyncio.create_task(d.run())
    try:
        await _until(lambda: (drain(), sum(m == "WATCHDOG=1" for _, m in got) >= 5)[1],
                     "five watchdog pings")
        stall.set()
        t_stall = time.monotonic()
        await _until(lambda: (drain(), sum(m.startswith("STATUS=") for t, m in got
                                           if t > t_stall + 0.3) >= 2)[1],
                     "STATUS still sent after the stall")
        drain()
    finally:
        d.stop.set()
        assert await asyncio.wait_for(task, 10.0) == 0
        shutil.rmtree(sock_dir, ignore_errors=True)
    drain()
    kinds = [m.split("=", 1)[0] for _, m in got]
    assert kinds[0] == "READY" and kinds[-1] == "STOPPING", kinds
    pings = [t for t, m in got if m == "WATCHDOG=1"]
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    assert all(0.08 <= g <= 0.3 for g in gaps), gaps  # 0.1 s apart, give or take a tick
    # after the stall: at most the one ping that was already due, and none after it
    assert len([t for t in pings if t > t_stall]) <= 1, (pings, t_stall)
    assert got[-1][0] - t_stall > 0.5  # ... over more than five ping intervals



async def _forever(mono_deadline: float) -> None:
    await asyncio.Event().wait()
