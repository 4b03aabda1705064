"""The coordination law (ALGORITHM.md section 2; thesis 1.9 and 1.10).

    alpha       = k_alpha * (v . e_p) / (|v| + eps),   v = p_d'(gamma)   (planned path velocity)
    gamma_ddot  = gamma_ddot_d - b (gamma_dot - gamma_dot_d) - a sum_j (gamma - gamma_j) - alpha

integrated by semi-implicit Euler with the caller's dt. One call of :func:`step` does, in order:

1. integrate the previous tick's gamma_ddot over ``dt`` (gamma_dot first, then gamma), apply the
   optional bounds and keep gamma in [0, T_d];
2. evaluate the trajectory at the new gamma: the setpoint p_c = p_d(gamma) with velocity
   feed-forward p_d'(gamma) * gamma_dot;
3. from the measured position compute e_p = p_c - p, alpha, the neighbour term and the new
   gamma_ddot, stored in the returned state for the next call.

So the gamma a drone publishes after a step is valid at the instant of the step, and the
neighbours' values the caller passes should be referred to that same instant (prediction).
Everything is plain floats: a step allocates its result tuples and nothing else.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

from .trajectory import Trajectory


@dataclass(frozen=True, slots=True)
class Gains:
    """Gains and references of the law. See the README ("Choosing the gains") for the defaults.

    a: coordination gain (1/s^2 per second of gamma difference, per neighbour).
    b: rate damping towards gamma_dot_d (1/s).
    k_alpha: path-error correction (1/(m s)); alpha is in 1/s^2. The thesis uses 1.
    eps: keeps alpha finite when the planned velocity is zero (m/s).
    gamma_dot_d, gamma_ddot_d: the desired mission rate and its derivative.
    gamma_dot_min/max, gamma_ddot_max: optional bounds (None = unbounded).
    chain_rule_alpha: use v = p_d'(gamma) * gamma_dot in alpha instead of the planned velocity.
    """

    a: float = 4.0
    b: float = 6.0
    k_alpha: float = 40.0
    eps: float = 0.02
    gamma_dot_d: float = 1.0
    gamma_ddot_d: float = 0.0
    gamma_dot_min: float | None = None
    gamma_dot_max: float | None = None
    gamma_ddot_max: float | None = None
    chain_rule_alpha: bool = False

    def __post_init__(self) -> None:
        for name in ("a", "b", "k_alpha", "eps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"gain {name} must be a finite number >= 0, got {v!r}")
        if not self.eps > 0.0:
            raise ValueError(f"gain eps must be > 0, got {self.eps!r}")
        if (self.gamma_dot_min is not None and self.gamma_dot_max is not None
                and self.gamma_dot_min > self.gamma_dot_max):
            raise ValueError("gamma_dot_min must not exceed gamma_dot_max")
        if self.gamma_ddot_max is not None and not self.gamma_ddot_max > 0.0:
            raise ValueError("gamma_ddot_max must be > 0")


class LawState(NamedTuple):
    """The integrator state: gamma and gamma_dot valid now, gamma_ddot to apply next."""

    gamma: float
    gamma_dot: float
    gamma_ddot: float


def initial_state(gains: Gains) -> LawState:
    """gamma(0) = 0, gamma_dot(0) = gamma_dot_d(0) (thesis 1.9)."""
    return LawState(0.0, gains.gamma_dot_d, 0.0)


class StepResult(NamedTuple):
    """The new state, the setpoint (p_c, v_c, yaw) and the law's diagnostics."""

    state: LawState
    x: float
    y: float
    z: float
    yaw: float
    vx: float
    vy: float
    vz: float
    yaw_rate: float
    alpha: float
    neighbour_term: float
    ex: float
    ey: float
    ez: float
    e_p: float
    done: bool  # gamma reached T_d


def step(traj: Trajectory, state: LawState, gains: Gains, dt: float,
         px: float, py: float, pz: float, neighbour_gammas: Iterable[float] = (),
         use_neighbours: bool = True, lead_s: float = 0.0) -> StepResult:
    """One tick of the law for one drone; pure. ``neighbour_gammas`` are fresh values only.

    ``lead_s`` moves the position setpoint ahead along the target's velocity (not e_p): an
    autopilot holds a position setpoint until the next one arrives, so without a lead of half a
    tick the vehicle trails its target by v dt / 2 and alpha slows the whole mission down.
    """
    gamma_dot = state.gamma_dot + state.gamma_ddot * dt
    lo = gains.gamma_dot_min
    hi = gains.gamma_dot_max
    if lo is not None and gamma_dot < lo:
        gamma_dot = lo
    elif hi is not None and gamma_dot > hi:
        gamma_dot = hi
    gamma = state.gamma + gamma_dot * dt
    t_end = traj.duration
    if gamma <= 0.0:
        gamma = 0.0
        if gamma_dot < 0.0:
            gamma_dot = 0.0
    elif gamma >= t_end:
        gamma = t_end
    done = gamma >= t_end

    pv = traj.posvel(gamma)
    ex = pv.x - px
    ey = pv.y - py
    ez = pv.z - pz
    vx, vy, vz = pv.vx, pv.vy, pv.vz
    if gains.chain_rule_alpha:
        vx *= gamma_dot
        vy *= gamma_dot
        vz *= gamma_dot
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    alpha = gains.k_alpha * (vx * ex + vy * ey + vz * ez) / (speed + gains.eps)

    nsum = 0.0
    if use_neighbours:
        for gj in neighbour_gammas:
            nsum += gamma - gj
    neighbour_term = -gains.a * nsum
    gamma_ddot = (gains.gamma_ddot_d - gains.b * (gamma_dot - gains.gamma_dot_d)
                  + neighbour_term - alpha)
    cap = gains.gamma_ddot_max
    if cap is not None:
        if gamma_ddot > cap:
            gamma_ddot = cap
        elif gamma_ddot < -cap:
            gamma_ddot = -cap
    if done and gamma_ddot > 0.0 and gamma_dot >= 0.0:
        gamma_ddot = 0.0

    cvx = pv.vx * gamma_dot
    cvy = pv.vy * gamma_dot
    cvz = pv.vz * gamma_dot
    return StepResult(
        LawState(gamma, gamma_dot, gamma_ddot),
        pv.x + cvx * lead_s, pv.y + cvy * lead_s, pv.z + cvz * lead_s, pv.yaw,
        cvx, cvy, cvz, pv.yaw_rate * gamma_dot,
        alpha, neighbour_term, ex, ey, ez, math.sqrt(ex * ex + ey * ey + ez * ez), done,
    )


def critical_b(a: float, n_drones: int) -> float:
    """The damping b that makes the gamma difference critically damped on a complete graph.

    For N drones linked to all others, d'' + b d' + N a d = 0 (ALGORITHM.md section 2), so
    b^2 = 4 N a.
    """
    return math.sqrt(4.0 * n_drones * a)


def convergence_bound(a: float, b: float, n: int, window_s: float, mu: float) -> float:
    """The thesis's convergence-rate term (1.12): (a/b) N mu / (T (1 + (a/b) N T)^2)."""
    r = a / b
    return r * n * mu / (window_s * (1.0 + r * n * window_s) ** 2)
