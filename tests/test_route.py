"""The way round the obstacle map (agent.guidance.route): the paper's straight pull where the way
is open, a detour through the opening where a wall blocks it, a refusal naming the obstacles where
no way exists, and `blocked` when the way closes in flight."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.decision import PROGRESS_WINDOW_S, Guidance
from agent.guidance.params import ConfigError
from agent.guidance.route import ObstacleMap, UnflyableMissionError, check_flyable
from agent.guidance.tick import Mission
from agent.mission import MissionSpec
from agent.scenario import load_scenario, shipped_scenarios, trap_dir
from tests.support.decisions import NO_PEERS, Own
from tests.support.strategies import FloatArray, points, property_settings

CLEARANCE = 7.0  # aircraft radius 5 m + margin 2 m, the defaults


def world_of(name: str) -> tuple[ObstacleMap, FloatArray]:
    scenario = load_scenario(trap_dir() / f"{name}.toml")
    world = ObstacleMap(scenario.obstacle_array, scenario.target_array, CLEARANCE)
    assert scenario.swarm.start is not None
    return world, np.array(scenario.swarm.start)


def clear_of_grown_discs(world: ObstacleMap, path: FloatArray) -> bool:
    for a, b in itertools.pairwise(path):
        for centre, radius in zip(world.centres, world.radii, strict=True):
            t = np.clip(np.dot(centre - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0.0, 1.0)
            if np.linalg.norm(a + t * (b - a) - centre) < radius - 1e-6:
                return False
    return True


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_the_shipped_scenarios_keep_the_papers_straight_pull(path: object) -> None:
    scenario = load_scenario(path)  # type: ignore[arg-type]
    world = ObstacleMap(scenario.obstacle_array, scenario.target_array, CLEARANCE)
    assert not world.grouped.any()
    assert scenario.swarm.start is not None
    start, target = np.array(scenario.swarm.start), scenario.target_array
    for share in np.linspace(0.0, 1.0, 21):
        step = world.step(start + share * (target - start))
        assert step.direct
        np.testing.assert_array_equal(step.waypoint, target)


def test_a_wall_is_passed_through_its_opening() -> None:
    world, start = world_of("wall_gap")
    step = world.step(start)
    assert not step.direct and not step.blocked
    path = world.path(start)
    assert clear_of_grown_discs(world, path)
    at_wall = path[np.argmin(np.abs(path[:, 1] - 500.0))]
    assert 805.0 < at_wall[0] < 915.0  # the opening, not the wall's far ends
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    assert length == pytest.approx(step.remaining_m)
    straight = float(np.linalg.norm(world.target - start))
    assert straight < length < straight + 400.0


def test_the_u_trap_is_left_by_its_mouth() -> None:
    world, start = world_of("u_trap")
    inside = np.array([500.0, 500.0])  # deep in the cup, where the field would hold the swarm
    path = world.path(inside)
    assert clear_of_grown_discs(world, path)
    assert path[1][1] < 560.0  # first back out of the cup, not through its closed end
    assert path[-1] == pytest.approx(world.target)
    assert not world.step(start).direct


def test_the_single_file_opening_is_taken() -> None:
    world, _ = world_of("single_file")
    off_line = np.array([430.0, 300.0])  # a vehicle whose straight line hits the wall
    path = world.path(off_line)
    assert clear_of_grown_discs(world, path)
    at_wall = path[np.argmin(np.abs(path[:, 1] - 500.0))]
    assert abs(at_wall[0] - 500.0) < 12.0


def test_a_mission_with_no_way_is_refused_naming_the_obstacles() -> None:
    with pytest.raises(ConfigError) as caught:
        load_scenario(trap_dir() / "no_way.toml")
    message = str(caught.value)
    assert "no way from start" in message
    assert "obstacles[0-23]" in message
    assert "10.0 m apart" in message


def test_a_target_walled_in_is_refused() -> None:
    ring = [(100.0 * math.cos(a), 100.0 * math.sin(a), 20.0) for a in np.linspace(0, 6.2, 20)]
    with pytest.raises(UnflyableMissionError, match="obstacles"):
        check_flyable(np.array(ring), np.zeros(2), np.array([[500.0, 0.0]]), CLEARANCE)
    check_flyable(np.array(ring[:-3]), np.zeros(2), np.array([[500.0, 0.0]]), CLEARANCE)


def test_a_target_inside_an_obstacles_margin_is_still_reached() -> None:
    wall = np.array([[x, 0.0, 10.0] for x in np.arange(-100.0, 101.0, 20.0)])
    target = np.array([0.0, 14.0])  # within the 7 m margin of the circle at x = 0
    world = ObstacleMap(wall, target, CLEARANCE)
    assert not world.step(np.array([0.0, -200.0])).blocked


def guidance_for(mission: Mission) -> Guidance:
    spec = MissionSpec.from_scenario(load_scenario(trap_dir() / "wall_gap.toml"))
    return Guidance(1, dataclasses.replace(spec, mission=mission))


def test_a_way_closing_in_flight_blocks_and_holds() -> None:
    scenario = load_scenario(trap_dir() / "closing_gap.toml")
    guidance = guidance_for(Mission(scenario.target_array, scenario.obstacles_at(0.0)))
    own = Own(500.0, 300.0, 0.0, 5.0)
    first = guidance.step(own, NO_PEERS)
    assert not first.blocked and first.route is not None and not first.route.blocked
    (change,) = scenario.obstacle_changes_s
    guidance.set_mission(Mission(scenario.target_array, scenario.obstacles_at(change)))
    held = guidance.step(own, NO_PEERS)
    assert held.blocked and guidance.blocked
    assert held.route is not None and held.route.blocked
    assert math.hypot(held.v_east, held.v_north) < 1e-9
    assert guidance.step(own, NO_PEERS).blocked  # sticky until the mission changes again


@property_settings(150)
@given(
    st.lists(st.tuples(st.floats(-150, 150), st.floats(-150, 150), st.floats(5, 40)), max_size=8),
    points(200.0),
)
def test_the_waypoint_is_always_in_sight(
    rows: list[tuple[float, float, float]], position: FloatArray
) -> None:
    """Whatever the map, the waypoint is reached by a straight line that crosses no grown disc
    (a group's, when the step is the paper's direct one) other than those the vehicle is in."""
    obstacles = np.array(rows, dtype=np.float64).reshape(-1, 3)
    target = np.array([260.0, 260.0])
    world = ObstacleMap(obstacles, target, CLEARANCE)
    step = world.step(position)
    if step.blocked:
        return
    inside = np.linalg.norm(world.centres - position[None, :], axis=1) < world.radii
    near_target = np.linalg.norm(world.centres - target[None, :], axis=1) < world.radii
    checked = ~inside & ~near_target & (world.grouped if step.direct else True)
    sub = ObstacleMap(
        np.column_stack((world.centres[checked], world.radii[checked] - CLEARANCE)), target,
        CLEARANCE,
    )  # fmt: skip
    assert clear_of_grown_discs(sub, np.vstack((position, step.waypoint)))
    assert step.remaining_m >= float(np.linalg.norm(target - position)) - 1e-6


def test_a_vehicle_that_makes_no_way_for_a_minute_is_blocked() -> None:
    """A peer parked in the only gap, a trap the map cannot see: the watchdog on progress."""
    scenario = load_scenario(trap_dir() / "wall_gap.toml")
    guidance = guidance_for(Mission(scenario.target_array, scenario.obstacle_array))
    window = round(PROGRESS_WINDOW_S / scenario.params.sample_period_s)
    stuck = Own(500.0, 300.0, 0.0, 0.0)
    decisions = [guidance.step(stuck, NO_PEERS) for _ in range(window + 1)]
    assert not any(d.blocked for d in decisions[: window - 1])
    assert decisions[-1].blocked
    moving = guidance_for(Mission(scenario.target_array, scenario.obstacle_array))
    for k in range(window + 20):  # 5 m/s along its way: never blocked
        assert not moving.step(Own(500.0, 100.0 + k, 0.0, 5.0), NO_PEERS).blocked
