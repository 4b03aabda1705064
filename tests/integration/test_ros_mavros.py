"""A `swarmd run` process flying through mavros:// against a small mavros-like node.

mavros is not packaged in Debian, so the node here stands in for it: it lives in the test
process (rospy, the session's loopback master), publishes ``<ns>/state``,
``<ns>/local_position/pose`` and ``velocity_local`` at 50 Hz, serves ``<ns>/set_mode`` and
``<ns>/cmd/arming`` with mavros's service types, and moves its pose towards the position of
each PositionTarget received on ``<ns>/setpoint_raw/local``. It is not mavros: it checks the
topics, types (by MD5, in the rospy handshake) and the procedure, not mavros's own behaviour.
"""

from __future__ import annotations

import importlib.util
import math
import re
import shutil
import threading
import uuid
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import pytest

from swarmd.core.generators import thesis_preset

if TYPE_CHECKING:
    from conftest import Swarm

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(importlib.util.find_spec("rospy") is None
                       or shutil.which("rosmaster") is None,
                       reason="ROS 1 (python3-rospy, python3-rosmaster) is not installed"),
]

SwarmFactory = Callable[..., "Swarm"]


class FakeMavros:
    """A mavros-like node in this process (see the module docstring)."""

    def __init__(self, ns: str, start: tuple[float, float, float]) -> None:
        import rospy

        from swarmd import rosmsg
        from swarmd.transports.ros_node import ensure_node, session_master

        master = session_master()
        ensure_node(master.uri, "127.0.0.1", "swarmd_tests")
        self.ns = ns
        self.pos = list(start)
        self.target: list[float] | None = None
        self.armed = False
        self.mode = "POSCTL"
        self.modes: list[str] = []
        self.arm_calls: list[bool] = []
        self.setpoints = 0
        self.last_setpoint: Any = None
        self._stop = threading.Event()
        self.State = rosmsg.message_class("mavros_msgs/State")
        self.PoseStamped = rosmsg.message_class("geometry_msgs/PoseStamped")
        self.TwistStamped = rosmsg.message_class("geometry_msgs/TwistStamped")
        set_mode = rosmsg.service_class("mavros_msgs/SetMode")
        arming = rosmsg.service_class("mavros_msgs/CommandBool")
        self.handles: list[Any] = [
            rospy.Subscriber(f"{ns}/setpoint_raw/local",
                             rosmsg.message_class("mavros_msgs/PositionTarget"),
                             self._on_setpoint, tcp_nodelay=True, queue_size=10),
            rospy.Service(f"{ns}/set_mode", set_mode, self._on_set_mode),
            rospy.Service(f"{ns}/cmd/arming", arming, self._on_arming),
        ]
        self.pubs = {
            "state": rospy.Publisher(f"{ns}/state", self.State, queue_size=2),
            "pose": rospy.Publisher(f"{ns}/local_position/pose", self.PoseStamped,
                                    queue_size=2),
            "vel": rospy.Publisher(f"{ns}/local_position/velocity_local", self.TwistStamped,
                                   queue_size=2),
        }
        self._resp_mode = set_mode._response_class
        self._resp_arm = arming._response_class
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_setpoint(self, msg: Any) -> None:
        self.setpoints += 1
        self.last_setpoint = msg
        self.target = [msg.position.x, msg.position.y, msg.position.z]

    def _on_set_mode(self, req: Any) -> Any:
        self.modes.append(req.custom_mode)
        ok = req.custom_mode != "OFFBOARD" or self.setpoints > 0  # PX4 wants a stream first
        if ok:
            self.mode = req.custom_mode
        return self._resp_mode(mode_sent=ok)

    def _on_arming(self, req: Any) -> Any:
        self.arm_calls.append(req.value)
        self.armed = req.value
        return self._resp_arm(success=True, result=0)

    def _run(self) -> None:
        k = 0
        dt = 0.02
        while not self._stop.wait(dt):
            vel = [0.0, 0.0, 0.0]
            if self.target is not None and self.armed and self.mode == "OFFBOARD":
                for i in range(3):
                    step = (self.target[i] - self.pos[i]) * min(1.0, 4.0 * dt)
                    self.pos[i] += step
                    vel[i] = step / dt
            pose = self.PoseStamped()
            pose.header.frame_id = "map"
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = self.pos
            pose.pose.orientation.w = 1.0
            self.pubs["pose"].publish(pose)
            twist = self.TwistStamped()
            twist.twist.linear.x, twist.twist.linear.y, twist.twist.linear.z = vel
            self.pubs["vel"].publish(twist)
            if k % 10 == 0:
                self.pubs["state"].publish(self.State(connected=True, armed=self.armed,
                                                      guided=True, mode=self.mode))
            k += 1

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        for h in [*self.handles, *self.pubs.values()]:
            if hasattr(h, "shutdown"):
                h.shutdown("test over")
            else:
                h.unregister()


