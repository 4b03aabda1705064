"""`swarmd log` on recordings made by real daemons: `swarmd demo` runs and a SIGKILLed daemon.

One demo per scenario runs once per session (about 12 s each at time scale 5); the nominal one
also writes its plots, to show that `swarmd demo` does.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from swarmd.analysis.summary import load_digests, summarise
from swarmd.recorder import read_messages
from swarmd.schemas import validate

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

SCENARIOS = ("nominal", "stop")


@pytest.fixture(scope="session")
def demo_runs() -> Iterator[dict[str, Path]]:
    """Output folders of `swarmd demo --time-scale 5` for each scenario."""
    root = Path(tempfile.mkdtemp(prefix="swlog"))
    out: dict[str, Path] = {}
    for sc in SCENARIOS:
        folder = root / sc
        cmd = [sys.executable, "-m", "swarmd.cli", "demo", "--scenario", sc, "--time-scale",
               "5", "--quiet", "--out", str(folder)]
        if sc != "nominal":
            cmd.append("--no-plots")
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=150, check=False)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
        out[sc] = folder
    yield out


def _files(folder: Path) -> list[Path]:
    return sorted(folder.glob("drone*.mcap"))


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_summary_agrees_with_swarmd_sim_and_the_demo(demo_runs: dict[str, Path],
                                                     scenario: str) -> None:
    """The summary of a demo's files gives the sim's arrival spread (within 0.1 s) and
    coordination error (within 0.15 s), and the demo's own arrival times (within 5 ms)."""
    report = summarise(load_digests(_files(demo_runs[scenario])))
    assert not report["warnings"], report["warnings"]
    sim = json.loads(subprocess.run(
        [sys.executable, "-m", "swarmd.cli", "sim", "--scenario", scenario, "--json"],
        capture_output=True, text=True, check=True, timeout=60).stdout)
    assert abs(report["arrival"]["spread_s"] - sim["arrival_spread_s"]) < 0.1
    assert abs(report["coordination_error"]["max_s"]
               - sim["max_coordination_error_s"]) < 0.15
    demo = json.loads((demo_runs[scenario] / "summary.json").read_text())
    for row in demo["drones"]:
        assert report["arrival"]["per_drone_s"][row["drone"]] == pytest.approx(
            row["arrival_s"], abs=5e-3)  # /mode is logged just after the status stamp
    assert report["coordination_error"]["max_s"] == pytest.approx(
        demo["max_coordination_error_s"], abs=0.02)
    assert all(lk["loss_rate"] is not None and lk["loss_rate"] < 0.01
               for lk in report["links"])
    assert not report["clock_offsets"]["applied"]  # one machine, one clock


def test_stop_disturbance_decays_at_least_at_the_bound(demo_runs: dict[str, Path]) -> None:
    """In the stop scenario one disturbance is found after t = 11 s, and its measured decay rate
    is positive and at or above (1.12) for T = 1 s (mu close to 1 on this complete graph)."""
    c = summarise(load_digests(_files(demo_runs["stop"])))["connectivity"]
    ep = max(c["episodes"], key=lambda e: e["peak"])
    assert ep["start_s"] > 10.5 and ep["peak"] > 1.0
    assert ep["rate_per_s"] > 0.5
    w1 = next(w for w in c["windows"] if w["window_s"] == 1.0)
    assert w1["mu"] > 0.9
    assert ep["meets_bound"]["1"]


def test_demo_writes_its_plots(demo_runs: dict[str, Path]) -> None:
    """`swarmd demo` without --no-plots leaves the seven PNG figures in OUT/plots."""
    pytest.importorskip("matplotlib")
    pngs = sorted(p.name for p in (demo_runs["nominal"] / "plots").glob("*.png"))
    assert len(pngs) == 7 and "coordination_error.png" in pngs, pngs
    assert not (demo_runs["stop"] / "plots").exists()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_pose_and_setpoint_messages_match_the_foxglove_schema_in_the_file(
        demo_runs: dict[str, Path], scenario: str) -> None:
    """Every /pose and /setpoint message recorded validates against the foxglove.PoseInFrame
    JSON Schema stored in the same file."""
    for path in _files(demo_runs[scenario]):
        stream = read_messages(path)
        counts = {"/pose": 0, "/setpoint": 0}
        for topic, _, msg in stream:
            if topic in counts:
                validate(msg, stream.schemas[topic])
                counts[topic] += 1
        assert stream.schemas["/pose"]["title"] == "foxglove.PoseInFrame"
        assert stream.schemas["/setpoint"]["title"] == "foxglove.PoseInFrame"
        assert counts["/pose"] > 500 and counts["/setpoint"] > 500, counts


def test_sigkilled_daemon_file_gives_a_summary_with_a_warning(tmp_path: Path) -> None:
    """A daemon SIGKILLed while flying leaves a cut file that `swarmd log summary` still reads:
    exit status 0, ticks counted, and a warning that it is truncated."""
    from swarmd.clock import Clock
    from swarmd.core.generators import thesis_preset
    from swarmd.sim.launcher import DemoOptions, write_configs

    sock_dir = Path(tempfile.mkdtemp(prefix="swk"))
    opts = DemoOptions(drones=1, time_scale=5.0)
    (cfg,) = write_configs(opts, thesis_preset(drones=1), tmp_path, sock_dir, Clock(5.0).anchor)
    cfg.write_text(cfg.read_text() + 'autostart = "trajectory"\n')  # the [control] section
    log = (tmp_path / "run.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "swarmd.cli", "run", "--config", str(cfg)],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    mcap = tmp_path / "drone1.mcap"
    try:
        deadline = time.monotonic() + 30.0
        while not (mcap.exists() and mcap.stat().st_size > 60_000):
            assert proc.poll() is None, (tmp_path / "run.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "no recording growing"
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
    r = subprocess.run([sys.executable, "-m", "swarmd.cli", "log", "summary", "--json",
                        str(mcap)], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["files"][0]["truncated"]
    assert report["ticks"]["drone1"]["count"] > 20
    assert "truncated" in r.stderr
