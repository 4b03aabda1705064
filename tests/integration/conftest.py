"""Real daemon processes on loopback UDP with simulated vehicles, for the integration tests.

:class:`Swarm` writes a mission and one config per drone the way ``swarmd demo`` does
(:func:`swarmd.sim.launcher.write_configs`: unicast peers on free 127.0.0.1 ports, a shared
roster, a scaled clock with a shared anchor, a control socket in a short temporary folder),
starts ``python -m swarmd.cli run --config`` processes, and talks to them over their control
sockets. Every wait polls a condition under a deadline; no test relies on a fixed sleep.

The clocks run :data:`TIME_SCALE` times faster than real time: fast, but slow enough for two
shared cores with other test runs on them. MCAP log times are the daemons' scaled wall clock,
which :attr:`Swarm.clock` reproduces in the test process.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import pytest

from swarmd.clock import Clock
from swarmd.control import request
from swarmd.core.mission import Mission, mission_to_toml
from swarmd.errors import SwarmdError
from swarmd.recorder import read_messages
from swarmd.sim.launcher import free_udp_ports

TIME_SCALE = 5.0
RATE_HZ = 20.0
MISSION_ID = "it"

T = TypeVar("T")


def wait_until(cond: Callable[[], T | None], timeout: float, what: str,
               on_timeout: Callable[[], str] = lambda: "") -> T:
    """Poll ``cond`` every 20 ms until it returns something truthy, or fail after ``timeout``
    real seconds saying ``what`` was awaited (plus ``on_timeout()``, e.g. the daemons' logs)."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}\n"
                                 f"{on_timeout()}")
        time.sleep(0.02)


def ctl(sock: Path, req: dict[str, Any], timeout: float = 2.0) -> dict[str, Any]:
    """One control request from synchronous test code."""
    return asyncio.run(request(sock, req, timeout=timeout))


class Node:
    """One drone: its config, control socket, log file and (while running) its process."""

    def __init__(self, drone: str, config: Path, socket: Path, env: dict[str, str]) -> None:
        self.id = drone
        self.config = config
        self.socket = socket
        self.dir = config.parent
        self.env = env
        self.proc: subprocess.Popen[bytes] | None = None
        self.runs = 0

    @property
    def log(self) -> Path:
        return self.dir / f"{self.id}.{self.runs}.log"

    def start(self) -> None:
        assert self.proc is None or self.proc.poll() is not None, f"{self.id} is running"
        self.runs += 1
        with self.log.open("wb") as f:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "swarmd.cli", "run", "--config", str(self.config)],
                stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env,
                start_new_session=True)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        """The exit status of the last run, None while it runs (or before the first)."""
        return None if self.proc is None else self.proc.poll()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal(self, sig: int) -> None:
        assert self.proc is not None
        self.proc.send_signal(sig)

    def wait(self, timeout: float = 15.0) -> int:
        assert self.proc is not None
        return self.proc.wait(timeout)

    def status(self) -> dict[str, Any] | None:
        """The daemon's status, or None if it cannot be reached right now."""
        try:
            return ctl(self.socket, {"op": "status"})
        except SwarmdError:
            return None

    def call(self, req: dict[str, Any]) -> dict[str, Any]:
        return ctl(self.socket, req, timeout=5.0)

    def mcaps(self) -> list[Path]:
        """This drone's recordings, oldest first ({drone}-{start}.mcap)."""
        return sorted(self.dir.glob(f"{self.id}-*.mcap"), key=lambda p: p.stat().st_mtime_ns)

    def messages(self, run: int = -1) -> tuple[list[tuple[str, int, dict[str, Any]]], Any]:
        """All messages of one recording (the newest by default) and the reader (``truncated``)."""
        stream = read_messages(self.mcaps()[run])
        return list(stream), stream

    def log_tail(self, lines: int = 15) -> str:
        out = []
        for k in range(1, self.runs + 1):
            p = self.dir / f"{self.id}.{k}.log"
            if p.exists():
                text = p.read_text(errors="replace").splitlines()[-lines:]
                out.append(f"--- {p.name} (last {len(text)} lines)\n" + "\n".join(text))
        return "\n".join(out)

    def stop(self, timeout: float = 10.0, *, signalled: bool = False) -> None:
        """SIGTERM (unless ``signalled`` already: a second one exits at once), then SIGKILL if
        it does not exit in ``timeout`` seconds."""
        if self.proc is None or self.proc.poll() is not None:
            return
        if not signalled:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def neighbour_ids(status: dict[str, Any]) -> set[str]:
    """The peers in a status's neighbour list."""
    return {str(n["peer"]) for n in status.get("neighbours", [])}


