"""The MCAP recorder (swarmd/recorder.py) and the channel schemas (swarmd/schemas.py)."""

from __future__ import annotations

import asyncio
import inspect
import json
import math
import os
import select
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
import structlog
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from swarmd import __version__
from swarmd.recorder import (
    LIBRARY,
    Recorder,
    UnknownChannelError,
    _FlatEncoder,
    parse_log_message,
    read_messages,
    structlog_to_recorder,
)
from swarmd.schemas import (
    CATALOGUE,
    SchemaValidationError,
    pose_in_frame,
    validate,
    yaw_to_quaternion,
)

T0 = 1_781_234_567_123_456_789  # a wall-clock instant, ns since the Unix epoch
EPOCH = 1_781_234_000_000_000_000

SAMPLES: dict[str, dict[str, Any]] = {
    "/gamma/tx": {"sender": "d1", "mission": "m1", "epoch": EPOCH, "seq": 42,
                  "sent_at": 1_781_234_567.125, "gamma": 12.5, "gamma_dot": 0.98, "mode": 2},
    "/gamma/rx": {"sender": "d2", "epoch": EPOCH, "seq": 41, "sent_at": 1_781_234_567.121,
                  "gamma": 12.25, "gamma_dot": 1.01, "mode": 2, "recv_mono": 345.25,
                  "age_s": 0.004, "accepted": False, "reason": "stale"},
    "/rejected": {"reason": "bad_mac", "size": 64, "source": "udp://127.0.0.1:47001"},
    "/pose": pose_in_frame(T0, 1.0, -2.0, 3.5, 0.75),
    "/setpoint": pose_in_frame(T0, 1.5, -2.0, 3.5, -0.25, "map"),
    "/setpoint/detail": {"x": 1.5, "y": -2.0, "z": 3.5, "yaw": -0.25, "vx": 0.5, "vy": 0.0,
                         "vz": -0.1, "yaw_rate": 0.02, "bounded": True, "reason": "speed"},
    "/tick": {"seq": 7, "mono": 345.26, "gamma": 12.5, "gamma_dot": 0.98, "gamma_ddot": -0.01,
              "alpha": 0.97, "neighbour_term": 0.012, "e_p": 0.05, "ex": 0.03, "ey": -0.02,
              "ez": 0.01, "lateness_s": 0.0003, "late": False, "skipped": 0, "mode": 2,
              "neighbours": 10},
    "/neighbours": {"event": "join", "peer": "d3", "epoch": EPOCH, "gamma": 1.0, "age_s": 0.01,
                    "mono": 12.0},
    "/mode": {"mode": "consensus", "previous": "trajectory", "reason": "service call",
              "gamma": 3.25},
    "/control": {"request": {"service": "consensus", "cmd": "start", "at": 1_781_234_567.5},
                 "reply": {"success": True, "exit_code": 1,
                           "reason": "consensus added to the running trajectory following"},
                 "source": "cli"},
    "/vehicle": {"connected": True, "armed": False, "mode": "OFFBOARD", "link_alive": True,
                 "pose_age_s": 0.02, "flavour": "px4"},
    "/log": {"timestamp": {"sec": 1_781_234_567, "nsec": 5}, "level": 3,
             "message": 'peer_stale {"peer":"d7","age_s":0.8}', "name": "swarmd",
             "file": "swarmd/daemon.py", "line": 120},
    "/mavlink": {"direction": "rx", "msg_type": "HEARTBEAT", "sysid": 1, "compid": 1,
                 "fields": {"type": 2, "autopilot": 12, "base_mode": 81, "custom_mode": 0}},
    "/status": {"sent": 100, "received": 950, "dropped": 1,
                "rejected": {"bad_mac": 2, "stale": 3}, "late_ticks": 0, "skipped_ticks": 0},
}


