"""Real `swarmd run` processes over ros:// through a real (loopback) rosmaster.

The daemons are the integration conftest's Swarm with the transport URL switched to ros://.
The "thesis node" is a plain rospy node run by Debian's /usr/bin/python3 without swarmd: it
builds the thesis's message (figure 3.3) from its text with genpy and publishes only that.
The services are called with Debian's ``rosservice`` command.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import textwrap
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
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
SYSTEM_PYTHON = "/usr/bin/python3"


@pytest.fixture
def master() -> Any:
    from swarmd.transports.ros_node import session_master

    return session_master()


def ros_swarm(factory: SwarmFactory, master: Any, drones: int = 2,
              query: str = "") -> tuple[Swarm, str]:
    """A Swarm of the thesis mission whose daemons talk over ros:// on a fresh topic."""
    s = factory(thesis_preset(drones=drones))
    topic = f"/it_{uuid.uuid4().hex[:10]}/gamma"
    for node in s.nodes.values():
        url = f"ros://127.0.0.1:{master.port}{topic}?name=swarmd_{node.id}_{uuid.uuid4().hex[:6]}"
        if query:
            url += "&" + query
        text = re.sub(r'^url = "udp://[^"]*"$', f'url = "{url}"', node.config.read_text(),
                      count=1, flags=re.M)
        node.config.write_text(text)
        node.env.update({"ROS_HOME": master.home})
    return s, topic


def test_two_daemons_over_ros_complete_the_thesis_mission(swarm_factory: SwarmFactory,
                                                          master: Any) -> None:
    """Two daemons exchanging gamma over ros:// through a real master fly the thesis mission
    in consensus, arrive together, prefer each other's SwarmdGamma over the thesis message,
    and stop cleanly on SIGTERM."""
    s, _ = ros_swarm(swarm_factory, master)
    s.start()
    at = s.start_all("consensus")
    for d, other in (("drone1", "drone2"), ("drone2", "drone1")):
        s.wait_status(d, lambda st, o=other: o in s.neighbour_ids(st), 30, f"{other} heard")
    arrivals = {}
    for d in s.ids:
        st = s.wait_status(d, lambda st: bool(st["arrived_wall"]), 60, "mission accomplished")
        arrivals[d] = st["arrived_wall"] - at
        assert st["counters"]["rx_accepted"] > 50, st["counters"]
        assert not st["counters"]["rejected"].get("stale"), st["counters"]["rejected"]
    assert abs(arrivals["drone1"] - arrivals["drone2"]) < 0.5, arrivals
    assert 38.0 < arrivals["drone1"] < 45.0, arrivals
    s.stop()
    for d in s.ids:
        assert s[d].returncode == 0, s[d].log_tail()
        text = s[d].log.read_text()
        assert "thesis_superseded" in text  # the daemon_ready line lists the transport


THESIS_NODE = textwrap.dedent('''
    import sys, time
    import genpy.dynamic, rospy
    TEXT = "Header header\\nstring owner\\nfloat64 gamma\\n"
    HEADER = "uint32 seq\\ntime stamp\\nstring frame_id\\n"
    cat = TEXT + "\\n" + "=" * 80 + "\\nMSG: std_msgs/Header\\n" + HEADER
    Gamma = genpy.dynamic.generate_dynamic("thesis_consensus/Gamma", cat)["thesis_consensus/Gamma"]
    assert Gamma._md5sum == "784fcd3ba0928e6ec15ab9e6dc6f431d", Gamma._md5sum
    rospy.init_node("thesis_node", disable_signals=True, disable_rosout=True)
    pub = rospy.Publisher(sys.argv[1], Gamma, queue_size=10)
    print("ready", flush=True)
    gamma = 0.0
    while not rospy.is_shutdown():
        msg = Gamma(owner=sys.argv[2], gamma=gamma)
        msg.header.stamp = rospy.Time.now()
        pub.publish(msg)
        gamma += 0.05
        time.sleep(0.05)
''')


