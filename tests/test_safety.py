"""The obstacle safety layer (agent.guidance.safety): the setpoint sent never closes on an
obstacle faster than the vehicle can stop, flown against the SITL's ArduCopter velocity loop
with a guidance that tries its worst; and every override is counted."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.decision import Guidance
from agent.guidance.params import GuidanceParams
from agent.guidance.safety import (
    SAFETY_BUFFER_M,
    StoppingModel,
    nearest_in_halfplanes,
    obstacle_bounds,
    safe_setpoint,
)
from agent.guidance.tick import Mission
from agent.mission import MissionSpec
from agent.peers import PeerView
from agent.scenario import load_scenario
from agent.vehicle import DEFAULT_RESPONSE, response_from_params, tuned_for
from sitl import dynamics
from sitl.params import ARDUPILOT, ParamStore
from tests.support.decisions import NO_PEERS, Own
from tests.support.scenarios import S1_N3
from tests.support.strategies import FloatArray, planar, property_settings

RADIUS = GuidanceParams().aircraft_radius_m
IDEAL = StoppingModel.from_params(GuidanceParams())
ARDUCOPTER_NAMES = ("WPNAV_ACCEL", "PSC_JERK_XY", "ANGLE_MAX", "WPNAV_SPEED")


@property_settings(300)
@given(
    planar(-60.0, 60.0),
    planar(-10.0, 10.0),
    planar(-10.0, 10.0),
    st.floats(5.0, 40.0),
    st.sampled_from([IDEAL, StoppingModel(2.5 / math.sqrt(2.0), 0.7, 0.2, 0.2)]),
)
def test_the_setpoint_never_closes_faster_than_the_vehicle_can_stop(
    position: FloatArray,
    velocity: FloatArray,
    wanted: FloatArray,
    radius: float,
    model: StoppingModel,
) -> None:
    obstacle = np.array([[0.0, 0.0, radius]])
    if np.linalg.norm(position) < radius + RADIUS + 1.0:
        position = position + (radius + RADIUS + 1.0) * np.array([1.0, 0.0])
    out = safe_setpoint(position, velocity, wanted, obstacle, RADIUS, model)
    normal = -position / np.linalg.norm(position)
    clearance = np.linalg.norm(position) - radius - RADIUS - SAFETY_BUFFER_M
    closing_now = np.array([normal @ velocity])
    left = float(model.clearance_after_answer(np.array([clearance]), closing_now)[0])
    closing = float(normal @ out.velocity)
    # Flown for its answer time and then braked, the setpoint stops short of the obstacle.
    if left >= 0.0:
        t = model.response_s
        assert closing * t + max(closing, 0.0) ** 2 / (2.0 * model.brake_mps2) <= left + 1e-6
    else:
        assert closing <= 1e-9  # already too close: it backs off
    if not out.overridden:
        np.testing.assert_array_equal(out.velocity, wanted)


@property_settings(200)
@given(
    st.lists(st.tuples(planar(-80.0, 80.0), st.floats(5.0, 30.0)), min_size=1, max_size=4),
    planar(-10.0, 10.0),
    planar(-10.0, 10.0),
)
def test_every_obstacles_bound_holds_at_once(
    rows: list[tuple[FloatArray, float]], velocity: FloatArray, wanted: FloatArray
) -> None:
    obstacles = np.array([(*c, r) for c, r in rows])
    position = np.array([150.0, 0.0])  # outside every obstacle drawn
    out = safe_setpoint(position, velocity, wanted, obstacles, RADIUS, IDEAL)
    normals, bounds = obstacle_bounds(position, velocity, obstacles, RADIUS, IDEAL)
    if float(np.max(normals @ np.zeros(2) - bounds)) <= 0.0:  # stopping is allowed
        assert np.all(normals @ out.velocity <= bounds + 1e-6)


def test_the_projection_is_the_nearest_admissible_point() -> None:
    normals = np.array([[1.0, 0.0], [0.0, 1.0]])
    bounds = np.array([1.0, 2.0])
    for point, nearest in (([3.0, 0.0], [1, 0]), ([3.0, 5.0], [1, 2]), ([0.5, 1.0], [0.5, 1])):
        np.testing.assert_allclose(nearest_in_halfplanes(np.array(point), normals, bounds), nearest)


def fly_at_an_obstacle(overrides: dict[str, float], delay_s: float, aim_deg: float) -> float:
    """Minimum clearance of the aircraft's disc while a guidance that always demands 10 m/s at
    an obstacle (aim_deg off its centre, jittered) flies the SITL's ArduCopter velocity loop
    through the safety layer, with `delay_s` from state to setpoint acting."""
    rng = np.random.default_rng(7)
    store = ParamStore(1, overrides, ARDUPILOT)
    response = response_from_params(False, {name: store[name] for name in ARDUCOPTER_NAMES})
    assert response is not None
    params = tuned_for(dataclasses.replace(GuidanceParams(), actuation_delay_s=delay_s), response)
    model = StoppingModel.from_params(params)
    plant = dynamics.FleetModel([store.limits()], [store.gains()])
    state = dynamics.FleetState.zeros(1)
    state.alt[:] = 20.0
    state.horizontal[0, 2] = 5.0  # 5 m/s east, straight at the obstacle
    state.target_vel[0] = (5.0, 0.0)
    commands = dynamics.FleetCommands.hold(1)
    commands.motors_on[:] = True
    commands.alt_target[:] = 20.0
    obstacles = np.array([[60.0, 0.0, 20.0]])
    physics_dt, period = 0.01, params.sample_period_s
    per_tick, delay_steps = round(period / physics_dt), round(delay_s / physics_dt)
    pipe: collections.deque[tuple[int, FloatArray]] = collections.deque()
    acting = np.array([5.0, 0.0])
    lowest = math.inf
    for k in range(round(40.0 / physics_dt)):
        if k % per_tick == 0:
            shot = dynamics.snapshot(state, 0)
            position = state.horizontal[0, :2].copy()
            aim = math.radians(aim_deg + rng.normal(0.0, 20.0))
            bearing = math.atan2(-position[1], 60.0 - position[0]) + aim
            wanted = 10.0 * np.array([math.cos(bearing), math.sin(bearing)])
            velocity = np.array([shot.vel_east, shot.vel_north])
            out = safe_setpoint(position, velocity, wanted, obstacles, RADIUS, model)
            pipe.append((k + delay_steps, out.velocity))
        while pipe and pipe[0][0] <= k:
            acting = pipe.popleft()[1]
        commands.vel_east[:], commands.vel_north[:] = acting
        state = dynamics.step(state, commands, plant, physics_dt)
        gap = float(np.linalg.norm(state.horizontal[0, :2] - obstacles[0, :2])) - 20.0 - RADIUS
        lowest = min(lowest, gap)
    return lowest


@pytest.mark.parametrize(
    "overrides",
    [{}, {"WPNAV_ACCEL": 500.0, "PSC_JERK_XY": 20.0}, {"WPNAV_ACCEL": 100.0}],
    ids=["stock", "brisk", "sluggish"],
)
@pytest.mark.parametrize("delay_s", [0.0, 0.2])
@pytest.mark.parametrize("aim_deg", [0.0, 30.0])
def test_a_guidance_aiming_at_an_obstacle_never_touches_it(
    overrides: dict[str, float], delay_s: float, aim_deg: float
) -> None:
    assert fly_at_an_obstacle(overrides, delay_s, aim_deg) > 0.0


def test_an_override_is_counted_and_reported() -> None:
    spec = MissionSpec.from_scenario(load_scenario(S1_N3))
    wall = Mission(np.array([500.0, 900.0]), np.array([[500.0, 120.0, 10.0]]))
    guidance = Guidance(1, dataclasses.replace(spec, mission=wall))
    # Flying at 8 m/s straight at an obstacle 2 m beyond the aircraft's disc.
    decision = guidance.step(Own(500.0, 103.0, 0.0, 8.0), NO_PEERS)
    assert decision.safety_override and guidance.safety_overrides == 1
    assert decision.v_north < 8.0
    clear = guidance.step(Own(500.0, 300.0, 0.0, 5.0), NO_PEERS)
    assert not clear.safety_override and guidance.safety_overrides == 1


def test_a_stopped_peer_is_braked_short_of_like_an_obstacle() -> None:
    """A peer out of the mission (rebooted, overridden, silent) is a body the safety layer
    bounds, not only the MPC's soft constraint; a peer flying the mission is the MPC's."""
    spec = MissionSpec.from_scenario(load_scenario(S1_N3))
    open_sky = Mission(np.array([500.0, 900.0]), np.zeros((0, 3)))
    spec = dataclasses.replace(spec, mission=open_sky)
    # 8 m/s straight at a peer held 12.5 m ahead: 1.5 m beyond both discs and the buffer.
    own, at = Own(500.0, 103.0, 0.0, 8.0), np.array([[500.0, 115.5]])
    stopped = dataclasses.replace(
        NO_PEERS, lost=np.array([[500.0, 115.5, 0.0]]), lost_ids=np.array([2], dtype=np.int64)
    )
    decision = Guidance(1, spec).step(own, stopped)
    assert decision.safety_override
    _, bound = obstacle_bounds(
        np.array([own.x, own.y]), np.array([own.vx, own.vy]), np.array([[*at[0], RADIUS]]),
        RADIUS, StoppingModel.from_params(spec.params),
    )  # fmt: skip
    assert decision.v_north <= float(bound[0]) + 1e-6 < 8.0
    # A peer at the same place flying the mission along with it, as fast: nothing closes.
    along = PeerView(
        np.array([2], dtype=np.int64), at, np.array([8.0]), np.array([math.pi / 2]),
        np.zeros(1, dtype=bool),
    )  # fmt: skip
    assert not Guidance(1, spec).step(own, along).safety_override


def test_two_vehicles_closing_on_each_other_share_the_braking() -> None:
    """A peer flying the mission shares the braking: their closing speed is held to one from
    which both stop short, each taking half the change; the MPC's soft aircraft constraint
    alone let two lagging vehicles turning into each other meet (issue 11, 3.5 m apart)."""
    spec = MissionSpec.from_scenario(load_scenario(S1_N3))
    open_sky = Mission(np.array([500.0, 900.0]), np.zeros((0, 3)))
    # Vehicles that answer late (stock ArduCopter), 25 m apart, head-on at the cruise speed.
    params = tuned_for(spec.params, DEFAULT_RESPONSE)
    spec = dataclasses.replace(spec, mission=open_sky, params=params)
    model = StoppingModel.from_params(params)
    own, at = Own(500.0, 100.0, 0.0, 5.0), np.array([[500.0, 125.0]])
    head_on = PeerView(
        np.array([2], dtype=np.int64), at, np.array([5.0]), np.array([-math.pi / 2]),
        np.zeros(1, dtype=bool),
    )  # fmt: skip
    decision = Guidance(1, spec).step(own, head_on)
    assert decision.safety_override
    # The bound the layer drew; a still body at the peer's place would have allowed more.
    _, (bound,) = obstacle_bounds(
        np.array([own.x, own.y]), np.array([own.vx, own.vy]), np.array([[*at[0], RADIUS]]),
        RADIUS, model, np.array([[0.0, -5.0]]),
    )  # fmt: skip
    _, (still,) = obstacle_bounds(
        np.array([own.x, own.y]), np.array([own.vx, own.vy]), np.array([[*at[0], RADIUS]]),
        RADIUS, model,
    )  # fmt: skip
    assert decision.v_north <= bound + 1e-6 < still
