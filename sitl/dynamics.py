"""Closed-loop response of a fleet of multicopters to velocity, yaw and altitude setpoints.

Horizontal motion is the paper's eq. 1 (`sitl.model.step_fleet`) driven by first-order lags:

    u_V   = (V_sp - V) / tau_v                              (clipped by the model's limits)
    u_psi = psi_dot_ff + wrap(course_sp - psi) / tau_psi    (ditto)

where V_sp = |v_sp| and course_sp = atan2 of the horizontal velocity setpoint v_sp (ENU), and
psi_dot_ff is the rate at which the setpoint itself turns (the vehicle measures it over a stream
of velocity setpoints, see `sitl.autopilot`); without it the course would lag a turning setpoint
by psi_dot * tau_psi. The yaw-rate field of a setpoint turns the body, not the course, as on
ArduPilot: a fixed LOCAL_NED velocity with a yaw rate flies straight while the body spins.
A multicopter can accelerate in any direction from a hover, which eq. 1 cannot express, so
below `snap_speed` the course jumps straight to the setpoint's course.
With a zero velocity setpoint the course is held and the vehicle decelerates.

The vertical channel is separate and first order: a climb-rate command (from an altitude target
through 1/tau_z, or given directly), clipped to the climb and descent limits, followed by the
vertical speed with time constant tau_w. The ground is at altitude 0 (home): a vehicle on it does
not move horizontally. Body yaw is its own state: it turns towards a yaw target through 1/tau_yaw,
or at a commanded rate, clipped to the yaw-rate limit.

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
from agent.vehicle import HEADING, SPEED, STATE_WIDTH, VehicleLimits, X, Y
from sitl.model import step_fleet, velocity_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

GRAVITY_MPS2 = 9.80665


@dataclass(frozen=True)
class Gains:
    """Time constants of one vehicle's closed loops, and its vertical and yaw limits."""

    tau_speed_s: float = 0.5
    tau_course_s: float = 0.5
    tau_alt_s: float = 1.0
    tau_climb_s: float = 0.3
    tau_yaw_s: float = 0.5
    snap_speed_mps: float = 0.3
    climb_max_mps: float = 2.5
    descent_max_mps: float = 1.5
    yaw_rate_max_rps: float = 1.5

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"gain {name} must be a positive finite number, got {value}")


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

    @classmethod
    def zeros(cls, n: int) -> FleetState:
        return cls(
            horizontal=np.zeros((n, STATE_WIDTH)),
            alt=np.zeros(n),
            climb=np.zeros(n),
            yaw=np.zeros(n),
            yaw_rate=np.zeros(n),
            accel=np.zeros((n, 2)),
        )

    def __len__(self) -> int:
        return int(self.horizontal.shape[0])


class CommandRow(NamedTuple):
    """One vehicle's command for one tick, as its autopilot gives it (mission convention; a
    NaN target means none, so the rate is flown). The defaults hold still with motors on."""

    vel_east: float = 0.0
    vel_north: float = 0.0
    course_rate_ff: float = 0.0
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
    course_rate_ff: FloatArray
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
            course_rate_ff=np.zeros(n),
            alt_target=nan.copy(),
            climb_rate=np.zeros(n),
            yaw_target=nan.copy(),
            yaw_rate=np.zeros(n),
            motors_on=np.zeros(n, dtype=np.bool_),
        )

    @classmethod
    def from_rows(cls, rows: Sequence[CommandRow]) -> FleetCommands:
        """The fleet's commands from one row per vehicle (at least one), in vehicle order."""
        ve, vn, ff, alt, climb, yaw_t, yaw_rate, motors = zip(*rows, strict=True)
        return cls(
            vel_east=np.asarray(ve, dtype=np.float64),
            vel_north=np.asarray(vn, dtype=np.float64),
            course_rate_ff=np.asarray(ff, dtype=np.float64),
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
                    k.tau_speed_s,
                    k.tau_course_s,
                    k.tau_alt_s,
                    k.tau_climb_s,
                    k.tau_yaw_s,
                    k.snap_speed_mps,
                    k.climb_max_mps,
                    k.descent_max_mps,
                    k.yaw_rate_max_rps,
                )
                for k in self._gains
            ],
            dtype=np.float64,
        ).reshape(-1, 9)
        # step_fleet takes one VehicleLimits: step vehicles that share limits together.
        groups: dict[VehicleLimits, list[int]] = {}
        for i, lim in enumerate(self._limits):
            groups.setdefault(lim, []).append(i)
        self.limit_groups: list[tuple[VehicleLimits, NDArray[np.intp]]] = [
            (lim, np.asarray(idx, dtype=np.intp)) for lim, idx in groups.items()
        ]


