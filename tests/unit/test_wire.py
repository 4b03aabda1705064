"""The gamma codec: layout, round trips, every rejection reason, HMAC and the key file."""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from swarmd.core.modes import Mode
from swarmd.errors import ConfigError, WireError
from swarmd.wire import (
    HEADER_SIZE,
    MAX_FRAME,
    MAX_ID_BYTES,
    REASONS,
    TAG_SIZE,
    Codec,
    GammaMessage,
    load_key,
)

KEY = b"0123456789abcdef0123456789abcdef"
# The layout as documented in the module docstring, written out independently of the codec.
LAYOUT = struct.Struct("<2sBBBBBBQQddd")


def msg(**changes: Any) -> GammaMessage:
    base = GammaMessage(
        sender="d1",
        mission="m",
        epoch=1_700_000_000_000_000_000,
        seq=42,
        sent_at=1_700_000_000.25,
        gamma=12.5,
        gamma_dot=0.98,
        mode=Mode.CONSENSUS,
    )
    return base._replace(**changes)


def build(
    *,
    magic: bytes = b"\xa7\x47",
    version: int = 1,
    flags: int = 0,
    mode: int = 2,
    sender: bytes = b"d1",
    mission: bytes = b"m",
    sender_len: int | None = None,
    mission_len: int | None = None,
    reserved: int = 0,
    epoch: int = 1,
    seq: int = 1,
    sent_at: float = 100.0,
    gamma: float = 1.0,
    gamma_dot: float = 1.0,
    key: bytes | None = None,
) -> bytes:
    """A frame assembled by hand from the documented layout (signed with ``key`` if given)."""
    if key is not None:
        flags |= 1
    head = LAYOUT.pack(
        magic,
        version,
        flags,
        mode,
        len(sender) if sender_len is None else sender_len,
        len(mission) if mission_len is None else mission_len,
        reserved,
        epoch,
        seq,
        sent_at,
        gamma,
        gamma_dot,
    )
    body = head + sender + mission
    if key is None:
        return body
    return body + hmac.new(key, body, hashlib.sha256).digest()


def receiver(**kwargs: object) -> Codec:
    """The codec of drone "me" in mission "m"."""
    return Codec("me", "m", **kwargs)  # type: ignore[arg-type]


# -- layout and round trips ------------------------------------------------------------------


def test_layout_matches_the_documentation() -> None:
    """An encoded frame is the documented header, the two ids, and nothing else."""
    frame = Codec("d1", "m").encode(msg())
    fields = LAYOUT.unpack_from(frame)
    assert fields == (
        b"\xa7\x47", 1, 0, 2, 2, 1, 0,
        1_700_000_000_000_000_000, 42, 1_700_000_000.25, 12.5, 0.98,
    )
    assert frame[HEADER_SIZE:] == b"d1m"
    assert HEADER_SIZE == LAYOUT.size == 48


@pytest.mark.parametrize("key", [None, KEY], ids=["plain", "hmac"])
def test_round_trip(key: bytes | None) -> None:
    """A message encoded by one drone decodes identically at another, with a Mode value."""
    sent = msg()
    got = receiver(key=key).decode(Codec("d1", "m", key=key).encode(sent))
    assert got == sent
    assert isinstance(got.mode, Mode)


@pytest.mark.parametrize(
    "changes",
    [
        {"epoch": 0, "seq": 0, "sent_at": 0.0, "gamma": 0.0, "gamma_dot": 0.0, "mode": Mode.IDLE},
        {"epoch": 2**64 - 1, "seq": 2**64 - 1},
        {"gamma": -1e6, "gamma_dot": -100.0, "mode": Mode.TRAJECTORY},
        {"gamma": 1e6, "gamma_dot": 100.0},
        {"sender": "drône-β", "mission": "mission ☃ 7"},
        {"sender": "é" * 32, "mission": "x" * 64},
    ],
)
def test_round_trip_at_the_edges(changes: dict[str, object]) -> None:
    """Extreme but valid values and non-ASCII ids survive the round trip."""
    sent = msg(**changes)
    frame = Codec(sent.sender, sent.mission).encode(sent)
    assert Codec("other", sent.mission).decode(frame) == sent


def test_encode_accepts_a_sender_other_than_its_own() -> None:
    """encode() also handles ids other than the precomputed own ones (relays, simulators)."""
    sent = msg(sender="relayed", mission="m")
    assert receiver().decode(Codec("d1", "m").encode(sent)) == sent


def test_frame_sizes_are_bounded() -> None:
    """A frame is 48 bytes plus the ids plus 32 for a tag, and the largest fits MAX_FRAME."""
    small = Codec("a", "b").encode(msg(sender="a", mission="b"))
    assert len(small) == HEADER_SIZE + 2
    big_ids = msg(sender="s" * MAX_ID_BYTES, mission="m" * MAX_ID_BYTES)
    largest = Codec("x", big_ids.mission, key=KEY).encode(big_ids)
    assert len(largest) == HEADER_SIZE + 2 * MAX_ID_BYTES + TAG_SIZE == 208
    assert len(largest) <= MAX_FRAME


