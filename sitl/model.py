"""Closed-loop kinematics of the paper's eq. 1 for a whole fleet, held as one array.

Each vehicle i has the state (x_i, y_i, V_i, psi_i): position in the mission frame (ENU metres),
speed along the flight path and heading (course) counter-clockwise from +x. Its flight control
system is driven by u_V (acceleration along the path) and u_psi (turn rate):

    x' = V cos(psi),  y' = V sin(psi),  V' = u_V,  psi' = u_psi

The inputs are saturated by the vehicle's limits and integrated on a fixed sub-step with the
exact solution of a constant-rate turn, so position stays accurate at any sub-step size.
Pure: numpy in, numpy out, no clocks.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import wrap_angle
from agent.vehicle import HEADING, SPEED, VehicleLimits, X, Y

__all__ = [
    "saturate_inputs",
    "step_fleet",
    "step_fleet_traced",
    "turn_rate_limit",
    "velocity_of",
]

FloatArray = NDArray[np.float64]


def turn_rate_limit(speed: FloatArray, limits: VehicleLimits) -> FloatArray:
    """Largest turn rate at each speed: lateral acceleration over speed, capped by the FCS."""
    lateral_bound = limits.lateral_accel_max_mps2 / np.maximum(speed, 1e-6)
    return np.minimum(lateral_bound, limits.turn_rate_max_rps)


def saturate_inputs(
    states: FloatArray, u_speed: FloatArray, u_heading: FloatArray, limits: VehicleLimits
) -> tuple[FloatArray, FloatArray]:
    """Clip (u_V, u_psi) to what each vehicle can do at its current speed."""
    u_v = np.clip(np.nan_to_num(u_speed), limits.accel_min_mps2, limits.accel_max_mps2)
    rate_bound = turn_rate_limit(states[:, SPEED], limits)
    u_psi = np.clip(np.nan_to_num(u_heading), -rate_bound, rate_bound)
    return u_v, u_psi


def step_fleet(
    states: FloatArray,
    u_speed: FloatArray,
    u_heading: FloatArray,
    limits: VehicleLimits,
    dt: float,
    substep: float = 0.02,
) -> FloatArray:
    """Advance every vehicle by dt under zero-order-held inputs; returns the new (N, 4) states.

    NaN inputs are treated as zero (hold speed and heading) so a faulty command cannot corrupt
    the state.
    """
    return step_fleet_traced(states, u_speed, u_heading, limits, dt, substep)[0]


def step_fleet_traced(
    states: FloatArray,
    u_speed: FloatArray,
    u_heading: FloatArray,
    limits: VehicleLimits,
    dt: float,
    substep: float = 0.02,
) -> tuple[FloatArray, FloatArray]:
    """step_fleet that also returns the positions after every sub-step, (n_sub, N, 2), so that
    separations can be checked at the physics rate."""
    if dt < 0.0:
        raise ValueError("dt must be non-negative")
    out = np.array(states, dtype=np.float64, copy=True)
    if dt == 0.0 or out.shape[0] == 0:
        return out, out[None, :, :2].copy()
    n_sub = max(1, int(np.ceil(dt / substep - 1e-9)))
    h = dt / n_sub
    trace = np.empty((n_sub, out.shape[0], 2))
    for k in range(n_sub):
        u_v, u_psi = saturate_inputs(out, u_speed, u_heading, limits)
        v0 = out[:, SPEED]
        v1 = np.clip(v0 + u_v * h, limits.speed_min_mps, limits.speed_max_mps)
        v_mid = 0.5 * (v0 + v1)
        psi0 = out[:, HEADING]
        dpsi = u_psi * h
        # Exact displacement of an arc at constant turn rate; the chord factor sin(a)/a -> 1.
        half = 0.5 * dpsi
        chord = np.where(np.abs(half) > 1e-9, np.sin(half) / np.where(half == 0, 1, half), 1.0)
        mid_heading = psi0 + half
        out[:, X] += v_mid * h * chord * np.cos(mid_heading)
        out[:, Y] += v_mid * h * chord * np.sin(mid_heading)
        out[:, SPEED] = v1
        out[:, HEADING] = wrap_angle(psi0 + dpsi)
        trace[k] = out[:, :2]
    return out, trace


def velocity_of(states: FloatArray) -> FloatArray:
    """(N, 2) velocity vectors in the mission frame."""
    return np.column_stack(
        (
            states[:, SPEED] * np.cos(states[:, HEADING]),
            states[:, SPEED] * np.sin(states[:, HEADING]),
        )
    )
