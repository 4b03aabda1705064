"""A fast single-pass MCAP reader for the analysis: raw message bytes to per-topic handlers.

:func:`swarmd.recorder.read_messages` decodes every message to a dict, about 8 µs a message; an
hour of ten drones at 50 Hz holds some 25 million messages. :func:`scan` reads the same files
(complete, without a summary, or cut anywhere by a crash) in file order, decompresses each
chunk once, walks its records with ``struct.unpack_from`` and calls the handler registered for
the message's topic with ``(log_time_ns, data)``, where ``data`` is the message's JSON bytes. A
handler decodes only what it needs, and topics without a handler cost one dict lookup.

Like ``read_messages`` it stops quietly at the first unreadable record after the magic (a cut
record, a chunk with a bad CRC or cut inside) and reports it in :class:`ScanResult`; a chunk is
used only once it has been read whole, so a truncated file loses at most its last chunk (the
recorder's flush interval).
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

__all__ = ["Handler", "ScanResult", "scan"]

Handler = Callable[[int, bytes], None]
"""Called with (log_time_ns, JSON bytes) for each message of its topic."""

_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")


@dataclass
class ScanResult:
    """What a scan found besides the messages: truncation, schemas, metadata, counts."""

    path: str
    truncated: bool = False
    error: str = ""
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)  # by topic
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: int = 0
    bytes_read: int = 0


def _string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    return buf[pos:pos + n].decode(), pos + n


class _State:
    def __init__(self, handlers: Mapping[str, Handler], result: ScanResult) -> None:
        self.handlers = handlers
        self.result = result
        self.schema_data: dict[int, tuple[str, bytes]] = {}  # id -> (encoding, data)
        self.by_channel: dict[int, Handler | None] = {}

    def schema(self, sid: int, encoding: str, data: bytes) -> None:
        self.schema_data[sid] = (encoding, data)

    def channel(self, cid: int, sid: int, topic: str) -> None:
        self.by_channel[cid] = self.handlers.get(topic)
        enc_data = self.schema_data.get(sid)
        if enc_data is not None and enc_data[0] == "jsonschema":
            with contextlib.suppress(ValueError):
                self.result.schemas[topic] = json.loads(enc_data[1])

    def chunk_records(self, data: bytes) -> None:
        """Walk the records of one decompressed chunk."""
        by_channel = self.by_channel
        unpack_head = _HEAD.unpack_from
        unpack_msg = _MSG.unpack_from
        pos = 0
        end = len(data)
        count = 0
        while pos + 9 <= end:
            op, length = unpack_head(data, pos)
            body = pos + 9
            pos = body + length
            if op == _OP_MESSAGE:
                cid, _, log_time, _ = unpack_msg(data, body)
                h = by_channel.get(cid)
                count += 1
                if h is not None:
                    h(log_time, data[body + 22:pos])
            elif op == _OP_SCHEMA:
                (sid,) = _U16.unpack_from(data, body)
                _, p = _string(data, body + 2)  # name
                encoding, p = _string(data, p)
                (n,) = _U32.unpack_from(data, p)
                self.schema(sid, encoding, data[p + 4:p + 4 + n])
            elif op == _OP_CHANNEL:
                cid, sid = struct.unpack_from("<HH", data, body)
                topic, _ = _string(data, body + 4)
                self.channel(cid, sid, topic)
        self.result.messages += count


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]  # no stubs

        data: bytes = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                       max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    return data


def scan(path: str | os.PathLike[str], handlers: Mapping[str, Handler]) -> ScanResult:
    """Read ``path`` once, calling ``handlers[topic](log_time_ns, data)`` per message."""
    result = ScanResult(os.fspath(path))
    state = _State(handlers, result)
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            if _MAGIC.startswith(head):
                result.truncated, result.error = True, "file ends inside the magic"
                return result
            raise ValueError(f"{path}: not an MCAP file")
        f.seek(0)
        records = StreamReader(f, emit_chunks=True).records
        complete = False
        try:
            for record in records:
                if isinstance(record, Chunk):
                    state.chunk_records(_decompress(record))
                elif isinstance(record, Message):  # an unchunked file
                    result.messages += 1
                    h = state.by_channel.get(record.channel_id)
                    if h is not None:
                        h(record.log_time, record.data)
                elif isinstance(record, Schema):
                    state.schema(record.id, record.encoding, record.data)
                elif isinstance(record, Channel):
                    state.channel(record.id, record.schema_id, record.topic)
                elif isinstance(record, Metadata):
                    result.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Footer):
                    complete = True
        except EndOfFile:
            result.truncated = True
            result.error = f"file ends inside a record at byte {f.tell()}"
        except Exception as exc:  # anything past the magic: a cut or corrupt tail
            result.truncated = True
            result.error = f"stopped at byte {f.tell()}: {type(exc).__name__}: {exc}"
        else:
            if not complete:
                result.truncated, result.error = True, "no footer"
        result.bytes_read = f.tell()
    return result
