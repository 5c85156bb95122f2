"""From the MPC's first move to the velocity setpoint a vehicle flies over the next period.
Shared by the agent process and the in-process simulator's SITL vehicle."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class SetpointShaper:
    """Turns the MPC's first move into the velocity setpoint of the next period.

    The MPC plans in the mission frame with accelerations as moves (eq. 13), so the setpoint is
    the velocity its plan reaches one period on, w1 = w0 + a dt, in the mission frame. With an
    ideal vehicle (`lag_s` 0) w0 is the measured velocity. With a velocity lag the move is the
    acceleration of the setpoint itself, which the vehicle follows: w0 is the previous setpoint,
    but never further ahead of the measured velocity than the vehicle can follow, accel_max
    times lag_s (the lead its velocity loop builds at full acceleration): a vehicle slower than
    planned (a lean limit, a gust, a delay) pulls the setpoint back to it instead of the plan
    running seconds ahead. A Cartesian setpoint, unlike one built from u_V and u_psi (eq. 22),
    keeps its direction at low speed: a vehicle stopped in front of an obstacle can still be
    sent back or sideways.
    """

    def __init__(
        self, dt: float, speed_max: float, lag_s: float = 0.0, accel_max: float = 10.0
    ) -> None:
        self.dt, self.speed_max, self.lag_s = dt, speed_max, lag_s
        self.lead_max_mps = accel_max * lag_s
        self._last: FloatArray | None = None
        self._measured: FloatArray | None = None
        self.pulled_back = 0
        """Ticks on which the setpoint was pulled back towards the vehicle."""

    def reset(self) -> None:
        self._last = None

    def replace(self, setpoint: FloatArray) -> None:
        """The setpoint actually sent differs from the shaped one (the safety layer): the
        next period builds on what was sent."""
        self._last = np.array(setpoint, dtype=np.float64)

    def base(self, measured: FloatArray) -> FloatArray:
        """w0: the velocity setpoint the vehicle is following (mission frame, m/s), given its
        measured velocity (2,)."""
        self._measured = np.array(measured, dtype=np.float64)
        if self.lag_s <= 0.0 or self._last is None:
            return self._measured.copy()
        return self._within_lead(self._last)

    def _within_lead(self, setpoint: FloatArray) -> FloatArray:
        assert self._measured is not None
        lead = setpoint - self._measured
        norm = float(np.linalg.norm(lead))
        if norm <= self.lead_max_mps:
            return setpoint.copy()
        self.pulled_back += 1
        return self._measured + lead * (self.lead_max_mps / norm)

    def __call__(self, base: FloatArray, accel: FloatArray) -> tuple[float, float]:
        """(v_east, v_north) = base + accel dt, within the lead of the measured velocity (with
        a lag) and no faster than speed_max."""
        setpoint = base + accel * self.dt
        if self.lag_s > 0.0 and self._measured is not None:
            setpoint = self._within_lead(setpoint)
        speed = float(np.linalg.norm(setpoint))
        if speed > self.speed_max:
            setpoint *= self.speed_max / speed
        self._last = setpoint
        return float(setpoint[0]), float(setpoint[1])


ALTITUDE_GAIN_PER_S = 0.5
"""Climb rate per metre of altitude error: a 1 m error is closed with a 2 s time constant."""
CLIMB_LIMIT_MPS = 1.0
"""The altitude loop's authority: gentle next to the horizontal guidance's 5 m/s."""


def altitude_hold_climb_rate(
    target_alt_m: float,
    alt_m: float,
    gain_per_s: float = ALTITUDE_GAIN_PER_S,
    limit_mps: float = CLIMB_LIMIT_MPS,
) -> float:
    """Climb rate (up, m/s) that brings the vehicle back to the mission altitude.

    The paper's guidance is planar: the altitude is held. A velocity setpoint with a zero
    vertical component only holds the climb rate, so baro drift, wind and a take-off that
    stopped short would stay uncorrected; this proportional loop closes it. A non-finite
    altitude gives 0 (hold the climb rate, as before)."""
    error = target_alt_m - alt_m
    if not math.isfinite(error):
        return 0.0
    return min(max(gain_per_s * error, -limit_mps), limit_mps)


def state_after_delay(
    position: FloatArray,
    velocity: FloatArray,
    setpoint: FloatArray | None,
    lag_s: float,
    delay_s: float,
) -> tuple[FloatArray, FloatArray]:
    """Position and velocity (2,) delay_s from now, when a setpoint sent now takes effect.

    Until then the vehicle follows the setpoint in force through its velocity loop,
    v' = (w - v) / lag, solved exactly; an ideal vehicle (lag 0, or no setpoint known) keeps
    its velocity. Exact while delay_s is at most one period (one setpoint in the pipe)."""
    if delay_s <= 0.0:
        return position, velocity
    if setpoint is None or lag_s <= 0.0:
        return position + velocity * delay_s, velocity
    decay = math.exp(-delay_s / lag_s)
    gap = velocity - setpoint
    return position + setpoint * delay_s + gap * lag_s * (1.0 - decay), setpoint + gap * decay
