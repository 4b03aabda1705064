"""Real `swarmd run` processes on loopback UDP: failures, restarts, garbage, signals, stalls.

Every daemon runs its clock TIME_SCALE times faster than real time (see conftest.py), so
durations below are scaled seconds unless they say "real". MCAP log times are the daemons'
scaled wall clock.
"""

from __future__ import annotations

import random
import signal
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import pytest
from mcap.reader import make_reader

from swarmd.core.generators import thesis_preset
from swarmd.core.modes import Mode
from swarmd.wire import MAGIC, MAX_FRAME, Codec, GammaMessage

if TYPE_CHECKING:
    from conftest import Swarm  # tests/integration/conftest.py, reached through swarm_factory

pytestmark = pytest.mark.timeout(120)

EXPIRY_S = 0.5  # neighbours.expiry_s, the default
FLUSH_S = 1.0  # recording.flush_interval_s, the default (real seconds)

SwarmFactory = Callable[..., "Swarm"]


def on(channel: str, msgs: list[tuple[str, int, dict[str, Any]]]
       ) -> list[tuple[float, dict[str, Any]]]:
    """(log time in scaled seconds, payload) of every message on ``channel``."""
    return [(t / 1e9, m) for ch, t, m in msgs if ch == channel]


# ------------------------------------------------------------------------- 1. a drone dies
def test_killed_drone_expires_and_the_others_finish(swarm_factory: SwarmFactory) -> None:
    """Three daemons start consensus at one instant; when one is SIGKILLed mid-mission the
    others expire it within expiry plus one tick of its last frame and finish the mission, and
    the dead drone's MCAP file still reads up to about a flush interval before the kill."""
    s = swarm_factory(thesis_preset(drones=3))
    s.start()
    at = s.start_all("consensus")
    victim = s["drone3"]
    for d in ("drone1", "drone2"):
        s.wait_status(d, lambda st: "drone3" in s.neighbour_ids(st) and st["mode"] == "consensus",
                      30, "drone3 is a neighbour")
    s.wait_until(lambda: s.clock.wall() >= at + 15.0, 30, "mission time 15 s")
    kill_wall = s.clock.wall()
    victim.signal(signal.SIGKILL)
    assert victim.wait() == -signal.SIGKILL
    arrivals = {}
    for d in ("drone1", "drone2"):
        st = s.wait_status(d, lambda st: bool(st["arrived_wall"]), 60, "mission accomplished")
        assert "drone3" not in s.neighbour_ids(st)
        arrivals[d] = st["arrived_wall"] - at
    assert abs(arrivals["drone1"] - arrivals["drone2"]) < 0.5, arrivals
    s.stop()
    for d in ("drone1", "drone2"):
        assert s[d].returncode == 0, s[d].log_tail()

    for d in ("drone1", "drone2"):
        msgs, stream = s[d].messages()
        assert not stream.truncated, stream.error
        rx = [(t, m) for t, m in on("/gamma/rx", msgs) if m["sender"] == "drone3"]
        assert rx and all(m["accepted"] for _, m in rx)
        t_last, last = rx[-1]
        assert abs(t_last - kill_wall) < 0.5 * s.scale, (d, t_last - kill_wall)
        events = [(t, m) for t, m in on("/neighbours", msgs) if m["peer"] == "drone3"]
        assert [m["event"] for _, m in events] == ["join", "expire"], events
        t_exp, exp = events[1]
        # the expiry fired at the first tick after expiry_s without a frame ...
        assert exp["mono"] - last["recv_mono"] > EXPIRY_S
        ticks = on("/tick", msgs)
        between = [m for _, m in ticks if last["recv_mono"] + EXPIRY_S < m["mono"] < exp["mono"]]
        assert between == [], f"{d}: {len(between)} ticks past the expiry did not expire drone3"
        # ... so, in log times, within expiry plus one tick (plus how late that tick ran)
        tick = min((m for _, m in ticks), key=lambda m: abs(m["mono"] - exp["mono"]))
        assert abs(tick["mono"] - exp["mono"]) < 1e-6  # the tick that expired it
        prev = max((m for _, m in ticks if m["mono"] < exp["mono"]), key=lambda m: m["mono"])
        skipped = tick["skipped"] - prev["skipped"]
        bound = EXPIRY_S + s.period * (1 + skipped) + tick["lateness_s"] + 0.01
        assert t_exp - t_last <= bound, (d, t_exp - t_last, bound)
        assert t_exp - t_last > EXPIRY_S - 0.01

    msgs, stream = victim.messages()
    assert stream.truncated, "a SIGKILLed daemon cannot have written its footer"
    assert msgs, stream.error
    t_end = max(t for _, t, _ in msgs) / 1e9
    lost = kill_wall - t_end
    assert lost < (FLUSH_S + 0.5) * s.scale, f"the last {lost:.2f} scaled s were lost"
    tx = on("/gamma/tx", msgs)
    assert tx and tx[-1][0] > at + 5.0  # it was recording the mission, not just its start