# -- every rejection reason ------------------------------------------------------------------

good = build()

CASES: list[tuple[str, str, Callable[[], bytes], dict[str, object]]] = [
    ("truncated", "short header", lambda: good[: HEADER_SIZE - 1], {}),
    ("truncated", "empty", lambda: b"", {}),
    ("truncated", "ids cut", lambda: good[:-1], {}),
    ("truncated", "tag cut", lambda: build(key=KEY)[:-1], {"key": KEY}),
    ("oversized", "too long", lambda: good + b"\0" * (MAX_FRAME + 1 - len(good)), {}),
    ("bad_magic", "magic", lambda: build(magic=b"GA"), {}),
    ("bad_version", "version 2", lambda: build(version=2), {}),
    ("bad_version", "version 0", lambda: build(version=0), {}),
    ("bad_version", "unknown flag", lambda: build(flags=0x02), {}),
    ("bad_length", "empty sender", lambda: build(sender=b"", sender_len=0), {}),
    ("bad_length", "empty mission", lambda: build(mission=b"", mission_len=0), {}),
    ("bad_length", "sender 65", lambda: build(sender=b"s" * 65), {}),
    ("bad_length", "trailing byte", lambda: good + b"\0", {}),
    ("bad_length", "reserved set", lambda: build(reserved=1), {}),
    ("bad_length", "lengths lie", lambda: build(sender=b"d1", sender_len=1, mission_len=1), {}),
    ("bad_utf8", "invalid utf-8", lambda: build(sender=b"\xff\xfe"), {}),
    ("bad_utf8", "control char", lambda: build(sender=b"d\x07"), {}),
    ("bad_utf8", "mission newline", lambda: build(mission=b"m\n"), {}),
    ("non_finite", "gamma nan", lambda: build(gamma=math.nan), {}),
    ("non_finite", "gamma inf", lambda: build(gamma=math.inf), {}),
    ("non_finite", "gamma_dot -inf", lambda: build(gamma_dot=-math.inf), {}),
    ("non_finite", "sent_at nan", lambda: build(sent_at=math.nan), {}),
    ("out_of_range", "mode 3", lambda: build(mode=3), {}),
    ("out_of_range", "negative sent_at", lambda: build(sent_at=-1.0), {}),
    ("out_of_range", "gamma too big", lambda: build(gamma=1e6 * 1.0001), {}),
    ("out_of_range", "gamma_dot too big", lambda: build(gamma_dot=-100.5), {}),
    ("out_of_range", "custom bound", lambda: build(gamma=11.0), {"gamma_max": 10.0}),
    ("unknown_sender", "not in roster", lambda: build(sender=b"d9"), {"roster": frozenset({"d1"})}),
    ("own_message", "own id", lambda: build(sender=b"me"), {}),
    ("other_mission", "other mission", lambda: build(mission=b"m2"), {}),
    ("missing_tag", "unsigned", lambda: good, {"key": KEY}),
    ("bad_tag", "flipped tag bit", lambda: _flip(build(key=KEY), -1), {"key": KEY}),
    ("bad_tag", "flipped body bit", lambda: _flip(build(key=KEY), 33), {"key": KEY}),
    ("bad_tag", "other key", lambda: build(key=b"another key, 16+ bytes"), {"key": KEY}),
    ("unexpected_tag", "signed, no key", lambda: build(key=KEY), {}),
]


def _flip(frame: bytes, index: int) -> bytes:
    data = bytearray(frame)
    data[index] ^= 0x01
    return bytes(data)


@pytest.mark.parametrize(
    ("reason", "frame", "kwargs"),
    [(r, f, k) for r, _, f, k in CASES],
    ids=[f"{r}-{label}" for r, label, _, _ in CASES],
)
def test_rejection_reason(
    reason: str, frame: Callable[[], bytes], kwargs: dict[str, object]
) -> None:
    """Each crafted bad frame is refused with its documented reason."""
    with pytest.raises(WireError) as info:
        receiver(**kwargs).decode(frame())
    assert info.value.reason == reason


def test_every_reason_is_covered_and_documented() -> None:
    """The table above triggers every reason the codec declares, and the docstring names each."""
    import swarmd.wire

    assert {r for r, *_ in CASES} == REASONS
    for reason in REASONS:
        assert f"``{reason}``" in (swarmd.wire.__doc__ or "")


def test_tag_is_checked_before_the_body_is_trusted() -> None:
    """A forged frame from our own id with a bad tag is a bad_tag, not an own_message."""
    forged = _flip(build(sender=b"me", key=KEY), -1)
    with pytest.raises(WireError) as info:
        receiver(key=KEY).decode(forged)
    assert info.value.reason == "bad_tag"


