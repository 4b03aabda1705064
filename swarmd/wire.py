"""The gamma message codec: versioned, bounded, optionally authenticated (DESIGN.md, wire).

A :class:`GammaMessage` is what a drone publishes at every consensus tick (ALGORITHM.md section 3):
its virtual time ``gamma`` and rate ``gamma_dot``, valid at the sender's clock time ``sent_at``, so
a receiver can refer a neighbour's value to its own instant (``gamma + gamma_dot * age``).

Frame layout, version 1 (all integers and floats little-endian)::

    offset  size  field
    0       2     magic          b"\\xa7\\x47"
    2       1     version        1
    3       1     flags          bit 0: authenticated (a tag follows); other bits must be 0
    4       1     mode           a :class:`~swarmd.core.modes.Mode` value (0 idle, 1 traj, 2 cons)
    5       1     sender_len     1..64, UTF-8 bytes of the sender id
    6       1     mission_len    1..64, UTF-8 bytes of the mission id
    7       1     reserved       must be 0
    8       8     epoch          u64, the sender's wall-clock ns at boot (a restart makes it larger)
    16      8     seq            u64, per-epoch message counter
    24      8     sent_at        f64, sender's unix time (s) at which gamma is valid; finite, >= 0
    32      8     gamma          f64, |gamma| <= gamma_max
    40      8     gamma_dot      f64, |gamma_dot| <= gamma_dot_max
    48      n     sender         UTF-8, printable
    48+n    m     mission        UTF-8, printable
    48+n+m  32    tag            HMAC-SHA256(key, every preceding byte), only if flags bit 0

So a version-1 frame is 50..208 bytes. :data:`MAX_FRAME` (256) is the bound every transport
enforces before decoding; it leaves room for a later version to be recognised (``bad_version``)
rather than discarded as oversized.

Decoding checks, in this order, and raises :class:`~swarmd.errors.WireError` with one of these
``reason`` values (and nothing else, whatever the input; see :data:`REASONS`):

``truncated``       shorter than the fixed header
``oversized``       longer than :data:`MAX_FRAME`
``bad_magic``       not a gamma frame
``bad_version``     another version, or unknown flag bits (a feature this code does not know)
``bad_length``      an id length outside 1..64, reserved byte set, or the frame size disagrees
                    with the lengths and the flags
``missing_tag``     a key is configured but the frame is not authenticated
``unexpected_tag``  the frame is authenticated but no key is configured: a swarm configuration
                    mismatch, refused so that it shows in the counters instead of passing silently
``bad_tag``         the tag does not match (compared with :func:`hmac.compare_digest`); checked
                    before anything in the body is trusted
``bad_utf8``        an id is not UTF-8 or holds a non-printable character
``other_mission``   another mission id than ours
``own_message``     our own id as sender (a looped-back frame)
``unknown_sender``  a roster is configured and the sender is not in it
``non_finite``      NaN or infinity in sent_at, gamma or gamma_dot
``out_of_range``    a mode that is not a Mode, sent_at < 0, |gamma| > gamma_max,
                    |gamma_dot| > gamma_dot_max

What the codec does NOT do: ordering and replay protection. A valid frame can be replayed by
anyone who captured it, and frames can arrive out of order. The neighbour table of the core keeps,
per sender, the newest ``(epoch, seq)`` and refuses anything not newer: the epoch changes on a
restart (so a rebooted peer is accepted again) and the tag makes both fields unforgeable.

:func:`load_key` reads the shared swarm key from a file; see its docstring for the format.
"""

from __future__ import annotations

import hmac
import math
import os
import stat
import struct
from hashlib import sha256
from typing import NamedTuple

from swarmd.core.modes import Mode
from swarmd.errors import ConfigError, WireError

__all__ = [
    "HEADER_SIZE",
    "MAGIC",
    "MAX_FRAME",
    "MAX_ID_BYTES",
    "MIN_KEY_BYTES",
    "REASONS",
    "TAG_SIZE",
    "VERSION",
    "Codec",
    "GammaMessage",
    "load_key",
]

MAGIC = b"\xa7\x47"
VERSION = 1
FLAG_AUTH = 0x01
MAX_ID_BYTES = 64
TAG_SIZE = 32
MIN_KEY_BYTES = 16
MAX_KEY_FILE_BYTES = 4096
MAX_FRAME = 256

