"""One gamma hop, ros:// against udp://: the time from send() to the frame coming out of the
receiving transport's iterator, at 50 Hz (a swarm's publishing rate), side by side.

    python bench/bench_ros.py [--samples 500] [--rate 50]

Both ends live in this process, on one event loop. For ros:// the hop is rospy's publisher
thread, a TCPROS connection over loopback (tcp_nodelay), rospy's receive thread, and the hand-over
to the loop; a loopback rosmaster is started for it. Needs Debian's python3-rospy (see README).
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import struct
import sys
import time

from swarmd.transports.base import Transport, TransportContext, open_transport


async def hop_latencies(a: Transport, b: Transport, samples: int, rate: float) -> list[float]:
    out: list[float] = []
    it = aiter(b)
    for i in range(samples + 10):
        t0 = time.perf_counter()
        a.send(struct.pack("<Id", i, t0) + b"x" * 80)  # about a gamma frame's size
        frame = await asyncio.wait_for(anext(it), 5.0)
        dt = time.perf_counter() - struct.unpack_from("<Id", frame)[1]
        if i >= 10:  # the first few warm up connections and caches
            out.append(dt)
        await asyncio.sleep(max(0.0, 1.0 / rate - (time.perf_counter() - t0)))
    return out


def report(name: str, lat: list[float]) -> None:
    us = sorted(x * 1e6 for x in lat)
    q = statistics.quantiles(us, n=100)
    print(f"{name:7s} n={len(us)}  median {statistics.median(us):7.0f} us  p90 {q[89]:7.0f} us"
          f"  p99 {q[98]:7.0f} us  max {us[-1]:7.0f} us")


async def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=500)
    ap.add_argument("--rate", type=float, default=50.0)
    args = ap.parse_args()
    try:
        from swarmd.transports.ros_node import session_master
        master = session_master()
    except Exception as exc:
        print(f"bench_ros: ROS 1 is not available ({exc}); skipped")
        return 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s1, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s2:
        s1.bind(("127.0.0.1", 0))
        s2.bind(("127.0.0.1", 0))
        p1, p2 = s1.getsockname()[1], s2.getsockname()[1]
    urls = {
        "udp": (f"udp://127.0.0.1:{p1}?peer=127.0.0.1:{p2}", f"udp://127.0.0.1:{p2}"),
        "ros": (f"ros://127.0.0.1:{master.port}/bench/gamma?services=0",) * 2,
    }
    print(f"one hop at {args.rate:g} Hz, {args.samples} samples, python {sys.version.split()[0]}")
    for name, (ua, ub) in urls.items():
        a = open_transport(ua, TransportContext("bench_a", "bench"))
        b = open_transport(ub, TransportContext("bench_b", "bench"))
        async with a, b:
            if name == "ros":  # wait for the TCPROS connection
                deadline = time.monotonic() + 10
                while b.stats.received == 0 and time.monotonic() < deadline:
                    a.send(b"probe")
                    await asyncio.sleep(0.05)
                async with asyncio.timeout(5):
                    while len(b._queue):  # type: ignore[attr-defined]
                        await anext(aiter(b))
            report(name, await hop_latencies(a, b, args.samples, args.rate))
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
