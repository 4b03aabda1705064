"""The MAVLink plugin against the simulated autopilot, over real UDP, TCP and pty links.

Both run in the test's event loop on a scaled clock (:data:`SCALE`), so a procedure that takes
seconds of autopilot time takes a fraction of that here. Every wait polls a condition under a
deadline; nothing relies on a fixed sleep.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.clock import Clock
from swarmd.core.safety import Fence
from swarmd.plugins.base import Setpoint, VehicleContext, open_vehicle
from swarmd.plugins.mavlink import MavlinkVehicle
from swarmd.plugins.mavlink_proto import SETPOINT_TYPE_MASK, Codec, command_long, heartbeat
from swarmd.schemas import CATALOGUE, validate
from swarmd.sim.autopilot import SimAutopilot

pytestmark = pytest.mark.timeout(60)

SCALE = 5.0
START_ENU = (1.0, 2.0, 1.5, 0.0)  # the trajectory's start (x east, y north, z up, yaw)


async def until(cond: Callable[[], Any], limit: float, what: str) -> Any:
    """Poll ``cond`` every 10 ms until truthy, or fail after ``limit`` real seconds."""
    deadline = time.monotonic() + limit
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {limit:g} s waiting for {what}")
        await asyncio.sleep(0.01)


class Recorded:
    """A VehicleContext.record that keeps every /mavlink payload."""

    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []

    def __call__(self, channel: str, t_ns: int, payload: Any) -> None:
        assert channel == "/mavlink"
        self.items.append(dict(payload))

    def types(self, direction: str) -> set[str]:
        return {p["msg_type"] for p in self.items if p["direction"] == direction}


@contextlib.asynccontextmanager
async def running(*parts: Any) -> AsyncIterator[None]:
    """Enter every part, run each one's ``run()``, and cancel and close them afterwards."""
    async with contextlib.AsyncExitStack() as stack:
        for p in parts:
            await stack.enter_async_context(p)
        tasks = [asyncio.create_task(p.run()) for p in parts]
        try:
            yield
        finally:
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t


def free_port(kind: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else
                       socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def autopilot(flavour: str, clock: Clock, listen: str = "udp://127.0.0.1:0",
              **kw: Any) -> SimAutopilot:
    """A simulated autopilot on a known port (port 0: a free one, chosen now, so URLs can be
    written before it is opened)."""
    if listen.endswith(":0"):
        kind = listen.partition(":")[0]
        listen = f"{listen[:-2]}:{free_port(kind)}"
    kw.setdefault("ekf_delay", 1.0)
    kw.setdefault("start", (2.0, 1.0, 0.0))  # N, E, D: below START_ENU
    ap = SimAutopilot.from_listen(flavour, listen, clock=clock, **kw)
    ap.link.port = int(listen.rpartition(":")[2])  # type: ignore[attr-defined]
    return ap


def plugin(url: str, clock: Clock, rec: Recorded | None = None,
           fence: Fence | None = None) -> MavlinkVehicle:
    ctx = VehicleContext("d1", "ENU", START_ENU, clock, record=rec or Recorded(),
                         fence=fence or Fence())
    v = open_vehicle(url, ctx)
    assert isinstance(v, MavlinkVehicle)
    return v


def udp_url(ap: SimAutopilot, query: str = "") -> str:
    return f"mavlink+udp://127.0.0.1:0?peer=127.0.0.1:{ap.port}" + (f"&{query}" if query else "")


async def test_px4_procedure_streams_then_offboards_arms_and_climbs_over_udp() -> None:
    """PX4 over UDP: the plugin streams setpoints, switches to OFFBOARD, arms and climbs to the
    start altitude, and its setpoints are LOCAL_NED with the position+velocity+yaw type_mask."""
    clock = Clock(SCALE)
    rec = Recorded()
    ap = autopilot("px4", clock)
    v = plugin(udp_url(ap, "offboard=px4&arm=true&takeoff=true"), clock, rec)
    async with running(ap, v):
        await until(lambda: v.ready_reason() is None, 15, "the vehicle ready")
        assert ap.mode == "OFFBOARD" and ap.armed
        assert v.state.mode == "OFFBOARD" and v.state.armed and v.state.flavour == "px4"
        # OFFBOARD was asked only after a second of setpoints
        t_mode = next(t for t, what in ap.events if what.endswith("-> OFFBOARD"))
        assert t_mode - ap.sp_times[0] >= 1.0
        pose = v._latest
        assert pose is not None and abs(pose.z - START_ENU[2]) <= 0.15
        v.send_setpoint(Setpoint(1.5, 2.5, 1.6, math.pi / 2, 0.2, 0.1, 0.05, 0.0))
        await until(lambda: ap.last_target and ap.last_target["x"] == pytest.approx(2.5),
                    5, "the setpoint at the autopilot")
        t = ap.last_target
        assert t is not None
        assert t["frame"] == mav.MAV_FRAME_LOCAL_NED and t["type_mask"] == SETPOINT_TYPE_MASK
        assert (t["x"], t["y"], t["z"]) == pytest.approx((2.5, 1.5, -1.6))  # ENU -> NED
        assert (t["vx"], t["vy"], t["vz"]) == pytest.approx((0.1, 0.2, -0.05))
        assert t["yaw"] == pytest.approx(0.0, abs=1e-6)  # ENU north = NED 0
    for p in rec.items:
        validate(p, CATALOGUE["/mavlink"].schema)
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "COMMAND_ACK"} <= rec.types("rx")
    assert {"HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"} <= rec.types("tx")


