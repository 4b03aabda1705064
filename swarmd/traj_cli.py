"""``swarmd traj circle | waypoints | check | sample``: make and inspect mission files.

``circle`` and ``waypoints`` write a ``swarmd-mission/1`` file (TOML, or JSON if the output
name ends in ``.json``; stdout if no ``-o``). ``check`` validates a mission and reports, per
drone, T_d, the largest speed and acceleration, and the closest approach of every pair of drones
when all fly as planned; given limits turn it into a test (exit 1 naming drone, pair and time).
``sample`` prints the planned state of one drone at given times as JSON lines.

Angles on the command line are in degrees; mission files hold radians.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from swarmd.core.generators import (
    THESIS_ALTITUDE,
    THESIS_PERIOD,
    THESIS_RADIUS,
    CircleSpec,
    circle_segments,
    max_radial_error,
    sample_dense,
    thesis_circles,
    thesis_preset,
    waypoints,
)
from swarmd.core.mission import DronePlan, Mission, load_mission, mission_to_dict, mission_to_toml
from swarmd.core.trajectory import Trajectory
from swarmd.errors import SwarmdError

DEFAULT_DT = 0.02
_CHUNK = 2048  # time samples per vectorised batch in `check`
_CIRCLE_GEOMETRY = ("center", "radius", "altitude", "period", "direction", "start_angle",
                    "yaw_mode", "yaw", "ease", "revolutions", "id")


class TrajInputError(SwarmdError):
    """Bad input to a ``swarmd traj`` command (waypoint file, option values, output file)."""


# --------------------------------------------------------------------------------------------
# argument parsing


def _floats(text: str, counts: Sequence[int], what: str) -> tuple[float, ...]:
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers, got {text!r}") from None
    if len(values) not in counts:
        raise argparse.ArgumentTypeError(
            f"{what}: expected {' or '.join(map(str, counts))} comma-separated numbers, "
            f"got {text!r}")
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what}: not finite: {text!r}")
    return values


def _center(text: str) -> tuple[float, float]:
    x, y = _floats(text, (2,), "--center")
    return (x, y)


def _point(text: str) -> tuple[float, ...]:
    return _floats(text, (4, 5), "--point")


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return v


def add_parser(subparsers: Any) -> None:
    """Add ``traj`` and its sub-commands to the ``swarmd`` parser."""
    traj = subparsers.add_parser("traj", help="make and inspect mission trajectories",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = traj.add_subparsers(dest="traj_command", metavar="SUBCOMMAND", required=True)

    c = sub.add_parser("circle", help="write a circle mission (or the thesis preset)")
    c.add_argument("-o", "--output", help="mission file to write (default: stdout)")
    c.add_argument("--preset", choices=("thesis",),
                   help="the thesis's chapter-4 mission (ignores the geometry options)")
    c.add_argument("--drones", type=_count, default=None,
                   help="number of drones for --preset (default 2)")
    # geometry: None marks "not given", so --preset can refuse them
    c.add_argument("--center", type=_center, default=None, metavar="X,Y",
                   help="centre in metres (default 0,0)")
    c.add_argument("--radius", type=_positive, default=None,
                   help=f"metres (default {THESIS_RADIUS:g})")
    c.add_argument("--altitude", type=_finite, default=None,
                   help=f"z in metres, ENU up (default {THESIS_ALTITUDE:g})")
    c.add_argument("--period", type=_positive, default=None,
                   help=f"seconds per revolution at cruise speed (default {THESIS_PERIOD:g})")
    c.add_argument("--direction", choices=("cw", "ccw"), default=None,
                   help="seen from above (default ccw)")
    c.add_argument("--start-angle", type=_finite, default=None, metavar="DEG",
                   help="0 = east (+x), 90 = top (+y) (default 90)")
    c.add_argument("--yaw-mode", choices=("constant", "tangent", "center"), default=None,
                   help="default constant")
    c.add_argument("--yaw", type=_finite, default=None, metavar="DEG",
                   help="yaw for --yaw-mode constant, from east counter-clockwise (default 0)")
    c.add_argument("--ease", type=_finite, default=None, metavar="S",
                   help="seconds of ease-in and of ease-out (default 0); adds S to T_d")
    c.add_argument("--revolutions", type=_positive, default=None, help="default 1")
    c.add_argument("--id", default=None, help="drone id (default drone1)")
    c.set_defaults(func=cmd_circle)

    w = sub.add_parser("waypoints", help="write a C2 mission through timed waypoints")
    w.add_argument("-o", "--output", help="mission file to write (default: stdout)")
    w.add_argument("--csv", type=Path, help="waypoint file with header row t,x,y,z[,yaw]")
    w.add_argument("--point", type=_point, action="append", metavar="T,X,Y,Z[,YAW]",
                   help="one waypoint (repeat); YAW in degrees")
    w.add_argument("--yaw-unit", choices=("deg", "rad"), default="deg",
                   help="unit of the yaw column/field (default deg)")
    w.add_argument("--frame", choices=("ENU", "NED"), default="ENU",
                   help="frame the waypoints are given in (default ENU)")
    w.add_argument("--id", default="drone1", help="drone id (default drone1)")
    w.set_defaults(func=cmd_waypoints)

    k = sub.add_parser("check", help="validate a mission and report speeds and separations")
    k.add_argument("file", type=Path)
    k.add_argument("--max-speed", type=_positive, help="m/s; exit 1 if exceeded")
    k.add_argument("--max-accel", type=_positive, help="m/s^2; exit 1 if exceeded")
    k.add_argument("--min-separation", type=_positive,
                   help="metres; exit 1 if two drones come closer")
    k.add_argument("--dt", type=_positive, default=DEFAULT_DT,
                   help=f"sampling step in seconds (default {DEFAULT_DT:g})")
    k.add_argument("--json", action="store_true", help="print one JSON document")
    k.set_defaults(func=cmd_check)

    s = sub.add_parser("sample", help="print one drone's planned state at given times")
    s.add_argument("file", type=Path)
    s.add_argument("--drone", required=True, help="drone id")
    s.add_argument("--t", type=_finite, action="append", required=True, metavar="T",
                   help="planning time in seconds (repeat)")
    s.set_defaults(func=cmd_sample)


# --------------------------------------------------------------------------------------------
# writing missions


def _write_mission(mission: Mission, output: str | None) -> None:
    if output is None or output == "-":
        sys.stdout.write(mission_to_toml(mission))
        return
    path = Path(output)
    if path.suffix.lower() == ".json":
        text = json.dumps(mission_to_dict(mission), indent=1) + "\n"
    else:
        text = mission_to_toml(mission)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise TrajInputError(f"{path}: cannot write: {exc.strerror or exc}") from exc


def cmd_circle(args: argparse.Namespace) -> int:
    """``traj circle``: write a circle (or the thesis preset) and report the radial error."""
    if args.preset is not None:
        given = [name for name in _CIRCLE_GEOMETRY if getattr(args, name) is not None]
        if given:
            opts = ", ".join("--" + n.replace("_", "-") for n in given)
            raise TrajInputError(f"--preset {args.preset} fixes the geometry; drop {opts}")
        drones = 2 if args.drones is None else args.drones
        specs = thesis_circles(drones)
        mission = thesis_preset(drones)
    else:
        if args.drones is not None:
            raise TrajInputError("--drones needs --preset")
        spec = CircleSpec(
            center=args.center if args.center is not None else (0.0, 0.0),
            radius=args.radius if args.radius is not None else THESIS_RADIUS,
            altitude=args.altitude if args.altitude is not None else THESIS_ALTITUDE,
            period=args.period if args.period is not None else THESIS_PERIOD,
            direction=args.direction or "ccw",
            start_angle=math.radians(90.0 if args.start_angle is None else args.start_angle),
            yaw_mode=args.yaw_mode or "constant",
            yaw=math.radians(args.yaw or 0.0),
            ease=args.ease if args.ease is not None else 0.0,
            revolutions=args.revolutions if args.revolutions is not None else 1.0,
        )
        did = args.id if args.id is not None else "drone1"
        _check_id(did)
        specs = [(did, spec)]
        mission = Mission(
            frame="ENU", drones=(DronePlan(did, Trajectory(circle_segments(spec))),),
            name="circle",
            description=(f"circle r={spec.radius:g} m at ({spec.center[0]:g}, "
                         f"{spec.center[1]:g}), z={spec.altitude:g} m, {spec.direction}, "
                         f"period {spec.period:g} s, ease {spec.ease:g} s"))
    _write_mission(mission, args.output)
    for (did, spec), plan in zip(specs, mission.drones, strict=True):
        err = max_radial_error(plan.segments, spec.center, spec.radius)
        print(f"{did}: max radial error {err * 1e3:.4f} mm over {len(plan.segments)} segments, "
              f"T_d {plan.trajectory.duration:g} s", file=sys.stderr)
    return 0


def _check_id(did: str) -> None:
    if not did or len(did) > 64:
        raise TrajInputError(f"--id: expected 1..64 characters, got {did!r}")


def _read_csv(path: Path) -> list[tuple[float, ...]]:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajInputError(f"{path}: cannot read: {exc}") from exc
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows:
        raise TrajInputError(f"{path}: empty; expected a header row t,x,y,z[,yaw]")
    header = [c.strip().lower() for c in rows[0]]
    if header not in (["t", "x", "y", "z"], ["t", "x", "y", "z", "yaw"]):
        raise TrajInputError(f"{path}: line 1: header must be t,x,y,z or t,x,y,z,yaw, "
                             f"got {','.join(rows[0])!r}")
    out = []
    for n, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise TrajInputError(f"{path}: row {n}: expected {len(header)} columns, "
                                 f"got {len(row)}")
        try:
            values = tuple(float(c) for c in row)
        except ValueError:
            raise TrajInputError(f"{path}: row {n}: not a number in {row!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise TrajInputError(f"{path}: row {n}: not finite: {row!r}")
        out.append(values)
    return out


def cmd_waypoints(args: argparse.Namespace) -> int:
    """``traj waypoints``: write a C2 trajectory through timed waypoints."""
    if (args.csv is None) == (args.point is None):
        raise TrajInputError("give either --csv FILE or one or more --point")
    _check_id(args.id)
    rows = _read_csv(args.csv) if args.csv is not None else [tuple(p) for p in args.point]
    if len({len(r) for r in rows}) > 1:
        raise TrajInputError("every --point needs the same fields: T,X,Y,Z or T,X,Y,Z,YAW")
    if len(rows) < 2:
        raise TrajInputError(f"need at least 2 waypoints, got {len(rows)}")
    times = [r[0] for r in rows]
    scale = math.pi / 180.0 if args.yaw_unit == "deg" else 1.0
    points = [(r[1], r[2], r[3], r[4] * scale) if len(r) == 5 else (r[1], r[2], r[3])
              for r in rows]
    segs = waypoints(times, points)
    mission = Mission(frame=args.frame, drones=(DronePlan(args.id, Trajectory(segs)),),
                      name="waypoints",
                      description=f"{len(rows)} waypoints from t={times[0]:g} s "
                                  f"to t={times[-1]:g} s")
    _write_mission(mission, args.output)
    return 0


# --------------------------------------------------------------------------------------------
# check


@dataclass
class DroneReport:
    """Per-drone figures of ``traj check``."""

    id: str
    duration: float
    max_speed: float = 0.0
    max_speed_t: float = 0.0
    max_accel: float = 0.0
    max_accel_t: float = 0.0
    speed_exceeded_t: float | None = None
    accel_exceeded_t: float | None = None


@dataclass
class PairReport:
    """Closest approach of one pair of drones."""

    a: str
    b: str
    min_separation: float = math.inf
    t: float = 0.0
    below_t: float | None = None


@dataclass
class CheckReport:
    """Everything ``traj check`` found, and which limits were broken."""

    file: str
    frame: str
    duration: float
    dt: float
    drones: list[DroneReport]
    pairs: list[PairReport]
    violations: list[dict[str, Any]] = field(default_factory=list)

    @property
    def closest(self) -> PairReport | None:
        return min(self.pairs, key=lambda p: p.min_separation) if self.pairs else None


def _refine_min_distance(ta: Trajectory, tb: Trajectory, lo: float, hi: float
                         ) -> tuple[float, float]:
    """Golden-section search for the closest approach of two trajectories in [lo, hi]."""
    def dist(t: float) -> float:
        a, b = ta.posvel(t), tb.posvel(t)
        return math.dist((a.x, a.y, a.z), (b.x, b.y, b.z))

    g = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = dist(x1), dist(x2)
    for _ in range(40):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = dist(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = dist(x2)
    return (f1, x1) if f1 <= f2 else (f2, x2)


def check_mission(mission: Mission, source: str, dt: float = DEFAULT_DT,
                  max_speed: float | None = None, max_accel: float | None = None,
                  min_separation: float | None = None) -> CheckReport:
    """Sample every drone every ``dt`` seconds (numpy, in chunks) and compare with limits."""
    trajs = [d.trajectory for d in mission.drones]
    total = mission.duration
    n_steps = max(1, math.ceil(total / dt - 1e-9))
    grid = np.linspace(0.0, total, n_steps + 1)
    drones = [DroneReport(d.id, d.trajectory.duration) for d in mission.drones]
    n = len(drones)
    pairs = [PairReport(drones[i].id, drones[j].id) for i in range(n) for j in range(i + 1, n)]
    pair_index = [(i, j) for i in range(n) for j in range(i + 1, n)]
    pair_k = np.full(len(pairs), -1)
    pair_min = np.full(len(pairs), np.inf)
    for start in range(0, grid.size, _CHUNK):
        t = grid[start:start + _CHUNK]
        s = sample_dense(trajs, t)
        speed = np.linalg.norm(s.vel, axis=-1)  # (D, T)
        accel = np.linalg.norm(s.acc, axis=-1)
        for d, rep in enumerate(drones):
            k = int(np.argmax(speed[d]))
            if speed[d, k] > rep.max_speed:
                rep.max_speed, rep.max_speed_t = float(speed[d, k]), float(t[k])
            k = int(np.argmax(accel[d]))
            if accel[d, k] > rep.max_accel:
                rep.max_accel, rep.max_accel_t = float(accel[d, k]), float(t[k])
            if max_speed is not None and rep.speed_exceeded_t is None:
                over = np.flatnonzero(speed[d] > max_speed)
                if over.size:
                    rep.speed_exceeded_t = float(t[over[0]])
            if max_accel is not None and rep.accel_exceeded_t is None:
                over = np.flatnonzero(accel[d] > max_accel)
                if over.size:
                    rep.accel_exceeded_t = float(t[over[0]])
        p = 0
        for i in range(n - 1):
            dist = np.linalg.norm(s.pos[i + 1:] - s.pos[i], axis=-1)  # (n-i-1, T)
            k_min = np.argmin(dist, axis=1)
            for r in range(dist.shape[0]):
                v = float(dist[r, k_min[r]])
                if v < pair_min[p + r]:
                    pair_min[p + r] = v
                    pair_k[p + r] = start + int(k_min[r])
                if min_separation is not None and pairs[p + r].below_t is None:
                    under = np.flatnonzero(dist[r] < min_separation)
                    if under.size:
                        pairs[p + r].below_t = float(t[under[0]])
            p += dist.shape[0]
    for q, ((i, j), rep_p) in enumerate(zip(pair_index, pairs, strict=True)):
        k = int(pair_k[q])
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        v, tv = _refine_min_distance(trajs[i], trajs[j], float(lo), float(hi))
        if v < pair_min[q]:
            rep_p.min_separation, rep_p.t = v, tv
        else:
            rep_p.min_separation, rep_p.t = float(pair_min[q]), float(grid[k])
        if min_separation is not None and rep_p.below_t is None and v < min_separation:
            rep_p.below_t = tv
    report = CheckReport(source, mission.frame, total, dt, drones, pairs)
    for rep in drones:
        if max_speed is not None and rep.speed_exceeded_t is not None:
            report.violations.append({
                "kind": "max_speed", "drone": rep.id, "t": rep.speed_exceeded_t,
                "value": rep.max_speed, "value_t": rep.max_speed_t, "limit": max_speed})
        if max_accel is not None and rep.accel_exceeded_t is not None:
            report.violations.append({
                "kind": "max_accel", "drone": rep.id, "t": rep.accel_exceeded_t,
                "value": rep.max_accel, "value_t": rep.max_accel_t, "limit": max_accel})
    for rep_p in pairs:
        if min_separation is not None and rep_p.below_t is not None:
            report.violations.append({
                "kind": "min_separation", "pair": [rep_p.a, rep_p.b], "t": rep_p.below_t,
                "value": rep_p.min_separation, "value_t": rep_p.t, "limit": min_separation})
    return report


def _violation_text(v: dict[str, Any]) -> str:
    if v["kind"] == "min_separation":
        a, b = v["pair"]
        return (f"drones {a} and {b} come closer than --min-separation {v['limit']:g} m from "
                f"t={v['t']:.2f} s (closest {v['value']:.4f} m at t={v['value_t']:.2f} s)")
    what, unit = ("speed", "m/s") if v["kind"] == "max_speed" else ("acceleration", "m/s^2")
    opt = "--max-speed" if v["kind"] == "max_speed" else "--max-accel"
    return (f"drone {v['drone']} exceeds {opt} {v['limit']:g} {unit} from t={v['t']:.2f} s "
            f"(max {what} {v['value']:.4f} {unit} at t={v['value_t']:.2f} s)")


def _report_dict(r: CheckReport) -> dict[str, Any]:
    closest = r.closest
    return {
        "file": r.file, "frame": r.frame, "duration": r.duration, "dt": r.dt,
        "drones": [{"id": d.id, "duration": d.duration, "max_speed": d.max_speed,
                    "max_speed_t": d.max_speed_t, "max_accel": d.max_accel,
                    "max_accel_t": d.max_accel_t} for d in r.drones],
        "pairs": [{"a": p.a, "b": p.b, "min_separation": p.min_separation, "t": p.t}
                  for p in r.pairs],
        "min_separation": (None if closest is None else
                           {"a": closest.a, "b": closest.b,
                            "min_separation": closest.min_separation, "t": closest.t}),
        "violations": r.violations,
        "ok": not r.violations,
    }


def _print_report(r: CheckReport) -> None:
    out = sys.stdout
    print(f"{r.file}: frame {r.frame}, {len(r.drones)} drone(s), T_d {r.duration:.3f} s, "
          f"sampled every {r.dt:g} s", file=out)
    w = max(5, *(len(d.id) for d in r.drones))
    print(f"{'drone':<{w}}  {'T_d [s]':>9}  {'max speed [m/s]':>16}  {'at t [s]':>8}  "
          f"{'max accel [m/s^2]':>18}  {'at t [s]':>8}", file=out)
    for d in r.drones:
        print(f"{d.id:<{w}}  {d.duration:9.3f}  {d.max_speed:16.4f}  {d.max_speed_t:8.2f}  "
              f"{d.max_accel:18.4f}  {d.max_accel_t:8.2f}", file=out)
    if r.pairs:
        print("closest approach per pair:", file=out)
        for p in r.pairs:
            print(f"  {p.a} - {p.b}: {p.min_separation:.4f} m at t={p.t:.2f} s", file=out)
        c = r.closest
        assert c is not None
        print(f"minimum separation: {c.min_separation:.4f} m ({c.a} - {c.b} at t={c.t:.2f} s)",
              file=out)
    for v in r.violations:
        print("FAIL: " + _violation_text(v), file=out)
    print("OK" if not r.violations else f"{len(r.violations)} limit(s) broken", file=out)


def cmd_check(args: argparse.Namespace) -> int:
    """``traj check``: validate, report, and exit 1 if a given limit is broken."""
    mission = load_mission(args.file)
    report = check_mission(mission, str(args.file), dt=args.dt, max_speed=args.max_speed,
                           max_accel=args.max_accel, min_separation=args.min_separation)
    if args.json:
        print(json.dumps(_report_dict(report)))
    else:
        _print_report(report)
    return 1 if report.violations else 0


# --------------------------------------------------------------------------------------------
# sample

_SAMPLE_KEYS = ("t", "x", "y", "z", "yaw", "vx", "vy", "vz", "yaw_rate", "ax", "ay", "az")


def cmd_sample(args: argparse.Namespace) -> int:
    """``traj sample``: one JSON line per requested time, in the file's frame."""
    mission = load_mission(args.file)
    traj = mission.drone(args.drone).trajectory
    for t in args.t:
        s = traj.sample(t)._asdict()
        print(json.dumps({k: s[k] for k in _SAMPLE_KEYS}))
    return 0
