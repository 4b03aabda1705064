"""systemd: the unit file, `systemd-analyze` on it, and a real daemon talking sd_notify.

No systemd runs as PID 1 here (nor in CI), so the unit is checked statically with
``systemd-analyze verify`` and ``systemd-analyze security --offline=true`` (Debian's systemd
package; those cases skip without it), and the daemon's side of the protocol is checked against
a fake ``NOTIFY_SOCKET``: a Unix datagram socket this test binds, as systemd would.
"""

from __future__ import annotations

import itertools
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from swarmd.cli import build_parser
from swarmd.config import load_config
from swarmd.core.generators import thesis_preset
from swarmd.service_cli import EXIT_CONFIG, WATCHDOG_SEC, unit_text

if TYPE_CHECKING:
    from conftest import Swarm

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "etc" / "systemd" / "swarmd@.service"
MAX_EXPOSURE = 2.0
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed "
                                   "(Debian package systemd; .ci/run installs it)")


def swarmd_exe() -> str:
    exe = Path(sys.executable).parent / "swarmd"
    assert exe.is_file(), f"no swarmd console script next to {sys.executable}"
    return str(exe)


def unit_values(text: str) -> dict[str, list[str]]:
    """key -> every value it is given (a unit may repeat keys), over all sections."""
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")):
            k, _, v = line.partition("=")
            out.setdefault(k.strip(), []).append(v.strip())
    return out


@pytest.fixture
def instance(tmp_path: Path) -> Path:
    """The unit rendered for this installation's swarmd, as instance swarmd@drone1."""
    p = tmp_path / "swarmd@drone1.service"
    p.write_text(unit_text(swarmd_exe()))
    return p


def test_unit_file_is_the_installer_rendering() -> None:
    """etc/systemd/swarmd@.service is exactly what `swarmd install-service` writes for
    /usr/local/bin/swarmd, and its ExecStart parses as a `swarmd run` command."""
    text = UNIT.read_text()
    assert text == unit_text(), "regenerate: python -c 'from swarmd.service_cli import " \
        "unit_text; print(unit_text(), end=\"\")' > etc/systemd/swarmd@.service"
    v = unit_values(text)
    assert v["Type"] == ["notify"] and v["Restart"] == ["on-failure"]
    assert v["WatchdogSec"] == [f"{WATCHDOG_SEC}s"]
    assert v["RestartPreventExitStatus"] == [str(EXIT_CONFIG)]
    assert v["RuntimeDirectory"] == ["swarmd"] and "dialout" in v["SupplementaryGroups"]
    assert v["User"] == ["swarmd"] and v["CapabilityBoundingSet"] == [""]
    argv = shlex.split(v["ExecStart"][0])
    assert argv[0] == "/usr/local/bin/swarmd"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.config == "/etc/swarmd/%i.toml"


@needs_analyze
def test_systemd_analyze_verify(instance: Path) -> None:
    """`systemd-analyze verify` accepts the unit with no warning (and rejects a broken one)."""
    ok = subprocess.run([ANALYZE or "", "verify", str(instance)], capture_output=True,
                        text=True, timeout=30)
    assert ok.returncode == 0 and not ok.stderr.strip(), ok.stderr
    bad = instance.with_name("swarmd@drone2.service")
    bad.write_text(instance.read_text().replace("Type=notify", "Type=notifyy"))
    broken = subprocess.run([ANALYZE or "", "verify", str(bad)], capture_output=True,
                            text=True, timeout=30)
    assert "notifyy" in broken.stderr


def exposure(unit: Path) -> float:
    r = subprocess.run([ANALYZE or "", "security", "--offline=true", "--no-pager", str(unit)],
                       capture_output=True, text=True, timeout=30)
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", r.stdout)
    assert m, (r.returncode, r.stdout[-500:], r.stderr)
    return float(m.group(1))


@needs_analyze
def test_security_exposure_is_at_most_two(instance: Path) -> None:
    """`systemd-analyze security --offline=true` rates the unit's exposure at most 2.0, and
    the same unit without its sandbox lines rates far worse (the measurement measures)."""
    score = exposure(instance)
    print(f"systemd-analyze security exposure: {score}")
    assert score <= MAX_EXPOSURE
    lines = instance.read_text().splitlines()
    start = lines.index("# the sandbox: see `systemd-analyze security swarmd@drone1.service`")
    bare = instance.with_name("swarmd@bare.service")
    bare.write_text("\n".join([*lines[:start], "", "[Install]", "WantedBy=multi-user.target"]))
    assert exposure(bare) > 5.0