class Swarm:
    """N daemons flying one mission on loopback UDP (see the module docstring).

    Test modules reach the helpers through it (``s.wait_until``, ``s.neighbour_ids``,
    ``s.mission_id``), as a conftest module is not importable by name.
    """

    wait_until = staticmethod(wait_until)
    neighbour_ids = staticmethod(neighbour_ids)
    mission_id = MISSION_ID

    def __init__(self, root: Path, sock_dir: Path, mission: Mission, drones: int | None = None,
                 *, time_scale: float = TIME_SCALE, rate_hz: float = RATE_HZ,
                 extra: str = "") -> None:
        self.root = root
        self.mission = mission
        self.ids = list(mission.ids[: drones or len(mission.ids)])
        self.clock = Clock(time_scale)  # its anchor is every daemon's time_anchor
        self.scale = time_scale
        self.period = 1.0 / rate_hz
        env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
        env["PYTHONUNBUFFERED"] = "1"
        (root / "mission.toml").write_text(mission_to_toml(mission))
        self.ports = free_udp_ports(len(self.ids))
        self.nodes: dict[str, Node] = {}
        for i, did in enumerate(self.ids):
            peers = "&".join(f"peer=127.0.0.1:{p}" for j, p in enumerate(self.ports) if j != i)
            url = f"udp://127.0.0.1:{self.ports[i]}" + (f"?{peers}" if peers else "")
            sock = sock_dir / f"{did}.sock"
            text = f"""\
# written by tests/integration/conftest.py, like swarmd.sim.launcher.write_configs
[drone]
id = "{did}"
mission = "mission.toml"
mission_id = "{MISSION_ID}"

[transport]
url = "{url}"
roster = {json.dumps(self.ids)}

[vehicle]
url = "sim://?rate=50"

[tick]
rate_hz = {rate_hz!r}
time_scale = {time_scale!r}
time_anchor = {self.clock.anchor!r}

[recording]
path = "{did}-{{start}}.mcap"

[control]
socket = "{sock}"
{extra}"""
            cfg = root / f"{did}.toml"
            cfg.write_text(text)
            self.nodes[did] = Node(did, cfg, sock, env)

    def __getitem__(self, drone: str) -> Node:
        return self.nodes[drone]

    def logs(self) -> str:
        return "\n".join(n.log_tail() for n in self.nodes.values())

    def start(self, *ids: str) -> None:
        """Start the daemons (all by default) and wait until each has a pose."""
        nodes = [self.nodes[i] for i in (ids or self.ids)]
        for n in nodes:
            n.start()
        for n in nodes:
            self.wait_ready(n)

    def wait_ready(self, node: Node, timeout: float = 30.0) -> None:
        def ready() -> bool:
            if not node.alive():
                raise AssertionError(f"{node.id} exited with {node.proc and node.proc.returncode}"
                                     f"\n{node.log_tail()}")
            st = node.status()
            return st is not None and st.get("pose_age_s") is not None

        wait_until(ready, timeout, f"{node.id} ready", self.logs)

    def start_all(self, service: str = "consensus", delay_s: float = 1.0,
                  ids: list[str] | None = None) -> float:
        """``start SERVICE --at T`` on every daemon for one scaled instant T, ``delay_s`` real
        seconds from now; returns T."""
        at = self.clock.wall() + delay_s * self.scale
        for did in ids or self.ids:
            r = self.nodes[did].call({"op": "start", "service": service, "at": at})
            assert r["success"], (did, r)
        return at

    def wait_status(self, drone: str, cond: Callable[[dict[str, Any]], bool], timeout: float,
                    what: str) -> dict[str, Any]:
        node = self.nodes[drone]

        def check() -> dict[str, Any] | None:
            if not node.alive():
                raise AssertionError(f"{drone} died\n{node.log_tail()}")
            st = node.status()
            return st if st is not None and cond(st) else None

        return wait_until(check, timeout, f"{drone}: {what}", self.logs)

    def stop(self) -> None:
        """SIGTERM every running daemon at once, then wait for each (SIGKILL after 10 s)."""
        running = [n for n in self.nodes.values() if n.alive()]
        for n in running:
            n.signal(signal.SIGTERM)
        for n in running:
            n.stop(signalled=True)


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    """A short folder for the control sockets (a Unix socket path must stay under ~108 bytes)."""
    d = Path(tempfile.mkdtemp(prefix="sw"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def swarm_factory(tmp_path: Path, sock_dir: Path) -> Iterator[Callable[..., Swarm]]:
    """``make(mission, drones=None, extra=TOML)``: a Swarm whose daemons are stopped at the end."""
    made: list[Swarm] = []

    def make(mission: Mission, drones: int | None = None, **kw: Any) -> Swarm:
        root = tmp_path / f"swarm{len(made)}"
        root.mkdir()
        s = Swarm(root, sock_dir, mission, drones, **kw)
        made.append(s)
        return s

    yield make
    for s in made:
        with contextlib.suppress(Exception):
            s.stop()
