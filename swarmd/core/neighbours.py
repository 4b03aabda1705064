"""The neighbour table (ALGORITHM.md section 3): newest gamma per owner, with expiry.

Each value is kept with the receiver's local (monotonic) receive time. A value older than the
expiry interval is not used and its owner is dropped, which models lost links, switching
topology and failed drones. Ordering uses the sender's boot epoch and sequence number:

- same epoch: a higher sequence is accepted; an equal one is a ``duplicate``, a lower one
  ``stale`` (out of order);
- a higher epoch is a restarted peer: accepted, with a ``restart`` event;
- a lower epoch is a ``replay`` and refused, also after the peer expired (a tombstone keeps
  the last epoch and sequence seen), so epochs must grow across restarts: swarmd uses the
  wall-clock time of boot in ns.

Optionally (off by default, as in the thesis) a fresh value is predicted to the caller's instant
as gamma_j + gamma_dot_j * age, which removes the bias of comparing values up to a tick old.
"""

from __future__ import annotations

from typing import NamedTuple

ACCEPTED = ""
DUPLICATE = "duplicate"
STALE = "stale"
REPLAY = "replay"
NOT_A_NEIGHBOUR = "not_a_neighbour"


class NeighbourEvent(NamedTuple):
    """A change of the neighbour set, for the recorder: join, expire or restart."""

    kind: str
    peer: str
    epoch: int
    gamma: float
    age_s: float


class Neighbour:
    """The newest value of one owner."""

    __slots__ = ("epoch", "gamma", "gamma_dot", "mode", "owner", "recv_time", "sent_at", "seq")

    def __init__(self, owner: str, epoch: int, seq: int, gamma: float, gamma_dot: float,
                 recv_time: float, sent_at: float, mode: int) -> None:
        self.owner = owner
        self.epoch = epoch
        self.seq = seq
        self.gamma = gamma
        self.gamma_dot = gamma_dot
        self.recv_time = recv_time
        self.sent_at = sent_at
        self.mode = mode


class NeighbourTable:
    """Newest gamma per owner; ``collect(now)`` gives the fresh values and expiry events."""

    def __init__(self, expiry_s: float, *, predict: bool = False,
                 allowed: frozenset[str] | None = None) -> None:
        if not expiry_s > 0.0:
            raise ValueError(f"expiry must be > 0 s, got {expiry_s!r}")
        self.expiry_s = expiry_s
        self.predict = predict
        self.allowed = allowed
        self._live: dict[str, Neighbour] = {}
        self._tomb: dict[str, tuple[int, int]] = {}

    def __len__(self) -> int:
        return len(self._live)

    def __contains__(self, owner: object) -> bool:
        return owner in self._live

    def get(self, owner: str) -> Neighbour | None:
        return self._live.get(owner)

    def update(self, owner: str, epoch: int, seq: int, gamma: float, gamma_dot: float,
               now: float, sent_at: float = 0.0, mode: int = 2
               ) -> tuple[str, NeighbourEvent | None]:
        """Offer one received value; returns (reason, event). reason "" means accepted."""
        if self.allowed is not None and owner not in self.allowed:
            return NOT_A_NEIGHBOUR, None
        cur = self._live.get(owner)
        if cur is not None:
            if epoch == cur.epoch:
                if seq == cur.seq:
                    return DUPLICATE, None
                if seq < cur.seq:
                    return STALE, None
                cur.seq = seq
                cur.gamma = gamma
                cur.gamma_dot = gamma_dot
                cur.recv_time = now
                cur.sent_at = sent_at
                cur.mode = mode
                return ACCEPTED, None
            if epoch < cur.epoch:
                return REPLAY, None
            self._live[owner] = Neighbour(owner, epoch, seq, gamma, gamma_dot, now, sent_at, mode)
            return ACCEPTED, NeighbourEvent("restart", owner, epoch, gamma, 0.0)
        tomb = self._tomb.get(owner)
        if tomb is not None:
            t_epoch, t_seq = tomb
            if epoch < t_epoch:
                return REPLAY, None
            if epoch == t_epoch and seq <= t_seq:
                return REPLAY if seq < t_seq else DUPLICATE, None
            del self._tomb[owner]
        self._live[owner] = Neighbour(owner, epoch, seq, gamma, gamma_dot, now, sent_at, mode)
        return ACCEPTED, NeighbourEvent("join", owner, epoch, gamma, 0.0)

    def collect(self, now: float) -> tuple[list[float], list[NeighbourEvent]]:
        """Fresh gammas referred to ``now`` (predicted if enabled), and the expiries since last."""
        gammas: list[float] = []
        events: list[NeighbourEvent] = []
        expired: list[str] = []
        limit = self.expiry_s
        predict = self.predict
        for owner, n in self._live.items():
            age = now - n.recv_time
            if age > limit:
                expired.append(owner)
                events.append(NeighbourEvent("expire", owner, n.epoch, n.gamma, age))
            elif predict:
                gammas.append(n.gamma + n.gamma_dot * (age if age > 0.0 else 0.0))
            else:
                gammas.append(n.gamma)
        for owner in expired:
            n = self._live.pop(owner)
            self._tomb[owner] = (n.epoch, n.seq)
        return gammas, events

    def snapshot(self, now: float) -> list[dict[str, float | int | str]]:
        """The live neighbours with their age, for status."""
        return [{"peer": n.owner, "gamma": n.gamma, "gamma_dot": n.gamma_dot,
                 "age_s": now - n.recv_time, "epoch": n.epoch, "seq": n.seq}
                for n in self._live.values()]

    def drop(self, owner: str) -> NeighbourEvent | None:
        """Drop ``owner`` now (e.g. its liveliness token went away); returns the expire event."""
        n = self._live.pop(owner, None)
        if n is None:
            return None
        self._tomb[owner] = (n.epoch, n.seq)
        return NeighbourEvent("expire", owner, n.epoch, n.gamma, 0.0)
