"""``swarmd sim``: the thesis's scenarios, in-process and deterministic."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from swarmd.core.law import Gains
from swarmd.core.mission import Mission, load_mission
from swarmd.errors import SwarmdError

from .batch import SCENARIOS, SimConfig, run, scenario_disturbance, write_trace


def add_gain_arguments(p: argparse.ArgumentParser) -> None:
    """--a/--b/--k-alpha/--eps with the shipped defaults (shared with `swarmd demo`)."""
    d = Gains()
    p.add_argument("--a", type=float, default=d.a, help=f"coordination gain a (default {d.a})")
    p.add_argument("--b", type=float, default=d.b, help=f"rate damping b (default {d.b})")
    p.add_argument("--k-alpha", type=float, default=d.k_alpha,
                   help=f"path-error gain k_alpha (default {d.k_alpha})")
    p.add_argument("--eps", type=float, default=d.eps, help=f"alpha's eps in m/s (default {d.eps})")


def gains_from_args(args: argparse.Namespace) -> Gains:
    try:
        return Gains(a=args.a, b=args.b, k_alpha=args.k_alpha, eps=args.eps)
    except ValueError as exc:
        raise SwarmdError(str(exc)) from exc


def mission_from_args(path: str | None, drones: int) -> Mission:
    """The given mission file, or the thesis preset laid out for ``drones`` drones."""
    if path:
        return load_mission(path)
    from swarmd.core.generators import thesis_preset

    return thesis_preset(drones=drones)


def _topology(text: str) -> str | list[tuple[int, int]]:
    if text in ("complete", "ring"):
        return text
    edges = []
    for part in text.split(","):
        a, sep, b = part.partition("-")
        if not sep:
            raise argparse.ArgumentTypeError(
                f"topology {text!r}: expected complete, ring or edges like 0-1,1-2")
        edges.append((int(a), int(b)))
    return edges


def _cmd_sim(args: argparse.Namespace) -> int:
    mission = mission_from_args(args.mission, args.drones)
    cfg = SimConfig(
        mission=mission, gains=gains_from_args(args), rate_hz=args.rate,
        consensus=args.mode == "consensus", topology=args.topology,
        disturbance=scenario_disturbance(args.scenario, args.disturb_at, args.disturb_for),
        expiry_s=args.expiry, predict=args.predict,
        drones=args.drones if args.mission else None,
    )
    res = write_trace(cfg, Path(args.trace)) if args.trace else run(cfg)
    summary = {"scenario": args.scenario, "mode": args.mode, "rate_hz": args.rate,
               **res.summary()}
    if args.json:
        json.dump(summary, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(f"scenario {args.scenario}, mode {args.mode}, {len(res.drones)} drones, "
              f"{args.rate:g} Hz, planned {res.planned_duration_s:.2f} s")
        for d, t in res.arrival_s.items():
            print(f"  {d:<12} arrival {'-' if t is None else f'{t:.2f} s'}")
        spread = res.arrival_spread_s
        print(f"  arrival spread        {'-' if spread is None else f'{spread:.3f} s'}")
        print(f"  max coordination err  {res.max_coordination_error_s:.3f} s")
        print(f"  final coordination err {res.final_coordination_error_s:.3f} s")
    return 0 if res.arrival_spread_s is not None else 1


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="run the thesis's scenarios in a deterministic batch simulator",
                       description="Run N agents stepping the coordination law with a simple "
                       "vehicle model, no I/O; prints a summary (or JSON).")
    p.add_argument("--scenario", choices=SCENARIOS, default="nominal")
    p.add_argument("--drones", type=int, default=2, help="number of drones (default 2)")
    p.add_argument("--mode", choices=("consensus", "trajectory"), default="consensus")
    p.add_argument("--rate", type=float, default=20.0, help="tick rate in Hz (default 20)")
    p.add_argument("--mission", help="mission file (default: the thesis preset)")
    p.add_argument("--topology", type=_topology, default="complete",
                   help="complete (default), ring, or edges like 0-1,1-2")
    p.add_argument("--expiry", type=float, default=0.5, help="neighbour expiry in s (0.5)")
    p.add_argument("--predict", action="store_true",
                   help="refer neighbours' gamma to the tick instant (gamma_j + gamma_dot_j age)")
    p.add_argument("--disturb-at", type=float, default=11.0, help="disturbance start (11 s)")
    p.add_argument("--disturb-for", type=float, default=None,
                   help="disturbance length (stop: 8 s, reverse: 15 s)")
    add_gain_arguments(p)
    p.add_argument("--trace", help="write one CSV row per agent per step")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_cmd_sim)
