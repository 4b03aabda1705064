"""Trajectory generators: quintic Hermite fitting, circles, timed waypoints, the thesis preset.

Everything here is pure: numbers in, :class:`~swarmd.core.trajectory.Segment` lists (or a
:class:`~swarmd.core.mission.Mission`) out. Positions are in metres and yaw in radians, in ENU
(x east, y north, z up; yaw from east, counter-clockwise).

Fitting. :func:`quintic_hermite` turns knot states (time, position, velocity, acceleration, yaw,
yaw rate) into one segment per knot interval: quintic Bezier x, y, z matching p, p', p'' at both
ends (so consecutive segments join C2), a cubic Bezier yaw matching yaw and yaw rate (C1), and
the linear timing law ``[0, 1/3, 2/3, 1]`` (zeta = tau, so planning time maps straight onto the
curve parameter). With h the segment duration the control points are
``P0 = p0, P1 = p0 + h v0 / 5, P2 = p0 + 2 h v0 / 5 + h^2 a0 / 20`` and mirrored at the end.

Circles. :func:`circle` samples the exact circle at knots and fits it, choosing the number of
segments per piece (ease-in, cruise, ease-out) until the fitted curve is within ``tolerance``
(default 1 mm) of the exact one everywhere, measured by dense sampling; the radial error is never
larger than that. ``period`` is the time of one revolution at cruise angular speed
omega = 2 pi / period. With ``ease`` = e > 0 the angular speed ramps from 0 to omega over the
first e seconds, and back to 0 over the last e seconds, along the smootherstep
10u^3 - 15u^4 + 6u^5, so velocity and acceleration are zero at both ends and jerk is
continuous. A ramp covers half the angle cruising would, so the duration is
``revolutions * period + ease``.

Thesis preset (chapter 4 of the thesis; ALGORITHM.md section 5). :func:`thesis_preset` builds
two circles side by side, each drone starting at the top of its circle (start angle 90 degrees)
and flying in the opposite direction to its neighbour, one revolution, back at the start at the
end. Numbers chosen to fit a 5 m x 5 m indoor volume centred on the frame origin:

- radius 1.0 m, centres 2.5 m apart on x, so (-1.25, 0) and (1.25, 0): the circles span
  x in [-2.25, 2.25] and y in [-1, 1], and never come closer than 0.5 m to each other;
- altitude 1.5 m (z up, ENU), constant yaw 0 (facing east);
- period 36 s with 4 s of ease-in and ease-out: T_d = 40 s; cruise speed 2 pi / 36 = 0.175 m/s;
- drone1 (left) counter-clockwise, drone2 (right) clockwise: the two are mirror images about
  x = 0, so their minimum distance is 0.5 m, reached at the inner points of the circles.

``thesis_preset(drones=N)`` lays N such circles on a grid of ceil(sqrt(N)) columns at the same
2.5 m pitch in x and y (a row for N = 2), centred on the origin, rows filled top to bottom and
left to right, directions alternating like a chessboard so every pair of side-by-side circles is
flown in opposite directions. Circles stay at least 0.5 m apart; only N <= 4 fits the 5 m box.

Waypoints. :func:`waypoints` gives the minimum-jerk C2 trajectory through timed points: knot
velocities and accelerations minimise the integral of squared jerk, with zero velocity and
acceleration at both ends, and each piece is the quintic Hermite segment above. Yaw, if given,
follows a cubic spline with zero yaw rate at both ends (C2, exact as cubic Bezier segments).

:func:`sample_dense` evaluates many trajectories on a common time grid with numpy (used for
measuring fits and by ``swarmd traj check``); it agrees with ``Trajectory.sample``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from swarmd.errors import SwarmdError

from .mission import DronePlan, Mission
from .trajectory import Segment, Trajectory, bezier_to_power

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]

LINEAR_TIMING: tuple[float, float, float, float] = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)
DIRECTIONS = ("cw", "ccw")
YAW_MODES = ("constant", "tangent", "center")

THESIS_RADIUS = 1.0
THESIS_SPACING = 2.5
THESIS_ALTITUDE = 1.5
THESIS_PERIOD = 36.0
THESIS_EASE = 4.0
THESIS_START_ANGLE = math.pi / 2.0
THESIS_YAW = 0.0

_MAX_SEGMENTS_PER_PIECE = 100_000


class GeneratorError(SwarmdError, ValueError):
    """A generator was given parameters it cannot turn into a trajectory."""


# --------------------------------------------------------------------------------------------
# Quintic Hermite fitting


@dataclass(frozen=True, slots=True)
class Knot:
    """The state a fitted trajectory must match at one time."""

    t: float
    p: Vec3
    v: Vec3 = (0.0, 0.0, 0.0)
    a: Vec3 = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    yaw_rate: float = 0.0


CurveState = tuple[Vec3, Vec3, Vec3, float, float]
"""(position, velocity, acceleration, yaw, yaw rate) of a curve at one time."""


def _check_finite(name: str, values: Sequence[float]) -> None:
    for v in values:
        if not math.isfinite(v):
            raise GeneratorError(f"{name}: not a finite number: {v!r}")


def quintic_hermite(knots: Sequence[Knot]) -> list[Segment]:
    """One C2 segment per knot interval matching p, p', p'' (and yaw, yaw rate) at the knots.

    Only time differences matter: the first knot becomes planning time 0.
    """
    if len(knots) < 2:
        raise GeneratorError(f"need at least 2 knots, got {len(knots)}")
    for i, k in enumerate(knots):
        _check_finite(f"knot {i}", (k.t, *k.p, *k.v, *k.a, k.yaw, k.yaw_rate))
    segments = []
    for i in range(len(knots) - 1):
        k0, k1 = knots[i], knots[i + 1]
        h = k1.t - k0.t
        if not h > 0.0:
            raise GeneratorError(f"knot times must increase: knot {i + 1} at t={k1.t!r} "
                                 f"follows t={k0.t!r}")
        axes = []
        for ax in range(3):
            p0, v0, a0 = k0.p[ax], k0.v[ax], k0.a[ax]
            p1, v1, a1 = k1.p[ax], k1.v[ax], k1.a[ax]
            axes.append((
                p0,
                p0 + h * v0 / 5.0,
                p0 + 2.0 * h * v0 / 5.0 + h * h * a0 / 20.0,
                p1 - 2.0 * h * v1 / 5.0 + h * h * a1 / 20.0,
                p1 - h * v1 / 5.0,
                p1,
            ))
        yaw = (k0.yaw, k0.yaw + h * k0.yaw_rate / 3.0, k1.yaw - h * k1.yaw_rate / 3.0, k1.yaw)
        segments.append(Segment(h, axes[0], axes[1], axes[2], yaw, LINEAR_TIMING))
    return segments


def fit_curve(curve: Callable[[float], CurveState], times: Sequence[float]) -> list[Segment]:
    """Fit ``curve`` (t -> position, velocity, acceleration, yaw, yaw rate) at knot ``times``."""
    return quintic_hermite([Knot(t, *curve(t)) for t in times])


# --------------------------------------------------------------------------------------------
# Dense vectorised evaluation


class DenseSamples(NamedTuple):
    """Trajectories evaluated on a common grid: arrays indexed [drone, time(, axis)]."""

    t: FloatArray  # (T,)
    pos: FloatArray  # (D, T, 3)
    vel: FloatArray  # (D, T, 3)
    acc: FloatArray  # (D, T, 3)
    yaw: FloatArray  # (D, T)
    yaw_rate: FloatArray  # (D, T)


class _Packed:
    """Power-basis coefficients of every segment of several trajectories, stacked."""

    def __init__(self, trajectories: Sequence[Trajectory]) -> None:
        coeffs: list[list[tuple[float, ...]]] = []
        timing: list[tuple[float, ...]] = []
        t0: list[float] = []
        inv_d: list[float] = []
        self.offsets: list[int] = []
        self.starts: list[FloatArray] = []
        for tr in trajectories:
            self.offsets.append(len(t0))
            t = 0.0
            starts = []
            for seg in tr.segments:
                cw = bezier_to_power(seg.yaw)
                coeffs.append([bezier_to_power(seg.x), bezier_to_power(seg.y),
                               bezier_to_power(seg.z), cw + (0.0,) * (6 - len(cw))])
                timing.append(bezier_to_power(seg.timing))
                starts.append(t)
                t0.append(t)
                inv_d.append(1.0 / seg.duration)
                t += seg.duration
            self.starts.append(np.array(starts))
        self.coeffs = np.array(coeffs, dtype=np.float64)  # (S, 4, 6)
        self.timing = np.array(timing, dtype=np.float64)  # (S, 4)
        self.t0 = np.array(t0, dtype=np.float64)
        self.inv_d = np.array(inv_d, dtype=np.float64)
        self.duration = np.array([tr.duration for tr in trajectories], dtype=np.float64)
        self.first = np.array([[tr.start.x, tr.start.y, tr.start.z, tr.start.yaw]
                               for tr in trajectories], dtype=np.float64)
        self.last = np.array([[tr.end.x, tr.end.y, tr.end.z, tr.end.yaw]
                              for tr in trajectories], dtype=np.float64)

    def evaluate(self, t: FloatArray) -> DenseSamples:
        n_drones = len(self.offsets)
        gidx = np.empty((n_drones, t.size), dtype=np.intp)
        for d, (off, starts) in enumerate(zip(self.offsets, self.starts, strict=True)):
            local = np.searchsorted(starts, t, side="right") - 1
            gidx[d] = off + np.clip(local, 0, starts.size - 1)
        inv_d = self.inv_d[gidx]
        tau = np.clip((t[None, :] - self.t0[gidx]) * inv_d, 0.0, 1.0)
        tc = self.timing[gidx]  # (D, T, 4)
        zeta, dzeta, ddzeta = _horner_d2(tc, tau)
        dz = dzeta * inv_d
        ddz = ddzeta * inv_d * inv_d
        b, d1, d2 = _horner_d2(self.coeffs[gidx], zeta[..., None])  # (D, T, 4)
        val = b
        vel = d1 * dz[..., None]
        acc = d2 * (dz * dz)[..., None] + d1 * ddz[..., None]
        before = np.broadcast_to(t[None, :] <= 0.0, zeta.shape)
        after = np.broadcast_to(t[None, :] >= self.duration[:, None], zeta.shape)
        val = np.where(before[..., None], self.first[:, None, :], val)
        val = np.where(after[..., None], self.last[:, None, :], val)
        hold = (before | after)[..., None]
        vel = np.where(hold, 0.0, vel)
        acc = np.where(hold, 0.0, acc)
        return DenseSamples(t, val[..., :3], vel[..., :3], acc[..., :3], val[..., 3],
                            vel[..., 3])


def _horner_d2(c: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Value, first and second derivative of power-basis polynomials (last axis = degree)."""
    n = c.shape[-1]
    b = c[..., n - 1]
    d1 = np.zeros_like(b * u)
    d2 = np.zeros_like(d1)
    for j in range(n - 2, -1, -1):
        d2 = d2 * u + d1
        d1 = d1 * u + b
        b = b * u + c[..., j]
    return b, d1, 2.0 * d2


