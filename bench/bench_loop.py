"""The floor under every daemon figure: CPU per event-loop wake-up on this machine.

    python bench/bench_loop.py
An asyncio task that only sleeps to absolute deadlines at 50 Hz, on the default loop and on
uvloop; prints the CPU time (process_time) per wake-up. On the sandboxed machines here this is
~100-180 us, so a daemon tick that wakes several tasks cannot cost less than a few of these.
"""

from __future__ import annotations

import asyncio
import statistics
import time


async def ticker(n: int, period: float) -> float:
    c0 = time.process_time()
    t0 = time.monotonic()
    for k in range(1, n + 1):
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
    return (time.process_time() - c0) / n * 1e6


def main() -> None:
    n, runs = 150, 3
    out: dict[str, list[float]] = {"asyncio": [], "uvloop": []}
    for _ in range(runs):
        out["asyncio"].append(asyncio.run(ticker(n, 0.02)))
        try:
            import uvloop
        except ImportError:
            continue
        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as r:
            out["uvloop"].append(r.run(ticker(n, 0.02)))
    for name, vals in out.items():
        if vals:
            print(f"{name:8s} CPU per 50 Hz wake-up: median {statistics.median(vals):6.1f} us "
                  f"(runs: {', '.join(f'{v:.0f}' for v in vals)})")


if __name__ == "__main__":
    main()
