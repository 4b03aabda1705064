"""Time Trajectory.posvel and Trajectory.sample on the thesis preset (target: ~2 us for posvel).

Run: ``python bench/bench_trajectory.py [--repeat N] [--number N]``. Each timing is the median,
over ``repeat`` runs, of the time per call averaged over ``number`` calls, cycling through
planning times spread over the mission (every segment, plus the holds at both ends).
"""

from __future__ import annotations

import argparse
import statistics
import timeit

from swarmd.core.generators import thesis_preset


def per_call_us(func_name: str, repeat: int, number: int) -> tuple[float, float, float]:
    """(median, min, max) microseconds per call of ``traj.<func_name>(t)``."""
    traj = thesis_preset().drones[0].trajectory
    n_times = 97
    times = [-1.0 + (traj.duration + 2.0) * i / (n_times - 1) for i in range(n_times)]
    func = getattr(traj, func_name)
    loop = times * (number // n_times + 1)
    loop = loop[:number]

    def run() -> None:
        for t in loop:
            func(t)

    def empty() -> None:
        for _t in loop:
            pass

    runs = timeit.repeat(run, repeat=repeat, number=1)
    base = statistics.median(timeit.repeat(empty, repeat=repeat, number=1))
    per = [(r - base) / number * 1e6 for r in runs]
    return statistics.median(per), min(per), max(per)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeat", type=int, default=51)
    parser.add_argument("--number", type=int, default=20_000)
    args = parser.parse_args()
    print(f"thesis preset, drone1; {args.repeat} repeats of {args.number} calls "
          "(loop overhead subtracted)")
    for name in ("posvel", "sample"):
        med, lo, hi = per_call_us(name, args.repeat, args.number)
        print(f"Trajectory.{name:<7} median {med:6.3f} us/call  (min {lo:.3f}, max {hi:.3f})")


if __name__ == "__main__":
    main()
