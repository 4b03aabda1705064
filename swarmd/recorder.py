"""MCAP recording of every exchange, cheap on the tick, readable after a crash.

Hot path and cold path. ``record()`` and the per-channel methods (``tick``, ``gamma_tx``,
``gamma_rx``, ``pose``, ``setpoint``) only append a tuple to a list: no encoding, no I/O, no
clock read. ``drain()``, called by the ``run()`` task every 0.1 s and by ``close()``, encodes the
pending entries to JSON and hands them to the ``mcap`` writer. Payloads are kept by reference
until then, so a caller must not mutate a dict after recording it.

Encoding. Generic payloads (dicts) go through ``json.JSONEncoder.encode`` with compact
separators and ``allow_nan=False``; if that raises on a non-finite float, the payload is copied
with NaN/inf replaced by ``null`` and encoded again. The per-channel methods take positional
values in schema order, and "flat" channels (numbers, integers, booleans, strings) are encoded by
one %-format string built from the channel's schema, after a single ``math.prod(floats,
start=0.0)`` test that is NaN exactly when a float is not finite (then the generic path writes
null). ``bench/bench_recorder.py`` compares them: on a /tick message the format string takes
3.3 µs against 5.1 µs, and a hand-written format string is no faster than the schema-built one.
What remains is mostly ``repr(float)`` (0.2-0.3 µs a float, about 80 floats a tick) and the
``mcap`` Writer's own work per message (about 3 µs, half of a logged tick's cost): recording
the 15 messages of a 50 Hz tick with 10 neighbours costs about 97 µs of CPU in all.

Flushing and crash safety. The file is chunked (lz4, with message indexes, so Foxglove and the
``mcap`` library can seek in long recordings), and ``drain()`` calls ``Writer.flush()`` whenever
``flush_interval_s`` minus the drain period has passed since the last flush: that closes the
chunk in progress and writes it, with its message indexes, to the OS (no fsync: a SIGKILL or a
daemon crash loses nothing the OS has, a power cut may). A message recorded at t is drained by
t + drain period and flushed by t + ``flush_interval_s``, so a kill loses at most that much. The
alternative, ``use_chunking=False`` plus a file flush per drain, loses less (one drain period)
and saves about 0.5 µs a message, but writes uncompressed JSON (about 170 KiB/s at 50 Hz with
10 neighbours, against 27 KiB/s with lz4 and 19 KiB/s with zstd) in a file without indexes that
readers must scan from the start. lz4 rather than zstd: 2-8 µs less a tick in our runs, for a
40 % bigger file. The schemas and channels travel in the first chunk and the metadata before it;
a file killed before the first flush holds just those.

Reading. :func:`read_messages` reads records in file order with the library's ``StreamReader``
and stops quietly at the first error after the header (a cut record, a chunk with no end or a
bad CRC), setting ``truncated`` on the returned iterator, so it reads complete files, files
without a summary and files cut anywhere.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from enum import Enum
from operator import itemgetter
from types import TracebackType
from typing import IO, Any, Literal, Self

from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from swarmd import __version__
from swarmd.errors import SwarmdError
from swarmd.schemas import CATALOGUE, yaw_to_quaternion

__all__ = [
    "LIBRARY",
    "MessageStream",
    "Recorder",
    "UnknownChannelError",
    "encode_json",
    "parse_log_message",
    "read_messages",
    "structlog_to_recorder",
]

LIBRARY = f"swarmd {__version__}"
_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class UnknownChannelError(SwarmdError, KeyError):
    """A topic that is not in :data:`swarmd.schemas.CATALOGUE` was recorded."""


# --- encoding ------------------------------------------------------------------------------------

def _json_default(value: Any) -> Any:
    """What ``json`` cannot encode by itself: enums, numpy scalars and arrays."""
    if isinstance(value, Enum):
        return value.value
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays
    if tolist is not None:
        return tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (a deep copy of containers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, str | int | bool) or value is None:
        return value
    return _finite(_json_default(value))


_strict_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=False,
                                  default=_json_default).encode


def encode_json(payload: Any) -> str:
    """Compact JSON for ``payload``, with NaN and ±inf written as null."""
    try:
        return _strict_encode(payload)
    except ValueError:  # a non-finite float (allow_nan=False); a cycle fails again below
        return _strict_encode(_finite(payload))


_quoted: dict[Any, str] = {}


def _quote(text: Any) -> str:
    """``text`` as a JSON string, memoised: modes, reasons and ids repeat."""
    q = _quoted.get(text)
    if q is None:
        q = json.dumps(text)
        if len(_quoted) < 4096:
            _quoted[text] = q
    return q


def _getter(indices: list[int]) -> Callable[[tuple[Any, ...]], tuple[Any, ...]]:
    if not indices:
        return lambda values: ()
    if len(indices) == 1:
        i = indices[0]
        return lambda values: (values[i],)
    return itemgetter(*indices)


Encoder = Callable[[int, Any], str]
"""Turns (log_time_ns, payload) into the JSON text of one message."""


def _encode_generic(t_ns: int, payload: Any) -> str:
    return encode_json(payload)


class _FlatEncoder:
    """Encodes a tuple of values in schema order for a channel of scalar fields only."""

    __slots__ = ("_bools", "_floats", "_fmt", "_names", "_strings")

    def __init__(self, schema: Mapping[str, Any]) -> None:
        specs = {"integer": "%d", "number": "%s", "boolean": "%s", "string": "%s"}
        parts = []
        floats: list[int] = []
        self._bools: tuple[int, ...] = ()
        self._strings: tuple[int, ...] = ()
        for i, (name, sub) in enumerate(schema["properties"].items()):
            kind = sub.get("type")
            if kind not in specs:
                raise ValueError(f"{schema.get('title')}.{name}: {kind!r} is not a flat field")
            parts.append(json.dumps(name).replace("%", "%%") + ":" + specs[kind])
            if kind == "number":
                floats.append(i)
            elif kind == "boolean":
                self._bools += (i,)
            elif kind == "string":
                self._strings += (i,)
        self._fmt = "{" + ",".join(parts) + "}"
        self._floats = _getter(floats)
        self._names = tuple(schema["properties"])

    def __call__(self, t_ns: int, values: tuple[Any, ...]) -> str:
        try:
            if math.prod(self._floats(values), start=0.0) == 0.0:  # NaN iff one is not finite
                out = list(values)
                for i in self._bools:
                    out[i] = "true" if out[i] else "false"
                for i in self._strings:
                    out[i] = _quote(out[i])
                return self._fmt % tuple(out)
        except (TypeError, ValueError):  # None, NaN in an int, odd types: the generic path
            pass
        return encode_json(dict(zip(self._names, values, strict=True)))


_POSE_FMT = ('{"timestamp":{"sec":%d,"nsec":%d},"frame_id":%s,"pose":{"position":'
             '{"x":%s,"y":%s,"z":%s},"orientation":{"x":0.0,"y":0.0,"z":%s,"w":%s}}}')


def _encode_pose(t_ns: int, values: tuple[float, float, float, float, str]) -> str:
    x, y, z, yaw, frame_id = values
    _, _, qz, qw = yaw_to_quaternion(yaw)
    sec, nsec = divmod(t_ns, 1_000_000_000)
    if 0.0 * x * y * z * qz * qw == 0.0:  # NaN iff one is not finite
        return _POSE_FMT % (sec, nsec, _quote(frame_id), x, y, z, qz, qw)
    return encode_json({
        "timestamp": {"sec": sec, "nsec": nsec}, "frame_id": frame_id,
        "pose": {"position": {"x": x, "y": y, "z": z},
                 "orientation": {"x": 0.0, "y": 0.0, "z": qz, "w": qw}}})


_LOG_SKIP = frozenset({"event", "level", "logger", "timestamp", "filename", "pathname",
                       "lineno"})
_LEVEL_OF_METHOD = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4,
                    "exception": 4, "critical": 5, "fatal": 5}

_log_fields_encode = json.JSONEncoder(separators=(",", ":"), allow_nan=True,
                                      default=repr).encode


def _encode_log(t_ns: int, values: tuple[int, str, dict[str, Any], str, str, int]) -> str:
    level, event, fields, name, file, line = values
    message = event
    if fields:
        try:
            text = _strict_encode(fields)
        except (ValueError, TypeError):  # non-finite floats, objects: repr them, not fail
            text = _log_fields_encode(_finite_or_repr(fields))
        message = f"{event} {text}"
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return _strict_encode({"timestamp": {"sec": sec, "nsec": nsec}, "level": level,
                           "message": message, "name": name, "file": file, "line": line})


def _finite_or_repr(fields: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in fields.items():
        try:
            out[key] = _finite(value)
        except TypeError:
            out[key] = repr(value)
    return out


def parse_log_message(message: str) -> tuple[str, dict[str, Any]]:
    """Split a /log ``message`` into the event name and its fields (the inverse of the writer)."""
    event, _, rest = message.partition(" ")
    return event, (json.loads(rest) if rest else {})


def _flat_encoders() -> dict[str, Encoder]:
    """The fast encoder of every channel whose schema is flat."""
    out: dict[str, Encoder] = {}
    for topic, spec in CATALOGUE.items():
        try:
            out[topic] = _FlatEncoder(spec.schema)
        except ValueError:
            continue
    return out


# --- the recorder --------------------------------------------------------------------------------

_Entry = tuple[Encoder, int, int, Any]  # (encoder, channel id, log time ns, payload)


class Recorder:
    """One MCAP file per daemon run: every channel of the catalogue, JSON with JSON Schemas.

    ``metadata`` becomes the file's "swarmd" metadata record (drone id, mission, config text,
    ...), with ``software_version`` and ``started_ns`` added unless given. ``clock_ns`` is the
    wall clock (ns since the Unix epoch) used where the caller gives no time (the structlog
    processor, ``started_ns``); ``monotonic`` paces the flushes. Use from the event-loop thread.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: Mapping[str, str],
        flush_interval_s: float = 1.0,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
        compression: Literal["zstd", "lz4", "none"] = "lz4",
        max_pending: int = 200_000,
    ) -> None:
        if not flush_interval_s > 0.0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        for key, value in metadata.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(f"metadata {key!r}: keys and values must be str")
        self.path = os.fspath(path)
        self.flush_interval_s = flush_interval_s
        self.drain_period_s = 0.1  # run() sets it; the flush comes this much early
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._limit = max_pending
        self._file: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 -- closed by close()
        try:
            self._writer = Writer(self._file, compression=_COMPRESSION[compression])
            self._writer.start(profile="", library=LIBRARY)
            self._ids: dict[str, int] = {}
            schema_ids: dict[bytes, int] = {}
            for topic, spec in CATALOGUE.items():
                data = spec.schema_bytes()
                sid = schema_ids.get(data)
                if sid is None:
                    sid = self._writer.register_schema(spec.schema_name, "jsonschema", data)
                    schema_ids[data] = sid
                self._ids[topic] = self._writer.register_channel(topic, "json", sid)
            self._topics = {cid: topic for topic, cid in self._ids.items()}
            record = {"software_version": __version__, "started_ns": str(clock_ns())}
            record.update(metadata)
            self._writer.add_metadata("swarmd", record)
            # header and metadata reach the OS at once (mcap's flush/finish are unannotated)
            self._writer.flush()  # type: ignore[no-untyped-call]
        except BaseException:
            self._file.close()
            raise
        self._pending: list[_Entry] = []
        self._append = self._pending.append
        self._closed = False
        self._last_flush = monotonic()
        # counters
        n = len(self._ids) + 1
        self._count = [0] * n  # per channel id, also the MCAP sequence number
        self._encode_errors = [0] * n
        self._payload_bytes = 0
        self._drains = 0
        self._flushes = 1
        self._drain_s = 0.0
        self._drain_s_max = 0.0
        self._dropped_full = 0
        self._dropped_closed = 0
        self.last_error = ""
        # fast paths
        flat = _flat_encoders()
        ids = self._ids
        self._tick = (flat["/tick"], ids["/tick"])
        self._gtx = (flat["/gamma/tx"], ids["/gamma/tx"])
        self._grx = (flat["/gamma/rx"], ids["/gamma/rx"])
        self._detail = (flat["/setpoint/detail"], ids["/setpoint/detail"])
        self._pose_id = ids["/pose"]
        self._setpoint_id = ids["/setpoint"]
        self._log_id = ids["/log"]

    # --- hot path: append only ----------------------------------------------------------------

    def _put(self, entry: _Entry) -> None:
        if len(self._pending) < self._limit:  # the limit is 0 once closed
            self._append(entry)
        else:
            self._drop()

    def _drop(self) -> None:
        if self._closed:
            self._dropped_closed += 1
        else:
            self._dropped_full += 1

    def record(self, channel: str, log_time_ns: int, payload: Mapping[str, Any]) -> None:
        """Queue ``payload`` (a dict matching the channel's schema) on topic ``channel``."""
        try:
            cid = self._ids[channel]
        except KeyError:
            raise UnknownChannelError(
                f"unknown channel {channel!r}; known: {', '.join(self._ids)}") from None
        self._put((_encode_generic, cid, log_time_ns, payload))

    def tick(self, t_ns: int, seq: int, mono: float, gamma: float, gamma_dot: float,
             gamma_ddot: float, alpha: float, neighbour_term: float, e_p: float,
             ex: float, ey: float, ez: float, lateness_s: float, late: bool, skipped: int,
             mode: int, neighbours: int) -> None:
        """Queue one /tick message."""
        if len(self._pending) < self._limit:  # (inlined _put: these run 15 times a tick)
            self._append((*self._tick, t_ns, (
                seq, mono, gamma, gamma_dot, gamma_ddot, alpha, neighbour_term, e_p, ex, ey,
                ez, lateness_s, late, skipped, mode, neighbours)))
        else:
            self._drop()

    def gamma_tx(self, t_ns: int, sender: str, mission: str, epoch: int, seq: int,
                 sent_at: float, gamma: float, gamma_dot: float, mode: int) -> None:
        """Queue one /gamma/tx message."""
        if len(self._pending) < self._limit:
            self._append((*self._gtx, t_ns,
                          (sender, mission, epoch, seq, sent_at, gamma, gamma_dot, mode)))
        else:
            self._drop()

    def gamma_rx(self, t_ns: int, sender: str, epoch: int, seq: int, sent_at: float,
                 gamma: float, gamma_dot: float, mode: int, recv_mono: float, age_s: float,
                 accepted: bool, reason: str) -> None:
        """Queue one /gamma/rx message (``reason`` is "" when accepted)."""
        if len(self._pending) < self._limit:
            self._append((*self._grx, t_ns, (sender, epoch, seq, sent_at, gamma, gamma_dot,
                                             mode, recv_mono, age_s, accepted, reason)))
        else:
            self._drop()

    def pose(self, t_ns: int, x: float, y: float, z: float, yaw: float,
             frame_id: str = "world") -> None:
        """Queue one /pose message (foxglove.PoseInFrame stamped ``t_ns``, yaw about z)."""
        if len(self._pending) < self._limit:
            self._append((_encode_pose, self._pose_id, t_ns, (x, y, z, yaw, frame_id)))
        else:
            self._drop()

    def setpoint(self, t_ns: int, x: float, y: float, z: float, yaw: float, vx: float,
                 vy: float, vz: float, yaw_rate: float, bounded: bool, reason: str,
                 frame_id: str = "world") -> None:
        """Queue /setpoint (foxglove.PoseInFrame) and /setpoint/detail for one setpoint."""
        self._put((_encode_pose, self._setpoint_id, t_ns, (x, y, z, yaw, frame_id)))
        self._put((*self._detail, t_ns, (x, y, z, yaw, vx, vy, vz, yaw_rate, bounded, reason)))

    def log(self, method_name: str, event_dict: Mapping[str, Any]) -> None:
        """Queue a structlog event on /log (see :func:`structlog_to_recorder`)."""
        level = event_dict.get("level", method_name)
        fields = {k: v for k, v in event_dict.items() if k not in _LOG_SKIP}
        line = event_dict.get("lineno", 0)
        self._put((_encode_log, self._log_id, self._clock_ns(), (
            _LEVEL_OF_METHOD.get(str(level).lower(), 2),
            str(event_dict.get("event", "")),
            fields,
            str(event_dict.get("logger", "swarmd")),
            str(event_dict.get("pathname", event_dict.get("filename", ""))),
            line if isinstance(line, int) and line >= 0 else 0,
        )))

    # --- cold path ----------------------------------------------------------------------------

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write another metadata record now (e.g. "config"); values must be str."""
        if self._closed:
            raise ValueError("recorder is closed")
        self._writer.add_metadata(name, dict(data))

    def drain(self) -> int:
        """Encode and write the pending messages, flushing if due; return how many were written."""
        if self._closed:
            return 0
        start = time.perf_counter()
        batch = self._pending.copy()
        self._pending.clear()
        add = self._writer.add_message
        count = self._count
        written = 0
        size = 0
        for encode, cid, t_ns, payload in batch:
            try:
                data = encode(t_ns, payload).encode()
            except Exception as exc:  # a bad payload must not stop the recording
                self._encode_errors[cid] += 1
                self.last_error = f"{self._topics[cid]}: {type(exc).__name__}: {exc}"
                continue
            count[cid] += 1
            add(cid, t_ns, data, t_ns, count[cid])
            size += len(data)
            written += 1
        self._payload_bytes += size
        now = self._monotonic()
        if now - self._last_flush >= self.flush_interval_s - self.drain_period_s:
            self.flush()
            self._last_flush = now
        elapsed = time.perf_counter() - start
        self._drains += 1
        self._drain_s += elapsed
        self._drain_s_max = max(self._drain_s_max, elapsed)
        return written

    def flush(self) -> None:
        """Close the chunk in progress and hand everything written so far to the OS."""
        if self._file.closed:
            return
        self._writer.flush()  # type: ignore[no-untyped-call]  # unannotated in mcap
        self._flushes += 1

    async def run(self, stop: asyncio.Event, *, interval_s: float = 0.1) -> None:
        """Drain every ``interval_s`` until ``stop`` is set (or the task is cancelled), then close.

        ``close()`` runs synchronously in ``finally``; it writes the summary, milliseconds for an
        hour of data.
        """
        self.drain_period_s = interval_s
        try:
            while not stop.is_set():
                try:
                    async with asyncio.timeout(interval_s):
                        await stop.wait()
                except TimeoutError:
                    pass
                self.drain()
        finally:
            self.close()

    def close(self) -> None:
        """Drain, write the summary and indexes, close the file. Idempotent."""
        if self._closed:
            return
        try:
            self.drain()
        finally:
            self._closed = True
            self._limit = 0
            try:
                self._writer.finish()  # type: ignore[no-untyped-call]  # unannotated in mcap
            finally:
                self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def stats(self) -> dict[str, Any]:
        """Counters since the start: messages and encode errors per channel, bytes, drains."""
        return {
            "messages": {t: self._count[c] for t, c in self._ids.items()},
            "encode_errors": {t: self._encode_errors[c] for t, c in self._ids.items()
                              if self._encode_errors[c]},
            "payload_bytes": self._payload_bytes,
            "file_bytes": self._file_bytes(),
            "pending": len(self._pending),
            "drains": self._drains,
            "drain_s_total": self._drain_s,
            "drain_s_max": self._drain_s_max,
            "flushes": self._flushes,
            "dropped_full": self._dropped_full,
            "dropped_closed": self._dropped_closed,
        }

    def _file_bytes(self) -> int:
        if self._file.closed:
            return os.path.getsize(self.path)
        return self._file.tell()


def structlog_to_recorder(
    recorder: Recorder,
) -> Callable[[Any, str, MutableMapping[str, Any]], MutableMapping[str, Any]]:
    """A structlog processor that copies every event to the recorder's /log channel.

    Put it after ``add_log_level`` / ``merge_contextvars`` (and ``CallsiteParameterAdder`` for
    file and line) and before the renderer; it returns the event dict unchanged.
    """

    def to_recorder(logger: Any, method_name: str,
                    event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        recorder.log(method_name, event_dict)
        return event_dict

    return to_recorder


# --- reading -------------------------------------------------------------------------------------

class MessageStream(Iterator[tuple[str, int, dict[str, Any]]]):
    """(topic, log_time_ns, payload) in file order, from a complete or a cut MCAP file.

    After the iteration ends: ``truncated`` tells whether the file ended before its footer (then
    ``error`` says where the reading stopped), ``schemas`` maps each topic to the JSON Schema
    stored in the file, ``metadata`` holds the metadata records read, and ``undecodable``
    counts messages whose data was not JSON (a cut record).
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.truncated = False
        self.error = ""
        self.undecodable = 0
        self.schemas: dict[str, dict[str, Any]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._it = self._generate()

    def __next__(self) -> tuple[str, int, dict[str, Any]]:
        return next(self._it)

    def _generate(self) -> Iterator[tuple[str, int, dict[str, Any]]]:
        with open(self.path, "rb") as f:
            head = f.read(len(_MAGIC))
            if head != _MAGIC:
                if _MAGIC.startswith(head):  # killed before the magic was written
                    self.truncated, self.error = True, "file ends inside the magic"
                    return
                raise InvalidMagic(head)
            f.seek(0, io.SEEK_SET)
            schemas: dict[int, Schema] = {}
            topics: dict[int, str] = {}
            records = StreamReader(f, validate_crcs=True).records
            complete = False
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    break
                except EndOfFile:
                    self.truncated = True
                    self.error = f"file ends inside a record at byte {f.tell()}"
                    return
                except Exception as exc:  # anything else past the magic: a cut or corrupt tail
                    self.truncated = True
                    self.error = f"stopped at byte {f.tell()}: {type(exc).__name__}: {exc}"
                    return
                if isinstance(record, Message):
                    try:
                        payload = json.loads(record.data)
                    except ValueError:
                        self.undecodable += 1
                        continue
                    yield topics.get(record.channel_id, ""), record.log_time, payload
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
                    schema = schemas.get(record.schema_id)
                    if schema is not None and schema.encoding == "jsonschema":
                        self.schemas[record.topic] = json.loads(schema.data)
                elif isinstance(record, Metadata):
                    self.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
            if not complete:
                self.truncated, self.error = True, "no footer"


def read_messages(path: str | os.PathLike[str]) -> MessageStream:
    """Iterate over (topic, log_time_ns, payload) of an MCAP file, also a cut one.

    Reads in file order (which is recording order) and stops at the first unreadable record;
    check ``.truncated`` on the result after the loop.
    """
    return MessageStream(path)
