"""Daemon configuration: the example files in etc/, validation errors, precedence, `swarmd run`."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from swarmd.config import SECTIONS, Config, build_config, load_config
from swarmd.daemon import check_config
from swarmd.errors import ConfigError

ETC = Path(__file__).resolve().parents[2] / "etc"
DAEMON_CONFIGS = sorted(ETC.glob("*.toml"))  # etc/missions/ holds missions, not configs
REQUIRED = {("drone", "id"), ("drone", "mission")}

MINIMAL = """\
[drone]
id = "drone1"
mission = "mission.toml"
"""

pytestmark = pytest.mark.timeout(60)


def write(tmp_path: Path, text: str, name: str = "swarmd.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_etc_has_daemon_configs() -> None:
    """etc/ holds the commented example and the two-drone pair, so the load test below runs."""
    names = {p.name for p in DAEMON_CONFIGS}
    assert {"swarmd.toml", "drone1.toml", "drone2.toml"} <= names


@pytest.mark.parametrize("path", DAEMON_CONFIGS, ids=lambda p: p.name)
def test_every_etc_config_loads(path: Path) -> None:
    """Every daemon config in etc/ loads, validates, and names a mission that holds its drone."""
    cfg = load_config(path, env={})
    check_config(cfg)
    assert cfg.source == str(path)
    assert cfg.resolve_path(cfg.drone.mission).is_file()


def test_example_config_lists_every_key_with_its_default() -> None:
    """etc/swarmd.toml sets every key of every section, each to the default of swarmd/config.py."""
    raw = tomllib.loads((ETC / "swarmd.toml").read_text(encoding="utf-8"))
    assert list(raw) == list(SECTIONS)  # every section, in the code's order
    defaults = Config()
    for name, cls in SECTIONS.items():
        keys = [f.name for f in dataclasses.fields(cls)]
        assert list(raw[name]) == keys, f"[{name}] keys differ from {cls.__name__}"
        for key in keys:
            if (name, key) in REQUIRED:
                continue
            want = getattr(getattr(defaults, name), key)
            got = raw[name][key]
            got = tuple(got) if isinstance(got, list) else got
            assert got == want, f"{name}.{key} = {got!r}, default {want!r}"
            assert type(got) is type(want), f"{name}.{key}: {type(got)} vs {type(want)}"


def test_example_config_comments_every_key() -> None:
    """Every key in etc/swarmd.toml has a comment line right above it (or above its group)."""
    lines = (ETC / "swarmd.toml").read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            above = [x for x in lines[max(0, i - 3):i] if x.strip()]
            assert any(x.lstrip().startswith("#") for x in above) or \
                "=" in above[-1], f"line {i + 1} {line!r} has no comment"


def test_drone_pair_is_a_loopback_udp_pair_on_the_thesis_mission() -> None:
    """etc/drone1.toml and etc/drone2.toml fly etc/missions/thesis.toml, each sending to the
    other's port."""
    c1 = load_config(ETC / "drone1.toml", env={})
    c2 = load_config(ETC / "drone2.toml", env={})
    assert (c1.drone.id, c2.drone.id) == ("drone1", "drone2")
    for c in (c1, c2):
        assert c.resolve_path(c.drone.mission).resolve() == (ETC / "missions/thesis.toml").resolve()
    b1, _, q1 = c1.transport.url.removeprefix("udp://").partition("?peer=")
    b2, _, q2 = c2.transport.url.removeprefix("udp://").partition("?peer=")
    assert b1.startswith("127.0.0.1:") and b2.startswith("127.0.0.1:")
    assert (q1, q2) == (b2, b1)
    assert c1.control.socket.replace("{drone}", "drone1") != \
        c2.control.socket.replace("{drone}", "drone2")


