"""The control socket of an in-process daemon: services, scheduled starts, bad requests, ctl.

Each daemon here is a real :class:`swarmd.daemon.Daemon` on the test's event loop, with a
``memory://`` transport, a ``sim://`` vehicle, a real Unix control socket and a real MCAP
recording in ``tmp_path``; requests go through :func:`swarmd.control.request` or a raw socket.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import stat
import sys
import tempfile
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import pytest

from swarmd.config import build_config
from swarmd.control import MAX_REQUEST, request
from swarmd.core.generators import thesis_preset
from swarmd.core.mission import mission_to_toml
from swarmd.daemon import Daemon
from swarmd.recorder import read_messages

pytestmark = pytest.mark.timeout(60)

TIME_SCALE = 4.0  # scaled seconds per real second: a 2 s scaled wait is 0.5 s of real time

SUCCESS, ESCALATION, ALREADY_DONE, FAILURE = 0, 1, 2, 3


async def poll(cond: Callable[[], Awaitable[Any]], what: str = "condition",
                   limit_s: float = 10.0) -> Any:
    """Poll ``cond`` until it returns something truthy; fail after ``limit_s`` real seconds."""
    try:
        async with asyncio.timeout(limit_s):
            while not (value := await cond()):  # noqa: ASYNC110 - polls state in another task
                await asyncio.sleep(0.02)
            return value
    except TimeoutError:
        raise AssertionError(f"timed out after {limit_s} s waiting for {what}") from None


@pytest.fixture
def sock_dir() -> Any:
    """A short folder for Unix sockets (sun_path is limited to ~108 bytes)."""
    d = Path(tempfile.mkdtemp(prefix="sw"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


DaemonFactory = Callable[..., contextlib.AbstractAsyncContextManager[Daemon]]


@pytest.fixture
def daemon_factory(tmp_path: Path, sock_dir: Path) -> DaemonFactory:
    """``async with make(vehicle=..., safety=...) as d``: a running daemon, stopped on exit."""
    mission = tmp_path / "mission.toml"
    mission.write_text(mission_to_toml(thesis_preset()))

    @contextlib.asynccontextmanager
    async def make(drone: str = "drone1", vehicle: str = "sim://?rate=50",
                   **sections: dict[str, Any]) -> AsyncIterator[Daemon]:
        raw: dict[str, Any] = {
            "drone": {"id": drone, "mission": str(mission)},
            "transport": {"url": f"memory://ctl-{uuid.uuid4().hex}"},
            "vehicle": {"url": vehicle},
            "tick": {"time_scale": TIME_SCALE},
            "recording": {"path": str(tmp_path / f"{drone}-{uuid.uuid4().hex[:6]}.mcap")},
            "control": {"socket": str(sock_dir / f"{drone}.sock")},
        }
        for name, values in sections.items():
            raw.setdefault(name, {}).update(values)
        cfg = build_config(raw, source="test_control", base_dir=str(tmp_path), env={})
        daemon = Daemon(cfg)
        task = asyncio.create_task(daemon.run())
        try:
            async def ready() -> bool:
                if task.done():
                    task.result()  # raises what ended it
                    raise AssertionError("daemon ended before it was ready")
                return daemon.ready.is_set() and daemon.pose is not None

            await poll(ready, what="daemon ready with a pose")
            yield daemon
        finally:
            daemon.stop.set()
            assert await asyncio.wait_for(task, 10.0) == 0

    return make


async def call(d: Daemon, op: str, service: str | None = None, **extra: Any) -> dict[str, Any]:
    req: dict[str, Any] = {"op": op, **({"service": service} if service else {}), **extra}
    return await request(d.socket_path, req)


async def mode_of(d: Daemon) -> str:
    st = await call(d, "status")
    return str(st["mode"])


def recorded(path: str | Path, channel: str) -> list[tuple[int, dict[str, Any]]]:
    return [(t, m) for ch, t, m in read_messages(path) if ch == channel]


# ------------------------------------------------------------------------- the services
async def test_service_sequence(daemon_factory: DaemonFactory) -> None:
    """start trajectory, start consensus, start consensus, stop consensus, stop consensus answer
    SUCCESS, ESCALATION, ALREADY_DONE, SUCCESS (idle), ALREADY_DONE through the socket."""
    async with daemon_factory() as d:
        steps = [("start", "trajectory", SUCCESS, "trajectory"),
                 ("start", "consensus", ESCALATION, "consensus"),
                 ("start", "consensus", ALREADY_DONE, "consensus"),
                 ("stop", "consensus", SUCCESS, "idle"),
                 ("stop", "consensus", ALREADY_DONE, "idle")]
        for op, service, code, mode in steps:
            r = await call(d, op, service)
            assert r["exit_code"] == code, (op, service, r)
            assert r["success"] is True, r
            assert r["mode"] == mode, r
            assert r["reason"], r
            assert await mode_of(d) == mode
        path = d.recorder.path if d.recorder else ""
    ctl = recorded(path, "/control")
    assert [(m["request"]["cmd"], m["request"]["service"], m["reply"]["exit_code"])
            for _, m in ctl] == [(op, s, c) for op, s, c, _ in steps]
    modes = [m["mode"] for _, m in recorded(path, "/mode")]
    assert modes == ["trajectory", "consensus", "idle"]


# (call, mode before) -> (exit code, mode after); swarmd/core/modes.py's table
TABLE = {
    (("start", "trajectory"), "idle"): (SUCCESS, "trajectory"),
    (("start", "trajectory"), "trajectory"): (ALREADY_DONE, "trajectory"),
    (("start", "trajectory"), "consensus"): (ALREADY_DONE, "consensus"),
    (("stop", "trajectory"), "idle"): (ALREADY_DONE, "idle"),
    (("stop", "trajectory"), "trajectory"): (SUCCESS, "idle"),
    (("stop", "trajectory"), "consensus"): (SUCCESS, "idle"),
    (("start", "consensus"), "idle"): (SUCCESS, "consensus"),
    (("start", "consensus"), "trajectory"): (ESCALATION, "consensus"),
    (("start", "consensus"), "consensus"): (ALREADY_DONE, "consensus"),
    (("stop", "consensus"), "idle"): (ALREADY_DONE, "idle"),
    (("stop", "consensus"), "trajectory"): (SUCCESS, "idle"),
    (("stop", "consensus"), "consensus"): (SUCCESS, "idle"),
}


async def test_whole_transition_table(daemon_factory: DaemonFactory) -> None:
    """Every start/stop of each service from each mode gives the table's exit code and mode."""
    async with daemon_factory() as d:
        for ((op, service), before), (code, after) in TABLE.items():
            if before != "idle":
                r = await call(d, "start", before)
                assert r["exit_code"] == SUCCESS, r
            assert await mode_of(d) == before
            r = await call(d, op, service)
            assert (r["exit_code"], r["mode"]) == (code, after), (op, service, before, r)
            assert r["success"] is True
            assert await mode_of(d) == after
            await call(d, "stop", "trajectory")  # back to idle
            assert await mode_of(d) == "idle"