async def test_ardupilot_procedure_waits_for_ekf_guides_arms_and_takes_off_over_tcp() -> None:
    """ArduPilot over TCP: the plugin waits for a usable EKF, sets GUIDED, arms, takes off with
    NAV_TAKEOFF, and streams position targets only once airborne."""
    clock = Clock(SCALE)
    ap = autopilot("ardupilot", clock, "tcp://127.0.0.1:0", ekf_delay=2.0)
    v = plugin(f"mavlink+tcp://127.0.0.1:{ap.port}?offboard=ardupilot&arm=true&takeoff=true",
               clock)
    async with running(ap, v):
        await until(lambda: v.ready_reason() is None, 20, "the vehicle ready")
        await until(lambda: ap.airborne, 5, "the autopilot's takeoff complete")
        assert ap.mode == "GUIDED" and ap.armed
        t_ekf = ap.t_boot + ap.ekf_delay
        t_guided = next(t for t, what in ap.events if what.endswith("-> GUIDED"))
        t_takeoff = next(t for t, what in ap.events if what.startswith("takeoff to"))
        assert t_guided >= t_ekf
        assert not ap.sp_times or ap.sp_times[0] > t_takeoff  # nothing streamed before
        assert abs(-float(ap.model.p[0][2]) - START_ENU[2]) <= 0.2
        await until(lambda: ap.targets_followed > 3, 5, "position targets followed")


