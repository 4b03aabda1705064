"""A simple multirotor model standing in for the autopilot, and the thesis's disturbances.

The model is a position controller with velocity feed-forward feeding a first-order velocity
response, with bounded speed and acceleration, so the vehicle lags its setpoint as a real
multirotor does:

    v_cmd = v_ff + kp (p_sp - p),  |v_cmd| <= v_max
    a     = (v_cmd - v) / tau_v,   |a| <= a_max
    v += a h;  p += v h            (sub-steps of h seconds)

It is vectorised over vehicles (arrays of shape (N, 3)) so one code path serves the batch
simulator (N agents) and the daemon's ``sim://`` plugin (N = 1). Disturbances override the
position of one vehicle for a while: ``stop`` holds it where it is, ``reverse`` drives it back
along the path it has flown and then forward again so that it is back where the disturbance
began when the disturbance ends (thesis chapter 4), ``push`` moves it by a fixed offset at once.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Model parameters: position gain (1/s), velocity time constant (s), speed and accel caps."""

    kp: float = 1.5
    tau_v: float = 0.25
    v_max: float = 3.0
    a_max: float = 4.0
    substep_s: float = 0.01

    def __post_init__(self) -> None:
        for name in ("kp", "tau_v", "v_max", "a_max", "substep_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"vehicle {name} must be a finite number > 0, got {v!r}")


def _clip_norm(v: Array, limit: float) -> Array:
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    scale = np.minimum(1.0, limit / np.maximum(n, 1e-12))
    out: Array = v * scale[:, None]
    return out


class VehicleModel:
    """N vehicles; ``setpoint`` rows are held between calls of ``advance``."""

    def __init__(self, start: Array, params: VehicleParams | None = None) -> None:
        self.params = params or VehicleParams()
        self.p: Array = np.array(start, dtype=float).reshape(-1, 3).copy()
        self.v: Array = np.zeros_like(self.p)
        self.sp: Array = self.p.copy()
        self.vff: Array = np.zeros_like(self.p)
        self.yaw: Array = np.zeros(len(self.p))
        self.yaw_sp: Array = np.zeros(len(self.p))

    def set_setpoint(self, i: int, x: float, y: float, z: float, yaw: float,
                     vx: float, vy: float, vz: float) -> None:
        sp = self.sp[i]
        sp[0] = x
        sp[1] = y
        sp[2] = z
        vf = self.vff[i]
        vf[0] = vx
        vf[1] = vy
        vf[2] = vz
        self.yaw_sp[i] = yaw

    def substep(self, h: float) -> None:
        """Advance every vehicle by ``h`` seconds."""
        if len(self.p) == 1:
            self._substep_one(h)
            return
        prm = self.params
        v_cmd = _clip_norm(self.vff + prm.kp * (self.sp - self.p), prm.v_max)
        acc = _clip_norm((v_cmd - self.v) / prm.tau_v, prm.a_max)
        self.v += acc * h
        self.p += self.v * h
        # yaw: first order towards the setpoint along the shortest way
        err = np.arctan2(np.sin(self.yaw_sp - self.yaw), np.cos(self.yaw_sp - self.yaw))
        self.yaw += err * min(1.0, h / prm.tau_v)

    def _substep_one(self, h: float) -> None:
        """The same model for a single vehicle on plain floats (numpy costs ~40 us here)."""
        prm = self.params
        p, v, sp, vf = self.p[0], self.v[0], self.sp[0], self.vff[0]
        px, py, pz = float(p[0]), float(p[1]), float(p[2])
        vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
        cx = float(vf[0]) + prm.kp * (float(sp[0]) - px)
        cy = float(vf[1]) + prm.kp * (float(sp[1]) - py)
        cz = float(vf[2]) + prm.kp * (float(sp[2]) - pz)
        n = math.sqrt(cx * cx + cy * cy + cz * cz)
        if n > prm.v_max:
            s = prm.v_max / n
            cx, cy, cz = cx * s, cy * s, cz * s
        ax, ay, az = (cx - vx) / prm.tau_v, (cy - vy) / prm.tau_v, (cz - vz) / prm.tau_v
        n = math.sqrt(ax * ax + ay * ay + az * az)
        if n > prm.a_max:
            s = prm.a_max / n
            ax, ay, az = ax * s, ay * s, az * s
        vx, vy, vz = vx + ax * h, vy + ay * h, vz + az * h
        v[0], v[1], v[2] = vx, vy, vz
        p[0], p[1], p[2] = px + vx * h, py + vy * h, pz + vz * h
        yaw = float(self.yaw[0])
        d = float(self.yaw_sp[0]) - yaw
        err = math.atan2(math.sin(d), math.cos(d))
        self.yaw[0] = yaw + err * min(1.0, h / prm.tau_v)

    def advance(self, duration: float) -> None:
        """Advance by ``duration`` seconds in sub-steps of at most ``params.substep_s``."""
        if duration <= 0.0:
            return
        n = max(1, math.ceil(duration / self.params.substep_s - 1e-9))
        h = duration / n
        for _ in range(n):
            self.substep(h)

    def force(self, i: int, pos: tuple[float, float, float], vel: tuple[float, float, float]
              ) -> None:
        """Override vehicle ``i``'s state (a disturbance)."""
        self.p[i] = pos
        self.v[i] = vel


class PathHistory:
    """Positions of one vehicle over time, for driving it back along the path it flew."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.p: list[tuple[float, float, float]] = []

    def add(self, t: float, p: tuple[float, float, float]) -> None:
        if self.t and t <= self.t[-1]:
            return
        self.t.append(t)
        self.p.append(p)

    def at(self, t: float) -> tuple[float, float, float]:
        ts = self.t
        if not ts:
            raise ValueError("empty history")
        if t <= ts[0]:
            return self.p[0]
        if t >= ts[-1]:
            return self.p[-1]
        k = bisect_left(ts, t)
        t0, t1 = ts[k - 1], ts[k]
        u = (t - t0) / (t1 - t0)
        a, b = self.p[k - 1], self.p[k]
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), a[2] + u * (b[2] - a[2]))


@dataclass(frozen=True, slots=True)
class Disturbance:
    """A scheduled disturbance of one vehicle (times in seconds of mission time).

    kind: "stop" (hold from ``start`` for ``duration``), "reverse" (from ``start`` to
    ``start + duration``: back along the flown path for half the time, forward again for the
    other half), "push" (move by ``offset`` at ``start``).
    """

    kind: str
    start: float = 11.0
    duration: float = 8.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    KINDS = ("stop", "reverse", "push")

    def __post_init__(self) -> None:
        if self.kind not in self.KINDS:
            raise ValueError(f"unknown disturbance {self.kind!r} (known: {', '.join(self.KINDS)})")
        if not (math.isfinite(self.start) and self.start >= 0.0):
            raise ValueError(f"disturbance start must be >= 0 s, got {self.start!r}")
        if not (math.isfinite(self.duration) and self.duration >= 0.0):
            raise ValueError(f"disturbance duration must be >= 0 s, got {self.duration!r}")

    @property
    def end(self) -> float:
        return self.start + (0.0 if self.kind == "push" else self.duration)

    def history_time(self, t: float) -> float:
        """For ``reverse``: the time in the path history where the vehicle is at ``t``."""
        half = self.duration / 2.0
        if t - self.start <= half:
            return self.start - (t - self.start)
        return t - 2.0 * half


class DisturbanceDriver:
    """Applies one disturbance to vehicle ``index`` of a model as time goes on."""

    def __init__(self, dist: Disturbance, index: int = 0) -> None:
        self.dist = dist
        self.index = index
        self.history = PathHistory()
        self._hold: tuple[float, float, float] | None = None
        self._pushed = False

    def active(self, t: float) -> bool:
        d = self.dist
        return d.kind != "push" and d.start <= t < d.end

    def apply(self, model: VehicleModel, t: float) -> None:
        """Call after each sub-step at time ``t``: record history or override the position."""
        d = self.dist
        i = self.index
        p = model.p[i]
        if t < d.start:
            if d.kind == "reverse":
                self.history.add(t, (float(p[0]), float(p[1]), float(p[2])))
            return
        if d.kind == "push":
            if not self._pushed:
                self._pushed = True
                model.force(i, (float(p[0] + d.offset[0]), float(p[1] + d.offset[1]),
                                float(p[2] + d.offset[2])), (0.0, 0.0, 0.0))
            return
        if t >= d.end:
            return
        if d.kind == "stop":
            if self._hold is None:
                self._hold = (float(p[0]), float(p[1]), float(p[2]))
            model.force(i, self._hold, (0.0, 0.0, 0.0))
            return
        # reverse
        h = 1e-3
        a = self.history.at(d.history_time(t))
        b = self.history.at(d.history_time(t + h))
        model.force(i, a, ((b[0] - a[0]) / h, (b[1] - a[1]) / h, (b[2] - a[2]) / h))