# ------------------------------------------------------------------------- 2. a drone restarts
@pytest.mark.parametrize(("expiry_s", "event"), [(EXPIRY_S, "join"), (30.0, "restart")],
                         ids=["after expiry", "before expiry"])
def test_restarted_daemon_is_accepted_again(swarm_factory: SwarmFactory, expiry_s: float,
                                            event: str) -> None:
    """A daemon restarted with the same config (a new boot epoch) is accepted again by its
    neighbour: a join after it expired, a restart event before, and its frames count."""
    s = swarm_factory(thesis_preset(), extra=f"\n[neighbours]\nexpiry_s = {expiry_s}\n")
    s.start()
    s.start_all("consensus")
    st = s.wait_status("drone1", lambda st: "drone2" in s.neighbour_ids(st), 30, "drone2 heard")
    epoch1 = next(n["epoch"] for n in st["neighbours"] if n["peer"] == "drone2")
    d2 = s["drone2"]
    d2.signal(signal.SIGKILL)
    d2.wait()
    if event == "join":
        s.wait_status("drone1", lambda st: "drone2" not in s.neighbour_ids(st), 10,
                      "drone2 expired")
    else:
        now = s["drone1"].status()
        assert now is not None and "drone2" in s.neighbour_ids(now)  # still within expiry
    d2.start()
    s.wait_ready(d2)
    r = d2.call({"op": "start", "service": "consensus"})
    assert r["exit_code"] == 0, r

    def new_epoch(st: dict[str, Any]) -> bool:
        return any(n["peer"] == "drone2" and n["epoch"] > epoch1 for n in st["neighbours"])

    st = s.wait_status("drone1", new_epoch, 20, "drone2's new epoch")
    accepted = st["counters"]["rx_accepted"]
    s.wait_status("drone1", lambda st: new_epoch(st) and
                  st["counters"]["rx_accepted"] >= accepted + 20, 20, "20 more frames accepted")
    s.stop()

    msgs, stream = s["drone1"].messages()
    assert not stream.truncated
    events = [m for _, m in on("/neighbours", msgs) if m["peer"] == "drone2"]
    kinds = [m["event"] for m in events]
    assert kinds == (["join", "expire", "join"] if event == "join" else ["join", "restart"])
    assert events[0]["epoch"] == epoch1
    epoch2 = events[-1]["epoch"]
    assert epoch2 > epoch1
    rx2 = [m for _, m in on("/gamma/rx", msgs) if m["sender"] == "drone2" and m["epoch"] == epoch2]
    assert len(rx2) >= 20
    assert all(m["accepted"] for m in rx2)
    assert len(s["drone2"].mcaps()) == 2  # one recording per run


