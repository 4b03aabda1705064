"""The rmw_zenoh wire format of ros2:// against rmw_zenoh's docs/design.md and REP 2011.

Test vectors: the std_msgs/msg/String hash and key expressions are design.md's own examples;
the builtin_interfaces/msg/Time, geometry_msgs/msg/Point, Quaternion and Pose hashes are the
values rosidl generates (``*__EXPECTED_HASH`` in generated ``*__description.c`` files). There is
no published vector for SwarmdGamma itself, nor for a CDR payload: those bytes are checked
against the encoding rules, laid out by hand below. Nothing here involves a real ROS 2 node.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from swarmd.errors import ConfigError
from swarmd.transports import ros2_wire as rw
from swarmd.transports.base import TransportContext
from swarmd.wire import Codec, GammaMessage

REPO = Path(__file__).resolve().parents[2]

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
GEOMETRY = {
    "geometry_msgs/msg/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
}


def test_shipped_msg_file_is_the_definition_hashed() -> None:
    """msg/SwarmdGamma.msg is byte for byte the text the type hash is computed from."""
    assert (REPO / "msg" / "SwarmdGamma.msg").read_text() == rw.MSG_TEXT


def test_type_hash_of_std_msgs_string_is_design_md_example() -> None:
    """std_msgs/msg/String hashes to the RIHS01 value in rmw_zenoh's design.md examples."""
    assert rw.type_hash("std_msgs/msg/String", "string data\n", {}) == STRING_HASH


@pytest.mark.parametrize(
    ("name", "text", "expected"),
    [
        ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n",
         "b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"),
        ("geometry_msgs/msg/Point", GEOMETRY["geometry_msgs/msg/Point"],
         "6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881"),
        ("geometry_msgs/msg/Quaternion", GEOMETRY["geometry_msgs/msg/Quaternion"],
         "8a765f66778c8ff7c8ab94afcc590a2ed5325a1d9a076ffff38fbce36f458684"),
        ("geometry_msgs/msg/Pose", "Point position\nQuaternion orientation\n",
         "d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa"),
    ],
)
def test_type_hash_matches_rosidl_generated_values(name: str, text: str, expected: str) -> None:
    """Plain, defaulted (defaults left out of the hash) and nested types hash as rosidl does."""
    assert rw.type_hash(name, text, GEOMETRY) == "RIHS01_" + expected


def test_swarmd_gamma_type_description_lists_fields_and_time() -> None:
    """SwarmdGamma's description has its nine fields in order with FieldType ids, constants
    left out, and builtin_interfaces/msg/Time as its only referenced type."""
    desc = rw.type_description(rw.TYPE_NAME, rw.MSG_TEXT)
    fields = [(f["name"], f["type"]["type_id"], f["type"]["nested_type_name"])
              for f in desc["type_description"]["fields"]]
    assert fields == [
        ("stamp", 1, "builtin_interfaces/msg/Time"), ("owner", 17, ""), ("mission", 17, ""),
        ("epoch", 9, ""), ("seq", 9, ""), ("gamma", 11, ""), ("gamma_dot", 11, ""),
        ("mode", 3, ""), ("frame", 147, ""),  # uint8[]: UINT8_UNBOUNDED_SEQUENCE
    ]
    assert [t["type_name"] for t in desc["referenced_type_descriptions"]] == [
        "builtin_interfaces/msg/Time"]
    text = json.dumps(desc)
    assert "MODE_" not in text


def test_type_hash_changes_with_the_definition() -> None:
    """Renaming one field gives another hash, so a changed .msg cannot keep the old key."""
    changed = rw.MSG_TEXT.replace("float64 gamma_dot", "float64 gamma_rate")
    assert rw.type_hash(rw.TYPE_NAME, changed) != rw.type_hash(rw.TYPE_NAME, rw.MSG_TEXT)


def test_dds_type_name_mangling() -> None:
    """pkg/msg/Name becomes pkg::msg::dds_::Name_, as design.md shows for std_msgs::String."""
    assert rw.dds_type_name("std_msgs/msg/String") == "std_msgs::msg::dds_::String_"
    assert rw.dds_type_name(rw.TYPE_NAME) == "swarmd_msgs::msg::dds_::SwarmdGamma_"


def test_topic_key_matches_design_md_examples() -> None:
    """Data keys are domain/topic-without-slashes/type/hash, as design.md's chatter examples."""
    t = "std_msgs::msg::dds_::String_"
    assert rw.topic_key(0, "/chatter", t, STRING_HASH) == f"0/chatter/{t}/{STRING_HASH}"
    assert rw.topic_key(0, "/robot1/chatter", t, STRING_HASH) == \
        f"0/robot1/chatter/{t}/{STRING_HASH}"


def test_liveliness_tokens_match_design_md_examples() -> None:
    """Node and subscription tokens are laid out as design.md's listener examples."""
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    t = "std_msgs::msg::dds_::String_"
    assert rw.node_token(2, zid, 0, "/", "listener") == f"@ros2_lv/2/{zid}/0/0/NN/%/%/listener"
    assert rw.entity_token(2, zid, 0, 10, "MS", "/", "listener", "/chatter", t, STRING_HASH,
                           qos="::,10:,:,:,,") == (
        f"@ros2_lv/2/{zid}/0/10/MS/%/%/listener/%chatter/{t}/{STRING_HASH}/::,10:,:,:,,")


