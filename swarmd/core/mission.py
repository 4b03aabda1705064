"""The mission file: ``swarmd-mission/1`` in TOML (or JSON with the same structure).

Loading validates everything once and raises :class:`MissionError` naming the file, drone,
segment and field of the first problem found. Writing produces TOML that loads back exactly.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarmd.errors import MissionError

from .trajectory import POS_POINTS, TIMING_POINTS, YAW_POINTS, Segment, Trajectory

FORMAT = "swarmd-mission/1"
FRAMES = ("ENU", "NED")
C0_TOLERANCE_M = 1e-3
_TOP_KEYS = {"format", "frame", "drones", "name", "description", "c0_tolerance"}
_DRONE_KEYS = {"id", "segments"}
_SEGMENT_KEYS = {"duration", "x", "y", "z", "yaw", "timing"}
_COUNTS = {"x": POS_POINTS, "y": POS_POINTS, "z": POS_POINTS, "yaw": YAW_POINTS,
           "timing": TIMING_POINTS}


@dataclass(frozen=True)
class DronePlan:
    """One drone's entry in a mission: its id and its trajectory."""

    id: str
    trajectory: Trajectory

    @property
    def segments(self) -> tuple[Segment, ...]:
        return self.trajectory.segments


@dataclass(frozen=True)
class Mission:
    """A validated mission: frame, name and one trajectory per drone, in file order."""

    frame: str
    drones: tuple[DronePlan, ...]
    name: str = ""
    description: str = ""

    def drone(self, drone_id: str) -> DronePlan:
        """The plan of ``drone_id``; MissionError naming the known ids otherwise."""
        for d in self.drones:
            if d.id == drone_id:
                return d
        known = ", ".join(d.id for d in self.drones)
        raise MissionError(f"drone {drone_id!r} is not in the mission (drones: {known})")

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(d.id for d in self.drones)

    @property
    def duration(self) -> float:
        """T_d of the whole mission: the longest drone's."""
        return max(d.trajectory.duration for d in self.drones)


def _where(source: str, drone: str | None = None, seg: int | None = None,
           field: str | None = None) -> str:
    parts = [source]
    if drone is not None:
        parts.append(f"drone {drone!r}")
    if seg is not None:
        parts.append(f"segment {seg}")
    if field is not None:
        parts.append(f"field {field!r}")
    return ": ".join(parts)