def sample_dense(trajectories: Sequence[Trajectory], times: npt.ArrayLike) -> DenseSamples:
    """Evaluate every trajectory at every time (numpy, vectorised across drones and times).

    Matches ``Trajectory.sample`` including the hold outside [0, T_d]. Memory is about
    ``200 * len(trajectories) * len(times)`` bytes: evaluate long grids in chunks.
    """
    if not trajectories:
        raise GeneratorError("no trajectories to sample")
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    return _Packed(trajectories).evaluate(t)


def dense_times(segments: Sequence[Segment], per_segment: int) -> FloatArray:
    """``per_segment`` evenly spaced times in every segment, both ends included."""
    out = []
    t = 0.0
    for seg in segments:
        out.append(np.linspace(t, t + seg.duration, per_segment))
        t += seg.duration
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------
# Circles


@dataclass(frozen=True, slots=True)
class CircleSpec:
    """A horizontal circle flown at constant altitude, with optional ease-in/out."""

    center: tuple[float, float] = (0.0, 0.0)
    radius: float = THESIS_RADIUS
    altitude: float = THESIS_ALTITUDE
    period: float = THESIS_PERIOD
    direction: str = "ccw"
    start_angle: float = THESIS_START_ANGLE
    yaw_mode: str = "constant"
    yaw: float = 0.0
    ease: float = 0.0
    revolutions: float = 1.0
    tolerance: float = 1e-3
    yaw_tolerance: float = 1e-3

    def validate(self) -> None:
        """Raise :class:`GeneratorError` naming the first bad parameter."""
        _check_finite("center", self.center)
        for name in ("radius", "altitude", "period", "start_angle", "yaw", "ease",
                     "revolutions", "tolerance", "yaw_tolerance"):
            _check_finite(name, (getattr(self, name),))
        for name in ("radius", "period", "revolutions"):
            if not getattr(self, name) > 0.0:
                raise GeneratorError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.tolerance < 1e-9 or self.yaw_tolerance < 1e-9:
            raise GeneratorError("tolerance and yaw_tolerance must be >= 1e-9")
        if self.direction not in DIRECTIONS:
            raise GeneratorError(f"direction must be one of {DIRECTIONS}, got {self.direction!r}")
        if self.yaw_mode not in YAW_MODES:
            raise GeneratorError(f"yaw_mode must be one of {YAW_MODES}, got {self.yaw_mode!r}")
        if self.ease < 0.0:
            raise GeneratorError(f"ease must be >= 0, got {self.ease!r}")
        if self.ease > self.revolutions * self.period:
            raise GeneratorError(f"ease {self.ease!r} s is longer than the flight at cruise "
                                 f"speed ({self.revolutions * self.period!r} s)")

    @property
    def duration(self) -> float:
        """T_d: ``revolutions * period + ease``."""
        return self.revolutions * self.period + self.ease

    @property
    def sign(self) -> float:
        """+1 for counter-clockwise (seen from above, ENU), -1 for clockwise."""
        return 1.0 if self.direction == "ccw" else -1.0


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