async def test_start_far_from_the_start_pose_fails(daemon_factory: DaemonFactory) -> None:
    """A start while the drone is farther than safety.max_start_distance_m from its start pose
    answers FAILURE with the distance in the reason, and changes nothing."""
    noisy = "sim://?rate=50&noise=2&seed=1"  # poses ~2 m off the true, hovering position
    async with daemon_factory(vehicle=noisy, safety={"max_start_distance_m": 0.01}) as d:
        for service in ("trajectory", "consensus"):
            r = await call(d, "start", service)
            assert r["success"] is False, r
            assert r["exit_code"] == FAILURE, r
            assert "max_start_distance_m" in r["reason"], r
            assert " m from its trajectory's start" in r["reason"], r
            assert await mode_of(d) == "idle"
        # a scheduled start is checked when asked, and refused at once
        at = d.clock.wall() + 5.0
        r = await call(d, "start", "consensus", at=at)
        assert r["exit_code"] == FAILURE, r
        st = await call(d, "status")
        assert st["pending_start"] is None
        assert st["mode"] == "idle"


async def test_start_at_a_future_time(daemon_factory: DaemonFactory) -> None:
    """`start consensus --at T` answers at once and leaves the mode alone until T, then switches
    within a tick of T."""
    async with daemon_factory() as d:
        at = d.clock.wall() + 2.0  # scaled seconds: 0.5 s of real time
        r = await call(d, "start", "consensus", at=at)
        assert (r["success"], r["exit_code"], r["mode"]) == (True, SUCCESS, "idle"), r
        assert "scheduled" in r["reason"]
        polls_before = 0
        while True:
            now = d.clock.wall()
            st = await call(d, "status")
            if st["mode"] != "idle":
                break
            if now < at - 0.1:  # clearly before T (the status came after `now`)
                polls_before += 1
                assert st["pending_start"] == {"service": "consensus", "at": at}
            assert d.clock.wall() < at + 1.0, "the scheduled start did not happen"
            await asyncio.sleep(0.02)
        assert st["mode"] == "consensus"
        assert d.clock.wall() >= at
        assert st["pending_start"] is None
        assert polls_before >= 3  # the mode really was polled while still idle
        path = d.recorder.path if d.recorder else ""
    changes = recorded(path, "/mode")
    assert [m["mode"] for _, m in changes] == ["consensus"]
    t_change = changes[0][0] / 1e9
    assert at <= t_change <= at + d.period + 0.5, (t_change - at)
    assert "scheduled" in changes[0][1]["reason"]