_HEADER = struct.Struct("<2sBBBBBBQQddd")
HEADER_SIZE = _HEADER.size  # 48
MAX_V1_FRAME = HEADER_SIZE + 2 * MAX_ID_BYTES + TAG_SIZE  # 208
assert MAX_V1_FRAME <= MAX_FRAME

REASONS: frozenset[str] = frozenset(
    {
        "truncated",
        "oversized",
        "bad_magic",
        "bad_version",
        "bad_length",
        "missing_tag",
        "unexpected_tag",
        "bad_tag",
        "bad_utf8",
        "other_mission",
        "own_message",
        "unknown_sender",
        "non_finite",
        "out_of_range",
    }
)
"""Every ``WireError.reason`` that :meth:`Codec.decode` can raise: pre-create counters from it."""

_U64_MAX = (1 << 64) - 1
_MODES: tuple[Mode, ...] = tuple(sorted(Mode))
_MODE_COUNT = len(_MODES)
assert all(m.value == i for i, m in enumerate(_MODES))
_isfinite = math.isfinite
_compare_digest = hmac.compare_digest


class GammaMessage(NamedTuple):
    """One published virtual-time sample of a drone (see the module docstring for each field)."""

    sender: str
    mission: str
    epoch: int
    seq: int
    sent_at: float
    gamma: float
    gamma_dot: float
    mode: int


def _id_error(value: str) -> tuple[str, str] | None:
    """Why ``value`` cannot be an id on the wire as ``(reason, detail)``, or None if it can."""
    try:
        raw = value.encode("utf-8")
    except UnicodeEncodeError:  # lone surrogates
        return "bad_utf8", "id is not encodable as UTF-8"
    if not 1 <= len(raw) <= MAX_ID_BYTES:
        return "bad_length", f"id is {len(raw)} bytes in UTF-8, must be 1..{MAX_ID_BYTES}"
    if not value.isprintable():
        return "bad_utf8", "id holds a non-printable character"
    return None


def _encode_id(value: str) -> bytes:
    problem = _id_error(value)
    if problem is not None:
        raise WireError(*problem)
    return value.encode("utf-8")