def _finite_list(value: Any, count: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise MissionError(f"{where}: expected a list of {count} numbers, got {value!r}")
    if len(value) != count:
        raise MissionError(f"{where}: expected {count} control points, got {len(value)}")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MissionError(f"{where}[{i}]: expected a number, got {v!r}")
        f = float(v)
        if not math.isfinite(f):
            raise MissionError(f"{where}[{i}]: not a finite number: {v!r}")
        out.append(f)
    return tuple(out)


def _parse_segment(raw: Any, source: str, drone: str, k: int) -> Segment:
    where = _where(source, drone, k)
    if not isinstance(raw, Mapping):
        raise MissionError(f"{where}: expected a table, got {raw!r}")
    unknown = sorted(set(raw) - _SEGMENT_KEYS)
    if unknown:
        raise MissionError(f"{where}: unknown key(s) {', '.join(unknown)} "
                           f"(known: {', '.join(sorted(_SEGMENT_KEYS))})")
    for key in sorted(_SEGMENT_KEYS):
        if key not in raw:
            raise MissionError(f"{_where(source, drone, k, key)}: missing")
    dur = raw["duration"]
    if isinstance(dur, bool) or not isinstance(dur, (int, float)) or not math.isfinite(dur):
        raise MissionError(f"{_where(source, drone, k, 'duration')}: not a finite number: {dur!r}")
    if dur <= 0:
        raise MissionError(f"{_where(source, drone, k, 'duration')}: must be > 0, got {dur!r}")
    vals = {key: _finite_list(raw[key], n, _where(source, drone, k, key))
            for key, n in _COUNTS.items()}
    timing = vals["timing"]
    tw = _where(source, drone, k, "timing")
    if abs(timing[0]) > 1e-9:
        raise MissionError(f"{tw}: must start at 0, got {timing[0]!r}")
    if abs(timing[-1] - 1.0) > 1e-9:
        raise MissionError(f"{tw}: must end at 1, got {timing[-1]!r}")
    for i in range(1, len(timing)):
        if timing[i] < timing[i - 1]:
            raise MissionError(f"{tw}: decreasing at index {i} "
                               f"({timing[i - 1]!r} -> {timing[i]!r}); zeta(tau) must not go back")
    return Segment(float(dur), vals["x"], vals["y"], vals["z"], vals["yaw"], timing)


def mission_from_dict(data: Mapping[str, Any], source: str = "<mission>") -> Mission:
    """Validate a parsed mission document and build the trajectories."""
    if not isinstance(data, Mapping):
        raise MissionError(f"{source}: expected a table at the top level")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise MissionError(f"{source}: unknown top-level key(s) {', '.join(unknown)} "
                           f"(known: {', '.join(sorted(_TOP_KEYS))})")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise MissionError(f"{source}: field 'format': expected {FORMAT!r}, got {fmt!r}")
    frame = data.get("frame", "ENU")
    if frame not in FRAMES:
        raise MissionError(f"{source}: field 'frame': expected one of {FRAMES}, got {frame!r}")
    tol = data.get("c0_tolerance", C0_TOLERANCE_M)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol >= 0:
        raise MissionError(f"{source}: field 'c0_tolerance': expected a number >= 0, got {tol!r}")
    drones_raw = data.get("drones")
    if not isinstance(drones_raw, list) or not drones_raw:
        raise MissionError(f"{source}: field 'drones': expected at least one [[drones]] entry")
    seen: set[str] = set()
    plans = []
    for n, d in enumerate(drones_raw):
        if not isinstance(d, Mapping):
            raise MissionError(f"{source}: drones[{n}]: expected a table")
        did = d.get("id")
        if not isinstance(did, str) or not did or len(did) > 64:
            raise MissionError(f"{source}: drones[{n}]: field 'id': expected a string of "
                               f"1..64 characters, got {did!r}")
        if did in seen:
            raise MissionError(f"{_where(source, did)}: duplicate drone id")
        seen.add(did)
        unknown = sorted(set(d) - _DRONE_KEYS)
        if unknown:
            raise MissionError(f"{_where(source, did)}: unknown key(s) {', '.join(unknown)} "
                               f"(known: {', '.join(sorted(_DRONE_KEYS))})")
        segs_raw = d.get("segments")
        if not isinstance(segs_raw, list) or not segs_raw:
            raise MissionError(f"{_where(source, did, None, 'segments')}: "
                               "expected at least one [[drones.segments]] entry")
        segs = [_parse_segment(s, source, did, k) for k, s in enumerate(segs_raw)]
        for k in range(1, len(segs)):
            a, b = segs[k - 1], segs[k]
            jump = math.dist((a.x[-1], a.y[-1], a.z[-1]), (b.x[0], b.y[0], b.z[0]))
            if jump > tol:
                raise MissionError(
                    f"{_where(source, did, k)}: position jumps {jump:.4g} m from the end of "
                    f"segment {k - 1} (C0 tolerance {tol:g} m)")
        plans.append(DronePlan(did, Trajectory(segs)))
    return Mission(frame=str(frame), drones=tuple(plans), name=str(data.get("name", "")),
                   description=str(data.get("description", "")))


def load_mission(path: str | Path) -> Mission:
    """Load and validate a mission file (``.toml``, or ``.json`` with the same structure)."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise MissionError(f"{p}: cannot read mission file: {exc.strerror or exc}") from exc
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MissionError(f"{p}: not valid {p.suffix.lstrip('.') or 'toml'}: {exc}") from exc
    return mission_from_dict(data, str(p))


def _fmt(v: float) -> str:
    return repr(float(v))


def _fmt_list(vs: Sequence[float]) -> str:
    return "[" + ", ".join(_fmt(v) for v in vs) + "]"


def mission_to_toml(mission: Mission) -> str:
    """Serialise a mission as ``swarmd-mission/1`` TOML (floats written with repr: exact)."""
    lines = [f'format = "{FORMAT}"', f'frame = "{mission.frame}"']
    if mission.name:
        lines.append(f"name = {json.dumps(mission.name)}")
    if mission.description:
        lines.append(f"description = {json.dumps(mission.description)}")
    for d in mission.drones:
        lines += ["", "[[drones]]", f"id = {json.dumps(d.id)}"]
        for s in d.segments:
            lines += ["[[drones.segments]]", f"duration = {_fmt(s.duration)}",
                      f"x = {_fmt_list(s.x)}", f"y = {_fmt_list(s.y)}", f"z = {_fmt_list(s.z)}",
                      f"yaw = {_fmt_list(s.yaw)}", f"timing = {_fmt_list(s.timing)}"]
    return "\n".join(lines) + "\n"


def mission_to_dict(mission: Mission) -> dict[str, Any]:
    """The mission as a plain document (the JSON form of the file)."""
    return {
        "format": FORMAT, "frame": mission.frame,
        **({"name": mission.name} if mission.name else {}),
        "drones": [{"id": d.id, "segments": [
            {"duration": s.duration, "x": list(s.x), "y": list(s.y), "z": list(s.z),
             "yaw": list(s.yaw), "timing": list(s.timing)} for s in d.segments]}
            for d in mission.drones],
    }