# ------------------------------------------------------------------------- errors
BAD = [
    # (what, extra TOML, text the message must hold besides the file name)
    ("unknown section", "[tik]\nrate_hz = 20\n", "tik"),
    ("unknown key", "[tick]\nrate = 20\n", "tick.rate"),
    ("wrong type, number", '[tick]\nrate_hz = "fast"\n', "tick.rate_hz"),
    ("wrong type, bool", "[recording]\nenabled = 3\n", "recording.enabled"),
    ("wrong type, string", "[transport]\nurl = 47000\n", "transport.url"),
    ("wrong type, list", "[transport]\nroster = [1, 2]\n", "transport.roster"),
    ("wrong type, table", '[safety.max_start_distance_m]\nm = 1\n', "safety.max_start_distance_m"),
    ("out of range, rate", "[tick]\nrate_hz = 0.1\n", "tick.rate_hz"),
    ("out of range, scale", "[tick]\ntime_scale = 0\n", "tick.time_scale"),
    ("out of range, gain", "[law]\na = -1\n", "law.a"),
    ("out of range, expiry", "[neighbours]\nexpiry_s = 0\n", "neighbours.expiry_s"),
    ("out of range, distance", "[safety]\nmax_start_distance_m = -1\n",
     "safety.max_start_distance_m"),
    ("bad choice", '[control]\nautostart = "now"\n', "control.autostart"),
    ("bad URL", '[vehicle]\nurl = "sim"\n', "vehicle.url"),
    ("bounds crossed", "[law]\ngamma_dot_min = 2\ngamma_dot_max = 1\n", "law.gamma_dot_min"),
]


@pytest.mark.parametrize(("what", "extra", "key"), BAD, ids=[b[0] for b in BAD])
def test_bad_config_names_file_and_key(tmp_path: Path, what: str, extra: str, key: str) -> None:
    """A config with an unknown section or key, a wrong type or an out-of-range value raises
    ConfigError naming the file and the key."""
    p = write(tmp_path, MINIMAL + extra)
    with pytest.raises(ConfigError) as info:
        load_config(p, env={})
    msg = str(info.value)
    assert str(p) in msg
    assert key in msg


@pytest.mark.parametrize(("text", "key"), [
    ('[drone]\nmission = "m.toml"\n', "drone.id"),
    ('[drone]\nid = "drone1"\n', "drone.mission"),
    ("[drone\nid = 1\n", "not valid TOML"),
    ('tick = "fast"\n' + MINIMAL, "[tick] must be a table"),
], ids=["no id", "no mission", "bad TOML", "section not a table"])
def test_missing_required_key_or_malformed_document(tmp_path: Path, text: str, key: str) -> None:
    """A config without drone.id or drone.mission, not TOML, or with a section that is not a
    table is refused, naming the file and what is wrong."""
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(p, env={})
    assert str(p) in str(info.value)
    assert key in str(info.value)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    """A config file that does not exist is a ConfigError naming the path."""
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(p, env={})


def test_a_missing_mission_is_refused_by_check_config(tmp_path: Path) -> None:
    """check_config refuses a config whose mission file does not load, naming drone.mission."""
    p = write(tmp_path, MINIMAL)
    cfg = load_config(p, env={})
    with pytest.raises(ConfigError, match=r"drone\.mission") as info:
        check_config(cfg)
    assert str(p) in str(info.value)


# ------------------------------------------------------------------------- precedence
def test_defaults_apply_when_nothing_is_set(tmp_path: Path) -> None:
    """Keys the file, the environment and the CLI leave out keep the dataclass defaults."""
    cfg = load_config(write(tmp_path, MINIMAL), env={})
    assert cfg.tick.rate_hz == 20.0
    assert cfg.law.gamma_dot_max == math.inf
    assert cfg.neighbours.expiry_s == 0.5


def test_environment_overrides_file_and_cli_overrides_environment(tmp_path: Path) -> None:
    """SWARMD_* variables beat the file, and the overrides argument (the CLI) beats both."""
    p = write(tmp_path, MINIMAL + "[tick]\nrate_hz = 10\ntime_scale = 2\n"
                                  "[recording]\nenabled = true\n")
    env = {"SWARMD_TICK_RATE_HZ": "30", "SWARMD_TICK_TIME_SCALE": "3",
           "SWARMD_RECORDING_ENABLED": "false", "SWARMD_TRANSPORT_ROSTER": "drone1, drone2",
           "UNRELATED": "x"}
    from_file = load_config(p, env={})
    assert (from_file.tick.rate_hz, from_file.tick.time_scale) == (10.0, 2.0)
    from_env = load_config(p, env=env)
    assert (from_env.tick.rate_hz, from_env.tick.time_scale) == (30.0, 3.0)
    assert from_env.recording.enabled is False
    assert from_env.transport.roster == ("drone1", "drone2")
    from_cli = load_config(p, env=env, overrides={"tick": {"rate_hz": 40.0}})
    assert from_cli.tick.rate_hz == 40.0
    assert from_cli.tick.time_scale == 3.0  # not on the command line: the environment's


