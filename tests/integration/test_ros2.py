"""Real `swarmd run` processes over ``ros2://`` (rmw_zenoh's format over Zenoh).

The daemons are the integration conftest's Swarm with the transport URL switched to ros2://
peers on loopback. The "observer" and the "foreign node" are plain Zenoh sessions in the test
process that read and write only what rmw_zenoh's design.md documents (the data key, the CDR
payload, the 33-byte attachment, the @ros2_lv tokens). No ROS 2 node takes part: interop with
real ROS 2 is not tested here.
"""

from __future__ import annotations

import re
import time
import uuid
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

import pytest

from swarmd.core.generators import thesis_preset

if TYPE_CHECKING:
    from conftest import Swarm

zenoh = pytest.importorskip("zenoh")

from swarmd.transports import ros2_wire as rw  # noqa: E402
from swarmd.transports.ros2 import DDS_TYPE, TYPE_HASH  # noqa: E402
from swarmd.transports.zenoh_config import loopback_urls  # noqa: E402

pytestmark = pytest.mark.timeout(120)

SwarmFactory = Callable[..., "Swarm"]


def ros2_swarm(factory: SwarmFactory, drones: int = 2) -> tuple[Swarm, str, str]:
    """A Swarm of the thesis mission over ros2:// on a fresh topic; (swarm, topic, endpoint of
    the first drone)."""
    s = factory(thesis_preset(drones=drones))
    topic = f"/it_{uuid.uuid4().hex[:10]}/gamma"
    urls = loopback_urls(len(s.ids))
    for node, zurl in zip(s.nodes.values(), urls, strict=True):
        url = zurl.replace("zenoh://", "ros2://", 1).replace("?", topic + "?", 1)
        text = re.sub(r'^url = "udp://[^"]*"$', f'url = "{url}"', node.config.read_text(),
                      count=1, flags=re.M)
        node.config.write_text(text)
    endpoint = "tcp/" + urls[0].split("zenoh://")[1].split("?")[0]
    return s, topic, endpoint


@pytest.fixture
def observer() -> Iterator[Callable[[str], Any]]:
    """``open(endpoint)``: a plain Zenoh peer session on loopback connected to ``endpoint``."""
    sessions: list[Any] = []

    def open_(endpoint: str) -> Any:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        sessions.append(session)
        return session

    yield open_
    for session in sessions:
        session.close()


def test_two_daemons_over_ros2_fly_the_thesis_mission_in_rmw_zenoh_format(
        swarm_factory: SwarmFactory, observer: Callable[[str], Any]) -> None:
    """Two daemons over ros2:// hear each other, arrive together, and what a third Zenoh
    session sees is rmw_zenoh-shaped: samples on the documented data key with a CDR
    SwarmdGamma payload and a 33-byte attachment whose sequence number counts up, and NN, MP
    and MS liveliness tokens of both nodes."""
    s, topic, endpoint = ros2_swarm(swarm_factory)
    s.start()
    key = rw.topic_key(0, topic, DDS_TYPE, TYPE_HASH)
    session = observer(endpoint)
    samples: list[tuple[str, bytes, bytes | None]] = []

    def on_sample(sample: Any) -> None:
        att = sample.attachment
        samples.append((str(sample.key_expr), sample.payload.to_bytes(),
                        att.to_bytes() if att is not None else None))

    sub = session.declare_subscriber(key, on_sample)
    at = s.start_all("consensus")
    for d, other in (("drone1", "drone2"), ("drone2", "drone1")):
        s.wait_status(d, lambda st, o=other: o in s.neighbour_ids(st), 30, f"{other} heard")
    arrivals = {}
    for d in s.ids:
        st = s.wait_status(d, lambda st: bool(st["arrived_wall"]), 60, "mission accomplished")
        arrivals[d] = st["arrived_wall"] - at
        assert st["counters"]["rx_accepted"] > 50, st["counters"]
    assert abs(arrivals["drone1"] - arrivals["drone2"]) < 0.5, arrivals

    tokens = [str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=5)
              if r.ok is not None]
    sub.undeclare()
    s.stop()
    for d in s.ids:
        assert s[d].returncode == 0, s[d].log_tail()

    assert len(samples) > 50
    by_owner: dict[str, list[int]] = {}
    gids: dict[str, set[bytes]] = {}
    for k, payload, att in samples:
        assert k == key
        msg = rw.decode_gamma(payload)
        assert payload[:4] == b"\x00\x01\x00\x00"
        assert msg.mission == s.mission_id and msg.frame  # swarmd always carries its frame
        assert att is not None and len(att) == 33
        seq, stamp_ns, gid = rw.parse_attachment(att)
        assert abs(stamp_ns / 1e9 - time.time()) < 120
        by_owner.setdefault(msg.owner, []).append(seq)
        gids.setdefault(msg.owner, set()).add(gid)
    assert set(by_owner) == {"drone1", "drone2"}
    assert [len(g) for g in gids.values()] == [1, 1] and gids["drone1"] != gids["drone2"]
    for seqs in by_owner.values():
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for node in ("swarmd_drone1", "swarmd_drone2"):
        kinds = {t.split("/")[5] for t in tokens if t.split("/")[8] == node}
        assert kinds == {"NN", "MP", "MS"}, tokens
    mp = [t for t in tokens if "/MP/" in t]
    assert all(t.endswith(f"/{rw.mangle(topic)}/{DDS_TYPE}/{TYPE_HASH}/{rw.QOS}") for t in mp)


def test_a_plain_zenoh_publisher_of_swarmd_gamma_without_frame_is_a_neighbour(
        swarm_factory: SwarmFactory, observer: Callable[[str], Any]) -> None:
    """A publisher that is not swarmd, writing only the SwarmdGamma fields (empty frame) in
    CDR with the documented attachment on the documented key, is accepted as drone2."""
    s, topic, endpoint = ros2_swarm(swarm_factory)
    s.start("drone1")
    session = observer(endpoint)
    pub = session.declare_publisher(rw.topic_key(0, topic, DDS_TYPE, TYPE_HASH))
    gid = bytes(range(16))
    epoch = time.time_ns()
    got: dict[str, Any] = {}

    def heard(st: dict[str, Any]) -> bool:
        got.update(st)
        return "drone2" in s.neighbour_ids(st)

    deadline = time.monotonic() + 20
    seq = 0
    while time.monotonic() < deadline:
        seq += 1
        now = s.clock.wall()
        payload = rw.encode_gamma(rw.GammaFields(
            int(now), int((now % 1) * 1e9), "drone2", s.mission_id, epoch, seq, 1.0 + seq * 0.01,
            1.0, 2))
        pub.put(payload, attachment=rw.attachment(seq, time.time_ns(), gid))
        st = s["drone1"].status()
        if st is not None and heard(st):
            break
        time.sleep(0.05)
    assert "drone2" in s.neighbour_ids(got), got.get("neighbours")
    peer = next(n for n in got["neighbours"] if n["peer"] == "drone2")
    assert peer["epoch"] == epoch and peer["seq"] >= 1  # the fields became the frame
    assert got["transport"]["received"] >= 1, got["transport"]
    s.stop()
    assert s["drone1"].returncode == 0, s["drone1"].log_tail()
