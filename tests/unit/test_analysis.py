"""The offline analysis (`swarmd log`) on synthetic recordings written with the real Recorder."""

from __future__ import annotations

import csv
import itertools
import json
import math
import random
import sys
from pathlib import Path

import numpy as np
import pytest

from swarmd.analysis.connectivity import (
    _segments,
    decay_episodes,
    linear_rate,
    mu_for_window,
    orthonormal_complement,
)
from swarmd.analysis.digest import Quantiles, digest_file
from swarmd.analysis.export import export_csv
from swarmd.analysis.reader import scan
from swarmd.analysis.summary import format_text, load_digests, summarise
from swarmd.cli import main
from swarmd.errors import SwarmdError
from swarmd.recorder import Recorder, read_messages

T0 = 1_800_000_000 * 10**9
RATE = 20.0


def write_drone(path: Path, me: str, peers: list[str], *, clock_offset_s: float = 0.0,
                seconds: float = 30.0, drop_every: int = 0, hold: tuple[float, float] | None
                = None, expire_at: float | None = None, gap_at: float | None = None,
                late_every: int = 0) -> None:
    """A 20 Hz recording of one drone flying ``seconds`` of mission time from T0 + 1 s.

    gamma = t, except that during ``hold`` drone1's gamma stops and then catches up
    exponentially (rate 1.5 /s); peers' messages are received with 2 ms delay, every
    ``drop_every``-th lost; ``expire_at`` expires the first peer for 2 s.
    """
    off = int(clock_offset_s * 1e9)
    rec = Recorder(path, metadata={"drone_id": me, "mission": "synthetic",
                                   "config": "[law]\na = 4.0\nb = 6.0\n[tick]\nrate_hz = 20.0\n"},
                   clock_ns=lambda: T0, monotonic=itertools.count().__next__,
                   flush_interval_s=10.0)  # a chunk every 10 drains (50 ticks)
    start = T0 + 10**9
    rec.record("/control", T0 + off, {
        "request": {"service": "consensus", "cmd": "start", "at": (start + off) / 1e9},
        "reply": {"success": True, "exit_code": 0, "reason": "scheduled"}, "source": "socket"})
    n = int(seconds * RATE)
    expired = False

    def gamma_of(drone: str, t: float) -> float:
        if hold is None or drone != "drone1" or t < hold[0]:
            return t
        if t < hold[1]:
            return hold[0]
        lag = (hold[1] - hold[0]) * math.exp(-1.5 * (t - hold[1]))
        return t - lag

    for i in range(n + 1):
        t = i / RATE
        if gap_at is not None and gap_at <= t < gap_at + 0.5:
            continue  # the daemon stalled: no tick, no setpoint
        true_ns = start + int(t * 1e9) + (10**6 if i == 0 else 0)
        t_ns = true_ns + off
        if i == 0:
            rec.record("/mode", t_ns, {"mode": "consensus", "previous": "idle",
                                       "reason": "start consensus (scheduled)", "gamma": 0.0})
            for p in peers:
                rec.record("/neighbours", t_ns, {"event": "join", "peer": p, "epoch": 1,
                                                 "gamma": 0.0, "age_s": 0.002, "mono": t})
        late = bool(late_every) and i % late_every == 0
        g = gamma_of(me, t)
        rec.tick(t_ns, i, t, g, 1.0, 0.0, 0.0, 0.0, 0.05, 0.03, 0.04, 0.0,
                 0.02 if late else 0.001, late, 0, 2, len(peers))
        rec.gamma_tx(t_ns, me, "synthetic", 1, i, t_ns / 1e9, g, 1.0, 2)
        for k, p in enumerate(peers):
            if drop_every and i % drop_every == drop_every - 1:
                continue
            if expire_at is not None and k == 0 and expire_at <= t < expire_at + 2.0:
                if not expired:
                    rec.record("/neighbours", t_ns, {"event": "expire", "peer": p, "epoch": 1,
                                                     "gamma": g, "age_s": 0.5, "mono": t})
                    expired = True
                continue
            if expired and k == 0:
                rec.record("/neighbours", t_ns, {"event": "join", "peer": p, "epoch": 1,
                                                 "gamma": g, "age_s": 0.002, "mono": t})
                expired = False
            sent = (true_ns - 2_000_000) / 1e9 + _peer_offset.get(p, 0.0)  # sender's clock
            rec.gamma_rx(t_ns, p, 1, i, sent, gamma_of(p, t), 1.0, 2, t, t_ns / 1e9 - sent,
                         True, "")
        rec.pose(t_ns, math.cos(t), math.sin(t), 1.5, 0.0, "enu")
        rec.setpoint(t_ns, math.cos(t), math.sin(t), 1.5, 0.0, 0.1, 0.1, 0.0, 0.0, i == 5,
                     "speed" if i == 5 else "", "enu")
        if i == 40:
            rec.record("/rejected", t_ns, {"reason": "bad_mac", "size": 60, "source": "udp"})
            rec.record("/rejected", t_ns, {"reason": "bad_mac", "size": 61, "source": "udp"})
        if i % 5 == 0:
            rec.drain()
    end = start + int(seconds * 1e9) + off
    rec.record("/mode", end, {"mode": "idle", "previous": "consensus",
                              "reason": "mission accomplished", "gamma": seconds})
    rec.close()