def test_process_environment_is_read_by_default(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Without an explicit env, load_config reads SWARMD_* from os.environ."""
    monkeypatch.setenv("SWARMD_NEIGHBOURS_EXPIRY_S", "0.25")
    assert load_config(write(tmp_path, MINIMAL)).neighbours.expiry_s == 0.25


@pytest.mark.parametrize(("var", "value"), [
    ("SWARMD_TICK_RATE_HZ", "fast"),
    ("SWARMD_TICK_RATE_HZ", "0.1"),
    ("SWARMD_RECORDING_ENABLED", "maybe"),
])
def test_bad_environment_value_names_the_variable(tmp_path: Path, var: str, value: str) -> None:
    """A bad SWARMD_* value raises ConfigError naming the variable (or its key)."""
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, MINIMAL), env={var: value})
    msg = str(info.value)
    key = var.removeprefix("SWARMD_").lower().replace("_", ".", 1)
    assert var in msg or key in msg


def test_bad_cli_override_names_the_key(tmp_path: Path) -> None:
    """An out-of-range CLI override raises ConfigError naming the key."""
    with pytest.raises(ConfigError, match=r"tick\.time_scale"):
        load_config(write(tmp_path, MINIMAL), env={}, overrides={"tick": {"time_scale": -1.0}})


# ------------------------------------------------------------------------- swarmd run
def test_run_with_a_bad_config_exits_nonzero_and_does_not_start(tmp_path: Path) -> None:
    """`swarmd run --config bad.toml` exits non-zero, prints the error naming the file and the
    key on stderr, and opens neither its control socket nor its recording."""
    sock = tmp_path / "d.sock"
    p = write(tmp_path, MINIMAL + f'[tick]\nrate_hz = "fast"\n[recording]\npath = "rec.mcap"\n'
                                  f'[control]\nsocket = "{sock}"\n', name="bad.toml")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
    proc = subprocess.run([sys.executable, "-m", "swarmd.cli", "run", "--config", str(p)],
                          capture_output=True, text=True, timeout=30, env=env,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode != 0
    assert str(p) in proc.stderr
    assert "tick.rate_hz" in proc.stderr
    assert not sock.exists()
    assert not (tmp_path / "rec.mcap").exists()
    assert "daemon_ready" not in proc.stdout + proc.stderr


def test_run_with_a_missing_mission_exits_nonzero(tmp_path: Path) -> None:
    """`swarmd run` with a valid config whose mission file is missing exits non-zero naming
    drone.mission, without starting."""
    sock = tmp_path / "d.sock"
    p = write(tmp_path, MINIMAL + f'[control]\nsocket = "{sock}"\n', name="nomission.toml")
    env = {k: v for k, v in os.environ.items() if not k.startswith("SWARMD_")}
    proc = subprocess.run([sys.executable, "-m", "swarmd.cli", "run", "--config", str(p)],
                          capture_output=True, text=True, timeout=30, env=env,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode != 0
    assert "drone.mission" in proc.stderr
    assert not sock.exists()


@pytest.mark.parametrize(("section", "key", "value"), [
    ("tick", "rate_hz", "20"), ("neighbours", "predict", "true"),
    ("tick", "time_anchor", math.inf), ("recording", "flush_interval_s", math.inf),
    ("law", "gamma_dot_d", math.inf), ("vehicle", "pose_timeout_s", math.inf),
])
def test_file_values_must_have_their_type_and_be_finite(section: str, key: str,
                                                        value: object) -> None:
    """In a file, numbers written as strings and infinite times are refused, naming the key."""
    raw = {"drone": {"id": "d1", "mission": "m.toml"}, section: {key: value}}
    with pytest.raises(ConfigError, match=rf"{section}\.{key}"):
        build_config(raw, "f.toml")


def test_environment_strings_are_parsed() -> None:
    """SWARMD_* variables are text, so they are parsed into the key's type."""
    raw = {"drone": {"id": "d1", "mission": "m.toml"}}
    cfg = build_config(raw, "f.toml", env={"SWARMD_TICK_RATE_HZ": "25",
                                           "SWARMD_NEIGHBOURS_PREDICT": "true"})
    assert cfg.tick.rate_hz == 25.0 and cfg.neighbours.predict is True
