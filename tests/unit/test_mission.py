"""Loading, validating and writing mission files (swarmd/core/mission.py)."""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from swarmd.core.mission import (
    C0_TOLERANCE_M,
    FORMAT,
    load_mission,
    mission_from_dict,
    mission_to_dict,
    mission_to_toml,
)
from swarmd.errors import MissionError

Doc = dict[str, Any]


def _segment(start: tuple[float, float, float], end: tuple[float, float, float],
             duration: float, yaw0: float, yaw1: float) -> dict[str, Any]:
    """A segment from ``start`` to ``end`` with irrational-looking interior control points."""
    axes = []
    for s, e in zip(start, end, strict=True):
        axes.append([s] + [s + (e - s) * f + math.sin(f + s) / 7 for f in (0.2, 0.4, 0.6, 0.8)]
                    + [e])
    return {"duration": duration, "x": axes[0], "y": axes[1], "z": axes[2],
            "yaw": [yaw0, yaw0 + 0.1, yaw1 - 0.1, yaw1],
            "timing": [0.0, 1 / 3 + 0.01, 2 / 3 - 0.02, 1.0]}


def valid_doc() -> Doc:
    """Two drones with two C0-continuous segments each."""
    def drone(did: str, x0: float) -> dict[str, Any]:
        a, b, c = (x0, 0.0, 1.0), (x0 + 1.0, 0.5, 1.2), (x0 + 0.3, -math.pi / 5, 1.1)
        return {"id": did, "segments": [_segment(a, b, 2.5, 0.0, math.pi / 3),
                                        _segment(b, c, math.e, math.pi / 3, -0.2)]}
    return {"format": FORMAT, "frame": "ENU", "name": "test", "description": "two drones",
            "drones": [drone("d1", 0.0), drone("d2", 3.0)]}


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float | int):
        return repr(v)  # repr(nan) = 'nan', repr(inf) = 'inf': both valid TOML
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def to_toml(doc: Doc) -> str:
    """A small independent TOML writer for mission-shaped documents (extra keys included)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if k != "drones"]
    for d in doc.get("drones", []):
        lines.append("[[drones]]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in d.items() if k != "segments"]
        for s in d.get("segments", []):
            lines.append("[[drones.segments]]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in s.items()]
    return "\n".join(lines) + "\n"


def _write(tmp_path: Path, doc: Doc, suffix: str) -> Path:
    p = tmp_path / f"mission{suffix}"
    p.write_text(to_toml(doc) if suffix == ".toml" else json.dumps(doc), encoding="utf-8")
    return p


def _expected_poses(doc: Doc, did: str) -> list[tuple[float, ...]]:
    """Each segment's first control point of drone ``did`` (what t = t_k must give)."""
    d = next(d for d in doc["drones"] if d["id"] == did)
    return [(s["x"][0], s["y"][0], s["z"][0], s["yaw"][0]) for s in d["segments"]]


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_loads_a_valid_mission(tmp_path: Path, suffix: str) -> None:
    """A valid TOML or JSON file loads with its frame, name, drones and segment start poses."""
    doc = valid_doc()
    m = load_mission(_write(tmp_path, doc, suffix))
    assert m.frame == "ENU" and m.name == "test" and m.description == "two drones"
    assert m.ids == ("d1", "d2")
    for plan in m.drones:
        segs = next(d for d in doc["drones"] if d["id"] == plan.id)["segments"]
        assert plan.trajectory.duration == sum(s["duration"] for s in segs)
        t = 0.0
        for seg, pose in zip(segs, _expected_poses(doc, plan.id), strict=True):
            s = plan.trajectory.sample(t)
            assert (s.x, s.y, s.z, s.yaw) == pytest.approx(pose, abs=1e-12)
            t += seg["duration"]