def test_install_and_uninstall_under_a_root(tmp_path: Path) -> None:
    """`swarmd install-service --root` writes the unit and a config skeleton that loads;
    a second install keeps the edited config; uninstall removes the unit and keeps the config."""
    root = tmp_path / "root"

    def swarmd(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([swarmd_exe(), *args], capture_output=True, text=True,
                              timeout=30, check=True)

    swarmd("install-service", "--root", str(root), "--drone", "drone1", "--exec", "/opt/sw")
    unit = root / "etc/systemd/system/swarmd@.service"
    cfg = root / "etc/swarmd/drone1.toml"
    assert unit.read_text() == unit_text("/opt/sw")
    raw = tomllib.loads(cfg.read_text())
    assert raw["drone"]["id"] == "drone1"
    loaded = load_config(cfg, env={})
    assert loaded.control.socket == "/run/swarmd/{drone}.sock"
    assert loaded.recording.path.startswith("/var/lib/swarmd/")
    cfg.write_text(cfg.read_text() + "# edited\n")
    out = swarmd("install-service", "--root", str(root), "--drone", "drone1").stdout
    assert "kept" in out and cfg.read_text().endswith("# edited\n")
    swarmd("uninstall-service", "--root", str(root))
    assert not unit.exists() and cfg.exists()


# ------------------------------------------------------------------ sd_notify, for real
class FakeNotifySocket:
    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(prefix="sd")
        self.path = os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.got: list[tuple[float, str]] = []

    def drain(self) -> list[tuple[float, str]]:
        while True:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                return self.got
            self.got.append((time.monotonic(), data.decode()))

    def close(self) -> None:
        self.sock.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def notify_socket() -> Iterator[FakeNotifySocket]:
    """A Unix datagram socket standing in for systemd's NOTIFY_SOCKET."""
    s = FakeNotifySocket()
    yield s
    s.close()


def wait_for(cond: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")


def test_daemon_notifies_ready_watchdog_status_stopping(
        swarm_factory: Callable[..., Swarm], notify_socket: FakeNotifySocket) -> None:
    """A `swarmd run` process under a fake systemd sends READY with a status, WATCHDOG every
    WATCHDOG_USEC/2, STATUS lines with its mode and gamma, no ping while it is stopped
    (SIGSTOP) and pings again after SIGCONT, and STOPPING last on SIGTERM, exiting 0."""
    s = swarm_factory(thesis_preset(drones=1))
    node = s["drone1"]
    node.env = {**node.env, "NOTIFY_SOCKET": notify_socket.path, "WATCHDOG_USEC": "400000"}
    node.start()
    s.wait_ready(node)
    assert node.call({"op": "start", "service": "trajectory"})["success"]

    def pings() -> list[float]:
        return [t for t, m in notify_socket.drain() if m == "WATCHDOG=1"]

    wait_for(lambda: len(pings()) >= 6, 20, "six watchdog pings")
    node.signal(signal.SIGSTOP)
    t_stop = time.monotonic()
    time.sleep(0.1)
    n_stopped = len(pings())  # everything sent before the stop took effect
    time.sleep(1.0)  # a stalled process: no ping may arrive in this second (5 intervals)
    stalled = len(pings()) - n_stopped
    node.signal(signal.SIGCONT)
    t_cont = time.monotonic()
    wait_for(lambda: any(t > t_cont for t in pings()), 10, "pings after SIGCONT")
    wait_for(lambda: any("mode trajectory" in m for _, m in notify_socket.drain()), 10,
             "a status in mode trajectory")
    node.stop()
    assert node.returncode == 0, node.log_tail()
    got = notify_socket.drain()
    msgs = [m for _, m in got]
    assert msgs[0].startswith("READY=1\nSTATUS=mode idle gamma 0.00/"), msgs[0]
    assert msgs[-1].startswith("STOPPING=1\nSTATUS=stopping: mode "), msgs[-1]
    assert sum(m.startswith("READY=1") for m in msgs) == 1
    assert sum(m.startswith("STOPPING=1") for m in msgs) == 1
    assert stalled == 0, stalled
    before = [t for t in pings() if t < t_stop]
    gaps = [b - a for a, b in itertools.pairwise(before)]
    assert gaps and all(0.15 <= g <= 0.4 for g in gaps), gaps  # 0.2 s, give or take a tick
    status = [m for m in msgs if m.startswith("STATUS=mode trajectory gamma ")]
    gammas = [float(m.split()[3].split("/")[0]) for m in status]
    assert gammas and gammas == sorted(gammas) and gammas[-1] > 0.0, status
