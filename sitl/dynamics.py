"""Closed-loop response of a fleet of multicopters to velocity, yaw and altitude setpoints.

The horizontal velocity loop is ArduCopter's, as its position controller flies a velocity
setpoint in GUIDED (AC_PosControl: input_vel_accel_xy shapes it, update_xy_controller follows it).
A kinematic target velocity v_t is driven towards the setpoint v_sp with an acceleration a_t

    a_t -> limit(K (v_sp - v_t), accel_max),  K = jerk_max / accel_max,
    |d a_t / dt| <= jerk_max,

so a step is a jerk-limited ramp at accel_max (WPNAV_ACCEL) that ends in an exponential approach
with time constant accel_max / jerk_max (PSC_JERK_XY); a position target p_t integrates v_t. The
autopilot's cascade flies the vehicle onto them, the target acceleration fed forward:

    a_demand = a_t + PID_vel(v_t + P_pos (p_t - p) - v),   |a_demand| <= g tan(lean_max)

(PSC_POSXY_P, PSC_VELXY_P/I/D, ANGLE_MAX). Where the lean angle caps the demand, the integrator
holds and the targets stop running ahead along it, as AC_PosControl's limit vector makes them.
The airframe makes the demanded acceleration through a first-order lag tau_attitude (attitude
loop, thrust) against a linear rotor drag, v' = a - drag v. The drag is what the integrator has
to learn at each new speed: it is why the real firmware creeps through the last tenth of a step.
The drag and tau_attitude are fitted, the rest is ArduCopter's defaults; the rise times match the
real firmware's recorded step responses under four parameter sets within 8 %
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
    VehicleLimits,
    X,
    Y,
)
from sitl.model import velocity_of

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


ATTITUDE_LAG_S = 0.2
"""The airframe's acceleration behind its demand (attitude loop, thrust), s; fitted with
DRAG_PER_S to ArduCopter 4.7's recorded step responses."""
DRAG_PER_S = 0.5
"""Linear rotor drag of the airframe, 1/s (a multicopter's drag is near linear at these speeds);
fitted, so a stock ArduCopter at its 30 degree lean limit tops out at 11.3 m/s."""
VEL_D_FILTER_HZ = 5.0
"""Cut-off of the velocity loop's derivative filter (ArduCopter's PSC_VELXY_FLTD default)."""
_MAY_BE_ZERO = ("pos_p_per_s", "vel_i_per_s2", "vel_d", "drag_per_s")


@dataclass(frozen=True)
class Gains:
    """One vehicle's closed loops and their limits. The horizontal defaults are ArduCopter's
    stock parameters (WPNAV_ACCEL 250 cm/s/s, PSC_JERK_XY 5 m/s/s/s, ANGLE_MAX 30 deg,
    PSC_POSXY_P 1, PSC_VELXY_P 2, PSC_VELXY_I 1, PSC_VELXY_D 0.5); the shaping is what the agent
    assumes of a vehicle it cannot read (`agent.vehicle.DEFAULT_RESPONSE`)."""

    accel_max_mps2: float = DEFAULT_RESPONSE.accel_max_mps2
    """Acceleration of the kinematic velocity target (WPNAV_ACCEL)."""
    jerk_max_mps3: float = DEFAULT_RESPONSE.jerk_max_mps3
    """Jerk of the kinematic velocity target (PSC_JERK_XY)."""
    lean_max_rad: float = DEFAULT_RESPONSE.lean_max_rad
    """Largest lean angle; the airframe's acceleration is at most g tan of it (ANGLE_MAX)."""
    pos_p_per_s: float = 1.0
    """Position error to velocity (PSC_POSXY_P); 0: no position loop."""
    vel_p_per_s: float = 2.0
    """Velocity error to acceleration (PSC_VELXY_P)."""
    vel_i_per_s2: float = 1.0
    """Integral of the velocity error to acceleration (PSC_VELXY_I)."""
    vel_d: float = 0.5
    """Rate of the velocity error to acceleration, s (PSC_VELXY_D)."""
    drag_per_s: float = DRAG_PER_S
    tau_attitude_s: float = ATTITUDE_LAG_S
    tau_alt_s: float = 1.0
    tau_climb_s: float = 0.3
    tau_yaw_s: float = 0.5
    climb_max_mps: float = 2.5
    descent_max_mps: float = 1.5
    yaw_rate_max_rps: float = 1.5

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            may_be_zero = name in _MAY_BE_ZERO
            if not (np.isfinite(value) and (value >= 0.0 if may_be_zero else value > 0.0)):
                kind = "non-negative" if may_be_zero else "positive"
                raise ValueError(f"gain {name} must be a {kind} finite number, got {value}")
        if self.lean_max_rad >= math.pi / 2.0:
            raise ValueError("lean_max_rad must be below 90 degrees")

    @property
    def lean_accel_mps2(self) -> float:
        return GRAVITY_MPS2 * math.tan(self.lean_max_rad)


