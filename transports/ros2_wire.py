"""The rmw_zenoh wire format, as far as ``ros2://`` needs it: no Zenoh import, no I/O.

Everything here follows rmw_zenoh's ``docs/design.md`` (the rolling branch, 2025) and REP 2011 /
rosidl_generator_type_description for the type hash. What the unit tests check it against is in
``tests/unit/test_ros2_wire.py``; nothing here was checked against a running ROS 2 node.

Data key expression (design.md, "Topic and Service name mapping")::

    <domain_id>/<topic without leading or trailing '/'>/<DDS type name>/<type hash>
    0/swarmd/gamma/swarmd_msgs::msg::dds_::SwarmdGamma_/RIHS01_<64 hex digits>

Type hash (REP 2011, RIHS01): ``"RIHS01_" + sha256(json)`` where ``json`` is the type
description ``{"type_description": {...}, "referenced_type_descriptions": [...]}`` (referenced
types sorted by name, each field without its ``default_value``) dumped with ``separators=(", ",
": ")`` and keys in that order. Test vectors: the hashes of std_msgs/msg/String (design.md),
builtin_interfaces/msg/Time, geometry_msgs/msg/Point, Quaternion and Pose (rosidl-generated
sources).

Payload: CDR as rmw_zenoh's Fast-CDR ``DDS_CDR`` (XCDR1, plain) in the machine's byte order,
little-endian here: the encapsulation header ``00 01 00 00``, then the fields, each aligned to
its size (8-byte types to 8) counted from the end of the header; a string is a uint32 length
counting a terminating NUL, the bytes and the NUL; a sequence a uint32 count and the elements.

Attachment of every ``put`` (design.md, "Publishers"), 33 bytes: int64 sequence number
(little-endian), int64 source timestamp (ns since the Unix epoch, little-endian), one byte
with the GID length (16), the 16-byte publisher GID.

Liveliness tokens (design.md, "Graph Cache")::

    @ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>
    @ros2_lv/<domain>/<zid>/<nid>/<eid>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>

where a mangled name has every ``/`` replaced by ``%`` (an empty namespace or enclave is ``%``)
and ``<qos>`` is rmw_zenoh's compact QoS form (``qos_to_keyexpr``: reliability, durability,
history,depth, deadline s,ns, lifespan s,ns, liveliness,lease s,ns; an empty item means
rmw_zenoh's default).

NOT VERIFIED (no ROS 2 here; each item is what the docs say, or swarmd's own choice):

* the whole: no real ROS 2 node with rmw_zenoh has subscribed to or published on ``ros2://``;
* the GID: rmw_zenoh derives it from an XXH3-128 hash of the entity's liveliness key; swarmd
  uses the first 16 bytes of its SHA-256 (ROS 2 only compares GIDs, so this should not matter);
* the QoS item swarmd announces (best effort, volatile, keep last 10: ``2:2:1,10:,:,:,,``),
  written with explicit values from rmw's enums rather than relying on rmw_zenoh's defaults;
* the zid chunk is the Zenoh session id as the Python binding prints it (``str(zid)``), which
  should be the Rust ``Display`` that zenoh-cpp's ``to_string`` also gives.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from swarmd.wire import GammaMessage, peek

__all__ = [
    "ATTACHMENT_SIZE",
    "CDR_LE_HEADER",
    "DEPENDENCIES",
    "MSG_TEXT",
    "QOS",
    "TYPE_NAME",
    "GammaFields",
    "WireFormatError",
    "attachment",
    "dds_type_name",
    "decode_gamma",
    "encode_gamma",
    "entity_token",
    "frame_fields",
    "gid_of",
    "mangle",
    "node_token",
    "parse_attachment",
    "topic_key",
    "type_description",
    "type_hash",
]

ADMIN_SPACE = "@ros2_lv"
CDR_LE_HEADER = b"\x00\x01\x00\x00"
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB16s")
ATTACHMENT_SIZE = _ATTACHMENT.size  # 33
# best effort (2), volatile (2), keep last (1) depth 10; deadline, lifespan, liveliness default
QOS = "2:2:1,10:,:,:,,"

TYPE_NAME = "swarmd_msgs/msg/SwarmdGamma"

# msg/SwarmdGamma.msg, byte for byte (tests/unit/test_ros2_wire.py compares them)
MSG_TEXT = """\
# swarmd's gamma sample, one per consensus tick (swarmd_msgs/msg/SwarmdGamma, ROS 2).
# Published by swarmd's ros2:// transport over rmw_zenoh; see README.md, "ROS 2".
uint8 MODE_IDLE=0
uint8 MODE_TRAJECTORY=1
uint8 MODE_CONSENSUS=2

builtin_interfaces/Time stamp  # the sender's clock time at which gamma is valid
string owner                   # the sender's drone id
string mission                 # the mission id
uint64 epoch                   # the sender's boot time (ns): a restart makes it larger
uint64 seq                     # per-epoch message counter
float64 gamma                  # virtual time (s)
float64 gamma_dot              # its rate (s/s)
uint8 mode                     # one of MODE_*
uint8[] frame                  # the swarmd wire frame these fields came from (it may carry an
                               # HMAC tag); swarmd reads this, ROS 2 tools read the fields above;
                               # a node that is not swarmd leaves it empty
