"""Benchmark of the MAVLink path; prints figures, asserts nothing.

    python bench/bench_mavlink.py [--seconds S]

Codec: median time per call of encoding SET_POSITION_TARGET_LOCAL_NED and decoding
LOCAL_POSITION_NED (pymavlink's MAVLink 2 codec as the plugin drives it), unsigned and signed,
and of the plugin's whole intake of one LOCAL_POSITION_NED datagram (parse, NED -> ENU, pose).

Setpoint path: one daemon (real time, a dead memory transport, recording off) flies a PX4
sim-autopilot over loopback UDP in the same process. For every tick it measures, with
``time.perf_counter``: the age of the pose the tick used (from the datagram's arrival in the
plugin to the tick's start: pose intake plus waiting for the tick, up to one pose interval),
and the time from the tick's start to the setpoint's bytes handed to the socket (the law, the
bounds, the encode and sendto).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import statistics
import tempfile
import time
import timeit
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from swarmd.clock import Clock, FakeClock
from swarmd.plugins.base import VehicleContext
from swarmd.plugins.mavlink import MavlinkVehicle
from swarmd.plugins.mavlink_proto import Codec, NedSetpoint, heartbeat, setpoint_message

KEY = bytes(range(32))


def median_us(fn: Callable[[], object], number: int = 5_000, repeat: int = 11) -> float:
    return statistics.median(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def codec_figures() -> None:
    sp = NedSetpoint(1.0, 2.0, -1.5, 0.3, 0.1, 0.2, 0.0)
    for label, key in (("unsigned", None), ("signed", KEY)):
        tx = Codec(1, 191, key)
        msg = setpoint_message(sp, 1234, 1, 1)
        enc = median_us(lambda tx=tx, msg=msg: tx.pack(msg))
        ap = Codec(1, 1, key)
        frame = ap.pack(mav.MAVLink_local_position_ned_message(1, 1.0, 2.0, -1.5, .1, .2, 0.))
        rx = Codec(2, 191, key)
        if key is not None:  # signed frames need increasing timestamps: pre-build them
            frames = [ap.pack(mav.MAVLink_local_position_ned_message(1, 1., 2., -1.5, .1, .2,
                                                                     0.)) for _ in range(60_000)]
            it = iter(frames)
            dec = median_us(lambda rx=rx, it=it: rx.parse(next(it)), number=5_000, repeat=11)
        else:
            dec = median_us(lambda rx=rx, frame=frame: rx.parse(frame))
        print(f"  {label:<9} encode SET_POSITION_TARGET_LOCAL_NED {enc:6.2f} us   "
              f"decode LOCAL_POSITION_NED {dec:6.2f} us   ({len(frame)} B frame)")
    clock = FakeClock()
    v = MavlinkVehicle.from_url("mavlink+udp://127.0.0.1:0",
                                VehicleContext("d", "ENU", (0, 0, 1, 0), clock))
    ap = Codec(1, 1)
    v._on_data(ap.pack(heartbeat(2, mav.MAV_AUTOPILOT_PX4, 1, 6 << 16, 3)), "ap")
    frame = ap.pack(mav.MAVLink_local_position_ned_message(1, 1.0, 2.0, -1.5, .1, .2, 0.))
    intake = median_us(lambda: v._on_data(frame, "ap"))
    print(f"  plugin intake of one LOCAL_POSITION_NED datagram (parse, convert, pose): "
          f"{intake:.2f} us")


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


async def path_figures(seconds: float) -> None:
    from swarmd.config import build_config
    from swarmd.core.generators import thesis_preset
    from swarmd.daemon import Daemon
    from swarmd.sim.autopilot import SimAutopilot

    mission = thesis_preset(drones=2)
    s = mission.drone("drone1").trajectory.start
    clock = Clock(1.0)
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    ap = SimAutopilot.from_listen("px4", f"udp://127.0.0.1:{port}", clock=clock, ekf_delay=0.0,
                                  start=(s.y, s.x, -s.z))
    ages: list[float] = []
    outs: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        url = f"mavlink+udp://127.0.0.1:0?peer=127.0.0.1:{port}&offboard=px4&arm=true" \
              "&land_at_end=none"
        cfg = build_config({"drone": {"id": "drone1", "mission": "unused.toml"},
                            "transport": {"url": "memory://bench-mavlink?loss=1"},
                            "vehicle": {"url": url}, "recording": {"enabled": False},
                            "control": {"socket": f"{tmp}/d.sock"}}, "bench", tmp, {}, None)
        d = Daemon(cfg, mission=mission, clock=clock)
        tick_start = [0.0]
        orig_tick = d.tick

        def tick(now: float, lateness: float) -> None:
            tick_start[0] = time.perf_counter()
            v = d.vehicle
            if isinstance(v, MavlinkVehicle) and d.mode.label != "idle" and v.pose_rx_perf:
                ages.append(tick_start[0] - v.pose_rx_perf)
            orig_tick(now, lateness)

        d.tick = tick  # type: ignore[method-assign]
        async with ap:
            run_ap = asyncio.create_task(ap.run())
            run_d = asyncio.create_task(d.run())
            try:
                while not (isinstance(d.vehicle, MavlinkVehicle)  # noqa: ASYNC110 - polls a
                           and d.vehicle.ready_reason() is None):  # state with no event
                    await asyncio.sleep(0.05)
                v = d.vehicle
                send = v.link.send

                def timed_send(data: bytes) -> bool:
                    ok = send(data)
                    if data[7:10] == b"\x54\x00\x00" and d.mode.label != "idle" and \
                            time.perf_counter() - tick_start[0] < 0.02:
                        outs.append(time.perf_counter() - tick_start[0])
                    return ok

                v.link.send = timed_send  # type: ignore[method-assign]
                await d.handle({"op": "start", "service": "trajectory"})
                await asyncio.sleep(seconds)
            finally:
                d.stop.set()
                await asyncio.wait_for(run_d, 10)
                run_ap.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await run_ap
    gaps = [b - a for a, b in itertools.pairwise(ap.sp_times)]
    print(f"  ticks measured: {len(outs)} (20 Hz, poses at 50 Hz)")
    print(f"  tick start -> setpoint bytes to the socket: median {statistics.median(outs)*1e6:.0f}"
          f" us, p99 {pct(outs, .99)*1e6:.0f} us, max {max(outs)*1e6:.0f} us")
    print(f"  pose age at the tick (arrival -> tick): median {statistics.median(ages)*1e3:.1f} ms"
          f", p99 {pct(ages, .99)*1e3:.1f} ms")
    print(f"  setpoint stream at the autopilot: max gap {max(gaps)*1e3:.1f} ms over "
          f"{len(gaps)} intervals")


def main(argv: list[str] | None = None) -> Any:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0)
    args = p.parse_args(argv)
    from swarmd.cli import configure_logging

    configure_logging("warning")
    print("MAVLink codec (median per call):")
    codec_figures()
    print(f"setpoint path inside the daemon ({args.seconds:g} s of flight):")
    asyncio.run(path_figures(args.seconds))


if __name__ == "__main__":
    main()
