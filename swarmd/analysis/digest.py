"""One pass over one drone's MCAP file into a compact, picklable :class:`Digest`.

Everything the summary, the connectivity analysis, the clock alignment and the plots need is
gathered while the file is read once (:func:`digest_file`), in memory that does not grow with
the number of messages except for time series decimated to a fixed resolution (gamma every
:data:`GAMMA_DT_S`, positions every :data:`PLOT_DT_S`, link quality per second) and event
lists (neighbour events, mode changes, control requests), which grow with events, not with
the message rate. Distributions (message age, tick lateness, path error) go into
:class:`Quantiles`, a log-spaced histogram with a relative resolution of about 2.3 %.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmd.analysis.reader import Handler, scan

__all__ = ["GAMMA_DT_S", "PLOT_DT_S", "Digest", "Link", "Quantiles", "digest_file"]

GAMMA_DT_S = 0.05  # gamma is kept at most this often (the demo's 20 Hz grid)
PLOT_DT_S = 0.1  # positions and setpoints for the plots
LINK_BIN_S = 1.0  # link quality over time, per bin
MAX_LOG_EVENTS = 50  # warnings and errors kept verbatim from /log


class Quantiles:
    """A signed log-spaced histogram: bounded memory, mergeable, quantiles within ~2.3 %.

    Values with magnitude below ``lo`` count as zero. Bins are ``per_decade`` to a decade
    (100 by default: neighbouring bin edges differ by a factor 10^(1/100), so a quantile is
    returned within ±1.2 % of the true value, and clamped to the exact min and max).
    """

    __slots__ = ("_neg", "_per", "_pos", "_zero", "count", "lo", "max", "min", "total")

    def __init__(self, lo: float = 1e-7, per_decade: int = 100) -> None:
        self.lo = lo
        self._per = per_decade
        self._pos: dict[int, int] = {}
        self._neg: dict[int, int] = {}
        self._zero = 0
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf

    def add(self, x: float) -> None:
        if x != x:  # NaN: not counted
            return
        self.count += 1
        self.total += x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x
        if x > self.lo:
            k = int(math.log10(x / self.lo) * self._per)
            self._pos[k] = self._pos.get(k, 0) + 1
        elif x < -self.lo:
            k = int(math.log10(-x / self.lo) * self._per)
            self._neg[k] = self._neg.get(k, 0) + 1
        else:
            self._zero += 1

    def merge(self, other: Quantiles) -> None:
        for mine, theirs in ((self._pos, other._pos), (self._neg, other._neg)):
            for k, n in theirs.items():
                mine[k] = mine.get(k, 0) + n
        self._zero += other._zero
        self.count += other.count
        self.total += other.total
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def _centre(self, k: int) -> float:
        return float(self.lo * 10.0 ** ((k + 0.5) / self._per))

    def quantile(self, q: float) -> float | None:
        """The q-quantile (0..1), or None when empty."""
        if self.count == 0:
            return None
        rank = q * (self.count - 1)
        seen = 0
        value = 0.0
        found = False
        for k in sorted(self._neg, reverse=True):
            seen += self._neg[k]
            if seen > rank:
                value, found = -self._centre(k), True
                break
        if not found:
            seen += self._zero
            if seen > rank:
                value, found = 0.0, True
        if not found:
            for k in sorted(self._pos):
                seen += self._pos[k]
                if seen > rank:
                    value, found = self._centre(k), True
                    break
        if not found:
            value = self.max
        return min(max(value, self.min), self.max)

    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def stats(self, *qs: float) -> dict[str, float | None]:
        """count, min, max, mean and the requested quantiles as p50, p95, ..."""
        out: dict[str, Any] = {"count": self.count,
                               "min": self.min if self.count else None,
                               "max": self.max if self.count else None,
                               "mean": self.mean()}
        for q in qs:
            out[f"p{q * 100:g}"] = self.quantile(q)
        return out


@dataclass
class Link:
    """What one receiver saw of one sender's gamma stream."""

    sender: str
    received: int = 0
    accepted: int = 0
    refused: Counter[str] = field(default_factory=Counter)
    lost: int = 0  # sequence numbers skipped (gaps) within one epoch
    reordered: int = 0  # arrived with a sequence number below the highest seen
    epochs: int = 0
    age: Quantiles = field(default_factory=Quantiles)
    min_age_s: float = math.inf  # receive time minus send time: delay + clock offset
    first_s: float | None = None
    last_s: float | None = None
    # per LINK_BIN_S bin (index from the file's first log time): [new, lost, age sum, age max]
    bins: dict[int, list[float]] = field(default_factory=dict)  # from Digest.bin_origin_s
    _epoch: int = -1
    _top: int = -1

    def loss_rate(self) -> float | None:
        expected = self.lost + self.received - self.reordered
        return self.lost / expected if expected > 0 else None


