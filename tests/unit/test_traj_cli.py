"""``swarmd traj circle | waypoints | check | sample`` (swarmd/traj_cli.py)."""

from __future__ import annotations

import itertools
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from swarmd.cli import main
from swarmd.core.mission import Mission, load_mission, mission_from_dict
from swarmd.core.trajectory import Trajectory

pytestmark = pytest.mark.timeout(60)


@pytest.fixture()
def preset_file(tmp_path: Path) -> Path:
    """The thesis preset written by `traj circle --preset thesis`."""
    path = tmp_path / "thesis.toml"
    assert main(["traj", "circle", "--preset", "thesis", "-o", str(path)]) == 0
    return path


def _scan(mission: Mission, step: float = 0.005) -> tuple[float, float, float]:
    """(min separation of any pair, max speed, max accel) by scalar sampling, independently."""
    n = math.ceil(mission.duration / step)
    sep, speed, accel = math.inf, 0.0, 0.0
    for k in range(n + 1):
        t = mission.duration * k / n
        samples = [d.trajectory.sample(t) for d in mission.drones]
        for s in samples:
            speed = max(speed, math.hypot(s.vx, s.vy, s.vz))
            accel = max(accel, math.hypot(s.ax, s.ay, s.az))
        for a, b in itertools.combinations(samples, 2):
            sep = min(sep, math.dist((a.x, a.y, a.z), (b.x, b.y, b.z)))
    return sep, speed, accel


def test_circle_writes_a_loadable_mission(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                          ) -> None:
    """traj circle -o writes a loadable mission with the asked geometry and reports its error."""
    out = tmp_path / "c.toml"
    rc = main(["traj", "circle", "-o", str(out), "--center", "1,-2", "--radius", "1.5",
               "--altitude", "2", "--period", "20", "--direction", "cw", "--start-angle", "0",
               "--ease", "2", "--id", "alpha", "--yaw-mode", "tangent"])
    assert rc == 0
    m = load_mission(out)
    assert m.ids == ("alpha",) and m.frame == "ENU"
    tr = m.drone("alpha").trajectory
    assert (tr.start.x, tr.start.y, tr.start.z) == pytest.approx((2.5, -2.0, 2.0))
    assert tr.duration == pytest.approx(22.0)
    s = tr.sample(11.0)
    assert (s.x - 1.0) * s.vy - (s.y + 2.0) * s.vx < 0  # clockwise
    err = capsys.readouterr().err
    found = re.search(r"alpha: max radial error ([0-9.]+) mm", err)
    assert found is not None, err
    measured = float(found.group(1))
    assert measured <= 1.0
    worst = max(abs(math.hypot(tr.posvel(t).x - 1.0, tr.posvel(t).y + 2.0) - 1.5)
                for t in [22.0 * i / 3000 for i in range(3001)])
    assert worst * 1e3 == pytest.approx(measured, abs=2e-4)


def test_circle_without_output_prints_toml(capsys: pytest.CaptureFixture[str]) -> None:
    """Without -o the mission TOML goes to stdout and the error report to stderr."""
    assert main(["traj", "circle", "--radius", "0.8"]) == 0
    captured = capsys.readouterr()
    m = mission_from_dict(tomllib.loads(captured.out))
    assert m.ids == ("drone1",)
    assert "radial error" in captured.err and "radial error" not in captured.out


def test_circle_json_output(tmp_path: Path) -> None:
    """An output name ending in .json gets the JSON form, which loads too."""
    out = tmp_path / "c.json"
    assert main(["traj", "circle", "--preset", "thesis", "--drones", "3", "-o", str(out)]) == 0
    assert json.loads(out.read_text())["format"] == "swarmd-mission/1"
    assert load_mission(out).ids == ("drone1", "drone2", "drone3")


def test_preset_refuses_geometry_options(capsys: pytest.CaptureFixture[str]) -> None:
    """--preset with --radius is a user error (exit 2) naming the option."""
    assert main(["traj", "circle", "--preset", "thesis", "--radius", "2"]) == 2
    assert "--radius" in capsys.readouterr().err


