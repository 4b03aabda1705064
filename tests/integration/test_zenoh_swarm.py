"""Daemons over zenoh://: a swarm-wide start with one `swarmd ctl --zenoh` query, liveliness of
a killed daemon, and `swarmd demo --transport zenoh` flying the thesis scenarios."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from swarmd.clock import Clock
from swarmd.control import request
from swarmd.core.generators import thesis_preset
from swarmd.errors import SwarmdError
from swarmd.sim.launcher import DemoOptions, write_configs

pytest.importorskip("zenoh")

TIME_SCALE = 5.0  # as tests/integration/test_demo.py: fast, yet fine on two shared cores
MAX_SPREAD_S = 0.2  # the UDP demo's bound (tests/integration/test_demo.py)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "swarmd.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=_env(), stdin=subprocess.DEVNULL)


async def _status(sock: Path) -> dict[str, Any] | None:
    try:
        return await request(sock, {"op": "status"}, timeout=1.0)
    except SwarmdError:
        return None


@pytest.mark.timeout(90)
async def test_swarm_wide_start_over_zenoh_and_a_killed_daemon_seen_gone(tmp_path: Path) -> None:
    """One `ctl --zenoh --expect 2 start consensus --at T` schedules both daemons for the same
    instant, both switch to consensus together, and SIGKILLing one makes the other log (and
    record) it gone by liveliness within 2 s."""
    clock = Clock(TIME_SCALE)
    opts = DemoOptions(transport="zenoh", time_scale=TIME_SCALE)
    cfgs = write_configs(opts, thesis_preset(drones=2), tmp_path, tmp_path, clock.anchor)
    url = next(line for line in cfgs[0].read_text().splitlines() if "zenoh://" in line)
    endpoint = "tcp/" + url.split("zenoh://")[1].split("?")[0]
    socks = [tmp_path / "drone1.sock", tmp_path / "drone2.sock"]
    logs = [tmp_path / "drone1.log", tmp_path / "drone2.log"]
    procs = []
    try:
        for cfg, log in zip(cfgs, logs, strict=True):
            with log.open("wb") as f:
                procs.append(subprocess.Popen(  # noqa: ASYNC220 - returns at once
                    [sys.executable, "-m", "swarmd.cli", "run", "--config", str(cfg)],
                    stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=_env()))
        async with asyncio.timeout(30):
            while True:
                sts = [await _status(s) for s in socks]
                if all(st and st.get("pose_age_s") is not None for st in sts):
                    break
                await asyncio.sleep(0.05)
        at = clock.wall() + 1.5 * TIME_SCALE  # 1.5 real seconds ahead, in the daemons' time
        ctl = await asyncio.to_thread(_cli, "ctl", "--zenoh", endpoint, "--mission", "demo",
                                      "--expect", "2", "start", "consensus", "--at", repr(at))
        assert ctl.returncode == 0, ctl.stdout + ctl.stderr
        assert "drone1: ok" in ctl.stdout and "drone2: ok" in ctl.stdout
        sts = [await _status(s) for s in socks]
        assert [st["pending_start"]["at"] for st in sts if st] == [at, at]
        async with asyncio.timeout(20):
            while True:
                sts = [await _status(s) for s in socks]
                if all(st and st["mode"] == "consensus" and st["gamma"] > 1.0 for st in sts):
                    break
                await asyncio.sleep(0.05)
        assert abs(sts[0]["gamma"] - sts[1]["gamma"]) < 0.5  # type: ignore[index]
        killed_at = time.monotonic()
        procs[1].send_signal(signal.SIGKILL)
        async with asyncio.timeout(2.0):
            while True:
                events = [json.loads(line) for line in logs[0].read_text().splitlines()
                          if "peer_liveliness" in line]
                if any(e["peer"] == "drone2" and e["alive"] is False for e in events):
                    break
                await asyncio.sleep(0.02)
        assert time.monotonic() - killed_at < 2.0
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert procs[0].returncode == 0


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("scenario", ["nominal", "stop", "reverse"])
def test_demo_over_zenoh_flies_the_thesis_scenarios(tmp_path: Path, scenario: str) -> None:
    """`swarmd demo --transport zenoh` completes each scenario with every gamma exchanged and
    the UDP demo's arrival-spread bound."""
    out = tmp_path / scenario
    proc = _cli("demo", "--transport", "zenoh", "--scenario", scenario, "--time-scale",
                str(TIME_SCALE), "--out", str(out), "--quiet", "--no-plots", timeout=100)
    logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2000:]}"
                     for p in sorted(out.glob("*.log")))
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{logs}"
    summary = json.loads((out / "summary.json").read_text())
    assert "zenoh://" in (out / "drone1.toml").read_text()
    rows = summary["drones"]
    assert [r["drone"] for r in rows] == ["drone1", "drone2"]
    assert all(r["arrival_s"] is not None for r in rows)
    assert all(r["received"] > 0.9 * r["sent"] for r in rows)  # the peers heard each other
    assert summary["arrival_spread_s"] <= MAX_SPREAD_S
