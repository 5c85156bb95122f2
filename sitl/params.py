"""The parameters a SITL vehicle serves over the MAVLink parameter protocol.

Names and units follow ArduPilot Copter where it has the same parameter (WPNAV_SPEED in cm/s,
GUID_TIMEOUT in s, ...), so a client written against ArduPilot reads and sets them unchanged;
the model's own knobs carry the SIM_ prefix and SI units (degrees where the name says DEG).
A set outside the range, non-finite, or breaking a cross-check is refused: the value stays and
PARAM_VALUE echoes it, which is how the protocol says no.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

from sitl.dynamics import Gains
from sitl.model import VehicleLimits


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    low: float
    high: float
    doc: str
    read_only: bool = False


def _specs(limits: VehicleLimits, gains: Gains) -> tuple[ParamSpec, ...]:
    return (
        ParamSpec("SYSID_THISMAV", 1, 1, 250, "MAVLink system id (read-only here)", True),
        ParamSpec("WPNAV_SPEED", limits.speed_max_mps * 100, 20, 5000, "max speed, cm/s"),
        ParamSpec("WPNAV_ACCEL", limits.accel_max_mps2 * 100, 50, 5000, "max accel, cm/s/s"),
        ParamSpec("WPNAV_SPEED_UP", gains.climb_max_mps * 100, 10, 1000, "climb rate, cm/s"),
        ParamSpec("WPNAV_SPEED_DN", gains.descent_max_mps * 100, 10, 500, "descent rate, cm/s"),
        ParamSpec("LAND_SPEED", 50, 30, 200, "final landing descent rate, cm/s"),
        ParamSpec("RTL_ALT", 1500, 0, 800000, "RTL return altitude above home, cm"),
        ParamSpec("GUID_TIMEOUT", 3, 0.1, 60, "stop if no GUIDED setpoint for this long, s"),
        ParamSpec("DISARM_DELAY", 10, 0, 127, "auto-disarm after landed this long, s; 0 off"),
        ParamSpec("SIM_SPD_MIN", limits.speed_min_mps, 0, 20, "min horizontal speed, m/s"),
        ParamSpec("SIM_LAT_ACC", limits.lateral_accel_max_mps2, 0.1, 50, "max lateral accel"),
        ParamSpec(
            "SIM_TURN_DEG", math.degrees(limits.turn_rate_max_rps), 1, 720, "max turn, deg/s"
        ),
        ParamSpec(
            "SIM_YAW_DEG", math.degrees(gains.yaw_rate_max_rps), 1, 720, "max yaw rate, deg/s"
        ),
        ParamSpec("SIM_TAU_SPD", gains.tau_speed_s, 0.05, 10, "speed loop time constant, s"),
        ParamSpec("SIM_TAU_CRS", gains.tau_course_s, 0.05, 10, "course loop time constant, s"),
        ParamSpec("SIM_TAU_ALT", gains.tau_alt_s, 0.05, 10, "altitude loop time constant, s"),
        ParamSpec("SIM_TAU_CLMB", gains.tau_climb_s, 0.05, 10, "climb-rate lag, s"),
        ParamSpec("SIM_TAU_YAW", gains.tau_yaw_s, 0.05, 10, "yaw loop time constant, s"),
        ParamSpec("SIM_SNAP_SPD", gains.snap_speed_mps, 0.01, 5, "below it course jumps, m/s"),
    )


SPECS: tuple[ParamSpec, ...] = _specs(VehicleLimits(), Gains())
_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in SPECS}


class ParamError(ValueError):
    """A parameter set was refused; the message says why."""


class ParamStore:
    """One vehicle's parameter values, in protocol order."""

    def __init__(self, system_id: int, overrides: Mapping[str, float] | None = None) -> None:
        self._values: dict[str, float] = {s.name: float(s.default) for s in SPECS}
        self._values["SYSID_THISMAV"] = float(system_id)
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __len__(self) -> int:
        return len(SPECS)

    def __iter__(self) -> Iterator[tuple[int, str, float]]:
        for index, spec in enumerate(SPECS):
            yield index, spec.name, self._values[spec.name]

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def index_of(self, name: str) -> int | None:
        for index, spec in enumerate(SPECS):
            if spec.name == name:
                return index
        return None

    def name_at(self, index: int) -> str | None:
        return SPECS[index].name if 0 <= index < len(SPECS) else None

    def set(self, name: str, value: float) -> None:
        """Set one value or raise ParamError, leaving every value unchanged."""
        spec = _BY_NAME.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        if spec.read_only:
            raise ParamError(f"{name} is read-only")
        if not math.isfinite(value) or not spec.low <= value <= spec.high:
            raise ParamError(f"{name}={value} outside [{spec.low}, {spec.high}]")
        trial = dict(self._values)
        trial[name] = float(value)
        try:
            _limits_from(trial)
            _gains_from(trial)
        except ValueError as exc:
            raise ParamError(f"{name}={value} refused: {exc}") from exc
        self._values = trial

    def limits(self) -> VehicleLimits:
        return _limits_from(self._values)

    def gains(self) -> Gains:
        return _gains_from(self._values)


def _limits_from(v: Mapping[str, float]) -> VehicleLimits:
    accel = v["WPNAV_ACCEL"] / 100.0
    return VehicleLimits(
        speed_min_mps=v["SIM_SPD_MIN"],
        speed_max_mps=v["WPNAV_SPEED"] / 100.0,
        accel_min_mps2=-accel,
        accel_max_mps2=accel,
        lateral_accel_max_mps2=v["SIM_LAT_ACC"],
        turn_rate_max_rps=math.radians(v["SIM_TURN_DEG"]),
    )


def _gains_from(v: Mapping[str, float]) -> Gains:
    return Gains(
        tau_speed_s=v["SIM_TAU_SPD"],
        tau_course_s=v["SIM_TAU_CRS"],
        tau_alt_s=v["SIM_TAU_ALT"],
        tau_climb_s=v["SIM_TAU_CLMB"],
        tau_yaw_s=v["SIM_TAU_YAW"],
        snap_speed_mps=v["SIM_SNAP_SPD"],
        climb_max_mps=v["WPNAV_SPEED_UP"] / 100.0,
        descent_max_mps=v["WPNAV_SPEED_DN"] / 100.0,
        yaw_rate_max_rps=math.radians(v["SIM_YAW_DEG"]),
    )
