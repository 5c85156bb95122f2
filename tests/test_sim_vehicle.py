"""The in-process simulator's SITL vehicle: the built-in SITL's closed loop driven by the agents'
velocity setpoints (sitl.plant), and a scenario flown on it."""

from __future__ import annotations

import math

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
    fleet.advance(1.0)  # an acceleration-limited ramp: no faster than WPNAV_ACCEL allows
    accel = Gains().accel_max_mps2
    assert 0.3 * accel < fleet.horizontal[0, 2] < 1.0 * accel
    fleet.advance(8.0)  # the step is within 1 % by then
    np.testing.assert_allclose(fleet.velocities(), [[5.0, 0.0], [0.0, 4.0]], atol=0.05)
    np.testing.assert_allclose(fleet.state.alt, 20.0)


def test_setpoint_behind_brakes_before_turning() -> None:
    """A multicopter's velocity loop: a setpoint behind slows the vehicle, it does not speed up
    along the course it is leaving. The loop is Cartesian, so it decelerates through zero along
    the line (no turn around), at about WPNAV_ACCEL, and ends up going the new way."""
    fleet = SetpointFleet(np.array([[0.0, 0.0, 5.0, 0.0]]), VehicleLimits(), 20.0)
    gains = Gains()
    accel = gains.accel_max_mps2
    velocities = [fleet.velocities()[0]]
    for _ in range(60):  # 12 s: the 10 m/s change takes 10 / accel = 4 s, then it settles
        fleet.command(np.array([[-5.0, 0.0]]))
        fleet.advance(0.2)
        velocities.append(fleet.velocities()[0])
    east, north = np.array(velocities).T
    np.testing.assert_allclose(north, 0.0, atol=1e-9)  # along the line throughout
    arrived = int(np.argmax(east <= -5.0))
    assert (np.diff(east[: arrived + 1]) < 0.0).all()  # never up along the old course
    assert (np.abs(np.diff(east)) <= gains.lean_accel_mps2 * 0.2 + 1e-9).all()
    # Through zero no sooner than WPNAV_ACCEL allows, and not much later (the jerk-limited
    # start and the airframe's lag add about 0.5 s).
    stopped = 0.2 * int(np.argmax(east < 0.0))
    assert 5.0 / accel <= stopped <= 5.0 / accel + 0.8
    assert abs(fleet.horizontal[0, 3]) == pytest.approx(math.pi)  # then it goes the new way
    # past it by a little as the position loop catches up the lag, then settled
    assert east.min() >= -5.0 * 1.06 and east[-1] == pytest.approx(-5.0, abs=0.02)


def test_sim_options_refuse_a_bad_vehicle_or_delay() -> None:
    with pytest.raises(ConfigError, match="actuation_delay_s"):
        SimOptions(vehicle="sitl", actuation_delay_s=-0.1)


@pytest.mark.slow
def test_lagging_vehicle_flies_s1_n3_safely_with_the_lag_in_the_mpc() -> None:
    """Seed 2 of s1_n3 on the SITL's ArduCopter with 0.2 s of actuation delay (a live run at
    5x), the guidance knowing it: the MPC flying the vehicle's own velocity loop keeps every
    vehicle out of the obstacles and the swarm arrives."""
    scenario = load_scenario(S1_N3)
    scenario = on_sitl_vehicle(scenario, 0.2, compensate_delay=True)
    summary = simulate(scenario, 2).summary
    assert summary["arrived"]
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    assert summary["min_obstacle_clearance_m"] > 0.0


@pytest.mark.slow
def test_predicting_over_the_actuation_delay_keeps_a_slow_link_further_from_the_obstacles() -> None:
    """Seed 1 of s1_n3 with 0.4 s from measurement to setpoint (two periods: a slow radio
    link): guidance that starts from the state predicted over the delay (actuation_delay_s)
    keeps more clearance and needs the slack less than guidance on the measured state."""
    scenario = load_scenario(S1_N3)
    late = simulate(on_sitl_vehicle(scenario, 0.4), 1).summary
    compensated = on_sitl_vehicle(scenario, 0.4, compensate_delay=True)
    assert compensated.params.actuation_delay_s == 0.4
    summary = simulate(compensated, 1).summary
    assert summary["arrived"]
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    assert summary["min_obstacle_clearance_m"] > late["min_obstacle_clearance_m"] + 0.2
    assert summary["qp_slack_ticks"] < late["qp_slack_ticks"]
