"""Daemon configuration: TOML -> frozen dataclasses, validated once.

One file per drone (see etc/swarmd.toml for every key, commented). Precedence: CLI flags, then
``SWARMD_<SECTION>_<KEY>`` environment variables (e.g. ``SWARMD_TRANSPORT_URL``,
``SWARMD_TICK_RATE_HZ``), then the file, then the defaults here. Every error names the file and
the key (``drone.id``), and says what was expected.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import types
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from swarmd.errors import ConfigError


@dataclass(frozen=True)
class DroneSection:
    id: str = ""
    mission: str = ""  # mission file; relative paths are relative to the config file
    mission_id: str = ""  # the swarm's mission name on the wire; default: the file's stem


@dataclass(frozen=True)
class TransportSection:
    url: str = "udp://127.0.0.1:47000"
    key_file: str = ""  # HMAC-SHA256 swarm key (owner-only file); empty: no authentication
    roster: tuple[str, ...] = ()  # accepted senders; empty: the mission's drone ids
    neighbours: tuple[str, ...] = ()  # topology: which senders count; empty: all in the roster


@dataclass(frozen=True)
class VehicleSection:
    url: str = "sim://"
    pose_timeout_s: float = 0.5  # a pose older than this is not used to start


@dataclass(frozen=True)
class TickSection:
    rate_hz: float = 20.0
    time_scale: float = 1.0
    time_anchor: float = 0.0  # unix time the scaled clock is anchored at (0: the start)
    lead_ticks: float = 0.5  # setpoint lead along the target velocity, in ticks


@dataclass(frozen=True)
class LawSection:
    a: float = 4.0
    b: float = 6.0
    k_alpha: float = 40.0
    eps: float = 0.02
    gamma_dot_d: float = 1.0
    gamma_dot_min: float = -math.inf
    gamma_dot_max: float = math.inf
    gamma_ddot_max: float = math.inf


@dataclass(frozen=True)
class NeighboursSection:
    expiry_s: float = 0.5
    predict: bool = False


@dataclass(frozen=True)
class RecordingSection:
    enabled: bool = True
    path: str = "swarmd-{drone}-{start}.mcap"  # {drone}, {start} (UTC time) are filled in
    flush_interval_s: float = 1.0


@dataclass(frozen=True)
class ControlSection:
    socket: str = "/run/swarmd/{drone}.sock"
    autostart: str = ""  # "", "trajectory" or "consensus": start by itself once ready
    autostart_at: float = 0.0  # unix time for the autostart (0: as soon as ready)


@dataclass(frozen=True)
class SafetySection:
    max_start_distance_m: float = 1.0  # refuse to start farther than this from the start pose
    geofence: tuple[float, ...] = ()  # (xmin, ymin, zmin, xmax, ymax, zmax); empty: no fence
    max_step_m: float = 2.0  # a setpoint is at most this far from the current pose
    max_speed: float = 5.0  # velocity feed-forward cap (m/s)
    exit_when_done: bool = False  # exit 0 once the mission is accomplished


@dataclass(frozen=True)
class Config:
    drone: DroneSection = field(default_factory=DroneSection)
    transport: TransportSection = field(default_factory=TransportSection)
    vehicle: VehicleSection = field(default_factory=VehicleSection)
    tick: TickSection = field(default_factory=TickSection)
    law: LawSection = field(default_factory=LawSection)
    neighbours: NeighboursSection = field(default_factory=NeighboursSection)
    recording: RecordingSection = field(default_factory=RecordingSection)
    control: ControlSection = field(default_factory=ControlSection)
    safety: SafetySection = field(default_factory=SafetySection)
    source: str = "<defaults>"
    base_dir: str = "."

    def resolve_path(self, p: str) -> Path:
        """A path from the config, relative to the config file's folder."""
        path = Path(p.replace("{drone}", self.drone.id)).expanduser()
        return path if path.is_absolute() else Path(self.base_dir) / path


