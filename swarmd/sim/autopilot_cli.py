"""``swarmd sim-autopilot``: a simulated PX4 or ArduPilot on a MAVLink link (see autopilot.py)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal

from swarmd.errors import SwarmdError


def _triple(text: str) -> tuple[float, float, float]:
    try:
        a, b, c = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N,E,D in metres, got {text!r}") from None
    return (a, b, c)


def _cmd(args: argparse.Namespace) -> int:
    from swarmd.cli import configure_logging
    from swarmd.clock import Clock
    from swarmd.daemon_cli import run_async
    from swarmd.plugins.mavlink_proto import load_signing_key

    from .autopilot import SimAutopilot

    configure_logging(args.log_level)
    if not 0.01 <= args.time_scale <= 1000.0:
        raise SwarmdError(f"--time-scale must be within 0.01..1000, got {args.time_scale}")
    key = load_signing_key(args.signing_key) if args.signing_key else None
    ekf = args.ekf_delay if args.ekf_delay is not None else (
        3.0 if args.flavour == "ardupilot" else 1.0)
    clock = Clock(args.time_scale, args.time_anchor or None)
    ap = SimAutopilot.from_listen(args.flavour, args.listen, clock=clock, sysid=args.sysid,
                                  start=args.start, yaw=args.yaw, ekf_delay=ekf,
                                  signing_key=key)

    async def main() -> int:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        async with ap:
            print(f"sim-autopilot {args.flavour} on {ap.link.describe()}", flush=True)
            task = asyncio.ensure_future(ap.run())
            await stop.wait()
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        return 0

    result: int = run_async(main())
    return result


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim-autopilot", help="a simulated PX4 or ArduPilot speaking MAVLink 2",
                       description="Run a simulated autopilot (the sim:// vehicle model behind "
                       "a MAVLink 2 link) for tests and `swarmd demo --vehicle mavlink`. It "
                       "starts on the ground, disarmed, at --start (local NED).")
    p.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4")
    p.add_argument("--listen", required=True,
                   help="udp://127.0.0.1:PORT (answers every peer) or tcp://127.0.0.1:PORT")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--start", type=_triple, default=(0.0, 0.0, 0.0),
                   help="start position N,E,D in metres (the ground is at this D)")
    p.add_argument("--yaw", type=float, default=0.0, help="start yaw, rad from north")
    p.add_argument("--ekf-delay", type=float, default=None,
                   help="seconds until the estimator is ready (px4 1, ardupilot 3)")
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--time-anchor", type=float, default=0.0)
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (64 hex digits)")
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=_cmd)
