"""Closed-loop response of a fleet of multicopters to velocity, yaw and altitude setpoints.

The horizontal velocity loop is ArduCopter's, as its position controller shapes a velocity
setpoint in GUIDED (AC_PosControl's input_vel_accel_xy, AP_Math's shape_vel_accel_xy): a
kinematic target velocity v_t is driven towards the setpoint v_sp with an acceleration a_t

    a_t -> limit(K (v_sp - v_t), accel_max),  K = jerk_max / accel_max,
    |d a_t / dt| <= jerk_max,

so a step is a jerk-limited ramp at accel_max (WPNAV_ACCEL) that ends in an exponential approach
with time constant accel_max / jerk_max (PSC_JERK_XY). The airframe follows the target through
a first-order lag tau_track (its attitude and sensing), its acceleration capped by the lean
angle, g tan(lean_max) (ANGLE_MAX). Rise times fit the real firmware's recorded step responses
(../shared/arducopter/, tests/test_sitl_step_response.py). Speed and course (eq. 1's V, psi) are
read off the velocity; the course holds while the vehicle is still.

The vertical channel is separate and first order: a climb-rate command (from an altitude target
through 1/tau_z, or given directly), clipped to the climb and descent limits, followed by the
vertical speed with time constant tau_w. The ground is at altitude 0 (home): a vehicle on it does
not move horizontally. Body yaw is its own state: it turns towards a yaw target through 1/tau_yaw,
or at a commanded rate, clipped to the yaw-rate limit; a yaw rate turns the body, not the path,
as on ArduPilot.

Everything is in the mission convention (ENU, psi and yaw counter-clockwise from east); MAVLink's
conventions are applied by `agent.frames` at the protocol boundary. Pure: numpy in, numpy out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import wrap_angle
from agent.vehicle import (
    DEFAULT_RESPONSE,
    GRAVITY_MPS2,
    HEADING,
    SPEED,
    STATE_WIDTH,
    TRACKING_LAG_S,
    VehicleLimits,
    X,
    Y,
)
from sitl.model import velocity_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Gains:
    """One vehicle's closed loops and their limits. The horizontal defaults are ArduCopter's
    stock parameters (WPNAV_ACCEL 250 cm/s/s, PSC_JERK_XY 5 m/s/s/s, ANGLE_MAX 30 deg), the
    very loop the agent assumes of a vehicle it cannot read (`agent.vehicle.DEFAULT_RESPONSE`)."""

    accel_max_mps2: float = DEFAULT_RESPONSE.accel_max_mps2
    """Acceleration of the kinematic velocity target (WPNAV_ACCEL)."""
    jerk_max_mps3: float = DEFAULT_RESPONSE.jerk_max_mps3
    """Jerk of the kinematic velocity target (PSC_JERK_XY)."""
    lean_max_rad: float = DEFAULT_RESPONSE.lean_max_rad
    """Largest lean angle; the airframe's acceleration is at most g tan of it (ANGLE_MAX)."""
    tau_track_s: float = TRACKING_LAG_S
    """The airframe behind its kinematic target (fitted to the recorded responses)."""
    tau_alt_s: float = 1.0
    tau_climb_s: float = 0.3
    tau_yaw_s: float = 0.5
    climb_max_mps: float = 2.5
    descent_max_mps: float = 1.5
    yaw_rate_max_rps: float = 1.5

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"gain {name} must be a positive finite number, got {value}")
        if self.lean_max_rad >= math.pi / 2.0:
            raise ValueError("lean_max_rad must be below 90 degrees")

    @property
    def lean_accel_mps2(self) -> float:
        return GRAVITY_MPS2 * math.tan(self.lean_max_rad)


@dataclass
class FleetState:
    """The whole fleet as arrays, one row per vehicle; `horizontal` is eq. 1's (N, 4) state."""

    horizontal: FloatArray
    """(N, 4): east, north (m, about each vehicle's home), speed (m/s), course psi (rad)."""
    alt: FloatArray
    """(N,): height above home, up (m)."""
    climb: FloatArray
    """(N,): vertical speed, up (m/s)."""
    yaw: FloatArray
    """(N,): body heading, counter-clockwise from east (rad)."""
    yaw_rate: FloatArray
    """(N,): body turn rate, counter-clockwise (rad/s)."""
    accel: FloatArray
    """(N, 2): horizontal acceleration east, north over the last step (m/s^2), for attitude."""
    target_vel: FloatArray
    """(N, 2): the velocity loop's kinematic target velocity, east and north (m/s)."""
    target_accel: FloatArray
    """(N, 2): its acceleration (m/s^2)."""

    @classmethod
    def zeros(cls, n: int) -> FleetState:
        return cls(
            horizontal=np.zeros((n, STATE_WIDTH)),
            alt=np.zeros(n),
            climb=np.zeros(n),
            yaw=np.zeros(n),
            yaw_rate=np.zeros(n),
            accel=np.zeros((n, 2)),
            target_vel=np.zeros((n, 2)),
            target_accel=np.zeros((n, 2)),
        )

    def __len__(self) -> int:
        return int(self.horizontal.shape[0])


