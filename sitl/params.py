"""The parameters a SITL vehicle serves over the MAVLink parameter protocol.

Each autopilot personality has its own table (`ARDUPILOT`, `PX4`): names and units follow that
autopilot where it has the same parameter (ArduPilot's WPNAV_SPEED in cm/s and GUID_TIMEOUT in s;
PX4's MPC_XY_VEL_MAX in m/s, COM_OF_LOSS_T in s, MIS_TAKEOFF_ALT in m), so a client written
against it reads and sets them unchanged; the model's own knobs carry the SIM_ prefix and SI
units (degrees where the name says DEG) in both. The horizontal velocity loop is set by each
autopilot's own parameters with that autopilot's defaults: ArduCopter's WPNAV_ACCEL, PSC_JERK_XY,
ANGLE_MAX, WPNAV_SPEED and its cascade's PSC_POSXY_P and PSC_VELXY_P/I/D (the loop fitted to the
real firmware's responses); PX4's MPC_ACC_HOR_MAX, MPC_JERK_MAX, MPC_TILTMAX_AIR and
MPC_XY_VEL_MAX (modelled with the same loop and ArduCopter's cascade gains, not measured: PX4's
own MPC_XY_VEL_*_ACC gains are not modelled). The airframe's drag and attitude lag are the
model's (SIM_DRAG, SIM_TAU_ATT).
A set outside the range, non-finite, or breaking a cross-check is refused: the value stays and
PARAM_VALUE echoes it, which is how the protocol says no.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from agent.mavlink.codec import dialect
from agent.vehicle import VehicleLimits
from sitl.dynamics import Gains


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    low: float
    high: float
    doc: str
    read_only: bool = False
    integer: bool = False
    """A whole number (PX4 sends it as INT32, bit for bit in the float field)."""


@dataclass(frozen=True)
class Knob:
    """Where one quantity of the flight envelope lives in a table: SI value = param * scale."""

    name: str
    scale: float = 1.0


@dataclass(frozen=True)
class ParamTable:
    """One autopilot's parameters in protocol order, and which of them set the envelope."""

    specs: tuple[ParamSpec, ...]
    sysid: str
    speed_max: Knob
    accel_max: Knob
    jerk_max: Knob
    lean_max: Knob
    climb_max: Knob
    descent_max: Knob
    cascade: tuple[Knob, Knob, Knob, Knob] | None
    """Where the loop's gains are set (position P, velocity P, I, D); None: not settable, the
    model flies ArduCopter's defaults."""
    bytewise_integers: bool = False
    """How integer parameters travel in PARAM_VALUE / PARAM_SET's float field: PX4 copies the
    int32's bytes (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); False sends every value as
    a REAL32 number, as ArduPilot's float-cast encoding reads."""

    @property
    def param_capability(self) -> int:
        """The MAV_PROTOCOL_CAPABILITY_PARAM_* flag AUTOPILOT_VERSION reports for this encoding."""
        if self.bytewise_integers:
            return int(dialect.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        return int(dialect.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)

    def spec(self, name: str) -> ParamSpec | None:
        return next((s for s in self.specs if s.name == name), None)


def _sim_specs(gains: Gains) -> tuple[ParamSpec, ...]:
    """The model's own knobs, the same under every personality."""
    return (
        ParamSpec(
            "SIM_YAW_DEG", math.degrees(gains.yaw_rate_max_rps), 1, 720, "max yaw rate, deg/s"
        ),
        ParamSpec("SIM_TAU_ATT", gains.tau_attitude_s, 0.01, 2, "airframe's acceleration "
                  "behind its demand (attitude, thrust), s"),
        ParamSpec("SIM_DRAG", gains.drag_per_s, 0, 5, "linear rotor drag, 1/s"),
        ParamSpec("SIM_TAU_ALT", gains.tau_alt_s, 0.05, 10, "altitude loop time constant, s"),
        ParamSpec("SIM_TAU_CLMB", gains.tau_climb_s, 0.05, 10, "climb-rate lag, s"),
        ParamSpec("SIM_TAU_YAW", gains.tau_yaw_s, 0.05, 10, "yaw loop time constant, s"),
        # A fault injector's knobs (after ArduPilot SITL's SIM_GPS1_GLTCH_*, in metres here):
        # the position the vehicle reports jumps by them; it flies on where it truly is.
        ParamSpec("SIM_GPS_GLITCH_E", 0.0, -10000, 10000, "reported position offset east, m"),
        ParamSpec("SIM_GPS_GLITCH_N", 0.0, -10000, 10000, "reported position offset north, m"),
    )  # fmt: skip


def _ardupilot(gains: Gains) -> ParamTable:
    # ArduCopter 4.7's defaults and ranges (its parameter reference)
    specs = (
        ParamSpec("SYSID_THISMAV", 1, 1, 250, "MAVLink system id (read-only here)", True),
        ParamSpec("WPNAV_SPEED", 1000, 20, 5000, "max horizontal speed, cm/s"),
        ParamSpec(
            "WPNAV_ACCEL",
            gains.accel_max_mps2 * 100,
            50,
            5000,
            "horizontal acceleration of guided and auto flight, cm/s/s",
        ),
        ParamSpec("PSC_JERK_XY", gains.jerk_max_mps3, 1, 20, "horizontal jerk, m/s/s/s"),
        ParamSpec("PSC_POSXY_P", gains.pos_p_per_s, 0.5, 2, "position error to velocity, 1/s"),
        ParamSpec("PSC_VELXY_P", gains.vel_p_per_s, 0.1, 6, "velocity loop P, 1/s"),
        ParamSpec("PSC_VELXY_I", gains.vel_i_per_s2, 0.02, 1, "velocity loop I, 1/s/s"),
        ParamSpec("PSC_VELXY_D", gains.vel_d, 0, 1, "velocity loop D"),
        ParamSpec(
            "ANGLE_MAX",
            round(math.degrees(gains.lean_max_rad) * 100),
            1000,
            8000,
            "max lean angle, cdeg",
        ),
        ParamSpec("WPNAV_SPEED_UP", gains.climb_max_mps * 100, 10, 1000, "climb rate, cm/s"),
        ParamSpec("WPNAV_SPEED_DN", gains.descent_max_mps * 100, 10, 500, "descent rate, cm/s"),
        ParamSpec("LAND_SPEED", 50, 30, 200, "final landing descent rate, cm/s"),
        ParamSpec("RTL_ALT", 1500, 0, 800000, "RTL return altitude above home, cm"),
        ParamSpec("GUID_TIMEOUT", 3, 0.1, 60, "stop if no GUIDED setpoint for this long, s"),
        ParamSpec("DISARM_DELAY", 10, 0, 127, "auto-disarm after landed this long, s; 0 off"),
    )
    return ParamTable(
        specs + _sim_specs(gains), "SYSID_THISMAV",
        Knob("WPNAV_SPEED", 0.01), Knob("WPNAV_ACCEL", 0.01), Knob("PSC_JERK_XY"),
        Knob("ANGLE_MAX", math.radians(0.01)), Knob("WPNAV_SPEED_UP", 0.01),
        Knob("WPNAV_SPEED_DN", 0.01),
        cascade=(Knob("PSC_POSXY_P"), Knob("PSC_VELXY_P"), Knob("PSC_VELXY_I"),
                 Knob("PSC_VELXY_D")),
    )  # fmt: skip


def _px4(gains: Gains) -> ParamTable:
    # Values and ranges after PX4's parameter reference (commander, navigator, mc_pos_control);
    # COM_OBL_RC_ACT 6 (terminate) and 7 (disarm), and NAV_RCL_ACT's terminate and disarm, are
    # not emulated, so they are outside the ranges here.
    specs = (
        ParamSpec("MAV_SYS_ID", 1, 1, 250, "MAVLink system id (read-only here)", True, True),
        ParamSpec("MPC_XY_VEL_MAX", 12.0, 0.2, 20, "max horizontal speed, m/s"),
        ParamSpec("MPC_ACC_HOR_MAX", 5.0, 2, 15, "max horizontal accel, m/s/s"),
        ParamSpec("MPC_JERK_MAX", 8.0, 0.5, 500, "max horizontal jerk, m/s/s/s"),
        ParamSpec("MPC_TILTMAX_AIR", 45.0, 20, 89, "max tilt in the air, deg"),
        ParamSpec("MPC_Z_VEL_MAX_UP", gains.climb_max_mps, 0.1, 10, "max climb rate, m/s"),
        ParamSpec("MPC_Z_VEL_MAX_DN", gains.descent_max_mps, 0.1, 5, "max descent rate, m/s"),
        ParamSpec("MPC_TKO_SPEED", 1.5, 0.6, 5, "takeoff climb rate, m/s"),
        ParamSpec("MPC_LAND_SPEED", 0.7, 0.6, 2, "final landing descent rate, m/s"),
        ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0, 1000, "default and least takeoff altitude, m"),
        ParamSpec("RTL_RETURN_ALT", 60, 0, 1000, "RTL return altitude above home, m"),
        ParamSpec("COM_OF_LOSS_T", 1.0, 0, 60, "offboard setpoint loss timeout, s"),
        ParamSpec("COM_OBL_RC_ACT", 0, 0, 5, "offboard loss: 0-2 manual (no RC: NAV_RCL_ACT) "
                  "3 return 4 land 5 hold", integer=True),
        ParamSpec("NAV_RCL_ACT", 2, 1, 3, "manual control loss: 1 hold 2 return 3 land",
                  integer=True),
        ParamSpec("COM_FAIL_ACT_T", 5.0, 0, 25, "failsafe: hold this long before the action "
                  "(the pilot may take over), s; 0 act at once"),
        ParamSpec("COM_DISARM_LAND", 2.0, -1, 20, "auto-disarm after landing, s; <= 0 off"),
        ParamSpec("COM_DISARM_PRFLT", 10.0, -1, 60, "auto-disarm if no takeoff, s; <= 0 off"),
    )  # fmt: skip
    return ParamTable(
        specs + _sim_specs(gains), "MAV_SYS_ID",
        Knob("MPC_XY_VEL_MAX"), Knob("MPC_ACC_HOR_MAX"), Knob("MPC_JERK_MAX"),
        Knob("MPC_TILTMAX_AIR", math.radians(1.0)), Knob("MPC_Z_VEL_MAX_UP"),
        Knob("MPC_Z_VEL_MAX_DN"), cascade=None, bytewise_integers=True,
    )  # fmt: skip


