"""Trajectory generators (swarmd/core/generators.py): fitting, circles, preset, waypoints."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.core.generators import (
    LINEAR_TIMING,
    GeneratorError,
    Knot,
    circle,
    fit_curve,
    max_radial_error,
    quintic_hermite,
    sample_dense,
    thesis_circles,
    thesis_preset,
    waypoints,
)
from swarmd.core.trajectory import Sample, Segment, Trajectory

MM = 1e-3


def _times(tr: Trajectory, n: int = 4000) -> list[float]:
    return [tr.duration * i / (n - 1) for i in range(n)]


def _radial_error(tr: Trajectory, center: tuple[float, float], radius: float) -> float:
    """Max radial error by scalar Trajectory.posvel sampling (independent of sample_dense)."""
    worst = 0.0
    for t in _times(tr):
        p = tr.posvel(t)
        worst = max(worst, abs(math.hypot(p.x - center[0], p.y - center[1]) - radius))
    return worst


def _turn(tr: Trajectory, center: tuple[float, float], t: float) -> float:
    """z of (p - c) x v: positive when going counter-clockwise seen from above."""
    p = tr.posvel(t)
    return (p.x - center[0]) * p.vy - (p.y - center[1]) * p.vx


def _knot_limits(tr: Trajectory, t: float, eps: float = 1e-9) -> tuple[Sample, Sample]:
    return tr.sample(t - eps), tr.sample(t + eps)


# --------------------------------------------------------------------------------------------
# circles


@pytest.mark.parametrize(("radius", "period", "ease"), [
    (0.2, 5.0, 0.0), (1.0, 20.0, 0.0), (1.0, 36.0, 4.0), (3.0, 10.0, 2.0),
    (10.0, 60.0, 0.0), (25.0, 30.0, 10.0)])
def test_circle_radial_error_is_within_one_millimetre(radius: float, period: float,
                                                      ease: float) -> None:
    """The fitted circle stays within 1 mm of the exact radius, and the measure reports that."""
    segs = circle(center=(0.5, -2.0), radius=radius, period=period, ease=ease)
    tr = Trajectory(segs)
    measured = max_radial_error(segs, (0.5, -2.0), radius)
    independent = _radial_error(tr, (0.5, -2.0), radius)
    assert measured <= MM
    assert independent <= MM
    assert independent <= measured * 1.01 + 1e-12
    assert all(s.timing == LINEAR_TIMING for s in segs)


def test_radial_error_measure_sees_a_wrong_radius() -> None:
    """max_radial_error reports the offset when asked about a radius 5 mm off."""
    segs = circle(radius=2.0, period=20.0)
    assert max_radial_error(segs, (0.0, 0.0), 2.005) == pytest.approx(0.005, abs=MM)


def test_tighter_tolerance_uses_more_segments() -> None:
    """Asking for a 1 micrometre fit gives more segments and an error within it."""
    coarse = circle(radius=5.0, period=20.0)
    fine = circle(radius=5.0, period=20.0, tolerance=1e-6)
    assert len(fine) > len(coarse)
    assert max_radial_error(fine, (0.0, 0.0), 5.0) <= 1e-6


@pytest.mark.parametrize("ease", [0.5, 3.0, 10.0])
def test_ease_starts_and_ends_at_rest(ease: float) -> None:
    """With ease the velocity and acceleration are zero at both ends and grow only gradually."""
    segs = circle(radius=1.5, period=12.0, ease=ease, yaw_mode="tangent")
    tr = Trajectory(segs)
    assert tr.duration == pytest.approx(12.0 + ease)
    for t in (1e-9, tr.duration - 1e-9):
        s = tr.sample(t)
        assert math.hypot(s.vx, s.vy, s.vz) < 1e-9
        assert math.hypot(s.ax, s.ay, s.az) < 1e-6
        assert abs(s.yaw_rate) < 1e-6
    cruise = 2 * math.pi * 1.5 / 12.0
    mid = tr.sample(tr.duration / 2)
    assert math.hypot(mid.vx, mid.vy) == pytest.approx(cruise, rel=1e-3)
    # speed never exceeds the cruise speed
    assert max(math.hypot(tr.posvel(t).vx, tr.posvel(t).vy) for t in _times(tr, 800)) <= (
        cruise * (1 + 1e-3))


def test_without_ease_the_circle_starts_at_cruise_speed() -> None:
    """ease=0 starts moving at once: the speed just after t=0 is the cruise speed."""
    tr = Trajectory(circle(radius=1.5, period=12.0))
    s = tr.sample(1e-9)
    assert math.hypot(s.vx, s.vy) == pytest.approx(2 * math.pi * 1.5 / 12.0, rel=1e-3)
    assert tr.duration == pytest.approx(12.0)


@pytest.mark.parametrize(("direction", "sign"), [("ccw", 1.0), ("cw", -1.0)])
@pytest.mark.parametrize("ease", [0.0, 2.0])
def test_direction_is_respected(direction: str, sign: float, ease: float) -> None:
    """ccw turns counter-clockwise seen from above (ENU) and cw clockwise, all the way round."""
    c = (1.0, 2.0)
    tr = Trajectory(circle(center=c, radius=1.0, period=10.0, direction=direction, ease=ease))
    for t in _times(tr, 200)[1:-1]:
        assert sign * _turn(tr, c, t) > 0.0
    # a quarter of the way round from the top (pi/2) ccw is at west, cw at east
    q = tr.posvel(ease / 2 + 10.0 / 4)
    assert q.x - c[0] == pytest.approx(-sign * 1.0, abs=MM)


@pytest.mark.parametrize("deg", [0.0, 45.0, 90.0, 180.0, -120.0, 300.0])
def test_start_angle_is_respected(deg: float) -> None:
    """The circle starts (and, after a whole revolution, ends) at centre + r (cos a, sin a)."""
    a = math.radians(deg)
    c = (-1.0, 0.5)
    tr = Trajectory(circle(center=c, radius=2.0, altitude=3.0, start_angle=a, period=8.0,
                           revolutions=2))
    for p in (tr.start, tr.end):
        assert (p.x, p.y, p.z) == pytest.approx(
            (c[0] + 2.0 * math.cos(a), c[1] + 2.0 * math.sin(a), 3.0), abs=1e-9)
    assert tr.duration == pytest.approx(16.0)


@pytest.mark.parametrize("direction", ["cw", "ccw"])
def test_yaw_modes(direction: str) -> None:
    """tangent faces the velocity, center faces the centre, constant keeps the given yaw."""
    c = (0.0, 0.0)
    kw = {"center": c, "radius": 1.0, "period": 10.0, "direction": direction, "ease": 1.0}
    tangent = Trajectory(circle(yaw_mode="tangent", **kw))  # type: ignore[arg-type]
    center = Trajectory(circle(yaw_mode="center", **kw))  # type: ignore[arg-type]
    const = Trajectory(circle(yaw_mode="constant", yaw=0.7, **kw))  # type: ignore[arg-type]
    for t in _times(tangent, 300)[5:-5]:
        p = tangent.posvel(t)
        heading = math.atan2(p.vy, p.vx)
        assert abs(math.remainder(p.yaw - heading, 2 * math.pi)) < 2e-3
        q = center.posvel(t)
        inward = math.atan2(c[1] - q.y, c[0] - q.x)
        assert abs(math.remainder(q.yaw - inward, 2 * math.pi)) < 2e-3
        assert const.posvel(t).yaw == pytest.approx(0.7)
    assert -math.pi < tangent.start.yaw <= math.pi


@pytest.mark.parametrize("bad", [
    {"radius": 0.0}, {"radius": -1.0}, {"period": 0.0}, {"direction": "left"},
    {"yaw_mode": "north"}, {"ease": -1.0}, {"ease": 11.0}, {"radius": math.nan},
    {"center": (0.0, math.inf)}, {"revolutions": 0.0}])
def test_circle_refuses_bad_parameters(bad: dict[str, object]) -> None:
    """Impossible circle parameters raise GeneratorError naming the parameter."""
    with pytest.raises(GeneratorError, match=next(iter(bad))):
        circle(period=bad.pop("period", 10.0), **bad)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# thesis preset


def test_thesis_preset_follows_chapter_4() -> None:
    """Two drones start at the top of side-by-side circles, turn opposite ways, end at start."""
    m = thesis_preset()
    assert m.frame == "ENU"
    assert m.ids == ("drone1", "drone2")
    specs = dict(thesis_circles())
    turns = []
    for plan in m.drones:
        tr = plan.trajectory
        spec = specs[plan.id]
        cx, cy = spec.center
        # top of its own circle, at rest
        assert (tr.start.x, tr.start.y) == pytest.approx((cx, cy + spec.radius), abs=1e-9)
        assert (tr.end.x, tr.end.y, tr.end.z) == pytest.approx(
            (tr.start.x, tr.start.y, tr.start.z), abs=1e-9)
        assert _radial_error(tr, spec.center, spec.radius) <= MM
        assert 38.0 <= tr.duration <= 42.0
        signs = {math.copysign(1.0, _turn(tr, spec.center, t)) for t in _times(tr, 200)[1:-1]}
        assert len(signs) == 1
        turns.append(signs.pop())
    assert turns[0] == -turns[1]
    c1, c2 = specs["drone1"].center, specs["drone2"].center
    assert c1[1] == c2[1] and c1[0] < c2[0]  # side by side on x


def test_thesis_preset_fits_a_5m_box_at_a_safe_height() -> None:
    """Every planned position of the preset lies in a 5 m x 5 m square around the origin."""
    m = thesis_preset()
    t = np.linspace(0.0, m.duration, 4001)
    pos = sample_dense([d.trajectory for d in m.drones], t).pos
    assert np.all(np.abs(pos[..., :2]) <= 2.5)
    assert np.ptp(pos[..., 0]) <= 5.0 and np.ptp(pos[..., 1]) <= 5.0
    assert np.all((pos[..., 2] >= 1.0) & (pos[..., 2] <= 2.5))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6, 9])
def test_n_drone_layout_keeps_circles_apart(n: int) -> None:
    """N circles keep >= 0.5 m between drones and between circles; neighbours turn opposite ways."""
    m = thesis_preset(drones=n)
    assert m.ids == tuple(f"drone{k}" for k in range(1, n + 1))
    specs = thesis_circles(n)
    for (_, a), (_, b) in itertools.combinations(specs, 2):
        gap = math.dist(a.center, b.center) - a.radius - b.radius
        assert gap >= 0.5 - 1e-9
        if math.dist(a.center, b.center) == pytest.approx(2 * a.radius + 0.5):
            assert a.direction != b.direction
    t = np.linspace(0.0, m.duration, 4001)
    pos = sample_dense([d.trajectory for d in m.drones], t).pos
    for i, j in itertools.combinations(range(n), 2):
        assert np.min(np.linalg.norm(pos[i] - pos[j], axis=-1)) >= 0.5 - MM
    for plan, (_, spec) in zip(m.drones, specs, strict=True):
        assert (plan.trajectory.start.x, plan.trajectory.start.y) == pytest.approx(
            (spec.center[0], spec.center[1] + spec.radius))


def test_thesis_preset_refuses_zero_drones() -> None:
    """A preset with no drones is a GeneratorError."""
    with pytest.raises(GeneratorError):
        thesis_preset(drones=0)


# --------------------------------------------------------------------------------------------
# Hermite fitting


vec = st.tuples(*[st.floats(-5.0, 5.0)] * 3)


@st.composite
def knot_lists(draw: st.DrawFn) -> list[Knot]:
    n = draw(st.integers(2, 5))
    gaps = draw(st.lists(st.floats(0.2, 5.0), min_size=n - 1, max_size=n - 1))
    times = list(itertools.accumulate([draw(st.floats(-3.0, 3.0)), *gaps]))
    return [Knot(t, draw(vec), draw(vec), draw(vec), draw(st.floats(-3, 3)),
                 draw(st.floats(-3, 3))) for t in times]


@settings(max_examples=60, deadline=None)
@given(knots=knot_lists())
def test_quintic_hermite_matches_every_knot_state(knots: list[Knot]) -> None:
    """The fit has p, v, a, yaw and yaw rate of each knot on both sides of it (C2 position)."""
    tr = Trajectory(quintic_hermite(knots))
    t0 = knots[0].t
    assert tr.duration == pytest.approx(knots[-1].t - t0)
    for i, k in enumerate(knots):
        t = k.t - t0
        sides = []
        if i > 0:
            sides.append(tr.sample(t - 1e-9))
        if i < len(knots) - 1:
            sides.append(tr.sample(t + 1e-9) if i > 0 else tr.sample(1e-12))
        for s in sides:
            assert (s.x, s.y, s.z) == pytest.approx(k.p, abs=1e-6)
            assert (s.vx, s.vy, s.vz) == pytest.approx(k.v, abs=1e-5)
            assert (s.ax, s.ay, s.az) == pytest.approx(k.a, abs=1e-4)
            assert s.yaw == pytest.approx(k.yaw, abs=1e-6)
            assert s.yaw_rate == pytest.approx(k.yaw_rate, abs=1e-5)


def test_fit_curve_reproduces_a_quintic_exactly() -> None:
    """A quintic polynomial curve is reproduced by the fit between its knots, not just at them."""
    def curve(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float],
                                 tuple[float, float, float], float, float]:
        x = (t**5 - 3 * t**3 + t, 5 * t**4 - 9 * t**2 + 1, 20 * t**3 - 18 * t)
        return (x[0], -x[0], 1.0), (x[1], -x[1], 0.0), (x[2], -x[2], 0.0), 0.5 * t, 0.5
    tr = Trajectory(fit_curve(curve, [0.0, 0.7, 1.5, 2.0]))
    for t in np.linspace(0.0, 2.0, 57).tolist():
        s = tr.sample(t)
        p, v, _, w, _ = curve(t)
        assert (s.x, s.y, s.z, s.yaw) == pytest.approx((*p, w), abs=1e-9)
        if 0 < t < 2:
            assert (s.vx, s.vy) == pytest.approx(v[:2], abs=1e-8)


def test_hermite_refuses_non_increasing_times() -> None:
    """Knots out of time order raise GeneratorError."""
    with pytest.raises(GeneratorError, match="increase"):
        quintic_hermite([Knot(0.0, (0, 0, 0)), Knot(1.0, (1, 0, 0)), Knot(1.0, (2, 0, 0))])


# --------------------------------------------------------------------------------------------
# dense sampling


@settings(max_examples=30, deadline=None)
@given(knots=knot_lists(), extra=st.lists(st.floats(-2.0, 30.0), min_size=1, max_size=20))
def test_sample_dense_agrees_with_trajectory_sample(knots: list[Knot], extra: list[float]
                                                    ) -> None:
    """sample_dense gives Trajectory.sample's values for several trajectories, holds included."""
    a = Trajectory(quintic_hermite(knots))
    b = Trajectory(circle(radius=1.0, period=4.0, ease=1.0, yaw_mode="tangent"))
    times = sorted([0.0, a.duration, b.duration, *extra])
    got = sample_dense([a, b], times)
    for d, tr in enumerate((a, b)):
        for k, t in enumerate(times):
            s = tr.sample(t)
            assert got.pos[d, k].tolist() == pytest.approx([s.x, s.y, s.z], abs=1e-9)
            assert got.vel[d, k].tolist() == pytest.approx([s.vx, s.vy, s.vz], abs=1e-8)
            assert got.acc[d, k].tolist() == pytest.approx([s.ax, s.ay, s.az], abs=1e-7)
            assert got.yaw[d, k] == pytest.approx(s.yaw, abs=1e-9)
            assert got.yaw_rate[d, k] == pytest.approx(s.yaw_rate, abs=1e-8)