def test_ned_frame_and_tolerance_are_read() -> None:
    """frame NED is kept, and a c0_tolerance key allows a larger jump between segments."""
    doc = valid_doc()
    doc["frame"] = "NED"
    doc["drones"][0]["segments"][1]["x"][0] += 0.05
    with pytest.raises(MissionError):
        mission_from_dict(copy.deepcopy(doc))
    doc["c0_tolerance"] = 0.1
    assert mission_from_dict(doc).frame == "NED"


Mutation = Callable[[Doc], None]


def _set(path: tuple[Any, ...], value: Any) -> Mutation:
    def mutate(doc: Doc) -> None:
        node: Any = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


def _seg(k: int, field: str, value: Any, drone: int = 1) -> Mutation:
    return _set(("drones", drone, "segments", k, field), value)


def _seg_item(k: int, field: str, i: int, value: Any, drone: int = 1) -> Mutation:
    return _set(("drones", drone, "segments", k, field, i), value)


def _dup_id(doc: Doc) -> None:
    doc["drones"][1]["id"] = doc["drones"][0]["id"]


def _c0_jump(doc: Doc) -> None:
    seg = doc["drones"][1]["segments"][1]
    seg["y"][0] += 10 * C0_TOLERANCE_M


def _pop(k: int, field: str) -> Mutation:
    def mutate(doc: Doc) -> None:
        del doc["drones"][1]["segments"][k][field]
    return mutate


D2_S1 = ("drone 'd2'", "segment 1")

REFUSALS: list[tuple[str, Mutation, tuple[str, ...]]] = [
    ("x with 5 points", _seg(1, "x", [0.0] * 5), (*D2_S1, "field 'x'", "6")),
    ("y with 7 points", _seg(1, "y", [0.0] * 7), (*D2_S1, "field 'y'", "6")),
    ("z with 5 points", _seg(1, "z", [0.0] * 5), (*D2_S1, "field 'z'", "6")),
    ("yaw with 3 points", _seg(1, "yaw", [0.0] * 3), (*D2_S1, "field 'yaw'", "4")),
    ("timing with 5 points", _seg(1, "timing", [0, 0.25, 0.5, 0.75, 1]),
     (*D2_S1, "field 'timing'", "4")),
    ("nan in x", _seg_item(1, "x", 2, math.nan), (*D2_S1, "field 'x'", "finite")),
    ("inf in yaw", _seg_item(1, "yaw", 1, math.inf), (*D2_S1, "field 'yaw'", "finite")),
    ("-inf in timing", _seg_item(1, "timing", 1, -math.inf),
     (*D2_S1, "field 'timing'", "finite")),
    ("inf duration", _seg(1, "duration", math.inf), (*D2_S1, "field 'duration'", "finite")),
    ("nan duration", _seg(1, "duration", math.nan), (*D2_S1, "field 'duration'", "finite")),
    ("text in z", _seg_item(1, "z", 0, "one"), (*D2_S1, "field 'z'", "number")),
    ("timing starts at 0.1", _seg(1, "timing", [0.1, 0.4, 0.7, 1.0]),
     (*D2_S1, "field 'timing'", "start at 0")),
    ("timing ends at 0.9", _seg(1, "timing", [0.0, 0.4, 0.7, 0.9]),
     (*D2_S1, "field 'timing'", "end at 1")),
    ("timing decreases", _seg(1, "timing", [0.0, 0.6, 0.4, 1.0]),
     (*D2_S1, "field 'timing'", "decreasing")),
    ("zero duration", _seg(1, "duration", 0.0), (*D2_S1, "field 'duration'", "> 0")),
    ("negative duration", _seg(1, "duration", -1.5), (*D2_S1, "field 'duration'", "> 0")),
    ("missing field", _pop(1, "yaw"), (*D2_S1, "field 'yaw'", "missing")),
    ("duplicate drone id", _dup_id, ("drone 'd1'", "duplicate")),
    ("C0 jump", _c0_jump, (*D2_S1, "jumps")),
    ("unknown top-level key", _set(("colour",), "red"), ("unknown", "colour")),
    ("unknown drone key", _set(("drones", 1, "speed"), 2.0), ("drone 'd2'", "unknown", "speed")),
    ("unknown segment key", _seg(1, "jerk", [0.0]), (*D2_S1, "unknown", "jerk")),
    ("wrong format", _set(("format",), "swarmd-mission/0"), ("field 'format'",)),
    ("unknown frame", _set(("frame",), "NWU"), ("field 'frame'",)),
    ("no drones", _set(("drones",), []), ("field 'drones'",)),
]