def test_good_hmac_accepted_and_roster_member_passes() -> None:
    """A correctly signed frame from a roster member is accepted."""
    got = receiver(key=KEY, roster=frozenset({"d1", "me"})).decode(build(key=KEY))
    assert got.sender == "d1"


# -- encoding refuses what decoding would refuse ----------------------------------------------


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"gamma": math.nan}, "non_finite"),
        ({"gamma_dot": math.inf}, "non_finite"),
        ({"sent_at": -0.5}, "out_of_range"),
        ({"gamma": 2e6}, "out_of_range"),
        ({"gamma_dot": 101.0}, "out_of_range"),
        ({"mode": 3}, "out_of_range"),
        ({"seq": 2**64}, "out_of_range"),
        ({"epoch": -1}, "out_of_range"),
        ({"seq": 1.5}, "out_of_range"),
        ({"sender": "x" * 65}, "bad_length"),
        ({"sender": ""}, "bad_length"),
        ({"mission": "tab\there"}, "bad_utf8"),
        ({"sender": "\ud800"}, "bad_utf8"),
    ],
)
def test_encode_refuses_invalid_messages(changes: dict[str, object], reason: str) -> None:
    """encode() raises WireError for a message no receiver would accept."""
    with pytest.raises(WireError) as info:
        Codec("d1", "m").encode(msg(**changes))
    assert info.value.reason == reason


@pytest.mark.parametrize(
    "kwargs",
    [
        {"own_id": ""},
        {"own_id": "x" * 65},
        {"mission_id": "bad\nid"},
        {"key": b"short"},
        {"roster": frozenset({""})},
        {"gamma_max": 0.0},
        {"gamma_dot_max": math.inf},
    ],
)
def test_codec_refuses_bad_configuration(kwargs: dict[str, object]) -> None:
    """A Codec with an invalid id, key, roster or bound raises ConfigError."""
    args: dict[str, object] = {"own_id": "me", "mission_id": "m", **kwargs}
    with pytest.raises(ConfigError):
        Codec(**args)  # type: ignore[arg-type]


def test_codec_repr_hides_the_key() -> None:
    """repr(codec) says whether it authenticates but never shows the key."""
    text = repr(Codec("me", "m", key=KEY))
    assert "authenticated=True" in text
    assert KEY.decode() not in text


# -- the key file ------------------------------------------------------------------------------


def write_key(path: Path, data: bytes, mode: int = 0o600) -> Path:
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


def test_load_key_strips_one_trailing_newline(tmp_path: Path) -> None:
    """The key is the file's bytes without its trailing newline."""
    assert load_key(write_key(tmp_path / "k", KEY + b"\n")) == KEY
    assert load_key(write_key(tmp_path / "k2", KEY + b"\r\n")) == KEY
    assert load_key(write_key(tmp_path / "k3", KEY)) == KEY


def test_load_key_works_with_a_codec(tmp_path: Path) -> None:
    """Two codecs given the same key file authenticate each other."""
    key = load_key(write_key(tmp_path / "swarm.key", os.urandom(32).hex().encode() + b"\n"))
    frame = Codec("d1", "m", key=key).encode(msg())
    assert receiver(key=key).decode(frame) == msg()


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o602])
def test_load_key_refuses_loose_permissions(tmp_path: Path, mode: int) -> None:
    """A key file that group or others may access is refused, naming the path."""
    path = write_key(tmp_path / "swarm.key", KEY, mode)
    with pytest.raises(ConfigError, match="chmod 600") as info:
        load_key(path)
    assert str(path) in str(info.value)
    assert KEY.decode() not in str(info.value)


@pytest.mark.parametrize(
    ("data", "needle"),
    [(b"", "empty"), (b"\n", "empty"), (b"short key\n", "at least 16"), (b"x" * 5000, "larger")],
)
def test_load_key_refuses_bad_contents(tmp_path: Path, data: bytes, needle: str) -> None:
    """An empty, too short or oversized key file is refused with a message naming the path."""
    path = write_key(tmp_path / "swarm.key", data)
    with pytest.raises(ConfigError, match=needle) as info:
        load_key(path)
    assert str(path) in str(info.value)


def test_load_key_refuses_missing_files_and_directories(tmp_path: Path) -> None:
    """A missing path or a directory is a ConfigError naming the path."""
    with pytest.raises(ConfigError, match="cannot open"):
        load_key(tmp_path / "absent")
    os.chmod(tmp_path, 0o700)
    with pytest.raises(ConfigError, match="regular file"):
        load_key(tmp_path)


def test_peek_reads_fields_without_checking() -> None:
    """peek() returns a frame's fields with no tag or roster check, and None for non-frames."""
    from swarmd.wire import peek

    msg = GammaMessage("drone1", "m", 7, 9, 1.5, 2.5, 0.5, 2)
    signed = Codec("drone1", "m", key=b"k" * 32).encode(msg)
    assert peek(signed) == msg
    assert peek(signed[:50]) is None  # the header is whole, the ids are cut
    assert peek(b"\x00" * 60) is None
