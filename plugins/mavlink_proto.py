"""MAVLink facts swarmd relies on, and a small codec around pymavlink's MAVLink 2 parser.

No I/O and no clock here: the plugin (:mod:`swarmd.plugins.mavlink`) and the simulated
autopilot (:mod:`swarmd.sim.autopilot`) share these tables, so they cannot disagree silently.

- Custom modes. PX4 packs ``custom_mode = main_mode << 16 | sub_mode << 24`` (OFFBOARD is main
  mode 6, AUTO.LOITER is 4/3, AUTO.LAND is 4/6); ArduCopter's ``custom_mode`` is the mode number
  (GUIDED 4, LAND 9). MAV_CMD_DO_SET_MODE takes ``param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED``,
  ``param2`` the (main) custom mode and, for PX4, ``param3`` the sub mode.
- Setpoints: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED with position, velocity
  feed-forward and yaw; acceleration and yaw rate are ignored (:data:`SETPOINT_TYPE_MASK`).
- ArduPilot's EKF_STATUS_REPORT: a position is usable when attitude, horizontal velocity,
  a horizontal position (relative or absolute) and the vertical position are all flagged, and
  neither "constant position mode" nor "uninitialised" is.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple, TypeAlias

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.errors import UnknownPluginError

__all__ = [
    "ARDUPILOT",
    "PX4",
    "SETPOINT_TYPE_MASK",
    "Codec",
    "decode_mode",
    "ekf_position_usable",
    "load_signing_key",
    "mode_command_params",
]

MAVError = mav.MAVError
Message: TypeAlias = mav.MAVLink_message

PX4 = "px4"
ARDUPILOT = "ardupilot"

# --- PX4 custom modes: (main, sub) -> name --------------------------------------------------------
PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
            7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_MODES: dict[str, tuple[int, int]] = {name: (main, 0) for main, name in PX4_MAIN.items()
                                         if main != 4}
PX4_MODES.update({f"AUTO.{name}": (4, sub) for sub, name in PX4_AUTO_SUB.items()})

# --- ArduCopter custom modes ------------------------------------------------------------------
COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16,
    "BRAKE": 17, "THROW": 18, "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
}
COPTER_NAMES = {v: k for k, v in COPTER_MODES.items()}

#: the mode each flavour flies under external control
EXTERNAL_MODE = {PX4: "OFFBOARD", ARDUPILOT: "GUIDED"}
#: the mode each flavour is switched to hold position in (ArduCopter's GUIDED holds its last
#: target by itself, and its LOITER would follow the RC throttle), and the one it lands in
HOLD_MODE = {PX4: "AUTO.LOITER"}
LAND_MODE = {PX4: "AUTO.LAND", ARDUPILOT: "LAND"}


def flavour_of(autopilot: int) -> str | None:
    """The flavour of a HEARTBEAT's ``autopilot`` field, or None if swarmd does not fly it."""
    if autopilot == mav.MAV_AUTOPILOT_PX4:
        return PX4
    if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    return None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def encode_mode(flavour: str, name: str) -> int:
    """The HEARTBEAT ``custom_mode`` of mode ``name`` (KeyError if the flavour has none)."""
    if flavour == PX4:
        main, sub = PX4_MODES[name]
        return px4_custom_mode(main, sub)
    return COPTER_MODES[name]


def decode_mode(flavour: str, base_mode: int, custom_mode: int) -> str:
    """A HEARTBEAT's mode as the autopilot names it (``OFFBOARD``, ``AUTO.LOITER``, ``GUIDED``)."""
    if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"BASE({base_mode})"
    if flavour == PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        name = PX4_MAIN.get(main, f"MAIN{main}")
        if main == 4:
            return f"AUTO.{PX4_AUTO_SUB.get(sub, f'SUB{sub}')}"
        return name
    if flavour == ARDUPILOT:
        return COPTER_NAMES.get(custom_mode, f"MODE{custom_mode}")
    return f"CUSTOM({custom_mode})"


