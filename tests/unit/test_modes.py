"""The mode machine of ALGORITHM.md section 4, over its whole transition table."""

from __future__ import annotations

import pytest

from swarmd.core.modes import ExitCode, Mode, Service, mission_complete, request

I, T, C = Mode.IDLE, Mode.TRAJECTORY, Mode.CONSENSUS  # noqa: E741 - reads as a table
TR, CO = Service.TRAJECTORY, Service.CONSENSUS
S, E, A, F = ExitCode.SUCCESS, ExitCode.ESCALATION, ExitCode.ALREADY_DONE, ExitCode.FAILURE

TABLE = [
    # mode, service, start, -> success, exit code, new mode, restart
    (I, TR, True, True, S, T, True),
    (T, TR, True, True, A, T, False),
    (C, TR, True, True, A, C, False),
    (I, TR, False, True, A, I, False),
    (T, TR, False, True, S, I, False),
    (C, TR, False, True, S, I, False),
    (I, CO, True, True, S, C, True),
    (T, CO, True, True, E, C, False),
    (C, CO, True, True, A, C, False),
    (I, CO, False, True, A, I, False),
    (T, CO, False, True, S, I, False),
    (C, CO, False, True, S, I, False),
]


@pytest.mark.parametrize(("mode", "service", "start", "ok", "code", "new", "restart"), TABLE)
def test_transition_table(mode: Mode, service: Service, start: bool, ok: bool, code: ExitCode,
                          new: Mode, restart: bool) -> None:
    """Each (mode, service, start/stop) answers the documented exit code and next mode."""
    r = request(mode, service, start)
    assert (r.success, r.exit_code, r.mode, r.restart) == (ok, code, new, restart)
    assert r.reason


@pytest.mark.parametrize(("mode", "service"), [(I, TR), (I, CO), (T, CO)])
def test_start_with_failure_reason_changes_nothing(mode: Mode, service: Service) -> None:
    """A start whose precondition fails answers FAILURE with the reason and keeps the mode."""
    r = request(mode, service, True, failure="no position yet")
    assert (r.success, r.exit_code, r.mode) == (False, F, mode)
    assert r.reason == "no position yet"


@pytest.mark.parametrize("mode", [T, C])
def test_stop_never_fails(mode: Mode) -> None:
    """A stop succeeds even when a failure reason is given: stopping is always allowed."""
    r = request(mode, TR, False, failure="vehicle link down")
    assert r.success and r.mode is I


@pytest.mark.parametrize("mode", [T, C])
def test_mission_complete_returns_to_idle_and_allows_restart(mode: Mode) -> None:
    """When gamma reaches T_d the active mode stops, and either mode can start again."""
    after = mission_complete(mode)
    assert after is I
    assert request(after, TR, True).exit_code is S
    assert request(after, CO, True).exit_code is S


def test_exit_codes_match_the_thesis_srv() -> None:
    """The exit code values are the thesis's srv constants (figure 3.2)."""
    assert [int(c) for c in (S, E, A, F)] == [0, 1, 2, 3]
