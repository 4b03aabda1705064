"""``mavros://``: the vehicle through mavros (ROS 1), as the thesis's drones were flown.

    mavros://127.0.0.1:11311/mavros?offboard=px4&arm=true
    mavros://127.0.0.1:11311/uav1/mavros?pose=/mocap_node/uav1/pose&vision=1

The URL's host and port are the ROS master's, its path mavros's namespace (default ``/mavros``).

* Pose: ``<ns>/local_position/pose`` (geometry_msgs/PoseStamped) and velocity from
  ``<ns>/local_position/velocity_local`` (TwistStamped). mavros publishes them in ENU whatever
  the header's frame_id says; an NED mission is converted at this edge.
* State: ``<ns>/state`` (mavros_msgs/State: connected, armed, mode), read untyped so that every
  mavros version's State (with or without ``manual_input``) is accepted.
* Setpoints: ``<ns>/setpoint_raw/local`` (mavros_msgs/PositionTarget, MD5
  dedb0081aaf8cb20209737746bb49117): position, velocity feed-forward and yaw in ENU,
  acceleration and yaw rate ignored, re-sent at ``stream_rate`` Hz (PX4 leaves OFFBOARD when the
  stream stops for 0.5 s).
* Mocap (:mod:`swarmd.plugins.mocap`): ``pose=TOPIC`` takes the pose from a PoseStamped topic
  instead (velocity by differencing), and ``vision=1`` forwards it to ``<ns>/vision_pose/pose``.

The same safety rules as ``mavlink+*://``: nothing is armed or switched unless the URL says so
(``offboard=px4`` asks ``<ns>/set_mode`` for OFFBOARD once setpoints have streamed for a
second; ``arm=true`` then calls ``<ns>/cmd/arming``); a start is refused (``ready_reason``) while
mavros is not connected, its state is older than ``state_timeout`` s, no pose came, the
vehicle is not armed or not in OFFBOARD. The daemon bounds every setpoint before it gets here.
On close, if swarmd switched the vehicle to OFFBOARD, it asks for ``AUTO.LOITER`` (hold)
unless ``land_at_end=land`` (``AUTO.LAND``) or ``none``.

Other keys: ``name`` (the process's ROS node name), ``ip`` (the address the node binds,
default 127.0.0.1), ``service_timeout`` (s, default 2).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import time
from collections.abc import AsyncIterator, Mapping
from typing import Any, Self

import rospy
import structlog

from swarmd import rosmsg
from swarmd.core.trajectory import enu_to_ned, enu_to_ned_vel
from swarmd.errors import TransportError, UnknownPluginError
from swarmd.plugins.base import PluginQuery, Pose, Setpoint, VehicleContext, VehicleState
from swarmd.plugins.mocap import MocapSource, yaw_of
from swarmd.transports.ros_node import ensure_node, master_of

log = structlog.get_logger("swarmd.mavros")

_KEYS = {"offboard", "arm", "stream_rate", "state_timeout", "pose", "vision", "name", "ip",
         "land_at_end", "service_timeout"}
FRAME_LOCAL_NED = 1  # mavros converts: the fields are ENU on the ROS side
IGNORE_ACCEL_AND_YAW_RATE = 64 | 128 | 256 | 2048
EXTERNAL_MODE = "OFFBOARD"
END_MODES = {"hold": "AUTO.LOITER", "land": "AUTO.LAND", "none": ""}


def parse_state(buff: bytes) -> tuple[bool, bool, str]:
    """(connected, armed, mode) from a serialized mavros_msgs/State of any mavros version."""
    off = 12
    (flen,) = struct.unpack_from("<I", buff, off)
    off += 4 + flen
    connected, armed = bool(buff[off]), bool(buff[off + 1])
    rest = buff[off + 3:]  # after guided
    (n,) = struct.unpack_from("<I", rest, 0)
    if 4 + n + 1 != len(rest):  # a manual_input bool comes first (mavros >= 0.23)
        rest = rest[1:]
        (n,) = struct.unpack_from("<I", rest, 0)
    return connected, armed, rest[4:4 + n].decode("utf-8", "replace")


class MavrosVehicle:
    """The vehicle behind mavros (see the module docstring)."""

    def __init__(self, context: VehicleContext, *, master_uri: str, ns: str, node: str,
                 ip: str, offboard: str, arm: bool, stream_rate: float, state_timeout: float,
                 pose_topic: str | None, vision: bool, land_at_end: str,
                 service_timeout: float) -> None:
        self.ctx = context
        self.clock = context.clock
        self.master_uri = master_uri
        self.ns = ns
        self.node = node
        self.ip = ip
        self.offboard = offboard
        self.arm = arm
        self.stream_rate = stream_rate
        self.state_timeout = state_timeout
        self.pose_topic = pose_topic
        self.vision = vision
        self.land_at_end = land_at_end
        self.service_timeout = service_timeout
        self.ned = context.frame.upper() == "NED"
        self.state = VehicleState(flavour="mavros")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._handles: list[Any] = []
        self._sp_pub: Any = None
        self._sp_cls: Any = None
        self._mocap: MocapSource | None = None
        self._latest: Pose | None = None
        self._vel = (0.0, 0.0, 0.0)
        self._last_enu: tuple[float, float, float, float] | None = None
        self._hold: Setpoint | None = None  # streamed before the daemon's first setpoint
        self._new = asyncio.Event()
        self._closed = False
        self._setpoint: Setpoint | None = None
        self._state_at: float | None = None
        self._first_sp: float | None = None
        self._switched = False
        self.procedure = "off" if offboard == "off" else "waiting"
        self.procedure_error = ""
        self.setpoints_sent = 0

    @classmethod
    def from_url(cls, url: str, context: VehicleContext) -> Self:
        q = PluginQuery(url, _KEYS)
        text, num, flag = q.text, q.num, q.flag

        offboard = text("offboard", "off")
        if offboard not in ("off", "px4"):
            raise UnknownPluginError(f"{url}: offboard must be off or px4, got {offboard!r}")
        arm = flag("arm")
        if arm and offboard == "off":
            raise UnknownPluginError(f"{url}: arm=true needs offboard=px4")
        land = text("land_at_end", "hold")
        if land not in END_MODES:
            raise UnknownPluginError(f"{url}: land_at_end must be hold, land or none")
        pose = q.last("pose")
        if pose is not None and not pose.startswith("/"):
            raise UnknownPluginError(f"{url}: pose must be a topic such as /mocap_node/uav1/pose")
        vision = flag("vision")
        if vision and pose is None:
            raise UnknownPluginError(f"{url}: vision=1 needs pose=TOPIC (the mocap pose)")
        try:
            master = master_of(url)
        except Exception as exc:
            raise UnknownPluginError(str(exc)) from None
        ns = "/" + (q.parts.path.strip("/") or "mavros")
        return cls(context, master_uri=master, ns=ns,
                   node=text("name", f"swarmd_{context.drone_id}"),
                   ip=text("ip", "127.0.0.1"), offboard=offboard, arm=arm,
                   stream_rate=num("stream_rate", 20.0, 2.0, 200.0),
                   state_timeout=num("state_timeout", 3.0, 0.1, 60.0), pose_topic=pose,
                   vision=vision, land_at_end=land,
                   service_timeout=num("service_timeout", 2.0, 0.1, 30.0))

    # -- life cycle ------------------------------------------------------------------------------

    async def __aenter__(self) -> Self:
        self._loop = asyncio.get_running_loop()
        try:
            await asyncio.to_thread(self._open_blocking)
        except TransportError as exc:
            raise UnknownPluginError(f"mavros: {exc}") from exc
        return self

    def _open_blocking(self) -> None:
        ensure_node(self.master_uri, self.ip, self.node)
        ns = self.ns
        loop = self._loop
        assert loop is not None
        self._sp_cls = rosmsg.message_class("mavros_msgs/PositionTarget")
        self._sp_pub = rospy.Publisher(f"{ns}/setpoint_raw/local", self._sp_cls, queue_size=4)
        self._handles.append(self._sp_pub)
        self._handles.append(rospy.Subscriber(f"{ns}/state", rospy.AnyMsg, self._on_state,
                                              queue_size=4, tcp_nodelay=True))
        if self.pose_topic is None:
            self._handles.append(rospy.Subscriber(
                f"{ns}/local_position/pose", rosmsg.message_class("geometry_msgs/PoseStamped"),
                self._on_pose, queue_size=4, tcp_nodelay=True))
            self._handles.append(rospy.Subscriber(
                f"{ns}/local_position/velocity_local",
                rosmsg.message_class("geometry_msgs/TwistStamped"), self._on_velocity,
                queue_size=4, tcp_nodelay=True))
        else:
            self._mocap = MocapSource(self.pose_topic, self._mocap_pose,
                                      f"{ns}/vision_pose/pose" if self.vision else None)
            self._mocap.open(loop)

    async def __aexit__(self, *exc: object) -> None:
        self._closed = True
        self._new.set()
        end = END_MODES[self.land_at_end]
        if self._switched and end:
            ok = await asyncio.to_thread(self._set_mode, end)
            log.info("mavros_end_mode", mode=end, sent=ok)
        handles, self._handles = self._handles, []
        mocap, self._mocap = self._mocap, None
        self._sp_pub = None

        def unregister() -> None:
            if mocap is not None:
                mocap.close()
            for h in handles:
                with contextlib.suppress(Exception):
                    h.unregister()

        await asyncio.to_thread(unregister)

    # -- rospy threads -> loop -------------------------------------------------------------------

    def _post(self, fn: Any, *args: Any) -> None:
        loop = self._loop
        if loop is not None and not self._closed:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    def _on_state(self, msg: Any) -> None:
        try:
            state = parse_state(bytes(msg._buff))
        except (struct.error, IndexError):
            return
        self._post(self._state_in, *state)

    def _state_in(self, connected: bool, armed: bool, mode: str) -> None:
        st = self.state
        st.connected, st.armed, st.mode = connected, armed, mode
        self._state_at = self.clock.monotonic()
        st.link_alive = connected

    def _on_velocity(self, msg: Any) -> None:
        v = msg.twist.linear
        self._post(self._velocity_in, float(v.x), float(v.y), float(v.z))

    def _velocity_in(self, vx: float, vy: float, vz: float) -> None:
        self._vel = (vx, vy, vz)

    def _on_pose(self, msg: Any) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        self._post(self._pose_in, float(p.x), float(p.y), float(p.z),
                   yaw_of(q.x, q.y, q.z, q.w), None)

    def _mocap_pose(self, x: float, y: float, z: float, yaw: float) -> None:
        now = self.clock.monotonic()
        prev = self._last_enu
        if prev is not None and now - prev[3] > 1e-3:  # ENU velocity by differencing
            dt = now - prev[3]
            self._vel = ((x - prev[0]) / dt, (y - prev[1]) / dt, (z - prev[2]) / dt)
        self._last_enu = (x, y, z, now)
        self._pose_in(x, y, z, yaw, now)

    def _pose_in(self, x: float, y: float, z: float, yaw: float, now: float | None) -> None:
        if not all(math.isfinite(v) for v in (x, y, z, yaw)):
            return
        t = self.clock.monotonic() if now is None else now
        vx, vy, vz = self._vel
        if self.ned:
            x, y, z, yaw = enu_to_ned(x, y, z, yaw)
            vx, vy, vz, _ = enu_to_ned_vel(vx, vy, vz, 0.0)
        self._latest = Pose(x, y, z, yaw, vx, vy, vz, t)
        self._new.set()

    # -- the plugin interface --------------------------------------------------------------------

    async def poses(self) -> AsyncIterator[Pose]:
        while not self._closed:
            await self._new.wait()
            self._new.clear()
            if self._latest is not None and not self._closed:
                yield self._latest

    def send_setpoint(self, sp: Setpoint) -> None:
        self._setpoint = sp

    def _publish(self, sp: Setpoint) -> None:
        pub = self._sp_pub
        if pub is None:
            return
        x, y, z, yaw, vx, vy, vz = sp.x, sp.y, sp.z, sp.yaw, sp.vx, sp.vy, sp.vz
        if self.ned:
            x, y, z, yaw = enu_to_ned(x, y, z, yaw)
            vx, vy, vz, _ = enu_to_ned_vel(vx, vy, vz, 0.0)
        msg = self._sp_cls(coordinate_frame=FRAME_LOCAL_NED, type_mask=IGNORE_ACCEL_AND_YAW_RATE,
                           yaw=yaw, yaw_rate=0.0)
        msg.header.stamp = rospy.Time.from_sec(time.time())
        msg.position.x, msg.position.y, msg.position.z = x, y, z
        msg.velocity.x, msg.velocity.y, msg.velocity.z = vx, vy, vz
        try:
            pub.publish(msg)
            self.setpoints_sent += 1
        except Exception as exc:  # rospy.ROSException after shutdown
            log.warning("mavros_setpoint_failed", error=str(exc))

    async def run(self) -> None:
        """Stream the newest setpoint at ``stream_rate`` Hz; switch to OFFBOARD (and arm) if
        asked, once setpoints have streamed for a second."""
        period = 1.0 / self.stream_rate
        loop = asyncio.get_running_loop()
        while not self._closed:
            await asyncio.sleep(period)
            now = self.clock.monotonic()
            st = self.state
            if self._state_at is not None and now - self._state_at > self.state_timeout:
                st.link_alive = False
            sp = self._setpoint
            if sp is None and self.offboard != "off" and self._latest is not None:
                if self._hold is None:  # PX4 needs a stream before OFFBOARD: hold where it is
                    p = self._latest
                    self._hold = Setpoint(p.x, p.y, p.z, p.yaw, 0.0, 0.0, 0.0, 0.0)
                sp = self._hold
            if sp is None:
                continue
            self._publish(sp)
            if self._first_sp is None:
                self._first_sp = loop.time()
            if self.procedure == "waiting" and loop.time() - self._first_sp >= 1.0 \
                    and st.connected:
                self.procedure = "switching"
                await self._enter_offboard()

    async def _enter_offboard(self) -> None:
        log.info("mavros_offboard", step="set_mode", mode=EXTERNAL_MODE)
        if not await asyncio.to_thread(self._set_mode, EXTERNAL_MODE):
            self.procedure, self.procedure_error = "failed", f"set_mode {EXTERNAL_MODE} refused"
            log.error("mavros_offboard_failed", reason=self.procedure_error)
            return
        self._switched = True
        if self.arm:
            log.info("mavros_offboard", step="arm")
            if not await asyncio.to_thread(self._arming, True):
                self.procedure, self.procedure_error = "failed", "arming refused"
                log.error("mavros_offboard_failed", reason=self.procedure_error)
                return
        self.procedure = "done"
        log.info("mavros_offboard", step="done")

    def _call(self, name: str, srv: str, **fields: Any) -> Any:
        cls = rosmsg.service_class(srv)
        try:
            rospy.wait_for_service(name, timeout=self.service_timeout)
            return rospy.ServiceProxy(name, cls)(cls._request_class(**fields))
        except (rospy.ROSException, rospy.ServiceException, OSError) as exc:
            log.warning("mavros_service_failed", service=name, error=str(exc))
            return None

    def _set_mode(self, mode: str) -> bool:
        reply = self._call(f"{self.ns}/set_mode", "mavros_msgs/SetMode", base_mode=0,
                           custom_mode=mode)
        return bool(reply is not None and reply.mode_sent)

    def _arming(self, value: bool) -> bool:
        reply = self._call(f"{self.ns}/cmd/arming", "mavros_msgs/CommandBool", value=value)
        return bool(reply is not None and reply.success)

    def ready_reason(self) -> str | None:
        st = self.state
        if self._state_at is None:
            return f"no state from mavros yet ({self.ns}/state on {self.master_uri})"
        if not st.link_alive:
            age = self.clock.monotonic() - self._state_at
            return ("mavros is not connected to the autopilot" if age <= self.state_timeout
                    else f"mavros state is {age:.1f} s old")
        if self._latest is None:
            return f"no pose yet ({self.pose_topic or self.ns + '/local_position/pose'})"
        if self.procedure == "failed":
            return f"entering OFFBOARD failed: {self.procedure_error}"
        if not st.armed:
            return "the vehicle is not armed" + (" (arm=false: the pilot arms it)"
                                                 if not self.arm else "")
        if st.mode != EXTERNAL_MODE:
            return f"the autopilot is in {st.mode or 'an unknown mode'}, not {EXTERNAL_MODE}"
        return None

    def mission_started(self, t_mono: float) -> None:
        pass

    def control(self, request: Mapping[str, Any]) -> dict[str, Any]:
        return {"success": False, "reason": "mavros:// has no control operations"}