"""

DEPENDENCIES: Mapping[str, str] = {
    "builtin_interfaces/msg/Time": "int32 sec\nuint32 nanosec\n",
}
"""The .msg texts of the types SwarmdGamma refers to (as in their packages)."""


class WireFormatError(ValueError):
    """Bytes that are not a well-formed message, attachment or definition."""


# -- type descriptions and the RIHS01 hash -------------------------------------------------------

# type_description_interfaces/msg/FieldType: the plain type ids; +48 array, +96 bounded
# sequence, +144 unbounded sequence
_TYPE_IDS = {
    "nested": 1, "int8": 2, "uint8": 3, "char": 3, "int16": 4, "uint16": 5, "int32": 6,
    "uint32": 7, "int64": 8, "uint64": 9, "float32": 10, "float64": 11, "bool": 15, "byte": 16,
    "string": 17, "wstring": 18, "bounded_string": 21, "bounded_wstring": 22,
}
_FIELD = re.compile(
    r"(?P<type>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*)?)"
    r"(?:<=(?P<strmax>\d+))?"
    r"(?P<seq>\[(?P<bound><=)?(?P<size>\d*)\])?"
    r"\s+(?P<name>[a-z][a-z0-9_]*)(?:\s+(?P<default>.+))?\Z"
)


def _nested_name(ftype: str, package: str) -> str:
    pkg, sep, name = ftype.partition("/")
    if not sep:
        pkg, name = package, ftype
    return f"{pkg}/msg/{name}"


def _fields(type_name: str, text: str) -> list[dict[str, Any]]:
    """The fields of a .msg text in type-description form (with ``default_value``)."""
    package = type_name.split("/", 1)[0]
    out: list[dict[str, Any]] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        head = line.split(None, 1)
        if len(head) == 2 and "=" in head[1]:
            continue  # a constant: not part of the type description
        m = _FIELD.match(line)
        if m is None:
            raise WireFormatError(f"{type_name}: cannot parse field {line!r}")
        ftype, strmax = m["type"], m["strmax"]
        nested = ""
        if ftype in ("string", "wstring"):
            base = f"bounded_{ftype}" if strmax else ftype
        elif ftype in _TYPE_IDS and ftype != "nested":
            base = ftype
        else:
            base, nested = "nested", _nested_name(ftype, package)
        type_id = _TYPE_IDS[base]
        capacity = 0
        if m["seq"]:
            if m["bound"]:
                type_id += 96
                capacity = int(m["size"])
            elif m["size"]:
                type_id += 48
                capacity = int(m["size"])
            else:
                type_id += 144
        out.append({
            "name": m["name"],
            "type": {
                "type_id": type_id,
                "capacity": capacity,
                "string_capacity": int(strmax) if strmax else 0,
                "nested_type_name": nested,
            },
            "default_value": m["default"] or "",
        })
    return out


def type_description(
    type_name: str, text: str, deps: Mapping[str, str] = DEPENDENCIES
) -> dict[str, Any]:
    """The full type description of ``type_name`` (``pkg/msg/Name``) from its .msg ``text`` and
    the texts of the types it refers to, as rosidl writes it (defaults included)."""
    top: dict[str, Any] = {"type_name": type_name, "fields": _fields(type_name, text)}
    seen: dict[str, dict[str, Any]] = {}
    todo = [f["type"]["nested_type_name"] for f in top["fields"]]
    while todo:
        name = todo.pop()
        if not name or name in seen:
            continue
        if name not in deps:
            raise WireFormatError(f"{type_name}: no definition of {name}")
        seen[name] = {"type_name": name, "fields": _fields(name, deps[name])}
        todo.extend(f["type"]["nested_type_name"] for f in seen[name]["fields"])
    return {
        "type_description": top,
        "referenced_type_descriptions": [seen[n] for n in sorted(seen)],
    }


def type_hash(type_name: str, text: str, deps: Mapping[str, str] = DEPENDENCIES) -> str:
    """The RIHS01 hash string of a type (see the module docstring)."""
    desc = type_description(type_name, text, deps)
    for td in (desc["type_description"], *desc["referenced_type_descriptions"]):
        for f in td["fields"]:
            del f["default_value"]
    body = json.dumps(desc, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(body.encode("utf-8")).hexdigest()


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` as DDS names it: ``pkg::msg::dds_::Name_``."""
    pkg, kind, name = type_name.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


# -- key expressions -----------------------------------------------------------------------------


def mangle(name: str) -> str:
    """A ROS name as one key chunk: every ``/`` becomes ``%`` (``""`` too becomes ``%``)."""
    return name.replace("/", "%") or "%"


def topic_key(domain: int, topic: str, dds_type: str, hash_: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type}/{hash_}"


def node_token(domain: int, zid: str, nid: int, namespace: str, node: str,
               enclave: str = "/") -> str:
    return "/".join((ADMIN_SPACE, str(domain), zid, str(nid), str(nid), "NN", mangle(enclave),
                     mangle(namespace), node))


