"""Benchmark of the gamma codec and of a UDP loopback round trip; prints figures, asserts nothing.

    python bench/bench_wire.py [--rounds N]

Codec: median time per encode / decode call, with and without HMAC (many calls per sample).
UDP: median round-trip time between two UdpTransports on 127.0.0.1 (A sends a frame, B echoes
it, A receives it), on asyncio's default loop and on uvloop if installed, with their ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import statistics
import sys
import time
import timeit
from collections.abc import Callable, Coroutine
from typing import Any

from swarmd.transports.base import TransportContext
from swarmd.transports.udp import UdpTransport
from swarmd.wire import Codec, GammaMessage

KEY = b"benchmark key, 32 bytes long...."


def median_us(fn: Callable[[], object], number: int = 20_000, repeat: int = 15) -> float:
    """Median over ``repeat`` samples of the mean time of one call, in microseconds."""
    samples = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(samples) / number * 1e6


def bench_codec() -> None:
    msg = GammaMessage(
        "drone-01", "figure8-2024", time.time_ns(), 12345, time.time(), 42.5, 0.99, 2
    )
    print(f"{'codec':<24}{'encode µs':>12}{'decode µs':>12}{'bytes':>8}")
    for label, key in (("plain", None), ("HMAC-SHA256", KEY)):
        tx = Codec("drone-01", "figure8-2024", key=key)
        rx = Codec("drone-02", "figure8-2024", key=key)
        frame = tx.encode(msg)
        assert rx.decode(frame) == msg
        enc = median_us(functools.partial(tx.encode, msg))
        dec = median_us(functools.partial(rx.decode, frame))
        print(f"{label:<24}{enc:>12.2f}{dec:>12.2f}{len(frame):>8}")


async def udp_round_trips(rounds: int) -> list[float]:
    """Round-trip times (s) of ``rounds`` frames between two UDP transports on loopback."""
    ctx = TransportContext("bench", "bench")
    async with UdpTransport.from_url("udp://127.0.0.1:0", ctx) as a, UdpTransport.from_url(
        "udp://127.0.0.1:0", ctx
    ) as b:
        a.add_peer(*b.local_address)
        b.add_peer(*a.local_address)
        frame = Codec("bench", "bench").encode(
            GammaMessage("bench", "bench", 1, 1, 1.0, 1.0, 1.0, 2)
        )

        async def echo() -> None:
            async for f in b:
                b.send(f)

        rx = aiter(a)
        times: list[float] = []
        async with asyncio.TaskGroup() as tg:
            echo_task = tg.create_task(echo())
            for i in range(rounds + 200):  # the first 200 warm up
                t0 = time.perf_counter()
                a.send(frame)
                async with asyncio.timeout(1.0):
                    await anext(rx)
                if i >= 200:
                    times.append(time.perf_counter() - t0)
            echo_task.cancel()
    return times


def run_loop(
    factory: Callable[[], asyncio.AbstractEventLoop], coro: Coroutine[Any, Any, list[float]]
) -> list[float]:
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(coro)


def bench_udp(rounds: int) -> None:
    loops: list[tuple[str, Callable[[], asyncio.AbstractEventLoop]]] = [
        ("asyncio", asyncio.new_event_loop)
    ]
    try:
        import uvloop

        version = getattr(uvloop, "__version__", "?")
        loops.append((f"uvloop {version}", uvloop.new_event_loop))
    except ImportError:
        print("uvloop not installed: asyncio only")
    print(f"\n{'UDP loopback round trip':<24}{'median µs':>12}{'p90 µs':>12}{'rounds':>8}")
    medians = []
    for label, factory in loops:
        times = run_loop(factory, udp_round_trips(rounds))
        med = statistics.median(times) * 1e6
        p90 = statistics.quantiles(times, n=10)[-1] * 1e6
        medians.append(med)
        print(f"{label:<24}{med:>12.1f}{p90:>12.1f}{len(times):>8}")
    if len(medians) == 2:
        print(f"asyncio / uvloop median ratio: {medians[0] / medians[1]:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--rounds", type=int, default=5000, help="UDP round trips per loop")
    args = parser.parse_args(argv)
    print(f"Python {sys.version.split()[0]} on {sys.platform}")
    bench_codec()
    bench_udp(args.rounds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
