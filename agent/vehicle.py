"""The vehicle as the swarm sees it: the columns of a fleet's state array (eq. 1's x, y, V, psi),
the closed-loop vehicle's physical limits, and its velocity loop as its autopilot's parameters
describe it (`VelocityResponse`, read by the agent at preflight). The guidance, the SITL's model
and the scenario format share them, so they live on the agent's side."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

from agent.guidance.params import GuidanceParams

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


GRAVITY_MPS2 = 9.80665
TRACKING_LAG_S = 0.2
"""How far a multicopter's airframe (attitude, sensing) trails its velocity loop's target, in the
MPC's first-order model: the built-in SITL's attitude lag, fitted with its drag to ArduCopter
4.7's recorded step responses (`sitl.dynamics`, tests/test_sitl_step_response.py)."""


@dataclass(frozen=True)
class VelocityResponse:
    """A vehicle's horizontal velocity loop, as its autopilot's own parameters set it: the
    setpoint shaped into an acceleration-limited, jerk-limited path (ArduCopter's position
    controller, PX4's modelled alike), the airframe following it."""

    accel_max_mps2: float
    jerk_max_mps3: float
    lean_max_rad: float
    speed_max_mps: float
    source: str
    """Where the values came from: the autopilot's parameters, or the defaults."""
    read: tuple[tuple[str, float], ...] = ()
    """The parameters read, (name, value as the autopilot gives it)."""

    def __post_init__(self) -> None:
        values = (self.accel_max_mps2, self.jerk_max_mps3, self.lean_max_rad, self.speed_max_mps)
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            raise ValueError(f"velocity response needs positive finite values, got {values}")
        if self.lean_max_rad >= math.pi / 2.0:
            raise ValueError("lean angle must be below 90 degrees")

    @property
    def accel_limit_mps2(self) -> float:
        """The acceleration the vehicle really makes: its shaping's, within its lean angle."""
        return min(self.accel_max_mps2, GRAVITY_MPS2 * math.tan(self.lean_max_rad))

    @property
    def lag_s(self) -> float:
        """Time constant of the first-order model of the loop (the MPC's): the shaping's final
        approach, accel / jerk, plus the airframe's lag."""
        return self.accel_max_mps2 / self.jerk_max_mps3 + TRACKING_LAG_S


ARDUCOPTER_PARAMS = ("WPNAV_ACCEL", "PSC_JERK_XY", "ANGLE_MAX", "WPNAV_SPEED")
"""What ArduCopter's GUIDED velocity control flies by: the acceleration (cm/s/s) and jerk (m/s^3)
of its position controller's shaping, the lean limit (cdeg) and the horizontal speed (cm/s)."""
PX4_PARAMS = ("MPC_ACC_HOR_MAX", "MPC_JERK_MAX", "MPC_TILTMAX_AIR", "MPC_XY_VEL_MAX")
"""PX4's multicopter position-control limits for the same (m/s^2, m/s^3, deg, m/s)."""

DEFAULT_RESPONSE = VelocityResponse(2.5, 5.0, math.radians(30.0), 10.0, "ArduCopter defaults")
"""Stock ArduCopter: what the agent assumes of a vehicle whose parameters cannot be read."""


def response_from_params(px4: bool, values: Mapping[str, float]) -> VelocityResponse | None:
    """The response the autopilot's parameters describe; None if one is missing or absurd."""
    names = PX4_PARAMS if px4 else ARDUCOPTER_PARAMS
    if any(name not in values for name in names):
        return None
    accel, jerk, lean, speed = (float(values[name]) for name in names)
    read = tuple((name, float(values[name])) for name in names)
    try:
        if px4:
            return VelocityResponse(accel, jerk, math.radians(lean), speed, "PX4 parameters", read)
        return VelocityResponse(
            accel / 100.0, jerk, math.radians(lean / 100.0), speed / 100.0,
            "ArduCopter parameters", read,
        )  # fmt: skip
    except ValueError:
        return None


FIELD_TIME_S = 0.7
"""Time scale of the swarm field's loop: a vehicle lagging this much flies it at half its gains."""


def field_gain_scale(lag_s: float) -> float:
    """The share of the potential field's gains (k1, k2 of eq. 5) a vehicle with this velocity
    lag flies. The field is a feedback loop closed through the vehicle; gains tuned for the
    paper's instantaneous vehicle make it underdamped once the vehicle lags, and the mesh then
    weaves (with stock ArduCopter, 0.7 s, `s1_n10` seed 1 collided three times and never
    arrived at full gains, and arrived cleanly at half)."""
    return 1.0 / (1.0 + max(lag_s, 0.0) / FIELD_TIME_S)