_peer_offset: dict[str, float] = {}  # the senders' clock offsets, as drone1 sees them


@pytest.fixture
def pair(tmp_path: Path) -> list[Path]:
    a, b = tmp_path / "drone1.mcap", tmp_path / "drone2.mcap"
    write_drone(a, "drone1", ["drone2"], drop_every=10, expire_at=10.0, gap_at=20.0,
                late_every=50, hold=(5.0, 8.0))
    write_drone(b, "drone2", ["drone1"], hold=(5.0, 8.0))
    return [a, b]


def test_quantiles_are_within_their_resolution() -> None:
    """The log histogram's quantiles are within 2.5 % of the exact ones, signed values too."""
    rng = random.Random(1)
    xs = [rng.lognormvariate(-6, 1.5) * (1 if rng.random() < 0.8 else -1) for _ in range(20000)]
    q = Quantiles()
    for x in xs:
        q.add(x)
    for p in (0.05, 0.5, 0.95, 0.99):
        exact = float(np.quantile(xs, p, method="lower"))
        assert q.quantile(p) == pytest.approx(exact, rel=0.025), p
    assert q.max == max(xs) and q.min == min(xs) and q.count == len(xs)


def test_scan_sees_every_message_read_messages_sees(pair: list[Path]) -> None:
    """The fast reader delivers the same messages, in the same order, as read_messages."""
    slow = [(t, n, m) for t, n, m in read_messages(pair[0])]
    fast: list[tuple[str, int, dict[str, object]]] = []
    topics = {t for t, _, _ in slow}
    res = scan(pair[0], {t: (lambda t_ns, data, t=t: fast.append((t, t_ns, json.loads(data))))
                         for t in topics})
    assert fast == slow
    assert not res.truncated and res.messages == len(slow)
    assert res.schemas["/pose"]["title"] == "foxglove.PoseInFrame"


def test_summary_counts_links_ticks_setpoints_and_events(pair: list[Path]) -> None:
    """Loss from sequence gaps, age, expiries and rejoins, late ticks, setpoint gaps, rejected
    frames, modes and control requests come out of the files as written."""
    r = summarise(load_digests(pair, jobs=1))
    link = next(lk for lk in r["links"] if lk["receiver"] == "drone1")
    # every 10th lost, plus 2 s (40 ticks) of expiry outage and the 0.5 s stall (10 ticks)
    assert link["lost"] == pytest.approx(0.1 * 601 + 40 - 4 + 10 - 1, abs=3)
    assert link["loss_rate"] == pytest.approx(link["lost"] / (link["lost"] + link["received"]),
                                              abs=1e-5)
    assert link["age_p50_s"] == pytest.approx(0.002, rel=0.03)
    assert link["expiries"] == 1 and link["rejoins"] == 1
    t1 = r["ticks"]["drone1"]
    assert t1["late"] == 12 and t1["lateness_p50_s"] == pytest.approx(0.001, rel=0.03)
    assert t1["rate_hz"] == pytest.approx(590 / 30.0, rel=0.01)
    assert r["setpoints"]["drone1"]["max_gap_s"] == pytest.approx(0.55, abs=0.01)
    assert r["setpoints"]["drone1"]["max_gap_at_s"] == pytest.approx(19.95, abs=0.01)
    assert r["setpoints"]["drone1"]["bounded"] == 1
    assert r["rejected"]["drone1"] == {"bad_mac": 2}
    assert [m["mode"] for m in r["modes"]["drone1"]] == ["consensus", "idle"]
    assert r["control"]["drone1"][0]["cmd"] == "start"
    assert r["arrival"]["per_drone_s"] == {"drone1": 30.0, "drone2": 30.0}
    assert r["arrival"]["spread_s"] == pytest.approx(0.0, abs=1e-6)
    assert r["coordination_error"]["max_s"] == pytest.approx(3.0, abs=0.06)
    assert r["path_error"]["drone1"]["max"] == pytest.approx(0.05, rel=0.03)
    assert "coordination error" in format_text(r)