async def test_stop_cancels_a_scheduled_start(daemon_factory: DaemonFactory) -> None:
    """A stop before the scheduled time cancels the pending start: the mode stays idle past T."""
    async with daemon_factory() as d:
        at = d.clock.wall() + 1.0
        assert (await call(d, "start", "trajectory", at=at))["exit_code"] == SUCCESS
        await call(d, "stop", "trajectory")
        st = await call(d, "status")
        assert st["pending_start"] is None
        await poll(lambda: asyncio.sleep(0, d.clock.wall() > at + 1.0), what="T passed")
        assert await mode_of(d) == "idle"


# ------------------------------------------------------------------------- the socket
async def test_socket_is_owner_only(daemon_factory: DaemonFactory) -> None:
    """The control socket is created with mode 0600, and removed when the daemon stops."""
    async with daemon_factory() as d:
        st = os.stat(d.socket_path)
        assert stat.S_ISSOCK(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == 0o600
        path = d.socket_path
    assert not path.exists()


async def raw_exchange(path: Path, data: bytes) -> bytes:
    reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
    try:
        writer.write(data)
        await writer.drain()
        if writer.can_write_eof():
            writer.write_eof()
        return await asyncio.wait_for(reader.read(), 10.0)
    finally:
        writer.close()
        with contextlib.suppress(ConnectionError):
            await writer.wait_closed()


MALFORMED = [
    b"this is not json\n",
    b"[1, 2, 3]\n",
    b'{"op": "fly"}\n',
    b'{"service": "consensus"}\n',
    b'{"op": "start", "service": "warp"}\n',
    b'{"op": "start", "service": "consensus", "at": "soon"}\n',
    b'{"op": "start", "service": "consensus", "at": true}\n',
    b"\xff\xfe garbage \x00\n",
    b"\n",
    b'{"op": "start", "service": "consensus", "pad": "' + b"x" * MAX_REQUEST + b'"}\n',
]


@pytest.mark.parametrize("line", MALFORMED, ids=range(len(MALFORMED)))
async def test_malformed_request_gets_a_failure_reply(daemon_factory: DaemonFactory,
                                                      line: bytes) -> None:
    """A malformed request line is answered FAILURE with a reason, changes nothing, and the
    daemon goes on serving."""
    async with daemon_factory() as d:
        raw = await raw_exchange(d.socket_path, line)
        reply = json.loads(raw)
        assert reply["success"] is False
        assert reply["exit_code"] == FAILURE
        assert reply["reason"]
        st = await call(d, "status")
        assert st["mode"] == "idle"
        assert (await call(d, "start", "trajectory"))["exit_code"] == SUCCESS


async def test_oversized_request_line_gets_a_failure_reply(
        daemon_factory: DaemonFactory) -> None:
    """A request line far beyond the limit is answered FAILURE, and the daemon goes on."""
    async with daemon_factory() as d:
        raw = await raw_exchange(d.socket_path, b"{" + b" " * (4 * MAX_REQUEST) + b"}\n")
        assert (await call(d, "status"))["success"] is True  # alive, whatever the reply
        reply = json.loads(raw)
        assert reply["success"] is False
        assert reply["exit_code"] == FAILURE
        assert "too long" in reply["reason"]


async def test_a_silent_client_does_not_block_others(daemon_factory: DaemonFactory) -> None:
    """A client that connects and sends nothing does not keep other clients from being served."""
    async with daemon_factory() as d:
        _, writer = await asyncio.open_unix_connection(str(d.socket_path))
        try:
            st = await asyncio.wait_for(call(d, "status"), 2.0)
            assert st["success"] is True
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError):
                await writer.wait_closed()