class _CircleCurve:
    """The exact circle of a :class:`CircleSpec` as vectorised functions of time."""

    def __init__(self, spec: CircleSpec) -> None:
        self.spec = spec
        self.omega = spec.sign * 2.0 * math.pi / spec.period
        self.total = spec.duration
        self.theta_end = spec.start_angle + spec.sign * 2.0 * math.pi * spec.revolutions
        if spec.yaw_mode == "tangent":
            offset = spec.sign * math.pi / 2.0
        elif spec.yaw_mode == "center":
            offset = math.pi
        else:
            offset = 0.0
        # start the yaw inside (-pi, pi]; it then grows continuously with the angle
        self.yaw_offset = _wrap(spec.start_angle + offset) - spec.start_angle

    def angle(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """theta, theta', theta'' at times ``t`` (clamped to [0, T_d])."""
        s, e, w, total = self.spec, self.spec.ease, self.omega, self.total
        t = np.clip(t, 0.0, total)
        theta = s.start_angle + w * (e / 2.0 + (t - e))
        dtheta = np.full_like(t, w)
        ddtheta = np.zeros_like(t)
        if e > 0.0:
            for ramp_in in (True, False):
                mask = t < e if ramp_in else t > total - e
                u = t[mask] / e if ramp_in else (total - t[mask]) / e
                big_s = u**4 * (2.5 + u * (-3.0 + u))
                small_s = u**3 * (10.0 + u * (-15.0 + 6.0 * u))
                ds = 30.0 * u**2 * (1.0 - u) ** 2
                if ramp_in:
                    theta[mask] = s.start_angle + w * e * big_s
                    ddtheta[mask] = w * ds / e
                else:
                    theta[mask] = self.theta_end - w * e * big_s
                    ddtheta[mask] = -w * ds / e
                dtheta[mask] = w * small_s
        return theta, dtheta, ddtheta

    def state(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray,
                                            FloatArray]:
        """Position, velocity, acceleration (T, 3), yaw and yaw rate (T,) at times ``t``."""
        s = self.spec
        th, dth, ddth = self.angle(t)
        c, sn = np.cos(th), np.sin(th)
        r = s.radius
        zeros = np.zeros_like(th)
        pos = np.stack([s.center[0] + r * c, s.center[1] + r * sn, zeros + s.altitude], axis=-1)
        vel = np.stack([-r * dth * sn, r * dth * c, zeros], axis=-1)
        acc = np.stack([-r * ddth * sn - r * dth * dth * c, r * ddth * c - r * dth * dth * sn,
                        zeros], axis=-1)
        if s.yaw_mode == "constant":
            yaw, yaw_rate = zeros + s.yaw, zeros
        else:
            yaw, yaw_rate = th + self.yaw_offset, dth
        return pos, vel, acc, yaw, yaw_rate

    def knots(self, times: FloatArray) -> list[Knot]:
        pos, vel, acc, yaw, yaw_rate = self.state(times)
        out = []
        for i, t in enumerate(times.tolist()):
            p, v, a = pos[i].tolist(), vel[i].tolist(), acc[i].tolist()
            out.append(Knot(t, (p[0], p[1], p[2]), (v[0], v[1], v[2]), (a[0], a[1], a[2]),
                            float(yaw[i]), float(yaw_rate[i])))
        return out


def _fit_piece(curve: _CircleCurve, t0: float, t1: float) -> list[Segment]:
    """Fit [t0, t1] with the fewest equal segments meeting the spec's tolerances."""
    spec = curve.spec
    th = curve.angle(np.array([t0, t1]))[0]
    n = max(1, math.ceil(abs(float(th[1] - th[0])) / (math.pi / 2.0) - 1e-9))
    while True:
        segs = quintic_hermite(curve.knots(np.linspace(t0, t1, n + 1)))
        ts = dense_times(segs, 101)
        got = sample_dense([Trajectory(segs)], ts)
        pos, _, _, yaw, _ = curve.state(ts + t0)
        perr = float(np.max(np.linalg.norm(got.pos[0] - pos, axis=-1)))
        yerr = float(np.max(np.abs(got.yaw[0] - yaw)))
        if perr <= spec.tolerance and yerr <= spec.yaw_tolerance:
            return segs
        # Hermite errors shrink like h^6 (quintic position) and h^4 (cubic yaw)
        need = max((perr / spec.tolerance) ** (1 / 6), (yerr / spec.yaw_tolerance) ** 0.25)
        n = max(n + 1, math.ceil(n * need * 1.02))
        if n > _MAX_SEGMENTS_PER_PIECE:
            raise GeneratorError(f"cannot meet tolerance {spec.tolerance!r} m with "
                                 f"{_MAX_SEGMENTS_PER_PIECE} segments")


def circle_segments(spec: CircleSpec) -> list[Segment]:
    """The segments of the circle ``spec`` (see :func:`circle`)."""
    spec.validate()
    curve = _CircleCurve(spec)
    e, total = spec.ease, spec.duration
    bounds = [0.0, e, total - e, total] if e > 0.0 else [0.0, total]
    segments: list[Segment] = []
    for a, b in itertools.pairwise(bounds):
        if b - a > 1e-9 * total:
            segments += _fit_piece(curve, a, b)
    return segments


def circle(
    *,
    center: tuple[float, float] = (0.0, 0.0),
    radius: float = THESIS_RADIUS,
    altitude: float = THESIS_ALTITUDE,
    period: float = THESIS_PERIOD,
    direction: str = "ccw",
    start_angle: float = THESIS_START_ANGLE,
    yaw_mode: str = "constant",
    yaw: float = 0.0,
    ease: float = 0.0,
    revolutions: float = 1.0,
    tolerance: float = 1e-3,
) -> list[Segment]:
    """Segments of a horizontal circle in ENU.

    ``direction`` "ccw" is counter-clockwise seen from above (angle increasing from east
    towards north), "cw" the other way. ``start_angle`` is in radians, 0 = east (+x),
    pi/2 = top (+y). ``yaw_mode``: "constant" (``yaw``, radians), "tangent" (facing the
    direction of travel) or "center" (facing the centre). ``ease`` seconds of smooth
    ease-in and ease-out (0: none). The fit stays within ``tolerance`` metres of the exact circle.
    """
    return circle_segments(CircleSpec(
        center=center, radius=radius, altitude=altitude, period=period, direction=direction,
        start_angle=start_angle, yaw_mode=yaw_mode, yaw=yaw, ease=ease,
        revolutions=revolutions, tolerance=tolerance))


def max_radial_error(segments: Sequence[Segment], center: tuple[float, float], radius: float,
                     samples_per_segment: int = 400) -> float:
    """Largest | horizontal distance from ``center`` - ``radius`` | over dense samples (m)."""
    if samples_per_segment < 2:
        raise GeneratorError("samples_per_segment must be >= 2")
    got = sample_dense([Trajectory(segments)], dense_times(segments, samples_per_segment))
    p = got.pos[0]
    r = np.hypot(p[:, 0] - center[0], p[:, 1] - center[1])
    return float(np.max(np.abs(r - radius)))


# --------------------------------------------------------------------------------------------
# The thesis preset


def thesis_circles(drones: int = 2) -> list[tuple[str, CircleSpec]]:
    """(drone id, circle) of the thesis layout for ``drones`` drones (see the module doc)."""
    if isinstance(drones, bool) or not isinstance(drones, int) or drones < 1:
        raise GeneratorError(f"drones must be a positive integer, got {drones!r}")
    cols = math.ceil(math.sqrt(drones))
    rows = math.ceil(drones / cols)
    out = []
    for k in range(drones):
        row, col = divmod(k, cols)
        cx = (col - (cols - 1) / 2.0) * THESIS_SPACING
        cy = ((rows - 1) / 2.0 - row) * THESIS_SPACING
        direction = "ccw" if (row + col) % 2 == 0 else "cw"
        out.append((f"drone{k + 1}", CircleSpec(
            center=(cx, cy), radius=THESIS_RADIUS, altitude=THESIS_ALTITUDE,
            period=THESIS_PERIOD, direction=direction, start_angle=THESIS_START_ANGLE,
            yaw_mode="constant", yaw=THESIS_YAW, ease=THESIS_EASE)))
    return out


def thesis_preset(drones: int = 2) -> Mission:
    """The thesis's chapter-4 mission: circles side by side, opposite directions, ENU."""
    plans = tuple(DronePlan(did, Trajectory(circle_segments(spec)))
                  for did, spec in thesis_circles(drones))
    return Mission(
        frame="ENU", drones=plans, name="thesis-circles",
        description=(f"{drones} drone(s) on circles of radius {THESIS_RADIUS:g} m, "
                     f"{THESIS_SPACING:g} m apart, altitude {THESIS_ALTITUDE:g} m; start at the "
                     f"top, neighbours in opposite directions; period {THESIS_PERIOD:g} s, "
                     f"ease {THESIS_EASE:g} s"))


# --------------------------------------------------------------------------------------------
# Waypoints


def _jerk_form() -> FloatArray:
    """M with integral_0^1 q'''(u)^2 du = y^T M y, y = (p0, v0, a0, p1, v1, a1) in u units."""
    # power coefficients of the quintic Hermite basis: rows = basis functions
    vander = np.zeros((6, 6))
    for j in range(6):
        vander[0, j] = 1.0 if j == 0 else 0.0
        vander[1, j] = 1.0 if j == 1 else 0.0
        vander[2, j] = 2.0 if j == 2 else 0.0
        vander[3, j] = 1.0
        vander[4, j] = j
        vander[5, j] = j * (j - 1)
    coeffs = np.linalg.inv(vander)  # column i: coefficients of basis i
    gram = np.zeros((6, 6))
    for j in range(3, 6):
        for k in range(3, 6):
            fj = j * (j - 1) * (j - 2)
            fk = k * (k - 1) * (k - 2)
            gram[j, k] = fj * fk / (j + k - 5)
    return np.asarray(coeffs.T @ gram @ coeffs, dtype=np.float64)


_JERK = _jerk_form()


def _min_jerk_knots(times: FloatArray, values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Knot velocities and accelerations (n+1, A) minimising jerk; zero at both ends."""
    n_knots = times.size
    h = np.diff(times)
    size = 3 * n_knots
    q = np.zeros((size, size))
    for i, hi in enumerate(h.tolist()):
        dscale = np.array([1.0, hi, hi * hi, 1.0, hi, hi * hi])
        block = _JERK * np.outer(dscale, dscale) / hi**5
        q[3 * i:3 * i + 6, 3 * i:3 * i + 6] += block
    unknown = [3 * i + j for i in range(1, n_knots - 1) for j in (1, 2)]
    vel = np.zeros_like(values)
    acc = np.zeros_like(values)
    if unknown:
        fixed = [3 * i for i in range(n_knots)]
        quu = q[np.ix_(unknown, unknown)]
        quk = q[np.ix_(unknown, fixed)]
        sol = np.linalg.solve(quu, -quk @ values)  # (2 (n-1), A)
        vel[1:-1] = sol[0::2]
        acc[1:-1] = sol[1::2]
    return vel, acc


def _clamped_cubic_slopes(times: FloatArray, values: FloatArray) -> FloatArray:
    """Knot slopes of the C2 cubic spline through ``values`` with zero end slopes."""
    n = times.size
    slopes = np.zeros(n)
    if n <= 2:
        return slopes
    h = np.diff(times)
    m = n - 2
    mat = np.zeros((m, m))
    rhs = np.zeros(m)
    for r in range(m):
        i = r + 1
        mat[r, r] = 2.0 * (1.0 / h[i - 1] + 1.0 / h[i])
        if r > 0:
            mat[r, r - 1] = 1.0 / h[i - 1]
        if r < m - 1:
            mat[r, r + 1] = 1.0 / h[i]
        rhs[r] = 3.0 * ((values[i] - values[i - 1]) / h[i - 1] ** 2
                        + (values[i + 1] - values[i]) / h[i] ** 2)
    slopes[1:-1] = np.linalg.solve(mat, rhs)
    return slopes


def waypoints(times: Sequence[float], points: Sequence[Sequence[float]],
              unwrap_yaw: bool = True) -> list[Segment]:
    """A C2 trajectory through timed waypoints (x, y, z) or (x, y, z, yaw), at rest at both ends.

    Position is the minimum-jerk piecewise quintic through the points; yaw (radians; 0 if not
    given) a clamped cubic spline. With ``unwrap_yaw`` each yaw is shifted by whole turns to be
    within pi of the previous one (the shorter way round). ``times`` must increase strictly;
    the first becomes planning time 0.
    """
    if len(times) != len(points):
        raise GeneratorError(f"{len(times)} times but {len(points)} points")
    if len(times) < 2:
        raise GeneratorError(f"need at least 2 waypoints, got {len(times)}")
    widths = {len(p) for p in points}
    if len(widths) != 1 or widths.pop() not in (3, 4):
        raise GeneratorError("every point must have the same form: x, y, z or x, y, z, yaw")
    for i, (t, p) in enumerate(zip(times, points, strict=True)):
        _check_finite(f"waypoint {i}", (t, *p))
    t_arr = np.array(times, dtype=np.float64)
    p_arr = np.array(points, dtype=np.float64)
    for i in range(1, t_arr.size):
        if not t_arr[i] > t_arr[i - 1]:
            raise GeneratorError(f"waypoint times must increase: waypoint {i} at "
                                 f"t={times[i]!r} follows t={times[i - 1]!r}")
    xyz = p_arr[:, :3]
    vel, acc = _min_jerk_knots(t_arr, xyz)
    if p_arr.shape[1] == 4:
        yaw = np.unwrap(p_arr[:, 3]) if unwrap_yaw else p_arr[:, 3]
    else:
        yaw = np.zeros(t_arr.size)
    yaw_rate = _clamped_cubic_slopes(t_arr, yaw)
    knots = []
    for i in range(t_arr.size):
        p, v, a = xyz[i].tolist(), vel[i].tolist(), acc[i].tolist()
        knots.append(Knot(float(t_arr[i]), (p[0], p[1], p[2]), (v[0], v[1], v[2]),
                          (a[0], a[1], a[2]), float(yaw[i]), float(yaw_rate[i])))
    return quintic_hermite(knots)
