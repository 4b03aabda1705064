"""How long `swarmd log summary` takes on 10 drones x 1 hour at 50 Hz, and its peak memory.

    python bench/bench_log.py [--drones 10] [--hours 1] [--rate 50] [--cache DIR] [--regen]

The synthetic log is written once with swarmd.recorder.Recorder (every channel the daemon
writes: /tick, /gamma/tx, /gamma/rx from every other drone, /pose, /setpoint and
/setpoint/detail at the tick rate; /status and /vehicle every second; /neighbours, /mode,
/control, /log and /rejected events) into a cache folder (default ~/.cache/swarmd/bench-log)
and reused; its generation time is reported separately. Each drone's clock is offset by
2 ms per drone index, so the clock alignment has something to find. The summary then runs in a
fresh process: wall time, and peak RSS from resource.getrusage (the process and its workers).
Target: under 60 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

T0_NS = 1_800_000_000 * 10**9


def generate(args: tuple[str, int, int, float, float]) -> tuple[str, float, int]:
    """One drone's file; returns (path, seconds, bytes)."""
    from swarmd.recorder import Recorder

    path, k, n, hours, rate = args
    me = f"drone{k + 1}"
    peers = [f"drone{j + 1}" for j in range(n) if j != k]
    rng = random.Random(k)
    offset_ns = k * 2_000_000  # this drone's clock is ahead by 2 ms per index
    period = 1.0 / rate
    ticks = int(hours * 3600 * rate)
    t_start = time.perf_counter()
    tmp = path + ".part"
    if os.path.exists(tmp):
        os.remove(tmp)
    rec = Recorder(tmp, metadata={"drone_id": me, "mission": "bench",
                                  "config": f"[law]\na = 4.0\nb = 6.0\n[tick]\nrate_hz = {rate}\n"},
                   clock_ns=lambda: T0_NS)
    epoch = 1_700_000_000_000_000_000 + k
    for p in peers:
        rec.record("/neighbours", T0_NS + offset_ns, {"event": "join", "peer": p, "epoch": 1,
                                                      "gamma": 0.0, "age_s": 0.001, "mono": 0.0})
    rec.record("/control", T0_NS + offset_ns, {
        "request": {"service": "consensus", "cmd": "start", "at": T0_NS / 1e9},
        "reply": {"success": True, "exit_code": 0, "reason": "scheduled"}, "source": "socket"})
    rec.record("/mode", T0_NS + offset_ns, {"mode": "consensus", "previous": "idle",
                                            "reason": "start consensus (scheduled)",
                                            "gamma": 0.0})
    ang = 2 * math.pi / 60.0
    for i in range(ticks):
        true_ns = T0_NS + int(i * period * 1e9) + rng.randrange(0, 300_000)
        t_ns = true_ns + offset_ns
        mono = i * period
        g = i * period + 0.01 * math.sin(0.1 * i * period + k)
        x, y = math.cos(ang * g) + 3 * k, math.sin(ang * g)
        lat = rng.expovariate(2000.0)
        rec.tick(t_ns, i, mono, g, 1.0, 0.0, 0.01, 0.0, 0.02, 0.01, 0.01, 0.0, lat,
                 lat > 0.25 * period, 0, 2, len(peers))
        rec.gamma_tx(t_ns, me, "bench", epoch, i, t_ns / 1e9, g, 1.0, 2)
        for j, p in enumerate(peers):
            if rng.random() < 0.005:  # 0.5 % loss
                continue
            age = 0.0005 + rng.expovariate(1500.0)
            sent = (true_ns - int(age * 1e9)) / 1e9 + (0 if j >= k else 1) * 0.0
            pj = int(p[5:]) - 1
            sent += pj * 0.002  # the sender's clock
            rec.gamma_rx(t_ns, p, epoch + pj - k, i, sent, g, 1.0, 2, mono,
                         t_ns / 1e9 - sent, True, "")
        rec.pose(t_ns, x - 0.01, y, 1.5, 0.0, "enu")
        rec.setpoint(t_ns, x, y, 1.5, 0.0, 0.1, 0.1, 0.0, 0.0, False, "", "enu")
        if i % int(rate) == 0:
            rec.record("/status", t_ns, {"sent": i, "received": i * len(peers), "dropped": 0,
                                         "rejected": {}, "late_ticks": 0, "skipped_ticks": 0})
            rec.record("/vehicle", t_ns, {"connected": True, "armed": True, "mode": "OFFBOARD",
                                          "link_alive": True, "pose_age_s": 0.01,
                                          "flavour": "sim"})
        if i % int(600 * rate) == int(300 * rate):  # a link drops out every 10 minutes
            p = peers[(i // int(600 * rate)) % len(peers)]
            rec.record("/neighbours", t_ns, {"event": "expire", "peer": p, "epoch": 1,
                                             "gamma": g, "age_s": 0.5, "mono": mono})
            rec.record("/neighbours", t_ns + 10**9, {"event": "join", "peer": p, "epoch": 1,
                                                     "gamma": g, "age_s": 0.001, "mono": mono})
            rec.record("/rejected", t_ns, {"reason": "bad_mac", "size": 60, "source": "udp"})
            rec.log("warning", {"event": "peer_stale", "peer": p, "age_s": 0.5})
        if i % 5 == 0:
            rec.drain()
    end_ns = T0_NS + int(ticks * period * 1e9) + offset_ns
    rec.record("/mode", end_ns, {"mode": "idle", "previous": "consensus",
                                 "reason": "mission accomplished", "gamma": ticks * period})
    rec.close()
    os.replace(tmp, path)
    return path, time.perf_counter() - t_start, os.path.getsize(path)


MEASURE = """
import resource, sys, time, io, contextlib
from swarmd.cli import main
t = time.perf_counter()
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    rc = main(["log", "summary", "--json", *sys.argv[1:]])
wall = time.perf_counter() - t
me = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(f"{rc} {wall:.3f} {me} {kids}")
sys.stderr.write(buf.getvalue())
"""


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=10)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--rate", type=float, default=50.0)
    ap.add_argument("--cache", default=os.path.expanduser("~/.cache/swarmd/bench-log"))
    ap.add_argument("--regen", action="store_true")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args()
    folder = Path(a.cache) / f"{a.drones}x{a.hours:g}h@{a.rate:g}Hz"
    folder.mkdir(parents=True, exist_ok=True)
    paths = [str(folder / f"drone{k + 1}.mcap") for k in range(a.drones)]
    todo = [(p, k, a.drones, a.hours, a.rate) for k, p in enumerate(paths)
            if a.regen or not os.path.exists(p)]
    if todo:
        t = time.perf_counter()
        with ProcessPoolExecutor(a.jobs) as pool:
            for p, secs, size in pool.map(generate, todo):
                print(f"generated {p}: {size / 2**20:.1f} MiB in {secs:.1f} s", flush=True)
        print(f"generation: {len(todo)} files in {time.perf_counter() - t:.1f} s (wall)")
    else:
        print(f"using the cached log in {folder}")
    total = sum(os.path.getsize(p) for p in paths)
    print(f"log: {a.drones} drones x {a.hours:g} h at {a.rate:g} Hz, {total / 2**20:.0f} MiB")
    r = subprocess.run([sys.executable, "-c", MEASURE, *paths], capture_output=True, text=True,
                       check=False)
    if r.returncode != 0 or not r.stdout.strip():
        print(r.stderr[-3000:])
        return 1
    rc, wall, me, kids = r.stdout.split()
    report = json.loads(r.stderr[r.stderr.index("{"):])
    msgs = sum(f["messages"] for f in report["files"])
    print(f"swarmd log summary: {float(wall):.1f} s for {msgs / 1e6:.1f} M messages "
          f"({float(wall) / msgs * 1e6 * int(os.cpu_count() or 1):.2f} µs a message a core); "
          f"peak RSS {int(me) / 1024:.0f} MiB (main), {int(kids) / 1024:.0f} MiB (largest "
          f"worker); target < 60 s")
    co = report["clock_offsets"]
    print("clock offsets found (expected +2 ms per drone):",
          ", ".join(f"{d} {v * 1e3:+.2f} ms" for d, v in co["offsets_s"].items()))
    print(f"coordination error max {report['coordination_error']['max_s']} s; "
          f"loss {report['links'][0]['loss_rate']}")
    return int(rc)


if __name__ == "__main__":
    raise SystemExit(main())
