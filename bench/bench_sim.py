"""How long `swarmd sim` takes for 1000 drones, a 60 s mission, ring topology.

    python bench/bench_sim.py [--drones 1000] [--period 60]
Target (issue 2): under 60 s on this machine. Prints the wall time and agent-steps per second.
"""

from __future__ import annotations

import argparse
import time

from swarmd.core.generators import CircleSpec, circle_segments, thesis_circles
from swarmd.core.mission import DronePlan, Mission
from swarmd.core.trajectory import Trajectory
from swarmd.sim.batch import SimConfig, run


def mission(drones: int, period: float) -> Mission:
    plans = []
    for did, spec in thesis_circles(drones):
        s = CircleSpec(center=spec.center, radius=spec.radius, altitude=spec.altitude,
                       period=period, direction=spec.direction, start_angle=spec.start_angle,
                       yaw_mode=spec.yaw_mode, yaw=spec.yaw, ease=spec.ease)
        plans.append(DronePlan(did, Trajectory(circle_segments(s))))
    return Mission(frame="ENU", drones=tuple(plans), name=f"bench-{drones}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drones", type=int, default=1000)
    ap.add_argument("--period", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=20.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    m = mission(args.drones, args.period)
    t1 = time.perf_counter()
    res = run(SimConfig(m, topology="ring", rate_hz=args.rate))
    t2 = time.perf_counter()
    print(f"{args.drones} drones, {args.period:g} s mission, ring, {args.rate:g} Hz")
    print(f"  mission generation   {t1 - t0:6.2f} s")
    print(f"  simulation           {t2 - t1:6.2f} s  ({res.steps} agent-steps, "
          f"{res.steps / (t2 - t1) / 1e3:.0f} k steps/s, "
          f"{(t2 - t1) / res.steps * 1e6:.1f} us/step)")
    print(f"  arrival spread       {res.arrival_spread_s:.3f} s")


if __name__ == "__main__":
    main()