# ------------------------------------------------------------------------- 3. garbage
def garbage(codec_peer: Codec, codec_self: Codec, rng: random.Random
            ) -> tuple[list[tuple[bytes, str | None]], int]:
    """Datagrams that drone1 must reject, each with the reason it must give (None: some
    reason), and how many are oversized (refused by the transport before decoding)."""
    now = time.time()

    def frame(codec: Codec, sender: str, **kw: Any) -> bytes:
        f: dict[str, Any] = {"sender": sender, "mission": codec.mission_id, "epoch": 1, "seq": 1,
                             "sent_at": now, "gamma": 1.0, "gamma_dot": 1.0,
                             "mode": Mode.CONSENSUS}
        f.update(kw)
        return codec.encode(GammaMessage(**f))

    # a real frame of drone2's, from an epoch older than its running one: even intact it is a
    # replay, so no corruption of it below can be accepted
    real = frame(codec_peer, "drone2")
    out: list[tuple[bytes, str | None]] = []

    def flip(data: bytes, offset: int, mask: int) -> bytes:
        b = bytearray(data)
        b[offset] ^= mask
        return bytes(b)

    out.append((real, "replay"))
    out += [(frame(codec_peer, "drone2", seq=k, gamma=-5.0), "replay") for k in range(2, 6)]
    for _ in range(40):  # random bytes, not starting like a gamma frame
        data = bytes([rng.choice([b for b in range(256) if b != MAGIC[0]])]) + \
            rng.randbytes(rng.randrange(47, MAX_FRAME))
        out.append((data, "bad_magic"))
    out += [(rng.randbytes(n), "truncated") for n in range(0, 48, 3)]
    out += [(real[:n], "truncated") for n in range(1, len(real))]
    out += [
        (flip(real, 0, 0x01), "bad_magic"),
        (flip(real, 1, 0x80), "bad_magic"),
        (flip(real, 2, 0x02), "bad_version"),
        (flip(real, 3, 0x02), "bad_version"),
        (flip(real, 3, 0x01), "truncated"),  # says authenticated: 32 bytes of tag missing
        (flip(real, 5, 0x80), "bad_length"),
        (flip(real, 7, 0x10), "bad_length"),
        (real + b"\x00", "bad_length"),
        (flip(real, 4, 0x04), "out_of_range"),  # mode 6
        (flip(real, 31, 0x80), "out_of_range"),  # sent_at < 0
        (flip(real, 48, 0x80), "bad_utf8"),
        (flip(real, 48 + 5, 0x01), "unknown_sender"),  # drone3: not in the roster
        (flip(real, 48 + 6, 0x01), "other_mission"),
        (real[:40] + struct.pack("<d", float("nan")) + real[48:], "non_finite"),
        (real[:24] + struct.pack("<d", float("inf")) + real[32:], "non_finite"),
        (frame(codec_self, "drone1"), "own_message"),
    ]
    for _ in range(60):  # random single-bit flips anywhere but the epoch (bytes 8..15)
        offset = rng.choice([i for i in range(len(real)) if not 8 <= i < 16])
        out.append((flip(real, offset, 1 << rng.randrange(8)), None))
    oversized = [rng.randbytes(n) for n in (MAX_FRAME + 1, 300, 1500, 9000)]
    oversized.append(real + rng.randbytes(MAX_FRAME))
    out += [(o, "") for o in oversized]
    rng.shuffle(out)
    return out, len(oversized)


def test_garbage_datagrams_are_counted_and_change_nothing(swarm_factory: SwarmFactory) -> None:
    """Random, truncated, bit-flipped and oversized datagrams sent to a daemon's UDP port are
    counted by reason, and the daemon goes on: alive, gamma advancing, same neighbours."""
    s = swarm_factory(thesis_preset())
    s.start()
    s.start_all("consensus", delay_s=0.3)
    st0 = s.wait_status("drone1", lambda st: "drone2" in s.neighbour_ids(st) and
                        st["mode"] == "consensus", 30, "consensus with drone2")
    peer0 = next(n for n in st0["neighbours"] if n["peer"] == "drone2")
    ids = frozenset(s.ids)
    datagrams, n_oversized = garbage(Codec("drone2", s.mission_id, roster=ids),
                                     Codec("drone1", s.mission_id, roster=ids), random.Random(7))
    base_rejected = Counter(st0["counters"]["rejected"])
    base_oversized = st0["transport"]["oversized"]

    def handled(st: dict[str, Any]) -> int:
        rejected = sum((Counter(st["counters"]["rejected"]) - base_rejected).values())
        return int(rejected + st["transport"]["oversized"] - base_oversized)

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        batch = 20  # paced so the kernel's receive buffer never overflows
        for i in range(0, len(datagrams), batch):
            for data, _ in datagrams[i:i + batch]:
                sock.sendto(data, ("127.0.0.1", s.ports[0]))
            sent = min(i + batch, len(datagrams))
            s.wait_status("drone1", lambda st, n=sent: handled(st) >= n, 10,  # type: ignore[misc]
                          f"{sent} garbage datagrams handled")
    st1 = s["drone1"].status()
    assert st1 is not None
    delta = Counter(st1["counters"]["rejected"]) - base_rejected
    want = Counter(r for _, r in datagrams if r)
    assert st1["transport"]["oversized"] - base_oversized == n_oversized
    assert sum(delta.values()) == len(datagrams) - n_oversized, (delta, want)
    for reason, n in want.items():
        assert delta[reason] >= n, (reason, delta, want)
    # nothing changed: same neighbour, same epoch, its frames still accepted, gamma advancing
    assert s.neighbour_ids(st1) == {"drone2"}
    assert next(n for n in st1["neighbours"] if n["peer"] == "drone2")["epoch"] == peer0["epoch"]
    assert st1["gamma"] > st0["gamma"] or st1["arrived_wall"]
    if not st1["arrived_wall"]:
        assert st1["mode"] == "consensus"
        s.wait_status("drone1", lambda st: st["gamma"] > st1["gamma"] + 0.5 or
                      bool(st["arrived_wall"]), 10, "gamma advancing")
    s.wait_status("drone1", lambda st: st["counters"]["rx_accepted"] >
                  st1["counters"]["rx_accepted"] + 10 or bool(st["arrived_wall"]),
                  10, "drone2's frames still accepted")
    assert s["drone1"].alive()
    s.stop()
    assert s["drone1"].returncode == 0
    msgs, _ = s["drone1"].messages()
    recorded = Counter(m["reason"] for _, m in on("/rejected", msgs))
    assert sum(recorded.values()) >= sum(want.values()) - want["replay"]