# ------------------------------------------------------------------------- swarmd ctl
async def ctl(sock: Path | str, *args: str) -> tuple[int, str, str]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "swarmd.cli", "ctl", "--socket", str(sock), *args,
        stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 30.0)
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


async def test_ctl_exit_status_is_the_reply_exit_code(daemon_factory: DaemonFactory,
                                                      sock_dir: Path) -> None:
    """`swarmd ctl` exits with the reply's exit code (0, 1, 2, 3), and 4 without a daemon."""
    async with daemon_factory() as d:
        for args, code in [(("start", "trajectory"), SUCCESS),
                           (("start", "consensus"), ESCALATION),
                           (("start", "consensus"), ALREADY_DONE),
                           (("stop", "consensus"), SUCCESS),
                           (("stop", "consensus"), ALREADY_DONE),
                           (("status",), SUCCESS)]:
            rc, out, err = await ctl(d.socket_path, *args)
            assert rc == code, (args, rc, out, err)
        rc, out, _ = await ctl(d.socket_path, "--json", "status")
        assert rc == 0
        assert json.loads(out)["drone"] == "drone1"
    noisy = "sim://?rate=50&noise=2&seed=1"
    async with daemon_factory(drone="drone2", vehicle=noisy,
                              safety={"max_start_distance_m": 0.01}) as d:
        rc, out, _ = await ctl(d.socket_path, "start", "trajectory")
        assert rc == FAILURE, out
        assert "max_start_distance_m" in out
    rc, _, err = await ctl(sock_dir / "nobody.sock", "status")
    assert rc == 4
    assert "nobody.sock" in err


async def test_ctl_disturb_exits_zero_on_success(daemon_factory: DaemonFactory) -> None:
    """`swarmd ctl disturb` exits 0 when the sim vehicle accepts it and 3 when it refuses."""
    async with daemon_factory() as d:
        rc, out, _ = await ctl(d.socket_path, "disturb", "stop", "--for", "1")
        assert rc == FAILURE, out  # the mission has not started
        await call(d, "start", "trajectory")
        rc, out, _ = await ctl(d.socket_path, "disturb", "stop", "--for", "1")
        assert rc == 0, out


async def test_stop_before_a_scheduled_start_answers_success(daemon_factory: DaemonFactory) -> None:
    """A stop before a scheduled start answers SUCCESS and the start never happens."""
    async with daemon_factory() as d:
        at = d.clock.wall() + 3600.0
        assert (await call(d, "start", "consensus", at=at))["exit_code"] == SUCCESS
        reply = await call(d, "stop", "consensus")
        assert reply["exit_code"] == SUCCESS and "cancel" in reply["reason"]
        st = await call(d, "status")
        assert st["pending_start"] is None and st["mode"] == "idle"


@pytest.mark.parametrize("at", ["NaN", "Infinity"])
async def test_non_finite_start_time_is_refused(daemon_factory: DaemonFactory, at: str) -> None:
    """A start 'at' NaN or Infinity is a bad request (FAILURE), not a start now or never."""
    async with daemon_factory() as d:
        raw = await raw_exchange(d.socket_path,
                                 b'{"op": "start", "service": "consensus", "at": ' +
                                 at.encode() + b"}\n")
        reply = json.loads(raw)
        assert reply["exit_code"] == FAILURE and "finite" in reply["reason"]
        assert (await call(d, "status"))["mode"] == "idle"


async def test_ctl_status_accepts_json_after_the_action(daemon_factory: DaemonFactory) -> None:
    """`swarmd ctl -s S status --json` prints the raw reply as JSON."""
    async with daemon_factory() as d:
        rc, out, _ = await ctl(d.socket_path, "status", "--json")
        assert rc == SUCCESS
        assert json.loads(out)["drone"] == d.cfg.drone.id
