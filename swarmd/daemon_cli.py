"""``swarmd run``, ``swarmd ctl`` and ``swarmd demo``."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from typing import Any

from swarmd.control import EXIT_UNREACHABLE, request
from swarmd.errors import SwarmdError


def _event_loop_factory() -> Any:
    """uvloop when installed (~4x faster UDP round trips here), else the default loop."""
    if os.environ.get("SWARMD_NO_UVLOOP"):
        return None
    try:
        import uvloop
    except ImportError:
        return None
    return uvloop.new_event_loop


def run_async(coro: Any) -> Any:
    factory = _event_loop_factory()
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(coro)


# ------------------------------------------------------------------------- run
def _overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    o: dict[str, dict[str, Any]] = {}

    def put(section: str, key: str, value: Any) -> None:
        if value is not None:
            o.setdefault(section, {})[key] = value

    put("drone", "id", args.drone_id)
    put("drone", "mission", args.mission)
    put("transport", "url", args.transport)
    put("vehicle", "url", args.vehicle)
    put("tick", "rate_hz", args.rate)
    put("tick", "time_scale", args.time_scale)
    put("tick", "time_anchor", args.time_anchor)
    put("recording", "path", args.record)
    if args.no_record:
        put("recording", "enabled", False)
    put("control", "socket", args.socket)
    put("control", "autostart", args.autostart)
    return o


def _cmd_run(args: argparse.Namespace) -> int:
    from swarmd.cli import configure_logging
    from swarmd.config import load_config
    from swarmd.daemon import Daemon, check_config

    cfg = load_config(args.config, overrides=_overrides(args))
    check_config(cfg)
    configure_logging(args.log_level)
    daemon = Daemon(cfg)

    async def main() -> int:
        daemon.install_signal_handlers()
        return await daemon.run()

    result: int = run_async(main())
    return result


# ------------------------------------------------------------------------- ctl
def _print_status(st: dict[str, Any]) -> None:
    print(f"drone {st.get('drone')}  mission {st.get('mission')}  mode {st.get('mode')}")
    print(f"  gamma {st.get('gamma', 0):.3f} / {st.get('mission_duration_s', 0):.3f} s   "
          f"gamma_dot {st.get('gamma_dot', 0):.3f}")
    age = st.get("pose_age_s")
    print(f"  pose age {'-' if age is None else f'{age:.3f} s'}   vehicle {st.get('vehicle')}")
    for n in st.get("neighbours", []):
        print(f"  neighbour {n['peer']:<12} gamma {n['gamma']:.3f}  age {n['age_s']:.3f} s")
    print(f"  ticks {st.get('ticks')}")
    print(f"  transport {st.get('transport')}")
    print(f"  counters {st.get('counters')}")


def _cmd_ctl(args: argparse.Namespace) -> int:
    if args.action in ("start", "stop"):
        req: dict[str, Any] = {"op": args.action, "service": args.service}
        if args.at is not None:
            req["at"] = args.at
    elif args.action == "status":
        req = {"op": "status"}
    else:
        req = {"op": "disturb", "kind": args.kind, "duration": args.duration}
        if args.offset:
            req["offset"] = [float(v) for v in args.offset.split(",")]
    if args.zenoh:  # over Zenoh queries, to one drone or the whole swarm (transports/zenoh_ctl.py)
        from swarmd.transports.zenoh_ctl import main as zenoh_ctl

        if not args.mission:
            print("swarmd ctl: --zenoh needs --mission (the mission id on the wire)",
                  file=sys.stderr)
            return EXIT_UNREACHABLE
        return zenoh_ctl(args.zenoh, args.mission, args.drone, req, expect=args.expect,
                         timeout=args.timeout, as_json=args.json)
    try:
        reply = run_async(request(args.socket, req, timeout=args.timeout))
    except SwarmdError as exc:
        print(f"swarmd ctl: {exc}", file=sys.stderr)
        return EXIT_UNREACHABLE
    if args.json or args.action not in ("status",):
        if args.json:
            print(json.dumps(reply, indent=2))
        else:
            ok = "ok" if reply.get("success") else "FAILED"
            print(f"{ok}: exit_code {reply.get('exit_code')} {reply.get('reason', '')}")
    else:
        _print_status(reply)
    code = reply.get("exit_code")
    if not isinstance(code, int) or not 0 <= code <= 3:
        return EXIT_UNREACHABLE
    if args.action == "disturb":
        return 0 if reply.get("success") else 3
    return code


# ------------------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from swarmd.cli import configure_logging
    from swarmd.sim.launcher import DemoOptions, run_demo

    configure_logging("warning")
    opts = DemoOptions(scenario=args.scenario, drones=args.drones, mode=args.mode,
                       time_scale=args.time_scale, mission=args.mission, out=args.out,
                       rate_hz=args.rate, transport=args.transport, quiet=args.quiet,
                       plots=not args.no_plots, vehicle=args.vehicle, flavour=args.flavour)
    return run_demo(opts)


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("run", help="run one drone's daemon",
                       description="Run the daemon of one drone from its TOML config. CLI flags "
                       "override SWARMD_* environment variables, which override the file.")
    p.add_argument("--config", "-c", required=True, help="the drone's TOML config")
    p.add_argument("--drone-id")
    p.add_argument("--mission", help="mission file")
    p.add_argument("--transport", help="transport URL, e.g. udp://127.0.0.1:47001?peer=...")
    p.add_argument("--vehicle", help="vehicle plugin URL, e.g. sim:// or mavlink+udp://...")
    p.add_argument("--rate", type=float, help="tick rate in Hz")
    p.add_argument("--time-scale", type=float, help="run the clock K times faster (simulation)")
    p.add_argument("--time-anchor", type=float, help="unix time the scaled clock is anchored at")
    p.add_argument("--record", help="MCAP path ({drone}, {start} are filled in)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--socket", help="control socket path")
    p.add_argument("--autostart", choices=("", "trajectory", "consensus"))
    p.add_argument("--log-level", default="info")
    p.set_defaults(func=_cmd_run)

    c = sub.add_parser("ctl", help="talk to a running daemon",
                       description="Start/stop trajectory following or consensus, read status. "
                       "Exits with the reply's exit code: 0 SUCCESS, 1 ESCALATION, "
                       "2 ALREADY_DONE, 3 FAILURE; 4 if the daemon cannot be reached.")
    where = c.add_mutually_exclusive_group(required=True)
    where.add_argument("--socket", "-s", help="the daemon's control socket")
    where.add_argument("--zenoh", metavar="ENDPOINTS|URL",
                       help="over Zenoh: a drone's or router's endpoints (tcp/127.0.0.1:7447,...) "
                       "or a zenoh:// URL; exits with the worst exit code replied")
    c.add_argument("--mission", help="with --zenoh: the mission id on the wire")
    c.add_argument("--drone", default="*",
                   help="with --zenoh: one drone id, or * (default): every drone of the mission")
    c.add_argument("--expect", type=int,
                   help="with --zenoh: exit 4 unless this many drones answer; a start is sent "
                   "only once that many answer a status query")
    c.add_argument("--json", action="store_true", help="print the raw reply")
    c.add_argument("--timeout", type=float, default=5.0)
    csub = c.add_subparsers(dest="action", required=True)
    for action in ("start", "stop"):
        a = csub.add_parser(action)
        a.add_argument("service", choices=("trajectory", "consensus"))
        if action == "start":
            a.add_argument("--at", type=float, help="unix time to start at (swarm-wide start)")
        else:
            a.set_defaults(at=None)
    st = csub.add_parser("status")
    st.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                    help="print the raw reply")
    d = csub.add_parser("disturb", help="disturb a sim:// vehicle now")
    d.add_argument("kind", choices=("stop", "reverse", "push"))
    d.add_argument("--for", dest="duration", type=float, default=8.0)
    d.add_argument("--offset", help="push offset DX,DY,DZ in metres")
    c.set_defaults(func=_cmd_ctl)

    m = sub.add_parser("demo", help="fly the thesis scenarios with N real daemons on loopback",
                       description="Launch N daemon processes with simulated vehicles on "
                       "loopback UDP, start consensus on all at one time, wait for the mission "
                       "to end and print a summary. Writes configs, MCAP files and logs to --out.")
    m.add_argument("--scenario", choices=("nominal", "stop", "reverse"), default="nominal")
    m.add_argument("--drones", type=int, default=2)
    m.add_argument("--mode", choices=("consensus", "trajectory"), default="consensus")
    m.add_argument("--time-scale", type=float, default=1.0)
    m.add_argument("--rate", type=float, default=20.0)
    m.add_argument("--mission", help="mission file (default: the thesis preset)")
    m.add_argument("--transport", choices=("udp", "zenoh"), default="udp",
                   help="udp: unicast to every peer; zenoh: Zenoh peers on loopback TCP")
    m.add_argument("--out", help="output folder (default: runs/demo-<time>)")
    m.add_argument("--quiet", action="store_true", help="no progress lines")
    m.add_argument("--vehicle", choices=("sim", "mavlink"), default="sim",
                   help="sim: sim:// in each daemon; mavlink: each daemon flies its own "
                   "`swarmd sim-autopilot` over MAVLink (armed and taken off by the plugin)")
    m.add_argument("--flavour", choices=("px4", "ardupilot"), default="px4",
                   help="the sim-autopilots' flavour with --vehicle mavlink (default px4)")
    m.add_argument("--no-plots", action="store_true",
                   help="do not write the PNG plots (`swarmd log plot`) into OUT/plots")
    m.set_defaults(func=_cmd_demo)
