"""Multi-host: one network namespace per service, running exactly what etc/compose.yaml runs.

The test builds the compose network by hand: a "switch" namespace holding a bridge, and one
namespace per service of one set of the compose file (the plain udp:// drones, or the services
of profile ``zenoh`` or ``mavlink``) joined to it by a veth pair, with the service's fixed
``ipv4_address`` (10.213.7.0/24) on its ``eth0``. A service with ``network_mode:
service:X`` (the sim-autopilots) runs in X's namespace. Nothing is added to the root namespace:
the addresses exist only inside these namespaces, and deleting the namespaces removes every
link. All names start with ``swt-`` and a random suffix; stale ones from an earlier run are
deleted first, and everything is deleted in ``finally``.

Each swarmd service is started as the compose file starts it: the image's ENTRYPOINT plus the
service's ``command``, container paths mapped to the repository through the service's bind
mounts (its ``working_dir`` too), the image's ENV plus the service's ``environment``
(``${SWARMD_START_AT}`` given the swarm-wide start). The only test-side differences: ``swarmd``
is ``python -m swarmd.cli``; the control socket and the records go to temporary paths (the
namespaces share one filesystem); and the clock runs TIME_SCALE times faster
(SWARMD_TICK_TIME_SCALE / _ANCHOR for the daemons, ``--time-scale`` / ``--time-anchor`` for the
sim-autopilots) to keep the test short. The Zenoh router service runs ``zenohd -c FILE`` in the
eclipse/zenoh image; no zenohd is installed here, so the test opens a Python Zenoh session in
router mode from the same FILE instead (as tests/integration/test_zenoh.py does).
"""

from __future__ import annotations

import importlib.util
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from swarmd.clock import Clock
from swarmd.control import request
from swarmd.errors import SwarmdError
from swarmd.recorder import read_messages

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI runs as root)"),
    pytest.mark.skipif(shutil.which("ip") is None, reason="iproute2 (ip) not installed"),
]

PREFIX = "swt-"
# 3, not 5: the expiry (0.5 s of mission time) is only 0.5 / TIME_SCALE s of real time, and a
# loaded 2-core CI machine stalled a daemon long enough at 5 to lapse a healthy link once
TIME_SCALE = 3.0
START_IN_S = 5.0  # real seconds from launch to the swarm-wide start
CUT_AT_S = 15.0  # mission time (scaled s) at which the victim's link goes down
VICTIM = "drone3"
EXPIRY_S = 0.5  # neighbours.expiry_s, the default
HERE = Path(__file__).resolve().parent


