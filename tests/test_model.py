"""The closed-loop vehicle model of eq. 1 (sitl/model.py): exactness against closed forms, input
saturation, NaN handling, and the dt = 0 no-op."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.vehicle import HEADING, SPEED, STATE_WIDTH, VehicleLimits, X, Y
from sitl.model import saturate_inputs, step_fleet, turn_rate_limit, velocity_of
from tests.support.strategies import FloatArray, property_settings

PROPERTY = property_settings(max_examples=100)
LIMITS = VehicleLimits()


def fleet(*rows: tuple[float, float, float, float]) -> FloatArray:
    return np.array(rows, dtype=np.float64).reshape(-1, STATE_WIDTH)


@PROPERTY
@given(
    x=st.floats(-500, 500),
    y=st.floats(-500, 500),
    speed=st.floats(0.0, 10.0),
    heading=st.floats(-math.pi, math.pi, exclude_max=True),
    dt=st.floats(0.001, 5.0),
    substep=st.sampled_from([0.005, 0.02, 0.1, 1.0]),
)
def test_straight_line_is_exact(
    x: float, y: float, speed: float, heading: float, dt: float, substep: float
) -> None:
    out = step_fleet(fleet((x, y, speed, heading)), np.zeros(1), np.zeros(1), LIMITS, dt, substep)
    np.testing.assert_allclose(
        out[0],
        [x + speed * dt * math.cos(heading), y + speed * dt * math.sin(heading), speed, heading],
        atol=1e-9,
    )


@PROPERTY
@given(
    speed=st.floats(1.0, 10.0),
    heading=st.floats(-math.pi, math.pi),
    rate_fraction=st.floats(-1.0, 1.0).filter(lambda f: abs(f) > 1e-3),
    dt=st.floats(0.01, 10.0),
    substep=st.sampled_from([0.02, 0.1, 0.5]),
)
def test_constant_turn_is_exact(
    speed: float, heading: float, rate_fraction: float, dt: float, substep: float
) -> None:
    rate = rate_fraction * float(turn_rate_limit(np.array([speed]), LIMITS)[0])
    out = step_fleet(
        fleet((10.0, -20.0, speed, heading)), np.zeros(1), np.array([rate]), LIMITS, dt, substep
    )
    radius = speed / rate
    final = heading + rate * dt
    expected_x = 10.0 + radius * (math.sin(final) - math.sin(heading))
    expected_y = -20.0 - radius * (math.cos(final) - math.cos(heading))
    np.testing.assert_allclose(out[0, :3], [expected_x, expected_y, speed], atol=1e-7)
    assert abs(math.remainder(out[0, HEADING] - final, 2 * math.pi)) < 1e-9
    assert -math.pi <= out[0, HEADING] < math.pi


def test_constant_acceleration_straight_is_exact() -> None:
    out = step_fleet(fleet((0.0, 0.0, 2.0, 0.0)), np.array([1.5]), np.zeros(1), LIMITS, 3.0)
    # V = 2 + 1.5 t stays below V_max = 10 over 3 s; x = 2 t + 0.75 t^2.
    np.testing.assert_allclose(out[0], [2 * 3 + 0.75 * 9, 0.0, 6.5, 0.0], atol=1e-9)


def test_limits_saturate() -> None:
    states = fleet((0, 0, 5.0, 0.0), (0, 0, 5.0, 0.0), (0, 0, 9.0, 0.0), (0, 0, 1.0, 0.0))
    dt = 0.1
    out = step_fleet(
        states,
        np.array([100.0, -100.0, 100.0, 0.0]),
        np.array([0.0, 0.0, 0.0, 50.0]),
        LIMITS,
        dt,
    )
    assert out[0, SPEED] == pytest.approx(5.0 + LIMITS.accel_max_mps2 * dt)
    assert out[1, SPEED] == pytest.approx(5.0 + LIMITS.accel_min_mps2 * dt)
    assert out[2, SPEED] == pytest.approx(LIMITS.speed_max_mps)  # capped at V_max
    # At 1 m/s the lateral bound 5 m/s^2 allows 5 rad/s: the FCS cap of 2 rad/s binds.
    assert out[3, HEADING] == pytest.approx(LIMITS.turn_rate_max_rps * dt)
    # Never below the minimum speed.
    slow = step_fleet(fleet((0, 0, 0.5, 0.0)), np.array([-10.0]), np.zeros(1), LIMITS, 1.0)
    assert slow[0, SPEED] == LIMITS.speed_min_mps
    glider = VehicleLimits(speed_min_mps=3.0)
    held = step_fleet(fleet((0, 0, 4.0, 0.0)), np.array([-10.0]), np.zeros(1), glider, 1.0)
    assert held[0, SPEED] == pytest.approx(3.0)


def test_turn_rate_bound_by_lateral_acceleration_at_speed() -> None:
    speed = 8.0
    out = step_fleet(fleet((0, 0, speed, 0.0)), np.zeros(1), np.array([3.0]), LIMITS, 0.5)
    assert out[0, HEADING] == pytest.approx(LIMITS.lateral_accel_max_mps2 / speed * 0.5)
    np.testing.assert_allclose(
        turn_rate_limit(np.array([0.0, 1.0, 2.5, 10.0]), LIMITS), [2.0, 2.0, 2.0, 0.5]
    )


def test_nan_inputs_are_treated_as_zero() -> None:
    states = fleet((0, 0, 5.0, 0.3), (1, 1, 6.0, -1.0))
    u_v = np.array([np.nan, 1.0])
    u_psi = np.array([np.nan, np.nan])
    out = step_fleet(states, u_v, u_psi, LIMITS, 0.4)
    reference = step_fleet(states, np.array([0.0, 1.0]), np.zeros(2), LIMITS, 0.4)
    np.testing.assert_array_equal(out, reference)
    assert np.all(np.isfinite(out))
    sat_v, sat_psi = saturate_inputs(states, np.array([np.inf, -np.inf]), u_psi, LIMITS)
    assert sat_v.tolist() == [LIMITS.accel_max_mps2, LIMITS.accel_min_mps2]
    assert sat_psi.tolist() == [0.0, 0.0]


def test_dt_zero_is_a_no_op_and_negative_dt_refused() -> None:
    states = fleet((1.0, 2.0, 3.0, 0.5))
    out = step_fleet(states, np.array([5.0]), np.array([1.0]), LIMITS, 0.0)
    np.testing.assert_array_equal(out, states)
    assert out is not states  # a copy: the caller's array is never aliased
    with pytest.raises(ValueError, match="dt"):
        step_fleet(states, np.zeros(1), np.zeros(1), LIMITS, -0.1)


def test_step_does_not_mutate_its_input_and_handles_an_empty_fleet() -> None:
    states = fleet((0.0, 0.0, 5.0, 0.0))
    before = states.copy()
    step_fleet(states, np.array([1.0]), np.array([0.1]), LIMITS, 1.0)
    np.testing.assert_array_equal(states, before)
    empty = step_fleet(np.zeros((0, 4)), np.zeros(0), np.zeros(0), LIMITS, 1.0)
    assert empty.shape == (0, 4)


def test_substeps_compose() -> None:
    """Two half steps equal one full step (piecewise-constant inputs, fixed sub-step)."""
    states = fleet((0.0, 0.0, 4.0, 0.2), (5.0, 5.0, 7.0, -2.0))
    u_v, u_psi = np.array([0.5, -0.3]), np.array([0.2, -0.4])
    whole = step_fleet(states, u_v, u_psi, LIMITS, 0.2)
    halves = step_fleet(step_fleet(states, u_v, u_psi, LIMITS, 0.1), u_v, u_psi, LIMITS, 0.1)
    np.testing.assert_allclose(whole, halves, atol=1e-12)


def test_velocity_of_and_columns() -> None:
    states = fleet((0.0, 0.0, 2.0, math.pi / 2), (0.0, 0.0, 3.0, math.pi))
    np.testing.assert_allclose(velocity_of(states), [[0.0, 2.0], [-3.0, 0.0]], atol=1e-12)
    assert (X, Y, SPEED, HEADING, STATE_WIDTH) == (0, 1, 2, 3, 4)


def test_vehicle_limits_validation() -> None:
    with pytest.raises(ValueError):
        VehicleLimits(speed_min_mps=5.0, speed_max_mps=4.0)
    with pytest.raises(ValueError):
        VehicleLimits(accel_min_mps2=1.0)
    with pytest.raises(ValueError):
        VehicleLimits(turn_rate_max_rps=0.0)
