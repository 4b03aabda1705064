"""The connectivity condition (1.11) and the convergence bound (1.12), measured from the logs.

The thesis (1.4, 1.5) asks of the communication graph Gamma(t) that, for some window T > 0 and
level mu in (0, 1],

    (1 / (N T)) ∫_t^{t+T} Q L(tau) Q^T dtau >= mu I_{N-1}   for all t          (1.11)

with L the graph Laplacian and Q an orthonormal basis of the complement of 1_N; then the
coordination error decays at least at the rate (a/b) N mu / (T (1 + (a/b) N T)^2) (1.12), plus
the path-following error's own rate.

What is recorded is each drone's own neighbour set: a peer joins it with its first accepted
value and leaves it when the value expires (``/neighbours`` join/expire/restart/gone). Drone i
uses j's gamma exactly while j is in i's set, so a_ij(t) = 1 then. The thesis's graph is
undirected; here the edge weight is (a_ij + a_ji) / 2, which equals the thesis's graph when
every link works both ways. From the piecewise-constant Laplacian we integrate exactly over
sliding windows [t, t + T] (start every T/4, at most 0.1 s apart), take the smallest
eigenvalue of the integral over N T, and report its minimum over the consensus phase as
mu(T): the largest level for which (1.11) held throughout, for that T.

The measured decay: after each disturbance the coordination error e(t) = max |gamma_i -
gamma_j| rises and falls back; a least-squares fit of ln e(t) from 80 % of the peak down to
the noise floor gives the rate actually achieved. It is compared with (1.12) and with the rate
the linear model predicts for the time-averaged graph (the slowest root of s^2 + b s + a
lambda over the Laplacian's non-zero eigenvalues lambda), because (1.12) is a guaranteed lower
bound for the thesis's model, not a prediction, and it is only informative for windows long
enough that the graph is connected over them. The ``notes`` say when a figure means little.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from swarmd.core.law import convergence_bound

__all__ = ["DEFAULT_WINDOWS_S", "analyse_connectivity", "decay_episodes", "intervals_from_events",
           "mu_for_window", "orthonormal_complement"]

DEFAULT_WINDOWS_S = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0)


def orthonormal_complement(n: int) -> Any:
    """Q in R^{(n-1) x n} with Q 1 = 0 and Q Q^T = I."""
    centred = np.eye(n) - np.full((n, n), 1.0 / n)
    w, v = np.linalg.eigh(centred)
    return v[:, w > 0.5].T


def intervals_from_events(events: Sequence[tuple[float, str, str, float]], end_s: float,
                          shift_s: float = 0.0) -> dict[str, list[tuple[float, float]]]:
    """Per peer, the intervals it was in the neighbour set, from /neighbours events.

    join/restart/alive open an interval, expire/gone close it, and an interval still open at the
    end of the file closes at ``end_s``. ``shift_s`` is subtracted from every time (clock
    alignment).
    """
    open_at: dict[str, float] = {}
    out: dict[str, list[tuple[float, float]]] = {}
    for t, event, peer, _ in events:
        t -= shift_s
        if event in ("join", "restart"):
            open_at.setdefault(peer, t)
        elif event in ("expire", "gone") and peer in open_at:
            out.setdefault(peer, []).append((open_at.pop(peer), t))
    for peer, t0 in open_at.items():
        out.setdefault(peer, []).append((t0, end_s - shift_s))
    return out


def _segments(ids: Sequence[str], sets: Mapping[str, Mapping[str, list[tuple[float, float]]]],
              t0: float, t1: float) -> tuple[Any, list[Any]]:
    """Breakpoints b_0 = t0 < ... < b_K = t1 and the symmetrised Laplacian on each piece."""
    idx = {d: k for k, d in enumerate(ids)}
    cuts = {t0, t1}
    for peers in sets.values():
        for ivs in peers.values():
            for a, b in ivs:
                cuts.update(x for x in (a, b) if t0 < x < t1)
    points = np.array(sorted(cuts))
    n = len(ids)
    lap: list[Any] = []
    mids = 0.5 * (points[:-1] + points[1:])
    adj = np.zeros((len(mids), n, n))
    for receiver, peers in sets.items():
        i = idx.get(receiver)
        if i is None:
            continue
        for peer, ivs in peers.items():
            j = idx.get(peer)
            if j is None or j == i:
                continue
            for a, b in ivs:
                adj[(mids >= a) & (mids < b), i, j] = 1.0
    sym = 0.5 * (adj + np.transpose(adj, (0, 2, 1)))
    deg = sym.sum(axis=2)
    for k in range(len(mids)):
        lap.append(np.diag(deg[k]) - sym[k])
    return points, lap


def mu_for_window(points: Any, laps: Sequence[Any], n: int, window_s: float,
                  step_s: float | None = None) -> dict[str, Any]:
    """min over t of lambda_min((1/(N T)) ∫_t^{t+T} Q L Q^T) on [points[0], points[-1] - T]."""
    t0, t1 = float(points[0]), float(points[-1])
    if t1 - t0 < window_s:
        return {"window_s": window_s, "mu": None, "windows": 0}
    q = orthonormal_complement(n)
    m = np.array([q @ lp @ q.T for lp in laps])  # (K, n-1, n-1)
    dt = np.diff(points)
    cum = np.concatenate([np.zeros((1, n - 1, n - 1)),
                          np.cumsum(m * dt[:, None, None], axis=0)])
    step = step_s or min(window_s / 4.0, 0.1)
    starts = np.arange(t0, t1 - window_s + 1e-9, step)

    def integral(ts: Any) -> Any:
        k = np.clip(np.searchsorted(points, ts, side="right") - 1, 0, len(laps) - 1)
        return cum[k] + m[k] * (ts - points[k])[:, None, None]

    lam = np.empty(len(starts))
    for k in range(0, len(starts), 4096):  # in blocks: memory stays small for long phases
        s = starts[k:k + 4096]
        lam[k:k + 4096] = np.linalg.eigvalsh((integral(s + window_s) - integral(s))
                                             / (n * window_s))[:, 0]
    worst = int(np.argmin(lam))
    return {"window_s": window_s, "mu": float(max(lam[worst], 0.0)),
            "worst_at_s": float(starts[worst]), "windows": len(starts),
            "connected_fraction": float(np.mean(lam > 1e-9)),
            "mu_p5": float(np.quantile(lam, 0.05))}


def linear_rate(a: float, b: float, mean_laplacian: Any) -> float | None:
    """Slowest decay rate of gamma differences for d'' + b d' + a L d = 0 (a fixed graph)."""
    lams = np.linalg.eigvalsh(mean_laplacian)
    nonzero = [float(x) for x in lams if x > 1e-9]
    if len(nonzero) < len(lams) - 1:
        return 0.0  # disconnected on average: some difference does not decay
    rates = []
    for lam in nonzero:
        disc = b * b - 4.0 * a * lam
        rates.append((b - math.sqrt(disc)) / 2.0 if disc > 0 else b / 2.0)
    return min(rates) if rates else None