def _container_files() -> ModuleType:
    """tests/unit/test_container_files.py: the compose/Dockerfile readers."""
    path = HERE.parent / "unit" / "test_container_files.py"
    spec = importlib.util.spec_from_file_location("swarmd_test_container_files", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


cf = _container_files()


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if check and r.returncode != 0:
        raise AssertionError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


def namespaces() -> list[str]:
    return [line.split()[0] for line in ip("netns", "list").stdout.splitlines() if line.strip()]


def delete_stale() -> None:
    for ns in namespaces():
        if ns.startswith(PREFIX):
            ip("netns", "del", ns, check=False)


class Lab:
    """A bridge in a switch namespace and one namespace per host, each with an address."""

    def __init__(self, hosts: dict[str, str], prefix_len: int) -> None:
        self.sfx = secrets.token_hex(3)
        self.switch = f"{PREFIX}{self.sfx}-sw"
        self.ns = {h: f"{PREFIX}{self.sfx}-{h}" for h in hosts}
        self.hosts = hosts
        self.prefix_len = prefix_len
        self.created: list[str] = []

    def __enter__(self) -> Lab:
        try:
            self._add(self.switch)
            ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
            ip("-n", self.switch, "link", "set", "br0", "up")
            for i, (host, addr) in enumerate(self.hosts.items()):
                ns = self.ns[host]
                self._add(ns)
                port = f"p{i}"
                ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name",
                   "eth0", "netns", ns)
                ip("-n", self.switch, "link", "set", port, "master", "br0", "up")
                ip("-n", ns, "addr", "add", f"{addr}/{self.prefix_len}", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
                ip("-n", ns, "link", "set", "lo", "up")
        except BaseException:
            self.close()
            raise
        return self

    def _add(self, ns: str) -> None:
        ip("netns", "add", ns)
        self.created.append(ns)

    def link(self, host: str, state: str) -> None:
        ip("-n", self.ns[host], "link", "set", "eth0", state)

    def close(self) -> None:
        for ns in reversed(self.created):
            ip("netns", "del", ns, check=False)
        self.created.clear()

    def __exit__(self, *exc: object) -> None:
        self.close()


ROUTER = r"""
import signal, sys, zenoh
session = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
print("ready", flush=True)
signal.pause()  # until the test's SIGTERM
"""
PROFILES = {"udp": None, "zenoh": "zenoh", "mavlink": "mavlink"}


@dataclass
class Run:
    """One compose service as the test runs it."""

    argv: list[str]
    env: dict[str, str]
    host: str  # the service whose namespace it runs in (its own, or its network_mode's)
    cwd: Path | None
    drone: str | None  # the drone a `swarmd run` service flies


def compose_runs(profile: str | None, start_at: float, sock_dir: Path, out: Path, clock: Clock
                 ) -> tuple[dict[str, Run], dict[str, str]]:
    """service -> Run for every service of one set of etc/compose.yaml (the plain drones, or a
    profile's services), and host service -> ipv4 address, as the compose file runs them."""
    compose = cf.load_compose(cf.COMPOSE.read_text())
    entry = cf.image_entrypoint()
    image_env = {k: v for k, v in cf.image_env().items() if k != "PATH"}
    runs: dict[str, Run] = {}
    addrs: dict[str, str] = {}
    for name, svc in cf.profile_services(compose, profile).items():
        if "network_mode" in svc:
            host = svc["network_mode"].removeprefix("service:")
        else:
            host = name
            addrs[name] = cf.address(svc)
        cwd = cf.working_dir(svc)
        if svc.get("image") != cf.SWARMD_IMAGE:
            # the Zenoh router: `zenohd -c FILE` in the eclipse/zenoh image; here a Python
            # session in router mode on the same FILE (no zenohd installed)
            assert svc["image"].startswith("eclipse/zenoh:"), (name, svc["image"])
            assert svc["command"][:1] == ["-c"] and len(svc["command"]) == 2, svc["command"]
            runs[name] = Run([sys.executable, "-c", ROUTER,
                              str(cf.host_path(svc["command"][1], svc))],
                             dict(os.environ), host, cwd, None)
            continue
        argv = [*entry, *svc["command"]]
        argv = [str(cf.host_path(a, svc)) if a.startswith("/config/") else a for a in argv]
        assert argv[0] == "swarmd"
        argv = [sys.executable, "-m", "swarmd.cli", *argv[1:]]
        compose_env = {k: cf.interpolate(v, {"SWARMD_START_AT": repr(start_at)})
                       for k, v in svc.get("environment", {}).items()}
        env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
        env.update(image_env)
        env.update(compose_env)
        if argv[3] == "sim-autopilot":  # the autopilot's clock, as the daemons' (below)
            argv += ["--time-scale", repr(TIME_SCALE), "--time-anchor", repr(clock.anchor)]
            runs[name] = Run(argv, env, host, cwd, None)
            continue
        assert argv[3] == "run", argv
        env.update({  # the test-side differences (module docstring)
            "SWARMD_CONTROL_SOCKET": str(sock_dir / f"{name}.sock"),
            "SWARMD_RECORDING_PATH": str(out / "{drone}-{start}.mcap"),
            "SWARMD_TICK_TIME_SCALE": repr(TIME_SCALE),
            "SWARMD_TICK_TIME_ANCHOR": repr(clock.anchor),
        })
        runs[name] = Run(argv, env, host, cwd, cf.drone_id(name, svc))
    return runs, addrs


def status(sock: Path) -> dict[str, Any] | None:
    import asyncio

    try:
        return asyncio.run(request(sock, {"op": "status"}, timeout=1.0))
    except SwarmdError:
        return None


def wait(cond: Any, timeout: float, what: str, logs: Any) -> Any:
    deadline = time.monotonic() + timeout
    while not (v := cond()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}\n{logs()}")
        time.sleep(0.05)
    return v


@pytest.fixture
def dirs() -> Iterator[tuple[Path, Path]]:
    """A short folder for control sockets and one for the records and logs."""
    sock = Path(tempfile.mkdtemp(prefix="swn"))
    out = Path(tempfile.mkdtemp(prefix="swnout"))
    yield sock, out
    shutil.rmtree(sock, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)


def wait_ready(log: Path, proc: subprocess.Popen[bytes], timeout: float) -> None:
    """Until a child process printed "ready" (the router) or exited (AssertionError)."""
    deadline = time.monotonic() + timeout
    while b"ready" not in log.read_bytes():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"{log.stem} not ready: {log.read_text(errors='replace')}")
        time.sleep(0.05)