_PAIRS = (
    "accel", "target_vel", "target_accel", "target_pos", "vel_integral", "vel_error",
    "vel_error_rate", "demand_over", "thrust_accel",
)  # fmt: skip
"""FleetState's (N, 2) arrays."""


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
    target_pos: FloatArray
    """(N, 2): the position target the kinematic velocity carries, east and north (m)."""
    vel_integral: FloatArray
    """(N, 2): the velocity loop's integrator, an acceleration (m/s^2)."""
    vel_error: FloatArray
    """(N, 2): the velocity loop's last error (m/s), for its derivative."""
    vel_error_rate: FloatArray
    """(N, 2): the filtered derivative of that error (m/s^2)."""
    demand_over: FloatArray
    """(N, 2): the acceleration demand where the lean angle capped it, else zero (the limit
    vector: the integrator and the targets hold along it)."""
    thrust_accel: FloatArray
    """(N, 2): the acceleration the airframe's lean makes, before drag (m/s^2)."""

    @classmethod
    def zeros(cls, n: int) -> FleetState:
        return cls(
            horizontal=np.zeros((n, STATE_WIDTH)),
            alt=np.zeros(n),
            climb=np.zeros(n),
            yaw=np.zeros(n),
            yaw_rate=np.zeros(n),
            **{name: np.zeros((n, 2)) for name in _PAIRS},
        )

    def pairs(self) -> list[FloatArray]:
        """The (N, 2) arrays, in a fixed order."""
        return [getattr(self, name) for name in _PAIRS]

    def settle(self, rows: BoolArray | slice, drag_per_s: FloatArray) -> None:
        """Make the loops of these rows hold the velocity each vehicle has where it is: targets
        on the vehicle, integrator and lean balancing the drag (a vehicle placed in flight, or
        put back on the ground at rest)."""
        velocity = velocity_of(self.horizontal[rows])
        for array in self.pairs():
            array[rows] = 0.0
        self.target_vel[rows] = velocity
        self.target_pos[rows] = self.horizontal[rows, X : Y + 1]
        balance = velocity * np.asarray(drag_per_s)[rows, None]
        self.vel_integral[rows] = balance
        self.thrust_accel[rows] = balance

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
                    k.pos_p_per_s,
                    k.vel_p_per_s,
                    k.vel_i_per_s2,
                    k.vel_d,
                    k.drag_per_s,
                    k.tau_attitude_s,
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
        ).reshape(-1, 15)
        self.drag_per_s: FloatArray = np.array(
            [k.drag_per_s for k in self._gains], dtype=np.float64
        )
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
    (accel_max, jerk_max, lean_accel, pos_p, vel_p, vel_i, vel_d, drag, tau_attitude, tau_z,
     tau_w, tau_yaw, climb_max, descent_max, yaw_rate_max) = model.gain_columns.T  # fmt: skip
    motors = cmd.motors_on.astype(np.bool_)
    airborne = motors & ((state.alt > 0.0) | (state.climb > 0.0))
    velocity = velocity_of(state.horizontal)
    position = state.horizontal[:, X : Y + 1]
    over = state.demand_over

    # The kinematic targets, shaped towards the setpoint (acceleration- and jerk-limited); along
    # a direction where the lean angle capped the last demand they do not run further ahead.
    setpoint = np.column_stack(
        (
            np.where(airborne & np.isfinite(cmd.vel_east), cmd.vel_east, 0.0),
            np.where(airborne & np.isfinite(cmd.vel_north), cmd.vel_north, 0.0),
        )
    )
    setpoint = _limit_rows(setpoint, model.speed_max)
    target_pos = state.target_pos + _hold_along(
        over,
        state.target_vel * dt + 0.5 * state.target_accel * dt * dt,
        ahead=state.target_pos - position,
    )
    gain = (jerk_max / accel_max)[:, None]
    wanted = _limit_rows((setpoint - state.target_vel) * gain, accel_max)
    target_accel = state.target_accel + _limit_rows(wanted - state.target_accel, jerk_max * dt)
    target_vel = state.target_vel + _hold_along(
        over, target_accel * dt, ahead=state.target_vel - velocity
    )

    # The cascade: position P, velocity PID with the target acceleration fed forward, the
    # demand capped by the lean angle (the integrator holds along the cap).
    # (the position error of this instant: the target's before it moves on, as the vehicle's)
    error = target_vel + pos_p[:, None] * (state.target_pos - position) - velocity
    d_blend = 1.0 - math.exp(-dt * 2.0 * math.pi * VEL_D_FILTER_HZ)
    rate_now = (error - state.vel_error) / dt
    error_rate = state.vel_error_rate + (rate_now - state.vel_error_rate) * d_blend
    integrate = np.einsum("ij,ij->i", over, error) <= 0.0
    integral = state.vel_integral + np.where(integrate[:, None], vel_i[:, None] * error * dt, 0.0)
    integral = _limit_rows(integral, lean_accel)
    demand = target_accel + vel_p[:, None] * error + integral + vel_d[:, None] * error_rate
    capped = np.hypot(demand[:, 0], demand[:, 1]) > lean_accel
    demand_over = np.where(capped[:, None], demand, 0.0)
    demand = _limit_rows(demand, lean_accel)

    # The airframe: its lean follows the demand, rotor drag against it.
    thrust = demand + (state.thrust_accel - demand) * np.exp(-dt / tau_attitude)[:, None]
    new_velocity = velocity + (thrust - drag[:, None] * velocity) * dt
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
    new = FleetState(
        horizontal=hz, alt=alt, climb=climb, yaw=yaw, yaw_rate=rate, accel=accel,
        target_vel=target_vel, target_accel=target_accel, target_pos=target_pos,
        vel_integral=integral, vel_error=error, vel_error_rate=error_rate,
        demand_over=demand_over, thrust_accel=thrust,
    )  # fmt: skip
    if grounded.any():  # on the ground the loops rest: nothing to integrate, nothing to chase
        new.settle(grounded, drag)
    return new