def decay_episodes(times: Sequence[float], errors: Sequence[float],
                   floor_s: float | None = None) -> list[dict[str, Any]]:
    """Disturbances (e above threshold) and the exponential decay rate fitted after each peak."""
    if len(times) < 10:
        return []
    e = np.asarray(errors, dtype=float)
    t = np.asarray(times, dtype=float)
    floor = float(np.quantile(e, 0.25)) if floor_s is None else floor_s
    thr = max(5.0 * floor, 0.05)
    above = e > thr
    out: list[dict[str, Any]] = []
    k = 0
    n = len(e)
    while k < n:
        if not above[k]:
            k += 1
            continue
        s = k
        while k < n and above[k]:
            k += 1
        seg = slice(s, k)
        p = s + int(np.argmax(e[seg]))
        peak = float(e[p])
        lo_level = max(2.0 * floor, 0.02 * peak, 1e-3)
        hi_level = 0.8 * peak
        r = p
        while r < n and e[r] > hi_level:
            r += 1
        f = r
        while f < n and e[f] > lo_level:
            f += 1
        ep: dict[str, Any] = {"start_s": float(t[s]), "peak_s": float(t[p]), "peak": peak,
                              "end_s": float(t[min(f, n - 1)]), "rate_per_s": None}
        if f - r >= 5 and t[f - 1] - t[r] >= 0.3:
            tt = t[r:f]
            ll = np.log(e[r:f])
            slope, icpt = np.polyfit(tt, ll, 1)
            resid = ll - (slope * tt + icpt)
            ss = float(np.sum((ll - ll.mean()) ** 2))
            ep.update(rate_per_s=float(-slope), fit_from_s=float(tt[0]), fit_to_s=float(tt[-1]),
                      r2=1.0 - float(np.sum(resid ** 2)) / ss if ss > 0 else None)
        else:
            ep["why_not"] = "too few samples between 80 % of the peak and the noise floor"
        out.append(ep)
    return out


