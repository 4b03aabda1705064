"""Property tests of trajectory evaluation (swarmd/core/trajectory.py)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from swarmd.core.trajectory import (
    Segment,
    Trajectory,
    bezier_to_power,
    enu_to_ned,
    enu_to_ned_vel,
    ned_to_enu,
    ned_to_enu_vel,
)

coord = st.floats(-10.0, 10.0, allow_nan=False)
durations = st.floats(0.2, 10.0, allow_nan=False)


@st.composite
def timings(draw: st.DrawFn) -> tuple[float, ...]:
    """A non-decreasing cubic timing law from 0 to 1."""
    a, b = sorted(draw(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=2)))
    return (0.0, a, b, 1.0)


@st.composite
def segments(draw: st.DrawFn, start: tuple[float, float, float, float] | None = None
             ) -> Segment:
    """A random segment, optionally starting at a given pose (for continuous chains)."""
    pts = [list(draw(st.lists(coord, min_size=n, max_size=n))) for n in (6, 6, 6, 4)]
    if start is not None:
        for p, s in zip(pts, start, strict=True):
            p[0] = s
    return Segment(draw(durations), tuple(pts[0]), tuple(pts[1]), tuple(pts[2]),
                   tuple(pts[3]), draw(timings()))


@st.composite
def chains(draw: st.DrawFn) -> list[Segment]:
    """1..4 segments, each starting where the previous one ends (C0)."""
    segs = [draw(segments())]
    for _ in range(draw(st.integers(0, 3))):
        last = segs[-1]
        segs.append(draw(segments(start=(last.x[-1], last.y[-1], last.z[-1], last.yaw[-1]))))
    return segs


def _bezier(points: tuple[float, ...], u: float) -> float:
    """Bezier curve value by the Bernstein sum (independent of the power-basis code)."""
    n = len(points) - 1
    return sum(math.comb(n, i) * u**i * (1 - u) ** (n - i) * p for i, p in enumerate(points))


def _values(s: object, names: tuple[str, ...]) -> list[float]:
    return [float(getattr(s, n)) for n in names]


POS = ("x", "y", "z", "yaw")
VEL = ("vx", "vy", "vz", "yaw_rate")
ACC = ("ax", "ay", "az", "yaw_acc")


@settings(max_examples=60, deadline=None)
@given(segs=chains(), where=st.floats(0.05, 0.95), seg_pick=st.integers(0, 3))
def test_velocity_and_acceleration_match_finite_differences(
        segs: list[Segment], where: float, seg_pick: int) -> None:
    """Inside a segment velocity is the derivative of position, acceleration that of velocity."""
    tr = Trajectory(segs)
    k = seg_pick % len(segs)
    t0 = sum(s.duration for s in segs[:k])
    d = segs[k].duration
    t = t0 + where * d
    h = 1e-6 * d
    lo, mid, hi = tr.sample(t - h), tr.sample(t), tr.sample(t + h)
    for p, v, a in zip(POS, VEL, ACC, strict=True):
        fd_v = (getattr(hi, p) - getattr(lo, p)) / (2 * h)
        fd_a = (getattr(hi, v) - getattr(lo, v)) / (2 * h)
        scale_v = 1.0 + abs(fd_v) + 100.0 / d
        scale_a = 1.0 + abs(fd_a) + 100.0 / d**2
        assert abs(getattr(mid, v) - fd_v) <= 1e-4 * scale_v, (p, getattr(mid, v), fd_v)
        assert abs(getattr(mid, a) - fd_a) <= 1e-4 * scale_a, (v, getattr(mid, a), fd_a)
    pv = tr.posvel(t)
    assert _values(pv, POS + VEL) == _values(mid, POS + VEL)


@settings(max_examples=60, deadline=None)
@given(seg=segments(), where=st.floats(0.0, 1.0))
def test_position_is_the_bezier_of_the_timing_law(seg: Segment, where: float) -> None:
    """Inside a segment the pose is B(zeta(tau)) computed from the Bernstein form."""
    tr = Trajectory([seg])
    t = where * seg.duration
    if not 0.0 < t < seg.duration:
        return
    zeta = _bezier(seg.timing, t / seg.duration)
    s = tr.sample(t)
    for name, pts in zip(POS, (seg.x, seg.y, seg.z, seg.yaw), strict=True):
        assert math.isclose(getattr(s, name), _bezier(pts, zeta), rel_tol=1e-9, abs_tol=1e-9)


@settings(max_examples=60, deadline=None)
@given(segs=chains())
def test_each_segment_passes_through_its_first_and_last_control_points(
        segs: list[Segment]) -> None:
    """At each segment's start and end time the pose equals its first and last control point."""
    tr = Trajectory(segs)
    t0 = 0.0
    for seg in segs:
        start = tr.sample(t0)
        end_t = t0 + seg.duration
        # approach the end from inside the segment (the next segment starts at end_t)
        end = tr.sample(end_t - 1e-9 * seg.duration) if end_t < tr.duration else tr.sample(end_t)
        for name, pts in zip(POS, (seg.x, seg.y, seg.z, seg.yaw), strict=True):
            assert math.isclose(getattr(start, name), pts[0], abs_tol=1e-9)
            assert math.isclose(getattr(end, name), pts[-1], abs_tol=1e-5)
        t0 = end_t