def _hold_along(limit: FloatArray, change: FloatArray, ahead: FloatArray) -> FloatArray:
    """`change` (N, 2) without its part along `limit` in the rows where the target is already
    ahead of the vehicle along the limit and the change would take it further (rows of zero
    limit keep their change): AC_PosControl's limit vector."""
    norm = np.hypot(limit[:, 0], limit[:, 1])
    unit = limit / np.maximum(norm, 1e-12)[:, None]
    along = np.einsum("ij,ij->i", change, unit)
    hold = (norm > 0.0) & (along > 0.0) & (np.einsum("ij,ij->i", ahead, unit) > 0.0)
    return np.asarray(change - np.where(hold, along, 0.0)[:, None] * unit, dtype=np.float64)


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
    thrust_east: float = 0.0
    """The horizontal acceleration the lean makes (before drag), east and north (m/s^2)."""
    thrust_north: float = 0.0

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
        """(roll, pitch) a multicopter holds to make its thrust acceleration (rad): into an
        acceleration, and into the drag in steady flight."""
        c, s = float(np.cos(self.yaw)), float(np.sin(self.yaw))
        forward = self.thrust_east * c + self.thrust_north * s
        right = self.thrust_east * s - self.thrust_north * c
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
        thrust_east=float(state.thrust_accel[i, 0]),
        thrust_north=float(state.thrust_accel[i, 1]),
    )
