"""Setpoint bounds: every setpoint goes through :func:`bound_setpoint` before the vehicle.

Two limits, both in the mission's frame: a geofence box (the position is clamped into it) and a
maximum step from the current pose (the position is pulled back towards the vehicle so it is at
most ``max_step_m`` away). The velocity feed-forward is capped to ``max_speed`` and zeroed along
any fence face the position was clamped to. The result says whether it was bounded and why, so
the recorder can mark it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple


@dataclass(frozen=True, slots=True)
class Fence:
    """An axis-aligned box (min, max per axis) and step/speed limits; inf disables a limit."""

    lo: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    hi: tuple[float, float, float] = (math.inf, math.inf, math.inf)
    max_step_m: float = math.inf
    max_speed: float = math.inf

    def __post_init__(self) -> None:
        for a, b in zip(self.lo, self.hi, strict=True):
            if not a <= b:
                raise ValueError(f"geofence min {self.lo} must not exceed max {self.hi}")
        if not self.max_step_m > 0.0 or not self.max_speed > 0.0:
            raise ValueError("max_step_m and max_speed must be > 0")

    def contains(self, x: float, y: float, z: float) -> bool:
        lo, hi = self.lo, self.hi
        return lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]


class Bounded(NamedTuple):
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    bounded: bool
    reason: str


def bound_setpoint(x: float, y: float, z: float, vx: float, vy: float, vz: float,
                   fence: Fence, pose: tuple[float, float, float] | None) -> Bounded:
    """Clamp a setpoint to the fence, the step limit around ``pose``, and the speed cap."""
    reasons = []
    p = [x, y, z]
    v = [vx, vy, vz]
    for k in range(3):
        if p[k] < fence.lo[k]:
            p[k] = fence.lo[k]
            if v[k] < 0.0:
                v[k] = 0.0
            reasons.append("fence")
        elif p[k] > fence.hi[k]:
            p[k] = fence.hi[k]
            if v[k] > 0.0:
                v[k] = 0.0
            reasons.append("fence")
    if pose is not None and math.isfinite(fence.max_step_m):
        dx, dy, dz = p[0] - pose[0], p[1] - pose[1], p[2] - pose[2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d > fence.max_step_m:
            s = fence.max_step_m / d
            p = [pose[0] + dx * s, pose[1] + dy * s, pose[2] + dz * s]
            reasons.append("step")
    sp = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if sp > fence.max_speed:
        s = fence.max_speed / sp
        v = [v[0] * s, v[1] * s, v[2] * s]
        reasons.append("speed")
    if not reasons:
        return Bounded(x, y, z, vx, vy, vz, False, "")
    return Bounded(p[0], p[1], p[2], v[0], v[1], v[2], True,
                   ",".join(dict.fromkeys(reasons)))
