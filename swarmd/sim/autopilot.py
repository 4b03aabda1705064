"""A simulated autopilot speaking MAVLink 2: PX4 or ArduCopter as far as swarmd relies on them.

``swarmd sim-autopilot --flavour px4|ardupilot --listen udp://127.0.0.1:PORT`` (or ``tcp://``)
runs one; tests run :class:`SimAutopilot` in-process. It flies the vehicle model of ``sim://``
(:class:`swarmd.sim.vehicle.VehicleModel`) in the local NED frame, on an injected (scalable)
clock, starting on the ground at ``start``. What it does:

- HEARTBEAT at 1 Hz from component 1 (MAV_TYPE_QUADROTOR, the flavour's autopilot type, the
  flavour's custom-mode encoding, armed flag); for its first second also from component 0, as
  some autopilots do early on (a companion must ignore those).
- LOCAL_POSITION_NED and ATTITUDE at the intervals asked with MAV_CMD_SET_MESSAGE_INTERVAL
  (nothing is streamed until asked; PX4 sends no local position until its estimate is valid),
  and for ArduPilot EKF_STATUS_REPORT.
- COMMAND_ACK for every COMMAND_LONG, refusing as the real ones do: PX4 refuses OFFBOARD
  without a setpoint stream (TEMPORARILY_REJECTED), both refuse arming before the estimator is
  ready (a start-up delay, ``ekf_delay``; PX4 TEMPORARILY_REJECTED, ArduPilot FAILED with a
  "PreArm" STATUSTEXT); ArduPilot refuses GUIDED before its EKF is ready and NAV_TAKEOFF unless
  armed in GUIDED on the ground; disarming in the air needs the force code 21196.
  Unknown commands answer UNSUPPORTED.
- SET_POSITION_TARGET_LOCAL_NED: only MAV_FRAME_LOCAL_NED, honouring the type_mask's position,
  velocity and yaw bits. PX4 follows it in OFFBOARD while armed, and falls back to AUTO.LOITER
  (hold) when setpoints stop for longer than COM_OF_LOSS_T (``offboard_loss_s``, 1 s).
  ArduPilot ignores targets until it is airborne in GUIDED (after NAV_TAKEOFF).
- AUTO.LAND / LAND descend and disarm on touchdown; the hold modes hold where they began.
- MAV_CMD_USER_1 (simulation only): the thesis's disturbances (1 stop, 2 reverse, 3 push;
  param2 duration, param5..7 offset in NED), as ``sim://`` applies them.
- Optional MAVLink 2 signing: with a key it signs everything and ignores unsigned messages.

What it does not simulate: attitude dynamics, RC input and RC-loss failsafes, battery,
geofences of its own, missions, parameters (PARAM_* messages), GPS/global position, home,
EXTENDED_SYS_STATE, command long's broadcast target (0), MAVLink 1 and mode changes through
SET_MODE, PX4's own NAV_TAKEOFF (answered UNSUPPORTED), arming checks beyond the estimator, and
the autopilots' timeouts for a missing companion heartbeat.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from collections.abc import Callable
from typing import Any, Self

import numpy as np
import structlog
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.clock import Clock
from swarmd.errors import SwarmdError
from swarmd.plugins.mavlink_io import Link, SerialLink, TcpServerLink, UdpLink
from swarmd.plugins.mavlink_proto import (
    ARDUPILOT,
    EKF_GOOD_FLAGS,
    POSITION_IGNORE,
    PX4,
    VELOCITY_IGNORE,
    YAW_IGNORE,
    Codec,
    Message,
    decode_mode_command,
    encode_mode,
    heartbeat,
    statustext,
)
from swarmd.sim.vehicle import (
    Disturbance,
    DisturbanceDriver,
    PathHistory,
    VehicleModel,
    VehicleParams,
)

log = structlog.get_logger("swarmd.sim.autopilot")

FORCE_DISARM = 21196
LAND_SPEED = 0.7
GROUND_EPS = 0.05
TAKEOFF_DONE_M = 0.2  # NAV_TAKEOFF is complete within this of its altitude
HOLD_MODES = {"AUTO.LOITER", "POSCTL", "ALTCTL", "AUTO.READY", "LOITER", "BRAKE", "POSHOLD",
              "ALT_HOLD", "STABILIZE"}
DISTURB_KINDS = {1: "stop", 2: "reverse", 3: "push"}


class SimAutopilot:
    """One simulated autopilot on one link (see the module docstring)."""

    def __init__(self, flavour: str, link_factory: Callable[..., Link], *,
                 clock: Clock | None = None, sysid: int = 1,
                 start: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0,
                 ekf_delay: float = 2.0, offboard_loss_s: float = 1.0,
                 params: VehicleParams | None = None, signing_key: bytes | None = None,
                 physics_hz: float = 100.0) -> None:
        if flavour not in (PX4, ARDUPILOT):
            raise SwarmdError(f"sim-autopilot: flavour must be px4 or ardupilot, got {flavour!r}")
        self.flavour = flavour
        self.clock = clock or Clock()
        self.sysid = sysid
        self.codec = Codec(sysid, mav.MAV_COMP_ID_AUTOPILOT1, signing_key, now=self.clock.wall)
        self.codec0 = Codec(sysid, 0, signing_key, now=self.clock.wall)
        self.link = link_factory(self._on_data, self._on_state)
        self.ground_d = start[2]
        self.model = VehicleModel(np.array([start], dtype=float), params)
        self.model.yaw[0] = yaw
        self.model.yaw_sp[0] = yaw
        self.ekf_delay = ekf_delay
        self.offboard_loss_s = offboard_loss_s
        self.physics_period = 1.0 / physics_hz
        self.t_boot = self.clock.monotonic()
        self.armed = False
        self.mode = "AUTO.LOITER" if flavour == PX4 else "STABILIZE"
        self.airborne = False
        self.takeoff_alt: float | None = None
        self.streams: dict[int, list[float]] = {}  # msg id -> [interval, next due]
        self.sp_times: deque[float] = deque(maxlen=200_000)  # receive times of every target
        self.targets_followed = 0
        self.targets_ignored = 0
        self.bad_frames = 0
        self.last_target: dict[str, Any] | None = None
        self.events: list[tuple[float, str]] = []  # (mono, what): mode changes, failsafes
        self.acks: list[tuple[str, int]] = []
        self.muted = False
        self.history = PathHistory()
        self.drivers: list[DisturbanceDriver] = []
        self._hold: tuple[float, float, float] | None = None
        self._closed = False

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_listen(cls, flavour: str, listen: str, **kwargs: Any) -> Self:
        """``udp://HOST:PORT`` (answers every peer that talks to it) or ``tcp://HOST:PORT``."""
        scheme, sep, rest = listen.partition("://")
        host, _, port_s = rest.rpartition(":")
        try:
            port = int(port_s)
        except ValueError:
            port = -1
        if not sep or not host or not 0 <= port <= 65535:
            raise SwarmdError(f"--listen {listen!r}: expected udp://HOST:PORT or tcp://HOST:PORT")
        host = host.strip("[]")
        if scheme == "udp":
            def factory(on_data: Any, on_state: Any) -> Link:
                return UdpLink(host, port, on_data, on_state, fan_out=True)
        elif scheme == "tcp":
            def factory(on_data: Any, on_state: Any) -> Link:
                return TcpServerLink(host, port, on_data, on_state)
        else:
            raise SwarmdError(f"--listen {listen!r}: scheme must be udp or tcp")
        return cls(flavour, factory, **kwargs)

    @classmethod
    def on_fd(cls, flavour: str, fd: int, **kwargs: Any) -> Self:
        """On an open descriptor (e.g. a pty master), as over a serial line."""
        def factory(on_data: Any, on_state: Any) -> Link:
            return SerialLink(None, None, on_data, on_state, fd=fd)
        return cls(flavour, factory, **kwargs)

    async def __aenter__(self) -> Self:
        await self.link.open()
        log.info("sim_autopilot_open", flavour=self.flavour, link=self.link.describe(),
                 sysid=self.sysid)
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._closed = True
        self.link.close()

    @property
    def port(self) -> int:
        return int(getattr(self.link, "port", 0))

    # ----------------------------------------------------------------- state helpers
    def now(self) -> float:
        return self.clock.monotonic()

    def ekf_ready(self) -> bool:
        return self.now() - self.t_boot >= self.ekf_delay

    def _event(self, what: str) -> None:
        self.events.append((self.now(), what))
        log.info("sim_autopilot_event", what=what, mode=self.mode, armed=self.armed)

    def _set_mode(self, mode: str) -> None:
        if mode != self.mode:
            self._event(f"mode {self.mode} -> {mode}")
        self.mode = mode
        p = self.model.p[0]
        if mode in HOLD_MODES or mode.endswith("LAND"):
            self._hold = (float(p[0]), float(p[1]), float(p[2]))
            self._target(self._hold, (0.0, 0.0, 0.0), None)

    def _target(self, pos: tuple[float, float, float], vel: tuple[float, float, float],
                yaw: float | None) -> None:
        self.model.set_setpoint(0, pos[0], pos[1], pos[2],
                                float(self.model.yaw_sp[0]) if yaw is None else yaw,
                                vel[0], vel[1], vel[2])

    def on_ground(self) -> bool:
        return float(self.model.p[0][2]) >= self.ground_d - GROUND_EPS

    # ----------------------------------------------------------------- I/O
    def _send(self, msg: Message, codec: Codec | None = None) -> None:
        if self.muted:
            return
        self.link.send((codec or self.codec).pack(msg))

    def _on_state(self, connected: bool, reason: str) -> None:
        log.info("sim_autopilot_link", connected=connected, reason=reason)

    def _on_data(self, data: bytes, source: object) -> None:
        if self.muted:
            return
        for msg in self.codec.parse(data, source):
            t = msg.get_type()
            if t == "COMMAND_LONG":
                self._command(msg)
            elif t == "SET_POSITION_TARGET_LOCAL_NED":
                self._position_target(msg)

    def _ack(self, msg: Message, result: int, why: str = "") -> None:
        name = str(msg.command)
        self.acks.append((name, result))
        if why:
            self._send(statustext(mav.MAV_SEVERITY_WARNING, why))
        self._send(mav.MAVLink_command_ack_message(msg.command, result, 0, 0,
                                                   msg.get_srcSystem(),
                                                   msg.get_srcComponent()))

    # ----------------------------------------------------------------- commands
    def _command(self, msg: Message) -> None:
        if msg.target_system != self.sysid:
            return
        cmd = int(msg.command)
        A = mav.MAV_RESULT_ACCEPTED
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(msg.param1)
            known = {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE}
            if self.flavour == ARDUPILOT:
                known.add(mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
            if mid not in known:
                self._ack(msg, mav.MAV_RESULT_DENIED)
                return
            us = float(msg.param2)
            if us <= 0.0:
                self.streams.pop(mid, None)
            else:
                self.streams[mid] = [max(us * 1e-6, 0.002), self.now()]
            self._ack(msg, A)
        elif cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self._arm_command(msg)
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            self._mode_command(msg)
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            if self.flavour == PX4:
                self._ack(msg, mav.MAV_RESULT_UNSUPPORTED)
            elif not (self.mode == "GUIDED" and self.armed and self.on_ground()):
                self._ack(msg, mav.MAV_RESULT_FAILED, "Takeoff: must be armed in GUIDED, landed")
            elif not float(msg.param7) > 0.0:
                self._ack(msg, mav.MAV_RESULT_DENIED)
            else:
                self.takeoff_alt = float(msg.param7)
                p = self.model.p[0]
                self._target((float(p[0]), float(p[1]), self.ground_d - self.takeoff_alt),
                             (0.0, 0.0, 0.0), None)
                self._event(f"takeoff to {self.takeoff_alt:.2f} m")
                self._ack(msg, A)
        elif cmd == mav.MAV_CMD_NAV_LAND:
            self._set_mode("AUTO.LAND" if self.flavour == PX4 else "LAND")
            self._ack(msg, A)
        elif cmd == mav.MAV_CMD_USER_1:
            kind = DISTURB_KINDS.get(int(msg.param1))
            if kind is None:
                self._ack(msg, mav.MAV_RESULT_DENIED)
                return
            d = Disturbance(kind, self.now() - self.t_boot, max(0.0, float(msg.param2)),
                            (float(msg.param3), float(msg.param4), float(msg.param5)))
            drv = DisturbanceDriver(d)
            drv.history = self.history
            self.drivers.append(drv)
            self._event(f"disturbance {kind} for {d.duration:g} s")
            self._ack(msg, A)
        else:
            self._ack(msg, mav.MAV_RESULT_UNSUPPORTED)

    def _arm_command(self, msg: Message) -> None:
        A = mav.MAV_RESULT_ACCEPTED
        if float(msg.param1) >= 0.5:
            if self.armed:
                self._ack(msg, A)
            elif not self.ekf_ready():
                if self.flavour == PX4:
                    self._ack(msg, mav.MAV_RESULT_TEMPORARILY_REJECTED,
                              "Arming denied: estimator not ready")
                else:
                    self._ack(msg, mav.MAV_RESULT_FAILED, "PreArm: EKF not ready")
            else:
                self.armed = True
                self._event("armed")
                p = self.model.p[0]
                if self.mode != "OFFBOARD":
                    self._target((float(p[0]), float(p[1]), float(p[2])), (0.0, 0.0, 0.0), None)
                self._ack(msg, A)
        else:
            if not self.armed:
                self._ack(msg, A)
            elif not self.on_ground() and int(msg.param2) != FORCE_DISARM:
                self._ack(msg, mav.MAV_RESULT_DENIED, "Disarming denied: not landed")
            else:
                self._disarm("commanded")
                self._ack(msg, A)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.airborne = False
        self.takeoff_alt = None
        self._event(f"disarmed ({why})")

    def _mode_command(self, msg: Message) -> None:
        mode = decode_mode_command(self.flavour, msg.param1, msg.param2, msg.param3)
        if mode is None:
            self._ack(msg, mav.MAV_RESULT_UNSUPPORTED)
            return
        if mode == "OFFBOARD" and not self._offboard_signal():
            self._ack(msg, mav.MAV_RESULT_TEMPORARILY_REJECTED,
                      "Switching to Offboard is currently not available")
            return
        if mode == "GUIDED" and not self.ekf_ready():
            self._ack(msg, mav.MAV_RESULT_FAILED, "Mode change to GUIDED failed: requires position")
            return
        if mode == "OFFBOARD" and self.last_target is not None:
            self._apply_target(self.last_target)
        self._set_mode(mode)
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)

    def _offboard_signal(self) -> bool:
        """PX4 accepts OFFBOARD only while setpoints arrive (>= 2 Hz, the newest fresh)."""
        now = self.now()
        recent = [t for t in list(self.sp_times)[-4:] if now - t <= 1.0]
        return len(recent) >= 2 and now - recent[-1] <= 0.5

    # ----------------------------------------------------------------- position targets
    def _position_target(self, msg: Message) -> None:
        if msg.target_system != self.sysid:
            return
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self.bad_frames += 1
            return
        self.sp_times.append(self.now())
        tgt = {"type_mask": int(msg.type_mask), "frame": int(msg.coordinate_frame),
               "x": float(msg.x), "y": float(msg.y), "z": float(msg.z), "vx": float(msg.vx),
               "vy": float(msg.vy), "vz": float(msg.vz), "yaw": float(msg.yaw)}
        self.last_target = tgt
        if self.flavour == PX4:
            follow = self.mode == "OFFBOARD" and self.armed
        else:
            follow = self.mode == "GUIDED" and self.armed and self.airborne
        if not follow:
            self.targets_ignored += 1
            return
        self.targets_followed += 1
        self._apply_target(tgt)

    def _apply_target(self, t: dict[str, Any]) -> None:
        mask = t["type_mask"]
        p = self.model.p[0]
        pos = (float(p[0]), float(p[1]), float(p[2])) if mask & POSITION_IGNORE == \
            POSITION_IGNORE else (t["x"], t["y"], t["z"])
        vel = (0.0, 0.0, 0.0) if mask & VELOCITY_IGNORE == VELOCITY_IGNORE else \
            (t["vx"], t["vy"], t["vz"])
        yaw = None if mask & YAW_IGNORE else t["yaw"]
        self._target(pos, vel, yaw)

    # ----------------------------------------------------------------- the loop
    async def run(self) -> None:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.link.run())
            tg.create_task(self._loop())

    async def _loop(self) -> None:
        period = self.physics_period
        last = self.now()
        deadline = last
        next_hb = last
        h_max = self.model.params.substep_s
        while not self._closed:
            deadline += period
            now = self.now()
            if deadline < now - 5 * period:
                deadline = now
            await self.clock.sleep_until(deadline)
            now = self.now()
            span = now - last
            n = max(1, math.ceil(span / h_max - 1e-9))
            for k in range(n):
                self._physics(span / n, last + (k + 1) * span / n)
            last = now
            self._supervise(now)
            if now >= next_hb:
                next_hb = now + 1.0
                self._heartbeat(now)
            self._publish(now)

    def _physics(self, h: float, t: float) -> None:
        m = self.model
        if not self.armed:
            m.v[0] = 0.0
            return
        if self.mode.endswith("LAND"):
            p = m.p[0]
            assert self._hold is not None
            self._target((self._hold[0], self._hold[1], min(self.ground_d, float(p[2]) + 0.5)),
                         (0.0, 0.0, LAND_SPEED), None)
        m.substep(h)
        t_b = t - self.t_boot
        for drv in self.drivers:
            drv.apply(m, t_b)
        p, v = m.p[0], m.v[0]
        if float(p[2]) > self.ground_d:  # the ground
            p[2] = self.ground_d
            v[2] = min(0.0, float(v[2]))
        if len(self.history.t) < 100_000:
            self.history.add(t_b, (float(p[0]), float(p[1]), float(p[2])))

    def _supervise(self, now: float) -> None:
        up = self.ground_d - float(self.model.p[0][2])
        if self.flavour == ARDUPILOT and self.takeoff_alt is not None and not self.airborne \
                and abs(up - self.takeoff_alt) <= TAKEOFF_DONE_M:
            self.airborne = True
            self._event("takeoff complete")
        if self.flavour == PX4 and self.armed:
            self.airborne = up > GROUND_EPS * 2
        if self.flavour == PX4 and self.mode == "OFFBOARD":
            last = self.sp_times[-1] if self.sp_times else -math.inf
            if now - last > self.offboard_loss_s:
                self._send(statustext(mav.MAV_SEVERITY_CRITICAL,
                                      "Failsafe: offboard signal lost, switching to Hold"))
                self._event("offboard lost")
                self._set_mode("AUTO.LOITER")
        if self.mode.endswith("LAND") and self.armed and self.on_ground():
            self._disarm("landed")

    def _heartbeat(self, now: float) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("OFFBOARD", "GUIDED", "AUTO.LOITER", "LOITER"):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        autopilot = mav.MAV_AUTOPILOT_PX4 if self.flavour == PX4 else \
            mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        hb = heartbeat(mav.MAV_TYPE_QUADROTOR, autopilot, base,
                       encode_mode(self.flavour, self.mode), status)
        if now - self.t_boot < 1.0:
            self._send(hb, self.codec0)
        self._send(hb)

    def _publish(self, now: float) -> None:
        boot_ms = int((now - self.t_boot) * 1000) & 0xFFFFFFFF
        for mid, slot in self.streams.items():
            if now < slot[1]:
                continue
            slot[1] = max(slot[1] + slot[0], now - slot[0])
            if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                if not self.ekf_ready():
                    continue  # no valid local position yet
                p, v = self.model.p[0], self.model.v[0]
                self._send(mav.MAVLink_local_position_ned_message(
                    boot_ms, float(p[0]), float(p[1]), float(p[2]), float(v[0]), float(v[1]),
                    float(v[2])))
            elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
                self._send(mav.MAVLink_attitude_message(boot_ms, 0.0, 0.0,
                                                        float(self.model.yaw[0]), 0.0, 0.0, 0.0))
            elif mid == mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
                flags = EKF_GOOD_FLAGS if self.ekf_ready() else \
                    (mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE)
                self._send(mav.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1,
                                                                 0.0, 0.0))
