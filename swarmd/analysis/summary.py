"""``swarmd log summary``: what happened, from the drones' MCAP files.

Each file is read once (:func:`swarmd.analysis.digest.digest_file`, in parallel when there are
several files and cores), then the digests are put on one time base (clock offsets estimated
from message ages, :mod:`swarmd.analysis.merge`) and combined: arrival times and their spread,
the coordination error max |gamma_i - gamma_j| over the drones present, path-following error,
per-link statistics, ticks, setpoints, rejected frames, modes and control requests, and the
connectivity analysis of (1.11)/(1.12) (:mod:`swarmd.analysis.connectivity`).

Times in the report are seconds from the mission start (the scheduled common start when there
is one), on the first file's clock.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from swarmd.analysis.basic import coordination_error
from swarmd.analysis.connectivity import (
    DEFAULT_WINDOWS_S,
    analyse_connectivity,
    intervals_from_events,
)
from swarmd.analysis.digest import Digest, digest_file
from swarmd.analysis.merge import ClockOffsets, estimate_offsets
from swarmd.errors import SwarmdError

__all__ = ["format_text", "load_digests", "summarise", "summarise_files"]


def _digest_no_series(path: str) -> Digest:
    return digest_file(path, series=False)


def load_digests(paths: Sequence[str | Path], *, series: bool = False,
                 jobs: int | None = None) -> list[Digest]:
    """One digest per file, read in parallel over ``jobs`` processes (default: the cores)."""
    if not paths:
        raise SwarmdError("no files given")
    for p in paths:
        if not Path(p).is_file():
            raise SwarmdError(f"{p}: no such file")
    names = [str(p) for p in paths]
    jobs = min(len(names), jobs or os.cpu_count() or 1)
    fn = digest_file if series else _digest_no_series
    try:
        if jobs <= 1:
            return [fn(p) for p in names]
        with ProcessPoolExecutor(jobs) as pool:
            return list(pool.map(fn, names))
    except ValueError as exc:
        raise SwarmdError(str(exc)) from exc


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, nd)


def mission_times(digests: Sequence[Digest], co: ClockOffsets
                  ) -> tuple[float | None, dict[str, float | None], dict[str, float | None]]:
    """(common start, per-drone start, per-drone arrival), aligned absolute seconds.

    The last run of each drone that has an arrival counts (or its last run).
    """
    starts: dict[str, float | None] = {}
    arrivals: dict[str, float | None] = {}
    for d in digests:
        runs = d.runs()
        done = [r for r in runs if r[1] is not None]
        run = done[-1] if done else (runs[-1] if runs else None)
        shift = co.shift(d.drone)
        starts[d.drone] = None if run is None else run[0] - shift
        arrivals[d.drone] = None if run is None or run[1] is None else run[1] - shift
    known = [s for s in starts.values() if s is not None]
    return (min(known) if known else None), starts, arrivals


def summarise(digests: Sequence[Digest], *, align: bool | None = None,
              windows_s: Sequence[float] = DEFAULT_WINDOWS_S) -> dict[str, Any]:
    """The report (a JSON-able dict) for the files of one mission."""
    co = estimate_offsets(digests, apply=align)
    ids = [d.drone for d in digests]
    dup = [k for k, n in Counter(ids).items() if n > 1]
    warnings: list[str] = []
    if dup:
        warnings.append(f"several files for {', '.join(dup)}: give one file per drone (a "
                        f"restarted daemon writes a new file); later files win where they clash")
    for d in digests:
        if d.truncated:
            warnings.append(f"{d.path}: truncated ({d.error}); read up to the last complete "
                            f"chunk, about the last flush interval is lost")
        if d.ticks == 0:
            warnings.append(f"{d.path}: no /tick messages")
    start, starts, arrivals = mission_times(digests, co)
    firsts = [d.first_s - co.shift(d.drone) for d in digests if d.first_s is not None]
    lasts = [d.last_s - co.shift(d.drone) for d in digests if d.last_s is not None]
    t0 = start if start is not None else (min(firsts) if firsts else 0.0)

    def rel(t: float | None) -> float | None:
        return None if t is None else _r(t - t0)

    done = [a for a in arrivals.values() if a is not None]
    spread = max(done) - min(done) if len(done) >= 2 else (0.0 if len(done) == 1 else None)
    missing = [d for d, a in arrivals.items() if a is None]
    if missing and done:
        warnings.append(f"no arrival recorded for {', '.join(missing)}: the spread covers the "
                        f"others only")
    series = {d.drone: ([t - co.shift(d.drone) for t in d.gamma_t], list(d.gamma_v))
              for d in digests}
    coord = coordination_error(series, t0)
    errs = sorted(coord["errors"])
    p95 = errs[min(len(errs) - 1, int(0.95 * (len(errs) - 1) + 0.5))] if errs else None
    report: dict[str, Any] = {
        "files": [{"path": d.path, "drone": d.drone, "messages": d.messages,
                   "truncated": d.truncated, "error": d.error} for d in digests],
        "warnings": warnings,
        "mission": sorted({d.mission for d in digests if d.mission}),
        "drones": ids,
        "duration_s": _r(max(lasts) - min(firsts)) if firsts and lasts else None,
        "start_unix_s": start,
        "clock_offsets": co.as_dict(),
        "arrival": {
            "per_drone_s": {d: rel(a) for d, a in arrivals.items()},
            "start_per_drone_s": {d: rel(s) for d, s in starts.items()},
            "spread_s": _r(spread),
        },
        "coordination_error": {
            "max_s": _r(coord["max_coordination_error_s"]),
            "p95_s": _r(p95),
            "final_s": _r(coord["final_coordination_error_s"]),
            "samples": len(errs), "grid_s": 0.05,
        },
    }
    report["path_error"] = {d.drone: {k: _r(v) for k, v in d.e_p.stats(0.5, 0.95).items()}
                            for d in digests}
    report["links"] = _links(digests, co, t0)
    report["ticks"] = {d.drone: _ticks(d) for d in digests}
    report["setpoints"] = {d.drone: {
        "count": d.setpoints, "max_gap_s": _r(d.setpoint_gap_max_s),
        "max_gap_at_s": rel(None if d.setpoint_gap_at_s is None
                            else d.setpoint_gap_at_s - co.shift(d.drone)),
        "bounded": d.bounded} for d in digests}
    report["rejected"] = {d.drone: dict(d.rejected + _refused(d)) for d in digests}
    report["modes"] = {d.drone: [{"t_s": rel(m["t"] - co.shift(d.drone)),
                                  "previous": m["previous"], "mode": m["mode"],
                                  "reason": m["reason"], "gamma": _r(m["gamma"])}
                                 for m in d.modes] for d in digests}
    report["control"] = {d.drone: [{"t_s": rel(c["t"] - co.shift(d.drone)),
                                    "cmd": c["request"]["cmd"],
                                    "service": c["request"]["service"],
                                    "at_s": rel(c["request"]["at"]) if c["request"]["at"]
                                    else None,
                                    "exit_code": c["reply"]["exit_code"],
                                    "reason": c["reply"]["reason"], "source": c["source"]}
                                   for c in d.controls] for d in digests}
    report["log"] = {d.drone: {"levels": {str(k): v for k, v in sorted(d.log_levels.items())},
                               "warnings": [[rel(t - co.shift(d.drone)), lv, msg]
                                            for t, lv, msg in d.log_events[:10]]}
                     for d in digests}
    phase = None
    if start is not None:
        end = max(done) if done else (max(lasts) if lasts else None)
        if end is not None and end > start:
            phase = (start, end)
    sets = {d.drone: intervals_from_events(d.neighbour_events, d.last_s or 0.0,
                                           co.shift(d.drone)) for d in digests}
    gains = {d.gains for d in digests}
    a, b = digests[0].gains
    conn = analyse_connectivity(ids, sets, phase, (a, b),
                                ([t + t0 for t in coord["times"]], coord["errors"]),
                                windows_s, offset_s=t0)
    if len(gains) > 1:
        conn["notes"].append(f"the drones use different gains {sorted(gains)}; "
                             f"the first file's are used")
    for wnd in conn["windows"]:
        if "worst_at_s" in wnd:
            wnd["worst_at_s"] = _r(wnd["worst_at_s"] - t0)
    for ep in conn["episodes"]:
        for k in ("start_s", "peak_s", "end_s", "fit_from_s", "fit_to_s"):
            if k in ep:
                ep[k] = _r(ep[k] - t0)
    report["connectivity"] = conn
    return report


def _ticks(d: Digest) -> dict[str, Any]:
    span = (d.mono_last - d.mono_first) if d.mono_first is not None and d.mono_last else 0.0
    return {"count": d.ticks,
            "rate_hz": _r((d.ticks - 1) / span, 3) if span > 0 else None,
            "configured_hz": d.rate_hz, "late": d.late, "skipped": d.skipped,
            "lateness_p50_s": _r(d.lateness.quantile(0.5), 6),
            "lateness_p99_s": _r(d.lateness.quantile(0.99), 6),
            "lateness_max_s": _r(d.lateness.max if d.lateness.count else None, 6),
            "mean_neighbours": _r(d.neighbours_sum / d.active_ticks, 3) if d.active_ticks
            else None}


def _refused(d: Digest) -> Counter[str]:
    out: Counter[str] = Counter()
    for link in d.links.values():
        out.update({f"gamma_{k}": v for k, v in link.refused.items()})
    return out


def _links(digests: Sequence[Digest], co: ClockOffsets, t0: float) -> list[dict[str, Any]]:
    rows = []
    for d in digests:
        events: dict[str, Counter[str]] = {}
        rejoins: Counter[str] = Counter()
        expired: set[str] = set()
        for _, ev, peer, _ in d.neighbour_events:
            events.setdefault(peer, Counter())[ev] += 1
            if ev == "expire":
                expired.add(peer)
            elif ev in ("join", "restart") and peer in expired:
                rejoins[peer] += 1
                expired.discard(peer)
        for sender in sorted(set(d.links) | set(events)):
            link = d.links.get(sender)
            evs = events.get(sender, Counter())
            row: dict[str, Any] = {"sender": sender, "receiver": d.drone,
                                   "expiries": evs["expire"], "joins": evs["join"],
                                   "restarts": evs["restart"], "rejoins": rejoins[sender]}
            if link is not None:
                off = co.shift(d.drone) - co.shift(sender)
                st = link.age.stats(0.5, 0.95)
                row.update(received=link.received, accepted=link.accepted, lost=link.lost,
                           loss_rate=_r(link.loss_rate(), 5), reordered=link.reordered,
                           epochs=link.epochs,
                           age_p50_s=_r(_sub(st["p50"], off), 6),
                           age_p95_s=_r(_sub(st["p95"], off), 6),
                           age_max_s=_r(_sub(st["max"], off), 6),
                           refused=dict(link.refused))
            rows.append(row)
    return rows


def _sub(x: float | None, y: float) -> float | None:
    return None if x is None else x - y


def summarise_files(paths: Sequence[str | Path], *, align: bool | None = None,
                    jobs: int | None = None) -> dict[str, Any]:
    """:func:`summarise` on files (read in parallel)."""
    return summarise(load_digests(paths, jobs=jobs), align=align)


# --- text -------------------------------------------------------------------------------------

def _f(x: Any, unit: str = "", nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}{unit}"
    return f"{x}{unit}"


def format_text(r: dict[str, Any]) -> str:
    """The report as a few readable tables."""
    out: list[str] = []
    w = out.append
    for msg in r["warnings"]:
        w(f"warning: {msg}")
    w(f"mission {', '.join(r['mission']) or '-'}; drones {', '.join(r['drones'])}; "
      f"recorded {_f(r['duration_s'], ' s', 1)}")
    co = r["clock_offsets"]
    if len(r["drones"]) > 1:
        offs = ", ".join(f"{d} {v * 1e3:+.2f} ms (±{co['uncertainty_s'][d] * 1e3:.2f})"
                         for d, v in co["offsets_s"].items() if d != co["reference"])
        w(f"clock offsets vs {co['reference']}: {offs or '-'}; "
          f"{'applied' if co['applied'] else 'not applied'}")
        for note in co["notes"]:
            w(f"  {note}")
    w("")
    arr = r["arrival"]
    w(f"{'drone':<10} {'start':>8} {'arrival':>9} {'ticks':>7} {'rate':>8} {'late':>5} "
      f"{'skip':>5} {'lat p50':>9} {'lat p99':>9} {'|e_p| p95':>9} {'max':>7} {'sp gap':>7}")
    for d in r["drones"]:
        t = r["ticks"][d]
        e = r["path_error"][d]
        sp = r["setpoints"][d]
        w(f"{d:<10} {_f(arr['start_per_drone_s'][d], ' s', 2):>8} "
          f"{_f(arr['per_drone_s'][d], ' s', 2):>9} {t['count']:>7} "
          f"{_f(t['rate_hz'], ' Hz', 1):>8} {t['late']:>5} {t['skipped']:>5} "
          f"{_f(_ms(t['lateness_p50_s']), ' ms', 2):>9} "
          f"{_f(_ms(t['lateness_p99_s']), ' ms', 2):>9} {_f(e['p95'], ' m'):>9} "
          f"{_f(e['max'], ' m'):>7} {_f(sp['max_gap_s'], ' s'):>7}")
    w(f"arrival spread:            {_f(arr['spread_s'], ' s')}")
    c = r["coordination_error"]
    w(f"coordination error:        max {_f(c['max_s'], ' s')}, p95 {_f(c['p95_s'], ' s')}, "
      f"final {_f(c['final_s'], ' s')}")
    w("")
    w(f"{'link':<22} {'rx':>7} {'lost':>6} {'loss':>7} {'age p50':>9} {'p95':>9} {'max':>9} "
      f"{'exp':>4} {'rejoin':>6}")
    for lk in r["links"]:
        name = f"{lk['sender']} -> {lk['receiver']}"
        w(f"{name:<22} {lk.get('received', 0):>7} {lk.get('lost', 0):>6} "
          f"{_f(_pct(lk.get('loss_rate')), ' %', 2):>7} "
          f"{_f(_ms(lk.get('age_p50_s')), ' ms', 2):>9} "
          f"{_f(_ms(lk.get('age_p95_s')), ' ms', 2):>9} "
          f"{_f(_ms(lk.get('age_max_s')), ' ms', 1):>9} {lk['expiries']:>4} {lk['rejoins']:>6}")
    rej = {d: v for d, v in r["rejected"].items() if v}
    w("")
    w("rejected frames: " + ("; ".join(f"{d}: " + ", ".join(f"{k} {n}" for k, n in v.items())
                                        for d, v in rej.items()) or "none"))
    for d in r["drones"]:
        modes = ", ".join(f"{_f(m['t_s'], ' s', 2)} {m['previous']}->{m['mode']} ({m['reason']})"
                          for m in r["modes"][d])
        w(f"modes {d}: {modes or '-'}")
        ctl = ", ".join(f"{_f(c['t_s'], ' s', 2)} {c['cmd']} {c['service']} -> {c['exit_code']}"
                        for c in r["control"][d])
        w(f"control {d}: {ctl or '-'}")
    w("")
    w(_connectivity_text(r["connectivity"]))
    return "\n".join(out)


def _ms(x: float | None) -> float | None:
    return None if x is None else x * 1e3


def _pct(x: float | None) -> float | None:
    return None if x is None else x * 100.0


def _connectivity_text(c: dict[str, Any]) -> str:
    out = [f"connectivity (thesis 1.11, 1.12), a = {c['a']:g}, b = {c['b']:g}, "
           f"N = {c['drones']}:"]
    if "phase_s" in c:
        p = c["phase_s"]
        out.append(f"  consensus phase {p[0]:.2f} .. {p[1]:.2f} s; mu over the whole phase "
                   f"{c['mu_whole_phase']:.3f}; linear-model rate "
                   f"{_f(c['linear_model_rate_per_s'], ' /s')}")
        out.append(f"  {'T':>6} {'mu(T)':>7} {'(1.12)':>9} {'connected':>9}")
        for wnd in c["windows"]:
            cf = wnd.get("connected_fraction")
            out.append(f"  {wnd['window_s']:>5g}s {_f(wnd['mu']):>7} "
                       f"{_f(wnd.get('bound_1_12_per_s'), '/s'):>9} "
                       f"{_f(None if cf is None else cf * 100, ' %', 0):>9}"
                       + (f"  {wnd['note']}" if wnd.get("note") else ""))
    for ep in c["episodes"]:
        rate = ep["rate_per_s"]
        line = (f"  disturbance {ep['start_s']:.2f} .. {ep['end_s']:.2f} s, peak "
                f"{ep['peak']:.3f} s at {ep['peak_s']:.2f} s: ")
        if rate is None:
            line += f"decay not measured ({ep.get('why_not', '')})"
        else:
            ok = [k for k, v in ep.get("meets_bound", {}).items() if v]
            line += (f"measured decay {rate:.3f} /s (r2 {_f(ep.get('r2'))}), "
                     f"at or above (1.12) for T = {', '.join(ok) + ' s' if ok else 'none'}")
        out.append(line)
    out.extend(f"  note: {n}" for n in c["notes"])
    return "\n".join(out)
