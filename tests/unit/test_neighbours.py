"""The neighbour table: newest value per owner, expiry, ordering by epoch and sequence."""

from __future__ import annotations

import pytest

from swarmd.core.neighbours import (
    ACCEPTED,
    DUPLICATE,
    NOT_A_NEIGHBOUR,
    REPLAY,
    STALE,
    NeighbourTable,
)


def test_join_then_newest_value_is_used() -> None:
    """The first value of an owner is a join; later values replace it."""
    t = NeighbourTable(0.5)
    reason, ev = t.update("b", 1, 1, 2.0, 1.0, now=10.0)
    assert reason == ACCEPTED and ev is not None and ev.kind == "join"
    assert t.update("b", 1, 2, 2.5, 1.0, now=10.1) == (ACCEPTED, None)
    assert t.collect(10.2)[0] == [2.5]


@pytest.mark.parametrize(("seq", "reason"), [(5, DUPLICATE), (4, STALE), (1, STALE)])
def test_duplicates_and_out_of_order_are_ignored(seq: int, reason: str) -> None:
    """A sequence number not above the newest one is refused and the value kept."""
    t = NeighbourTable(0.5)
    t.update("b", 1, 5, 3.0, 1.0, now=0.0)
    assert t.update("b", 1, seq, 9.0, 1.0, now=0.1)[0] == reason
    assert t.collect(0.1)[0] == [3.0]


def test_expiry_drops_the_owner_and_reports_it() -> None:
    """A value older than the expiry interval is not used and yields one expire event."""
    t = NeighbourTable(0.5)
    t.update("b", 1, 1, 3.0, 1.0, now=0.0)
    assert t.collect(0.5)[0] == [3.0]
    gammas, events = t.collect(0.51)
    assert gammas == []
    assert [(e.kind, e.peer) for e in events] == [("expire", "b")]
    assert events[0].age_s == pytest.approx(0.51)
    assert t.collect(0.6) == ([], [])
    assert "b" not in t


def test_restarted_peer_with_higher_epoch_is_accepted() -> None:
    """A higher boot epoch is a restart: accepted even with a lower sequence number."""
    t = NeighbourTable(0.5)
    t.update("b", 100, 50, 3.0, 1.0, now=0.0)
    reason, ev = t.update("b", 200, 1, 0.0, 1.0, now=0.1)
    assert reason == ACCEPTED and ev is not None and ev.kind == "restart"
    assert t.collect(0.1)[0] == [0.0]


def test_lower_epoch_is_a_replay_even_after_expiry() -> None:
    """Frames of an older boot are refused, also once the owner has expired."""
    t = NeighbourTable(0.5)
    t.update("b", 200, 10, 3.0, 1.0, now=0.0)
    assert t.update("b", 100, 99, 1.0, 1.0, now=0.1)[0] == REPLAY
    t.collect(5.0)  # expire
    assert t.update("b", 100, 99, 1.0, 1.0, now=5.1)[0] == REPLAY
    assert t.update("b", 200, 10, 1.0, 1.0, now=5.1)[0] == DUPLICATE
    reason, ev = t.update("b", 200, 11, 1.0, 1.0, now=5.2)
    assert reason == ACCEPTED and ev is not None and ev.kind == "join"


def test_prediction_refers_values_to_the_callers_instant() -> None:
    """With prediction on, a fresh value is advanced by gamma_dot times its age."""
    plain = NeighbourTable(1.0)
    pred = NeighbourTable(1.0, predict=True)
    for t in (plain, pred):
        t.update("b", 1, 1, 3.0, 0.5, now=0.0)
    assert plain.collect(0.2)[0] == [3.0]
    assert pred.collect(0.2)[0] == [pytest.approx(3.1)]


def test_topology_limits_who_counts() -> None:
    """Owners outside the configured neighbour set are refused."""
    t = NeighbourTable(0.5, allowed=frozenset({"b"}))
    assert t.update("c", 1, 1, 3.0, 1.0, now=0.0)[0] == NOT_A_NEIGHBOUR
    assert t.update("b", 1, 1, 3.0, 1.0, now=0.0)[0] == ACCEPTED
    assert t.collect(0.0)[0] == [3.0]


def test_drop_removes_at_once() -> None:
    """drop() (e.g. a liveliness token went away) removes the owner and returns an event."""
    t = NeighbourTable(0.5)
    t.update("b", 1, 1, 3.0, 1.0, now=0.0)
    ev = t.drop("b")
    assert ev is not None and ev.kind == "expire"
    assert t.collect(0.0)[0] == []
    assert t.drop("b") is None


def test_bad_expiry_is_refused() -> None:
    """A non-positive expiry interval is a programming error."""
    with pytest.raises(ValueError, match="expiry"):
        NeighbourTable(0.0)