def test_check_passes_on_the_preset(preset_file: Path, capsys: pytest.CaptureFixture[str]
                                    ) -> None:
    """check exits 0 on the preset with generous limits and reports T_d and the closest pair."""
    rc = main(["traj", "check", str(preset_file), "--max-speed", "1", "--max-accel", "1",
               "--min-separation", "0.4"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "drone1 - drone2" in out and "OK" in out
    assert re.search(r"drone1\s+40\.000", out)


def test_check_json_figures_match_independent_sampling(
        preset_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """check --json reports the same min separation, max speed and accel as scalar sampling."""
    assert main(["traj", "check", str(preset_file), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    sep, speed, accel = _scan(load_mission(preset_file))
    assert report["ok"] is True
    assert report["min_separation"]["min_separation"] == pytest.approx(sep, abs=1e-4)
    assert max(d["max_speed"] for d in report["drones"]) == pytest.approx(speed, rel=1e-3)
    assert max(d["max_accel"] for d in report["drones"]) == pytest.approx(accel, rel=1e-2)
    assert [d["duration"] for d in report["drones"]] == [40.0, 40.0]


def test_check_fails_when_drones_come_closer_than_asked(
        preset_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A --min-separation above the real minimum exits 1 naming the pair and a time."""
    sep, _, _ = _scan(load_mission(preset_file))
    assert main(["traj", "check", str(preset_file), "--min-separation", f"{sep - 0.01}"]) == 0
    capsys.readouterr()
    assert main(["traj", "check", str(preset_file), "--min-separation", f"{sep + 0.01}"]) == 1
    out = capsys.readouterr().out
    assert re.search(r"FAIL: drones drone1 and drone2 .*t=\d+\.\d+ s", out), out


def test_check_fails_on_a_too_small_speed_or_accel_limit(
        preset_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--max-speed or --max-accel below the planned maximum exits 1 naming drone and time."""
    _, speed, accel = _scan(load_mission(preset_file))
    assert main(["traj", "check", str(preset_file), "--max-speed", f"{speed * 1.01}"]) == 0
    assert main(["traj", "check", str(preset_file), "--max-speed", f"{speed * 0.95}"]) == 1
    out = capsys.readouterr().out
    assert re.search(r"FAIL: drone drone1 exceeds --max-speed .* from t=\d+\.\d+ s", out), out
    assert main(["traj", "check", str(preset_file), "--max-accel", f"{accel * 0.95}",
                 "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    assert {v["drone"] for v in report["violations"]} == {"drone1", "drone2"}
    assert all(v["kind"] == "max_accel" and 0 <= v["t"] <= 40 for v in report["violations"])


def test_check_handles_twenty_drones(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """check reports all 190 pairs of a 20-drone preset, none closer than the 0.5 m clearance."""
    path = tmp_path / "20.toml"
    assert main(["traj", "circle", "--preset", "thesis", "--drones", "20", "-o", str(path)]) == 0
    capsys.readouterr()
    assert main(["traj", "check", str(path), "--json", "--min-separation", "0.49"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert len(report["pairs"]) == 190
    assert report["min_separation"]["min_separation"] == pytest.approx(0.5, abs=1e-3)


def test_check_refuses_an_invalid_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    """An invalid mission file is a user error (exit 2), not a crash."""
    bad = tmp_path / "bad.toml"
    bad.write_text('format = "swarmd-mission/1"\nframe = "ENU"\n', encoding="utf-8")
    assert main(["traj", "check", str(bad)]) == 2
    assert "bad.toml" in capsys.readouterr().err


def test_sample_prints_json_lines_matching_the_trajectory(
        preset_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """sample prints one JSON object per --t with Trajectory.sample's values, in file order."""
    times = [-1.0, 0.0, 3.3, 17.25, 40.0, 55.0]
    argv = ["traj", "sample", str(preset_file), "--drone", "drone2"]
    for t in times:
        argv += ["--t", str(t)]
    assert main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    tr: Trajectory = load_mission(preset_file).drone("drone2").trajectory
    assert len(lines) == len(times)
    keys = ["t", "x", "y", "z", "yaw", "vx", "vy", "vz", "yaw_rate", "ax", "ay", "az"]
    for line, t in zip(lines, times, strict=True):
        got = json.loads(line)
        assert list(got) == keys
        want = tr.sample(t)._asdict()
        assert got == {k: want[k] for k in keys}


def test_sample_unknown_drone_is_a_user_error(preset_file: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Sampling a drone not in the file exits 2 and lists the drones present."""
    assert main(["traj", "sample", str(preset_file), "--drone", "drone7", "--t", "1"]) == 2
    assert "drone1, drone2" in capsys.readouterr().err


def test_waypoints_from_points(tmp_path: Path) -> None:
    """waypoints --point writes a mission passing through the points, yaw given in degrees."""
    out = tmp_path / "w.toml"
    assert main(["traj", "waypoints", "-o", str(out), "--id", "w1",
                 "--point", "0,0,0,1,0", "--point", "2,1,0,1.5,90",
                 "--point", "5,1,2,1,180"]) == 0
    tr = load_mission(out).drone("w1").trajectory
    for t, p in ((0.0, (0, 0, 1, 0)), (2.0, (1, 0, 1.5, math.pi / 2)),
                 (5.0, (1, 2, 1, math.pi))):
        s = tr.sample(t)
        assert (s.x, s.y, s.z, s.yaw) == pytest.approx(p, abs=1e-9)


def test_waypoints_from_csv(tmp_path: Path) -> None:
    """waypoints --csv reads a t,x,y,z header file and passes through its rows."""
    rows = [(1.0, 0.0, 0.0, 1.0), (3.0, 2.0, 1.0, 1.0), (4.5, 2.0, 3.0, 2.0)]
    csv_path = tmp_path / "wp.csv"
    csv_path.write_text("t,x,y,z\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    out = tmp_path / "w.toml"
    assert main(["traj", "waypoints", "--csv", str(csv_path), "-o", str(out)]) == 0
    tr = load_mission(out).drone("drone1").trajectory
    assert tr.duration == pytest.approx(3.5)
    for r in rows:
        s = tr.sample(r[0] - 1.0)
        assert (s.x, s.y, s.z) == pytest.approx(r[1:], abs=1e-9)


@pytest.mark.parametrize(("text", "needle"), [
    ("t,x,y\n0,0,0\n1,1,1\n", "header"),
    ("t,x,y,z\n0,0,0,0\n1,1,one,1\n", "row 3"),
    ("t,x,y,z\n0,0,0,0\n0,1,1,1\n", "increase"),
    ("t,x,y,z\n0,0,0,0\n", "at least 2"),
])
def test_waypoints_refuse_bad_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                  text: str, needle: str) -> None:
    """A malformed waypoint file is a user error (exit 2) saying what is wrong."""
    csv_path = tmp_path / "wp.csv"
    csv_path.write_text(text)
    assert main(["traj", "waypoints", "--csv", str(csv_path)]) == 2
    assert needle in capsys.readouterr().err


def test_real_subprocess_writes_and_checks(tmp_path: Path) -> None:
    """`python -m swarmd.cli traj circle` in a real process writes a file that check accepts."""
    out = tmp_path / "p.toml"
    made = subprocess.run([sys.executable, "-m", "swarmd.cli", "traj", "circle", "--preset",
                           "thesis", "-o", str(out)], capture_output=True, text=True,
                          timeout=60, check=False)
    assert made.returncode == 0, made.stderr
    assert "drone2: max radial error" in made.stderr
    checked = subprocess.run([sys.executable, "-m", "swarmd.cli", "traj", "check", str(out),
                              "--min-separation", "10"], capture_output=True, text=True,
                             timeout=60, check=False)
    assert checked.returncode == 1
    assert "drone1 and drone2" in checked.stdout
