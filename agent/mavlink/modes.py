"""Flight modes of the autopilots the swarm flies: ArduPilot Copter's custom-mode numbers, PX4's
custom_mode encoding (px4_custom_mode.h) and how its commander reads DO_SET_MODE, and the four
modes the agent uses by meaning (`FlightMode`) mapped onto both. The agent, the SITL's autopilot
personalities and the ground station all name modes through this one module."""

from __future__ import annotations

import enum
from enum import IntEnum

from pymavlink import mavutil

from agent.mavlink.codec import Message, dialect


class CopterMode(IntEnum):
    """ArduPilot Copter custom-mode numbers of the modes the SITL flies."""

    STABILIZE = 0
    ALT_HOLD = 2
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


# PX4 main modes and AUTO sub-modes (px4_custom_mode.h).
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER = 1, 2, 3
PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 4, 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class Px4Mode(IntEnum):
    """PX4 custom_mode values of the modes the SITL flies."""

    MANUAL = px4_custom_mode(PX4_MAIN_MANUAL)
    ALTCTL = px4_custom_mode(PX4_MAIN_ALTCTL)
    POSCTL = px4_custom_mode(PX4_MAIN_POSCTL)
    AUTO_TAKEOFF = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_TAKEOFF)
    AUTO_LOITER = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LOITER)
    AUTO_MISSION = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_MISSION)
    AUTO_RTL = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_RTL)
    AUTO_LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_AUTO_LAND)
    ACRO = px4_custom_mode(PX4_MAIN_ACRO)
    OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
    STABILIZED = px4_custom_mode(PX4_MAIN_STABILIZED)


PX4_MANUAL_MODES = frozenset(
    {Px4Mode.MANUAL, Px4Mode.ALTCTL, Px4Mode.POSCTL, Px4Mode.ACRO, Px4Mode.STABILIZED}
)
PX4_AUTO_MODES = frozenset(
    {Px4Mode.AUTO_TAKEOFF, Px4Mode.AUTO_LOITER, Px4Mode.AUTO_MISSION, Px4Mode.AUTO_RTL,
     Px4Mode.AUTO_LAND}
)  # fmt: skip
PX4_NEEDS_POSITION = PX4_AUTO_MODES | {Px4Mode.POSCTL, Px4Mode.OFFBOARD}
PX4_NO_ARMING = frozenset({Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND})  # "mode prevents arming"
_PX4_MAIN = {
    PX4_MAIN_MANUAL: Px4Mode.MANUAL,
    PX4_MAIN_ALTCTL: Px4Mode.ALTCTL,
    PX4_MAIN_POSCTL: Px4Mode.POSCTL,  # either POSCTL sub-mode (normal, slow)
    PX4_MAIN_ACRO: Px4Mode.ACRO,
    PX4_MAIN_OFFBOARD: Px4Mode.OFFBOARD,
    PX4_MAIN_STABILIZED: Px4Mode.STABILIZED,
}
_PX4_AUTO = {
    0: Px4Mode.AUTO_MISSION,  # AUTO without a sub-mode means the mission
    PX4_AUTO_TAKEOFF: Px4Mode.AUTO_TAKEOFF,
    PX4_AUTO_LOITER: Px4Mode.AUTO_LOITER,
    PX4_AUTO_MISSION: Px4Mode.AUTO_MISSION,
    PX4_AUTO_RTL: Px4Mode.AUTO_RTL,
    PX4_AUTO_LAND: Px4Mode.AUTO_LAND,
}


