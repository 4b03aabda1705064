"""Setpoint bounds: geofence, step from the current pose, speed cap."""

from __future__ import annotations

import math

import pytest

from swarmd.core.safety import Fence, bound_setpoint

BOX = Fence(lo=(-2.0, -2.0, 0.2), hi=(2.0, 2.0, 3.0), max_step_m=1.0, max_speed=2.0)


def test_inside_everything_is_unchanged() -> None:
    """A setpoint inside every limit passes through untouched and unmarked."""
    b = bound_setpoint(0.5, 0.5, 1.0, 0.1, 0.0, 0.0, BOX, (0.4, 0.5, 1.0))
    assert b == (0.5, 0.5, 1.0, 0.1, 0.0, 0.0, False, "")


def test_fence_clamps_position_and_outward_velocity() -> None:
    """Outside the box the position is clamped and the velocity towards the face zeroed."""
    b = bound_setpoint(2.5, 0.0, 0.0, 1.0, 0.5, -0.5, BOX, None)
    assert (b.x, b.y, b.z) == (2.0, 0.0, 0.2)
    assert (b.vx, b.vy, b.vz) == (0.0, 0.5, 0.0)
    assert b.bounded and b.reason == "fence"
    assert BOX.contains(b.x, b.y, b.z)


def test_step_limit_pulls_the_setpoint_towards_the_vehicle() -> None:
    """A setpoint farther than max_step_m from the pose is moved onto that sphere."""
    b = bound_setpoint(1.5, 0.0, 1.0, 0.0, 0.0, 0.0, BOX, (-1.0, 0.0, 1.0))
    assert math.dist((b.x, b.y, b.z), (-1.0, 0.0, 1.0)) == pytest.approx(1.0)
    assert b.bounded and "step" in b.reason


def test_speed_cap() -> None:
    """The velocity feed-forward is scaled down to max_speed, keeping its direction."""
    b = bound_setpoint(0.0, 0.0, 1.0, 3.0, 4.0, 0.0, BOX, (0.0, 0.0, 1.0))
    assert math.hypot(b.vx, b.vy) == pytest.approx(2.0)
    assert b.vy / b.vx == pytest.approx(4.0 / 3.0)
    assert b.reason == "speed"


def test_bad_fence_is_refused() -> None:
    """A box with min above max, or a non-positive limit, is refused."""
    with pytest.raises(ValueError, match="geofence"):
        Fence(lo=(1.0, 0.0, 0.0), hi=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="max_step"):
        Fence(max_step_m=0.0)
