"""The batch simulator behind ``swarmd sim``: N agents stepping the core law, no I/O.

Deterministic: agents tick at a fixed rate, each with its own phase within the tick (ticks of
different drones are not in phase on real vehicles, and that matters: ALGORITHM.md section 3).
A published gamma reaches the neighbours' tables at once (no network delay). Vehicles are the
model of :mod:`swarmd.sim.vehicle`, advanced in sub-steps for all agents at once with numpy.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from swarmd.core.law import Gains, LawState, initial_state, step
from swarmd.core.mission import Mission
from swarmd.core.neighbours import NeighbourTable
from swarmd.errors import SwarmdError

from .vehicle import Disturbance, DisturbanceDriver, VehicleModel, VehicleParams

SCENARIOS = ("nominal", "stop", "reverse")


def scenario_disturbance(name: str, start: float = 11.0, duration: float | None = None
                         ) -> Disturbance | None:
    """The thesis's disturbance of drone 1 for a scenario name (None for nominal).

    stop: held from 11 s for 8 s (default). reverse: from 11 s driven back along its path and
    forward again, back where it began at 26 s (thesis figure 4.9).
    """
    if name == "nominal":
        return None
    if name == "stop":
        return Disturbance("stop", start, 8.0 if duration is None else duration)
    if name == "reverse":
        return Disturbance("reverse", start, 15.0 if duration is None else duration)
    raise SwarmdError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")


def topology_edges(kind: str | Sequence[tuple[int, int]], n: int) -> list[list[int]]:
    """Neighbour lists for a complete graph, a ring, or an explicit undirected edge list."""
    nbrs: list[set[int]] = [set() for _ in range(n)]
    if kind == "complete":
        for i in range(n):
            nbrs[i] = {j for j in range(n) if j != i}
    elif kind == "ring":
        for i in range(n):
            if n > 1:
                nbrs[i] = {(i - 1) % n, (i + 1) % n} - {i}
    elif isinstance(kind, str):
        raise SwarmdError(f"unknown topology {kind!r} (known: complete, ring, or an edge list)")
    else:
        for a, b in kind:
            if not (0 <= a < n and 0 <= b < n) or a == b:
                raise SwarmdError(f"bad edge ({a}, {b}) for {n} drones")
            nbrs[a].add(b)
            nbrs[b].add(a)
    return [sorted(s) for s in nbrs]


@dataclass
class SimConfig:
    """One batch run: mission, law, rates, topology, disturbance."""

    mission: Mission
    gains: Gains = field(default_factory=Gains)
    rate_hz: float = 20.0
    consensus: bool = True
    topology: str | Sequence[tuple[int, int]] = "complete"
    disturbance: Disturbance | None = None
    disturbed: int = 0
    expiry_s: float = 0.5
    predict: bool = False
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    substeps: int = 5
    lead_ticks: float = 0.5  # setpoint lead, in ticks (see law.step)
    t_max: float | None = None
    drones: int | None = None  # use only the first N drones of the mission


@dataclass
class SimResult:
    """What ``swarmd sim --json`` prints, plus the gamma history for tests."""

    drones: list[str]
    arrival_s: dict[str, float | None]
    arrival_spread_s: float | None
    max_coordination_error_s: float
    final_coordination_error_s: float
    planned_duration_s: float
    times: list[float]
    gammas: list[list[float]]  # per sample, per drone
    positions: list[list[tuple[float, float, float]]]
    steps: int

    def summary(self) -> dict[str, object]:
        return {
            "drones": self.drones,
            "planned_duration_s": self.planned_duration_s,
            "arrival_s": self.arrival_s,
            "arrival_spread_s": self.arrival_spread_s,
            "max_coordination_error_s": self.max_coordination_error_s,
            "final_coordination_error_s": self.final_coordination_error_s,
            "steps": self.steps,
        }

    def gamma_of(self, k: int) -> list[float]:
        return [g[k] for g in self.gammas]


def run(cfg: SimConfig, trace: IO[str] | None = None) -> SimResult:
    """Run one batch simulation to the end of the mission (or ``t_max``)."""
    plans = list(cfg.mission.drones)
    if cfg.drones is not None:
        if cfg.drones > len(plans):
            raise SwarmdError(f"--drones {cfg.drones}: the mission has only {len(plans)} drones")
        plans = plans[: cfg.drones]
    n = len(plans)
    if not cfg.rate_hz > 0:
        raise SwarmdError(f"rate must be > 0 Hz, got {cfg.rate_hz!r}")
    trajs = [p.trajectory for p in plans]
    ids = [p.id for p in plans]
    nbrs = topology_edges(cfg.topology, n)
    dt = 1.0 / cfg.rate_hz
    m = max(1, cfg.substeps)
    h = dt / m
    # each agent ticks on one sub-step of the tick period, spread over the period
    phase = [(i * m) // n % m for i in range(n)]
    by_phase: list[list[int]] = [[] for _ in range(m)]
    for i, ph in enumerate(phase):
        by_phase[ph].append(i)

    start = np.array([[t.start.x, t.start.y, t.start.z] for t in trajs])
    model = VehicleModel(start, cfg.vehicle)
    model.yaw[:] = [t.start.yaw for t in trajs]
    driver = DisturbanceDriver(cfg.disturbance, cfg.disturbed) if cfg.disturbance else None
    if driver is not None and not 0 <= cfg.disturbed < n:
        raise SwarmdError(f"disturbed drone index {cfg.disturbed} out of range")

    tables = [NeighbourTable(cfg.expiry_s, predict=cfg.predict) for _ in range(n)]
    states: list[LawState] = [initial_state(cfg.gains) for _ in range(n)]
    last_tick = [0.0] * n
    ticked = [False] * n
    seq = [0] * n
    arrival: list[float | None] = [None] * n
    gains = cfg.gains
    use_nb = cfg.consensus
    lead = cfg.lead_ticks * dt
    t_plan = max(t.duration for t in trajs)
    extra = cfg.disturbance.duration if cfg.disturbance else 0.0
    t_max = cfg.t_max if cfg.t_max is not None else 2.0 * t_plan + extra + 30.0
    writer = csv.writer(trace) if trace is not None else None
    if writer is not None:
        writer.writerow(["t", "drone", "gamma", "gamma_dot", "x", "y", "z",
                         "x_ref", "y_ref", "z_ref"])

    times: list[float] = []
    gamma_hist: list[list[float]] = []
    pos_hist: list[list[tuple[float, float, float]]] = []
    max_err = 0.0
    steps = 0
    k = 0
    n_sub = 0
    while True:
        t_tick = k * dt
        if t_tick > t_max:
            break
        for sub in range(m):
            t = t_tick + sub * h
            for i in by_phase[sub]:
                st = states[i]
                if arrival[i] is not None:
                    continue
                step_dt = t - last_tick[i] if ticked[i] else 0.0
                gammas, _events = tables[i].collect(t)
                p = model.p[i]
                r = step(trajs[i], st, gains, step_dt, float(p[0]), float(p[1]), float(p[2]),
                         gammas, use_nb, lead)
                states[i] = r.state
                last_tick[i] = t
                ticked[i] = True
                steps += 1
                model.set_setpoint(i, r.x, r.y, r.z, r.yaw, r.vx, r.vy, r.vz)
                if writer is not None:
                    writer.writerow([f"{t:.4f}", ids[i], f"{r.state.gamma:.6f}",
                                     f"{r.state.gamma_dot:.6f}", f"{p[0]:.5f}", f"{p[1]:.5f}",
                                     f"{p[2]:.5f}", f"{r.x:.5f}", f"{r.y:.5f}", f"{r.z:.5f}"])
                if r.done:
                    arrival[i] = t
                elif use_nb:
                    seq[i] += 1
                    g, gd = r.state.gamma, r.state.gamma_dot
                    for j in nbrs[i]:
                        tables[j].update(ids[i], 1, seq[i], g, gd, t)
            model.substep(h)
            n_sub += 1
            if driver is not None:
                driver.apply(model, t + h)
        k += 1
        gam = [s.gamma for s in states]
        err = max(gam) - min(gam)
        if err > max_err:
            max_err = err
        times.append(k * dt)
        gamma_hist.append(gam)
        if n <= 50:
            pos_hist.append([(float(q[0]), float(q[1]), float(q[2])) for q in model.p])
        if all(a is not None for a in arrival):
            break

    arr = {ids[i]: arrival[i] for i in range(n)}
    done = [a for a in arrival if a is not None]
    spread = (max(done) - min(done)) if len(done) == n else None
    final = gamma_hist[-1] if gamma_hist else [0.0]
    return SimResult(
        drones=ids, arrival_s=arr, arrival_spread_s=spread,
        max_coordination_error_s=max_err,
        final_coordination_error_s=max(final) - min(final),
        planned_duration_s=t_plan, times=times, gammas=gamma_hist, positions=pos_hist,
        steps=steps,
    )


def write_trace(cfg: SimConfig, path: Path) -> SimResult:
    """Run with a CSV trace written to ``path``."""
    with path.open("w", newline="") as f:
        return run(cfg, f)
