"""The coordination law (ALGORITHM.md section 2): terms, signs, bounds and equilibria."""

from __future__ import annotations

import math

import pytest

from swarmd.core.law import (
    Gains,
    LawState,
    convergence_bound,
    critical_b,
    initial_state,
    step,
)
from swarmd.core.trajectory import Segment, Trajectory

LINEAR = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)


def line(length: float = 10.0, duration: float = 10.0) -> Trajectory:
    """x from 0 to ``length`` at constant speed, y = 0, z = 1."""
    xs = tuple(length * k / 5 for k in range(6))
    return Trajectory([Segment(duration, xs, (0.0,) * 6, (1.0,) * 6, (0.0,) * 4, LINEAR)])


def run_on_target(traj: Trajectory, gains: Gains, steps: int, dt: float) -> LawState:
    st = initial_state(gains)
    first = True
    for _ in range(steps):
        h = 0.0 if first else dt
        first = False
        # the step integrates first, so "on target" means at the target of the new gamma
        p = traj.posvel(st.gamma + (st.gamma_dot + st.gamma_ddot * h) * h)
        st = step(traj, st, gains, h, p.x, p.y, p.z).state
    return st


def test_on_target_without_neighbours_runs_at_the_desired_rate() -> None:
    """A drone exactly on its target with no neighbours keeps gamma_dot = gamma_dot_d."""
    traj = line()
    st = run_on_target(traj, Gains(), 100, 0.05)
    assert st.gamma_dot == pytest.approx(1.0, abs=1e-9)
    assert st.gamma == pytest.approx(99 * 0.05, abs=1e-9)  # the first step has dt = 0


@pytest.mark.parametrize("rate", [0.5, 1.5])
def test_gamma_dot_d_sets_the_mission_rate(rate: float) -> None:
    """gamma_dot converges to gamma_dot_d from its initial value of 1."""
    st = run_on_target(line(100.0, 100.0), Gains(gamma_dot_d=rate), 400, 0.05)
    assert st.gamma_dot == pytest.approx(rate, abs=1e-3)


def test_neighbour_term_pulls_towards_the_neighbours() -> None:
    """gamma_ddot gains a * (gamma_j - gamma_i) per neighbour."""
    traj = line()
    g = Gains(a=2.0, b=1.0, k_alpha=0.0)
    st = LawState(5.0, 1.0, 0.0)
    p = traj.posvel(5.0)
    r = step(traj, st, g, 0.0, p.x, p.y, p.z, [6.0, 5.5])
    assert r.neighbour_term == pytest.approx(-2.0 * ((5.0 - 6.0) + (5.0 - 5.5)))
    assert r.state.gamma_ddot == pytest.approx(3.0)
    off = step(traj, st, g, 0.0, p.x, p.y, p.z, [6.0, 5.5], use_neighbours=False)
    assert off.neighbour_term == 0.0 and off.state.gamma_ddot == 0.0


@pytest.mark.parametrize("gamma_dot", [1.0, -1.0])
def test_alpha_is_positive_when_behind_whatever_the_direction(gamma_dot: float) -> None:
    """With the planned velocity, a drone behind its target slows (or backs) the target."""
    traj = line()
    st = LawState(5.0, gamma_dot, 0.0)
    g = Gains(k_alpha=2.0, eps=0.01)
    r = step(traj, st, g, 0.0, 4.5, 0.0, 1.0)
    on = step(traj, st, g, 0.0, 5.0, 0.0, 1.0)
    assert r.alpha == pytest.approx(2.0 * 0.5 * 1.0 / 1.01)
    assert r.state.gamma_ddot == pytest.approx(on.state.gamma_ddot - r.alpha)


def test_chain_rule_alpha_changes_sign_when_going_back() -> None:
    """The chain-rule option flips alpha's sign once gamma_dot < 0 (the thesis's node does not)."""
    traj = line()
    g = Gains(k_alpha=2.0, chain_rule_alpha=True)
    assert step(traj, LawState(5.0, 1.0, 0.0), g, 0.0, 4.5, 0.0, 1.0).alpha > 0.0
    assert step(traj, LawState(5.0, -1.0, 0.0), g, 0.0, 4.5, 0.0, 1.0).alpha < 0.0


def test_alpha_is_finite_when_the_planned_velocity_is_zero() -> None:
    """eps keeps alpha finite (here zero) where the path has no velocity."""
    traj = line()
    r = step(traj, LawState(0.0, 1.0, 0.0), Gains(), 0.0, -1.0, 0.0, 1.0)
    assert math.isfinite(r.alpha) and r.alpha == 0.0


