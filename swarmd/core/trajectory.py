"""Piecewise Bezier trajectories with a timing law (ALGORITHM.md section 1).

A segment holds quintic Bezier curves x, y, z and a cubic yaw in the path parameter zeta, and a
cubic timing law zeta(tau) in the normalised segment time tau. Control points are converted once
to power-basis coefficients, so evaluation is Horner's rule on plain floats: no numpy, no
allocation beyond the result tuple. Planning time outside [0, T_d] holds the end pose with zero
velocity and acceleration.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

POS_POINTS = 6  # quintic
YAW_POINTS = 4  # cubic
TIMING_POINTS = 4  # cubic


def bezier_to_power(points: Sequence[float]) -> tuple[float, ...]:
    """Power-basis coefficients c_0..c_n (lowest first) of the Bezier curve with ``points``."""
    n = len(points) - 1
    coeffs = []
    for k in range(n + 1):
        s = 0.0
        for i in range(k + 1):
            s += (-1) ** (k - i) * math.comb(k, i) * points[i]
        coeffs.append(math.comb(n, k) * s)
    return tuple(coeffs)


def _derivative(coeffs: Sequence[float]) -> tuple[float, ...]:
    return tuple(k * coeffs[k] for k in range(1, len(coeffs))) or (0.0,)


class Sample(NamedTuple):
    """Pose, velocity and acceleration at one planning time, in the trajectory's frame."""

    t: float
    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    ax: float
    ay: float
    az: float
    yaw_acc: float


class PosVel(NamedTuple):
    """Position, yaw and their first derivatives: what the coordination law needs per tick."""

    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    vz: float
    yaw_rate: float


@dataclass(frozen=True, slots=True)
class Segment:
    """One segment as written in a mission file (Bezier control points)."""

    duration: float
    x: tuple[float, ...]
    y: tuple[float, ...]
    z: tuple[float, ...]
    yaw: tuple[float, ...]
    timing: tuple[float, ...]


class _Poly:
    """A segment in power basis with its derivatives, for fast evaluation."""

    __slots__ = (
        "ddpt",
        "ddpw",
        "ddpx",
        "ddpy",
        "ddpz",
        "dpt",
        "dpw",
        "dpx",
        "dpy",
        "dpz",
        "duration",
        "inv_d",
        "pt",
        "pw",
        "px",
        "py",
        "pz",
        "t0",
    )

    def __init__(self, t0: float, seg: Segment) -> None:
        self.t0 = t0
        self.duration = seg.duration
        self.inv_d = 1.0 / seg.duration
        self.px = bezier_to_power(seg.x)
        self.py = bezier_to_power(seg.y)
        self.pz = bezier_to_power(seg.z)
        self.pw = bezier_to_power(seg.yaw)
        self.pt = bezier_to_power(seg.timing)
        self.dpx, self.dpy, self.dpz, self.dpw, self.dpt = (
            _derivative(c) for c in (self.px, self.py, self.pz, self.pw, self.pt))
        self.ddpx, self.ddpy, self.ddpz, self.ddpw, self.ddpt = (
            _derivative(c) for c in (self.dpx, self.dpy, self.dpz, self.dpw, self.dpt))


def _horner5(c: tuple[float, ...], u: float) -> float:
    return c[0] + u * (c[1] + u * (c[2] + u * (c[3] + u * (c[4] + u * c[5]))))


def _horner4(c: tuple[float, ...], u: float) -> float:
    return c[0] + u * (c[1] + u * (c[2] + u * (c[3] + u * c[4])))


def _horner3(c: tuple[float, ...], u: float) -> float:
    return c[0] + u * (c[1] + u * (c[2] + u * c[3]))


def _horner2(c: tuple[float, ...], u: float) -> float:
    return c[0] + u * (c[1] + u * c[2])


def _horner1(c: tuple[float, ...], u: float) -> float:
    return c[0] + u * c[1]