ARDUPILOT: ParamTable = _ardupilot(Gains())
PX4: ParamTable = _px4(Gains())
SPECS: tuple[ParamSpec, ...] = ARDUPILOT.specs
"""ArduPilot's table, the default personality's."""


class ParamError(ValueError):
    """A parameter set was refused; the message says why."""


def int_as_float_bits(value: int) -> float:
    """The float whose bytes are the int32 `value` (PX4's bytewise parameter encoding)."""
    as_float: float = struct.unpack("<f", struct.pack("<i", value))[0]
    return as_float


def float_bits_as_int(value: float) -> int:
    """The int32 whose bytes are the float `value` (the inverse of `int_as_float_bits`)."""
    as_int: int = struct.unpack("<i", struct.pack("<f", value))[0]
    return as_int


class ParamStore:
    """One vehicle's parameter values, in protocol order."""

    def __init__(
        self,
        system_id: int,
        overrides: Mapping[str, float] | None = None,
        table: ParamTable = ARDUPILOT,
    ) -> None:
        self.table = table
        self._values: dict[str, float] = {s.name: float(s.default) for s in table.specs}
        self._values[table.sysid] = float(system_id)
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(self.table.specs)

    def __iter__(self) -> Iterator[tuple[int, str, float]]:
        for index, spec in enumerate(self.table.specs):
            yield index, spec.name, self._values[spec.name]

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def index_of(self, name: str) -> int | None:
        for index, spec in enumerate(self.table.specs):
            if spec.name == name:
                return index
        return None

    def name_at(self, index: int) -> str | None:
        specs = self.table.specs
        return specs[index].name if 0 <= index < len(specs) else None

    def wire_value(self, name: str) -> tuple[float, int]:
        """(param_value, param_type) of the PARAM_VALUE of a known parameter."""
        spec, value = self._spec_of(name), self._values[name]
        if spec.integer and self.table.bytewise_integers:
            return int_as_float_bits(round(value)), int(dialect.MAV_PARAM_TYPE_INT32)
        return value, int(dialect.MAV_PARAM_TYPE_REAL32)

    def set_from_wire(self, name: str, param_value: float) -> None:
        """`set` from a PARAM_SET's float field. With bytewise integers it holds the int's
        bytes whatever param_type says, as PX4 copies them: a client that sends 3.0 as a REAL32
        sets 1077936128 (refused here as out of range), as on the real thing."""
        spec = self._spec_of(name)
        if spec.integer and self.table.bytewise_integers:
            self.set(name, float(float_bits_as_int(param_value)))
        else:
            self.set(name, param_value)

    def _spec_of(self, name: str) -> ParamSpec:
        spec = self.table.spec(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        return spec

    def set(self, name: str, value: float) -> None:
        """Set one value or raise ParamError, leaving every value unchanged."""
        spec = self._spec_of(name)
        if spec.read_only:
            raise ParamError(f"{name} is read-only")
        if not math.isfinite(value) or not spec.low <= value <= spec.high:
            raise ParamError(f"{name}={value} outside [{spec.low}, {spec.high}]")
        if spec.integer and value != round(value):
            raise ParamError(f"{name} takes whole numbers, got {value}")
        trial = dict(self._values)
        trial[name] = float(value)
        try:
            _limits_from(self.table, trial)
            _gains_from(self.table, trial)
        except ValueError as exc:
            raise ParamError(f"{name}={value} refused: {exc}") from exc
        self._values = trial

    def limits(self) -> VehicleLimits:
        return _limits_from(self.table, self._values)

    def speed_max_mps(self) -> float:
        """The horizontal speed limit, without building the whole VehicleLimits."""
        return _si(self.table.speed_max, self._values)

    def gains(self) -> Gains:
        return _gains_from(self.table, self._values)


def _si(knob: Knob, v: Mapping[str, float]) -> float:
    return v[knob.name] * knob.scale


def _limits_from(table: ParamTable, v: Mapping[str, float]) -> VehicleLimits:
    """The SITL flies its velocity loop (`Gains`); of these limits it reads the speed."""
    accel = _si(table.accel_max, v)
    return VehicleLimits(
        speed_max_mps=_si(table.speed_max, v), accel_min_mps2=-accel, accel_max_mps2=accel
    )


def _cascade_from(table: ParamTable, v: Mapping[str, float]) -> dict[str, float]:
    if table.cascade is None:
        return {}
    names = ("pos_p_per_s", "vel_p_per_s", "vel_i_per_s2", "vel_d")
    return {name: _si(knob, v) for name, knob in zip(names, table.cascade, strict=True)}


def _gains_from(table: ParamTable, v: Mapping[str, float]) -> Gains:
    return Gains(
        accel_max_mps2=_si(table.accel_max, v),
        jerk_max_mps3=_si(table.jerk_max, v),
        lean_max_rad=_si(table.lean_max, v),
        **_cascade_from(table, v),
        drag_per_s=v["SIM_DRAG"],
        tau_attitude_s=v["SIM_TAU_ATT"],
        tau_alt_s=v["SIM_TAU_ALT"],
        tau_climb_s=v["SIM_TAU_CLMB"],
        tau_yaw_s=v["SIM_TAU_YAW"],
        climb_max_mps=_si(table.climb_max, v),
        descent_max_mps=_si(table.descent_max, v),
        yaw_rate_max_rps=math.radians(v["SIM_YAW_DEG"]),
    )