def px4_requested_mode(base_mode: int, main: int, sub: int) -> tuple[Px4Mode | None, bool]:
    """(mode, valid) of MAV_CMD_DO_SET_MODE's params as PX4's commander reads them. An unknown
    AUTO sub-mode is invalid (refused); an unknown main mode names no mode, which PX4 acks as
    ACCEPTED without a change. Without the custom-mode flag the base-mode flags pick the mode."""
    f = dialect
    if not base_mode & f.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if base_mode & f.MAV_MODE_FLAG_AUTO_ENABLED:
            return Px4Mode.AUTO_MISSION, True
        if not base_mode & f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
            return None, True
        if base_mode & f.MAV_MODE_FLAG_GUIDED_ENABLED:
            return Px4Mode.POSCTL, True
        if base_mode & f.MAV_MODE_FLAG_STABILIZE_ENABLED:
            return Px4Mode.STABILIZED, True
        return Px4Mode.MANUAL, True
    if main == PX4_MAIN_AUTO:
        mode = _PX4_AUTO.get(sub)
        return mode, mode is not None
    return _PX4_MAIN.get(main), True


class Autopilot(enum.Enum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"


class FlightMode(enum.Enum):
    """The modes the agent uses, by meaning; `custom_mode` maps them per autopilot."""

    GUIDED = "guided"  # ArduPilot GUIDED / PX4 OFFBOARD
    HOLD = "hold"  # ArduPilot LOITER / PX4 AUTO.LOITER ("Hold")
    RTL = "rtl"
    LAND = "land"


_ARDUPILOT_MODES = {
    FlightMode.GUIDED: CopterMode.GUIDED,
    FlightMode.HOLD: CopterMode.LOITER,
    FlightMode.RTL: CopterMode.RTL,
    FlightMode.LAND: CopterMode.LAND,
}
_PX4_MODES = {
    FlightMode.GUIDED: (PX4_MAIN_OFFBOARD, 0),
    FlightMode.HOLD: (PX4_MAIN_AUTO, PX4_AUTO_LOITER),
    FlightMode.RTL: (PX4_MAIN_AUTO, PX4_AUTO_RTL),
    FlightMode.LAND: (PX4_MAIN_AUTO, PX4_AUTO_LAND),
}


def autopilot_of(heartbeat: Message) -> Autopilot | None:
    kind = int(heartbeat.autopilot)
    if kind == dialect.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Autopilot.ARDUPILOT
    if kind == dialect.MAV_AUTOPILOT_PX4:
        return Autopilot.PX4
    return None


def custom_mode(autopilot: Autopilot, mode: FlightMode) -> int:
    """The HEARTBEAT custom_mode of a mode on an autopilot."""
    if autopilot is Autopilot.ARDUPILOT:
        return int(_ARDUPILOT_MODES[mode])
    return px4_custom_mode(*_PX4_MODES[mode])


# custom_mode -> name, per autopilot (built once: every published state names its mode).
_MODE_NAMES: dict[Autopilot, dict[int, str]] = {
    autopilot: {custom_mode(autopilot, m): m.value.upper() for m in FlightMode}
    for autopilot in Autopilot
}
_MODE_NAMES[Autopilot.ARDUPILOT].update(mavutil.mode_mapping_bynumber(dialect.MAV_TYPE_QUADROTOR))


def mode_label(autopilot: Autopilot | None, number: int) -> str:
    """The name of a HEARTBEAT custom_mode: ArduPilot Copter's own names, PX4's by meaning
    (GUIDED for OFFBOARD, HOLD, ...), else the number."""
    names = _MODE_NAMES.get(autopilot) if autopilot is not None else None
    return names.get(number, str(number)) if names is not None else str(number)


def set_mode_params(autopilot: Autopilot, mode: FlightMode) -> tuple[float, ...]:
    """MAV_CMD_DO_SET_MODE params: base mode flag, custom (main) mode, PX4 sub mode."""
    flag = float(dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot is Autopilot.ARDUPILOT:
        return (flag, float(_ARDUPILOT_MODES[mode]), 0.0)
    main, sub = _PX4_MODES[mode]
    return (flag, float(main), float(sub))


def mode_name(heartbeat: Message) -> str:
    """The flight mode a HEARTBEAT reports (see `mode_label`)."""
    return mode_label(autopilot_of(heartbeat), int(heartbeat.custom_mode))