class CommandRow(NamedTuple):
    """One vehicle's command for one tick, as its autopilot gives it (mission convention; a
    NaN target means none, so the rate is flown). The defaults hold still with motors on."""

    vel_east: float = 0.0
    vel_north: float = 0.0
    alt_target: float = math.nan
    climb_rate: float = 0.0
    yaw_target: float = math.nan
    yaw_rate: float = 0.0
    motors_on: bool = True


MOTORS_OFF = CommandRow(motors_on=False)
"""The command of a disarmed (or failed) vehicle."""


@dataclass
class FleetCommands:
    """One tick's setpoints for the fleet; NaN in a target means 'no target, use the rate'."""

    vel_east: FloatArray
    vel_north: FloatArray
    alt_target: FloatArray
    climb_rate: FloatArray
    yaw_target: FloatArray
    yaw_rate: FloatArray
    motors_on: BoolArray

    @classmethod
    def hold(cls, n: int) -> FleetCommands:
        """Stay where you are: zero velocity, no targets, motors off."""
        nan = np.full(n, np.nan)
        return cls(
            vel_east=np.zeros(n),
            vel_north=np.zeros(n),
            alt_target=nan.copy(),
            climb_rate=np.zeros(n),
            yaw_target=nan.copy(),
            yaw_rate=np.zeros(n),
            motors_on=np.zeros(n, dtype=np.bool_),
        )

    @classmethod
    def from_rows(cls, rows: Sequence[CommandRow]) -> FleetCommands:
        """The fleet's commands from one row per vehicle (at least one), in vehicle order."""
        ve, vn, alt, climb, yaw_t, yaw_rate, motors = zip(*rows, strict=True)
        return cls(
            vel_east=np.asarray(ve, dtype=np.float64),
            vel_north=np.asarray(vn, dtype=np.float64),
            alt_target=np.asarray(alt, dtype=np.float64),
            climb_rate=np.asarray(climb, dtype=np.float64),
            yaw_target=np.asarray(yaw_t, dtype=np.float64),
            yaw_rate=np.asarray(yaw_rate, dtype=np.float64),
            motors_on=np.asarray(motors, dtype=np.bool_),
        )


def _first_order(value: FloatArray, target: FloatArray, tau: FloatArray, dt: float) -> FloatArray:
    """Exact step of x' = (target - x) / tau over dt with target held."""
    return np.asarray(target + (value - target) * np.exp(-dt / tau), dtype=np.float64)


class FleetModel:
    """Per-vehicle limits and gains of a fleet, with the arrays `step` needs cached."""

    def __init__(self, limits: list[VehicleLimits], gains: list[Gains]) -> None:
        if len(limits) != len(gains):
            raise ValueError("one VehicleLimits and one Gains per vehicle")
        self._limits = list(limits)
        self._gains = list(gains)
        self._rebuild()

    def __len__(self) -> int:
        return len(self._limits)

    def limits(self, i: int) -> VehicleLimits:
        return self._limits[i]

    def gains(self, i: int) -> Gains:
        return self._gains[i]

    def set_vehicle(self, i: int, limits: VehicleLimits, gains: Gains) -> None:
        self._limits[i] = limits
        self._gains[i] = gains
        self._rebuild()

    def _rebuild(self) -> None:
        self.gain_columns: FloatArray = np.array(
            [
                (
                    k.accel_max_mps2,
                    k.jerk_max_mps3,
                    k.lean_accel_mps2,
                    k.tau_track_s,
                    k.tau_alt_s,
                    k.tau_climb_s,
                    k.tau_yaw_s,
                    k.climb_max_mps,
                    k.descent_max_mps,
                    k.yaw_rate_max_rps,
                )
                for k in self._gains
            ],
            dtype=np.float64,
        ).reshape(-1, 10)
        self.speed_max: FloatArray = np.array(
            [lim.speed_max_mps for lim in self._limits], dtype=np.float64
        )


def _limit_rows(v: FloatArray, length: FloatArray) -> FloatArray:
    """Each row of v (N, 2) scaled down to at most its `length` (N,)."""
    norm = np.hypot(v[:, 0], v[:, 1])
    scale = np.where(norm > length, length / np.maximum(norm, 1e-12), 1.0)
    return np.asarray(v * scale[:, None], dtype=np.float64)


