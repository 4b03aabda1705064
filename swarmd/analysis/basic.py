"""Coordination error across drones from their MCAP files (the demo's summary).

Each daemon records its tick state on ``/tick`` with the wall-clock log time. The coordination
error at time t is max |gamma_i - gamma_j| over the drones present at t (recording, and with a
tick within half a second), computed on a common 20 Hz grid with linear interpolation.
"""

from __future__ import annotations

from bisect import bisect_left
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from swarmd.recorder import read_messages

GRID_S = 0.05
PRESENT_GAP_S = 0.5


def gamma_series(path: Path, since_wall: float) -> tuple[list[float], list[float], bool]:
    """(wall times, gammas) of the /tick channel from ``since_wall`` on; and truncation."""
    ts: list[float] = []
    gs: list[float] = []
    stream = read_messages(path)
    for channel, t_ns, msg in stream:
        if channel != "/tick":
            continue
        t = t_ns / 1e9
        if t < since_wall:
            continue
        ts.append(t)
        gs.append(float(msg["gamma"]))
    return ts, gs, stream.truncated


def _interp(ts: Sequence[float], gs: Sequence[float], t: float) -> float | None:
    if not ts or t < ts[0] - PRESENT_GAP_S or t > ts[-1] + PRESENT_GAP_S:
        return None
    k = bisect_left(ts, t)
    if k <= 0:
        return gs[0]
    if k >= len(ts):
        return gs[-1]
    t0, t1 = ts[k - 1], ts[k]
    if t1 - t0 > PRESENT_GAP_S:
        return None
    u = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    return gs[k - 1] + u * (gs[k] - gs[k - 1])


def coordination_from_files(files: Mapping[str, Path], since_wall: float) -> dict[str, Any]:
    """Max and final coordination error over the drones' files, from ``since_wall`` on."""
    series = {d: gamma_series(p, since_wall) for d, p in files.items() if p.exists()}
    out = coordination_error({d: (s[0], s[1]) for d, s in series.items()}, since_wall)
    out["truncated"] = [d for d, s in series.items() if s[2]]
    return out


def coordination_error(series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                       since_wall: float) -> dict[str, Any]:
    """Coordination error on a GRID_S grid from (wall times, gammas) per drone (times rise).

    ``times`` in the result are relative to ``since_wall``; a drone counts at a grid time when
    it has ticks within PRESENT_GAP_S around it.
    """
    ends = [s[0][-1] for s in series.values() if len(s[0])]
    if not ends:
        return {"max_coordination_error_s": 0.0, "final_coordination_error_s": 0.0,
                "times": [], "errors": []}
    t_end = max(ends)
    lists = [(list(ts), list(gs)) for ts, gs in series.values() if len(ts)]
    times: list[float] = []
    errors: list[float] = []
    k = 0
    t = since_wall
    while t <= t_end:
        vals = [v for ts, gs in lists if (v := _interp(ts, gs, t)) is not None]
        if len(vals) >= 2:
            times.append(t - since_wall)
            errors.append(max(vals) - min(vals))
        k += 1
        t = since_wall + k * GRID_S
    return {
        "max_coordination_error_s": max(errors, default=0.0),
        "final_coordination_error_s": errors[-1] if errors else 0.0,
        "times": times, "errors": errors,
    }