def analyse_connectivity(
    ids: Sequence[str],
    sets: Mapping[str, Mapping[str, list[tuple[float, float]]]],
    phase: tuple[float, float] | None,
    gains: tuple[float, float],
    coordination: tuple[Sequence[float], Sequence[float]],
    windows_s: Sequence[float] = DEFAULT_WINDOWS_S,
    offset_s: float = 0.0,
) -> dict[str, Any]:
    """mu(T) and (1.12) per window over the consensus phase, and the measured decay rates.

    ``sets[receiver][peer]`` are the intervals peer was in receiver's neighbour set,
    ``phase`` the consensus phase (common start, last arrival), ``coordination`` the (times,
    errors) of the coordination error with times relative to ``offset_s``.
    """
    a, b = gains
    n = len(ids)
    notes: list[str] = []
    out: dict[str, Any] = {"drones": n, "a": a, "b": b, "windows": [], "episodes": [],
                           "notes": notes}
    if n < 2:
        notes.append("one drone: there is no graph, (1.11) and (1.12) do not apply")
        return out
    if phase is None or phase[1] - phase[0] <= 0.0:
        notes.append("no consensus phase found (no start and arrival in the files): "
                     "connectivity not evaluated")
        return out
    t0, t1 = phase
    out["phase_s"] = [t0 - offset_s, t1 - offset_s]
    points, laps = _segments(ids, sets, t0, t1)
    dt = np.diff(points)
    mean_lap = sum(lp * w for lp, w in zip(laps, dt, strict=True)) / (t1 - t0)
    q = orthonormal_complement(n)
    out["mu_whole_phase"] = float(max(np.linalg.eigvalsh(q @ mean_lap @ q.T / n)[0], 0.0))
    edge_time = [float(np.sum(dt[[k for k in range(len(laps))
                                   if np.any(laps[k] != 0)]])) if laps else 0.0]
    out["graph_nonempty_fraction"] = edge_time[0] / (t1 - t0)
    lin = linear_rate(a, b, mean_lap)
    out["linear_model_rate_per_s"] = lin
    for w in windows_s:
        res = mu_for_window(points, laps, n, w)
        mu = res["mu"]
        res["bound_1_12_per_s"] = (convergence_bound(a, b, n, w, mu)
                                   if mu is not None and mu > 0 else None)
        if mu is None:
            res["note"] = "window longer than the consensus phase"
        elif mu == 0.0:
            res["note"] = "the graph is not connected over some window this long: (1.11) fails"
        out["windows"].append(res)
    eps = decay_episodes(*coordination)
    out["episodes"] = eps
    valid = [r for r in out["windows"] if r.get("bound_1_12_per_s")]
    if any(r["mu"] == 0.0 for r in out["windows"]) and not valid:
        notes.append("(1.11) fails for every window tried: the graph was disconnected too long")
    if valid and lin is not None and any(r["bound_1_12_per_s"] > lin for r in valid):
        notes.append("(1.12) falls as T grows and grows without bound as T -> 0 while the "
                     "graph stays connected; for the shortest windows here it exceeds the "
                     "linear model's own rate, so at those T it is not a rate this law can "
                     "reach: read the bound at windows where it is below the linear-model rate")
    notes.append("the graph is taken from each drone's own neighbour set, symmetrised "
                 "((a_ij + a_ji) / 2); (1.11) is stated for an undirected graph without delays")
    notes.append("the measured decay includes the path-following term alpha and the vehicles' "
                 "lag, which (1.12) adds as a separate rate; a measured rate above the bound is "
                 "consistent with the theory, one below it is not")
    if not eps:
        notes.append("no disturbance: the coordination error never rose above its threshold "
                     "(5 x its noise floor, at least 0.05 s), so no decay rate is measured")
    for ep in eps:
        if ep["rate_per_s"] is not None:
            ep["meets_bound"] = {f"{r['window_s']:g}": ep["rate_per_s"] >= r["bound_1_12_per_s"]
                                 for r in valid}
    return out