@settings(max_examples=60, deadline=None)
@given(segs=chains())
def test_pose_is_continuous_across_segment_boundaries(segs: list[Segment]) -> None:
    """Approaching a knot from the left and from the right gives the same pose."""
    tr = Trajectory(segs)
    t = 0.0
    for seg in segs[:-1]:
        t += seg.duration
        eps = 1e-11
        left, right = tr.sample(t - eps), tr.sample(t + eps)
        for name in POS:
            assert abs(getattr(left, name) - getattr(right, name)) <= 1e-6, name


@settings(max_examples=40, deadline=None)
@given(segs=chains(), before=st.floats(1e-9, 1e6), after=st.floats(1e-9, 1e6))
def test_holds_end_poses_with_zero_velocity_outside_the_mission(
        segs: list[Segment], before: float, after: float) -> None:
    """Before 0 the start pose and after T_d the end pose are held, with zero rates."""
    tr = Trajectory(segs)
    first, last = segs[0], segs[-1]
    for t, seg, i in ((-before, first, 0), (0.0, first, 0),
                      (tr.duration, last, -1), (tr.duration + after, last, -1)):
        s = tr.sample(t)
        assert _values(s, POS) == [seg.x[i], seg.y[i], seg.z[i], seg.yaw[i]]
        assert _values(s, VEL + ACC) == [0.0] * 8
        pv = tr.posvel(t)
        assert _values(pv, POS) == [seg.x[i], seg.y[i], seg.z[i], seg.yaw[i]]
        assert _values(pv, VEL) == [0.0] * 4


@given(pts=st.lists(coord, min_size=2, max_size=7), u=st.floats(0.0, 1.0))
def test_power_basis_equals_bernstein_form(pts: list[float], u: float) -> None:
    """bezier_to_power gives a polynomial equal to the Bernstein sum everywhere on [0, 1]."""
    c = bezier_to_power(pts)
    assert math.isclose(sum(ck * u**k for k, ck in enumerate(c)), _bezier(tuple(pts), u),
                        abs_tol=1e-9)


def _same_angle(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, 2 * math.pi)) <= 1e-9


angles = st.floats(-20.0, 20.0)


@given(x=coord, y=coord, z=coord, yaw=angles)
def test_enu_ned_pose_conversion_is_an_involution(x: float, y: float, z: float, yaw: float
                                                  ) -> None:
    """Converting a pose ENU -> NED -> ENU gives it back (yaw up to whole turns)."""
    n = enu_to_ned(x, y, z, yaw)
    back = ned_to_enu(*n)
    assert back[:3] == (x, y, z)
    assert _same_angle(back[3], yaw)
    assert -math.pi <= n[3] <= math.pi


@given(vx=coord, vy=coord, vz=coord, rate=coord)
def test_enu_ned_velocity_conversion_is_an_involution(vx: float, vy: float, vz: float,
                                                      rate: float) -> None:
    """Converting a velocity ENU -> NED -> ENU gives it back exactly."""
    assert ned_to_enu_vel(*enu_to_ned_vel(vx, vy, vz, rate)) == (vx, vy, vz, rate)


def test_enu_ned_maps_known_directions() -> None:
    """East, north and up in ENU become NED's +y, +x and -z; facing east is NED yaw 90 deg."""
    assert enu_to_ned(1.0, 0.0, 0.0, 0.0)[:3] == (0.0, 1.0, -0.0)
    assert enu_to_ned(0.0, 1.0, 0.0, 0.0)[:3] == (1.0, 0.0, -0.0)
    assert enu_to_ned(0.0, 0.0, 2.0, 0.0)[:3] == (0.0, 0.0, -2.0)
    assert _same_angle(enu_to_ned(0, 0, 0, 0.0)[3], math.pi / 2)  # east
    assert _same_angle(enu_to_ned(0, 0, 0, math.pi / 2)[3], 0.0)  # north
    assert _same_angle(enu_to_ned(0, 0, 0, math.pi)[3], -math.pi / 2)  # west
    # yaw rates flip sign: ENU counts counter-clockwise from above, NED clockwise
    assert enu_to_ned_vel(1.0, 2.0, 3.0, 0.5) == (2.0, 1.0, -3.0, -0.5)
