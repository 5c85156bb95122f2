"""The in-process simulator's SITL vehicle: the built-in SITL's closed loop driven by the agents'
velocity setpoints (sitl.plant), and a scenario flown on it."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.guidance.params import ConfigError
from agent.scenario import SimOptions, load_scenario, on_sitl_vehicle
from agent.vehicle import VehicleLimits
from gcs.sim import simulate
from sitl.dynamics import Gains
from sitl.plant import SetpointFleet
from tests.support.scenarios import S1_N3


def test_setpoint_fleet_follows_its_setpoints_after_the_delay() -> None:
    start = np.array([[0.0, 0.0, 0.0, 0.0], [50.0, 0.0, 4.0, math.pi / 2]])
    fleet = SetpointFleet(start, VehicleLimits(), altitude_m=20.0, delay_s=0.2)
    fleet.command(np.array([[5.0, 0.0], [0.0, 4.0]]))
    fleet.advance(0.2)
    # Not yet in effect: the hovering vehicle has not moved, the other flies on as it was.
    assert fleet.horizontal[0, 2] == pytest.approx(0.0, abs=1e-9)
    assert fleet.horizontal[1, 1] == pytest.approx(0.8, abs=1e-6)
    fleet.advance(0.5)  # one speed time constant after it took effect
    tau = Gains().tau_speed_s
    assert fleet.horizontal[0, 2] == pytest.approx(5.0 * (1 - math.exp(-0.5 / tau)), abs=0.2)
    fleet.advance(3.0)
    np.testing.assert_allclose(fleet.velocities(), [[5.0, 0.0], [0.0, 4.0]], atol=0.05)
    np.testing.assert_allclose(fleet.state.alt, 20.0)


def test_setpoint_behind_brakes_before_turning() -> None:
    """A multicopter's velocity loop: a setpoint behind slows the vehicle, it does not speed up
    along the course it is leaving."""
    fleet = SetpointFleet(np.array([[0.0, 0.0, 5.0, 0.0]]), VehicleLimits(), 20.0)
    speeds = []
    for _ in range(10):
        fleet.command(np.array([[-5.0, 0.0]]))
        fleet.advance(0.2)
        speeds.append(fleet.horizontal[0, 2])
    assert max(speeds[:3]) < 5.0
    assert fleet.velocities()[0, 0] < -1.0  # and then it goes the new way


def test_sim_options_refuse_a_bad_vehicle_or_delay() -> None:
    with pytest.raises(ConfigError, match="actuation_delay_s"):
        SimOptions(vehicle="sitl", actuation_delay_s=-0.1)


@pytest.mark.slow
def test_lagging_vehicle_flies_s1_n3_safely_with_the_lag_in_the_mpc() -> None:
    """Seed 2 of s1_n3 on the SITL's vehicle with 0.2 s of actuation delay (a live run at 5x):
    the MPC that models the velocity lag keeps every vehicle out of the obstacles."""
    scenario = load_scenario(S1_N3)
    scenario = replace(
        scenario,
        params=replace(scenario.params, velocity_lag_s=Gains().tau_speed_s),
        sim=replace(scenario.sim, vehicle="sitl", actuation_delay_s=0.2),
    )
    summary = simulate(scenario, 2).summary
    assert summary["arrived"]
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    assert summary["min_obstacle_clearance_m"] > 0.0


@pytest.mark.slow
def test_predicting_over_the_actuation_delay_keeps_a_slow_link_out_of_the_obstacles() -> None:
    """Seed 1 of s1_n3 with 0.4 s from measurement to setpoint (two periods: a slow radio
    link): guidance on the measured state touches an obstacle; guidance that starts from the
    state predicted over the delay (actuation_delay_s) clears it by a margin."""
    scenario = load_scenario(S1_N3)
    late = simulate(on_sitl_vehicle(scenario, Gains().tau_speed_s, 0.4), 1).summary
    assert late["collisions_obstacle"] > 0
    compensated = on_sitl_vehicle(scenario, Gains().tau_speed_s, 0.4, compensate_delay=True)
    assert compensated.params.actuation_delay_s == 0.4
    summary = simulate(compensated, 1).summary
    assert summary["arrived"]
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    assert summary["min_obstacle_clearance_m"] > 0.5