@pytest.mark.parametrize("transport", list(PROFILES))
def test_compose_swarm_in_namespaces_survives_a_cut_link(transport: str,
                                                         dirs: tuple[Path, Path]) -> None:
    """Three daemons of one compose set (udp://; zenoh:// through a router in its own namespace;
    udp:// flying sim-autopilots over MAVLink), each in its own network namespace at its compose
    address, fly the thesis mission started at one instant; when drone3's link goes down at
    mission time 15 s, drone1 and drone2 expire it within expiry plus a tick (over Zenoh its
    liveliness token also vanishes within the lease) and finish together, and all exit 0."""
    sock_dir, out = dirs
    delete_stale()
    clock = Clock(TIME_SCALE)
    start_at = clock.wall() + START_IN_S * TIME_SCALE
    runs, addrs = compose_runs(PROFILES[transport], start_at, sock_dir, out, clock)
    drones = {name: r.drone for name, r in runs.items() if r.drone is not None}
    assert sorted(drones.values()) == ["drone1", "drone2", "drone3"]
    (victim,) = [name for name, d in drones.items() if d == VICTIM]
    others = {name: r for name, r in runs.items() if r.drone is None}
    assert {"udp": set(), "zenoh": {"router"},
            "mavlink": {"autopilot1", "autopilot2", "autopilot3"}}[transport] == set(others)
    procs: dict[str, subprocess.Popen[bytes]] = {}

    def logs() -> str:
        return "\n".join(f"--- {d}\n" + "\n".join((out / f"{d}.log").read_text(
            errors="replace").splitlines()[-12:]) for d in runs if (out / f"{d}.log").exists())

    def start(name: str) -> None:
        r = runs[name]
        with (out / f"{name}.log").open("wb") as f:
            procs[name] = subprocess.Popen(
                ["ip", "netns", "exec", lab.ns[r.host], *r.argv], stdout=f,
                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=r.env, cwd=r.cwd,
                start_new_session=True)

    with Lab(addrs, 24) as lab:
        try:
            if "router" in runs:  # the drones' depends_on
                start("router")
                wait_ready(out / "router.log", procs["router"], 10)
            for name in drones:
                start(name)
            for name in others.keys() - {"router"}:  # autopilots, in their drone's namespace
                start(name)
            socks = {name: sock_dir / f"{name}.sock" for name in drones}

            def all_see_all() -> bool:
                for name, p in procs.items():
                    if p.poll() is not None:
                        raise AssertionError(f"{name} exited {p.returncode}\n{logs()}")
                for name, d in drones.items():
                    st = status(socks[name])
                    if st is None or st["mode"] != "consensus":
                        return False
                    if {n["peer"] for n in st["neighbours"]} != set(drones.values()) - {d}:
                        return False
                return True

            wait(all_see_all, START_IN_S + 20, "consensus with every neighbour", logs)
            wait(lambda: clock.wall() >= start_at + CUT_AT_S, 20, "mission time 15 s", logs)
            cut_wall = clock.wall()
            lab.link(victim, "down")
            # exit_when_done: every daemon exits once its mission is accomplished
            for name in drones:
                p = procs[name]
                deadline = time.monotonic() + 30
                while p.poll() is None and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert p.returncode == 0, f"{name}: {p.returncode}\n{logs()}"
            for name in others:  # the router and the autopilots ran to the end
                assert procs[name].poll() is None, f"{name} exited\n{logs()}"
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs.values():
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert not [ns for ns in namespaces() if ns.startswith(f"{PREFIX}{lab.sfx}")]

    lease_s = None
    if transport == "zenoh":
        compose = cf.load_compose(cf.COMPOSE.read_text())
        rcfg = cf.router_config(compose["services"]["router"])
        lease_s = rcfg["transport"]["link"]["tx"]["lease"] / 1000.0
    arrivals = {}
    for d in drones.values():
        files = sorted(out.glob(f"{d}-*.mcap"))
        assert len(files) == 1, files
        msgs = list(read_messages(files[0]))
        done = [t / 1e9 for ch, t, m in msgs
                if ch == "/mode" and m["reason"] == "mission accomplished"]
        assert len(done) == 1, (d, done)
        arrivals[d] = done[0] - start_at
        if d == VICTIM:
            continue
        events = [(t / 1e9, m) for ch, t, m in msgs if ch == "/neighbours" and m["peer"] == VICTIM]
        table = [(t, m) for t, m in events if m["event"] in ("join", "expire")]
        # before the cut the victim was a neighbour (a lapse under load must have rejoined);
        # after it: exactly one expire, within expiry + a tick, and never a join again
        before = [m["event"] for t, m in table if t < cut_wall]
        after = [(t, m["event"]) for t, m in table if t >= cut_wall]
        assert before and before[0] == "join" and before[-1] == "join", (d, events)
        assert [e for _, e in after] == ["expire"], (d, events)
        t_exp = after[0][0]
        assert 0.0 < t_exp - cut_wall < EXPIRY_S + 0.2 * TIME_SCALE, (d, t_exp - cut_wall)
        alive = [(t, m["event"]) for t, m in events if m["event"] in ("alive", "gone")]
        if lease_s is None:
            assert not alive, (d, alive)
        else:  # the victim's liveliness token: there before the cut, gone within the lease
            assert [e for _, e in alive] == ["alive", "gone"], (d, alive)
            assert alive[0][0] < cut_wall, (d, alive)
            assert 0.0 < alive[1][0] - cut_wall < (lease_s + 0.5) * TIME_SCALE, \
                (d, alive[1][0] - cut_wall)
        rx = [t / 1e9 for ch, t, m in msgs if ch == "/gamma/rx" and m["sender"] == VICTIM]
        assert rx and rx[-1] < cut_wall + 0.2 * TIME_SCALE, (d, rx[-1] - cut_wall)
        other = "drone2" if d == "drone1" else "drone1"
        # the link that stayed up never lapsed while this drone flew
        assert not [m for ch, t, m in msgs if ch == "/neighbours" and m["peer"] == other
                    and m["event"] in ("expire", "gone") and t / 1e9 < done[0]], d
    assert abs(arrivals["drone1"] - arrivals["drone2"]) < 0.5, arrivals
    assert all(35.0 < a < 60.0 for a in arrivals.values()), arrivals
