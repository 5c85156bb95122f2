"""Guidance parameters: Table 1 of the paper plus the choices the paper leaves open.

One frozen dataclass, a docstring per field, built from TOML tables with every key checked, so a
typo or a wrong type is refused with a message that names it.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

SolverName = Literal["osqp", "daqp", "daqp-miqp"]


class ConfigError(ValueError):
    """A configuration value or key was refused; the message names it."""


MAX_SETPOINT_HOLD_S = 60.0
"""Longest setpoint hold accepted (ArduCopter's GUID_TIMEOUT range)."""
MAX_ACTUATION_DELAY_S = 2.0
"""Longest delay from a state measured to its setpoint acting that is taken as meant (ten
periods at 5 Hz); beyond it a link is broken, not slow."""
MAX_HORIZON_STEPS = 100
"""Longest MPC horizon taken (the paper flies 10; 100 steps is already a QP of thousands)."""
MIN_SAMPLE_PERIOD_S = 0.02
MAX_SAMPLE_PERIOD_S = 2.0
"""The guidance tick: at most 50 Hz (the loop counts whole milliseconds), at least 0.5 Hz."""
MAX_POLYGON_SIDES = 64
MAX_THREATS = 64
"""Threats constrained in one MPC at most (the paper's 3 by default)."""
MAX_SOLVER_ITER = 100_000


@dataclass(frozen=True)
class GuidanceParams:
    """Everything one agent's guidance stack needs besides the mission geometry."""

    # --- Table 1 ---
    cruise_speed_mps: float = 5.0
    """Reference cruise speed V_c."""
    speed_min_mps: float = 3.0
    """Minimum speed V_min (eq. 16)."""
    speed_max_mps: float = 10.0
    """Maximum speed V_max (eq. 16)."""
    accel_normal_min_mps2: float = -5.0
    """Lowest acceleration normal to the path (eq. 19)."""
    accel_normal_max_mps2: float = 5.0
    """Highest acceleration normal to the path (eq. 19)."""
    accel_tangential_min_mps2: float = -10.0
    """Lowest acceleration along the path (eq. 19)."""
    accel_tangential_max_mps2: float = 10.0
    """Highest acceleration along the path (eq. 19)."""
    safety_distance_m: float = 15.0
    """d_safety: edge-to-edge distance under which a body becomes a threat (eq. 23)."""
    aircraft_radius_m: float = 5.0
    """Equivalent radius of every aircraft, r_i."""
    desired_distance_m: float = 40.0
    """Desired mutual distance d_bar of the triangular mesh."""
    q_weights: tuple[float, float, float, float] = (10.0, 10.0, 10.0, 10.0)
    """Diagonal of Q, tracking weight on (x, y, v_x, v_y) (eq. 15)."""
    r_weights: tuple[float, float] = (1.0, 1.0)
    """Diagonal of R, effort weight on (a_x, a_y) (eq. 15)."""
    horizon_steps: int = 10
    """Prediction horizon n_p."""
    control_steps: int = 5
    """Control horizon n_c; the last move is held to the end of the prediction horizon."""

    # --- choices the paper leaves open (justified in the README) ---
    sample_period_s: float = 0.2
    """Guidance sampling period Delta t."""
    k_repulsive: float = 3.0
    """k_1 of eq. 5: repulsion from neighbours closer than d_bar."""
    k_attractive: float = 3.0
    """k_2 of eq. 5: attraction to neighbours farther than d_bar."""
    k_target: float = 0.1
    """k_Target of eq. 7: pull towards the target; small beside k_1 or the swarm shrinks."""
    k_speed: float = 0.5
    """k_V of eq. 9: speed correction from neighbours ahead and behind."""
    ahead_blend_deg: float = 90.0
    """Half-width of the ramp that smooths the ahead/behind operator of eq. 6 around the beam;
    0 is the paper's step (which makes a neighbour abeam flip the demand every tick)."""
    swarm_backward_share: float = 1.0
    """The share eq. 8 keeps of the swarm term's pull against the own heading (the ahead-weighted
    sum of eq. 7, where it points backwards). 1 is the paper's field. Below 1 the neighbours still
    turn the vehicle sideways, but less (0: never) back: along the track the spacing is then eq.
    9's to keep (slow down behind a neighbour too close ahead or ahead of neighbours too far
    behind). A vehicle that cannot stop (V >= V_min) and is pulled back flies a loop at its
    turn-rate limit; a lagging one falls 50-100 m behind the mesh doing so, and the mesh waits
    (`agent.vehicle.tuned_for` takes 0 for it)."""
    backward_pull_full_within_m: float = 120.0
    """Within this distance of the mission's target (3 d_bar: about the span of an arriving mesh
    of ten) the swarm term keeps its whole backward pull, whatever swarm_backward_share says.
    There a loop costs little (the mission ends), and the push from a neighbour too close ahead
    is what holds the arriving mesh open against the target term, which draws every vehicle to
    one point (cut there too, lagging meshes closed to 35.8 m; kept only within 80 m, a
    straggler looping 110-140 m out arrived 40 m behind). 0: the share applies everywhere."""
    heading_inertia: float = 1.0
    """c: eq. 8 takes the direction of Gamma_i + c h_i, h_i the own heading's unit vector. In a
    formed mesh the swarm and target terms of Gamma_i nearly cancel and the direction of the
    small remainder swings from tick to tick (turn-rate command bang-banging at its limits);
    with c the demand stays on the heading there and turns with the field elsewhere, a bounded
    move of the demand for a small move of the inputs. 0 is the paper's eq. 8."""
    heading_inertia_reference: Literal["heading", "demand"] = "heading"
    """The h_i that c weighs: "heading", the own heading; "demand", the heading this vehicle's
    guidance demanded one tick before (a low-pass on the field's direction, with no loop
    through the vehicle). A vehicle that follows its setpoints with a lag lags in heading
    too; c times its heading held each demand back on where it still pointed, turning it later
    still (UAV contacts on the SITL vehicle at every c tried), so `agent.vehicle.tuned_for`
    takes "demand" for it."""
    turn_radius_min_m: float = 0.0
    """Minimum turn radius r_i of eq. 20; 0 disables it (a multicopter can turn in place)."""
    speed_polygon_sides: int = 8
    """n_v: sides of the polygons approximating the speed circles (eqs. 17-18)."""
    lookahead_step: int = 1
    """p*: the reference-trajectory step the look-ahead line r2 passes through (eq. 26)."""
    lookahead_activation_deg: float = 60.0
    """r2 is active while the threat lies within this angle of the heading (eq. 27)."""
    threat_margin_m: float = 2.0
    """Margin added to both radii when a threat circle is inflated for the constraints."""
    max_threats: int = 3
    """Threats constrained at once, nearest first; the paper's choice is 1."""
    velocity_lag_s: float = 0.0
    """Time constant of the vehicle's velocity loop (first order) that the MPC predicts with:
    the moves become accelerations of the velocity setpoint, which the vehicle follows with
    this lag. 0 is the paper's ideal flight control (eq. 13: the acceleration is flown)."""
    actuation_delay_s: float = 0.0  # at most MAX_ACTUATION_DELAY_S
    """Delay from a state measured to the setpoint computed from it taking effect (telemetry
    latency, the link to the autopilot, its loop). The MPC starts from the state predicted that
    far ahead: its own through the velocity-lag model under the setpoint in force (exact up to
    one sample period), the others' at constant velocity. 0: no compensation (the paper)."""
    setpoint_hold_s: float = 0.0  # at most MAX_SETPOINT_HOLD_S
    """How long the obstacle safety layer counts a setpoint as flown before a stop can follow
    it; 0: one sample period. The autopilot's setpoint timeout (ArduCopter's GUID_TIMEOUT,
    PX4's COM_OF_LOSS_T) keeps every setpoint safe should the link to the autopilot be lost
    (it is then flown that long, and the vehicle must still stop short of every obstacle), at
    the price of slower approaches to obstacles."""
    collision_slack_weight: float = 2.0e4
    """Linear penalty per metre of violated collision line r1 (exact-penalty slack)."""
    lookahead_slack_weight: float = 2.0e2
    """Linear penalty per metre of violated look-ahead line r2 (cheaper: it is advisory)."""
    speed_slack_weight: float = 2.0e3
    """Linear penalty per m/s of violated speed polygon."""
    slack_quadratic_weight: float = 1.0e2
    """Quadratic penalty on every slack, keeps the QP strictly convex."""
    solver: SolverName = "daqp"
    """QP back-end: "osqp" (sparse ADMM, the paper's choice) or "daqp" (dense active set) on the
    convex formulation, or "daqp-miqp": the exact big-M min-speed polygon (eq. 18) by branch and
    bound."""
    solver_max_iter: int = 4000
    """Iteration cap of the QP solver."""
    solver_eps: float = 1e-3
    """OSQP's absolute and relative tolerance. Its polish step then solves the equality system
    of the active set ADMM found, exactly: a looser stop costs fewer iterations, not accuracy."""

    def __post_init__(self) -> None:
        # Every number finite: a mission from the bus is checked here, and inf or nan would
        # pass the sign checks below and break the QP or the loop's arithmetic later.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if any(isinstance(v, float) and not math.isfinite(v) for v in values):
                raise ConfigError(f"parameter '{f.name}' must be finite, got {value!r}")
        positive = (
            "cruise_speed_mps",
            "speed_max_mps",
            "accel_normal_max_mps2",
            "accel_tangential_max_mps2",
            "safety_distance_m",
            "aircraft_radius_m",
            "desired_distance_m",
            "sample_period_s",
            "k_repulsive",
            "k_attractive",
            "k_target",
            "solver_eps",
        )
        for name in positive:
            _require(getattr(self, name) > 0.0, name, "must be positive")
        non_negative = (
            "speed_min_mps",
            "k_speed",
            "turn_radius_min_m",
            "threat_margin_m",
            "collision_slack_weight",
            "lookahead_slack_weight",
            "speed_slack_weight",
            "slack_quadratic_weight",
            "ahead_blend_deg",
            "swarm_backward_share",
            "backward_pull_full_within_m",
            "heading_inertia",
            "velocity_lag_s",
            "actuation_delay_s",
            "setpoint_hold_s",
        )
        for name in non_negative:
            _require(getattr(self, name) >= 0.0, name, "must not be negative")
        _require(
            self.speed_min_mps < self.speed_max_mps, "speed_min_mps", "must be < speed_max_mps"
        )
        _require(
            self.speed_min_mps <= self.cruise_speed_mps <= self.speed_max_mps,
            "cruise_speed_mps",
            "must lie within [speed_min_mps, speed_max_mps]",
        )
        _require(self.accel_normal_min_mps2 < 0.0, "accel_normal_min_mps2", "must be negative")
        _require(
            self.accel_tangential_min_mps2 < 0.0, "accel_tangential_min_mps2", "must be negative"
        )
        # Upper bounds keep a mission's guidance within what an agent can build and solve each
        # tick (a horizon of 10**6 steps would ask for terabytes): far above any sensible value.
        _require(
            2 <= self.horizon_steps <= MAX_HORIZON_STEPS,
            "horizon_steps",
            f"must lie within [2, {MAX_HORIZON_STEPS}]",
        )
        _require(
            MIN_SAMPLE_PERIOD_S <= self.sample_period_s <= MAX_SAMPLE_PERIOD_S,
            "sample_period_s",
            f"must lie within [{MIN_SAMPLE_PERIOD_S:g}, {MAX_SAMPLE_PERIOD_S:g}] s",
        )
        _require(
            1 <= self.control_steps <= self.horizon_steps,
            "control_steps",
            "must lie within [1, horizon_steps]",
        )
        _require(
            3 <= self.speed_polygon_sides <= MAX_POLYGON_SIDES,
            "speed_polygon_sides",
            f"must lie within [3, {MAX_POLYGON_SIDES}]",
        )
        _require(
            1 <= self.lookahead_step <= self.horizon_steps,
            "lookahead_step",
            "must lie within [1, horizon_steps]",
        )
        _require(
            0.0 < self.lookahead_activation_deg <= 180.0,
            "lookahead_activation_deg",
            "must lie within (0, 180]",
        )
        _require(
            1 <= self.max_threats <= MAX_THREATS,
            "max_threats",
            f"must lie within [1, {MAX_THREATS}]",
        )
        _require(
            self.actuation_delay_s <= MAX_ACTUATION_DELAY_S,
            "actuation_delay_s",
            f"must be at most {MAX_ACTUATION_DELAY_S:g} s",
        )
        _require(
            self.setpoint_hold_s <= MAX_SETPOINT_HOLD_S,
            "setpoint_hold_s",
            f"must be at most {MAX_SETPOINT_HOLD_S:g} s",
        )
        _require(self.ahead_blend_deg <= 90.0, "ahead_blend_deg", "must be at most 90")
        _require(self.swarm_backward_share <= 1.0, "swarm_backward_share", "must be at most 1")
        _require(
            10 <= self.solver_max_iter <= MAX_SOLVER_ITER,
            "solver_max_iter",
            f"must lie within [10, {MAX_SOLVER_ITER}]",
        )
        _require(all(w > 0 for w in self.q_weights), "q_weights", "must all be positive")
        _require(all(w > 0 for w in self.r_weights), "r_weights", "must all be positive")
        _require(
            self.solver in typing.get_args(SolverName),
            "solver",
            "must be one of " + ", ".join(typing.get_args(SolverName)),
        )

    @property
    def inflated_aircraft_radius_m(self) -> float:
        """Radius an aircraft adds to any threat circle it must keep out of."""
        return self.aircraft_radius_m + self.threat_margin_m

    @property
    def lookahead_activation_rad(self) -> float:
        return math.radians(self.lookahead_activation_deg)


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ConfigError(f"parameter '{name}' {message}")


T = TypeVar("T")


def build_dataclass(cls: type[T], table: Mapping[str, Any], where: str) -> T:
    """Build a frozen config dataclass from a TOML table, refusing unknown keys and bad types.

    `where` names the table in error messages (for example "scenario s1_n5.toml [params]").
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where} must be a table")
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - fields)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(repr(k) for k in unknown)}")
    values = {
        key: coerce_value(hints[key], value, f"{where} key '{key}'") for key, value in table.items()
    }
    try:
        return cls(**values)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None


def coerce_value(hint: Any, value: Any, where: str) -> Any:
    """Check one TOML value against a field's type hint, converting ints to floats and lists to
    tuples; raises ConfigError naming `where` on a mismatch."""
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(
                f"{where} must be one of {', '.join(map(repr, allowed))}, got {value!r}"
            )
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce_value(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must have {len(args)} elements, got {len(value)}")
        return tuple(
            coerce_value(a, v, f"{where}[{i}]")
            for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (types.UnionType, typing.Union):
        errors = []
        for option in typing.get_args(hint):
            if option is type(None):
                if value is None:
                    return None
                continue
            try:
                return coerce_value(option, value, where)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if errors else f"{where} has a bad value {value!r}")
    raise TypeError(f"unsupported config type {hint!r} at {where}")