def test_attachment_is_33_bytes_in_documented_order() -> None:
    """seq int64 LE, timestamp int64 LE, GID length byte 16, then the 16 GID bytes."""
    gid = bytes(range(16))
    att = rw.attachment(0x0102030405060708, 1_700_000_000_123_456_789, gid)
    assert len(att) == 33
    assert att[:8] == bytes.fromhex("0807060504030201")
    assert att[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert att[16] == 16 and att[17:] == gid
    assert rw.parse_attachment(att) == (0x0102030405060708, 1_700_000_000_123_456_789, gid)
    with pytest.raises(rw.WireFormatError):
        rw.parse_attachment(att[:-1])


def test_cdr_encoding_of_a_known_message_byte_by_byte() -> None:
    """A SwarmdGamma encodes as XCDR1 LE: header 00 01 00 00, NUL-terminated strings with a
    uint32 length, 8-byte fields aligned to 8 from the header's end, uint32-counted octets."""
    msg = rw.GammaFields(sec=5, nanosec=250_000_000, owner="d1", mission="m", epoch=7, seq=9,
                         gamma=1.5, gamma_dot=1.0, mode=2, frame=b"\xaa\xbb\xcc")
    expected = b"".join([
        bytes.fromhex("00010000"),                # encapsulation: CDR_LE, options 0
        bytes.fromhex("05000000"),                # 0: stamp.sec int32
        bytes.fromhex("80b2e60e"),                # 4: stamp.nanosec uint32 250000000
        bytes.fromhex("03000000") + b"d1\x00",    # 8: owner, length 3 with the NUL
        b"\x00",                                  # 15: pad to 4
        bytes.fromhex("02000000") + b"m\x00",     # 16: mission, length 2
        b"\x00\x00",                              # 22: pad to 8
        struct.pack("<Q", 7),                     # 24: epoch uint64
        struct.pack("<Q", 9),                     # 32: seq uint64
        struct.pack("<d", 1.5),                   # 40: gamma float64
        struct.pack("<d", 1.0),                   # 48: gamma_dot float64
        b"\x02",                                  # 56: mode uint8
        b"\x00\x00\x00",                          # 57: pad to 4
        bytes.fromhex("03000000") + b"\xaa\xbb\xcc",  # 60: frame, count 3
    ])
    assert rw.encode_gamma(msg) == expected
    assert rw.decode_gamma(expected) == msg


def test_cdr_string_message_matches_the_plain_cdr_layout() -> None:
    """The String-like start of a payload (header, length with NUL, bytes, NUL) is standard."""
    msg = rw.GammaFields(0, 0, "hello", "", 0, 0, 0.0, 0.0, 0)
    assert rw.encode_gamma(msg)[:22] == bytes.fromhex(
        "00010000" "00000000" "00000000" "06000000") + b"hello\x00"


@pytest.mark.parametrize("bad", [
    b"", b"\x00\x00\x00\x00" + b"\x00" * 60, b"\x00\x01\x00\x00\x05",
    bytes.fromhex("00010000" "00000000" "00000000" "ff000000") + b"x",
])
def test_decode_refuses_malformed_payloads(bad: bytes) -> None:
    """Empty, big-endian, truncated and over-long-string payloads raise WireFormatError."""
    with pytest.raises(rw.WireFormatError):
        rw.decode_gamma(bad)


def test_payload_carries_the_frame_and_its_fields() -> None:
    """A swarmd frame sent over ros2:// keeps its bytes and fills in the readable fields."""
    from swarmd.transports.ros2 import Ros2Transport

    frame = Codec("drone1", "m").encode(GammaMessage("drone1", "m", 11, 12, 1234.5, 3.25,
                                                     0.5, 2))
    t = Ros2Transport.from_url("ros2://", TransportContext("drone1", "m"))
    msg = rw.decode_gamma(t.payload(frame))
    assert (msg.owner, msg.mission, msg.epoch, msg.seq, msg.gamma, msg.gamma_dot, msg.mode) == \
        ("drone1", "m", 11, 12, 3.25, 0.5, 2)
    assert (msg.sec, msg.nanosec) == (1234, 500_000_000)
    assert msg.frame == frame


def test_url_defaults_and_options() -> None:
    """ros2:// defaults to /swarmd/gamma in domain 0 on loopback; path, namespace and domain
    change the data key."""
    from swarmd.transports.ros2 import Ros2Transport, parse_url

    o = parse_url("ros2://")
    assert (o.domain, o.topic, o.namespace, o.node) == (0, "/swarmd/gamma", "", None)
    assert o.zenoh.multicast is None and o.zenoh.listen is None  # zenoh_config's safe defaults
    t = Ros2Transport.from_url("ros2://127.0.0.1:7450/swarm/g?domain=3&namespace=/lab",
                               TransportContext("d-1", "m"))
    assert t.key.startswith("3/lab/swarm/g/swarmd_msgs::msg::dds_::SwarmdGamma_/RIHS01_")
    assert t.node == "swarmd_d_1"
    assert t.options.zenoh.listen == ("tcp/127.0.0.1:7450",)


@pytest.mark.parametrize(("url", "key"), [
    ("ros2://?domain=x", "domain"), ("ros2://?domain=300", "domain"),
    ("ros2://?namespace=lab", "namespace"), ("ros2://?node=a/b", "node"),
    ("ros2://?node=1abc", "node"), ("ros2:///9topic", "topic"), ("ros2://?prefix=p", "prefix"),
    ("ros2://?connect=nowhere", "connect"), ("ros2://?bogus=1", "bogus"),
])
def test_bad_urls_name_the_key(url: str, key: str) -> None:
    """A bad ros2:// URL raises ConfigError naming the offending key and the URL itself."""
    from swarmd.transports.ros2 import parse_url

    with pytest.raises(ConfigError) as err:
        parse_url(url)
    assert key in str(err.value) and repr(url) in str(err.value)