@pytest.fixture
def fake_mavros() -> Iterator[Callable[[str, tuple[float, float, float]], FakeMavros]]:
    made: list[FakeMavros] = []

    def make(ns: str, start: tuple[float, float, float]) -> FakeMavros:
        made.append(FakeMavros(ns, start))
        return made[-1]

    yield make
    for f in made:
        f.close()


def mavros_swarm(factory: SwarmFactory, query: str) -> tuple[Swarm, str, Any]:
    from swarmd.transports.ros_node import session_master

    master = session_master()
    s = factory(thesis_preset(drones=1), time_scale=2.0)
    ns = f"/fake_{uuid.uuid4().hex[:8]}/mavros"
    node = s["drone1"]
    url = f"mavros://127.0.0.1:{master.port}{ns}?name=swarmd_mavros_{uuid.uuid4().hex[:6]}"
    text = re.sub(r'^url = "sim://[^"]*"$', f'url = "{url}&{query}"', node.config.read_text(),
                  count=1, flags=re.M)
    node.config.write_text(text)
    node.env["ROS_HOME"] = master.home
    st = s.mission.drone("drone1").trajectory.start
    return s, ns, (st.x, st.y, st.z)


def test_mavros_plugin_enters_offboard_arms_and_flies_the_trajectory(
        swarm_factory: SwarmFactory, fake_mavros: Callable[..., FakeMavros]) -> None:
    """With offboard=px4&arm=true the plugin streams setpoints, asks for OFFBOARD, arms, and
    a started trajectory moves the vehicle along PositionTargets; on SIGTERM it asks for
    AUTO.LOITER and the daemon exits 0."""
    s, ns, start = mavros_swarm(swarm_factory, "offboard=px4&arm=true")
    fake = fake_mavros(ns, start)
    s.start()
    s.wait_until(lambda: fake.armed and fake.mode == "OFFBOARD", 30, "OFFBOARD and armed",
                 s.logs)
    assert fake.modes[0] == "OFFBOARD" and fake.arm_calls == [True]
    s.wait_status("drone1", lambda st: st["vehicle"].get("mode") == "OFFBOARD"
                  and st["vehicle"].get("armed") is True, 10, "the daemon sees OFFBOARD, armed")
    r = s["drone1"].call({"op": "start", "service": "trajectory"})
    assert r["exit_code"] == 0, r
    s.wait_status("drone1", lambda st: st["gamma"] > 6.0, 30, "gamma past 6 s")
    moved = math.dist(fake.pos, start)
    assert moved > 0.5, (fake.pos, start)
    sp = fake.last_setpoint
    assert sp.coordinate_frame == 1 and sp.type_mask & 64 and not sp.type_mask & 1
    s.stop()
    assert s["drone1"].returncode == 0, s["drone1"].log_tail()
    assert fake.modes[-1] == "AUTO.LOITER"


def test_mavros_start_is_refused_until_the_vehicle_is_armed(
        swarm_factory: SwarmFactory, fake_mavros: Callable[..., FakeMavros]) -> None:
    """With offboard=off nothing is switched or armed, and a start answers FAILURE saying the
    vehicle is not armed."""
    s, ns, start = mavros_swarm(swarm_factory, "offboard=off")
    fake = fake_mavros(ns, start)
    s.start()
    s.wait_status("drone1", lambda st: st["vehicle"].get("connected") is True, 20,
                  "mavros state received")
    r = s["drone1"].call({"op": "start", "service": "trajectory"})
    assert r["exit_code"] == 3 and "not armed" in r["reason"], r
    assert fake.modes == [] and fake.arm_calls == []
    s.stop()
    assert s["drone1"].returncode == 0