SECTIONS: dict[str, type] = {name: typ for name, typ in get_type_hints(Config).items()
                             if name not in ("source", "base_dir")}


def _section_types(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _convert(value: Any, typ: Any, where: str, text: bool = False) -> Any:
    """Check/convert one value to the field type; ConfigError naming ``where`` otherwise.

    Strings are parsed as numbers/booleans/lists only when ``text`` (environment variables);
    in a TOML file a number must be written as a number.
    """
    origin = get_origin(typ)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(typ) if a is not type(None)]
        return _convert(value, args[0], where, text)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if text and isinstance(value, str) and value.lower() in (
                "1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if typ is float:
        if text and isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if origin is tuple and get_args(typ)[0] is float:
        if text and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list of numbers, got {value!r}")
        return tuple(_convert(v, float, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is tuple:
        if text and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{where}: expected a list of strings, got {value!r}")
        return tuple(value)
    raise ConfigError(f"{where}: unsupported type")  # pragma: no cover


def _env_overrides(env: Mapping[str, str]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for name, cls in SECTIONS.items():
        for key in _section_types(cls):
            var = f"SWARMD_{name.upper()}_{key.upper()}"
            if var in env:
                out.setdefault(name, {})[key] = env[var]
    return out


def build_config(raw: Mapping[str, Any], source: str = "<config>", base_dir: str = ".",
                 env: Mapping[str, str] | None = None,
                 overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Validate a parsed document plus environment and CLI overrides into a Config."""
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {', '.join(unknown)} "
                          f"(known: {', '.join(SECTIONS)})")
    layers: list[tuple[str, Mapping[str, Any]]] = [(source, raw)]
    if env is not None:
        layers.append(("environment", _env_overrides(env)))
    if overrides:
        layers.append(("command line", overrides))
    sections: dict[str, Any] = {}
    for name, cls in SECTIONS.items():
        hints = _section_types(cls)
        values: dict[str, Any] = {}
        for origin, layer in layers:
            part = layer.get(name, {})
            if not isinstance(part, Mapping):
                raise ConfigError(f"{origin}: [{name}] must be a table, got {part!r}")
            for key, value in part.items():
                where = f"{origin}: {name}.{key}" if origin != "environment" else \
                    f"environment: SWARMD_{name.upper()}_{key.upper()}"
                if key not in hints:
                    raise ConfigError(f"{where}: unknown key (known in [{name}]: "
                                      f"{', '.join(hints)})")
                if value is None:
                    continue
                values[key] = _convert(value, hints[key], where, origin == "environment")
        sections[name] = cls(**values)
    cfg = Config(**sections, source=source, base_dir=base_dir)
    _validate(cfg)
    return cfg


def _validate(cfg: Config) -> None:
    src = cfg.source

    def bad(key: str, msg: str) -> ConfigError:
        return ConfigError(f"{src}: {key}: {msg}")

    d = cfg.drone
    if not d.id:
        raise bad("drone.id", "missing (every daemon needs its drone id)")
    if len(d.id.encode()) > 64 or not d.id.isprintable():
        raise bad("drone.id", f"must be 1..64 printable characters, got {d.id!r}")
    if not d.mission:
        raise bad("drone.mission", "missing (the mission file to fly)")
    if "://" not in cfg.transport.url:
        raise bad("transport.url", f"expected a URL like udp://127.0.0.1:47000, got "
                                   f"{cfg.transport.url!r}")
    if "://" not in cfg.vehicle.url:
        raise bad("vehicle.url", f"expected a URL like sim:// or mavlink+udp://..., got "
                                 f"{cfg.vehicle.url!r}")
    t = cfg.tick
    if not 0.5 <= t.rate_hz <= 1000.0:
        raise bad("tick.rate_hz", f"must be within 0.5..1000 Hz, got {t.rate_hz!r}")
    if not 0.01 <= t.time_scale <= 1000.0:
        raise bad("tick.time_scale", f"must be within 0.01..1000, got {t.time_scale!r}")
    if not 0.0 <= t.lead_ticks <= 2.0:
        raise bad("tick.lead_ticks", f"must be within 0..2, got {t.lead_ticks!r}")
    law = cfg.law
    for key in ("a", "b", "k_alpha"):
        v = getattr(law, key)
        if not (math.isfinite(v) and v >= 0.0):
            raise bad(f"law.{key}", f"must be a finite number >= 0, got {v!r}")
    if not (math.isfinite(law.eps) and law.eps > 0.0):
        raise bad("law.eps", f"must be > 0 m/s, got {law.eps!r}")
    if law.gamma_dot_min > law.gamma_dot_max:
        raise bad("law.gamma_dot_min", "must not exceed law.gamma_dot_max")
    if not law.gamma_ddot_max > 0.0:
        raise bad("law.gamma_ddot_max", f"must be > 0, got {law.gamma_ddot_max!r}")
    if not (math.isfinite(cfg.neighbours.expiry_s) and cfg.neighbours.expiry_s > 0.0):
        raise bad("neighbours.expiry_s", f"must be > 0 s, got {cfg.neighbours.expiry_s!r}")
    if cfg.control.autostart not in ("", "trajectory", "consensus"):
        raise bad("control.autostart", f"expected '', 'trajectory' or 'consensus', got "
                                       f"{cfg.control.autostart!r}")
    for key, val in (("recording.flush_interval_s", cfg.recording.flush_interval_s),
                     ("vehicle.pose_timeout_s", cfg.vehicle.pose_timeout_s)):
        if not (math.isfinite(val) and val > 0.0):
            raise bad(key, f"must be a finite number of seconds > 0, got {val!r}")
    for key, val in (("tick.time_anchor", t.time_anchor), ("law.gamma_dot_d", law.gamma_dot_d),
                     ("control.autostart_at", cfg.control.autostart_at),
                     ("safety.max_start_distance_m", cfg.safety.max_start_distance_m)):
        if not math.isfinite(val):
            raise bad(key, f"must be a finite number, got {val!r}")
    if not cfg.safety.max_start_distance_m > 0.0:
        raise bad("safety.max_start_distance_m", "must be > 0 m")
    g = cfg.safety.geofence
    if g:
        if len(g) != 6 or not all(math.isfinite(v) for v in g):
            raise bad("safety.geofence", f"expected 6 finite numbers [xmin, ymin, zmin, xmax, "
                                         f"ymax, zmax], got {list(g)}")
        if not all(g[k] < g[k + 3] for k in range(3)):
            raise bad("safety.geofence", f"each min must be below its max, got {list(g)}")
    for key in ("max_step_m", "max_speed"):
        if not getattr(cfg.safety, key) > 0.0:
            raise bad(f"safety.{key}", f"must be > 0, got {getattr(cfg.safety, key)!r}")


def load_config(path: str | Path, env: Mapping[str, str] | None = None,
                overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Read one drone's TOML config (plus environment and CLI overrides) and validate it."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text: {exc}") from exc
    return build_config(raw, str(p), str(p.parent.resolve()),
                        os.environ if env is None else env, overrides)


def config_to_toml(cfg: Config) -> str:
    """The effective configuration as TOML (recorded in the MCAP metadata)."""
    lines: list[str] = []
    for name in SECTIONS:
        sec = getattr(cfg, name)
        lines.append(f"[{name}]")
        for f in dataclasses.fields(sec):
            v = getattr(sec, f.name)
            if isinstance(v, bool):
                s = "true" if v else "false"
            elif isinstance(v, float):
                s = "inf" if v == math.inf else "-inf" if v == -math.inf else repr(v)
            elif isinstance(v, tuple):
                s = "[" + ", ".join(repr(x) if isinstance(x, float) else _q(x) for x in v) + "]"
            else:
                s = _q(str(v))
            lines.append(f"{f.name} = {s}")
        lines.append("")
    return "\n".join(lines)


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'
