"""`swarmd demo`: the thesis scenarios flown by real daemon processes, against `swarmd sim`.

The demo runs its daemons TIME_SCALE times faster than real time. 8 is too fast for two shared
cores: a starved daemon then lags its own plan by up to a second; 5 keeps every run well within
the bounds below while a mission of 40 to 56 s takes 8 to 11 s of real time.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

TIME_SCALE = 5
# The daemons arrive a little later than the batch simulation (measured: 0.3 to 0.6 s of 40 to
# 56 s, the same at time scale 1), as the tick uses a pose up to one sim:// period old.
ARRIVAL_TOLERANCE_S = 0.75
MAX_SPREAD_S = 0.2


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


@functools.cache
def simulated(scenario: str, mode: str) -> dict[str, Any]:
    """`swarmd sim --json` for a scenario: the batch simulation of the same law, no I/O."""
    proc = subprocess.run([sys.executable, "-m", "swarmd.cli", "sim", "--scenario", scenario,
                           "--mode", mode, "--json"], capture_output=True, text=True,
                          timeout=60, env=_env(), stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


def demo(out: Path, scenario: str, mode: str = "consensus") -> dict[str, Any]:
    """Run `swarmd demo` to the end; its summary.json."""
    cmd = [sys.executable, "-m", "swarmd.cli", "demo", "--scenario", scenario, "--mode", mode,
           "--time-scale", str(TIME_SCALE), "--out", str(out), "--quiet", "--no-plots"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, env=_env(),
                          stdin=subprocess.DEVNULL)
    logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}"
                     for p in sorted(out.glob("*.log")))
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert (summary["scenario"], summary["mode"]) == (scenario, mode)
    ids = [r["drone"] for r in summary["drones"]]
    assert ids == ["drone1", "drone2"]
    for did in ids:
        assert (out / f"{did}.toml").is_file()
        assert (out / f"{did}.mcap").stat().st_size > 0
    assert "warning" not in proc.stderr, proc.stderr  # every daemon exited cleanly
    return summary


@pytest.mark.parametrize("scenario", ["nominal", "stop", "reverse"])
def test_demo_consensus_matches_the_simulation(tmp_path: Path, scenario: str) -> None:
    """In consensus, the demo's drones arrive together (spread <= 0.2 s), each close to the
    arrival time the batch simulation predicts for it."""
    summary = demo(tmp_path / "demo", scenario)
    assert summary["arrival_spread_s"] is not None
    assert summary["arrival_spread_s"] <= MAX_SPREAD_S, summary
    sim = simulated(scenario, "consensus")
    for row in summary["drones"]:
        want = sim["arrival_s"][row["drone"]]
        assert row["arrival_s"] is not None, row
        assert abs(row["arrival_s"] - want) <= ARRIVAL_TOLERANCE_S, (row, want)
        assert row["received"] > 0 and row["sent"] > 0, row  # they did exchange gamma
    assert summary["final_coordination_error_s"] <= MAX_SPREAD_S


def test_demo_trajectory_stop_does_not_coordinate(tmp_path: Path) -> None:
    """Without consensus, stopping one drone for 8 s leaves it more than 5 s behind the other,
    as the batch simulation predicts."""
    summary = demo(tmp_path / "demo", "stop", mode="trajectory")
    assert summary["arrival_spread_s"] is not None
    assert summary["arrival_spread_s"] > 5.0, summary
    sim = simulated("stop", "trajectory")
    assert sim["arrival_spread_s"] > 5.0
    for row in summary["drones"]:
        assert abs(row["arrival_s"] - sim["arrival_s"][row["drone"]]) <= ARRIVAL_TOLERANCE_S, row
        assert row["sent"] == 0, row  # trajectory following alone sends no gamma


def test_ctrl_c_stops_every_child_cleanly(tmp_path: Path) -> None:
    """SIGINT to `swarmd demo` mid-mission stops every daemon with SIGTERM: each exits cleanly."""
    import signal
    import time

    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "swarmd.cli", "demo", "--time-scale",
                             str(TIME_SCALE), "--out", str(out), "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_env(), stdin=subprocess.DEVNULL)
    assert proc.stdout is not None
    deadline = time.monotonic() + 60
    for line in proc.stdout:  # wait until the mission is flying
        if "t=" in line and "gamma" in line and " 0.00 s" not in line:
            break
        assert time.monotonic() < deadline, "no progress line"
    proc.send_signal(signal.SIGINT)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == 130, rest
    for did in ("drone1", "drone2"):
        log = (out / f"{did}.log").read_text()
        assert "shutdown_complete" in log, log[-2000:]
    from swarmd.recorder import read_messages

    for did in ("drone1", "drone2"):
        stream = read_messages(out / f"{did}.mcap")
        assert any(ch == "/tick" for ch, _, _ in stream)
        assert not stream.truncated  # finished by a clean shutdown, not cut off
