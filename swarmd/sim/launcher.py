"""``swarmd demo``: N real daemon processes with sim vehicles on loopback UDP.

It writes the mission and one config per drone into an output folder, starts one
``swarmd run`` process per drone, waits for every control socket, starts consensus (or
trajectory following) on all at one scaled wall-clock instant, shows progress, waits for every
drone to accomplish its mission, stops them with SIGTERM (so each finishes its MCAP file) and
prints a summary computed from the MCAP files they wrote.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmd.clock import Clock
from swarmd.control import request
from swarmd.core.mission import Mission, load_mission, mission_to_toml
from swarmd.errors import SwarmdError

from .batch import scenario_disturbance


@dataclass
class DemoOptions:
    scenario: str = "nominal"
    drones: int = 2
    mode: str = "consensus"
    time_scale: float = 1.0
    mission: str | None = None
    out: str | None = None
    rate_hz: float = 20.0
    transport: str = "udp"
    quiet: bool = False
    start_delay_s: float = 1.0
    timeout_s: float | None = None
    kill: str | None = None  # drone id to SIGKILL mid-mission (tests)
    kill_at_s: float = 15.0
    plots: bool = True  # write the `swarmd log plot` figures into <out>/plots
    vehicle: str = "sim"  # "sim" (sim://) or "mavlink": one `swarmd sim-autopilot` per drone
    flavour: str = "px4"  # the sim-autopilot's flavour with vehicle="mavlink"


def free_udp_ports(n: int) -> list[int]:
    """n distinct free UDP ports on 127.0.0.1 (bound to port 0 and released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _disturb_query(scenario: str) -> str:
    d = scenario_disturbance(scenario)
    if d is None:
        return ""
    return f"&disturb={d.kind}:{d.start:g}:{d.duration:g}"


def write_configs(opts: DemoOptions, mission: Mission, out: Path, sock_dir: Path,
                  anchor: float) -> list[Path]:
    """The mission file and one config per drone; returns the config paths."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "mission.toml").write_text(mission_to_toml(mission))
    ids = mission.ids[: opts.drones]
    mav = opts.vehicle == "mavlink"
    ports = free_udp_ports(len(ids) * (2 if mav else 1))
    paths = []
    autopilots: dict[str, list[str]] = {}
    zenoh_urls: list[str] = []
    if opts.transport == "zenoh":  # zenoh: peers on loopback TCP (transports/zenoh_config.py)
        from swarmd.transports.zenoh_config import loopback_urls

        zenoh_urls = loopback_urls(len(ids))
    for i, did in enumerate(ids):
        peers = "&".join(f"peer=127.0.0.1:{ports[j]}" for j in range(len(ids)) if j != i)
        url = f"udp://127.0.0.1:{ports[i]}" + (f"?{peers}" if peers else "")
        if zenoh_urls:
            url = zenoh_urls[i]
        vehicle = "sim://?rate=50" + (_disturb_query(opts.scenario) if i == 0 else "")
        if mav:  # --vehicle mavlink: the drone's own sim-autopilot, started on the ground
            vehicle, autopilots[did] = _mavlink_vehicle(opts, mission, did, ports[len(ids) + i],
                                                        anchor, i == 0)
        text = f"""# written by swarmd demo ({opts.scenario}, {opts.mode}); see etc/swarmd.toml
[drone]
id = "{did}"
mission = "mission.toml"
mission_id = "demo"

[transport]
url = "{url}"
roster = {json.dumps(list(ids))}

[vehicle]
url = "{vehicle}"

[tick]
rate_hz = {opts.rate_hz!r}
time_scale = {opts.time_scale!r}
time_anchor = {anchor!r}

[recording]
path = "{did}.mcap"

[control]
socket = "{sock_dir / (did + '.sock')}"
"""
        p = out / f"{did}.toml"
        p.write_text(text)
        paths.append(p)
    if mav:
        (out / "autopilots.json").write_text(json.dumps(autopilots, indent=2) + "\n")
    return paths


def _mavlink_vehicle(opts: DemoOptions, mission: Mission, did: str, port: int, anchor: float,
                     disturbed: bool) -> tuple[str, list[str]]:
    """The mavlink+udp:// URL of one drone and the `swarmd sim-autopilot` arguments of its
    autopilot: on the ground below the trajectory's start, armed, switched and climbed by the
    plugin's procedure, landed when the daemon stops."""
    from swarmd.core.trajectory import enu_to_ned

    s = mission.drone(did).trajectory.start
    if mission.frame.upper() == "ENU":
        n, e, _, yaw = enu_to_ned(s.x, s.y, 0.0, s.yaw)
    else:
        n, e, yaw = s.x, s.y, s.yaw
    url = (f"mavlink+udp://127.0.0.1:0?peer=127.0.0.1:{port}&offboard={opts.flavour}"
           "&arm=true&takeoff=true&land_at_end=land"
           + (_disturb_query(opts.scenario) if disturbed else ""))
    args = ["sim-autopilot", "--flavour", opts.flavour, "--listen", f"udp://127.0.0.1:{port}",
            "--start", f"{n!r},{e!r},0.0", "--yaw", repr(yaw),
            "--time-scale", repr(opts.time_scale), "--time-anchor", repr(anchor)]
    return url, args


async def _wait_ready(socks: list[Path], procs: list[subprocess.Popen[bytes]],
                      timeout: float) -> None:  # noqa: ASYNC109 - a plain budget
    deadline = time.monotonic() + timeout
    pending = set(range(len(socks)))
    while pending:
        for i in list(pending):
            if procs[i].poll() is not None:
                raise SwarmdError(f"daemon {socks[i].stem} exited early with status "
                                  f"{procs[i].returncode}; see its log")
            with contextlib.suppress(SwarmdError):
                st = await request(socks[i], {"op": "status"}, timeout=1.0)
                proc = st.get("vehicle", {}).get("procedure", "done")  # mavlink: the arming
                if proc == "failed":
                    raise SwarmdError(f"{socks[i].stem}: entering external control failed: "
                                      f"{st['vehicle'].get('procedure_error')}")
                if st.get("pose_age_s") is not None and proc in ("done", "idle"):
                    pending.discard(i)
        if time.monotonic() > deadline:
            raise SwarmdError(f"daemons not ready after {timeout:.0f} s: "
                              f"{', '.join(socks[i].stem for i in pending)}")
        await asyncio.sleep(0.05)


async def _statuses(socks: list[Path]) -> list[dict[str, Any] | None]:
    async def one(p: Path) -> dict[str, Any] | None:
        try:
            return await request(p, {"op": "status"}, timeout=2.0)
        except SwarmdError:
            return None

    return list(await asyncio.gather(*(one(p) for p in socks)))


def _stop(procs: list[subprocess.Popen[bytes]], timeout: float = 10.0) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


async def _fly(opts: DemoOptions, ids: list[str], cfgs: list[Path], socks: list[Path],
               out: Path, clock: Clock) -> dict[str, Any]:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    procs: list[subprocess.Popen[bytes]] = []
    aps: list[subprocess.Popen[bytes]] = []  # --vehicle mavlink: the sim-autopilots
    logs = []
    try:
        ap_file = out / "autopilots.json"
        for did, ap_args in (json.loads(ap_file.read_text()) if ap_file.exists() else {}).items():
            f = (out / f"{did}.autopilot.log").open("wb")
            logs.append(f)
            aps.append(subprocess.Popen(  # noqa: ASYNC220 - Popen returns at once
                [sys.executable, "-m", "swarmd.cli", *ap_args], stdout=f,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True))
        for did, cfg in zip(ids, cfgs, strict=True):
            f = (out / f"{did}.log").open("wb")
            logs.append(f)
            procs.append(subprocess.Popen(  # noqa: ASYNC220 - Popen returns at once
                [sys.executable, "-m", "swarmd.cli", "run", "--config", str(cfg)],
                stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                start_new_session=True))
        await _wait_ready(socks, procs, timeout=30.0)
        start_at = clock.wall() + opts.start_delay_s * clock.scale
        service = opts.mode
        replies = await asyncio.gather(*(request(s, {"op": "start", "service": service,
                                                     "at": start_at}) for s in socks))
        for did, r in zip(ids, replies, strict=True):
            if not r.get("success"):
                raise SwarmdError(f"{did} refused to start: {r.get('reason')}")
        plan = max(load_mission(out / "mission.toml").drone(d).trajectory.duration for d in ids)
        limit = opts.timeout_s or (plan * 3 + 60.0)
        killed: set[int] = set()
        last_print = 0.0
        final: list[dict[str, Any] | None] = [None] * len(ids)
        while True:
            await asyncio.sleep(0.1)
            t_m = (clock.wall() - start_at)
            if opts.kill and t_m >= opts.kill_at_s and not killed:
                k = ids.index(opts.kill)
                procs[k].kill()
                killed.add(k)
            sts = await _statuses(socks)
            for i, st in enumerate(sts):
                if st is not None:
                    final[i] = st
            alive = [i for i in range(len(ids)) if i not in killed]
            done = all(final[i] is not None and final[i].get("arrived_wall")  # type: ignore[union-attr]
                       for i in alive)
            if not opts.quiet and time.monotonic() - last_print > 1.0:
                last_print = time.monotonic()
                parts = [f"{ids[i]} " + ("-" if (st := final[i]) is None
                                         else f"{st['gamma']:6.2f}") for i in range(len(ids))]
                print(f"  t={max(0.0, t_m):6.2f} s  gamma: " + "  ".join(parts), flush=True)
            if done:
                break
            if t_m > limit:
                raise SwarmdError(f"the mission did not end within {limit:.0f} s of mission time")
            for i in alive:
                if procs[i].poll() is not None:
                    raise SwarmdError(f"daemon {ids[i]} exited with status {procs[i].returncode}")
        return {"start_at": start_at, "statuses": final, "killed": [ids[k] for k in killed]}
    finally:
        _stop(procs)
        _stop(aps)
        for f in logs:
            f.close()
        for i, p in enumerate(procs):
            if p.returncode not in (0, None, -signal.SIGKILL):
                print(f"warning: {ids[i]} exited with status {p.returncode}", file=sys.stderr)


def summarise(out: Path, ids: list[str], flight: dict[str, Any]) -> dict[str, Any]:
    """The demo's summary, from the MCAP files and the last statuses."""
    from swarmd.analysis.basic import coordination_from_files

    start_at = flight["start_at"]
    coord = coordination_from_files({d: out / f"{d}.mcap" for d in ids}, start_at)
    rows = []
    arrivals = []
    for did, st in zip(ids, flight["statuses"], strict=True):
        arr = None
        if st is not None and st.get("arrived_wall"):
            arr = st["arrived_wall"] - start_at
            arrivals.append(arr)
        c = (st or {}).get("counters", {})
        tx = (st or {}).get("transport", {})
        ticks = (st or {}).get("ticks", {})
        rows.append({"drone": did, "arrival_s": arr, "sent": tx.get("sent", 0),
                     "received": c.get("rx_accepted", 0),
                     "dropped": tx.get("dropped", 0) + sum(c.get("rejected", {}).values()),
                     "late_ticks": ticks.get("late", 0), "skipped_ticks": ticks.get("skipped", 0),
                     "killed": did in flight["killed"]})
    live = [r["arrival_s"] for r in rows if r["arrival_s"] is not None and not r["killed"]]
    return {
        "drones": rows,
        "arrival_spread_s": (max(live) - min(live)) if live else None,
        "max_coordination_error_s": coord["max_coordination_error_s"],
        "final_coordination_error_s": coord["final_coordination_error_s"],
        "out": str(out),
    }


def print_summary(s: dict[str, Any]) -> None:
    print()
    print(f"{'drone':<10} {'arrival':>9} {'sent':>7} {'received':>9} {'dropped':>8} "
          f"{'late ticks':>10}")
    for r in s["drones"]:
        arr = "killed" if r["killed"] else ("-" if r["arrival_s"] is None
                                            else f"{r['arrival_s']:.2f} s")
        print(f"{r['drone']:<10} {arr:>9} {r['sent']:>7} {r['received']:>9} {r['dropped']:>8} "
              f"{r['late_ticks']:>10}")
    spread = s["arrival_spread_s"]
    print(f"arrival spread:           {'-' if spread is None else f'{spread:.3f} s'}")
    print(f"max coordination error:   {s['max_coordination_error_s']:.3f} s")
    print(f"final coordination error: {s['final_coordination_error_s']:.3f} s")
    print(f"configs, MCAP files, logs: {s['out']}")


def _write_plots(files: list[Path], folder: Path) -> None:
    """The run's figures (swarmd.analysis.plots); without matplotlib, a note naming the extra."""
    from swarmd.analysis.plots import plot_files

    try:
        written = plot_files([f for f in files if f.exists()], folder)
    except SwarmdError as exc:
        print(f"plots not written: {exc}", file=sys.stderr)
        return
    print(f"plots ({len(written)} PNG files):  {folder}")


def run_demo(opts: DemoOptions) -> int:
    if opts.drones < 1:
        raise SwarmdError("--drones must be >= 1")
    if opts.mission:
        mission = load_mission(opts.mission)
    else:
        from swarmd.core.generators import thesis_preset

        mission = thesis_preset(drones=opts.drones)
    if len(mission.drones) < opts.drones:
        raise SwarmdError(f"--drones {opts.drones}: the mission has {len(mission.drones)} drones")
    out = Path(opts.out or f"runs/demo-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    old = sorted(out.glob("*.mcap")) if out.is_dir() else []
    if old:
        raise SwarmdError(f"{out} already holds recordings ({old[0].name}...): choose another "
                          "--out, or remove them")
    out.mkdir(parents=True, exist_ok=True)
    sock_dir = out if len(str(out)) < 80 else Path(tempfile.mkdtemp(prefix="swarmd-"))
    clock = Clock(opts.time_scale)
    ids = list(mission.ids[: opts.drones])
    cfgs = write_configs(opts, mission, out, sock_dir, clock.anchor)
    socks = [sock_dir / f"{d}.sock" for d in ids]
    print(f"swarmd demo: {len(ids)} drones, scenario {opts.scenario}, mode {opts.mode}, "
          f"time scale {opts.time_scale:g}, output {out}", flush=True)
    try:
        flight = asyncio.run(_fly(opts, ids, cfgs, socks, out, clock))
    except KeyboardInterrupt:
        print("interrupted: every daemon was stopped", file=sys.stderr)
        return 130
    summary = summarise(out, ids, flight)
    summary.update(scenario=opts.scenario, mode=opts.mode, time_scale=opts.time_scale)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print_summary(summary)
    if opts.plots:
        _write_plots([out / f"{d}.mcap" for d in ids], out / "plots")
    return 0