class FakeMonotonic:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _open(path: Path, **kwargs: Any) -> Recorder:
    return Recorder(path, metadata={"drone_id": "d1", "mission": "m1"}, **kwargs)


def _read_all(path: Path) -> list[tuple[str, int, dict[str, Any], dict[str, Any], str, str]]:
    """(topic, log time, payload, schema, schema name, encodings) of every message, via mcap."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None
            out.append((channel.topic, message.log_time, _strict_loads(message.data),
                        json.loads(schema.data), schema.name,
                        f"{schema.encoding}/{channel.message_encoding}"))
    return out


def _strict_loads(data: bytes) -> Any:
    """json.loads that refuses NaN and Infinity, which are not JSON."""
    def refuse(name: str) -> None:
        raise ValueError(f"{name} is not valid JSON")
    return json.loads(data, parse_constant=refuse)


def _record_samples_with_methods(rec: Recorder) -> None:
    """The samples of the channels that have a per-channel method, recorded through it."""
    s = SAMPLES
    rec.tick(T0, *s["/tick"].values())
    rec.gamma_tx(T0, *s["/gamma/tx"].values())
    rec.gamma_rx(T0, *s["/gamma/rx"].values())
    rec.pose(T0, 1.0, -2.0, 3.5, 0.75)
    d = s["/setpoint/detail"]
    rec.setpoint(T0, d["x"], d["y"], d["z"], d["yaw"], d["vx"], d["vy"], d["vz"], d["yaw_rate"],
                 d["bounded"], d["reason"], "map")


# --- round trip and schemas ----------------------------------------------------------------------

def test_every_channel_round_trips_through_a_real_file(tmp_path: Path) -> None:
    """Each catalogue channel has a sample, and record() + close() give it back equal via mcap."""
    assert set(SAMPLES) == set(CATALOGUE), "give every new channel a sample here"
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        for i, (topic, payload) in enumerate(SAMPLES.items()):
            rec.record(topic, T0 + i, payload)
    got = _read_all(path)
    assert [(topic, t, payload) for topic, t, payload, *_ in got] == [
        (topic, T0 + i, payload) for i, (topic, payload) in enumerate(SAMPLES.items())]
    for topic, _, _, schema, name, encodings in got:
        assert schema == CATALOGUE[topic].schema
        assert name == CATALOGUE[topic].schema_name
        assert encodings == "jsonschema/json"


def test_per_channel_methods_write_what_record_writes(tmp_path: Path) -> None:
    """tick, gamma_tx, gamma_rx, pose and setpoint encode exactly the sample dicts."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        _record_samples_with_methods(rec)
    got = [(topic, t, payload) for topic, t, payload, *_ in _read_all(path)]
    assert got == [(topic, T0, SAMPLES[topic]) for topic in (
        "/tick", "/gamma/tx", "/gamma/rx", "/pose", "/setpoint", "/setpoint/detail")]


@pytest.mark.parametrize("method, topic", [
    ("tick", "/tick"), ("gamma_tx", "/gamma/tx"), ("gamma_rx", "/gamma/rx"),
    ("setpoint", "/setpoint/detail")])
def test_per_channel_method_parameters_follow_the_schema(method: str, topic: str) -> None:
    """The positional parameters after t_ns are the schema's properties, in its order."""
    params = [p for p in inspect.signature(getattr(Recorder, method)).parameters
              if p not in ("self", "t_ns", "frame_id")]
    assert params == list(CATALOGUE[topic].schema["properties"])