# ------------------------------------------------------------------------- 4. SIGTERM
def test_sigterm_is_a_clean_shutdown(swarm_factory: SwarmFactory) -> None:
    """SIGTERM stops a flying daemon with status 0, removes its socket and leaves a complete
    MCAP file (footer and summary) that holds the flight up to the stop request."""
    s = swarm_factory(thesis_preset(), drones=1)
    s.start()
    node = s["drone1"]
    assert node.call({"op": "start", "service": "trajectory"})["exit_code"] == 0
    s.wait_status("drone1", lambda st: st["gamma"] > 2.0, 20, "gamma > 2")
    node.signal(signal.SIGTERM)
    assert node.wait(15) == 0, node.log_tail()
    assert not node.socket.exists()
    msgs, stream = node.messages()
    assert not stream.truncated, stream.error
    with node.mcaps()[-1].open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert summary.statistics is not None and summary.statistics.message_count == len(msgs)
    channels = {ch for ch, _, _ in msgs}
    assert {"/tick", "/pose", "/setpoint", "/mode", "/control"} <= channels
    logged = [str(m.get("message", "")) for _, m in on("/log", msgs)]
    assert logged and logged[-1].startswith("stop_requested"), logged[-3:]


# ------------------------------------------------------------------------- 5. a stalled process
def test_a_stalled_daemon_counts_skipped_ticks_and_goes_on(swarm_factory: SwarmFactory) -> None:
    """A daemon stopped (SIGSTOP) for half a real second counts the ticks it missed as skipped,
    and goes on ticking and flying after SIGCONT."""
    s = swarm_factory(thesis_preset(), drones=1)
    s.start()
    node = s["drone1"]
    assert node.call({"op": "start", "service": "trajectory"})["exit_code"] == 0
    st0 = s.wait_status("drone1", lambda st: st["gamma"] > 1.0, 20, "flying")
    stall_real = 0.5
    node.signal(signal.SIGSTOP)
    try:
        time.sleep(stall_real)  # the stimulus: how long the process is frozen
    finally:
        node.signal(signal.SIGCONT)
    st1 = s.wait_status("drone1", lambda st: st["ticks"]["count"] > st0["ticks"]["count"] + 20,
                        10, "ticking again")
    missed = stall_real * s.scale / s.period  # ~50 ticks at scale 5 and 20 Hz
    skipped = st1["ticks"]["skipped"] - st0["ticks"]["skipped"]
    assert skipped >= 0.5 * missed, (skipped, missed)
    assert st1["ticks"]["late"] >= st0["ticks"]["late"]
    assert st1["mode"] == "trajectory"
    s.wait_status("drone1", lambda st: st["gamma"] > st1["gamma"] + 1.0, 10, "gamma advancing")
    assert node.alive()
