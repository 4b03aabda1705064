"""Fuzzing the decoder: whatever bytes arrive, decode returns a valid message or a WireError.

Four properties (arbitrary bytes and mutated valid frames, each with and without a key) share a
time budget of SWARMD_FUZZ_SECONDS (default 10 s): each is rerun with fresh examples until its
share is spent.
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarmd.core.modes import Mode
from swarmd.errors import WireError
from swarmd.wire import MAX_FRAME, MAX_ID_BYTES, REASONS, Codec, GammaMessage

pytestmark = pytest.mark.timeout(120)

BUDGET_S = float(os.environ.get("SWARMD_FUZZ_SECONDS", "10"))
KEY = b"fuzzing key, not a secret, 32 b."
ROSTER = frozenset({"d1", "d2", "drône-3", "me"})
FUZZ_SETTINGS = settings(
    max_examples=500,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

SENDERS = Codec("d1", "m"), Codec("d1", "m", key=KEY)
RECEIVERS = {
    "plain": Codec("me", "m", roster=ROSTER),
    "hmac": Codec("me", "m", key=KEY, roster=ROSTER),
}


def check(codec: Codec, frame: bytes) -> None:
    """decode(frame) either raises WireError with a declared reason or returns a sane message."""
    try:
        got = codec.decode(frame)
    except WireError as exc:
        assert exc.reason in REASONS
        return
    assert isinstance(got, GammaMessage)
    assert got.mission == "m"
    assert got.sender != "me" and got.sender in ROSTER
    assert math.isfinite(got.sent_at) and got.sent_at >= 0
    assert math.isfinite(got.gamma) and abs(got.gamma) <= 1e6
    assert math.isfinite(got.gamma_dot) and abs(got.gamma_dot) <= 100
    assert got.mode in set(Mode)
    assert 0 <= got.epoch < 2**64 and 0 <= got.seq < 2**64
    assert len(frame) <= MAX_FRAME


def run_for(seconds: float, test: Callable[[], None]) -> None:
    """Run the hypothesis ``test`` again and again (new examples each time) for ``seconds``."""
    end = time.monotonic() + seconds
    test()
    while time.monotonic() < end:
        test()


ids = st.sampled_from([*sorted(ROSTER), "m", "x" * MAX_ID_BYTES]) | st.text(
    min_size=1, max_size=20
)
messages = st.builds(
    GammaMessage,
    sender=ids,
    mission=st.sampled_from(["m", "m2"]),
    epoch=st.integers(0, 2**64 - 1),
    seq=st.integers(0, 2**64 - 1),
    sent_at=st.floats(0, 2e9),
    gamma=st.floats(-1e6, 1e6),
    gamma_dot=st.floats(-100, 100),
    mode=st.sampled_from(list(Mode)),
)


@st.composite
def valid_frames(draw: st.DrawFn) -> bytes:
    """A frame a real sender could produce (signed or not)."""
    m = draw(messages)
    sender = draw(st.sampled_from(SENDERS))
    try:
        return sender.encode(m)
    except WireError:  # a generated id that is not valid on the wire
        return sender.encode(m._replace(sender="d2"))


FLOAT_OFFSETS = (24, 32, 40)
SPECIAL_FLOATS = [math.nan, math.inf, -math.inf, -0.0, 1e308, -1.0, 5e-324]


@st.composite
def mutated_frames(draw: st.DrawFn) -> bytes:
    """A valid frame with a few bit flips, cuts, extensions or field edits."""
    data = bytearray(draw(valid_frames()))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "extend", "byte", "length", "float"]))
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del data[draw(st.integers(0, len(data))) :]
        elif op == "extend":
            data += draw(st.binary(min_size=1, max_size=80))
        elif op == "byte" and data:
            data[draw(st.integers(0, min(7, len(data) - 1)))] = draw(st.integers(0, 255))
        elif op == "length" and len(data) > 6:
            data[draw(st.sampled_from([5, 6]))] = draw(
                st.sampled_from([0, 1, 2, 63, 64, 65, 128, 255]) | st.integers(0, 255)
            )
        elif op == "float" and len(data) >= 48:
            offset = draw(st.sampled_from(FLOAT_OFFSETS))
            value = draw(st.sampled_from(SPECIAL_FLOATS) | st.floats())
            data[offset : offset + 8] = struct.pack("<d", value)
    return bytes(data)


@pytest.mark.parametrize("which", sorted(RECEIVERS))
def test_arbitrary_bytes_only_raise_wire_error(which: str) -> None:
    """Random bytes of any length never make decode raise anything but WireError."""
    codec = RECEIVERS[which]

    @FUZZ_SETTINGS
    @given(st.binary(max_size=MAX_FRAME + 64) | st.binary(min_size=44, max_size=120))
    def prop(frame: bytes) -> None:
        check(codec, frame)

    run_for(BUDGET_S / 4, prop)


@pytest.mark.parametrize("which", sorted(RECEIVERS))
def test_mutated_frames_only_raise_wire_error(which: str) -> None:
    """Valid frames with flipped bits, cuts, extensions and edited fields decode or WireError."""
    codec = RECEIVERS[which]

    @FUZZ_SETTINGS
    @given(mutated_frames())
    def prop(frame: bytes) -> None:
        check(codec, frame)

    run_for(BUDGET_S / 4, prop)


@FUZZ_SETTINGS
@given(messages, st.booleans())
def test_every_valid_message_round_trips(m: GammaMessage, keyed: bool) -> None:
    """Any message the sender can encode decodes to the same message at a peer."""
    key = KEY if keyed else None
    try:
        frame = Codec("d1", m.mission, key=key).encode(m)
    except WireError as exc:
        assert exc.reason in {"bad_length", "bad_utf8"}  # generated ids can be invalid
        return
    if m.sender == "me":
        return
    assert Codec("me", m.mission, key=key).decode(frame) == m