def test_every_message_validates_against_the_schema_stored_in_the_file(tmp_path: Path) -> None:
    """Every message written, by record() or by a per-channel method, matches its file schema."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        for topic, payload in SAMPLES.items():
            rec.record(topic, T0, payload)
        _record_samples_with_methods(rec)
        rec.tick(T0, *({**SAMPLES["/tick"], "gamma": math.nan, "ex": -math.inf}).values())
    got = _read_all(path)
    assert len(got) == len(SAMPLES) + 7
    for _topic, _, payload, schema, _, _ in got:
        validate(payload, schema)
    stream = read_messages(path)
    for topic, _, payload in stream:
        validate(payload, stream.schemas[topic])
    assert set(stream.schemas) == set(CATALOGUE)


@pytest.mark.parametrize("topic, change, complaint", [
    ("/tick", {"seq": 1.5}, "expected integer"),
    ("/tick", {"late": 0}, "expected boolean"),
    ("/tick", {"mode": True}, "expected integer"),
    ("/tick", {"gamma": "1.0"}, "expected number"),
    ("/tick", {"seq": -1}, "minimum"),
    ("/tick", {"seq": None}, "expected integer"),
    ("/tick", {"extra": 1}, "unexpected property 'extra'"),
    ("/neighbours", {"event": "left"}, "is not one of"),
    ("/gamma/rx", {"reason": None}, "expected string"),
    ("/control", {"reply": {"success": True, "exit_code": 0}}, "missing required property"),
    ("/status", {"rejected": {"bad_mac": "2"}}, "$.rejected.bad_mac: expected integer"),
    ("/log", {"level": 7}, "matches 0 of the oneOf"),
    ("/log", {"level": True}, "matches 0 of the oneOf"),
    ("/pose", {"frame_id": 3}, "expected string"),
    ("/mavlink", {"sysid": 256}, "maximum"),
])
def test_the_validator_rejects_what_a_schema_forbids(topic: str, change: dict[str, Any],
                                                     complaint: str) -> None:
    """validate() raises, naming the problem, for wrong types, ranges, enums and properties."""
    instance = {**SAMPLES[topic], **change}
    with pytest.raises(SchemaValidationError) as err:
        validate(instance, CATALOGUE[topic].schema)
    assert complaint in str(err.value)


def test_the_validator_refuses_keywords_it_does_not_check() -> None:
    """A schema using an unsupported keyword (pattern) fails instead of passing unchecked."""
    with pytest.raises(SchemaValidationError, match="unsupported schema keywords"):
        validate("abc", {"type": "string", "pattern": "^x"})


def test_a_missing_required_property_is_rejected() -> None:
    """Dropping any property of a closed swarmd schema fails validation."""
    payload = dict(SAMPLES["/gamma/rx"])
    del payload["age_s"]
    with pytest.raises(SchemaValidationError, match="'age_s'"):
        validate(payload, CATALOGUE["/gamma/rx"].schema)


def _foxglove_problems(schema: dict[str, Any], where: str) -> list[str]:
    """What Foxglove's JSON Schema parser would refuse, by its rules as documented in schemas."""
    problems = []
    if schema.get("type") != "object":
        return [f"{where}: not an object"]
    if not isinstance(schema.get("properties"), dict):
        return [f"{where}: object without properties"]
    for name, field in schema["properties"].items():
        at = f"{where}.{name}"
        if "oneOf" in field:
            if not all(isinstance(alt.get("const"), int) for alt in field["oneOf"]):
                problems.append(f"{at}: oneOf alternatives must be number consts")
            continue
        kind = field.get("type")
        if kind == "object":
            problems += _foxglove_problems(field, at)
        elif kind == "array":
            if field.get("items", {}).get("type") not in ("boolean", "string", "number",
                                                         "integer", "object"):
                problems.append(f"{at}: array items need a type")
        elif kind not in ("boolean", "string", "number", "integer"):
            problems.append(f"{at}: type {kind!r}")
    return problems


def test_schemas_stay_within_what_foxglove_parses() -> None:
    """Every field has one type name Foxglove knows, objects have properties, enums are consts."""
    for topic, spec in CATALOGUE.items():
        assert _foxglove_problems(dict(spec.schema), topic) == []
        assert spec.schema["$schema"].startswith("https://json-schema.org/")
    assert CATALOGUE["/pose"].schema_name == CATALOGUE["/setpoint"].schema_name == (
        "foxglove.PoseInFrame")
    assert CATALOGUE["/log"].schema_name == "foxglove.Log"


