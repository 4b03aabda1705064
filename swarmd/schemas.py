"""The JSON Schemas of every MCAP channel swarmd records, and a small validator for them.

The recorder registers every entry of :data:`CATALOGUE` in each file, and the offline analysis
reads the same catalogue, so adding a channel is one entry in the ``_CHANNELS`` tuple below (give
it a sample in ``tests/unit/test_recorder.py`` too, which checks that every channel has one).

Rules the schemas follow, and why:

- Foxglove reads them. Its JSON Schema parser (mcap-support ``parseJsonSchema``) accepts only a
  single ``type`` string per field (``boolean``, ``string``, ``number``, ``integer``, ``object``
  with ``properties``, ``array`` with typed ``items``) and, for enumerations of numbers,
  ``oneOf`` of ``const`` alternatives; a ``type`` list such as ``["number", "null"]`` makes it
  reject the whole channel. ``test_schemas_stay_within_what_foxglove_parses`` checks this.
- Non-finite floats are written as ``null`` (JSON has no NaN or inf). Because a type list is out,
  every float field carries ``"nullable": true`` (the OpenAPI 3.0 keyword, an annotation to any
  other JSON Schema tool); :func:`validate` honours it.
- swarmd's own channels are closed (``additionalProperties: false``, every property required),
  so a misspelt field fails validation. The two Foxglove schemas stay as Foxglove defines them.
- Times: wall-clock instants are ``*_ns`` integers (ns since the Unix epoch) or ``sent_at`` /
  ``at`` float seconds since the epoch; ``mono`` / ``recv_mono`` are the recording daemon's
  monotonic clock in seconds; ``*_s`` durations are seconds. The MCAP log time of every message
  is the wall clock in ns since the Unix epoch.
- ``mode`` on the gamma and tick channels is the integer :class:`swarmd.core.modes.Mode` (what
  the wire carries); ``/mode`` uses the labels (``idle``, ``trajectory``, ``consensus``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from swarmd.errors import SwarmdError

__all__ = [
    "CATALOGUE",
    "ChannelSpec",
    "SchemaValidationError",
    "pose_in_frame",
    "validate",
    "yaw_to_quaternion",
]

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


# --- building blocks ---------------------------------------------------------------------------

def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "nullable": True, "description": description}


def _int(description: str, **extra: Any) -> dict[str, Any]:
    return {"type": "integer", "description": description, **extra}


def _str(description: str, **extra: Any) -> dict[str, Any]:
    return {"type": "string", "description": description, **extra}


def _bool(description: str) -> dict[str, Any]:
    return {"type": "boolean", "description": description}


def _open_object(description: str, **extra: Any) -> dict[str, Any]:
    """An object whose keys are not known in advance (``properties`` is there for Foxglove)."""
    return {"type": "object", "description": description, "properties": {}, **extra}


def _closed(title: str | None, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    """An object with exactly ``properties``, all required, in this order."""
    schema: dict[str, Any] = {"type": "object", "description": description}
    if title is not None:
        schema["title"] = title
    schema["properties"] = properties
    schema["required"] = list(properties)
    schema["additionalProperties"] = False
    return schema


def _root(schema: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": JSON_SCHEMA_DIALECT, **schema}


# --- Foxglove schemas, written from the field lists of foxglove.PoseInFrame and foxglove.Log ----

def _foxglove_time(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


def _xyz(title: str, description: str, names: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": title,
        "description": description,
        "properties": {n: _num(f"{n}") for n in names},
        "required": list(names),
    }


POSE_IN_FRAME: dict[str, Any] = _root({
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _foxglove_time("Timestamp of pose"),
        "frame_id": {"type": "string", "description": "Frame of reference for pose position and "
                                                      "orientation"},
        "pose": {
            "type": "object",
            "title": "foxglove.Pose",
            "description": "Pose in 3D space",
            "properties": {
                "position": _xyz("foxglove.Vector3", "Point denoting position in 3D space",
                                 "xyz"),
                "orientation": _xyz("foxglove.Quaternion",
                                    "Quaternion denoting orientation in 3D space", "xyzw"),
            },
            "required": ["position", "orientation"],
        },
    },
    "required": ["timestamp", "frame_id", "pose"],
})

LOG_LEVELS: Mapping[str, int] = MappingProxyType(
    {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5})

LOG: dict[str, Any] = _root({
    "title": "foxglove.Log",
    "description": "A log message",
    "type": "object",
    "properties": {
        "timestamp": _foxglove_time("Timestamp of log message"),
        "level": {
            "title": "foxglove.LogLevel",
            "description": "Log level",
            "oneOf": [{"title": name, "const": value} for name, value in LOG_LEVELS.items()],
        },
        "message": {"type": "string", "description": "Log message; swarmd writes the event name, "
                                                     "a space and the fields as a JSON object"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
    },
    "required": ["timestamp", "level", "message", "name", "file", "line"],
})


# --- swarmd's channels ---------------------------------------------------------------------------

_MODE_INT = "mode as sent on the wire (swarmd.core.modes.Mode: 0 idle, 1 trajectory, 2 consensus)"

GAMMA_TX = _root(_closed("swarmd.GammaTx", "Own gamma as sent to the neighbours", {
    "sender": _str("own drone id"),
    "mission": _str("mission id"),
    "epoch": _int("sender's boot epoch (wall-clock ns at boot)"),
    "seq": _int("sequence number within the epoch"),
    "sent_at": _num("send time, wall clock, s since the Unix epoch"),
    "gamma": _num("virtual time, s"),
    "gamma_dot": _num("rate of virtual time"),
    "mode": _int(_MODE_INT),
}))

GAMMA_RX = _root(_closed("swarmd.GammaRx", "A neighbour's gamma as received and judged", {
    "sender": _str("neighbour's drone id"),
    "epoch": _int("sender's boot epoch"),
    "seq": _int("sequence number within the epoch"),
    "sent_at": _num("sender's send time, wall clock, s since the Unix epoch"),
    "gamma": _num("virtual time, s"),
    "gamma_dot": _num("rate of virtual time"),
    "mode": _int(_MODE_INT),
    "recv_mono": _num("receive time, receiver's monotonic clock, s"),
    "age_s": _num("receiver's wall-clock receive time minus sent_at, s"),
    "accepted": _bool("the neighbour table took the value"),
    "reason": _str("why it was refused (duplicate, stale, replay, ...); empty if accepted"),
}))

REJECTED = _root(_closed("swarmd.Rejected", "A malformed or refused frame", {
    "reason": _str("short counter key (e.g. too_short, bad_version, bad_mac, non_finite)"),
    "size": _int("frame size, bytes", minimum=0),
    "source": _str("where it came from (transport URL or peer address)"),
}))

SETPOINT_DETAIL = _root(_closed("swarmd.SetpointDetail", "The setpoint sent to the autopilot", {
    "x": _num("position x, m"),
    "y": _num("position y, m"),
    "z": _num("position z, m"),
    "yaw": _num("yaw, rad"),
    "vx": _num("velocity x, m/s"),
    "vy": _num("velocity y, m/s"),
    "vz": _num("velocity z, m/s"),
    "yaw_rate": _num("yaw rate, rad/s"),
    "bounded": _bool("a limit (speed, acceleration, geofence) changed the command"),
    "reason": _str("which limit; empty if not bounded"),
}))

TICK = _root(_closed("swarmd.Tick", "State of one control tick", {
    "seq": _int("tick number since start", minimum=0),
    "mono": _num("tick time, monotonic clock, s"),
    "gamma": _num("virtual time, s"),
    "gamma_dot": _num("rate of virtual time"),
    "gamma_ddot": _num("its derivative, 1/s"),
    "alpha": _num("trajectory tracking term"),
    "neighbour_term": _num("consensus coupling term"),
    "e_p": _num("position error norm, m"),
    "ex": _num("position error x, m"),
    "ey": _num("position error y, m"),
    "ez": _num("position error z, m"),
    "lateness_s": _num("how late the tick started after its deadline, s"),
    "late": _bool("lateness exceeded the tolerance"),
    "skipped": _int("deadlines skipped before this tick", minimum=0),
    "mode": _int(_MODE_INT),
    "neighbours": _int("fresh neighbours used in this tick", minimum=0),
}))

NEIGHBOUR_EVENT = _root(_closed("swarmd.NeighbourEvent", "A change of the neighbour set", {
    "event": _str("what happened", enum=["join", "expire", "restart", "alive", "gone"]),
    "peer": _str("neighbour's drone id"),
    "epoch": _int("its boot epoch"),
    "gamma": _num("its last gamma, s"),
    "age_s": _num("age of its last value, s"),
    "mono": _num("when, monotonic clock, s"),
}))

MODE_CHANGE = _root(_closed("swarmd.ModeChange", "A transition of the mode machine", {
    "mode": _str("new mode label"),
    "previous": _str("previous mode label"),
    "reason": _str("why (service call, mission complete, link loss, ...)"),
    "gamma": _num("gamma at the transition, s"),
}))

CONTROL = _root(_closed("swarmd.Control", "A start/stop/status service call and its reply", {
    "request": _closed(None, "the call", {
        "service": _str("service name (trajectory, consensus, status)"),
        "cmd": _str("start, stop or status"),
        "at": _num("when it arrived, wall clock, s since the Unix epoch"),
    }),
    "reply": _closed(None, "the answer", {
        "success": _bool("the thesis's success flag"),
        "exit_code": _int("swarmd.core.modes.ExitCode", minimum=0),
        "reason": _str("human-readable reason"),
    }),
    "source": _str("who called (cli, ros, udp address, ...)"),
}))

VEHICLE = _root(_closed("swarmd.Vehicle", "State of the autopilot link", {
    "connected": _bool("the plugin has a link"),
    "armed": _bool("the vehicle reports armed"),
    "mode": _str("autopilot flight mode as the autopilot names it"),
    "link_alive": _bool("heartbeats arrive in time"),
    "pose_age_s": _num("age of the latest pose, s"),
    "flavour": _str("autopilot family (px4, ardupilot, sim, ...)"),
}))

MAVLINK = _root(_closed("swarmd.Mavlink", "A MAVLink message sent or received", {
    "direction": _str("tx or rx", enum=["tx", "rx"]),
    "msg_type": _str("MAVLink message name"),
    "sysid": _int("system id", minimum=0, maximum=255),
    "compid": _int("component id", minimum=0, maximum=255),
    "fields": _open_object("the message's fields by name"),
}))

STATUS = _root(_closed("swarmd.Status", "Periodic counters since start", {
    "sent": _int("gamma frames sent", minimum=0),
    "received": _int("gamma frames received", minimum=0),
    "dropped": _int("frames dropped (queue full, send failed)", minimum=0),
    "rejected": _open_object("rejected frames by reason",
                             additionalProperties={"type": "integer", "minimum": 0}),
    "late_ticks": _int("ticks that started late", minimum=0),
    "skipped_ticks": _int("deadlines skipped", minimum=0),
}))


@dataclass(frozen=True, slots=True)
class ChannelSpec:
    """One MCAP channel: its topic, and the name and JSON Schema of its messages."""

    topic: str
    schema: Mapping[str, Any]

    @property
    def schema_name(self) -> str:
        return str(self.schema["title"])

    def schema_bytes(self) -> bytes:
        """The schema as stored in the MCAP Schema record (compact JSON, UTF-8)."""
        return json.dumps(self.schema, separators=(",", ":")).encode()


_CHANNELS: tuple[ChannelSpec, ...] = (
    ChannelSpec("/gamma/tx", GAMMA_TX),
    ChannelSpec("/gamma/rx", GAMMA_RX),
    ChannelSpec("/rejected", REJECTED),
    ChannelSpec("/pose", POSE_IN_FRAME),
    ChannelSpec("/setpoint", POSE_IN_FRAME),
    ChannelSpec("/setpoint/detail", SETPOINT_DETAIL),
    ChannelSpec("/tick", TICK),
    ChannelSpec("/neighbours", NEIGHBOUR_EVENT),
    ChannelSpec("/mode", MODE_CHANGE),
    ChannelSpec("/control", CONTROL),
    ChannelSpec("/vehicle", VEHICLE),
    ChannelSpec("/log", LOG),
    ChannelSpec("/mavlink", MAVLINK),
    ChannelSpec("/status", STATUS),
)

#: Every channel by topic, in registration order.
CATALOGUE: Mapping[str, ChannelSpec] = MappingProxyType({c.topic: c for c in _CHANNELS})


# --- payload helpers -----------------------------------------------------------------------------

def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation by ``yaw`` radians about z."""
    half = 0.5 * yaw
    return (0.0, 0.0, math.sin(half), math.cos(half))