async def test_refusals_of_the_simulated_autopilots() -> None:
    """PX4 refuses OFFBOARD without a setpoint stream; ArduPilot refuses GUIDED and arming
    before its EKF is ready and ignores position targets while on the ground."""
    clock = Clock(SCALE)
    px4 = autopilot("px4", clock, ekf_delay=0.0)
    ardu = autopilot("ardupilot", clock, ekf_delay=30.0)
    got: list[Any] = []
    from swarmd.plugins.mavlink_io import UdpLink

    codec = Codec(1, 191)
    link = UdpLink("127.0.0.1", 0, lambda d, s: got.extend(codec.parse(d, s)),
                   lambda c, r: None)
    await link.open()

    async def ask(ap: SimAutopilot, cmd: int, *params: float) -> int:
        link.peer = ("127.0.0.1", ap.port)
        got.clear()
        link.send(codec.pack(command_long(1, 1, cmd, params)))
        acks = await until(lambda: [m for m in got if m.get_type() == "COMMAND_ACK"], 5,
                           "COMMAND_ACK")
        return int(acks[0].result)

    try:
        async with running(px4, ardu):
            assert await ask(px4, mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == \
                mav.MAV_RESULT_TEMPORARILY_REJECTED
            assert px4.mode != "OFFBOARD"
            assert await ask(ardu, mav.MAV_CMD_DO_SET_MODE, 1, 4, 0) == mav.MAV_RESULT_FAILED
            assert await ask(ardu, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_FAILED
            assert not ardu.armed and ardu.mode == "STABILIZE"
            assert await ask(ardu, 12345) == mav.MAV_RESULT_UNSUPPORTED
            from swarmd.plugins.mavlink_proto import NedSetpoint, setpoint_message

            link.send(codec.pack(setpoint_message(NedSetpoint(0, 0, -5, 0, 0, 0, 0), 0, 1, 1)))
            await until(lambda: ardu.targets_ignored == 1, 5, "the target counted as ignored")
            assert ardu.targets_followed == 0 and float(ardu.model.p[0][2]) == 0.0
    finally:
        link.close()


async def test_a_procedure_that_cannot_finish_fails_explicitly() -> None:
    """When ArduPilot's EKF never becomes usable, the procedure fails with that reason, which
    becomes the vehicle's ready_reason, and nothing is armed."""
    clock = Clock(SCALE)
    ap = autopilot("ardupilot", clock, ekf_delay=1000.0)
    v = plugin(udp_url(ap, "offboard=auto&arm=true&ekf_timeout=2"), clock)
    async with running(ap, v):
        await until(lambda: v.procedure == "failed", 10, "the procedure failed")
        why = v.ready_reason()
        assert why is not None and "EKF" in why
        assert v.state.extra["procedure"] == "failed"
        assert not ap.armed and ap.mode == "STABILIZE"


async def test_the_default_url_never_arms_or_switches_modes() -> None:
    """Without offboard/arm/takeoff in the URL the plugin only asks for messages and streams
    setpoints: the vehicle stays disarmed in its mode, and a start is refused."""
    clock = Clock(SCALE)
    ap = autopilot("px4", clock, ekf_delay=0.0)
    v = plugin(udp_url(ap), clock)
    async with running(ap, v):
        await until(lambda: v._latest is not None and len(ap.sp_times) > 20, 10, "poses")
        await until(lambda: clock.monotonic() > 5.0, 5, "five autopilot seconds")
        assert not ap.armed and ap.mode == "AUTO.LOITER"
        assert {name for name, _ in ap.acks} == {str(mav.MAV_CMD_SET_MESSAGE_INTERVAL)}
        assert v.ready_reason() == "the vehicle is not armed (arm=false: the pilot arms it)"
    with pytest.raises(Exception, match="arm/takeoff need offboard"):
        plugin("mavlink+udp://127.0.0.1:0?arm=true", clock)


async def test_heartbeats_of_component_0_and_of_a_gcs_are_ignored() -> None:
    """Early heartbeats from component 0 and heartbeats of non-autopilots do not count as the
    autopilot; the first real one does."""
    clock = Clock(SCALE)
    v = plugin("mavlink+udp://127.0.0.1:0", clock)
    async with running(v):
        from swarmd.plugins.mavlink_io import UdpLink

        port = v.link.port  # type: ignore[attr-defined]
        link = UdpLink("127.0.0.1", 0, lambda d, s: None, lambda c, r: None,
                       peer=("127.0.0.1", port))
        await link.open()
        try:
            early = Codec(1, 0)
            gcs = Codec(255, 190)
            link.send(early.pack(heartbeat(2, mav.MAV_AUTOPILOT_PX4, 1, 0, 3)))
            link.send(gcs.pack(heartbeat(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4)))
            real = Codec(1, 1)
            await asyncio.sleep(0)  # let the datagrams in before the real one
            await until(lambda: v.codec.rx >= 2, 5, "both heartbeats parsed")
            assert v.last_hb is None and v.ap_sysid == 0
            link.send(real.pack(heartbeat(2, mav.MAV_AUTOPILOT_PX4, 1, 6 << 16, 3)))
            await until(lambda: v.state.link_alive, 5, "the autopilot heard")
            assert v.state.extra["autopilot"] == "1/1" and v.state.mode == "OFFBOARD"
        finally:
            link.close()


async def test_link_loss_is_visible_and_the_plugin_recovers_over_udp() -> None:
    """A silent autopilot marks the link down (ready_reason says so); when it talks again the
    link comes back and the message intervals are asked for again."""
    clock = Clock(SCALE)
    ap = autopilot("px4", clock, ekf_delay=0.0)
    v = plugin(udp_url(ap, "heartbeat_timeout=2"), clock)
    async with running(ap, v):
        await until(lambda: v.state.link_alive and v._latest is not None, 10, "link up")
        ap.muted = True
        await until(lambda: not v.state.link_alive, 10, "link down")
        why = v.ready_reason()
        assert why is not None and why.startswith("autopilot link lost")
        assert v.state.extra["link_losses"] == 1
        ap.streams.clear()  # as after a reboot: no stream until asked again
        ap.muted = False
        await until(lambda: v.state.link_alive, 10, "link up again")
        await until(lambda: len(ap.streams) == 2, 10, "the intervals asked again")


async def test_the_tcp_client_reconnects_when_the_autopilot_comes_back() -> None:
    """When the TCP autopilot goes away the link drops; a new one on the same port is found
    again without restarting the plugin."""
    clock = Clock(SCALE)
    ap = autopilot("ardupilot", clock, "tcp://127.0.0.1:0")
    port = 0
    v: MavlinkVehicle | None = None
    async with running(ap):
        port = ap.port
        v = plugin(f"mavlink+tcp://127.0.0.1:{port}?heartbeat_timeout=1", clock)
        await v.__aenter__()
        task = asyncio.create_task(v.run())
        await until(lambda: v is not None and v.state.link_alive, 10, "link up")
    await until(lambda: not v.state.connected and not v.state.link_alive, 10, "link down")
    ap2 = autopilot("ardupilot", clock, f"tcp://127.0.0.1:{port}")
    try:
        async with running(ap2):
            await until(lambda: v.state.link_alive and v._latest is not None, 15,
                        "reconnected, poses again")
            assert v.link.connects >= 2  # type: ignore[attr-defined]
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await v.__aexit__(None, None, None)


async def test_serial_link_over_a_pty_pair() -> None:
    """Over a pty (a serial line), the plugin finds the autopilot and receives poses."""
    master, slave = os.openpty()
    name = os.ttyname(slave)
    clock = Clock(SCALE)
    ap = SimAutopilot.on_fd("px4", master, clock=clock, ekf_delay=0.0)
    v = plugin(f"mavlink+serial://{name}?baud=115200", clock)
    try:
        async with running(ap, v):
            await until(lambda: v.state.link_alive and v._latest is not None, 10,
                        "heartbeat and poses over the pty")
            assert v.state.flavour == "px4"
    finally:
        os.close(slave)
        os.close(master)


async def test_signing_with_the_same_key_works_and_a_wrong_key_is_ignored(tmp_path: Path
                                                                        ) -> None:
    """With MAVLink 2 signing the plugin and the autopilot talk when the keys match; with a
    different key the autopilot ignores the plugin's commands (counted as bad signatures)."""
    good = tmp_path / "good.key"
    bad = tmp_path / "bad.key"
    good.write_text("11" * 32)
    bad.write_text("22" * 32)
    good.chmod(0o600)
    bad.chmod(0o600)
    clock = Clock(SCALE)
    ap = autopilot("px4", clock, ekf_delay=0.0, signing_key=bytes.fromhex("11" * 32))
    v = plugin(udp_url(ap, f"signing_key={good}&offboard=px4&arm=true"), clock)
    async with running(ap, v):
        await until(lambda: v.ready_reason() is None, 15, "armed in OFFBOARD with signing")
    ap2 = autopilot("px4", clock, ekf_delay=0.0, signing_key=bytes.fromhex("11" * 32))
    v2 = plugin(udp_url(ap2, f"signing_key={bad}&ack_timeout=0.5&retries=0"), clock)
    async with running(ap2, v2):
        await until(lambda: ap2.codec.errors.get("bad_signature", 0) >= 3, 10,
                    "the wrong key's messages refused")
        assert not ap2.streams and v2._latest is None
        assert v2.codec.errors.get("bad_signature", 0) >= 1  # and its heartbeats refused
    bad.chmod(0o644)
    with pytest.raises(Exception, match="chmod 600"):
        plugin(f"mavlink+udp://127.0.0.1:0?signing_key={bad}", clock)


async def test_offboard_failsafe_and_a_gapless_stream_from_the_daemon(tmp_path: Path) -> None:
    """PX4 leaves OFFBOARD when the stream stops; with the daemon running (and its transport
    dead) the setpoint stream never gaps by more than 100 ms, idle or flying."""
    from swarmd.config import build_config
    from swarmd.core.generators import thesis_preset
    from swarmd.daemon import Daemon

    # 1. the failsafe: stop a plugin's stream and see the autopilot fall back to AUTO.LOITER
    clock = Clock(SCALE)
    ap = autopilot("px4", clock, ekf_delay=0.0, start=(2.0, 1.0, -1.5))
    async with running(ap):
        v = plugin(udp_url(ap, "offboard=px4&arm=true&land_at_end=none"), clock)
        async with running(v):
            await until(lambda: v.ready_reason() is None, 15, "ready")
        await until(lambda: ap.mode == "AUTO.LOITER", 10, "offboard lost")
        t_lost = next(t for t, what in ap.events if what == "offboard lost")
        assert 1.0 <= t_lost - ap.sp_times[-1] <= 1.2  # COM_OF_LOSS_T after the last one

    # 2. the daemon at real time, a dead transport (every frame lost)
    mission = thesis_preset(drones=2)
    s = mission.drone("drone1").trajectory.start
    clock1 = Clock(1.0)
    ap = autopilot("px4", clock1, ekf_delay=0.0, start=(s.y, s.x, -s.z))
    async with ap:
        cfg = build_config({
            "drone": {"id": "drone1", "mission": "unused.toml"},
            "transport": {"url": "memory://dead-mavlink-test?loss=1"},
            "vehicle": {"url": udp_url(ap, "offboard=px4&arm=true&land_at_end=none")},
            "recording": {"enabled": False},
            "control": {"socket": str(tmp_path / "d.sock")},
        }, "test", str(tmp_path), {}, None)
        daemon = Daemon(cfg, mission=mission, clock=clock1)
        run_ap = asyncio.create_task(ap.run())
        run_d = asyncio.create_task(daemon.run())
        try:
            await until(lambda: daemon.vehicle is not None
                        and daemon.vehicle.ready_reason() is None, 20, "ready")
            t_ready = clock1.monotonic()
            reply = await daemon.handle({"op": "start", "service": "trajectory"})
            assert reply["success"], reply
            await until(lambda: clock1.monotonic() > t_ready + 3.0, 10, "three seconds")
            times = [t for t in ap.sp_times if t >= ap.sp_times[0] + 1.5]
            gaps = [b - a for a, b in itertools.pairwise(times)]
            assert len(gaps) > 60 and max(gaps) <= 0.100, max(gaps)
            assert daemon.counters.setpoints > 40 and ap.mode == "OFFBOARD"
        finally:
            daemon.stop.set()
            await asyncio.wait_for(run_d, 10)
            run_ap.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await run_ap


@pytest.mark.timeout(120)
def test_demo_flies_each_drone_against_its_own_sim_autopilot(tmp_path: Path) -> None:
    """`swarmd demo --vehicle mavlink` arms, takes off and flies both drones through their
    sim-autopilot processes, and the arrival spread stays within the demo's 0.2 s bound."""
    import json
    import subprocess
    import sys

    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "swarmd.cli", "demo", "--vehicle", "mavlink",
                           "--time-scale", "6", "--quiet", "--no-plots", "--out", str(out)],
                          capture_output=True, text=True, timeout=110, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert all(d["arrival_s"] is not None for d in summary["drones"])
    assert summary["arrival_spread_s"] <= 0.2
    assert (out / "drone1.autopilot.log").exists()


async def test_a_start_outside_the_geofence_is_never_climbed_to() -> None:
    """With the trajectory's start above the fence, the procedure fails before any climb."""
    clock = Clock(SCALE)
    ap = autopilot("px4", clock)
    low = Fence(lo=(-10.0, -10.0, 0.0), hi=(10.0, 10.0, 1.0))  # start altitude is 1.5 m
    v = plugin(udp_url(ap, "offboard=px4&arm=true&takeoff=true"), clock, fence=low)
    async with running(ap, v):
        await until(lambda: v.procedure == "failed", 15, "the procedure failed")
        why = v.ready_reason()
        assert why is not None and "geofence" in why
        assert max((-float(ap.model.p[0][2])), 0.0) < 0.5  # it never climbed


async def test_the_plugins_own_setpoints_are_bounded_by_the_fence() -> None:
    """The hold setpoint the plugin streams by itself is clamped into the daemon's fence."""
    clock = Clock(SCALE)
    ap = autopilot("px4", clock)
    tight = Fence(lo=(-10.0, -10.0, 0.5), hi=(10.0, 10.0, 3.0))  # the vehicle sits at z = 0
    v = plugin(udp_url(ap, "offboard=px4"), clock, fence=tight)
    async with running(ap, v):
        await until(lambda: ap.last_target is not None, 15, "a streamed setpoint")
        t = ap.last_target
        assert t is not None and -t["z"] >= 0.5 - 1e-6  # NED z: clamped up to the fence floor