@pytest.mark.parametrize("suffix", [".toml", ".json"])
@pytest.mark.parametrize(("mutate", "needles"), [(m, n) for _, m, n in REFUSALS],
                         ids=[name for name, _, _ in REFUSALS])
def test_refuses_invalid_missions_naming_the_place(
        tmp_path: Path, suffix: str, mutate: Mutation, needles: tuple[str, ...]) -> None:
    """Each invalid mission is refused with a MissionError naming file, drone, segment, field."""
    doc = valid_doc()
    mutate(doc)
    path = _write(tmp_path, doc, suffix)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    msg = str(info.value)
    assert str(path) in msg
    for needle in needles:
        assert needle in msg, (needle, msg)


def test_the_unmutated_document_is_valid(tmp_path: Path) -> None:
    """The base document of the refusal table loads, so each refusal is due to its mutation."""
    for suffix in (".toml", ".json"):
        assert load_mission(_write(tmp_path, valid_doc(), suffix)).ids == ("d1", "d2")


def test_refuses_unreadable_and_malformed_files(tmp_path: Path) -> None:
    """A missing file and a file that is not TOML are refused with MissionError naming it."""
    missing = tmp_path / "nope.toml"
    with pytest.raises(MissionError, match=r"nope\.toml"):
        load_mission(missing)
    bad = tmp_path / "bad.toml"
    bad.write_text("format = = 3\n", encoding="utf-8")
    with pytest.raises(MissionError, match=r"bad\.toml"):
        load_mission(bad)


def _grid(duration: float) -> list[float]:
    return [duration * (i / 397.0) - 0.5 for i in range(400)]


def test_toml_round_trip_evaluates_identically(tmp_path: Path) -> None:
    """mission_to_toml then load_mission gives bit-identical samples at every time."""
    original = mission_from_dict(valid_doc())
    path = tmp_path / "round.toml"
    path.write_text(mission_to_toml(original), encoding="utf-8")
    loaded = load_mission(path)
    assert (loaded.frame, loaded.name, loaded.description, loaded.ids) == (
        original.frame, original.name, original.description, original.ids)
    for a, b in zip(original.drones, loaded.drones, strict=True):
        assert a.segments == b.segments
        assert [a.trajectory.sample(t) for t in _grid(a.trajectory.duration + 1)] == [
            b.trajectory.sample(t) for t in _grid(a.trajectory.duration + 1)]


def test_json_round_trip_evaluates_identically(tmp_path: Path) -> None:
    """mission_to_dict written as JSON loads back to the same segments and samples."""
    original = mission_from_dict(valid_doc())
    path = tmp_path / "round.json"
    path.write_text(json.dumps(mission_to_dict(original)), encoding="utf-8")
    loaded = load_mission(path)
    for a, b in zip(original.drones, loaded.drones, strict=True):
        assert a.segments == b.segments
        assert [a.trajectory.posvel(t) for t in _grid(a.trajectory.duration + 1)] == [
            b.trajectory.posvel(t) for t in _grid(a.trajectory.duration + 1)]


def test_unknown_drone_lookup_names_the_known_ids() -> None:
    """Mission.drone of an absent id raises MissionError listing the ids present."""
    m = mission_from_dict(valid_doc())
    assert m.drone("d2").id == "d2"
    with pytest.raises(MissionError, match="d1, d2"):
        m.drone("d9")