def test_every_float_field_is_nullable() -> None:
    """Each number field carries nullable, since non-finite values are written as null."""
    def walk(schema: dict[str, Any], where: str) -> list[str]:
        bad = []
        for name, field in schema.get("properties", {}).items():
            if field.get("type") == "number" and field.get("nullable") is not True:
                bad.append(f"{where}.{name}")
            bad += walk(field, f"{where}.{name}")
        return bad
    assert [b for topic, spec in CATALOGUE.items() for b in walk(dict(spec.schema), topic)] == []


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, -2.5, math.pi])
def test_pose_yaw_becomes_a_unit_quaternion_about_z(yaw: float) -> None:
    """pose_in_frame turns yaw into (0, 0, sin(yaw/2), cos(yaw/2)) and splits t_ns to sec, nsec."""
    msg = pose_in_frame(T0, 1.0, 2.0, 3.0, yaw)
    q = msg["pose"]["orientation"]
    assert (q["x"], q["y"], q["z"], q["w"]) == yaw_to_quaternion(yaw)
    assert math.isclose(q["z"] ** 2 + q["w"] ** 2, 1.0)
    assert math.isclose(2.0 * math.atan2(q["z"], q["w"]), yaw, abs_tol=1e-12)
    assert msg["timestamp"] == {"sec": T0 // 10**9, "nsec": T0 % 10**9}
    validate(msg, CATALOGUE["/pose"].schema)


# --- file-level properties -----------------------------------------------------------------------

def test_header_and_metadata_records(tmp_path: Path) -> None:
    """The header names swarmd, and the "swarmd" and "config" metadata hold the given keys."""
    path = tmp_path / "run.mcap"
    config = 'drone_id = "d1"\n[tick]\nrate_hz = 50\n'
    with Recorder(path, metadata={"drone_id": "d1", "mission": "m1", "config": config},
                  clock_ns=lambda: T0) as rec:
        rec.add_metadata("config", {"path": "etc/d1.toml", "text": config})
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert (header.profile, header.library) == ("", LIBRARY) == ("", f"swarmd {__version__}")
    assert metadata == {
        "swarmd": {"drone_id": "d1", "mission": "m1", "config": config,
                   "software_version": __version__, "started_ns": str(T0)},
        "config": {"path": "etc/d1.toml", "text": config},
    }
    assert read_messages(path).metadata == {}  # filled while iterating
    stream = read_messages(path)
    assert list(stream) == []
    assert stream.metadata == metadata
    assert not stream.truncated


def test_metadata_values_must_be_strings(tmp_path: Path) -> None:
    """A non-str metadata value is refused before the file is created."""
    with pytest.raises(TypeError, match="rate_hz"):
        Recorder(tmp_path / "run.mcap", metadata={"rate_hz": 50})  # type: ignore[dict-item]
    assert not (tmp_path / "run.mcap").exists()


def test_an_existing_file_is_not_overwritten(tmp_path: Path) -> None:
    """Opening a recorder on an existing path fails and leaves the old recording intact."""
    path = tmp_path / "run.mcap"
    path.write_bytes(b"previous run")
    with pytest.raises(FileExistsError):
        _open(path)
    assert path.read_bytes() == b"previous run"


def test_non_finite_floats_come_back_as_null_in_valid_json(tmp_path: Path) -> None:
    """NaN and ±inf, by any path (method, dict, nested, pose), are written as JSON null."""
    path = tmp_path / "run.mcap"
    nan, inf = math.nan, math.inf
    with _open(path) as rec:
        rec.tick(T0, *({**SAMPLES["/tick"], "gamma": nan, "e_p": inf, "ez": -inf}).values())
        rec.record("/mode", T0, {**SAMPLES["/mode"], "gamma": nan})
        rec.record("/control", T0, {**SAMPLES["/control"],
                                    "request": {"service": "x", "cmd": "stop", "at": inf}})
        rec.record("/mavlink", T0, {**SAMPLES["/mavlink"], "fields": {"v": [1.0, nan]}})
        rec.pose(T0, nan, 0.0, 1.0, 0.0)
        rec.gamma_rx(T0, *({**SAMPLES["/gamma/rx"], "age_s": -inf}).values())
    got = {topic: payload for topic, _, payload, *_ in _read_all(path)}  # strict JSON parse
    assert got["/tick"] == {**SAMPLES["/tick"], "gamma": None, "e_p": None, "ez": None}
    assert got["/mode"]["gamma"] is None
    assert got["/control"]["request"]["at"] is None
    assert got["/mavlink"]["fields"] == {"v": [1.0, None]}
    assert got["/pose"]["pose"]["position"] == {"x": None, "y": 0.0, "z": 1.0}
    assert got["/gamma/rx"]["age_s"] is None


_finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                           st.integers(-(2**53), 2**53))