def step(state: FleetState, cmd: FleetCommands, model: FleetModel, dt: float) -> FleetState:
    """Advance the whole fleet by dt under the held commands; returns a new state."""
    n = len(state)
    if dt <= 0.0 or n == 0:
        return state
    tau_v, tau_psi, tau_z, tau_w, tau_yaw, snap, climb_max, descent_max, yaw_rate_max = (
        model.gain_columns.T
    )
    hz = state.horizontal.copy()
    motors = cmd.motors_on.astype(np.bool_)
    airborne = motors & ((state.alt > 0.0) | (state.climb > 0.0))

    # Horizontal: eq. 1 under first-order speed and course loops; no sliding on the ground.
    ve = np.where(airborne & np.isfinite(cmd.vel_east), cmd.vel_east, 0.0)
    vn = np.where(airborne & np.isfinite(cmd.vel_north), cmd.vel_north, 0.0)
    v_sp = np.hypot(ve, vn)
    moving = v_sp > 1e-6
    course_sp = np.where(moving, np.arctan2(vn, ve), hz[:, HEADING])
    snap_now = moving & (hz[:, SPEED] < snap) & (v_sp > snap)
    hz[:, HEADING] = np.where(snap_now, course_sp, hz[:, HEADING])
    ff = np.where(moving & np.isfinite(cmd.course_rate_ff), cmd.course_rate_ff, 0.0)
    # The speed loop tracks the setpoint's part along the course: a setpoint off to the side or
    # behind brakes the vehicle while it turns, as a multicopter's velocity loop does, rather
    # than speeding it up along a course it is leaving.
    along = v_sp * np.cos(course_sp - hz[:, HEADING])
    u_speed = (np.maximum(along, 0.0) - hz[:, SPEED]) / tau_v
    u_course = ff + wrap_angle(course_sp - hz[:, HEADING]) / tau_psi
    for lim, idx in model.limit_groups:
        hz[idx] = step_fleet(hz[idx], u_speed[idx], u_course[idx], lim, dt, substep=dt)
    hz[~airborne, SPEED] = 0.0
    hz[~airborne, X] = state.horizontal[~airborne, X]
    hz[~airborne, Y] = state.horizontal[~airborne, Y]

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

    accel = (velocity_of(hz) - velocity_of(state.horizontal)) / dt
    return FleetState(horizontal=hz, alt=alt, climb=climb, yaw=yaw, yaw_rate=rate, accel=accel)


def stream_course_rate(
    before: tuple[float, float] | None,
    after: tuple[float, float] | None,
    period_s: float,
    limit_rps: float,
) -> float:
    """Turn rate of a stream of horizontal velocity setpoints (east, north) period_s apart,
    capped at limit_rps; 0 when either is nearly still or they are not a stream."""
    if before is None or after is None or period_s <= 0.0:
        return 0.0
    if math.hypot(*before) < 0.1 or math.hypot(*after) < 0.1:
        return 0.0
    turn = float(wrap_angle(math.atan2(after[1], after[0]) - math.atan2(before[1], before[0])))
    return min(max(turn / period_s, -limit_rps), limit_rps)


def turned_setpoint(
    v_east: float, v_north: float, course_rate: float, age_s: float, period_s: float
) -> tuple[float, float, float]:
    """(v_east, v_north, course-rate feed-forward) of a turning setpoint stream age_s after its
    last setpoint: until the next one is due its course is predicted on at the stream's rate,
    and the rate is fed forward, so the vehicle's course does not lag behind the stream."""
    if course_rate == 0.0 or age_s >= period_s:
        return v_east, v_north, 0.0
    c, s = math.cos(course_rate * age_s), math.sin(course_rate * age_s)
    return c * v_east - s * v_north, s * v_east + c * v_north, course_rate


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