def step(state: FleetState, cmd: FleetCommands, model: FleetModel, dt: float) -> FleetState:
    """Advance the whole fleet by dt under the held commands; returns a new state."""
    n = len(state)
    if dt <= 0.0 or n == 0:
        return state
    (accel_max, jerk_max, lean_accel, tau_track, tau_z, tau_w, tau_yaw, climb_max, descent_max,
     yaw_rate_max) = model.gain_columns.T  # fmt: skip
    motors = cmd.motors_on.astype(np.bool_)
    airborne = motors & ((state.alt > 0.0) | (state.climb > 0.0))

    # Horizontal: the kinematic target shaped towards the setpoint (acceleration- and
    # jerk-limited), the airframe following it; no sliding on the ground.
    setpoint = np.column_stack(
        (
            np.where(airborne & np.isfinite(cmd.vel_east), cmd.vel_east, 0.0),
            np.where(airborne & np.isfinite(cmd.vel_north), cmd.vel_north, 0.0),
        )
    )
    setpoint = _limit_rows(setpoint, model.speed_max)
    gain = (jerk_max / accel_max)[:, None]
    wanted = _limit_rows((setpoint - state.target_vel) * gain, accel_max)
    target_accel = state.target_accel + _limit_rows(wanted - state.target_accel, jerk_max * dt)
    target_vel = state.target_vel + target_accel * dt
    velocity = velocity_of(state.horizontal)
    follow = 1.0 - np.exp(-dt / tau_track)
    change = _limit_rows((target_vel - velocity) * follow[:, None], lean_accel * dt)
    new_velocity = velocity + change
    hz = state.horizontal.copy()
    hz[:, X : Y + 1] += 0.5 * (velocity + new_velocity) * dt
    speed = np.hypot(new_velocity[:, 0], new_velocity[:, 1])
    hz[:, SPEED] = speed
    hz[:, HEADING] = np.where(
        speed > 1e-3, np.arctan2(new_velocity[:, 1], new_velocity[:, 0]), hz[:, HEADING]
    )
    grounded = ~airborne
    hz[grounded, SPEED] = 0.0
    hz[grounded, X] = state.horizontal[grounded, X]
    hz[grounded, Y] = state.horizontal[grounded, Y]
    target_vel[grounded] = 0.0
    target_accel[grounded] = 0.0

    # Vertical: altitude target -> climb command -> first-order climb rate.
    alt_t = cmd.alt_target
    climb_cmd = np.where(
        np.isfinite(alt_t),
        (np.nan_to_num(alt_t) - state.alt) / tau_z,
        np.nan_to_num(cmd.climb_rate),
    )
    climb_cmd = np.clip(climb_cmd, -descent_max, climb_max)
    climb = _first_order(state.climb, climb_cmd, tau_w, dt)
    # Motors off: nothing holds the vehicle up.
    climb = np.where(motors, climb, np.maximum(state.climb - GRAVITY_MPS2 * dt, -30.0))
    alt = state.alt + 0.5 * (state.climb + climb) * dt
    landed = alt <= 0.0
    alt = np.where(landed, 0.0, alt)
    climb = np.where(landed, np.maximum(climb, 0.0), climb)

    # Body yaw: towards a target, else at the commanded rate; still with the motors off.
    yaw_t = cmd.yaw_target
    rate = np.where(
        np.isfinite(yaw_t),
        wrap_angle(np.nan_to_num(yaw_t) - state.yaw) / tau_yaw,
        np.nan_to_num(cmd.yaw_rate),
    )
    rate = np.where(airborne, np.clip(rate, -yaw_rate_max, yaw_rate_max), 0.0)
    yaw = wrap_angle(state.yaw + rate * dt)

    accel = (velocity_of(hz) - velocity) / dt
    return FleetState(
        horizontal=hz, alt=alt, climb=climb, yaw=yaw, yaw_rate=rate, accel=accel,
        target_vel=target_vel, target_accel=target_accel,
    )  # fmt: skip


@dataclass(frozen=True)
class Snapshot:
    """One vehicle's kinematic state, read out of the fleet arrays (mission convention)."""

    east: float
    north: float
    speed: float
    course: float
    alt: float
    climb: float
    yaw: float
    yaw_rate: float
    accel_east: float = 0.0
    accel_north: float = 0.0

    @property
    def vel_east(self) -> float:
        return self.speed * float(np.cos(self.course))

    @property
    def vel_north(self) -> float:
        return self.speed * float(np.sin(self.course))

    @property
    def on_ground(self) -> bool:
        return self.alt <= 0.0 and self.climb <= 0.0

    def tilt(self) -> tuple[float, float]:
        """(roll, pitch) a multicopter holds to make its horizontal acceleration (rad)."""
        c, s = float(np.cos(self.yaw)), float(np.sin(self.yaw))
        forward = self.accel_east * c + self.accel_north * s
        right = self.accel_east * s - self.accel_north * c
        return float(np.arctan2(right, GRAVITY_MPS2)), float(-np.arctan2(forward, GRAVITY_MPS2))


def snapshot(state: FleetState, i: int) -> Snapshot:
    row = state.horizontal[i]
    return Snapshot(
        east=float(row[X]),
        north=float(row[Y]),
        speed=float(row[SPEED]),
        course=float(row[HEADING]),
        alt=float(state.alt[i]),
        climb=float(state.climb[i]),
        yaw=float(state.yaw[i]),
        yaw_rate=float(state.yaw_rate[i]),
        accel_east=float(state.accel[i, 0]),
        accel_north=float(state.accel[i, 1]),
    )