def test_measured_decay_rate_matches_the_disturbance(pair: list[Path]) -> None:
    """After the hold, the fitted decay rate of the coordination error is the 1.5 /s written."""
    r = summarise(load_digests(pair, jobs=1))
    eps = r["connectivity"]["episodes"]
    assert len(eps) == 1
    assert eps[0]["peak_s"] == pytest.approx(8.0, abs=0.06)
    assert eps[0]["rate_per_s"] == pytest.approx(1.5, rel=0.05)


def test_clock_offset_is_estimated_and_removed(tmp_path: Path) -> None:
    """A drone whose clock runs 2.5 s ahead is found to be 2.5 s ahead (within 1 ms), and the
    aligned coordination error is as small as with agreeing clocks."""
    a, b = tmp_path / "drone1.mcap", tmp_path / "drone2.mcap"
    _peer_offset.clear()
    _peer_offset["drone2"] = 2.5  # drone1 receives drone2's send times on drone2's clock
    try:
        write_drone(a, "drone1", ["drone2"])
        _peer_offset.clear()
        _peer_offset["drone1"] = 0.0
        write_drone(b, "drone2", ["drone1"], clock_offset_s=2.5)
    finally:
        _peer_offset.clear()
    digests = load_digests([a, b], jobs=1)
    r = summarise(digests)
    co = r["clock_offsets"]
    assert co["applied"]
    assert co["offsets_s"]["drone2"] == pytest.approx(2.5, abs=1e-3)
    assert r["coordination_error"]["max_s"] < 0.06
    assert r["links"][0]["age_p50_s"] == pytest.approx(0.002, rel=0.05)
    raw = summarise(digests, align=False)
    assert raw["coordination_error"]["max_s"] > 2.0


@pytest.mark.parametrize(("edges", "n", "mu"), [
    ([(0, 1)], 2, 1.0),
    ([(0, 1), (1, 2), (0, 2)], 3, 1.0),
    ([(0, 1), (1, 2)], 3, 1.0 / 3.0),  # path graph: lambda_2 = 1, over N
])
def test_mu_of_a_fixed_graph_is_its_algebraic_connectivity_over_n(
        edges: list[tuple[int, int]], n: int, mu: float) -> None:
    """For a graph that never changes, mu(T) = lambda_2(L) / N for every window."""
    ids = [f"d{k}" for k in range(n)]
    sets: dict[str, dict[str, list[tuple[float, float]]]] = {d: {} for d in ids}
    for i, j in edges:
        sets[ids[i]][ids[j]] = [(0.0, 10.0)]
        sets[ids[j]][ids[i]] = [(0.0, 10.0)]
    points, laps = _segments(ids, sets, 0.0, 10.0)
    for w in (0.5, 2.0):
        assert mu_for_window(points, laps, n, w)["mu"] == pytest.approx(mu)


def test_switching_graph_meets_the_condition_only_over_long_windows() -> None:
    """Edges 0-1 and 1-2 alternating every second: never connected at an instant, so (1.11)
    fails for T = 0.5 s but holds for T = 2 s, with a one-way link counting half."""
    ids = ["a", "b", "c"]
    on = [(float(k), k + 1.0) for k in range(0, 20, 2)]
    off = [(k + 1.0, k + 2.0) for k in range(0, 20, 2)]
    sets = {"a": {"b": on}, "b": {"a": on, "c": off}, "c": {"b": off}}
    points, laps = _segments(ids, sets, 0.0, 20.0)
    assert mu_for_window(points, laps, 3, 0.5)["mu"] == 0.0
    assert mu_for_window(points, laps, 3, 2.0)["mu"] == pytest.approx(1.0 / 6.0, rel=1e-6)
    one_way = {"a": {"b": [(0.0, 20.0)]}, "b": {"c": [(0.0, 20.0)], "a": [(0.0, 20.0)]},
               "c": {}}
    _, l2 = _segments(ids, one_way, 0.0, 20.0)
    assert l2[0][1, 2] == -0.5