def mode_command_params(flavour: str, name: str) -> tuple[float, float, float]:
    """(param1, param2, param3) of MAV_CMD_DO_SET_MODE for mode ``name``."""
    base = float(mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if flavour == PX4:
        main, sub = PX4_MODES[name]
        return (base, float(main), float(sub))
    return (base, float(COPTER_MODES[name]), 0.0)


def decode_mode_command(flavour: str, p1: float, p2: float, p3: float) -> str | None:
    """The mode a MAV_CMD_DO_SET_MODE asks for, or None if it names no known mode."""
    if not int(p1) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return None
    if flavour == PX4:
        main, sub = int(p2), int(p3)
        for name, ms in PX4_MODES.items():
            if ms == (main, sub if main == 4 else 0):
                return name
        return None
    return COPTER_NAMES.get(int(p2))


# --- setpoints ----------------------------------------------------------------------------------
#: position + velocity + yaw; ignore acceleration (bits 6-8) and yaw rate (bit 11)
SETPOINT_TYPE_MASK = (mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
POSITION_IGNORE = (mav.POSITION_TARGET_TYPEMASK_X_IGNORE | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
                   | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE)
VELOCITY_IGNORE = (mav.POSITION_TARGET_TYPEMASK_VX_IGNORE
                   | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
                   | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
YAW_IGNORE = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE


class NedSetpoint(NamedTuple):
    """A setpoint in the autopilot's local NED frame (m, m/s, rad from north, clockwise)."""

    n: float
    e: float
    d: float
    yaw: float
    vn: float
    ve: float
    vd: float


def setpoint_message(sp: NedSetpoint, time_boot_ms: int, target_system: int,
                     target_component: int) -> Message:
    return mav.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, target_component,
        mav.MAV_FRAME_LOCAL_NED, SETPOINT_TYPE_MASK, sp.n, sp.e, sp.d, sp.vn, sp.ve, sp.vd,
        0.0, 0.0, 0.0, sp.yaw, 0.0)


# --- ArduPilot EKF --------------------------------------------------------------------------------
EKF_REQUIRED = mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_POS_VERT_ABS
EKF_HORIZ = mav.EKF_POS_HORIZ_REL | mav.EKF_POS_HORIZ_ABS
EKF_BAD = mav.EKF_CONST_POS_MODE | mav.EKF_UNINITIALIZED
EKF_GOOD_FLAGS = (EKF_REQUIRED | EKF_HORIZ | mav.EKF_VELOCITY_VERT | mav.EKF_PRED_POS_HORIZ_REL
                  | mav.EKF_PRED_POS_HORIZ_ABS)


def ekf_position_usable(flags: int) -> bool:
    """Whether an EKF_STATUS_REPORT's flags allow flying by position (see the module doc)."""
    return (flags & EKF_REQUIRED == EKF_REQUIRED and bool(flags & EKF_HORIZ)
            and not flags & EKF_BAD)


# --- results -------------------------------------------------------------------------------
RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
COMMAND_NAMES = {mav.MAV_CMD_COMPONENT_ARM_DISARM: "COMPONENT_ARM_DISARM",
                 mav.MAV_CMD_DO_SET_MODE: "DO_SET_MODE", mav.MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF",
                 mav.MAV_CMD_NAV_LAND: "NAV_LAND",
                 mav.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL",
                 mav.MAV_CMD_USER_1: "USER_1"}


def result_name(result: int) -> str:
    return RESULT_NAMES.get(result, f"RESULT_{result}")


def command_name(command: int) -> str:
    return COMMAND_NAMES.get(command, f"CMD_{command}")


# --- signing -------------------------------------------------------------------------------
#: MAVLink 2 signing timestamps count 10 us units since 2015-01-01T00:00:00Z
SIGNING_EPOCH = 1420070400


def signing_timestamp(unix_s: float) -> int:
    return int((unix_s - SIGNING_EPOCH) * 100_000)


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from a file: 64 hex digits, or exactly 32 raw bytes.

    The file must not be readable by group or others (it is a shared secret).
    """
    p = Path(path)
    try:
        st = p.stat()
        raw = p.read_bytes()
    except OSError as exc:
        raise UnknownPluginError(f"signing_key={p}: cannot read: {exc.strerror or exc}") from exc
    if st.st_mode & 0o077:
        raise UnknownPluginError(f"signing_key={p}: permissions {oct(st.st_mode & 0o777)} let "
                                 "others read the key; chmod 600 it")
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if len(raw) == 32:
        return raw
    raise UnknownPluginError(f"signing_key={p}: expected 64 hex digits or 32 raw bytes, "
                             f"got {len(raw)} bytes")


# --- the codec ------------------------------------------------------------------------------------
def fields_of(msg: Message) -> dict[str, Any]:
    """A message's fields as JSON-friendly values (for the /mavlink channel)."""
    out: dict[str, Any] = {}
    for name in msg.get_fieldnames():
        v = getattr(msg, name)
        if isinstance(v, bytes | bytearray):
            v = v.decode("utf-8", "replace").rstrip("\x00")
        elif isinstance(v, float) and not math.isfinite(v):
            v = None
        elif isinstance(v, list | tuple):
            v = list(v)
        out[name] = v
    return out


class Codec:
    """One MAVLink 2 endpoint: packs with its own ids and sequence (and signs if keyed);
    parses per source, keeping partial frames between reads.

    ``parse(data, source)`` returns the good messages; malformed frames, bad CRCs and bad or
    missing signatures (when keyed) are counted in ``errors`` by reason, never raised.
    """

    def __init__(self, sysid: int, compid: int, key: bytes | None = None,
                 now: Callable[[], float] = time.time) -> None:
        if not (1 <= sysid <= 255 and 0 <= compid <= 255):
            raise UnknownPluginError(f"MAVLink ids must be sysid 1..255, compid 0..255, got "
                                     f"{sysid}/{compid}")
        self.sysid = sysid
        self.compid = compid
        self.key = key
        self._now = now
        self._tx = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            self._tx.signing.secret_key = key
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = 0
            self._tx.signing.timestamp = signing_timestamp(now())
        self._parsers: dict[object, mav.MAVLink] = {}
        self.errors: dict[str, int] = {}
        self.rx = 0
        self.tx = 0

    def pack(self, msg: Message) -> bytes:
        if self.key is not None:  # never reuse a timestamp, even after a pause
            s = self._tx.signing
            s.timestamp = max(s.timestamp, signing_timestamp(self._now()))
        buf = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        self.tx += 1
        return buf

    def _parser(self, source: object) -> mav.MAVLink:
        p = self._parsers.get(source)
        if p is None:
            if len(self._parsers) > 64:  # many transient sources (UDP): forget the oldest
                self._parsers.pop(next(iter(self._parsers)))
            p = mav.MAVLink(None)
            p.robust_parsing = True
            if self.key is not None:
                p.signing.secret_key = self.key
                p.signing.timestamp = signing_timestamp(self._now())
            self._parsers[source] = p
        return p

    def forget(self, source: object) -> None:
        """Drop ``source``'s parser (its partial frame), e.g. when a TCP connection closes."""
        self._parsers.pop(source, None)

    def parse(self, data: bytes, source: object = None) -> list[Message]:
        p = self._parser(source)
        out: list[Message] = []
        chunk: bytes = data
        while True:
            try:
                m = p.parse_char(chunk)
            except MAVError as exc:  # defensive: robust parsing reports instead of raising
                self._count(str(exc))
                chunk = b""
                continue
            chunk = b""
            if m is None:
                return out
            if m.get_type() == "BAD_DATA":
                self._count(str(getattr(m, "reason", "bad data")))
                continue
            self.rx += 1
            out.append(m)

    def _count(self, reason: str) -> None:
        if reason.startswith("invalid MAVLink CRC"):
            reason = "bad_crc"
        elif reason == "Invalid signature":
            reason = "bad_signature"
        elif reason == "Bad prefix":
            reason = "bad_prefix"
        else:
            reason = "malformed"
        self.errors[reason] = self.errors.get(reason, 0) + 1


def heartbeat(mav_type: int, autopilot: int, base_mode: int, custom_mode: int,
              system_status: int) -> Message:
    return mav.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode,
                                         system_status, 3)


def command_long(target_system: int, target_component: int, command: int,
                 params: Iterable[float], confirmation: int = 0) -> Message:
    p = [float(v) for v in params]
    p += [0.0] * (7 - len(p))
    return mav.MAVLink_command_long_message(target_system, target_component, command,
                                            confirmation, *p[:7])


def statustext(severity: int, text: str) -> Message:
    return mav.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)