_RX = re.compile(rb'\{"sender":"([^"\\]*)","epoch":(\d+),"seq":(\d+),"sent_at":[^,]*,'
                 rb'"gamma":[^,]*,"gamma_dot":[^,]*,"mode":\d+,"recv_mono":[^,]*,'
                 rb'"age_s":([^,]*),"accepted":(true|false),"reason":"([^"\\]*)"\}\Z')


@dataclass
class Digest:
    """The compact result of reading one file (see the module docstring)."""

    path: str
    drone: str = ""
    mission: str = ""
    metadata: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    truncated: bool = False
    error: str = ""
    messages: int = 0
    counts: Counter[str] = field(default_factory=Counter)
    first_s: float | None = None
    last_s: float | None = None
    bin_origin_s: float = 0.0  # time of the first link bin
    # /tick
    ticks: int = 0
    mono_first: float | None = None
    mono_last: float | None = None
    late: int = 0
    skipped: int = 0
    lateness: Quantiles = field(default_factory=Quantiles)
    e_p: Quantiles = field(default_factory=Quantiles)
    active_ticks: int = 0
    neighbours_sum: int = 0
    gamma_t: array[float] = field(default_factory=lambda: array("d"))
    gamma_v: array[float] = field(default_factory=lambda: array("d"))
    gamma_mode: array[int] = field(default_factory=lambda: array("b"))
    late_t: array[float] = field(default_factory=lambda: array("d"))  # plots: max lateness
    late_v: array[float] = field(default_factory=lambda: array("d"))  # per PLOT_DT_S
    last_gamma: float | None = None
    tick_last_s: float | None = None
    # gamma exchange
    tx: int = 0
    links: dict[str, Link] = field(default_factory=dict)
    neighbour_events: list[tuple[float, str, str, float]] = field(default_factory=list)
    rejected: Counter[str] = field(default_factory=Counter)
    # setpoints and poses
    setpoints: int = 0
    bounded: int = 0
    setpoint_gap_max_s: float = 0.0
    setpoint_gap_at_s: float | None = None
    setpoint_last_s: float | None = None
    poses: int = 0
    pose_series: tuple[array[float], ...] = field(
        default_factory=lambda: tuple(array("d") for _ in range(4)))  # t, x, y, z
    ref_series: tuple[array[float], ...] = field(
        default_factory=lambda: tuple(array("d") for _ in range(4)))
    # events
    modes: list[dict[str, Any]] = field(default_factory=list)
    controls: list[dict[str, Any]] = field(default_factory=list)
    log_levels: Counter[int] = field(default_factory=Counter)
    log_events: list[tuple[float, int, str]] = field(default_factory=list)
    status: dict[str, Any] = field(default_factory=dict)
    vehicle: dict[str, Any] = field(default_factory=dict)
    schemas: dict[str, dict[str, Any]] = field(default_factory=dict)

    # --- derived ---------------------------------------------------------------------------
    @property
    def gains(self) -> tuple[float, float]:
        law = self.config.get("law", {})
        return float(law.get("a", 4.0)), float(law.get("b", 6.0))

    @property
    def rate_hz(self) -> float | None:
        r = self.config.get("tick", {}).get("rate_hz")
        return float(r) if r is not None else None

    def runs(self) -> list[tuple[float, float | None, str]]:
        """(start, arrival or None, mode) of each mission run, from /mode and /control.

        The start is the scheduled ``--at`` instant when a start was scheduled and the mode
        changed within a second of it (the first tick after the instant), else the mode
        change's own time. The arrival is the change back to idle with "mission accomplished".
        """
        scheduled = [float(c["request"]["at"]) for c in self.controls
                     if c["request"].get("cmd") == "start" and c["request"].get("at")
                     and c["reply"].get("success")]
        out: list[tuple[float, float | None, str]] = []
        current: list[Any] | None = None
        for m in self.modes:
            if m["previous"] == "idle" and m["mode"] != "idle":
                t0 = float(m["t"])
                ats = [a for a in scheduled if 0.0 <= t0 - a <= 1.0]
                current = [max(ats) if ats else t0, None, m["mode"]]
                out.append((current[0], None, current[2]))
            elif m["mode"] == "idle" and current is not None:
                if "accomplished" in str(m.get("reason", "")):
                    out[-1] = (current[0], float(m["t"]), current[2])
                current = None
        return out