def test_q_is_an_orthonormal_complement_and_linear_rate_matches_two_drones() -> None:
    """Q 1 = 0 and Q Q^T = I; two linked drones with a = 4, b = 6 decay at 2 /s."""
    q = orthonormal_complement(5)
    assert np.allclose(q @ np.ones(5), 0.0) and np.allclose(q @ q.T, np.eye(4))
    assert linear_rate(4.0, 6.0, np.array([[1.0, -1.0], [-1.0, 1.0]])) == pytest.approx(2.0)


def test_decay_fit_recovers_an_exponential_and_skips_nominal_noise() -> None:
    """An error decaying as exp(-0.8 t) after a peak is fitted at 0.8 /s; noise alone gives no
    episode."""
    t = np.arange(0.0, 30.0, 0.05)
    e = np.where(t < 5.0, 0.001, np.where(t < 10.0, 0.001 + (t - 5.0) * 0.3,
                                           1.5 * np.exp(-0.8 * (t - 10.0)) + 0.001))
    eps = decay_episodes(list(t), list(e))
    assert len(eps) == 1 and eps[0]["rate_per_s"] == pytest.approx(0.8, rel=0.03)
    rng = np.random.default_rng(0)
    assert decay_episodes(list(t), list(0.002 + 0.001 * rng.random(len(t)))) == []


def test_truncated_file_gives_a_summary_with_a_warning(pair: list[Path], tmp_path: Path) -> None:
    """A file cut in the middle still yields ticks and a summary, with a truncation warning."""
    data = pair[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    d = digest_file(cut)
    assert d.truncated and 100 < d.ticks < 600
    r = summarise([d])
    assert any("truncated" in w for w in r["warnings"])
    assert r["arrival"]["per_drone_s"]["drone1"] is None


def test_export_writes_one_csv_per_channel_with_documented_columns(pair: list[Path],
                                                                   tmp_path: Path) -> None:
    """Every channel becomes a CSV with a row per message, and COLUMNS.md documents each
    column with the schema's description."""
    out = tmp_path / "csv"
    written = export_csv(pair, out)
    counts: dict[str, int] = {}
    for topic, _, _ in read_messages(pair[0]):
        counts[topic] = counts.get(topic, 0) + 1
    for topic, n in counts.items():
        p = out / "drone1" / (topic.strip("/").replace("/", "_") + ".csv")
        assert p in written
        with p.open() as f:
            rows = list(csv.reader(f))
        assert len(rows) == n + 1, topic
    with (out / "drone1" / "pose.csv").open() as f:
        header = next(csv.reader(f))
    assert header[:3] == ["log_time_ns", "t_s", "timestamp.sec"]
    assert "pose.position.x" in header
    doc = (out / "COLUMNS.md").read_text()
    assert "| `age_s` | receiver's wall-clock receive time minus sent_at, s |" in doc


def test_plots_write_every_figure(pair: list[Path], tmp_path: Path) -> None:
    """`swarmd log plot` writes the seven PNG figures."""
    pytest.importorskip("matplotlib")
    from swarmd.analysis.plots import plot_files

    written = plot_files(pair, tmp_path / "plots", jobs=1)
    names = sorted(p.name for p in written)
    assert names == sorted(["positions_drone1.png", "positions_drone2.png", "paths.png",
                            "gamma.png", "coordination_error.png", "links.png",
                            "tick_lateness.png"])
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in written)


def test_plot_without_matplotlib_names_the_extra(pair: list[Path], tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Without matplotlib, plotting fails with an error naming the 'plot' extra."""
    from swarmd.analysis.plots import plot_files

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(SwarmdError, match=r"swarmd\[plot\]"):
        plot_files(pair, tmp_path / "plots")


def test_cli_summary_json_and_missing_file(pair: list[Path], capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    """`swarmd log summary --json` prints the report; a missing file exits 2 naming it."""
    assert main(["log", "summary", "--json", "--jobs", "1", *map(str, pair)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["drones"] == ["drone1", "drone2"]
    assert main(["log", "summary", "nope.mcap"]) == 2
    assert "nope.mcap" in capsys.readouterr().err