@pytest.fixture
def thesis_node(master: Any, tmp_path: Path) -> Iterator[Callable[[str, str], None]]:
    procs: list[subprocess.Popen[bytes]] = []

    def start(topic: str, owner: str) -> None:
        env = {k: v for k, v in master.env.items() if k not in ("PYTHONPATH",)}
        script = tmp_path / "thesis_node.py"
        script.write_text(THESIS_NODE)
        procs.append(subprocess.Popen([SYSTEM_PYTHON, str(script), topic, owner], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT))

    yield start
    for p in procs:
        p.terminate()
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        if p.stdout is not None:
            p.stdout.close()


@pytest.mark.skipif(not os.path.exists(SYSTEM_PYTHON), reason="no /usr/bin/python3")
def test_a_plain_rospy_node_with_the_thesis_message_is_a_neighbour(
        swarm_factory: SwarmFactory, master: Any,
        thesis_node: Callable[[str, str], None]) -> None:
    """A plain rospy node (no swarmd) publishing only the thesis's message for drone2 under
    another package name is accepted as drone1's neighbour, its gamma rising."""
    s, topic = ros_swarm(swarm_factory, master)
    s.start("drone1")
    thesis_node(topic, "drone2")
    s.ids = ["drone1"]
    s.start_all("consensus")
    first = s.wait_status("drone1", lambda st: "drone2" in s.neighbour_ids(st), 30,
                          "the thesis node is a neighbour")
    g0 = next(n for n in first["neighbours"] if n["peer"] == "drone2")["gamma"]
    later = s.wait_status(
        "drone1",
        lambda st: any(n["peer"] == "drone2" and n["gamma"] > g0 + 0.2 for n in st["neighbours"]),
        10, "the thesis node's gamma advances")
    assert later["counters"]["rx_accepted"] >= 5
    assert later["transport"]["received"] >= 5
    s.stop()
    assert s["drone1"].returncode == 0


def rosservice_call(master: Any, pkg_dir: Path, service: str, cmd: bool) -> tuple[bool, int]:
    env = {**master.env, "PYTHONPATH": str(pkg_dir)}
    out = subprocess.run(["rosservice", "call", service, "true" if cmd else "false"], env=env,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    success = re.search(r"success:\s*(True|False)", out.stdout)
    code = re.search(r"exit_code:\s*(\d+)", out.stdout)
    assert success and code, out.stdout
    return success.group(1) == "True", int(code.group(1))


@pytest.mark.skipif(shutil.which("rosservice") is None, reason="rosservice is not installed")
def test_services_answer_the_thesis_exit_code_table(swarm_factory: SwarmFactory, master: Any,
                                                    tmp_path: Path) -> None:
    """`rosservice call` on /drone1/trajectory and /drone1/consensus gets the thesis's
    success and exit codes: SUCCESS, ESCALATION, ALREADY_DONE and FAILURE."""
    from swarmd.rosmsg import write_python_package

    pkg_dir = tmp_path / "rospkgs"
    write_python_package(pkg_dir)
    s, _ = ros_swarm(swarm_factory, master, drones=1)
    s.start()

    def call(service: str, cmd: bool) -> tuple[bool, int]:
        return rosservice_call(master, pkg_dir, f"/drone1/{service}", cmd)

    assert call("consensus", False) == (True, 2)  # stop from idle: ALREADY_DONE
    assert call("trajectory", True) == (True, 0)  # start trajectory: SUCCESS
    assert call("consensus", True) == (True, 1)  # consensus from trajectory: ESCALATION
    assert call("consensus", True) == (True, 2)  # again: ALREADY_DONE
    s.wait_status("drone1", lambda st: st["gamma"] > 10.0, 30, "flown away from the start")
    assert call("consensus", False) == (True, 0)  # stop: SUCCESS, now idle mid-path
    assert call("trajectory", True) == (False, 3)  # too far from the start: FAILURE
    st = s["drone1"].status()
    assert st is not None and st["mode"] == "idle"
    s.stop()
    assert s["drone1"].returncode == 0
