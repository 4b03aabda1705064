"""Putting several drones' files on one time base: clock offsets from message ages.

Each file's log times are its own daemon's wall clock. A gamma message from drone j to drone i
carries j's send time (``sent_at``) and is logged at i's receive time, so its recorded age is
``recv_i - sent_j = delay + theta_i - theta_j``, where theta is each clock's offset from true
time. The smallest age in each direction bounds the offset difference (delays are >= 0):

    m_ji = min age j -> i = d_ji + theta_i - theta_j,   m_ij = d_ij + theta_j - theta_i
    =>  -m_ij <= theta_i - theta_j <= m_ji

and, if the smallest delays of the two directions are equal (a symmetric link, as NTP
assumes), theta_i - theta_j = (m_ji - m_ij) / 2 within ±(m_ji + m_ij) / 2. The pairwise
estimates are combined by least squares with the first file as the reference (theta = 0).
A pair heard in one direction only gives theta_i - theta_j <= m_ji, an upper bound; it is used
(taking the delay as zero) only when no two-way pair links the drone, and said so.

:func:`estimate_offsets` returns the offsets; :func:`aligned` maps a file's time to the
reference's. The estimate is applied when some offset is larger than its uncertainty, else the
clocks are taken to agree (one machine, or well-synchronised clocks).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmd.analysis.digest import Digest

__all__ = ["ClockOffsets", "estimate_offsets"]


@dataclass
class ClockOffsets:
    """theta per drone (seconds its clock is ahead of the reference's) and how it was found."""

    reference: str
    offsets: dict[str, float]
    uncertainty: dict[str, float]  # half-width of the interval the offset lies in, s
    pairs: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    applied: bool = False

    def shift(self, drone: str) -> float:
        """Seconds to subtract from ``drone``'s log times to put them on the reference clock."""
        return self.offsets.get(drone, 0.0) if self.applied else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"reference": self.reference, "applied": self.applied,
                "offsets_s": self.offsets, "uncertainty_s": self.uncertainty,
                "pairs": self.pairs, "notes": self.notes}


def estimate_offsets(digests: Sequence[Digest], *, apply: bool | None = None) -> ClockOffsets:
    """Clock offsets of every file's drone against the first one's (see the module docstring).

    ``apply=None`` applies them when one exceeds its uncertainty and 1 ms; True or False
    forces the choice.
    """
    ids = [d.drone for d in digests]
    ref = ids[0] if ids else ""
    index = {d: k for k, d in enumerate(ids)}
    min_age: dict[tuple[str, str], float] = {}  # (sender, receiver) -> min age
    for d in digests:
        for sender, link in d.links.items():
            if sender in index and math.isfinite(link.min_age_s):
                min_age[(sender, d.drone)] = link.min_age_s
    rows: list[tuple[int, int, float, float]] = []  # (i, j, theta_i - theta_j, half-width)
    pairs: list[dict[str, Any]] = []
    one_way: list[tuple[int, int, float]] = []
    done: set[frozenset[str]] = set()
    for (j, i), m_ji in sorted(min_age.items()):
        key = frozenset((i, j))
        if key in done:
            continue
        done.add(key)
        m_ij = min_age.get((i, j))
        if m_ij is None:
            one_way.append((index[i], index[j], m_ji))
            pairs.append({"a": i, "b": j, "one_way": True, "min_age_ba_s": m_ji})
            continue
        est = 0.5 * (m_ji - m_ij)
        half = 0.5 * (m_ji + m_ij)
        rows.append((index[i], index[j], est, half))
        pairs.append({"a": i, "b": j, "offset_a_minus_b_s": est, "bound_s": half,
                      "min_delay_s": half, "min_age_ba_s": m_ji, "min_age_ab_s": m_ij})
    n = len(ids)
    notes: list[str] = []
    theta = np.zeros(n)
    unc = np.full(n, math.inf)
    if n:
        unc[0] = 0.0
    linked = _solve(n, rows, theta, unc)
    for ki, kj, m in one_way:
        for a, b, sign in ((ki, kj, 1.0), (kj, ki, -1.0)):
            if a not in linked and b in linked:
                theta[a] = theta[b] + sign * m
                unc[a] = unc[b] + abs(m)
                linked.add(a)
                notes.append(f"{ids[a]}: heard in one direction only; its offset is an upper "
                             f"bound (taking the delay as zero)")
    for k in range(n):
        if k not in linked:
            notes.append(f"{ids[k]}: no gamma exchanged with the others; its clock is not "
                         f"aligned (offset taken as 0)")
            theta[k] = 0.0
    offsets = {ids[k]: float(theta[k]) for k in range(n)}
    uncert = {ids[k]: float(unc[k]) for k in range(n)}
    significant = any(abs(offsets[d]) > max(uncert[d], 1e-3) for d in ids
                      if math.isfinite(uncert[d]))
    co = ClockOffsets(ref, offsets, uncert, pairs, notes)
    co.applied = significant if apply is None else apply
    if n > 1 and not co.applied and apply is None:
        worst = max((abs(v) for v in offsets.values()), default=0.0)
        co.notes.append(f"clocks agree: every offset ({worst * 1e3:.2f} ms at most) is within "
                        f"its uncertainty or 1 ms; log times used as recorded")
    return co


def _solve(n: int, rows: list[tuple[int, int, float, float]], theta: Any, unc: Any) -> set[int]:
    """Least-squares offsets over the two-way pairs, per connected component of the reference."""
    linked = {0} if n else set()
    changed = True
    while changed:  # the component of the reference
        changed = False
        for i, j, _, _ in rows:
            if (i in linked) != (j in linked):
                linked.update((i, j))
                changed = True
    members = sorted(linked)
    if len(members) < 2:
        return linked
    col = {m: k for k, m in enumerate(members[1:])}  # theta_0 = 0 is fixed
    eqs = [(i, j, est, half) for i, j, est, half in rows if i in linked and j in linked]
    a = np.zeros((len(eqs), len(col)))
    y = np.zeros(len(eqs))
    w = np.zeros(len(eqs))
    for r, (i, j, est, half) in enumerate(eqs):
        if i in col:
            a[r, col[i]] = 1.0
        if j in col:
            a[r, col[j]] = -1.0
        y[r] = est
        w[r] = 1.0 / max(half, 1e-6)
    sol = np.linalg.lstsq(a * w[:, None], y * w, rcond=None)[0]
    for m, k in col.items():
        theta[m] = sol[k]
        # the tightest pair bound along a direct link to an already-placed drone
        best = math.inf
        for i, j, _, half in eqs:
            if m in (i, j):
                other = j if m == i else i
                base = 0.0 if other == 0 else 0.0 if not math.isfinite(unc[other]) else unc[other]
                best = min(best, half + base)
        unc[m] = best
    return linked
