"""Daemon CPU per tick, all included, with 10 neighbours at 50 Hz, recording on and off.

    python bench/bench_daemon.py [--seconds 10] [--repeats 3]

Runs a real `swarmd run` process (udp://, sim:// at 50 Hz, tick at 50 Hz, consensus) while this
process sends the gamma frames of 10 neighbours at 50 Hz each to its port. The daemon's CPU time
(user + system, from /proc/PID/stat) over the measured window, divided by the ticks it ran,
is the figure: it includes the tick, intake of 500 frames/s, setpoint and gamma output, the sim
vehicle's physics and (when on) MCAP encoding and writing. Target (issue 3): <= 100 us per tick.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from swarmd.control import request
from swarmd.core.generators import thesis_preset
from swarmd.core.mission import mission_to_toml
from swarmd.wire import Codec, GammaMessage

NEIGHBOURS = 10
RATE = 50.0


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def measure(folder: Path, record: bool, seconds: float,
                  neighbours: int = NEIGHBOURS) -> float:
    ids = [f"drone{k + 1}" for k in range(neighbours + 1)]
    (folder / "mission.toml").write_text(mission_to_toml(thesis_preset(drones=neighbours + 1)))
    port = free_port()
    sock_path = folder / f"d-{int(record)}.sock"
    cfg = folder / f"drone1-{int(record)}.toml"
    cfg.write_text(f"""
[drone]
id = "drone1"
mission = "mission.toml"
mission_id = "bench"
[transport]
url = "udp://127.0.0.1:{port}"
[vehicle]
url = "sim://?rate=50"
[tick]
rate_hz = {RATE}
[recording]
enabled = {'true' if record else 'false'}
path = "bench-{int(record)}.mcap"
[control]
socket = "{sock_path}"
""")
    prof = os.environ.get("BENCH_PROFILE")
    pre = ["-m", "cProfile", "-o", prof] if prof else []
    proc = subprocess.Popen([sys.executable, *pre,  # noqa: ASYNC220 - returns at once
                             "-m", "swarmd.cli", "run", "--config", str(cfg)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(200):
            try:
                await request(sock_path, {"op": "status"}, timeout=0.5)
                break
            except Exception:
                await asyncio.sleep(0.05)
        await request(sock_path, {"op": "start", "service": "consensus"})
        codecs = {i: Codec(i, "bench") for i in ids[1:]}
        epoch = time.time_ns()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t_start = time.monotonic()
        seq = 0
        measured: tuple[float, int] | None = None
        t_measure = t_start + 2.0
        next_send = t_start
        while True:
            now = time.monotonic()
            if measured is None and now >= t_measure:
                st = await request(sock_path, {"op": "status"})
                measured = (cpu_seconds(proc.pid), st["ticks"]["count"])
            if now >= t_measure + seconds:
                break
            seq += 1
            g = now - t_start
            for i, c in codecs.items():
                tx.sendto(c.encode(GammaMessage(i, "bench", epoch, seq, time.time(), g, 1.0, 2)),
                          ("127.0.0.1", port))
            next_send += 1.0 / RATE
            await asyncio.sleep(max(0.0, next_send - time.monotonic()))
        st = await request(sock_path, {"op": "status"})
        cpu1, ticks1 = cpu_seconds(proc.pid), st["ticks"]["count"]
        assert measured is not None
        cpu0, ticks0 = measured
        tx.close()
        return (cpu1 - cpu0) / max(1, ticks1 - ticks0) * 1e6
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--neighbours", type=int, default=NEIGHBOURS)
    args = ap.parse_args()
    results: dict[bool, list[float]] = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="swb") as d:
        for _ in range(args.repeats):
            for rec in (False, True):
                results[rec].append(asyncio.run(measure(Path(d), rec, args.seconds,
                                                        args.neighbours)))
    off = statistics.median(results[False])
    on = statistics.median(results[True])
    print(f"daemon CPU per tick, {args.neighbours} neighbours at {RATE:g} Hz, "
          "sim vehicle at 50 Hz")
    print(f"  recording off: median {off:7.1f} us  (runs: "
          f"{', '.join(f'{v:.0f}' for v in results[False])})")
    print(f"  recording on:  median {on:7.1f} us  (runs: "
          f"{', '.join(f'{v:.0f}' for v in results[True])})")
    print(f"  recording costs {on - off:.1f} us per tick (x{on / off:.2f})")


if __name__ == "__main__":
    main()