def test_semi_implicit_euler_integration() -> None:
    """gamma_dot is updated first, then gamma with the new gamma_dot."""
    traj = line()
    st = LawState(2.0, 1.0, 0.5)
    r = step(traj, st, Gains(), 0.1, 0.0, 0.0, 0.0)
    assert r.state.gamma_dot == pytest.approx(1.05)
    assert r.state.gamma == pytest.approx(2.0 + 1.05 * 0.1)


def test_gamma_stays_within_the_mission() -> None:
    """gamma is clamped to [0, T_d]; reaching T_d reports done."""
    traj = line()
    hi = step(traj, LawState(9.99, 1.0, 0.0), Gains(), 0.1, 10.0, 0.0, 1.0)
    assert hi.state.gamma == traj.duration and hi.done
    lo = step(traj, LawState(0.01, -1.0, 0.0), Gains(), 0.1, 0.0, 0.0, 1.0)
    assert lo.state.gamma == 0.0 and lo.state.gamma_dot == 0.0 and not lo.done


def test_optional_bounds_are_applied() -> None:
    """gamma_dot and gamma_ddot stay within the configured bounds."""
    traj = line()
    g = Gains(gamma_dot_min=0.0, gamma_dot_max=1.2, gamma_ddot_max=0.5)
    r = step(traj, LawState(5.0, 1.0, 10.0), g, 0.1, 0.0, 0.0, 1.0, [9.0])
    assert r.state.gamma_dot == 1.2
    assert abs(r.state.gamma_ddot) <= 0.5
    r2 = step(traj, LawState(5.0, 0.05, -10.0), g, 0.1, 9.0, 0.0, 1.0)
    assert r2.state.gamma_dot == 0.0


def test_setpoint_and_feed_forward() -> None:
    """The setpoint is p_d(gamma) led by lead_s along v_c = p_d'(gamma) * gamma_dot."""
    traj = line()
    r = step(traj, LawState(5.0, 0.5, 0.0), Gains(), 0.0, 5.0, 0.0, 1.0, lead_s=0.2)
    assert (r.vx, r.vy, r.vz) == (pytest.approx(0.5), 0.0, 0.0)
    assert r.x == pytest.approx(5.0 + 0.5 * 0.2)
    assert (r.y, r.z) == (0.0, 1.0)


def test_held_drone_target_stops_b_over_k_alpha_ahead() -> None:
    """A drone held still with no neighbours makes its target stop b / k_alpha metres ahead."""
    traj = line(100.0, 100.0)
    g = Gains(a=1.0, b=3.0, k_alpha=10.0, eps=1e-6)
    st = initial_state(g)
    for _ in range(4000):
        st = step(traj, st, g, 0.01, 0.0, 0.0, 1.0).state
    assert traj.posvel(st.gamma).x == pytest.approx(g.b / g.k_alpha, rel=1e-3)
    assert st.gamma_dot == pytest.approx(0.0, abs=1e-6)


def test_two_linked_drones_converge_without_overshoot_at_critical_damping() -> None:
    """With b^2 = 8a two linked drones' gamma difference decays monotonically to zero."""
    traj = line(100.0, 100.0)
    a = 1.0
    g = Gains(a=a, b=critical_b(a, 2), k_alpha=0.0)
    s1, s2 = LawState(0.0, 1.0, 0.0), LawState(2.0, 1.0, 0.0)
    diffs = []
    for _ in range(1500):
        r1 = step(traj, s1, g, 0.01, 0.0, 0.0, 1.0, [s2.gamma])
        r2 = step(traj, s2, g, 0.01, 0.0, 0.0, 1.0, [s1.gamma])
        s1, s2 = r1.state, r2.state
        diffs.append(s2.gamma - s1.gamma)
    assert diffs[-1] == pytest.approx(0.0, abs=1e-3)
    assert min(diffs) > -1e-6  # never crosses: no overshoot
    assert critical_b(a, 2) == pytest.approx(math.sqrt(8.0 * a))


def test_convergence_bound_matches_formula_1_12() -> None:
    """(a/b) N mu / (T (1 + (a/b) N T)^2)."""
    assert convergence_bound(2.0, 4.0, 3, 1.0, 0.5) == pytest.approx(0.5 * 3 * 0.5 / (1 + 1.5) ** 2)


@pytest.mark.parametrize("bad", [{"a": -1.0}, {"eps": 0.0}, {"b": math.nan},
                                 {"gamma_dot_min": 2.0, "gamma_dot_max": 1.0},
                                 {"gamma_ddot_max": 0.0}])
def test_bad_gains_are_refused(bad: dict[str, float]) -> None:
    """Negative, non-finite or inconsistent gains raise ValueError naming the gain."""
    with pytest.raises(ValueError, match=r"gamma|gain"):
        Gains(**bad)