def _bucketed(t: float, series: tuple[array[float], ...], dt: float, values: Any) -> None:
    ts = series[0]
    if not ts or t >= ts[-1] + dt:
        ts.append(t)
        for s, v in zip(series[1:], values, strict=True):
            s.append(float("nan") if v is None else float(v))


def digest_file(path: str | Path, *, series: bool = True) -> Digest:
    """Read ``path`` once into a :class:`Digest` (``series=False`` skips the plot series)."""
    d = Digest(str(path))
    loads = json.loads
    counts = d.counts
    t_first: list[float] = []

    def seen(t_s: float) -> None:
        if not t_first:
            t_first.append(t_s)

    def on_tick(t_ns: int, data: bytes) -> None:
        m = loads(data.decode())
        t = t_ns * 1e-9
        d.ticks += 1
        mono = m["mono"]
        if d.mono_first is None:
            d.mono_first = mono
            seen(t)
        d.mono_last = mono
        d.tick_last_s = t
        lat = m["lateness_s"]
        if lat is not None:
            d.lateness.add(lat)
        if m["late"]:
            d.late += 1
        d.skipped = max(d.skipped, int(m["skipped"]))
        mode = int(m["mode"])
        g = m["gamma"]
        if mode != 0:
            d.active_ticks += 1
            d.neighbours_sum += int(m["neighbours"])
            ep = m["e_p"]
            if ep is not None:
                d.e_p.add(ep)
        gt = d.gamma_t
        if g is not None:
            d.last_gamma = g
            if not gt or t >= gt[-1] + GAMMA_DT_S:
                gt.append(t)
                d.gamma_v.append(g)
                d.gamma_mode.append(mode)
        if series and lat is not None:
            lt = d.late_t
            if not lt or t >= lt[-1] + PLOT_DT_S:
                lt.append(t)
                d.late_v.append(lat)
            elif lat > d.late_v[-1]:
                d.late_v[-1] = lat

    rx_match = _RX.match

    def on_rx(t_ns: int, data: bytes) -> None:
        t = t_ns * 1e-9
        mt = rx_match(data)
        if mt is not None:
            sender = mt.group(1).decode()
            epoch = int(mt.group(2))
            seq = int(mt.group(3))
            age_raw = mt.group(4)
            age = None if age_raw == b"null" else float(age_raw)
            accepted = mt.group(5) == b"true"
            reason = mt.group(6).decode()
        else:  # a null or an unusual layout: the general path
            m = loads(data.decode())
            sender, epoch, seq = str(m["sender"]), int(m["epoch"]), int(m["seq"])
            age, accepted, reason = m["age_s"], bool(m["accepted"]), str(m["reason"])
        link = d.links.get(sender)
        if link is None:
            link = d.links[sender] = Link(sender)
            seen(t)
        link.received += 1
        if link.first_s is None:
            link.first_s = t
        link.last_s = t
        if accepted:
            link.accepted += 1
        else:
            link.refused[reason] += 1
        if t_first:
            k = int((t - t_first[0]) / LINK_BIN_S)
        else:
            t_first.append(t)
            k = 0
        b = link.bins.get(k)
        if b is None:
            b = link.bins[k] = [0.0, 0.0, 0.0, -math.inf]
        if epoch != link._epoch:
            if epoch > link._epoch:
                link._epoch = epoch
                link._top = seq
                link.epochs += 1
                b[0] += 1
        elif seq > link._top:
            gap = seq - link._top - 1
            link.lost += gap
            b[0] += 1
            b[1] += gap
            link._top = seq
        else:
            link.reordered += 1
        if age is not None:
            link.age.add(age)
            if age < link.min_age_s:
                link.min_age_s = age
            b[2] += age
            if age > b[3]:
                b[3] = age

    def on_tx(t_ns: int, data: bytes) -> None:
        d.tx += 1

    def on_neighbours(t_ns: int, data: bytes) -> None:
        m = loads(data.decode())
        d.neighbour_events.append((t_ns * 1e-9, str(m["event"]), str(m["peer"]),
                                   float(m["age_s"] or 0.0)))

    def on_rejected(t_ns: int, data: bytes) -> None:
        d.rejected[str(loads(data.decode())["reason"])] += 1

    def on_setpoint(t_ns: int, data: bytes) -> None:
        t = t_ns * 1e-9
        d.setpoints += 1
        last = d.setpoint_last_s
        if last is not None and t - last > d.setpoint_gap_max_s:
            d.setpoint_gap_max_s = t - last
            d.setpoint_gap_at_s = last
        d.setpoint_last_s = t

    def on_detail(t_ns: int, data: bytes) -> None:
        if b'"bounded":true' in data:
            d.bounded += 1
        if series:
            t = t_ns * 1e-9
            rs = d.ref_series
            if not rs[0] or t >= rs[0][-1] + PLOT_DT_S:
                m = loads(data.decode())
                _bucketed(t, rs, PLOT_DT_S, (m["x"], m["y"], m["z"]))

    def on_pose(t_ns: int, data: bytes) -> None:
        d.poses += 1
        if series:
            t = t_ns * 1e-9
            ps = d.pose_series
            if not ps[0] or t >= ps[0][-1] + PLOT_DT_S:
                p = loads(data.decode())["pose"]["position"]
                _bucketed(t, ps, PLOT_DT_S, (p["x"], p["y"], p["z"]))

    def on_mode(t_ns: int, data: bytes) -> None:
        m = loads(data.decode())
        m["t"] = t_ns * 1e-9
        d.modes.append(m)

    def on_control(t_ns: int, data: bytes) -> None:
        m = loads(data.decode())
        m["t"] = t_ns * 1e-9
        d.controls.append(m)

    def on_log(t_ns: int, data: bytes) -> None:
        m = loads(data.decode())
        level = int(m.get("level", 0))
        d.log_levels[level] += 1
        if level >= 3 and len(d.log_events) < MAX_LOG_EVENTS:
            d.log_events.append((t_ns * 1e-9, level, str(m.get("message", ""))[:200]))

    def on_status(t_ns: int, data: bytes) -> None:
        d.status = loads(data.decode())

    def on_vehicle(t_ns: int, data: bytes) -> None:
        d.vehicle = loads(data.decode())

    handlers: dict[str, Handler] = {
        "/tick": on_tick, "/gamma/rx": on_rx, "/gamma/tx": on_tx,
        "/neighbours": on_neighbours, "/rejected": on_rejected, "/setpoint": on_setpoint,
        "/setpoint/detail": on_detail, "/pose": on_pose, "/mode": on_mode,
        "/control": on_control, "/log": on_log, "/status": on_status, "/vehicle": on_vehicle,
    }
    def counting(topic: str, h: Handler) -> Handler:
        def wrapped(t_ns: int, data: bytes) -> None:
            counts[topic] += 1
            h(t_ns, data)
        return wrapped

    # rare topics are counted through a wrapper; the frequent ones count themselves below
    frequent = {"/tick", "/gamma/rx", "/gamma/tx", "/setpoint", "/setpoint/detail", "/pose"}
    wrapped = {t: (h if t in frequent else counting(t, h)) for t, h in handlers.items()}
    wrapped["/mavlink"] = counting("/mavlink", lambda t_ns, data: None)
    res = scan(path, wrapped)
    counts["/tick"] = d.ticks
    counts["/gamma/rx"] = sum(lk.received for lk in d.links.values())
    counts["/gamma/tx"] = d.tx
    counts["/setpoint"] = d.setpoints
    counts["/pose"] = d.poses
    counts["/setpoint/detail"] = d.setpoints  # recorded together with /setpoint
    d.messages = res.messages
    d.truncated, d.error = res.truncated, res.error
    d.schemas = res.schemas
    meta = res.metadata.get("swarmd", {})
    d.metadata = {k: v for k, v in meta.items() if k != "config"}
    d.drone = meta.get("drone_id") or Path(path).stem
    d.mission = meta.get("mission", "")
    try:
        d.config = tomllib.loads(meta.get("config", ""))
    except tomllib.TOMLDecodeError:
        d.config = {}
    ends = [x for x in (d.tick_last_s, d.setpoint_last_s,
                        *(lk.last_s for lk in d.links.values())) if x is not None]
    starts = [x for x in (d.gamma_t[0] if d.gamma_t else None,
                          *(lk.first_s for lk in d.links.values())) if x is not None]
    d.bin_origin_s = t_first[0] if t_first else 0.0
    d.first_s = min(starts) if starts else (t_first[0] if t_first else None)
    d.last_s = max(ends) if ends else None
    return d