# --------------------------------------------------------------------------------------------
# waypoints


WP_TIMES = [0.0, 2.0, 3.5, 6.0, 9.0]
WP_POINTS = [(0.0, 0.0, 1.0, 0.0), (1.0, 0.5, 1.5, 1.0), (2.0, -0.5, 1.2, 3.0),
             (0.5, 1.0, 2.0, -2.9), (0.0, 0.0, 1.0, 0.0)]


def test_waypoints_pass_through_their_points() -> None:
    """The trajectory is at each waypoint at its time (yaw unwrapped the short way)."""
    tr = Trajectory(waypoints(WP_TIMES, WP_POINTS))
    yaws = np.unwrap([p[3] for p in WP_POINTS])
    assert tr.duration == pytest.approx(9.0)
    for t, p, w in zip(WP_TIMES, WP_POINTS, yaws.tolist(), strict=True):
        s = tr.sample(t)
        assert (s.x, s.y, s.z) == pytest.approx(p[:3], abs=1e-9)
        assert s.yaw == pytest.approx(w, abs=1e-9)


def test_waypoints_are_c2_and_at_rest_at_the_ends() -> None:
    """Velocity and acceleration are continuous at every interior waypoint, zero at the ends."""
    tr = Trajectory(waypoints([t + 5.0 for t in WP_TIMES], WP_POINTS))
    moving = 0.0
    for t in WP_TIMES[1:-1]:
        left, right = _knot_limits(tr, t)
        for name in ("vx", "vy", "vz", "ax", "ay", "az", "yaw_rate", "yaw_acc"):
            assert getattr(left, name) == pytest.approx(getattr(right, name), abs=1e-6), name
        moving += math.hypot(left.vx, left.vy, left.vz)
    assert moving > 0.1
    for t in (1e-9, tr.duration - 1e-9):
        s = tr.sample(t)
        assert max(abs(v) for v in (s.vx, s.vy, s.vz, s.yaw_rate)) < 1e-6
        assert max(abs(v) for v in (s.ax, s.ay, s.az)) < 1e-5