class Trajectory:
    """One drone's planned trajectory p_d(t_d), t_d in [0, duration]."""

    __slots__ = ("_end", "_polys", "_start", "_starts", "duration", "segments")

    def __init__(self, segments: Sequence[Segment]) -> None:
        if not segments:
            raise ValueError("a trajectory needs at least one segment")
        self.segments: tuple[Segment, ...] = tuple(segments)
        polys = []
        t = 0.0
        for seg in self.segments:
            polys.append(_Poly(t, seg))
            t += seg.duration
        self.duration: float = t
        self._polys = tuple(polys)
        self._starts = tuple(p.t0 for p in polys)
        first, last = self.segments[0], self.segments[-1]
        self._start = PosVel(first.x[0], first.y[0], first.z[0], first.yaw[0], 0.0, 0.0, 0.0, 0.0)
        self._end = PosVel(last.x[-1], last.y[-1], last.z[-1], last.yaw[-1], 0.0, 0.0, 0.0, 0.0)

    @property
    def start(self) -> PosVel:
        """The pose at t_d = 0 (zero velocity)."""
        return self._start

    @property
    def end(self) -> PosVel:
        """The pose at t_d = T_d (zero velocity)."""
        return self._end

    def _locate(self, t: float) -> _Poly:
        i = bisect_right(self._starts, t) - 1
        return self._polys[i if i >= 0 else 0]

    def posvel(self, t: float) -> PosVel:
        """Position, yaw and planned velocity dp_d/dt_d at planning time ``t``."""
        if t <= 0.0:
            return self._start
        if t >= self.duration:
            return self._end
        p = self._locate(t)
        tau = (t - p.t0) * p.inv_d
        if tau > 1.0:
            tau = 1.0
        zeta = _horner3(p.pt, tau)
        dz = _horner2(p.dpt, tau) * p.inv_d
        return PosVel(
            _horner5(p.px, zeta), _horner5(p.py, zeta), _horner5(p.pz, zeta),
            _horner3(p.pw, zeta),
            _horner4(p.dpx, zeta) * dz, _horner4(p.dpy, zeta) * dz,
            _horner4(p.dpz, zeta) * dz, _horner2(p.dpw, zeta) * dz,
        )

    def sample(self, t: float) -> Sample:
        """Pose, velocity and acceleration at planning time ``t`` (chain rule through zeta)."""
        if t <= 0.0 or t >= self.duration:
            e = self._start if t <= 0.0 else self._end
            return Sample(t, e.x, e.y, e.z, e.yaw, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        p = self._locate(t)
        tau = min((t - p.t0) * p.inv_d, 1.0)
        zeta = _horner3(p.pt, tau)
        dz = _horner2(p.dpt, tau) * p.inv_d
        ddz = _horner1(p.ddpt, tau) * p.inv_d * p.inv_d
        dz2 = dz * dz
        vals = []
        for c, dc, ddc, h, dh, ddh in (
            (p.px, p.dpx, p.ddpx, _horner5, _horner4, _horner3),
            (p.py, p.dpy, p.ddpy, _horner5, _horner4, _horner3),
            (p.pz, p.dpz, p.ddpz, _horner5, _horner4, _horner3),
            (p.pw, p.dpw, p.ddpw, _horner3, _horner2, _horner1),
        ):
            d1 = dh(dc, zeta)
            vals.append((h(c, zeta), d1 * dz, ddh(ddc, zeta) * dz2 + d1 * ddz))
        (x, vx, ax), (y, vy, ay), (z, vz, az), (w, vw, aw) = vals
        return Sample(t, x, y, z, w, vx, vy, vz, vw, ax, ay, az, aw)


def enu_to_ned(x: float, y: float, z: float, yaw: float) -> tuple[float, float, float, float]:
    """Convert a pose between ENU and NED (the map is its own inverse).

    Position swaps x and y and negates z. Yaw: ENU yaw is measured from east, counter-clockwise;
    NED yaw from north, clockwise, so yaw_ned = pi/2 - yaw_enu, wrapped to (-pi, pi].
    """
    w = math.pi / 2.0 - yaw
    w = math.atan2(math.sin(w), math.cos(w))
    return (y, x, -z, w)


ned_to_enu = enu_to_ned


def enu_to_ned_vel(vx: float, vy: float, vz: float, yaw_rate: float
                   ) -> tuple[float, float, float, float]:
    """Convert a velocity (and yaw rate) between ENU and NED (its own inverse)."""
    return (vy, vx, -vz, -yaw_rate)


ned_to_enu_vel = enu_to_ned_vel