def entity_token(domain: int, zid: str, nid: int, eid: int, kind: str, namespace: str, node: str,
                 topic: str, dds_type: str, hash_: str, qos: str = QOS,
                 enclave: str = "/") -> str:
    if kind not in ("MP", "MS"):
        raise ValueError(f"entity kind must be MP or MS, got {kind!r}")
    return "/".join((ADMIN_SPACE, str(domain), zid, str(nid), str(eid), kind, mangle(enclave),
                     mangle(namespace), node, mangle(topic), dds_type, hash_, qos))


def gid_of(token: str) -> bytes:
    """The 16-byte GID swarmd gives the entity with this liveliness token (not rmw_zenoh's)."""
    return hashlib.sha256(token.encode()).digest()[:GID_SIZE]


# -- the attachment ------------------------------------------------------------------------------


def attachment(seq: int, timestamp_ns: int, gid: bytes) -> bytes:
    """The 33-byte attachment of one published message."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(gid)}")
    return _ATTACHMENT.pack(seq, timestamp_ns, GID_SIZE, gid)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(sequence number, source timestamp ns, GID)``; WireFormatError if malformed."""
    if len(data) != ATTACHMENT_SIZE:
        raise WireFormatError(f"attachment of {len(data)} bytes, want {ATTACHMENT_SIZE}")
    seq, ts, n, gid = _ATTACHMENT.unpack(data)
    if n != GID_SIZE:
        raise WireFormatError(f"attachment GID length {n}, want {GID_SIZE}")
    return seq, ts, gid


# -- the CDR payload of SwarmdGamma --------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class GammaFields:
    """One swarmd_msgs/msg/SwarmdGamma (see msg/SwarmdGamma.msg)."""

    sec: int
    nanosec: int
    owner: str
    mission: str
    epoch: int
    seq: int
    gamma: float
    gamma_dot: float
    mode: int
    frame: bytes = field(default=b"")


class _Writer:
    __slots__ = ("buf",)

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)

    def put(self, fmt: str, value: Any) -> None:
        size = struct.calcsize(fmt)
        self.buf += b"\x00" * (-(len(self.buf) - 4) % size)  # aligned from the header's end
        self.buf += struct.pack("<" + fmt, value)

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.put("I", len(data) + 1)
        self.buf += data + b"\x00"

    def octets(self, data: bytes) -> None:
        self.put("I", len(data))
        self.buf += data


class _Reader:
    __slots__ = ("data", "pos")

    def __init__(self, data: bytes) -> None:
        if data[:2] != CDR_LE_HEADER[:2]:
            raise WireFormatError(f"not little-endian CDR: header {data[:4].hex()}")
        if len(data) < 4:
            raise WireFormatError("truncated CDR header")
        self.data = data
        self.pos = 4

    def get(self, fmt: str) -> Any:
        size = struct.calcsize(fmt)
        self.pos += -(self.pos - 4) % size
        end = self.pos + size
        if end > len(self.data):
            raise WireFormatError("truncated CDR payload")
        (value,) = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos = end
        return value

    def raw(self, n: int) -> bytes:
        end = self.pos + n
        if end > len(self.data):
            raise WireFormatError("truncated CDR payload")
        out = self.data[self.pos:end]
        self.pos = end
        return out

    def string(self) -> str:
        n = self.get("I")
        if n < 1:
            raise WireFormatError("a CDR string without its NUL")
        data = self.raw(n)
        if data[-1] != 0:
            raise WireFormatError("a CDR string without its NUL")
        try:
            return data[:-1].decode("utf-8")
        except UnicodeDecodeError:
            raise WireFormatError("a CDR string that is not UTF-8") from None

    def octets(self) -> bytes:
        return self.raw(self.get("I"))


def encode_gamma(msg: GammaFields) -> bytes:
    """``msg`` as the CDR payload of one rmw_zenoh sample."""
    w = _Writer()
    w.put("i", msg.sec)
    w.put("I", msg.nanosec)
    w.string(msg.owner)
    w.string(msg.mission)
    w.put("Q", msg.epoch)
    w.put("Q", msg.seq)
    w.put("d", msg.gamma)
    w.put("d", msg.gamma_dot)
    w.put("B", msg.mode)
    w.octets(msg.frame)
    return bytes(w.buf)


def decode_gamma(data: bytes) -> GammaFields:
    """The SwarmdGamma in a CDR payload; WireFormatError if it is not one."""
    r = _Reader(data)
    try:
        return GammaFields(
            sec=r.get("i"), nanosec=r.get("I"), owner=r.string(), mission=r.string(),
            epoch=r.get("Q"), seq=r.get("Q"), gamma=r.get("d"), gamma_dot=r.get("d"),
            mode=r.get("B"), frame=r.octets(),
        )
    except struct.error as exc:
        raise WireFormatError(f"bad CDR payload: {exc}") from None


def frame_fields(frame: bytes) -> GammaMessage | None:
    """The fields of a swarmd frame, unchecked (no tag check), or None if it is not one."""
    return peek(frame)