def test_two_waypoints_give_the_minimum_jerk_rest_to_rest_profile() -> None:
    """Between two points the path is p0 + (p1 - p0)(10s^3 - 15s^4 + 6s^5)."""
    tr = Trajectory(waypoints([0.0, 4.0], [(0.0, 1.0, 1.0), (2.0, -1.0, 3.0)]))
    for t in np.linspace(0.0, 4.0, 41).tolist():
        s = t / 4.0
        f = 10 * s**3 - 15 * s**4 + 6 * s**5
        p = tr.posvel(t)
        assert (p.x, p.y, p.z) == pytest.approx((2.0 * f, 1.0 - 2.0 * f, 1.0 + 2.0 * f),
                                                abs=1e-9)


def _jerk_cost(segs: list[Segment]) -> float:
    """Integral of squared jerk, from central differences of the acceleration."""
    tr = Trajectory(segs)
    h = 1e-5
    t = np.linspace(h, tr.duration - h, 6001)
    acc = sample_dense([tr], np.concatenate([t - h, t + h])).acc[0]
    jerk = (acc[t.size:] - acc[:t.size]) / (2 * h)
    return float(np.trapezoid(np.sum(jerk**2, axis=-1), t))


def test_waypoint_knot_states_minimise_jerk() -> None:
    """Perturbing any interior knot velocity or acceleration increases the jerk integral."""
    times = [0.0, 2.0, 3.5, 6.0]
    pts = [(0.0, 0.0, 1.0), (1.0, 0.5, 1.5), (2.0, -0.5, 1.2), (0.5, 1.0, 2.0)]
    segs = waypoints(times, pts)
    tr = Trajectory(segs)
    knots = []
    for i, t in enumerate(times):
        s = tr.sample(t) if i < len(times) - 1 else tr.sample(t - 1e-12)
        knots.append(Knot(t, (s.x, s.y, s.z), (s.vx, s.vy, s.vz), (s.ax, s.ay, s.az)))
    best = _jerk_cost(segs)
    for i in (1, 2):
        for field in ("v", "a"):
            for axis in range(3):
                for delta in (-0.05, 0.05):
                    k = knots[i]
                    vals = list(getattr(k, field))
                    vals[axis] += delta
                    new = (vals[0], vals[1], vals[2])
                    changed = (dataclasses.replace(k, v=new) if field == "v"
                               else dataclasses.replace(k, a=new))
                    trial = [*knots[:i], changed, *knots[i + 1:]]
                    assert _jerk_cost(quintic_hermite(trial)) > best


@pytest.mark.parametrize(("times", "points", "match"), [
    ([0.0], [(0, 0, 0)], "at least 2"),
    ([0.0, 1.0], [(0, 0, 0)], "times"),
    ([0.0, 1.0, 1.0], [(0, 0, 0)] * 3, "increase"),
    ([0.0, 2.0, 1.0], [(0, 0, 0)] * 3, "increase"),
    ([0.0, 1.0], [(0, 0, 0), (1, 1, 1, 0)], "same form"),
    ([0.0, 1.0], [(0, 0), (1, 1)], "same form"),
    ([0.0, math.nan], [(0, 0, 0), (1, 1, 1)], "finite"),
])
def test_waypoints_refuse_bad_input(times: list[float], points: list[tuple[float, ...]],
                                    match: str) -> None:
    """Too few, unordered, mixed-width or non-finite waypoints raise GeneratorError."""
    with pytest.raises(GeneratorError, match=match):
        waypoints(times, points)
