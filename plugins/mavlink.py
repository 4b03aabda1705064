"""``mavlink+udp://``, ``mavlink+tcp://``, ``mavlink+serial://``: PX4 (offboard) and ArduPilot
(guided) over MAVLink 2, with pymavlink's codec fed from asyncio protocols.

    mavlink+udp://127.0.0.1:14540                  bind, answer the autopilot that talks to us
    mavlink+udp://127.0.0.1:0?peer=127.0.0.1:14580 bind any port, send to the autopilot
    mavlink+tcp://127.0.0.1:5760                   connect (and reconnect) to the autopilot
    mavlink+serial:///dev/ttyACM0?baud=921600      a serial port, raw, non-blocking

Query keys (all optional; unknown keys are refused):

``sysid=1&compid=191``  our own ids (an onboard computer: MAV_COMP_ID_ONBOARD_COMPUTER)
``autopilot_sysid=0``   the autopilot's system id (0: the first autopilot heard)
``autopilot_compid=1``  the autopilot's component id (heartbeats from others are ignored)
``offboard=off``        enter external control: ``px4`` (OFFBOARD), ``ardupilot`` (GUIDED),
                        ``auto`` (by the heartbeat's flavour) or ``off``: a pilot does it
``arm=false``           let the procedure arm the vehicle (only with ``offboard`` on)
``takeoff=false``       let it climb to the trajectory's start altitude (PX4: by setpoint;
                        ArduPilot: MAV_CMD_NAV_TAKEOFF), once armed
``land_at_end=hold``    when the daemon stops: ``hold`` (PX4 AUTO.LOITER; ArduPilot stays in
                        GUIDED, which holds), ``land`` (AUTO.LAND / LAND) or ``none``
``rate=50``             LOCAL_POSITION_NED and ATTITUDE rate asked with SET_MESSAGE_INTERVAL
``stream_rate=20``      the setpoint keep-alive: the newest setpoint is re-sent whenever none
                        went out for 1/stream_rate s
``heartbeat_timeout=3`` no autopilot heartbeat for this long: the link is down
``signing_key=PATH``    sign every message (MAVLink 2 signing) and accept only signed ones
``peer=H:P`` (udp)      ``baud=N`` (serial)
``ack_timeout=1&retries=3&confirm_timeout=3&climb_speed=0.5&alt_tolerance=0.15&ekf_timeout=60``
``disturb=stop:11:8``   simulated autopilot only (``swarmd sim-autopilot``): ask it, with
                        MAV_CMD_USER_1, for the thesis's disturbance at that mission time

Frames: the autopilot's local NED frame is taken as the mission's frame with the same origin;
an ENU mission is converted at this edge (:func:`swarmd.core.trajectory.enu_to_ned`).

Nothing is armed, switched or flown unless the URL says so. Every step of the procedure is
logged, every refusal becomes the answer to a start request (``ready_reason``), and every
MAVLink message that matters is recorded on the ``/mavlink`` channel.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncIterator, Callable, Mapping
from typing import Any, Self

import structlog
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.core.safety import bound_setpoint
from swarmd.core.trajectory import enu_to_ned, enu_to_ned_vel
from swarmd.errors import UnknownPluginError
from swarmd.plugins.base import PluginQuery, Pose, Setpoint, VehicleContext, VehicleState
from swarmd.plugins.mavlink_io import Link, SerialLink, TcpClientLink, UdpLink
from swarmd.plugins.mavlink_proto import (
    ARDUPILOT,
    EXTERNAL_MODE,
    HOLD_MODE,
    LAND_MODE,
    PX4,
    Codec,
    Message,
    NedSetpoint,
    command_long,
    command_name,
    decode_mode,
    ekf_position_usable,
    fields_of,
    flavour_of,
    heartbeat,
    load_signing_key,
    mode_command_params,
    result_name,
    setpoint_message,
)

log = structlog.get_logger("swarmd.mavlink")

_KEYS = {"sysid", "compid", "autopilot_sysid", "autopilot_compid", "offboard", "arm", "takeoff",
         "land_at_end", "rate", "stream_rate", "heartbeat_timeout", "signing_key", "peer",
         "baud", "ack_timeout", "retries", "confirm_timeout", "climb_speed", "alt_tolerance",
         "ekf_timeout", "disturb"}

#: received messages recorded on /mavlink (every message we send is recorded)
RECORDED_RX = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY",
                         "COMMAND_ACK", "STATUSTEXT", "EKF_STATUS_REPORT",
                         "POSITION_TARGET_LOCAL_NED", "EXTENDED_SYS_STATE"})

DISTURB_CODES = {"stop": 1, "reverse": 2, "push": 3}
STREAM_BEFORE_OFFBOARD_S = 1.0  # PX4 needs a setpoint stream before it accepts OFFBOARD
AIRBORNE_M = 0.3  # ArduPilot: above this height (local frame, up) the vehicle counts as flying


class ProcedureError(Exception):
    """A step of entering external control failed; the message says which and why."""


def _hostport(url: str, key: str, text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not sep or not 0 <= p <= 65535:
        raise UnknownPluginError(f"{url}: {key}={text!r}: expected HOST:PORT")
    return host or "127.0.0.1", p


class MavlinkVehicle:
    """One autopilot over MAVLink (see the module docstring for the URL)."""

    def __init__(self, context: VehicleContext, link_factory: Callable[..., Link], *,
                 sysid: int = 1, compid: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER,
                 autopilot_sysid: int = 0, autopilot_compid: int = mav.MAV_COMP_ID_AUTOPILOT1,
                 offboard: str = "off", arm: bool = False, takeoff: bool = False,
                 land_at_end: str = "hold", rate: float = 50.0, stream_rate: float = 20.0,
                 heartbeat_timeout: float = 3.0, signing_key: bytes | None = None,
                 ack_timeout: float = 1.0, retries: int = 3, confirm_timeout: float = 3.0,
                 climb_speed: float = 0.5, alt_tolerance: float = 0.15,
                 ekf_timeout: float = 60.0, disturb: list[tuple[str, float, float,
                                                              tuple[float, float, float]]]
                 | None = None, url: str = "mavlink") -> None:
        if offboard not in ("off", "px4", "ardupilot", "auto"):
            raise UnknownPluginError(f"{url}: offboard={offboard!r}: expected off, px4, "
                                     "ardupilot or auto")
        if land_at_end not in ("hold", "land", "none"):
            raise UnknownPluginError(f"{url}: land_at_end={land_at_end!r}: expected hold, land "
                                     "or none")
        if (arm or takeoff) and offboard == "off":
            raise UnknownPluginError(f"{url}: arm/takeoff need offboard=px4|ardupilot|auto "
                                     "(with offboard=off a pilot flies the procedure)")
        for name, v, lo, hi in (("rate", rate, 1.0, 500.0), ("stream_rate", stream_rate, 2.0,
                                                             200.0),
                                ("heartbeat_timeout", heartbeat_timeout, 0.5, 60.0),
                                ("ack_timeout", ack_timeout, 0.05, 30.0),
                                ("confirm_timeout", confirm_timeout, 0.1, 60.0),
                                ("climb_speed", climb_speed, 0.05, 5.0),
                                ("alt_tolerance", alt_tolerance, 0.01, 2.0),
                                ("ekf_timeout", ekf_timeout, 0.1, 3600.0)):
            if not (math.isfinite(v) and lo <= v <= hi):
                raise UnknownPluginError(f"{url}: {name} must be within {lo:g}..{hi:g}, "
                                         f"got {v!r}")
        if not 0 <= retries <= 10:
            raise UnknownPluginError(f"{url}: retries must be within 0..10, got {retries}")
        if not 0 <= autopilot_sysid <= 255 or not 0 <= autopilot_compid <= 255:
            raise UnknownPluginError(f"{url}: autopilot ids must be within 0..255")
        self.ctx = context
        self.clock = context.clock
        self.url = url
        self.enu = context.frame.upper() == "ENU"
        self.offboard = offboard
        self.arm = arm
        self.takeoff = takeoff
        self.land_at_end = land_at_end
        self.rate = rate
        self.stream_period = 1.0 / stream_rate
        self.heartbeat_timeout = heartbeat_timeout
        self.ack_timeout = ack_timeout
        self.retries = retries
        self.confirm_timeout = confirm_timeout
        self.climb_speed = climb_speed
        self.alt_tolerance = alt_tolerance
        self.ekf_timeout = ekf_timeout
        self.want_sysid = autopilot_sysid
        self.ap_compid = autopilot_compid
        self.codec = Codec(sysid, compid, signing_key, now=self.clock.wall)
        self.link = link_factory(self._on_data, self._on_link_state)
        self.state = VehicleState(extra={"link": self.link.describe(), "procedure": "idle",
                                         "procedure_error": "", "heartbeat_age_s": None,
                                         "autopilot": "", "link_losses": 0,
                                         "ignored_setpoints": 0, "last_statustext": "",
                                         "ekf_ok": None, "rx_errors": {}, "signing":
                                         signing_key is not None})
        self._disturb = list(disturb or [])
        self._t0 = self.clock.monotonic()
        # the autopilot
        self.ap_sysid = 0
        self.flavour: str | None = None
        self.unsupported: str = ""
        self.last_hb: float | None = None
        self.ekf_flags: int | None = None
        # poses (NED from the autopilot; mission frame out)
        self._yaw_ned = 0.0
        self._ned: tuple[float, float, float, float, float, float] | None = None
        self._latest: Pose | None = None
        self._new = asyncio.Event()
        self.pose_rx_perf = 0.0  # perf_counter() when the newest pose arrived (bench)
        # setpoints
        self._own: Setpoint | None = None  # the plugin's own target (hold, climb)
        self._daemon: Setpoint | None = None  # the daemon's newest setpoint
        self._last_tx: float = -math.inf
        self._stream_since: float | None = None
        self.setpoints_sent = 0
        self._ignored_logged = False
        self._ardu_airborne = False
        # procedure
        self._acks: dict[int, asyncio.Future[int]] = {}
        self._changed = asyncio.Event()
        self._link_up = asyncio.Event()
        self.procedure = "idle" if offboard == "off" else "waiting_link"
        self.procedure_error = ""
        self.entered = False  # this plugin put the vehicle under external control
        self._mission_t0: float | None = None
        self._closed = False

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_url(cls, url: str, context: VehicleContext) -> Self:
        q = PluginQuery(url, _KEYS)
        parts, scheme = q.parts, q.scheme
        last, num, integer = q.last, q.num, q.integer

        key = None
        if (kp := last("signing_key")) is not None:
            key = load_signing_key(kp)
        if "peer" in q and scheme != "mavlink+udp":
            raise UnknownPluginError(f"{url}: peer= is for mavlink+udp:// only")
        if "baud" in q and scheme != "mavlink+serial":
            raise UnknownPluginError(f"{url}: baud= is for mavlink+serial:// only")
        link_factory: Callable[..., Link]
        if scheme in ("mavlink+udp", "mavlink+tcp"):
            host = parts.hostname or "127.0.0.1"
            try:
                port = parts.port
            except ValueError as exc:
                raise UnknownPluginError(f"{url}: {exc}") from None
            if port is None:
                raise UnknownPluginError(f"{url}: a port is needed, e.g. {scheme}://"
                                         "127.0.0.1:14540")
            if scheme == "mavlink+udp":
                peer = _hostport(url, "peer", p) if (p := last("peer")) else None

                def link_factory(on_data: Any, on_state: Any) -> Link:
                    return UdpLink(host, port, on_data, on_state, peer=peer)
            else:
                def link_factory(on_data: Any, on_state: Any) -> Link:
                    return TcpClientLink(host, port, on_data, on_state)
        elif scheme == "mavlink+serial":
            path = parts.path
            if not path:
                raise UnknownPluginError(f"{url}: a device is needed, e.g. "
                                         "mavlink+serial:///dev/ttyACM0?baud=921600")
            baud = integer("baud", 57600) if "baud" in q else 57600

            def link_factory(on_data: Any, on_state: Any) -> Link:
                return SerialLink(path, baud, on_data, on_state)
        else:
            raise UnknownPluginError(f"{url}: not a MAVLink URL")
        disturb = []
        for text in q.all("disturb"):
            kind, _, rest = text.partition(":")
            start, _, arg = rest.partition(":")
            try:
                if kind == "push":
                    dx, dy, dz = (float(v) for v in arg.split(","))
                    disturb.append((kind, float(start), 0.0, (dx, dy, dz)))
                elif kind in ("stop", "reverse"):
                    disturb.append((kind, float(start), float(arg), (0.0, 0.0, 0.0)))
                else:
                    raise ValueError(f"unknown kind {kind!r}")
            except ValueError as exc:
                raise UnknownPluginError(f"{url}: disturb={text!r}: {exc} (expected "
                                         "KIND:START:DURATION or push:START:DX,DY,DZ)") from None
        return cls(context, link_factory, sysid=integer("sysid", 1),
                   compid=integer("compid", mav.MAV_COMP_ID_ONBOARD_COMPUTER),
                   autopilot_sysid=integer("autopilot_sysid", 0),
                   autopilot_compid=integer("autopilot_compid", mav.MAV_COMP_ID_AUTOPILOT1),
                   offboard=(last("offboard") or "off").lower(),
                   arm=q.flag("arm"), takeoff=q.flag("takeoff"),
                   land_at_end=(last("land_at_end") or "hold").lower(),
                   rate=num("rate", 50.0), stream_rate=num("stream_rate", 20.0),
                   heartbeat_timeout=num("heartbeat_timeout", 3.0), signing_key=key,
                   ack_timeout=num("ack_timeout", 1.0), retries=integer("retries", 3),
                   confirm_timeout=num("confirm_timeout", 3.0),
                   climb_speed=num("climb_speed", 0.5),
                   alt_tolerance=num("alt_tolerance", 0.15),
                   ekf_timeout=num("ekf_timeout", 60.0), disturb=disturb, url=url)

    # ----------------------------------------------------------------- life cycle
    async def __aenter__(self) -> Self:
        await self.link.open()
        self.state.connected = self.link.connected
        self.state.extra["link"] = self.link.describe()
        log.info("mavlink_open", link=self.link.describe(), offboard=self.offboard, arm=self.arm,
                 takeoff=self.takeoff, sysid=self.codec.sysid, compid=self.codec.compid,
                 signing=self.codec.key is not None)
        self._send_heartbeat()
        return self

    async def __aexit__(self, *exc: object) -> None:
        try:
            if self.entered and self.land_at_end != "none" and self.state.link_alive:
                await self._end_of_mission()
        finally:
            self._closed = True
            self._new.set()
            self.link.close()

    async def _end_of_mission(self) -> None:
        flavour = self.flavour or ""
        mode = (LAND_MODE if self.land_at_end == "land" else HOLD_MODE).get(flavour)
        if mode is None:
            log.info("end_of_mission_hold", flavour=flavour, mode=self.state.mode,
                     note="the autopilot holds its last target in this mode")
            return
        log.info("end_of_mission", action=self.land_at_end, mode=mode)
        try:
            async with asyncio.timeout(self.clock.to_real_delay(2 * self.ack_timeout) + 0.5):
                await self._set_mode(mode, retries=0, confirm=False)
        except (ProcedureError, TimeoutError) as exc:
            log.error("end_of_mission_failed", action=self.land_at_end, mode=mode,
                      reason=str(exc) or "timeout")

    async def run(self) -> None:
        """The link, heartbeats, the setpoint stream, the watchdog and the procedure."""
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.link.run(), name="mavlink_link")
            tg.create_task(self._periodic(), name="mavlink_periodic")
            tg.create_task(self._streams(), name="mavlink_streams")
            if self.offboard != "off":
                tg.create_task(self._procedure(), name="mavlink_procedure")

    # ----------------------------------------------------------------- sending
    def _now(self) -> float:
        return self.clock.monotonic()

    def _boot_ms(self) -> int:
        return int((self._now() - self._t0) * 1000.0)

    def _send(self, msg: Message, record: bool = True) -> bool:
        data = self.codec.pack(msg)
        ok = self.link.send(data)
        if record:
            self.ctx.record("/mavlink", self.clock.wall_ns(), {
                "direction": "tx", "msg_type": msg.get_type(), "sysid": self.codec.sysid,
                "compid": self.codec.compid, "fields": fields_of(msg)})
        return ok

    def _send_heartbeat(self) -> None:
        self._send(heartbeat(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                             mav.MAV_STATE_ACTIVE))

    def _to_ned(self, sp: Setpoint) -> NedSetpoint:
        if self.enu:
            n, e, d, yaw = enu_to_ned(sp.x, sp.y, sp.z, sp.yaw)
            vn, ve, vd, _ = enu_to_ned_vel(sp.vx, sp.vy, sp.vz, sp.yaw_rate)
            return NedSetpoint(n, e, d, yaw, vn, ve, vd)
        return NedSetpoint(sp.x, sp.y, sp.z, sp.yaw, sp.vx, sp.vy, sp.vz)

    def _stream_allowed(self) -> bool:
        if self.flavour == ARDUPILOT:  # ArduCopter takes off by command, not by setpoints
            return self._external() and self._ardu_airborne
        return True

    def _transmit(self, sp: Setpoint) -> None:
        if self.ap_sysid == 0 or not self._stream_allowed():
            return
        # the daemon's setpoints come bounded already; the plugin's own (hold, climb) do not
        pose = self._latest
        b = bound_setpoint(sp.x, sp.y, sp.z, sp.vx, sp.vy, sp.vz, self.ctx.fence,
                           None if pose is None else (pose.x, pose.y, pose.z))
        if b.bounded:
            sp = Setpoint(b.x, b.y, b.z, sp.yaw, b.vx, b.vy, b.vz, sp.yaw_rate)
            self.state.extra["bounded_setpoints"] = self.state.extra.get(
                "bounded_setpoints", 0) + 1
        now = self._now()
        self._send(setpoint_message(self._to_ned(sp), self._boot_ms(), self.ap_sysid,
                                    self.ap_compid))
        self._last_tx = now
        self.setpoints_sent += 1
        if self._stream_since is None:
            self._stream_since = now

    def send_setpoint(self, sp: Setpoint) -> None:
        why = self.ready_reason()
        if why is not None:
            self.state.extra["ignored_setpoints"] += 1
            if not self._ignored_logged:
                self._ignored_logged = True
                log.warning("setpoint_ignored", reason=why)
            return
        self._ignored_logged = False
        self._daemon = sp
        self._transmit(sp)

    # ----------------------------------------------------------------- receiving
    def _on_link_state(self, connected: bool, reason: str) -> None:
        self.state.connected = connected
        log.info("mavlink_link_" + ("up" if connected else "down"), link=self.link.describe(),
                 reason=reason)
        if connected:
            self._send_heartbeat()

    def _on_data(self, data: bytes, source: object) -> None:
        errors_before = sum(self.codec.errors.values())
        for msg in self.codec.parse(data, source):
            self._handle(msg)
        if sum(self.codec.errors.values()) != errors_before:
            self.state.extra["rx_errors"] = dict(self.codec.errors)

    def _handle(self, msg: Message) -> None:
        t = msg.get_type()
        src = msg.get_srcSystem()
        comp = msg.get_srcComponent()
        if t == "HEARTBEAT":
            if not self._autopilot_heartbeat(msg, src, comp):
                return
        elif src != self.ap_sysid or self.ap_sysid == 0:
            return
        if t in RECORDED_RX:
            self.ctx.record("/mavlink", self.clock.wall_ns(), {
                "direction": "rx", "msg_type": t, "sysid": src, "compid": comp,
                "fields": fields_of(msg)})
        if t == "LOCAL_POSITION_NED":
            self._local_position(msg)
        elif t == "ATTITUDE":
            self._yaw_ned = float(msg.yaw)
        elif t == "COMMAND_ACK":
            fut = self._acks.get(int(msg.command))
            if fut is not None and not fut.done():
                fut.set_result(int(msg.result))
        elif t == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(
                "utf-8", "replace")
            text = text.rstrip("\x00")
            self.state.extra["last_statustext"] = text
            log.info("autopilot_statustext", severity=int(msg.severity), text=text)
        elif t == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
            ok = ekf_position_usable(self.ekf_flags)
            if ok != self.state.extra["ekf_ok"]:
                log.info("autopilot_ekf", position_usable=ok, flags=self.ekf_flags)
            self.state.extra["ekf_ok"] = ok
            self._changed.set()

    def _autopilot_heartbeat(self, msg: Message, src: int, comp: int) -> bool:
        # early heartbeats may come from component 0, and GCSs and companions send heartbeats
        # too: only the autopilot component with a real autopilot type counts
        if comp != self.ap_compid or msg.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return False
        if self.want_sysid and src != self.want_sysid:
            return False
        if self.ap_sysid and src != self.ap_sysid:
            return False
        flavour = flavour_of(int(msg.autopilot))
        if flavour is None:
            if not self.unsupported:
                log.error("autopilot_unsupported", sysid=src, autopilot=int(msg.autopilot))
            self.unsupported = f"autopilot type {int(msg.autopilot)} is neither PX4 nor ArduPilot"
            return False
        now = self._now()
        first = self.ap_sysid == 0
        was_alive = self.state.link_alive
        self.ap_sysid = src
        if self.flavour != flavour:
            self.flavour = flavour
            self.state.flavour = flavour
        self.last_hb = now
        armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = decode_mode(flavour, int(msg.base_mode), int(msg.custom_mode))
        if armed != self.state.armed or mode != self.state.mode:
            log.info("autopilot_state", armed=armed, mode=mode, previous_mode=self.state.mode,
                     was_armed=self.state.armed)
            if self.entered and (not armed or mode != EXTERNAL_MODE[flavour]):
                log.warning("external_control_lost", armed=armed, mode=mode,
                            note="swarmd does not re-enter by itself")
        self.state.armed = armed
        self.state.mode = mode
        if not self._external():
            self._daemon = None  # under someone else's control: forget the mission's target
        self.state.extra["autopilot"] = f"{src}/{comp}"
        if not was_alive:
            self.state.link_alive = True
            log.info("autopilot_link_up", sysid=src, compid=comp, flavour=flavour, mode=mode,
                     armed=armed, first=first)
            self._link_up.set()
        self._changed.set()
        return True

    def _local_position(self, msg: Message) -> None:
        n, e, d = float(msg.x), float(msg.y), float(msg.z)
        vn, ve, vd = float(msg.vx), float(msg.vy), float(msg.vz)
        yaw = self._yaw_ned
        if not all(math.isfinite(v) for v in (n, e, d, vn, ve, vd, yaw)):
            self.codec.errors["non_finite_pose"] = self.codec.errors.get("non_finite_pose", 0) + 1
            return
        self.pose_rx_perf = time.perf_counter()
        now = self._now()
        self._ned = (n, e, d, vn, ve, vd)
        if self.enu:
            x, y, z, yw = enu_to_ned(n, e, d, yaw)
            vx, vy, vz, _ = enu_to_ned_vel(vn, ve, vd, 0.0)
        else:
            x, y, z, yw, vx, vy, vz = n, e, d, yaw, vn, ve, vd
        self._latest = Pose(x, y, z, yw, vx, vy, vz, now)
        if self.flavour == ARDUPILOT and self._external():
            self._ardu_airborne = self._ardu_airborne or -d > AIRBORNE_M
        if self._own is None or not self._external():
            # not flying under us: the hold target follows the vehicle
            self._own = Setpoint(x, y, z, yw, 0.0, 0.0, 0.0, 0.0)
            if not self._external():
                self._ardu_airborne = False
        self._new.set()
        self._changed.set()

    # ----------------------------------------------------------------- periodic work
    async def _periodic(self) -> None:
        period = self.stream_period
        next_hb = self._now() + 1.0
        deadline = self._now()
        while not self._closed:
            deadline += period
            now = self._now()
            if deadline < now - 5 * period:
                deadline = now
            await self.clock.sleep_until(deadline)
            now = self._now()
            if now >= next_hb:
                next_hb = now + 1.0
                self._send_heartbeat()
            self._watchdog(now)
            target = self._daemon or self._own
            if target is not None and now - self._last_tx >= 0.9 * period:
                self._transmit(target)
            self._check_disturbances(now)

    def _watchdog(self, now: float) -> None:
        ex = self.state.extra
        age = None if self.last_hb is None else now - self.last_hb
        ex["heartbeat_age_s"] = None if age is None else round(age, 3)
        ex["procedure"] = self.procedure
        ex["procedure_error"] = self.procedure_error
        ex["setpoints_sent"] = self.setpoints_sent
        ex["rx"] = self.codec.rx
        ex["tx"] = self.codec.tx
        if self.state.link_alive and age is not None and age > self.heartbeat_timeout:
            self.state.link_alive = False
            ex["link_losses"] += 1
            self._stream_since = None
            log.warning("autopilot_link_lost", heartbeat_age_s=round(age, 3),
                        timeout_s=self.heartbeat_timeout, link=self.link.describe())
            self._changed.set()

    async def _streams(self) -> None:
        """On every link-up: ask for the pose messages at ``rate`` (the autopilot may have
        rebooted, and intervals do not survive a reboot)."""
        while not self._closed:
            await self._link_up.wait()
            self._link_up.clear()
            wanted = [mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE]
            if self.flavour == ARDUPILOT:
                wanted.append(mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
            for msg_id in wanted:
                interval_us = 1e6 / self.rate if msg_id != \
                    mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT else 5e5
                try:
                    res = await self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                              (msg_id, interval_us))
                except ProcedureError as exc:
                    log.error("message_interval_failed", msg_id=msg_id, reason=str(exc))
                    continue
                if res != mav.MAV_RESULT_ACCEPTED:
                    log.error("message_interval_refused", msg_id=msg_id,
                              result=result_name(res))

    def _check_disturbances(self, now: float) -> None:
        if self._mission_t0 is None or not self._disturb:
            return
        t_m = now - self._mission_t0
        due = [d for d in self._disturb if d[1] <= t_m]
        for d in due:
            self._disturb.remove(d)
            self._send_disturbance(d[0], d[2], d[3])

    def _send_disturbance(self, kind: str, duration: float,
                          offset: tuple[float, float, float]) -> None:
        off = offset
        if self.enu:
            off = enu_to_ned_vel(*offset, 0.0)[:3]
        log.info("sim_disturbance_requested", kind=kind, duration_s=duration, offset=offset)
        self._send(command_long(self.ap_sysid, self.ap_compid, mav.MAV_CMD_USER_1,
                                (DISTURB_CODES[kind], duration, *off)))

    # ----------------------------------------------------------------- commands
    async def _command(self, command: int, params: tuple[float, ...], *,
                       retries: int | None = None) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK (IN_PROGRESS waits on); retry on
        silence or TEMPORARILY_REJECTED. Returns the final MAV_RESULT; raises if none came."""
        loop = asyncio.get_running_loop()
        n = self.retries if retries is None else retries
        name = command_name(command)
        last = "no COMMAND_ACK"
        for attempt in range(n + 1):
            if self.ap_sysid == 0:
                raise ProcedureError(f"{name}: no autopilot heard")
            fut: asyncio.Future[int] = loop.create_future()
            self._acks[command] = fut
            self._send(command_long(self.ap_sysid, self.ap_compid, command, params,
                                    confirmation=attempt))
            try:
                while True:
                    async with asyncio.timeout(self.clock.to_real_delay(self.ack_timeout)):
                        result = await fut
                    if result != mav.MAV_RESULT_IN_PROGRESS:
                        break
                    fut = loop.create_future()
                    self._acks[command] = fut
            except TimeoutError:
                log.warning("command_ack_timeout", command=name, attempt=attempt + 1,
                            timeout_s=self.ack_timeout)
                continue
            finally:
                self._acks.pop(command, None)
            if result == mav.MAV_RESULT_TEMPORARILY_REJECTED and attempt < n:
                last = result_name(result)
                log.warning("command_temporarily_rejected", command=name, attempt=attempt + 1)
                await self.clock.sleep(self.ack_timeout)
                continue
            log.info("command_ack", command=name, result=result_name(result),
                     attempt=attempt + 1)
            return result
        raise ProcedureError(f"{name}: {last} after {n + 1} attempt(s)")

    async def _wait_for(self, cond: Callable[[], bool], limit: float | None,
                        what: str) -> None:
        """Wait until ``cond()`` holds (re-checked on every heartbeat, pose and EKF report),
        for at most ``limit`` seconds of the daemon's clock (None: no limit)."""
        deadline = None if limit is None else self._now() + limit
        while not cond():
            self._changed.clear()
            if deadline is None:
                await self._changed.wait()
                continue
            left = deadline - self._now()
            if left <= 0.0:
                raise ProcedureError(f"{what}: not seen within {limit:g} s")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self.clock.to_real_delay(left)):
                    await self._changed.wait()

    async def _set_mode(self, mode: str, *, retries: int | None = None,
                        confirm: bool = True) -> None:
        flavour = self.flavour or PX4
        res = await self._command(mav.MAV_CMD_DO_SET_MODE, mode_command_params(flavour, mode),
                                  retries=retries)
        if res != mav.MAV_RESULT_ACCEPTED:
            raise ProcedureError(f"set mode {mode}: refused ({result_name(res)})"
                                 + self._statustext_hint())
        if confirm:
            await self._wait_for(lambda: self.state.mode == mode, self.confirm_timeout,
                                 f"heartbeat in {mode}")

    async def _arm(self) -> None:
        res = await self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        if res != mav.MAV_RESULT_ACCEPTED:
            raise ProcedureError(f"arm: refused ({result_name(res)})" + self._statustext_hint())
        await self._wait_for(lambda: self.state.armed, self.confirm_timeout, "heartbeat armed")

    def _statustext_hint(self) -> str:
        t = self.state.extra.get("last_statustext")
        return f"; autopilot says: {t}" if t else ""

    # ----------------------------------------------------------------- the procedure
    def _step(self, name: str) -> None:
        self.procedure = name
        self.state.extra["procedure"] = name
        log.info("external_control_step", step=name, flavour=self.flavour)

    async def _procedure(self) -> None:
        try:
            await self._enter_external_control()
        except ProcedureError as exc:
            self.procedure = "failed"
            self.procedure_error = str(exc)
            self.state.extra["procedure"] = "failed"
            self.state.extra["procedure_error"] = str(exc)
            log.error("external_control_failed", reason=str(exc), flavour=self.flavour)

    async def _enter_external_control(self) -> None:
        self._step("waiting_link")
        await self._wait_for(lambda: self.state.link_alive, None, "autopilot heartbeat")
        flavour = self.flavour
        assert flavour is not None
        if self.offboard in (PX4, ARDUPILOT) and self.offboard != flavour:
            raise ProcedureError(f"offboard={self.offboard} but the autopilot is {flavour}")
        if flavour == ARDUPILOT:  # no local position before the EKF has an origin
            self._step("waiting_ekf")
            await self._wait_for(lambda: self.state.extra["ekf_ok"] is True, self.ekf_timeout,
                                 "EKF_STATUS_REPORT with a usable position")
        self._step("waiting_pose")
        await self._wait_for(lambda: self._latest is not None, self.ekf_timeout,
                             "LOCAL_POSITION_NED")
        if flavour == PX4:
            self._step("streaming")
            await self._wait_for(lambda: self._stream_since is not None, self.confirm_timeout,
                                 "setpoint stream")
            assert self._stream_since is not None
            await self.clock.sleep_until(self._stream_since + STREAM_BEFORE_OFFBOARD_S)
            self._step("set_mode")
            await self._set_mode("OFFBOARD")
        else:
            self._step("set_mode")
            await self._set_mode("GUIDED")
        self.entered = True
        if self.arm:
            if not self.state.armed:
                self._step("arming")
                await self._arm()
        else:
            self._step("waiting_for_pilot_to_arm")
            await self._wait_for(lambda: self.state.armed, None, "armed")
        if self.takeoff:
            await self._climb(flavour)
        elif flavour == ARDUPILOT:
            self._step("waiting_airborne")
            await self._wait_for(lambda: self._ardu_airborne, None, "airborne")
        if not self._external():
            raise ProcedureError(f"left external control during the procedure (mode "
                                 f"{self.state.mode}, armed {self.state.armed})")
        self._step("done")

    def _start_up(self) -> float:
        """The trajectory's start altitude, up, in the autopilot's frame."""
        z = self.ctx.start[2]
        return z if self.enu else -z

    async def _climb(self, flavour: str) -> None:
        target_up = self._start_up()
        assert self._ned is not None
        sx, sy, sz, _ = self.ctx.start
        if not self.ctx.fence.contains(sx, sy, sz):
            raise ProcedureError(f"climb: the trajectory's start ({sx:.2f}, {sy:.2f}, {sz:.2f}) "
                                 "is outside safety.geofence")

        def up() -> float:
            assert self._ned is not None
            return -self._ned[2]

        budget = abs(target_up - up()) / self.climb_speed + 15.0
        if flavour == ARDUPILOT:
            self._step("takeoff")
            res = await self._command(mav.MAV_CMD_NAV_TAKEOFF,
                                      (0, 0, 0, math.nan, math.nan, math.nan, target_up))
            if res != mav.MAV_RESULT_ACCEPTED:
                raise ProcedureError(f"takeoff: refused ({result_name(res)})"
                                     + self._statustext_hint())
            self._step("climbing")
            await self._wait_for(lambda: abs(up() - target_up) <= self.alt_tolerance, budget,
                                 f"altitude {target_up:.2f} m")
            self._ardu_airborne = True
            pose = self._latest
            assert pose is not None
            self._own = Setpoint(pose.x, pose.y, self.ctx.start[2], pose.yaw, 0, 0, 0, 0)
            return
        # PX4: climb by setpoint, ramped at climb_speed so each target is a small step
        self._step("climbing")
        pose = self._latest
        assert pose is not None
        x, y, yaw = pose.x, pose.y, pose.yaw
        sign = 1.0 if self.enu else -1.0  # mission-frame z per metre up
        z_up = up()
        deadline = self._now() + budget
        while abs(up() - target_up) > self.alt_tolerance:
            if self._now() > deadline:
                raise ProcedureError(f"climb to {target_up:.2f} m: at {up():.2f} m after "
                                     f"{budget:.0f} s")
            if not self._external():
                raise ProcedureError(f"climb: left external control (mode {self.state.mode}, "
                                     f"armed {self.state.armed})")
            step = self.climb_speed * self.stream_period
            z_up = min(target_up, z_up + step) if target_up >= z_up else \
                max(target_up, z_up - step)
            vz = 0.0 if z_up == target_up else math.copysign(self.climb_speed,
                                                             target_up - z_up)
            self._own = Setpoint(x, y, sign * z_up, yaw, 0.0, 0.0, sign * vz, 0.0)
            await self.clock.sleep(self.stream_period)
        self._own = Setpoint(x, y, sign * target_up, yaw, 0.0, 0.0, 0.0, 0.0)

    # ----------------------------------------------------------------- the plugin interface
    def _external(self) -> bool:
        return (self.flavour is not None and self.state.armed
                and self.state.mode == EXTERNAL_MODE[self.flavour])

    async def poses(self) -> AsyncIterator[Pose]:
        while not self._closed:
            await self._new.wait()
            self._new.clear()
            if self._latest is not None and not self._closed:
                yield self._latest

    def ready_reason(self) -> str | None:
        if self.unsupported and self.flavour is None:
            return self.unsupported
        if self.last_hb is None:
            return f"no heartbeat from the autopilot yet ({self.link.describe()})"
        if not self.state.link_alive:
            age = self._now() - self.last_hb
            return f"autopilot link lost: no heartbeat for {age:.1f} s"
        if self.procedure == "failed":
            return f"entering external control failed: {self.procedure_error}"
        assert self.flavour is not None
        if not self.state.armed:
            return "the vehicle is not armed" + (" (arm=false: the pilot arms it)"
                                                 if not self.arm else "")
        want = EXTERNAL_MODE[self.flavour]
        if self.state.mode != want:
            return f"the autopilot is in {self.state.mode}, not {want}"
        if self.offboard != "off" and self.procedure != "done":
            return f"entering external control: {self.procedure}"
        if self.flavour == ARDUPILOT and not self._ardu_airborne:
            return "not airborne (ArduPilot takes position targets only in flight)"
        return None

    def mission_started(self, t_mono: float) -> None:
        self._mission_t0 = t_mono

    def control(self, request: Mapping[str, Any]) -> dict[str, Any]:
        """``{"op": "disturb", ...}``: forwarded to a simulated autopilot (MAV_CMD_USER_1)."""
        if request.get("op") != "disturb":
            return {"success": False, "reason": f"mavlink does not know op {request.get('op')!r}"}
        kind = str(request.get("kind"))
        if kind not in DISTURB_CODES:
            return {"success": False, "reason": f"unknown disturbance {kind!r}"}
        if self.ap_sysid == 0:
            return {"success": False, "reason": "no autopilot heard"}
        try:
            off = request.get("offset", (0.0, 0.0, 0.0))
            offset = (float(off[0]), float(off[1]), float(off[2]))
            duration = float(request.get("duration", 8.0))
        except (TypeError, ValueError, IndexError) as exc:
            return {"success": False, "reason": str(exc)}
        self._send_disturbance(kind, duration, offset)
        return {"success": True, "reason": f"{kind} sent to the autopilot (only a simulated "
                                           "autopilot acts on it)"}