class Codec:
    """Encodes our own messages and decodes and validates our neighbours' frames.

    ``own_id`` and ``mission_id`` are this drone's ids: frames from ``own_id`` are refused
    (``own_message``), and so are frames of another mission. With ``key`` (at least 16 bytes;
    see :func:`load_key`) every frame sent carries an HMAC-SHA256 tag and every frame received
    must carry a valid one. With ``roster`` only those sender ids are accepted. ``gamma_max`` and
    ``gamma_dot_max`` bound the values in both directions. A bad argument raises
    :class:`~swarmd.errors.ConfigError`.

    The codec is stateless after construction (no sequence tracking: see the module docstring),
    so one instance may serve every transport of the daemon.
    """

    __slots__ = (
        "_gamma_dot_max",
        "_gamma_max",
        "_key",
        "_mac",
        "_mission_b",
        "_mission_id",
        "_own_b",
        "_own_id",
        "_roster",
        "_tag_flags",
    )

    def __init__(
        self,
        own_id: str,
        mission_id: str,
        key: bytes | None = None,
        roster: frozenset[str] | None = None,
        gamma_max: float = 1e6,
        gamma_dot_max: float = 100.0,
    ) -> None:
        for what, value in (("own_id", own_id), ("mission_id", mission_id)):
            problem = _id_error(value)
            if problem is not None:
                raise ConfigError(f"{what} {value!r}: {problem[1]}")
        if key is not None and len(key) < MIN_KEY_BYTES:
            raise ConfigError(f"swarm key is {len(key)} bytes, at least {MIN_KEY_BYTES} needed")
        if roster is not None:
            for member in roster:
                problem = _id_error(member)
                if problem is not None:
                    raise ConfigError(f"roster id {member!r}: {problem[1]}")
        for what, bound in (("gamma_max", gamma_max), ("gamma_dot_max", gamma_dot_max)):
            if not (_isfinite(bound) and bound > 0):
                raise ConfigError(f"{what} must be finite and > 0, got {bound!r}")
        self._own_id = own_id
        self._mission_id = mission_id
        self._own_b = own_id.encode("utf-8")
        self._mission_b = mission_id.encode("utf-8")
        self._key = bytes(key) if key is not None else None
        self._tag_flags = FLAG_AUTH if key is not None else 0
        # A keyed HMAC state, copied per frame: saves re-deriving the pads every time.
        self._mac = hmac.new(self._key, digestmod=sha256) if self._key is not None else None
        self._roster = roster
        self._gamma_max = float(gamma_max)
        self._gamma_dot_max = float(gamma_dot_max)

    @property
    def own_id(self) -> str:
        return self._own_id

    @property
    def mission_id(self) -> str:
        return self._mission_id

    @property
    def authenticated(self) -> bool:
        """True when a key is configured (frames are signed and must be signed)."""
        return self._key is not None

    def __repr__(self) -> str:  # never shows the key
        return (
            f"Codec(own_id={self._own_id!r}, mission_id={self._mission_id!r}, "
            f"authenticated={self.authenticated}, roster={self._roster!r})"
        )

    def encode(self, msg: GammaMessage) -> bytes:
        """The frame for ``msg``; raises WireError if a value could not pass :meth:`decode`.

        ``msg.sender`` and ``msg.mission`` are normally our own ids (precomputed bytes); other
        ids are encoded and validated on the fly (relays, simulators, tests).
        """
        sender_b = self._own_b if msg.sender == self._own_id else _encode_id(msg.sender)
        mission_b = (
            self._mission_b if msg.mission == self._mission_id else _encode_id(msg.mission)
        )
        sent_at = msg.sent_at
        gamma = msg.gamma
        gamma_dot = msg.gamma_dot
        if not (_isfinite(sent_at) and _isfinite(gamma) and _isfinite(gamma_dot)):
            raise WireError("non_finite", "sent_at, gamma and gamma_dot must be finite")
        mode = msg.mode
        if (
            sent_at < 0.0
            or abs(gamma) > self._gamma_max
            or abs(gamma_dot) > self._gamma_dot_max
            or not 0 <= mode < _MODE_COUNT
            or not 0 <= msg.epoch <= _U64_MAX
            or not 0 <= msg.seq <= _U64_MAX
        ):
            raise WireError("out_of_range", "a field is outside its bounds")
        try:
            head = _HEADER.pack(
                MAGIC,
                VERSION,
                self._tag_flags,
                mode,
                len(sender_b),
                len(mission_b),
                0,
                msg.epoch,
                msg.seq,
                sent_at,
                gamma,
                gamma_dot,
            )
        except struct.error as exc:  # e.g. a float where an int belongs
            raise WireError("out_of_range", str(exc)) from None
        body = head + sender_b + mission_b
        mac = self._mac
        if mac is None:
            return body
        mac = mac.copy()
        mac.update(body)
        return body + mac.digest()

    def decode(self, frame: bytes) -> GammaMessage:
        """The message in ``frame`` if it passes every check, else WireError (module docstring)."""
        size = len(frame)
        if size < HEADER_SIZE:
            raise WireError("truncated", f"{size} bytes")
        if size > MAX_FRAME:
            raise WireError("oversized", f"{size} bytes")
        (
            magic,
            version,
            flags,
            mode,
            sender_len,
            mission_len,
            reserved,
            epoch,
            seq,
            sent_at,
            gamma,
            gamma_dot,
        ) = _HEADER.unpack_from(frame)
        if magic != MAGIC:
            raise WireError("bad_magic")
        if version != VERSION:
            raise WireError("bad_version", f"version {version}")
        if flags & ~FLAG_AUTH:
            raise WireError("bad_version", f"unknown flags 0x{flags:02x}")
        if not (1 <= sender_len <= MAX_ID_BYTES and 1 <= mission_len <= MAX_ID_BYTES):
            raise WireError("bad_length", "id length outside 1..64")
        if reserved:
            raise WireError("bad_length", "reserved byte set")
        ids_end = HEADER_SIZE + sender_len + mission_len
        tagged = flags & FLAG_AUTH
        expected = ids_end + TAG_SIZE if tagged else ids_end
        if size != expected:
            if size < expected:
                raise WireError("truncated", f"{size} bytes, header says {expected}")
            raise WireError("bad_length", f"{size} bytes, header says {expected}")
        mac = self._mac
        if mac is not None:
            if not tagged:
                raise WireError("missing_tag")
            mac = mac.copy()
            mac.update(frame[:ids_end])
            if not _compare_digest(mac.digest(), frame[ids_end:]):
                raise WireError("bad_tag")
        elif tagged:
            raise WireError("unexpected_tag", "frame is signed but no swarm key is configured")
        try:
            sender = frame[HEADER_SIZE : HEADER_SIZE + sender_len].decode("utf-8")
            mission = frame[HEADER_SIZE + sender_len : ids_end].decode("utf-8")
        except UnicodeDecodeError:
            raise WireError("bad_utf8") from None
        if not (sender.isprintable() and mission.isprintable()):
            raise WireError("bad_utf8", "non-printable character in an id")
        if mission != self._mission_id:
            raise WireError("other_mission", mission)
        if sender == self._own_id:
            raise WireError("own_message")
        roster = self._roster
        if roster is not None and sender not in roster:
            raise WireError("unknown_sender", sender)
        if not (_isfinite(sent_at) and _isfinite(gamma) and _isfinite(gamma_dot)):
            raise WireError("non_finite")
        if mode >= _MODE_COUNT:
            raise WireError("out_of_range", f"mode {mode}")
        if sent_at < 0.0:
            raise WireError("out_of_range", "sent_at < 0")
        if abs(gamma) > self._gamma_max:
            raise WireError("out_of_range", "gamma")
        if abs(gamma_dot) > self._gamma_dot_max:
            raise WireError("out_of_range", "gamma_dot")
        return GammaMessage(
            sender, mission, epoch, seq, sent_at, gamma, gamma_dot, _MODES[mode]
        )


