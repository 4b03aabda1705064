"""`swarmd sim`: the thesis's claims, shown on the shipped default gains."""

from __future__ import annotations

import csv
import io
import json
from functools import cache

import pytest

from swarmd.cli import main
from swarmd.core.generators import thesis_preset
from swarmd.sim.batch import SimConfig, SimResult, run, scenario_disturbance, topology_edges


@cache
def sim(scenario: str, consensus: bool = True, drones: int = 2, predict: bool = False
        ) -> SimResult:
    return run(SimConfig(thesis_preset(drones=drones), consensus=consensus,
                         disturbance=scenario_disturbance(scenario), predict=predict))


def gamma_at(res: SimResult, drone: int, t: float) -> float:
    k = min(range(len(res.times)), key=lambda i: abs(res.times[i] - t))
    return res.gammas[k][drone]


def max_drop(res: SimResult, drone: int, t0: float, t1: float) -> float:
    """The largest decrease of a drone's gamma within [t0, t1]."""
    peak = -1e9
    drop = 0.0
    for t, g in zip(res.times, res.gammas, strict=True):
        if t0 <= t <= t1:
            peak = max(peak, g[drone])
            drop = max(drop, peak - g[drone])
    return drop


@pytest.mark.parametrize(("drones", "predict", "tolerance"),
                         [(2, False, 0.03), (3, False, 0.05), (3, True, 0.005), (6, True, 0.005)])
def test_nominal_arrives_together_near_the_plan(drones: int, predict: bool,
                                                tolerance: float) -> None:
    """In nominal, all arrive within 0.1 s of each other and near the planned duration."""
    r = sim("nominal", drones=drones, predict=predict)
    assert r.arrival_spread_s is not None and r.arrival_spread_s <= 0.1
    for t in r.arrival_s.values():
        assert t is not None
        assert abs(t - r.planned_duration_s) <= tolerance * r.planned_duration_s


def test_raw_neighbour_values_slow_the_mission_and_prediction_removes_it() -> None:
    """Values up to a tick old slow a swarm more the more neighbours it has (ALGORITHM.md 3)."""
    def late(drones: int, predict: bool) -> float:
        r = sim("nominal", drones=drones, predict=predict)
        return max(t for t in r.arrival_s.values() if t is not None) - r.planned_duration_s

    assert late(6, False) > late(2, False) + 1.0
    assert abs(late(6, True)) < 0.2 and abs(late(2, True)) < 0.2


@pytest.mark.parametrize("drones", [2, 3])
def test_stop_makes_the_others_wait(drones: int) -> None:
    """While drone 1 is held 8 s the others advance less than 4 s, and all arrive together."""
    r = sim("stop", drones=drones)
    for j in range(1, drones):
        assert gamma_at(r, j, 19.0) - gamma_at(r, j, 11.0) < 4.0
    assert r.arrival_spread_s is not None and r.arrival_spread_s <= 0.1


@pytest.mark.parametrize("drones", [2, 3])
def test_reverse_makes_the_others_go_back(drones: int) -> None:
    """When drone 1 is driven back the others' gamma goes back >= 1 s; all arrive together."""
    r = sim("reverse", drones=drones)
    for j in range(1, drones):
        assert max_drop(r, j, 11.0, 26.0) >= 1.0
    assert max_drop(r, 0, 11.0, 26.0) >= 1.0
    assert r.arrival_spread_s is not None and r.arrival_spread_s <= 0.1


@pytest.mark.parametrize("scenario", ["stop", "reverse"])
def test_open_loop_baseline_arrives_seconds_apart(scenario: str) -> None:
    """Without consensus (trajectory mode) the same disturbance makes arrivals seconds apart."""
    closed = sim(scenario)
    opened = sim(scenario, consensus=False)
    assert opened.arrival_spread_s is not None and opened.arrival_spread_s > 5.0
    assert closed.arrival_spread_s is not None
    assert opened.arrival_spread_s > 50 * max(closed.arrival_spread_s, 0.01)
    # the undisturbed drone does not wait for the disturbed one
    assert gamma_at(opened, 1, 19.0) - gamma_at(opened, 1, 11.0) > 7.5


def test_simulation_is_deterministic() -> None:
    """Two runs of the same configuration give identical histories."""
    cfg = SimConfig(thesis_preset(), disturbance=scenario_disturbance("stop"))
    a, b = run(cfg), run(cfg)
    assert a.gammas == b.gammas and a.arrival_s == b.arrival_s


def test_ring_and_edge_topologies() -> None:
    """Ring and explicit edge lists give the documented neighbour sets; bad edges are refused."""
    assert topology_edges("ring", 4) == [[1, 3], [0, 2], [1, 3], [0, 2]]
    assert topology_edges("complete", 3) == [[1, 2], [0, 2], [0, 1]]
    assert topology_edges([(0, 1)], 3) == [[1], [0], []]
    with pytest.raises(Exception, match="bad edge"):
        topology_edges([(0, 5)], 3)


def test_disconnected_drone_is_not_coordinated() -> None:
    """A drone with no edges behaves open-loop: the held drone's delay is not shared with it."""
    mission = thesis_preset(drones=3)
    r = run(SimConfig(mission, topology=[(0, 1)], disturbance=scenario_disturbance("stop")))
    assert r.arrival_s["drone3"] is not None and r.arrival_s["drone1"] is not None
    assert r.arrival_s["drone1"] - r.arrival_s["drone3"] > 5.0
    assert abs(r.arrival_s["drone1"] - r.arrival_s["drone2"]) <= 0.1  # type: ignore[operator]


def test_trace_has_one_row_per_agent_per_step() -> None:
    """--trace writes the documented columns, one row per agent step."""
    buf = io.StringIO()
    r = run(SimConfig(thesis_preset()), trace=buf)
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert list(rows[0]) == ["t", "drone", "gamma", "gamma_dot", "x", "y", "z",
                             "x_ref", "y_ref", "z_ref"]
    assert len(rows) == r.steps
    assert {row["drone"] for row in rows} == {"drone1", "drone2"}


def test_cli_prints_the_json_summary(capsys: pytest.CaptureFixture[str]) -> None:
    """`swarmd sim --json` prints arrival times, spread and coordination errors."""
    assert main(["sim", "--scenario", "stop", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"arrival_s", "arrival_spread_s", "max_coordination_error_s",
                        "final_coordination_error_s"}
    assert out["arrival_spread_s"] == pytest.approx(sim("stop").arrival_spread_s)
    assert out["max_coordination_error_s"] > 0.5


def test_cli_rejects_unknown_topology(capsys: pytest.CaptureFixture[str]) -> None:
    """A malformed --topology is refused by the parser with a message."""
    with pytest.raises(SystemExit):
        main(["sim", "--topology", "star"])
    assert "topology" in capsys.readouterr().err


def test_single_vehicle_fast_path_matches_the_vectorised_model() -> None:
    """The plain-float path for one vehicle gives the same trajectory as the numpy path."""
    import numpy as np

    from swarmd.sim.vehicle import VehicleModel

    one = VehicleModel(np.array([[0.0, 0.0, 1.0]]))
    two = VehicleModel(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]))
    for m in (one, two):
        m.set_setpoint(0, 2.0, -1.0, 1.5, 1.0, 0.3, 0.0, 0.1)
    for _ in range(300):
        one.substep(0.01)
        two.substep(0.01)
    assert np.allclose(one.p[0], two.p[0]) and np.allclose(one.v[0], two.v[0])
    assert np.allclose(one.yaw[0], two.yaw[0])
    assert not np.allclose(one.p[0], [0.0, 0.0, 1.0])