def pose_in_frame(t_ns: int, x: float, y: float, z: float, yaw: float,
                  frame_id: str = "world") -> dict[str, Any]:
    """A foxglove.PoseInFrame message for position (x, y, z) and heading ``yaw`` at ``t_ns``."""
    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {
        "timestamp": {"sec": sec, "nsec": nsec},
        "frame_id": frame_id,
        "pose": {"position": {"x": x, "y": y, "z": z},
                 "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
    }


# --- a validator for the subset of JSON Schema used above ---------------------------------------

class SchemaValidationError(SwarmdError, ValueError):
    """An instance does not match a schema; the message names the JSON path."""


_ANNOTATIONS = frozenset({"$schema", "$id", "$comment", "title", "description", "default",
                          "examples", "nullable"})
_KEYWORDS = frozenset({"type", "properties", "required", "additionalProperties", "items", "enum",
                       "const", "oneOf", "minimum", "maximum"})


def _is_type(value: Any, name: str) -> bool:
    if name == "object":
        return isinstance(value, dict)
    if name == "array":
        return isinstance(value, list)
    if name == "string":
        return isinstance(value, str)
    if name == "boolean":
        return isinstance(value, bool)
    if name == "null":
        return value is None
    if isinstance(value, bool):
        return False
    if name == "integer":
        return isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    if name == "number":
        return isinstance(value, int | float)
    raise SchemaValidationError(f"unsupported type {name!r} in schema")


def _same(a: Any, b: Any) -> bool:
    """JSON equality: 1 == 1.0, but True is not 1."""
    return type(a) is type(b) and a == b if isinstance(a, bool) or isinstance(b, bool) else a == b


def validate(instance: Any, schema: Mapping[str, Any], path: str = "$") -> None:
    """Raise :class:`SchemaValidationError` unless ``instance`` (decoded JSON) matches ``schema``.

    Supports ``type`` (a name or a list), ``properties``, ``required``, ``additionalProperties``
    (a bool or a schema), ``items``, ``enum``, ``const``, ``oneOf``, ``minimum``, ``maximum``
    and the ``nullable`` annotation (null is then accepted whatever ``type`` says). Any other
    validation keyword raises, so a schema cannot silently use something this does not check.
    """
    unknown = set(schema) - _KEYWORDS - _ANNOTATIONS
    if unknown:
        raise SchemaValidationError(f"{path}: unsupported schema keywords {sorted(unknown)}")
    if instance is None and schema.get("nullable") is True:
        return
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(instance, n) for n in names):
            raise SchemaValidationError(
                f"{path}: expected {' or '.join(names)}, got {json.dumps(instance)[:80]}")
    if "enum" in schema and not any(_same(instance, v) for v in schema["enum"]):
        raise SchemaValidationError(f"{path}: {instance!r} is not one of {schema['enum']}")
    if "const" in schema and not _same(instance, schema["const"]):
        raise SchemaValidationError(f"{path}: {instance!r} is not {schema['const']!r}")
    if "oneOf" in schema:
        matches = 0
        for alternative in schema["oneOf"]:
            try:
                validate(instance, alternative, path)
            except SchemaValidationError:
                continue
            matches += 1
        if matches != 1:
            raise SchemaValidationError(
                f"{path}: {instance!r} matches {matches} of the oneOf alternatives, not 1")
    if isinstance(instance, int | float) and not isinstance(instance, bool):
        if "minimum" in schema and instance < schema["minimum"]:
            raise SchemaValidationError(f"{path}: {instance!r} < minimum {schema['minimum']}")
        if "maximum" in schema and instance > schema["maximum"]:
            raise SchemaValidationError(f"{path}: {instance!r} > maximum {schema['maximum']}")
    if isinstance(instance, dict):
        properties: Mapping[str, Any] = schema.get("properties", {})
        for key in schema.get("required", ()):
            if key not in instance:
                raise SchemaValidationError(f"{path}: missing required property {key!r}")
        extra = schema.get("additionalProperties", True)
        for key, value in instance.items():
            if key in properties:
                validate(value, properties[key], f"{path}.{key}")
            elif extra is False:
                raise SchemaValidationError(f"{path}: unexpected property {key!r}")
            elif isinstance(extra, Mapping):
                validate(value, extra, f"{path}.{key}")
    if isinstance(instance, list) and "items" in schema:
        for i, item in enumerate(instance):
            validate(item, schema["items"], f"{path}[{i}]")