LAGGING_INERTIA_SHARE = 0.25
"""The share of the heading inertia c a lagging vehicle keeps. On it the inertia's low-pass adds
to the velocity loop's lag, and the full c held vehicles on their course round the far side of
obstacles (SITL-vehicle campaign, 50 runs, median time to the ideal vehicle's: c = 1, 1.05-1.16
per scenario, 7 runs over 1.25; 0.5, 8 over; 0, 1 over but 9-10 u_psi sign changes per
vehicle-minute on ten vehicles); see the README."""


LAGGING_BACKWARD_SHARE = 0.0
"""The share of the swarm term's backward pull a lagging vehicle keeps
(`GuidanceParams.swarm_backward_share`). Pulled back by a neighbour too close ahead or by ones
far behind, a vehicle that cannot stop flies a loop; lagging, it comes out 50-100 m behind the
mesh, and the mesh waits for it or goes back for it (SITL-vehicle campaign, 50 runs: 1, the
paper's field, 4 runs over 1.25 times the ideal vehicle's time; 0.5, 2; 0, none); near the
target it keeps the whole pull (`GuidanceParams.backward_pull_full_within_m`); see the README."""


def threat_distance_m(params: GuidanceParams, response: VelocityResponse) -> float:
    """Edge-to-edge distance from which two such vehicles meeting head-on at the cruise speed
    can both still stop: they close for one tick and the velocity lag before their braking
    bites, then shed the closing speed braking both at the vehicle's acceleration. Stock
    ArduCopter (0.7 s, 2.5 m/s^2) at 5 m/s: 19 m, beyond the paper's d_safety of 15 m, from
    which two such vehicles crossing at speed met on slack (issue 11: s2_n10 seed 3, 3.5 m
    between centres, slack from 22 m, the soft aircraft constraint too late)."""
    closing = 2.0 * params.cruise_speed_mps
    answer_s = response.lag_s + params.sample_period_s
    return closing * answer_s + closing * closing / (4.0 * response.accel_limit_mps2)


def tuned_for(params: GuidanceParams, response: VelocityResponse) -> GuidanceParams:
    """The guidance's vehicle model made the vehicle's: the MPC predicts its velocity loop
    (first-order, `lag_s`) and plans no harder acceleration, along or across the path, nor a
    higher speed than the vehicle flies; the field's gains are scaled to the lag
    (`field_gain_scale`); its heading inertia is cut (`LAGGING_INERTIA_SHARE`) and held to its
    last demand, not to its lagging heading (`GuidanceParams.heading_inertia_reference`); its
    neighbours turn it sideways but not back (`LAGGING_BACKWARD_SHARE`; near the target they
    do, `GuidanceParams.backward_pull_full_within_m`); bodies
    become threats from where it can still stop (`threat_distance_m`). The mission's own bounds
    stay where they are tighter; the cruise speed is kept (a vehicle slower than the mission's
    cruise is the mission's problem, not something to hide here)."""
    accel = response.accel_limit_mps2
    scale = field_gain_scale(response.lag_s)
    lagging = response.lag_s > 0.0
    return dataclasses.replace(
        params,
        k_repulsive=params.k_repulsive * scale,
        k_attractive=params.k_attractive * scale,
        heading_inertia=params.heading_inertia * (LAGGING_INERTIA_SHARE if lagging else 1.0),
        heading_inertia_reference="demand" if lagging else params.heading_inertia_reference,
        swarm_backward_share=(
            min(params.swarm_backward_share, LAGGING_BACKWARD_SHARE)
            if lagging
            else params.swarm_backward_share
        ),
        safety_distance_m=max(params.safety_distance_m, threat_distance_m(params, response)),
        velocity_lag_s=response.lag_s,
        accel_tangential_max_mps2=min(params.accel_tangential_max_mps2, accel),
        accel_tangential_min_mps2=max(params.accel_tangential_min_mps2, -accel),
        accel_normal_max_mps2=min(params.accel_normal_max_mps2, accel),
        accel_normal_min_mps2=max(params.accel_normal_min_mps2, -accel),
        speed_max_mps=max(
            min(params.speed_max_mps, response.speed_max_mps), params.cruise_speed_mps
        ),
    )
