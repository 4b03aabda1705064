"""Gamma one-way latency and daemon CPU per tick over zenoh:// and udp://, side by side.

    python bench/bench_zenoh.py [--seconds 10] [--repeats 3] [--rate 50]

Each run starts two real `swarmd run` processes (sim:// vehicles, consensus, recording on) on
loopback, over udp:// and then over zenoh:// (peers on loopback TCP, as `swarmd demo
--transport zenoh`), alternating, ``--repeats`` times. Figures:

* one-way latency: from the sender's tick (``sent_at``, its wall clock) to the receiver's
  decoding (its wall clock; same machine, same clock), read from the receivers' /gamma/rx
  MCAP channel: median and 99th percentile over every frame of the measured window. It
  includes the sender's gamma output task, the transport both ways and the receiver's intake.
* CPU per tick: each daemon's user + system CPU time (/proc/PID/stat) over the window divided
  by the ticks it ran; everything included (tick, sim vehicle, recorder, transport threads).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from swarmd.control import request
from swarmd.core.generators import thesis_preset
from swarmd.core.mission import mission_to_toml
from swarmd.recorder import read_messages
from swarmd.sim.launcher import free_udp_ports
from swarmd.transports.zenoh_config import loopback_urls

WARMUP_S = 2.0


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def urls(kind: str) -> list[str]:
    if kind == "zenoh":
        return loopback_urls(2)
    a, b = free_udp_ports(2)
    return [f"udp://127.0.0.1:{a}?peer=127.0.0.1:{b}", f"udp://127.0.0.1:{b}?peer=127.0.0.1:{a}"]


def prepare(folder: Path, kind: str, rate: float) -> list[tuple[Path, Path, Path]]:
    """The mission and both daemons' configs; (config, socket, MCAP) of each."""
    folder.mkdir()
    (folder / "mission.toml").write_text(mission_to_toml(thesis_preset(drones=2)))
    out = []
    for did, url in zip(("drone1", "drone2"), urls(kind), strict=True):
        sock = folder / f"{did}.sock"
        cfg = folder / f"{did}.toml"
        cfg.write_text(f"""
[drone]
id = "{did}"
mission = "mission.toml"
mission_id = "bench"
[transport]
url = "{url}"
[vehicle]
url = "sim://?rate=50"
[tick]
rate_hz = {rate!r}
[recording]
path = "{did}.mcap"
[control]
socket = "{sock}"
""")
        out.append((cfg, sock, folder / f"{did}.mcap"))
    return out


async def run(folder: Path, kind: str, seconds: float, rate: float) -> dict[str, Any]:
    """One run of two daemons over ``kind``: latencies (s) and CPU per tick (s) of both."""
    files = prepare(folder, kind, rate)
    socks = [sock for _, sock, _ in files]
    mcaps = [mcap for _, _, mcap in files]
    procs = [subprocess.Popen(  # noqa: ASYNC220 - returns at once
        [sys.executable, "-m", "swarmd.cli", "run", "--config", str(cfg)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
        for cfg, _, _ in files]
    try:
        for sock in socks:
            for _ in range(400):
                try:
                    st = await request(sock, {"op": "status"}, timeout=0.5)
                    if st.get("pose_age_s") is not None:
                        break
                except Exception:
                    pass
                await asyncio.sleep(0.05)
        at = time.time() + 0.5
        for sock in socks:
            await request(sock, {"op": "start", "service": "consensus", "at": at})
        await asyncio.sleep(0.5 + WARMUP_S)
        t0 = time.time()
        before = [(cpu_seconds(p.pid), (await request(s, {"op": "status"}))["ticks"]["count"])
                  for p, s in zip(procs, socks, strict=True)]
        await asyncio.sleep(seconds)
        after = [(cpu_seconds(p.pid), (await request(s, {"op": "status"}))["ticks"]["count"])
                 for p, s in zip(procs, socks, strict=True)]
        t1 = time.time()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(15)
    cpu = [(c1 - c0) / max(1, k1 - k0) for (c0, k0), (c1, k1) in zip(before, after, strict=True)]
    lat: list[float] = []
    for path in mcaps:
        for topic, _, payload in read_messages(path):
            if topic != "/gamma/rx":
                continue
            msg = payload if isinstance(payload, dict) else json.loads(payload)
            if t0 <= msg["sent_at"] <= t1 and msg.get("accepted", True):
                lat.append(msg["age_s"])
    return {"latency": lat, "cpu": cpu}


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=50.0)
    args = ap.parse_args()
    kinds = ("udp", "zenoh")
    lat: dict[str, list[float]] = {k: [] for k in kinds}
    cpu: dict[str, list[float]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory(prefix="swz") as d:
        for r in range(args.repeats):
            for kind in kinds:
                res = asyncio.run(run(Path(d) / f"{kind}-{r}", kind, args.seconds, args.rate))
                lat[kind] += res["latency"]
                cpu[kind] += res["cpu"]
    print(f"two daemons on loopback, consensus at {args.rate:g} Hz, sim vehicles, recording on; "
          f"{args.repeats} x {args.seconds:g} s per transport, alternating")
    print(f"{'':24}{'udp://':>12}{'zenoh://':>12}{'zenoh/udp':>11}")
    rows = [
        ("latency median (us)", [statistics.median(lat[k]) * 1e6 for k in kinds]),
        ("latency p99 (us)", [pct(lat[k], 0.99) * 1e6 for k in kinds]),
        ("CPU per tick (us)", [statistics.median(cpu[k]) * 1e6 for k in kinds]),
    ]
    for name, (u, z) in rows:
        print(f"{name:24}{u:12.1f}{z:12.1f}{z / u:10.2f}x")
    print(f"{'frames measured':24}{len(lat['udp']):12d}{len(lat['zenoh']):12d}")


if __name__ == "__main__":
    main()
