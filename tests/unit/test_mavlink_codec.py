"""The MAVLink facts and codec the plugin and the simulated autopilot share (no sockets)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.clock import FakeClock
from swarmd.errors import UnknownPluginError
from swarmd.plugins.base import Setpoint, VehicleContext
from swarmd.plugins.mavlink import MavlinkVehicle
from swarmd.plugins.mavlink_proto import (
    SETPOINT_TYPE_MASK,
    Codec,
    NedSetpoint,
    decode_mode,
    decode_mode_command,
    ekf_position_usable,
    encode_mode,
    heartbeat,
    load_signing_key,
    mode_command_params,
    setpoint_message,
)


def test_setpoint_type_mask_uses_position_velocity_and_yaw_only() -> None:
    """The type_mask ignores acceleration (bits 6-8) and yaw rate (bit 11) and nothing else."""
    assert SETPOINT_TYPE_MASK == 0b0000_1001_1100_0000 == 2496
    msg = Codec(1, 1).parse(Codec(2, 191).pack(
        setpoint_message(NedSetpoint(1, 2, -3, 0.5, 0.1, 0.2, -0.3), 7, 1, 1)))[0]
    assert msg.type_mask == 2496 and msg.coordinate_frame == mav.MAV_FRAME_LOCAL_NED == 1
    assert (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz) == pytest.approx((1, 2, -3, .1, .2, -.3))
    assert msg.yaw == pytest.approx(0.5) and msg.time_boot_ms == 7


@pytest.mark.parametrize(("flavour", "mode", "custom"), [
    ("px4", "OFFBOARD", 6 << 16),
    ("px4", "AUTO.LOITER", (4 << 16) | (3 << 24)),
    ("px4", "AUTO.LAND", (4 << 16) | (6 << 24)),
    ("px4", "POSCTL", 3 << 16),
    ("ardupilot", "GUIDED", 4),
    ("ardupilot", "LAND", 9),
    ("ardupilot", "STABILIZE", 0),
])
def test_custom_modes_round_trip(flavour: str, mode: str, custom: int) -> None:
    """Each flavour's heartbeat custom_mode and DO_SET_MODE parameters encode and decode."""
    assert encode_mode(flavour, mode) == custom
    assert decode_mode(flavour, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom) == mode
    p = mode_command_params(flavour, mode)
    assert p[0] == mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert decode_mode_command(flavour, *p) == mode


def test_px4_offboard_command_is_main_mode_6() -> None:
    """PX4's OFFBOARD is asked as custom main mode 6, sub mode 0; GUIDED is ArduCopter's 4."""
    assert mode_command_params("px4", "OFFBOARD") == (1.0, 6.0, 0.0)
    assert mode_command_params("ardupilot", "GUIDED") == (1.0, 4.0, 0.0)


def test_parser_keeps_partial_frames_between_reads() -> None:
    """Frames split across reads, byte by byte, come out whole and in order."""
    tx = Codec(1, 1)
    data = b"".join(tx.pack(heartbeat(2, 12, 1, k, 3)) for k in range(3))
    rx = Codec(2, 191)
    got = []
    for i in range(len(data)):
        got += rx.parse(data[i:i + 1])
    assert [m.custom_mode for m in got] == [0, 1, 2] and not rx.errors


def test_corrupt_frames_and_garbage_are_counted_not_raised() -> None:
    """A bad CRC and leading garbage are counted by reason; the good frame after them parses."""
    tx = Codec(1, 1)
    good = tx.pack(heartbeat(2, 12, 1, 5, 3))
    bad = bytearray(tx.pack(heartbeat(2, 12, 1, 6, 3)))
    bad[-1] ^= 0xFF
    rx = Codec(2, 191)
    got = rx.parse(b"\x01\x02garbage" + bytes(bad) + good)
    assert [m.custom_mode for m in got] == [5]
    assert rx.errors.get("bad_crc") == 1 and rx.errors.get("bad_prefix", 0) >= 1


