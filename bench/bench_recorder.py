"""CPU cost of recording one tick's worth of messages, drain, encoding and writing amortised.

One tick at 50 Hz with 10 neighbours: 1 /tick, 1 /pose, 1 /setpoint + 1 /setpoint/detail,
1 /gamma/tx and 10 /gamma/rx (15 messages). The recorder drains every 5 ticks (0.1 s) and
flushes once a simulated second (a fake monotonic clock advances 20 ms per tick), into a real
file. Prints medians over several runs, in microseconds of process CPU time per tick:

    python bench/bench_recorder.py [--ticks 2500] [--runs 7]

Also compares the JSON encoders on one /tick message, the chunk compressions, and, at the level
of the mcap Writer, chunked-with-flush-per-second against unchunked-with-flush-per-drain.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from mcap.writer import CompressionType, Writer

from swarmd.recorder import Recorder, _FlatEncoder, encode_json
from swarmd.schemas import CATALOGUE, pose_in_frame

NEIGHBOURS = 10
RATE_HZ = 50.0
DRAIN_EVERY = 5  # ticks: 0.1 s


class FakeMonotonic:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _one_tick_fast(rec: Recorder, i: int, t_ns: int, mono: float) -> None:
    g = 0.02 * i
    rec.tick(t_ns, i, mono, g, 1.0, 0.001, 0.98, 0.012, 0.05, 0.03, -0.02, 0.01, 0.0003,
             False, 0, 2, NEIGHBOURS)
    rec.pose(t_ns, 1.0 + g, 2.0, 3.0, 0.1)
    rec.setpoint(t_ns, 1.1 + g, 2.0, 3.0, 0.1, 0.5, 0.0, 0.0, 0.0, False, "")
    rec.gamma_tx(t_ns, "d00", "m1", 1_700_000_000_000_000_000, i, t_ns * 1e-9, g, 1.0, 2)
    for k in range(NEIGHBOURS):
        rec.gamma_rx(t_ns, _PEERS[k], 1_700_000_000_000_000_000, i, t_ns * 1e-9 - 0.004,
                     g - 0.001, 1.0, 2, mono, 0.004, True, "")


def _one_tick_generic(rec: Recorder, i: int, t_ns: int, mono: float) -> None:
    g = 0.02 * i
    rec.record("/tick", t_ns, {
        "seq": i, "mono": mono, "gamma": g, "gamma_dot": 1.0, "gamma_ddot": 0.001,
        "alpha": 0.98, "neighbour_term": 0.012, "e_p": 0.05, "ex": 0.03, "ey": -0.02,
        "ez": 0.01, "lateness_s": 0.0003, "late": False, "skipped": 0, "mode": 2,
        "neighbours": NEIGHBOURS})
    rec.record("/pose", t_ns, pose_in_frame(t_ns, 1.0 + g, 2.0, 3.0, 0.1))
    rec.record("/setpoint", t_ns, pose_in_frame(t_ns, 1.1 + g, 2.0, 3.0, 0.1))
    rec.record("/setpoint/detail", t_ns, {
        "x": 1.1 + g, "y": 2.0, "z": 3.0, "yaw": 0.1, "vx": 0.5, "vy": 0.0, "vz": 0.0,
        "yaw_rate": 0.0, "bounded": False, "reason": ""})
    rec.record("/gamma/tx", t_ns, {
        "sender": "d00", "mission": "m1", "epoch": 1_700_000_000_000_000_000, "seq": i,
        "sent_at": t_ns * 1e-9, "gamma": g, "gamma_dot": 1.0, "mode": 2})
    for k in range(NEIGHBOURS):
        rec.record("/gamma/rx", t_ns, {
            "sender": _PEERS[k], "epoch": 1_700_000_000_000_000_000, "seq": i,
            "sent_at": t_ns * 1e-9 - 0.004, "gamma": g - 0.001, "gamma_dot": 1.0, "mode": 2,
            "recv_mono": mono, "age_s": 0.004, "accepted": True, "reason": ""})


_PEERS = [f"d{k + 1:02d}" for k in range(NEIGHBOURS)]


def run_once(directory: Path, ticks: int, tick_fn: Callable[[Recorder, int, int, float], None],
             compression: Literal["zstd", "lz4", "none"]) -> dict[str, float]:
    """Per-tick CPU µs: total, and the hot path (record calls) / drain split."""
    path = directory / f"bench-{time.monotonic_ns()}.mcap"
    mono = FakeMonotonic()
    rec = Recorder(path, metadata={"drone_id": "d00"}, monotonic=mono, compression=compression)
    t0_ns = time.time_ns()
    hot = 0.0
    cold = 0.0
    cpu = time.process_time
    start = cpu()
    for i in range(ticks):
        mono.now = i / RATE_HZ
        a = cpu()
        tick_fn(rec, i, t0_ns + i * 20_000_000, mono.now)
        b = cpu()
        hot += b - a
        if i % DRAIN_EVERY == DRAIN_EVERY - 1:
            rec.drain()
            cold += cpu() - b
    total = cpu() - start
    rec.close()
    size = path.stat().st_size
    path.unlink()
    seconds = ticks / RATE_HZ
    return {"total_us": total / ticks * 1e6, "hot_us": hot / ticks * 1e6,
            "drain_us": cold / ticks * 1e6, "kib_per_s": size / seconds / 1024}


def bench_recorder(ticks: int, runs: int) -> None:
    print(f"recorder, {ticks} ticks at {RATE_HZ:.0f} Hz with {NEIGHBOURS} neighbours, "
          f"15 messages a tick, median of {runs} runs (CPU µs per tick):")
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        cases: list[tuple[str, Callable[[Recorder, int, int, float], None],
                          Literal["zstd", "lz4", "none"]]] = [
            ("per-channel methods, zstd", _one_tick_fast, "zstd"),
            ("per-channel methods, lz4 ", _one_tick_fast, "lz4"),
            ("per-channel methods, none", _one_tick_fast, "none"),
            ("record(dict),        zstd", _one_tick_generic, "zstd"),
        ]
        for name, fn, compression in cases:
            results = [run_once(directory, ticks, fn, compression) for _ in range(runs)]
            med = {k: statistics.median(r[k] for r in results) for k in results[0]}
            print(f"  {name}: total {med['total_us']:6.1f}  (hot path {med['hot_us']:5.1f}, "
                  f"drain+encode+write+flush {med['drain_us']:5.1f})  "
                  f"file {med['kib_per_s']:6.1f} KiB/s")


def _time_per_call(fn: Callable[[], Any], n: int = 20_000, runs: int = 5) -> float:
    samples = []
    for _ in range(runs):
        start = time.process_time()
        for _ in range(n):
            fn()
        samples.append((time.process_time() - start) / n * 1e6)
    return statistics.median(samples)


def bench_encoders() -> None:
    print("JSON encoding of one /tick message (µs, median):")
    values = (12345, 2345.678901, 12.3456789, 0.987654, 0.00123, 0.98, 0.0123, 0.051,
              0.03, -0.02, 0.01, 0.00031, False, 0, 2, 10)
    names = tuple(CATALOGUE["/tick"].schema["properties"])
    as_dict = dict(zip(names, values, strict=True))
    flat = _FlatEncoder(CATALOGUE["/tick"].schema)
    handwritten = ('{"seq":%d,"mono":%r,"gamma":%r,"gamma_dot":%r,"gamma_ddot":%r,"alpha":%r,'
                   '"neighbour_term":%r,"e_p":%r,"ex":%r,"ey":%r,"ez":%r,"lateness_s":%r,'
                   '"late":%s,"skipped":%d,"mode":%d,"neighbours":%d}')

    def by_hand() -> str:
        v = values
        if math.prod(v[1:12], start=0.0) == 0.0:
            return handwritten % (*v[:12], "true" if v[12] else "false", *v[13:])
        return encode_json(as_dict)

    dumps_default = json.dumps
    cases: list[tuple[str, Callable[[], Any]]] = [
        ("json.dumps(dict), default separators", lambda: dumps_default(as_dict)),
        ("encode_json(dict) (compact, allow_nan=False)", lambda: encode_json(as_dict)),
        ("schema-built format string (_FlatEncoder)", lambda: flat(0, values)),
        ("hand-written format string", by_hand),
    ]
    for name, fn in cases:
        print(f"  {name:46s} {_time_per_call(fn):5.2f}")
    assert json.loads(flat(0, values)) == json.loads(by_hand()) == as_dict


def bench_writer_modes(seconds: int = 60) -> None:
    """mcap Writer only: chunked + flush per second vs unchunked + file flush per drain."""
    print(f"mcap Writer alone, {seconds} s of 750 messages/s (µs per message, bytes per s):")
    data = encode_json({"sender": "d01", "epoch": 1_700_000_000_000_000_000, "seq": 123456,
                        "sent_at": 1_700_000_000.123456, "gamma": 12.3456789,
                        "gamma_dot": 0.987654, "mode": 2, "recv_mono": 2345.678901,
                        "age_s": 0.0041234, "accepted": True, "reason": ""}).encode()
    per_s = int(RATE_HZ) * 15
    with tempfile.TemporaryDirectory() as tmp:
        for name, kwargs, flush_every in [
            ("chunked zstd, flush every 1 s   ", {}, per_s),
            ("chunked none, flush every 1 s   ", {"compression": CompressionType.NONE}, per_s),
            ("unchunked,    flush every 0.1 s ", {"use_chunking": False}, per_s // 10),
        ]:
            path = Path(tmp) / "w.mcap"
            samples = []
            for _ in range(3):
                with open(path, "wb") as f:
                    w = Writer(f, **kwargs)  # type: ignore[arg-type]
                    w.start()
                    sid = w.register_schema("s", "jsonschema", b"{}")
                    cid = w.register_channel("/c", "json", sid)
                    start = time.process_time()
                    n = seconds * per_s
                    for i in range(n):
                        w.add_message(cid, i, data, i)
                        if i % flush_every == flush_every - 1:
                            w.flush()  # type: ignore[no-untyped-call]  # unannotated
                    samples.append((time.process_time() - start) / n * 1e6)
                    w.finish()  # type: ignore[no-untyped-call]  # unannotated
            size = path.stat().st_size
            print(f"  {name} {statistics.median(samples):5.2f} µs/msg  "
                  f"{size / seconds / 1024:7.1f} KiB/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2500)
    parser.add_argument("--runs", type=int, default=7)
    args = parser.parse_args()
    bench_encoders()
    bench_writer_modes()
    bench_recorder(args.ticks, args.runs)


if __name__ == "__main__":
    main()
