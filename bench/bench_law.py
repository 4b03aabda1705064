"""Median cost of one law step (evaluation + law) with 10 neighbours, in microseconds.

    python bench/bench_law.py
Target (issue 2): <= 5 us per step on this machine.
"""

from __future__ import annotations

import statistics
import timeit

from swarmd.core.generators import thesis_preset
from swarmd.core.law import Gains, LawState, step
from swarmd.core.neighbours import NeighbourTable


def main() -> None:
    traj = thesis_preset().drones[0].trajectory
    gains = Gains()
    state = LawState(12.3, 0.98, 0.01)
    nbrs = [12.0 + 0.05 * k for k in range(10)]
    n = 20000

    def one() -> None:
        step(traj, state, gains, 0.05, 0.1, 1.0, 1.5, nbrs, True, 0.025)

    runs = [timeit.timeit(one, number=n) / n * 1e6 for _ in range(15)]
    print(f"law step, 10 neighbours:        median {statistics.median(runs):6.2f} us "
          f"(min {min(runs):.2f}, max {max(runs):.2f})")

    table = NeighbourTable(0.5)
    for k in range(10):
        table.update(f"d{k}", 1, 1, 12.0, 1.0, now=0.0)

    def with_table() -> None:
        gammas, _ = table.collect(0.1)
        step(traj, state, gains, 0.05, 0.1, 1.0, 1.5, gammas, True, 0.025)

    runs = [timeit.timeit(with_table, number=n) / n * 1e6 for _ in range(15)]
    print(f"table collect + law step:       median {statistics.median(runs):6.2f} us")


if __name__ == "__main__":
    main()