def test_signing_accepts_the_key_and_refuses_others_and_unsigned() -> None:
    """With a key, signed frames from the same key parse; another key's and unsigned frames
    are refused as bad signatures."""
    key = bytes(range(32))
    signed = Codec(1, 1, key, now=lambda: 1.7e9).pack(heartbeat(2, 12, 1, 1, 3))
    unsigned = Codec(1, 1).pack(heartbeat(2, 12, 1, 2, 3))
    other = Codec(1, 1, bytes(32), now=lambda: 1.7e9).pack(heartbeat(2, 12, 1, 3, 3))
    rx = Codec(2, 191, key, now=lambda: 1.7e9)
    assert [m.custom_mode for m in rx.parse(signed)] == [1]
    assert rx.parse(unsigned) == [] and rx.parse(other) == []
    assert rx.errors == {"bad_signature": 2}
    assert len(signed) == len(unsigned) + 13  # the signature block


@pytest.mark.parametrize(("flags", "usable"), [
    (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS,
     True),
    (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_HORIZ_REL | mav.EKF_POS_VERT_ABS,
     True),
    (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_VERT_ABS, False),
    (mav.EKF_ATTITUDE | mav.EKF_CONST_POS_MODE, False),
    (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS
     | mav.EKF_CONST_POS_MODE, False),
    (0, False),
])
def test_ekf_position_usable(flags: int, usable: bool) -> None:
    """An EKF report is usable only with attitude, velocity and horizontal and vertical
    position flagged, and not in constant-position mode."""
    assert ekf_position_usable(flags) is usable


def _vehicle(url: str, frame: str = "ENU") -> MavlinkVehicle:
    return MavlinkVehicle.from_url(url, VehicleContext("d", frame, (0, 0, 1, 0), FakeClock()))


def test_setpoints_are_converted_from_enu_to_ned_at_the_edge() -> None:
    """An ENU setpoint becomes NED (x/y swapped, z and vz negated, yaw from north)."""
    v = _vehicle("mavlink+udp://127.0.0.1:0")
    ned = v._to_ned(Setpoint(1.0, 2.0, 3.0, 0.0, 0.1, 0.2, 0.3, 0.0))
    assert ned == pytest.approx((2.0, 1.0, -3.0, math.pi / 2, 0.2, 0.1, -0.3))
    n = _vehicle("mavlink+udp://127.0.0.1:0", "NED")._to_ned(
        Setpoint(1.0, 2.0, 3.0, 0.1, 0.1, 0.2, 0.3, 0.0))
    assert n == pytest.approx((1.0, 2.0, 3.0, 0.1, 0.1, 0.2, 0.3))


@pytest.mark.parametrize(("url", "match"), [
    ("mavlink+udp://127.0.0.1:0?bogus=1", "unknown .* option"),
    ("mavlink+udp://127.0.0.1:0?arm=true", "arm/takeoff need offboard"),
    ("mavlink+udp://127.0.0.1:0?offboard=yes", "offboard="),
    ("mavlink+udp://127.0.0.1:0?rate=0", "rate must be within"),
    ("mavlink+udp://127.0.0.1", "a port is needed"),
    ("mavlink+tcp://127.0.0.1:5760?peer=1.2.3.4:5", "peer= is for mavlink\\+udp"),
    ("mavlink+serial://", "a device is needed"),
    ("mavlink+serial:///dev/ttyS0?baud=1234", "baud 1234"),
    ("mavlink+udp://127.0.0.1:0?disturb=spin:1:2", "disturb="),
    ("mavlink+udp://127.0.0.1:0?land_at_end=crash", "land_at_end="),
])
def test_bad_urls_are_refused_with_the_key(url: str, match: str) -> None:
    """A bad MAVLink URL is refused with a message naming what is wrong."""
    with pytest.raises(UnknownPluginError, match=match):
        _vehicle(url)


def test_signing_key_file_format_and_permissions(tmp_path: Path) -> None:
    """A key file holds 64 hex digits or 32 raw bytes and must be owner-only."""
    f = tmp_path / "k"
    f.write_text("ab" * 32 + "\n")
    f.chmod(0o600)
    assert load_signing_key(f) == bytes.fromhex("ab" * 32)
    f.write_bytes(bytes(range(32)))
    assert load_signing_key(f) == bytes(range(32))
    f.write_text("short")
    with pytest.raises(UnknownPluginError, match="64 hex digits"):
        load_signing_key(f)
    f.chmod(0o640)
    with pytest.raises(UnknownPluginError, match="chmod 600"):
        load_signing_key(f)
