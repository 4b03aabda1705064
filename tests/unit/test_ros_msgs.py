"""ROS 1 types built at run time, the frame header the ros:// transport reads, URL checks."""

from __future__ import annotations

import importlib.util
import struct

import pytest

from swarmd.errors import ConfigError, UnknownPluginError
from swarmd.wire import Codec, GammaMessage

pytestmark = pytest.mark.skipif(importlib.util.find_spec("genpy") is None
                                or importlib.util.find_spec("rospy") is None,
                                reason="ROS 1 (python3-rospy, python3-genpy) is not installed")


@pytest.mark.parametrize("type_name", ["swarmd_msgs/ConsensusGamma", "mavros_msgs/PositionTarget",
                                       "geometry_msgs/PoseStamped", "std_msgs/Header",
                                       "geometry_msgs/TwistStamped"])
def test_built_types_have_the_reference_md5(type_name: str) -> None:
    """Each type built from its text has the MD5 of the original (thesis, mavros, ROS)."""
    from swarmd import rosmsg

    assert rosmsg.message_class(type_name)._md5sum == rosmsg.KNOWN_MD5[type_name]


def test_thesis_message_md5_does_not_depend_on_the_package_name() -> None:
    """The thesis's message built under another name keeps its MD5 and takes that name."""
    from swarmd import rosmsg

    cls = rosmsg.message_class("consensus/GammaParameter",
                               rosmsg.MSGS["swarmd_msgs/ConsensusGamma"])
    assert cls._type == "consensus/GammaParameter"
    assert cls._md5sum == "784fcd3ba0928e6ec15ab9e6dc6f431d"


def test_service_has_the_thesis_fields_and_exit_code_constants() -> None:
    """The thesis's service takes ``bool cmd`` and answers success and the four exit codes."""
    from swarmd import rosmsg

    srv = rosmsg.service_class("swarmd_msgs/ConsensusCommand")
    assert srv._request_class().cmd is False
    resp = srv._response_class(success=True, exit_code=1)
    assert (resp.SUCCESS, resp.ESCALATION, resp.ALREADY_DONE, resp.FAILURE) == (0, 1, 2, 3)
    assert len(srv._md5sum) == 32


def test_frame_header_matches_the_codec() -> None:
    """parse_frame_header reads back every field Codec.encode wrote, signed or not."""
    from swarmd.transports.ros import parse_frame_header

    msg = GammaMessage("drone2", "mission-x", 123456789, 42, 1700000000.25, 12.5, 0.97, 2)
    for key in (None, b"k" * 32):
        frame = Codec("drone2", "mission-x", key=key).encode(msg)
        assert parse_frame_header(frame) == msg
    assert parse_frame_header(b"not a frame at all, just bytes that are long enough.") is None
    assert parse_frame_header(b"short") is None


def _state(manual_input: bool, mode: str) -> bytes:
    frame_id = b"map"
    out = struct.pack("<III", 7, 1, 2) + struct.pack("<I", len(frame_id)) + frame_id
    out += bytes([1, 1, 0]) + (bytes([1]) if manual_input else b"")
    return out + struct.pack("<I", len(mode)) + mode.encode() + bytes([4])


@pytest.mark.parametrize("manual_input", [False, True])
def test_mavros_state_parses_with_and_without_manual_input(manual_input: bool) -> None:
    """mavros_msgs/State of either layout gives connected, armed and the mode."""
    from swarmd.plugins.mavros import parse_state

    assert parse_state(_state(manual_input, "OFFBOARD")) == (True, True, "OFFBOARD")


@pytest.mark.parametrize(("url", "needle"), [
    ("ros://127.0.0.1:11311/g?bogus=1", "bogus"),
    ("ros://127.0.0.1:11311/g?thesis=yes", "thesis"),
    ("ros://127.0.0.1:11311/g?queue=0", "queue"),
    ("ros://127.0.0.1:11311/g?rich_topic=/g", "rich_topic"),
    ("ros://127.0.0.1:11311/bad topic", "topic"),
    ("ros://127.0.0.1:11311/g?thesis_type=nopackage", "thesis_type"),
    ("ros://127.0.0.1:99999/g", "port"),
])
def test_ros_bad_url_is_a_config_error(url: str, needle: str) -> None:
    """A bad ros:// URL raises ConfigError naming the culprit, without touching the network."""
    from swarmd.transports.base import TransportContext
    from swarmd.transports.ros import RosTransport

    with pytest.raises(ConfigError, match=needle):
        RosTransport.from_url(url, TransportContext("drone1", "m"))


def test_ros_url_defaults() -> None:
    """ros:// defaults to the loopback master, the thesis topic and the drone's namespace."""
    from swarmd.transports.base import TransportContext
    from swarmd.transports.ros import RosTransport

    t = RosTransport.from_url("ros://", TransportContext("drone1", "m"))
    assert (t.master_uri, t.topic, t.rich_topic, t.ns, t.ip) == (
        "http://127.0.0.1:11311", "/consensus/gamma", "/consensus/gamma_swarmd", "/drone1",
        "127.0.0.1")


@pytest.mark.parametrize(("query", "needle"), [
    ("arm=true", "offboard"),
    ("offboard=ardupilot", "offboard"),
    ("vision=1", "pose"),
    ("pose=relative/topic", "pose"),
    ("stream_rate=1", "stream_rate"),
    ("colour=red", "colour"),
])
def test_mavros_bad_url_is_refused(query: str, needle: str) -> None:
    """A bad mavros:// URL is refused naming the key (arming needs offboard, vision a pose)."""
    from swarmd.clock import Clock
    from swarmd.plugins.base import VehicleContext
    from swarmd.plugins.mavros import MavrosVehicle

    ctx = VehicleContext("drone1", "ENU", (0.0, 0.0, 1.0, 0.0), Clock())
    with pytest.raises(UnknownPluginError, match=needle):
        MavrosVehicle.from_url(f"mavros://127.0.0.1:11311/mavros?{query}", ctx)