@settings(max_examples=300, deadline=None)
@given(st.tuples(*[_finite_or_not] * 11), st.booleans(), st.integers(0, 2**31),
       st.text(max_size=8))
def test_the_fast_encoder_agrees_with_json(floats: tuple[float, ...], late: bool, seq: int,
                                           text: str) -> None:
    """The schema-built format strings give the same JSON as json (non-finite as null)."""
    tick = _FlatEncoder(CATALOGUE["/tick"].schema)
    values = (seq, *floats, late, seq % 7, 2, seq % 11)
    expected = dict(zip(CATALOGUE["/tick"].schema["properties"], values, strict=True))
    expected = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in expected.items()}
    assert _strict_loads(tick(0, values).encode()) == expected
    rx = _FlatEncoder(CATALOGUE["/gamma/rx"].schema)
    values_rx = (text, seq, seq, floats[0], floats[1], floats[2], 2, floats[3], floats[4], late,
                 text)
    got = _strict_loads(rx(0, values_rx).encode())
    assert got["sender"] == got["reason"] == text
    assert got["accepted"] is late
    assert got["gamma_dot"] == (floats[2] if math.isfinite(floats[2]) else None)


# --- crash safety and truncated files ------------------------------------------------------------

def _several_chunks(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    """Record 3 s of ticks and poses, flushing once a (fake) second; return what was recorded."""
    mono = FakeMonotonic()
    expected = []
    with _open(path, monotonic=mono) as rec:
        for i in range(150):
            mono.now += 0.02
            t = T0 + i * 20_000_000
            tick = {**SAMPLES["/tick"], "seq": i, "mono": mono.now}
            rec.tick(t, *tick.values())
            rec.record("/mode", t, SAMPLES["/mode"])
            expected += [("/tick", t, tick), ("/mode", t, SAMPLES["/mode"])]
            if i % 5 == 4:
                rec.drain()
        assert rec.stats()["flushes"] >= 3
    return expected


def test_a_complete_file_reads_back_whole_and_not_truncated(tmp_path: Path) -> None:
    """read_messages gives every message of a closed file in order, with truncated False."""
    path = tmp_path / "run.mcap"
    expected = _several_chunks(path)
    stream = read_messages(path)
    assert list(stream) == expected
    assert (stream.truncated, stream.error, stream.undecodable) == (False, "", 0)


def test_a_file_cut_anywhere_reads_back_as_a_prefix_marked_truncated(tmp_path: Path) -> None:
    """Cutting a file at any byte yields a prefix of its messages, truncated set, no exception."""
    path = tmp_path / "run.mcap"
    expected = _several_chunks(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    for size in [*range(0, 64), *range(64, len(data), 37), len(data) - 1]:
        cut.write_bytes(data[:size])
        stream = read_messages(cut)
        got = list(stream)
        assert got == expected[:len(got)], size
        assert stream.truncated and stream.error, size
        counts.append(len(got))
    assert counts == sorted(counts)  # a longer prefix never reads back less
    assert counts[0] == 0 and max(counts) == len(expected)  # a cut summary loses no message
    assert len(set(counts)) >= 4  # and each chunk adds its messages


def test_a_file_that_is_not_mcap_is_refused(tmp_path: Path) -> None:
    """read_messages raises on a file that does not start with the MCAP magic."""
    path = tmp_path / "x.mcap"
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(Exception, match="invalid magic"):
        list(read_messages(path))


def test_data_reaches_the_file_once_a_flush_interval_has_passed(tmp_path: Path) -> None:
    """Drained messages are in the file, readable while recording, once flush_interval_s passed."""
    path = tmp_path / "run.mcap"
    mono = FakeMonotonic()
    rec = _open(path, monotonic=mono, flush_interval_s=1.0)
    try:
        rec.record("/mode", T0, SAMPLES["/mode"])
        mono.now += 0.5
        rec.drain()
        stream = read_messages(path)
        assert list(stream) == [] and stream.truncated
        mono.now += 0.45  # 0.95 s: the flush comes one drain period (0.1 s) early
        rec.drain()
        stream = read_messages(path)
        assert list(stream) == [("/mode", T0, SAMPLES["/mode"])]
        assert stream.truncated and stream.metadata["swarmd"]["drone_id"] == "d1"
    finally:
        rec.close()


_CHILD = textwrap.dedent("""
    import asyncio, sys, time
    from swarmd.recorder import Recorder

    async def main(path):
        rec = Recorder(path, metadata={"drone_id": "crash"}, flush_interval_s=1.0)
        stop = asyncio.Event()
        drainer = asyncio.create_task(rec.run(stop))
        print("ready", flush=True)
        start, i = time.monotonic(), 0
        while True:
            t = time.time_ns()
            rec.tick(t, i, time.monotonic(), 0.02 * i, 1.0, 0.0, 1.0, 0.0, 0.1, 0.0, 0.0, 0.0,
                     0.0, False, 0, 2, 3)
            rec.pose(t, 1.0, 2.0, 3.0, 0.1)
            i += 1
            await asyncio.sleep(max(0.0, start + i / 50 - time.monotonic()))

    asyncio.run(main(sys.argv[1]))
""")


@pytest.mark.timeout(60)
def test_sigkill_loses_at_most_the_last_second(tmp_path: Path) -> None:
    """A recorder SIGKILLed after 2.5 s at 50 Hz leaves a readable file missing < ~1 s."""
    path = tmp_path / "crash.mcap"
    with subprocess.Popen([sys.executable, "-c", _CHILD, str(path)],
                          stdout=subprocess.PIPE, text=True) as child:
        try:
            assert child.stdout is not None
            ready, _, _ = select.select([child.stdout], [], [], 30.0)
            assert ready and child.stdout.readline().strip() == "ready"
            time.sleep(2.5)  # the subject of the test is how much of this survives
            killed_ns = time.time_ns()
            os.kill(child.pid, signal.SIGKILL)
            assert child.wait(timeout=10) == -signal.SIGKILL
        finally:
            if child.poll() is None:
                child.kill()
    stream = read_messages(path)
    ticks = [(t, p) for topic, t, p in stream if topic == "/tick"]
    assert stream.truncated
    assert stream.metadata["swarmd"]["drone_id"] == "crash"
    assert [p["seq"] for _, p in ticks] == list(range(len(ticks)))  # nothing lost before the end
    lost_s = (killed_ns - ticks[-1][0]) / 1e9
    assert 0.0 < lost_s <= 1.0 + 0.25, lost_s  # 0.25 s of slack for a busy shared CPU
    assert len(ticks) >= 50


# --- lifecycle, counters, errors ------------------------------------------------------------------

def test_close_is_idempotent_and_later_records_are_counted(tmp_path: Path) -> None:
    """After close (also by the context manager) records are dropped and counted, not written."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        rec.record("/mode", T0, SAMPLES["/mode"])
    assert rec.closed
    rec.close()
    rec.record("/mode", T0, SAMPLES["/mode"])
    rec.tick(T0, *SAMPLES["/tick"].values())
    rec.gamma_rx(T0, *SAMPLES["/gamma/rx"].values())
    assert rec.drain() == 0
    rec.close()
    stats = rec.stats()
    assert stats["dropped_closed"] == 3 and stats["messages"]["/mode"] == 1
    assert [topic for topic, *_ in _read_all(path)] == ["/mode"]


def test_stats_count_messages_bytes_and_drains(tmp_path: Path) -> None:
    """stats() counts messages per channel, payload and file bytes, drains and their time."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        for i in range(3):
            rec.tick(T0 + i, *SAMPLES["/tick"].values())
        rec.record("/status", T0, SAMPLES["/status"])
        assert rec.stats()["pending"] == 4
        assert rec.drain() == 4
        stats = rec.stats()
    assert stats["messages"]["/tick"] == 3 and stats["messages"]["/status"] == 1
    assert stats["messages"]["/pose"] == 0 and stats["pending"] == 0
    assert stats["payload_bytes"] == sum(len(json.dumps(p, separators=(",", ":")))
                                         for p in [SAMPLES["/tick"]] * 3 + [SAMPLES["/status"]])
    assert 0 < stats["file_bytes"] < path.stat().st_size  # the chunk is not flushed yet
    assert stats["drains"] == 1 and 0.0 < stats["drain_s_max"] <= stats["drain_s_total"]
    assert rec.stats()["file_bytes"] == path.stat().st_size


def test_message_sequence_numbers_count_per_channel(tmp_path: Path) -> None:
    """The MCAP sequence field numbers each channel's messages 1, 2, 3, ..."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        for _ in range(3):
            rec.record("/mode", T0, SAMPLES["/mode"])
            rec.pose(T0, 0.0, 0.0, 0.0, 0.0)
    with open(path, "rb") as f:
        seqs = [(c.topic, m.sequence)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert seqs == [("/mode", 1), ("/pose", 1), ("/mode", 2), ("/pose", 2), ("/mode", 3),
                    ("/pose", 3)]


def test_an_unknown_channel_is_an_error(tmp_path: Path) -> None:
    """record() on a topic outside the catalogue raises UnknownChannelError naming the known."""
    with _open(tmp_path / "run.mcap") as rec, pytest.raises(UnknownChannelError, match="/tick"):
        rec.record("/nope", T0, {})


def test_a_payload_that_cannot_be_encoded_is_counted_and_skipped(tmp_path: Path) -> None:
    """An unencodable payload is counted in encode_errors; the messages around it are written."""
    path = tmp_path / "run.mcap"
    with _open(path) as rec:
        rec.record("/mode", T0, SAMPLES["/mode"])
        rec.record("/mavlink", T0, {**SAMPLES["/mavlink"], "fields": {"obj": object()}})
        rec.record("/mode", T0 + 1, SAMPLES["/mode"])
    assert rec.stats()["encode_errors"] == {"/mavlink": 1}
    assert "object is not JSON serialisable" in rec.last_error
    assert [(topic, t) for topic, t, *_ in _read_all(path)] == [("/mode", T0), ("/mode", T0 + 1)]


def test_the_pending_queue_is_bounded(tmp_path: Path) -> None:
    """Beyond max_pending undrained entries, records are dropped and counted."""
    path = tmp_path / "run.mcap"
    with _open(path, max_pending=5) as rec:
        for i in range(8):
            rec.pose(T0 + i, 0.0, 0.0, 0.0, 0.0)
        assert rec.stats()["dropped_full"] == 3
        rec.drain()
        rec.pose(T0 + 9, 0.0, 0.0, 0.0, 0.0)
    assert [t - T0 for topic, t, *_ in _read_all(path)] == [0, 1, 2, 3, 4, 9]


async def test_run_drains_periodically_and_closes_when_stopped(tmp_path: Path) -> None:
    """run() writes pending messages every interval and finishes the file once stop is set."""
    path = tmp_path / "run.mcap"
    rec = _open(path)
    stop = asyncio.Event()
    task = asyncio.create_task(rec.run(stop, interval_s=0.01))
    rec.record("/mode", T0, SAMPLES["/mode"])
    async with asyncio.timeout(5):
        while rec.stats()["messages"]["/mode"] == 0:  # noqa: ASYNC110 -- no event to wait on
            await asyncio.sleep(0.005)
    rec.record("/mode", T0 + 1, SAMPLES["/mode"])
    stop.set()
    async with asyncio.timeout(5):
        await task
    assert rec.closed
    stream = read_messages(path)
    assert [t for _, t, _ in stream] == [T0, T0 + 1] and not stream.truncated


async def test_cancelling_run_still_finishes_the_file(tmp_path: Path) -> None:
    """A cancelled run() task (the TaskGroup shutting down) closes the file with its summary."""
    path = tmp_path / "run.mcap"
    rec = _open(path)
    task = asyncio.create_task(rec.run(asyncio.Event()))
    rec.record("/mode", T0, SAMPLES["/mode"])
    await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    stream = read_messages(path)
    assert [topic for topic, _, _ in stream] == ["/mode"] and not stream.truncated


# --- structlog -----------------------------------------------------------------------------------

def test_the_structlog_processor_forwards_events_to_log(tmp_path: Path) -> None:
    """Each event reaches /log as a foxglove.Log with level, name and fields; the dict is kept."""
    path = tmp_path / "run.mcap"
    with Recorder(path, metadata={}, clock_ns=lambda: T0) as rec:
        processor = structlog_to_recorder(rec)
        event = {"event": "peer_stale", "level": "warning", "peer": "d7", "age_s": 0.8}
        before = dict(event)
        assert processor(None, "warning", event) is event
        assert event == before
        log = structlog.wrap_logger(structlog.ReturnLogger(), processors=[
            structlog.processors.add_log_level,
            structlog.processors.CallsiteParameterAdder(
                [structlog.processors.CallsiteParameter.PATHNAME,
                 structlog.processors.CallsiteParameter.LINENO]),
            processor,
            structlog.processors.KeyValueRenderer(key_order=["event"]),
        ])
        rendered = log.info("started")
        line = inspect.currentframe().f_lineno - 1  # type: ignore[union-attr]
        log.error("odd_value", value=math.nan, thing=object)
        log.debug("quiet", n=1)
    assert rendered.startswith("event='started'")
    stream = read_messages(path)
    logs = [p for topic, _, p in stream if topic == "/log"]
    for payload in logs:
        validate(payload, stream.schemas["/log"])
    assert [(p["level"], parse_log_message(p["message"])[0]) for p in logs] == [
        (3, "peer_stale"), (2, "started"), (4, "odd_value"), (1, "quiet")]
    assert logs[0]["message"] == 'peer_stale {"peer":"d7","age_s":0.8}'
    assert parse_log_message(logs[0]["message"]) == ("peer_stale", {"peer": "d7", "age_s": 0.8})
    assert logs[1]["message"] == "started"
    assert (logs[1]["file"], logs[1]["line"]) == (__file__, line)
    assert parse_log_message(logs[2]["message"])[1] == {"value": None,
                                                         "thing": "<class 'object'>"}
    assert logs[0]["timestamp"] == {"sec": T0 // 10**9, "nsec": T0 % 10**9}
    assert {p["name"] for p in logs} == {"swarmd"}
