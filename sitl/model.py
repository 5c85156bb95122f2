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

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import wrap_angle

__all__ = [
    "HEADING",
    "SPEED",
    "STATE_WIDTH",
    "VehicleLimits",
    "X",
    "Y",
    "saturate_inputs",
    "step_fleet",
    "turn_rate_limit",
    "velocity_of",
    "wrap_angle",
]

FloatArray = NDArray[np.float64]

# State columns of the fleet array.
X, Y, SPEED, HEADING = 0, 1, 2, 3
STATE_WIDTH = 4


@dataclass(frozen=True)
class VehicleLimits:
    """Physical limits of the closed-loop vehicle (not of the guidance)."""

    speed_min_mps: float = 0.0
    """Lowest speed the vehicle flies; a multicopter can hover (0)."""
    speed_max_mps: float = 10.0
    """Highest horizontal speed."""
    accel_min_mps2: float = -10.0
    """Strongest deceleration along the flight path (negative)."""
    accel_max_mps2: float = 10.0
    """Strongest acceleration along the flight path."""
    lateral_accel_max_mps2: float = 5.0
    """Largest acceleration normal to the path; bounds the turn rate to a_n / V."""
    turn_rate_max_rps: float = 2.0
    """Turn-rate cap of the flight control system, whatever the speed."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.speed_min_mps < self.speed_max_mps:
            raise ValueError("vehicle limits need 0 <= speed_min_mps < speed_max_mps")
        if not self.accel_min_mps2 < 0.0 < self.accel_max_mps2:
            raise ValueError("vehicle limits need accel_min_mps2 < 0 < accel_max_mps2")
        if self.lateral_accel_max_mps2 <= 0.0 or self.turn_rate_max_rps <= 0.0:
            raise ValueError("vehicle limits need positive lateral acceleration and turn rate")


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