def peek(frame: bytes) -> GammaMessage | None:
    """The fields of a swarmd frame WITHOUT any check (no tag, range or roster), or None.

    For transports that carry the frame inside a message of their own (ROS) and fill that
    message's fields from it; the receiving daemon still decodes the frame with its Codec.
    """
    if len(frame) < HEADER_SIZE:
        return None
    magic, _v, _f, mode, slen, mlen, _r, epoch, seq, sent_at, gamma, gamma_dot = \
        _HEADER.unpack_from(frame)
    if magic != MAGIC or len(frame) < HEADER_SIZE + slen + mlen:
        return None
    try:
        sender = frame[HEADER_SIZE:HEADER_SIZE + slen].decode()
        mission = frame[HEADER_SIZE + slen:HEADER_SIZE + slen + mlen].decode()
    except UnicodeDecodeError:
        return None
    return GammaMessage(sender, mission, epoch, seq, sent_at, gamma, gamma_dot, mode)


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The swarm key stored in the file at ``path``.

    Format, kept simple: the key is the file's bytes, minus one trailing newline (``\\n`` or
    ``\\r\\n``), used as they are (no hex or base64 decoding), at least 16 bytes. A good key:
    ``openssl rand -hex 32 > swarm.key`` (64 ASCII bytes, 256 random bits); every drone must use
    the same file. The file must be a regular file not readable or writable by group or others
    (``chmod 600``), and at most 4096 bytes. Any problem raises
    :class:`~swarmd.errors.ConfigError` naming the path; the key itself is never put in a message.
    """
    name = os.fspath(path)
    try:
        fd = os.open(name, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigError(f"swarm key file {name}: cannot open: {exc.strerror}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError(f"swarm key file {name}: not a regular file")
        if info.st_mode & 0o077:
            raise ConfigError(
                f"swarm key file {name}: permissions {stat.S_IMODE(info.st_mode):04o} let group "
                f"or others access it; run: chmod 600 {name}"
            )
        if info.st_size > MAX_KEY_FILE_BYTES:
            raise ConfigError(f"swarm key file {name}: larger than {MAX_KEY_FILE_BYTES} bytes")
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(MAX_KEY_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_KEY_FILE_BYTES:
        raise ConfigError(f"swarm key file {name}: larger than {MAX_KEY_FILE_BYTES} bytes")
    if data.endswith(b"\r\n"):
        data = data[:-2]
    elif data.endswith(b"\n"):
        data = data[:-1]
    if not data:
        raise ConfigError(f"swarm key file {name}: empty")
    if len(data) < MIN_KEY_BYTES:
        raise ConfigError(
            f"swarm key file {name}: key is {len(data)} bytes, at least {MIN_KEY_BYTES} needed"
        )
    return data
