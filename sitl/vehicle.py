"""Simulated multicopter autopilots: flight modes, arming, setpoints, parameters, streams.

Pure: decoded MAVLink messages and the vehicle's kinematic snapshot go in with the simulated time;
replies and one tick's closed-loop command come out. No sockets, no clocks (see `sitl.fleet`).
`VehicleBase` is what every personality shares: telemetry streams, setpoint parsing and the
closed-loop flight of a setpoint, hold, return and land, the parameter protocol and the
housekeeping messages. Each personality behaves like its autopilot where a client can tell:

- `Vehicle` (ArduPilot Copter): Copter's custom-mode numbers, COMMAND_ACK result codes,
  GUIDED's 3 s velocity timeout (GUID_TIMEOUT), LAND disarming on touch-down, auto-disarm on the
  ground after DISARM_DELAY, and a pre-arm/EKF wait (`ready_after_s`) that refuses arming and
  position modes with MAV_RESULT_FAILED.
- `Px4Vehicle` (PX4 multicopter): custom_mode = main_mode << 16 | sub_mode << 24
  (px4_custom_mode.h), booting in Hold (AUTO.LOITER); OFFBOARD only while setpoints arrive
  within COM_OF_LOSS_T, and left for the COM_OBL_RC_ACT failsafe when they stop (after
  COM_FAIL_ACT_T in Hold, as PX4 gives a pilot time to take over); NAV_TAKEOFF to
  an AMSL altitude (at least MIS_TAKEOFF_ALT) in AUTO.TAKEOFF, then Hold; auto-disarm
  COM_DISARM_PRFLT after arming without a takeoff and COM_DISARM_LAND after landing; refusals
  acked TEMPORARILY_REJECTED, as PX4's commander does.

Simplifications: roll and pitch are only the tilt that makes the horizontal acceleration; there
are no pilot sticks, so manual modes in the air hold position (ArduPilot's STABILIZE and
ALT_HOLD; PX4 refuses to arm in its manual modes without manual control, and so does this);
hold-like modes brake and hold where they stop; message rates are per vehicle, not per link.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar

from agent import frames
from sitl import dynamics, telemetry
from sitl.dynamics import Snapshot
from sitl.mav import Message, dialect
from sitl.params import (
    ARDUPILOT,
    PX4,
    ParamError,
    ParamStore,
    ParamTable,
)


class Mode(IntEnum):
    """ArduPilot Copter custom-mode numbers of the modes this vehicle flies."""

    STABILIZE = 0
    ALT_HOLD = 2
    GUIDED = 4
    LOITER = 5
    RTL = 6
    LAND = 9
    POSHOLD = 16
    BRAKE = 17


NEEDS_POSITION = frozenset({Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.POSHOLD, Mode.BRAKE})
ARMABLE = frozenset({Mode.STABILIZE, Mode.ALT_HOLD, Mode.GUIDED, Mode.LOITER, Mode.POSHOLD})
USER_TAKEOFF = frozenset({Mode.GUIDED, Mode.LOITER, Mode.ALT_HOLD, Mode.POSHOLD})
GUIDED_LIKE = frozenset({Mode.GUIDED, Mode.LOITER, Mode.RTL, Mode.POSHOLD, Mode.BRAKE})

# PX4 main modes and AUTO sub-modes (px4_custom_mode.h).
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER = 1, 2, 3
PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 4, 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in byte 2, sub mode in byte 3."""
    return (main << 16) | (sub << 24)


class Px4Mode(IntEnum):
    """PX4 custom_mode values of the modes this vehicle flies."""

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
# COM_OBL_RC_ACT / NAV_RCL_ACT values that name an automatic mode.
_PX4_OFFBOARD_LOSS = {3: Px4Mode.AUTO_RTL, 4: Px4Mode.AUTO_LAND, 5: Px4Mode.AUTO_LOITER}
_PX4_MANUAL_LOSS = {1: Px4Mode.AUTO_LOITER, 2: Px4Mode.AUTO_RTL, 3: Px4Mode.AUTO_LAND}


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


FORCE_DISARM_MAGIC = 21196.0  # COMPONENT_ARM_DISARM param2 that forces a disarm in flight
ACCEPTED = dialect.MAV_RESULT_ACCEPTED
DENIED = dialect.MAV_RESULT_DENIED
UNSUPPORTED = dialect.MAV_RESULT_UNSUPPORTED
FAILED = dialect.MAV_RESULT_FAILED
TEMPORARILY_REJECTED = dialect.MAV_RESULT_TEMPORARILY_REJECTED

# Sanity bounds on setpoints; beyond them a setpoint is refused as absurd.
MAX_SETPOINT_SPEED_MPS = 100.0
MAX_SETPOINT_RANGE_M = 100_000.0
MAX_SETPOINT_ALT_M = 10_000.0
MIN_SETPOINT_ALT_M = -1_000.0
MAX_SETPOINT_YAW_RATE_RPS = 20.0
MAX_TAKEOFF_ALT_M = 1_000.0
MAX_INTERVAL_US = 2**31 - 1  # MESSAGE_INTERVAL's int32 field

POSITION_TAU_S = 1.0  # position loop: commanded speed = distance / tau, capped
LAND_FAST_ABOVE_M = 10.0  # above it landing descends at the descent limit (ArduPilot, PX4 alike)
CLIMB_HOLD_EPS_MPS = 1e-3  # a commanded climb rate this small means "hold altitude"
STREAM_PERIOD_MAX_S = 1.0  # setpoints closer than this in time are a stream (_store_setpoint)
TARGET_REACHED_M = 0.1  # a takeoff is done this close below its altitude

_LOCAL_FRAMES = frozenset(
    {
        dialect.MAV_FRAME_LOCAL_NED,
        dialect.MAV_FRAME_LOCAL_OFFSET_NED,
        dialect.MAV_FRAME_BODY_NED,
        dialect.MAV_FRAME_BODY_OFFSET_NED,
    }
)
_PX4_LOCAL_FRAMES = frozenset({dialect.MAV_FRAME_LOCAL_NED, dialect.MAV_FRAME_BODY_NED})
_BODY_FRAMES = frozenset({dialect.MAV_FRAME_BODY_NED, dialect.MAV_FRAME_BODY_OFFSET_NED})
_GLOBAL_AMSL_FRAMES = frozenset({dialect.MAV_FRAME_GLOBAL, dialect.MAV_FRAME_GLOBAL_INT})
_GLOBAL_REL_FRAMES = frozenset(
    {dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT, dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload) opcodes and errors used to refuse it.
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_TERMINATE, _FTP_RESET = 1, 2
_FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 7, 10
_FTP_FILE_OPS = frozenset({3, 4, 5, 6, 7})  # list, open ro, read, create, write


CommandRow = tuple[float, float, float, float, float, float, float, bool]
"""One tick's command: vel east, vel north, course-rate ff, alt target, climb rate,
yaw target, yaw rate (mission convention; NaN target = none), motors on."""

_NAN = math.nan
_MOTORS_OFF: CommandRow = (0.0, 0.0, 0.0, _NAN, 0.0, _NAN, 0.0, False)


@dataclass
class Setpoint:
    """The latest accepted setpoint, converted to the mission convention about home."""

    position: tuple[float, float, float] | None
    velocity: tuple[float, float, float] | None
    yaw: float | None
    yaw_rate: float | None
    received_s: float
    echo: telemetry.TargetEcho
    period_s: float = 0.0
    """Time since the previous setpoint when they form a stream (<= 1 s apart), else 0."""
    course_rate: float = 0.0
    """Turn rate of the horizontal velocity setpoint over the stream (rad/s, CCW)."""


@dataclass
class Outbox:
    """Replies to one message: to its sender only, or to every client."""

    to_sender: list[Message] = field(default_factory=list)
    to_all: list[Message] = field(default_factory=list)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _statustext(severity: int, text: str) -> Message:
    return dialect.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace"))


class VehicleBase:
    """What every simulated autopilot (system id, component 1) shares; a personality subclass
    supplies its modes, arming, takeoff and the hooks below."""

    AUTOPILOT: ClassVar[int]
    """HEARTBEAT autopilot (MAV_AUTOPILOT_*)."""
    FLIGHT_SW_VERSION: ClassVar[int]
    PARAMS: ClassVar[ParamTable]
    DEFAULT_RATES_HZ: ClassVar[Mapping[int, float]]
    LOCAL_FRAMES: ClassVar[frozenset[int]]
    """SET_POSITION_TARGET_LOCAL_NED frames it flies."""
    REFUSED: ClassVar[int]
    """COMMAND_ACK result of a command the present state refuses."""
    COMMAND_LONG_ALT_FRAME: ClassVar[int]
    """How a COMMAND_LONG altitude (takeoff param7) is read."""
    LAND_MODE: ClassVar[int]
    RTL_MODE: ClassVar[int]
    NAN_IS_UNSET: ClassVar[bool]
    """A NaN in an optional command param means 'not given' (PX4, and MAVSDK talking to it)
    rather than a malformed command (ArduPilot)."""
    BOOT_MODE: ClassVar[IntEnum]
    mode: IntEnum
    """The flight mode; its value is the HEARTBEAT custom_mode."""

    def __init__(
        self,
        system_id: int,
        home: frames.GeoPoint,
        ready_after_s: float = 0.0,
        params: ParamStore | None = None,
    ) -> None:
        if not 1 <= system_id <= 250:
            raise ValueError(f"system id {system_id} is outside 1..250")
        if not (math.isfinite(ready_after_s) and ready_after_s >= 0.0):
            raise ValueError("ready_after_s must be a non-negative number")
        self.system_id = system_id
        self.home = home
        self.ready_after_s = ready_after_s
        self.params = params if params is not None else ParamStore(system_id, table=self.PARAMS)
        self.params_version = 0
        """Bumped on every accepted PARAM_SET, so the fleet re-reads limits and gains."""
        self.counters: Counter[str] = Counter()
        self.mode = self.BOOT_MODE
        self.armed = False
        self.setpoint: Setpoint | None = None
        self._takeoff_alt: float | None = None
        self._alt_hold: float | None = None
        self._rtl_alt = 0.0
        self._rtl_phase = "climb"
        self._landed_since: float | None = None
        self._flown = False
        """Airborne since the last arming."""
        self._intervals: dict[int, float | None] = {
            mid: 1.0 / hz for mid, hz in self.DEFAULT_RATES_HZ.items()
        }
        self._next_due: dict[int, float] = dict.fromkeys(self._intervals, 0.0)
        self._pending: list[Message] = []  # unsolicited messages for every client

    # --- personality hooks ---------------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return int(self.mode)

    def mode_flags(self) -> int:
        """HEARTBEAT base_mode flags of the present mode (besides custom-mode and armed)."""
        raise NotImplementedError

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        """Why the autopilot would refuse to switch to `mode` now (a STATUSTEXT); None: it
        would not."""
        raise NotImplementedError

    def _rtl_return_alt_m(self) -> float:
        raise NotImplementedError

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        """What entering `mode` sets up besides the shared resets."""
        raise NotImplementedError

    def _landing(self) -> bool:
        raise NotImplementedError

    def _ground_disarm(self) -> tuple[float, str] | None:
        """(delay, reason) of the auto-disarm of a vehicle on the ground; None: none."""
        raise NotImplementedError

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        """The armed vehicle's mode logic and command for this tick."""
        raise NotImplementedError

    def _arm_refusal(self, now_s: float) -> str | None:
        raise NotImplementedError

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        raise NotImplementedError

    def _do_set_mode(self, p: tuple[float, ...], snap: Snapshot, now_s: float) -> int:
        raise NotImplementedError

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        raise NotImplementedError

    def _accept_setpoint(self, kind: str) -> bool:
        raise NotImplementedError

    def _final_descent_mps(self) -> float:
        """Descent rate of a landing below LAND_FAST_ABOVE_M."""
        raise NotImplementedError

    def _target(self) -> Setpoint | None:
        """The setpoint being flown (echoed in POSITION_TARGET_LOCAL_NED)."""
        return self.setpoint

    # --- status --------------------------------------------------------------------------

    def ready(self, now_s: float) -> bool:
        return now_s >= self.ready_after_s

    def landed_state(self, snap: Snapshot) -> int:
        if not self.armed or (snap.on_ground and self._takeoff_alt is None):
            return int(dialect.MAV_LANDED_STATE_ON_GROUND)
        if self._takeoff_alt is not None:
            return int(dialect.MAV_LANDED_STATE_TAKEOFF)
        if self._landing():
            return int(dialect.MAV_LANDED_STATE_LANDING)
        return int(dialect.MAV_LANDED_STATE_IN_AIR)

    def status(self, snap: Snapshot, now_s: float) -> telemetry.VehicleStatus:
        target = self._target()
        return telemetry.VehicleStatus(
            system_id=self.system_id,
            home=self.home,
            custom_mode=self.custom_mode,
            mode_flags=self.mode_flags(),
            armed=self.armed,
            ready=self.ready(now_s),
            landed_state=self.landed_state(snap),
            target=target.echo if target is not None else None,
            autopilot=self.AUTOPILOT,
            flight_sw_version=self.FLIGHT_SW_VERSION,
            param_capability=self.params.table.param_capability,
        )

    def _say(self, severity: int, text: str) -> None:
        self._pending.append(_statustext(severity, text))

    # --- telemetry -----------------------------------------------------------------------

    def telemetry(self, snap: Snapshot, now_s: float) -> list[Message]:
        """Messages due at now_s (streams), plus any pending unsolicited ones."""
        out, self._pending = self._pending, []
        status: telemetry.VehicleStatus | None = None
        for mid, interval in self._intervals.items():
            if interval is None or now_s < self._next_due[mid]:
                continue
            due = self._next_due[mid] + interval
            self._next_due[mid] = due if due > now_s else now_s + interval
            status = status or self.status(snap, now_s)
            msg = telemetry.BUILDERS[mid](status, snap, now_s)
            if msg is not None:
                out.append(msg)
        return out

    def _set_interval(self, msg_id: int, interval_s: float | None, now_s: float) -> None:
        self._intervals[msg_id] = interval_s
        self._next_due[msg_id] = now_s

    # --- control -------------------------------------------------------------------------

    def control(self, snap: Snapshot, now_s: float) -> CommandRow:
        """Advance the mode logic to now_s and return this tick's closed-loop command."""
        if not self.armed or self._auto_disarm(snap, now_s):
            return _MOTORS_OFF
        self._flown = self._flown or not snap.on_ground
        return self._fly(snap, now_s)

    def _auto_disarm(self, snap: Snapshot, now_s: float) -> bool:
        if not snap.on_ground or self._takeoff_alt is not None:
            self._landed_since = None
            return False
        if self._landed_since is None:
            self._landed_since = now_s
        rule = self._ground_disarm()
        if rule is not None and now_s - self._landed_since >= rule[0]:
            self._disarm(rule[1])
            return True
        return False

    def _vertical_hold(self, snap: Snapshot) -> float:
        if self._takeoff_alt is not None:
            return self._takeoff_alt
        if self._alt_hold is None:
            self._alt_hold = snap.alt
        return self._alt_hold

    def _hold(self, snap: Snapshot) -> CommandRow:
        return (0.0, 0.0, 0.0, self._vertical_hold(snap), 0.0, _NAN, 0.0, True)

    def _towards(self, snap: Snapshot, east: float, north: float) -> tuple[float, float, float]:
        """Velocity to fly to a point: distance / tau, capped at the speed limit."""
        de, dn = east - snap.east, north - snap.north
        dist = math.hypot(de, dn)
        if dist < 0.05:
            return 0.0, 0.0, dist
        speed = min(self.params.speed_max_mps(), dist / POSITION_TAU_S)
        return de / dist * speed, dn / dist * speed, dist

    def _fly_setpoint(self, sp: Setpoint, snap: Snapshot, now_s: float) -> CommandRow:
        """The command that flies a setpoint: a position (with its velocity as feed-forward),
        or a velocity held at the stream's turn rate (climb rate 0 holds the altitude)."""
        ve = vn = ff = 0.0
        alt_t, climb = _NAN, 0.0
        if sp.position is not None:
            ve, vn, _ = self._towards(snap, sp.position[0], sp.position[1])
            if sp.velocity is not None:
                ve, vn = ve + sp.velocity[0], vn + sp.velocity[1]
            # The altitude flown to is the one held after: ArduPilot's position controller
            # keeps its vertical target when velocity setpoints follow with vz = 0.
            alt_t = self._alt_hold = sp.position[2]
        elif sp.velocity is not None:
            ve, vn, up = sp.velocity
            ve, vn, ff = dynamics.turned_setpoint(
                ve, vn, sp.course_rate, now_s - sp.received_s, sp.period_s
            )
            if abs(up) > CLIMB_HOLD_EPS_MPS:
                climb, self._alt_hold = up, None
            else:
                alt_t = self._vertical_hold(snap)
        if self._takeoff_alt is not None:  # finish the takeoff climb before vertical setpoints
            alt_t, climb = self._takeoff_alt, 0.0
        yaw_t = sp.yaw if sp.yaw is not None else _NAN
        yaw_rate = sp.yaw_rate if sp.yaw is None and sp.yaw_rate is not None else 0.0
        return (ve, vn, ff, alt_t, climb, yaw_t, yaw_rate, True)

    def _begin_rtl(self, snap: Snapshot, return_alt_m: float) -> None:
        self._rtl_alt = max(return_alt_m, snap.alt)
        self._rtl_phase = "land" if snap.on_ground else "climb"

    def _rtl(self, snap: Snapshot) -> CommandRow:
        if self._rtl_phase == "climb":
            if snap.alt >= self._rtl_alt - 0.2:
                self._rtl_phase = "return"
            else:
                return (0.0, 0.0, 0.0, self._rtl_alt, 0.0, _NAN, 0.0, True)
        if self._rtl_phase == "return":
            ve, vn, dist = self._towards(snap, 0.0, 0.0)
            if dist < 0.5 and snap.speed < 0.3:
                self._rtl_phase = "land"
            else:
                return (ve, vn, 0.0, self._rtl_alt, 0.0, _NAN, 0.0, True)
        ve, vn, _ = self._towards(snap, 0.0, 0.0)
        return (ve, vn, 0.0, _NAN, -self._descent_rate(snap), _NAN, 0.0, True)

    def _descent_rate(self, snap: Snapshot) -> float:
        if snap.alt > LAND_FAST_ABOVE_M:
            return self.params.gains().descent_max_mps
        return self._final_descent_mps()

    def _land(self, snap: Snapshot) -> CommandRow:
        return (0.0, 0.0, 0.0, _NAN, -self._descent_rate(snap), _NAN, 0.0, True)

    # --- modes ---------------------------------------------------------------------------

    def set_mode(self, custom_mode: int, snap: Snapshot, now_s: float) -> bool:
        """Switch flight mode as the autopilot would; False (and a STATUSTEXT) if refused."""
        try:
            mode = type(self.BOOT_MODE)(custom_mode)
        except ValueError:
            self.counters["unknown_mode"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, f"Unknown flight mode {custom_mode}")
            return False
        refusal = self._mode_refusal(mode, now_s)
        if refusal is not None:
            self.counters["mode_refused"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, refusal)
            return False
        self._enter(mode, snap)
        return True

    def _enter(self, mode: IntEnum, snap: Snapshot) -> None:
        """Switch to `mode` (already checked); staying in it changes nothing."""
        if mode == self.mode:
            return
        self.mode = mode
        self._takeoff_alt = None
        self._alt_hold = None
        if mode == self.RTL_MODE:
            self._begin_rtl(snap, self._rtl_return_alt_m())
        self._on_entered(mode, snap)

    # --- arming --------------------------------------------------------------------------

    def _arm(self, now_s: float) -> int:
        if self.armed:
            return int(ACCEPTED)
        refusal = self._arm_refusal(now_s)
        if refusal is not None:
            self._say(dialect.MAV_SEVERITY_CRITICAL, refusal)
            return int(self.REFUSED)
        self.armed = True
        self._flown = False
        self._landed_since = now_s
        self._alt_hold = None
        return int(ACCEPTED)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._flown = False
        self._takeoff_alt = None
        self._alt_hold = None
        self._landed_since = None
        self._say(dialect.MAV_SEVERITY_INFO, reason)

    # --- incoming messages ---------------------------------------------------------------

    def is_for_me(self, msg: Message) -> bool:
        target = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return target in (0, self.system_id) and component in (0, 1)

    def handle(self, msg: Message, snap: Snapshot, now_s: float) -> Outbox:
        """React to one decoded message; unknown or malformed input is counted, never raised."""
        out = Outbox()
        kind = msg.get_type()
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == 1:
            self.counters["own_echo"] += 1
            return out
        if not self.is_for_me(msg):
            self.counters["other_target"] += 1
            return out
        handler = _HANDLERS.get(kind)
        if handler is None:
            if kind != "HEARTBEAT":
                self.counters["ignored_" + kind] += 1
            return out
        getattr(self, handler)(msg, snap, now_s, out)  # by name: a personality may override
        out.to_all.extend(self._pending)
        self._pending = []
        return out

    def _ack(self, msg: Message, command: int, result: int, out: Outbox) -> None:
        out.to_sender.append(
            dialect.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        if result != ACCEPTED:
            self.counters[f"command_{command}_result_{result}"] += 1

    def _on_command_long(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result = self._command(msg.command, p, self.COMMAND_LONG_ALT_FRAME, snap, now_s, out)
        self._ack(msg, msg.command, result, out)

    def _on_command_int(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        result = self._command(msg.command, p, msg.frame, snap, now_s, out)
        self._ack(msg, msg.command, result, out)

    def _mode_result(self, custom_mode: int, snap: Snapshot, now_s: float) -> int:
        return int(ACCEPTED) if self.set_mode(custom_mode, snap, now_s) else int(self.REFUSED)

    def _command(
        self,
        command: int,
        p: tuple[float, ...],
        frame: int,
        snap: Snapshot,
        now_s: float,
        out: Outbox,
    ) -> int:
        c = dialect
        if command == c.MAV_CMD_COMPONENT_ARM_DISARM:
            if not _finite(p[0]) or not (_finite(p[1]) or self.NAN_IS_UNSET):
                return int(DENIED)
            if p[0] == 1.0:
                return self._arm(now_s)
            if p[0] == 0.0:
                if not self.armed:
                    return int(ACCEPTED)
                if not snap.on_ground and p[1] != FORCE_DISARM_MAGIC:
                    self._say(c.MAV_SEVERITY_CRITICAL, "Disarm refused: vehicle is flying")
                    return int(self.REFUSED)
                self._disarm("Disarmed by command")
                return int(ACCEPTED)
            return int(UNSUPPORTED)  # ArduPilot's and PX4's answer to another param1
        if command == c.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], frame, snap, now_s)
        if command == c.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p, snap, now_s)
        if command == c.MAV_CMD_NAV_LAND:
            return self._mode_result(self.LAND_MODE, snap, now_s)
        if command == c.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._mode_result(self.RTL_MODE, snap, now_s)
        if command == c.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._message_interval_command(p[0], p[1], now_s)
        if command == c.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0]) if _finite(p[0]) else -1
            if mid not in self._intervals:
                # As ArduPilot: FAILED, and the interval reported as 0 (not available).
                if 0 <= mid < 2**24:
                    out.to_sender.append(dialect.MAVLink_message_interval_message(mid, 0))
                return int(FAILED)
            interval = self._intervals[mid]
            us = -1 if interval is None else int(interval * 1e6)
            out.to_sender.append(dialect.MAVLink_message_interval_message(mid, us))
            return int(ACCEPTED)
        if command == c.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0]) if _finite(p[0]) and 0 <= p[0] < 2**24 else -1
            return self._send_now(mid, snap, now_s, out)
        if command == c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_now(c.MAVLINK_MSG_ID_AUTOPILOT_VERSION, snap, now_s, out)
        if command == c.MAV_CMD_GET_HOME_POSITION:
            return self._send_now(c.MAVLINK_MSG_ID_HOME_POSITION, snap, now_s, out)
        self.counters["unsupported_commands"] += 1
        return int(UNSUPPORTED)

    def _send_now(self, mid: int, snap: Snapshot, now_s: float, out: Outbox) -> int:
        builder = telemetry.BUILDERS.get(mid)
        if builder is None:
            return int(FAILED)  # ArduPilot: a message it cannot send is FAILED
        reply = builder(self.status(snap, now_s), snap, now_s)
        if reply is None:
            return int(FAILED)
        out.to_sender.append(reply)
        return int(ACCEPTED)

    def _message_interval_command(self, msg_id: float, interval_us: float, now_s: float) -> int:
        if not _finite(msg_id, interval_us):
            return int(DENIED)
        mid = int(msg_id)
        if mid not in self._intervals:
            return int(FAILED)  # as ArduPilot for a message it does not stream
        if interval_us > MAX_INTERVAL_US:
            return int(DENIED)
        if interval_us < 0 and mid == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            # One client must not make the vehicle vanish for every other ground station.
            return int(DENIED)
        if interval_us < 0:
            self._set_interval(mid, None, now_s)
        elif interval_us == 0:
            self._set_interval(mid, 1.0 / self.DEFAULT_RATES_HZ[mid], now_s)
        else:
            self._set_interval(mid, max(interval_us * 1e-6, 1e-3), now_s)
        return int(ACCEPTED)

    def _takeoff_alt_above_home(self, alt: float, frame: int) -> float | None:
        """A takeoff altitude in a frame, as height above home; None for a frame not flown."""
        if frame in _GLOBAL_AMSL_FRAMES:
            return alt - self.home.alt_m
        if frame in _GLOBAL_REL_FRAMES or frame in _LOCAL_FRAMES:
            return alt
        return None

    # --- setpoints -----------------------------------------------------------------------

    def _supported_setpoint(
        self, msg: Message, frame_supported: bool
    ) -> tuple[bool, bool, bool, bool] | None:
        """The (position, velocity, yaw, yaw rate) a setpoint uses, or None (counted) when its
        frame or type mask is one this vehicle does not fly."""
        parsed = _parse_mask(msg.type_mask) if frame_supported else None
        if parsed is None:
            self.counters["setpoint_unsupported"] += 1
        return parsed

    def _on_position_target_local(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        frame = msg.coordinate_frame
        parsed = self._supported_setpoint(msg, frame in self.LOCAL_FRAMES)
        if parsed is None:
            return
        use_pos, use_vel, use_yaw, use_rate = parsed
        if not self._valid_setpoint(msg, use_pos, use_vel, use_yaw, use_rate):
            return
        yaw_ned = frames.psi_to_yaw(snap.yaw)
        position = None
        if use_pos:
            x, y = msg.x, msg.y
            if frame in _BODY_FRAMES:  # ArduPilot turns BODY_NED positions with the yaw too
                x, y = frames.body_to_ned(msg.x, msg.y, yaw_ned)
            if frame == dialect.MAV_FRAME_LOCAL_NED:
                position = frames.ned_to_enu(x, y, msg.z)
            else:  # offsets from the current position, as ArduPilot reads them
                e, n, u = frames.ned_to_enu(x, y, msg.z)
                position = (snap.east + e, snap.north + n, snap.alt + u)
        velocity = None
        if use_vel:
            vx, vy = msg.vx, msg.vy
            if frame in _BODY_FRAMES:  # forward/right -> north/east with the current yaw
                vx, vy = frames.body_to_ned(msg.vx, msg.vy, yaw_ned)
            velocity = frames.ned_to_enu(vx, vy, msg.vz)
        yaw = None
        if use_yaw:
            yaw_abs = msg.yaw + (yaw_ned if frame == dialect.MAV_FRAME_BODY_OFFSET_NED else 0.0)
            yaw = frames.yaw_to_psi(yaw_abs)
        self._store_setpoint(msg, position, velocity, yaw, use_rate, now_s)

    def _on_position_target_global(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        frame = msg.coordinate_frame
        parsed = self._supported_setpoint(
            msg, frame in _GLOBAL_AMSL_FRAMES or frame in _GLOBAL_REL_FRAMES
        )
        if parsed is None:
            return
        use_pos, use_vel, use_yaw, use_rate = parsed
        position = None
        if use_pos:
            alt = msg.alt if frame in _GLOBAL_AMSL_FRAMES else msg.alt + self.home.alt_m
            try:
                point = frames.GeoPoint(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt)
            except ValueError:
                self.counters["setpoint_invalid"] += 1
                return
            position = frames.geodetic_to_enu(point, self.home)
        if not self._valid_setpoint(msg, False, use_vel, use_yaw, use_rate, position):
            return
        velocity = frames.ned_to_enu(msg.vx, msg.vy, msg.vz) if use_vel else None
        yaw = frames.yaw_to_psi(msg.yaw) if use_yaw else None
        self._store_setpoint(msg, position, velocity, yaw, use_rate, now_s)

    def _valid_setpoint(
        self,
        msg: Message,
        use_pos: bool,
        use_vel: bool,
        use_yaw: bool,
        use_rate: bool,
        enu_position: tuple[float, float, float] | None = None,
    ) -> bool:
        ok = True
        if use_pos:
            ok = _finite(msg.x, msg.y, msg.z)
            ok = ok and max(abs(msg.x), abs(msg.y)) <= MAX_SETPOINT_RANGE_M
            ok = ok and MIN_SETPOINT_ALT_M <= -msg.z <= MAX_SETPOINT_ALT_M
        if enu_position is not None:
            e, n, u = enu_position
            ok = ok and max(abs(e), abs(n)) <= MAX_SETPOINT_RANGE_M
            ok = ok and MIN_SETPOINT_ALT_M <= u <= MAX_SETPOINT_ALT_M
        if use_vel:
            ok = ok and _finite(msg.vx, msg.vy, msg.vz)
            ok = ok and max(abs(msg.vx), abs(msg.vy), abs(msg.vz)) <= MAX_SETPOINT_SPEED_MPS
        if use_yaw:
            ok = ok and _finite(msg.yaw)
        if use_rate:
            ok = ok and _finite(msg.yaw_rate) and abs(msg.yaw_rate) <= MAX_SETPOINT_YAW_RATE_RPS
        if not ok:
            self.counters["setpoint_invalid"] += 1
        return ok

    def _store_setpoint(
        self,
        msg: Message,
        position: tuple[float, float, float] | None,
        velocity: tuple[float, float, float] | None,
        yaw: float | None,
        use_rate: bool,
        now_s: float,
    ) -> None:
        if not self._accept_setpoint("setpoints"):
            return
        yaw_rate = frames.yaw_rate_to_psi_rate(msg.yaw_rate) if use_rate else None
        mask = int(msg.type_mask) & 0x0FFF
        px, py, pz = frames.enu_to_ned(*position) if position is not None else (0.0, 0.0, 0.0)
        vx, vy, vz = frames.enu_to_ned(*velocity) if velocity is not None else (0.0, 0.0, 0.0)
        echo = telemetry.TargetEcho(
            type_mask=mask,
            x=px,
            y=py,
            z=pz,
            vx=vx,
            vy=vy,
            vz=vz,
            yaw=frames.psi_to_yaw(yaw) if yaw is not None else 0.0,
            yaw_rate=float(msg.yaw_rate) if use_rate else 0.0,
        )
        previous = self.setpoint
        gap = now_s - previous.received_s if previous is not None else math.inf
        period = gap if 0.0 < gap <= STREAM_PERIOD_MAX_S else 0.0
        course_rate = 0.0
        if previous is not None and previous.velocity is not None and velocity is not None:
            course_rate = dynamics.stream_course_rate(
                previous.velocity[:2], velocity[:2], period,
                self.params.limits().turn_rate_max_rps,
            )  # fmt: skip
        self.setpoint = Setpoint(
            position, velocity, yaw, yaw_rate, now_s, echo, period, course_rate
        )

    # --- parameters ----------------------------------------------------------------------

    def _param_value(self, index: int) -> Message:
        name = self.params.name_at(index)
        assert name is not None
        value, kind = self.params.wire_value(name)
        return dialect.MAVLink_param_value_message(
            name.encode("ascii"), value, kind, len(self.params), index
        )

    def _on_param_request_list(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        out.to_sender.extend(self._param_value(i) for i in range(len(self.params)))

    def _on_param_request_read(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        index: int | None = msg.param_index
        if index is None or index < 0:
            index = self.params.index_of(_param_name(msg.param_id))
        if index is None or self.params.name_at(index) is None:
            self.counters["param_unknown"] += 1
            return
        out.to_sender.append(self._param_value(index))

    def _on_param_set(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        name = _param_name(msg.param_id)
        index = self.params.index_of(name)
        if index is None:
            self.counters["param_unknown"] += 1
            return
        try:
            self.params.set_from_wire(name, float(msg.param_value))
        except ParamError as exc:
            self.counters["param_refused"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, str(exc))
            out.to_sender.append(self._param_value(index))
            return
        self.params_version += 1
        out.to_all.append(self._param_value(index))

    # --- streams, FTP, missions, time sync -----------------------------------------------

    def _on_request_data_stream(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        stream = msg.req_stream_id
        groups = (
            list(telemetry.DATA_STREAMS.values())
            if stream == dialect.MAV_DATA_STREAM_ALL
            else [telemetry.DATA_STREAMS.get(stream, ())]
        )
        if not any(groups):
            self.counters["unknown_data_stream"] += 1
            return
        rate = msg.req_message_rate
        interval = 1.0 / rate if msg.start_stop and rate > 0 else None
        for group in groups:
            for mid in group:
                self._set_interval(mid, interval, now_s)

    def _on_ftp(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        # No file system here: refuse at once so clients fall back (MAVProxy's parameters).
        payload = bytes(msg.payload)
        if len(payload) < _FTP_HEADER.size:
            self.counters["ftp_malformed"] += 1
            return
        seq, session, opcode, *_ = _FTP_HEADER.unpack_from(payload)
        if opcode in (_FTP_TERMINATE, _FTP_RESET):
            reply_op, data = _FTP_ACK, b""
        else:
            error = _FTP_ERR_FILE_NOT_FOUND if opcode in _FTP_FILE_OPS else _FTP_ERR_UNKNOWN_COMMAND
            reply_op, data = _FTP_NAK, bytes([error])
        header = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode, 0, 0, 0)
        body = (header + data).ljust(251, b"\x00")
        out.to_sender.append(
            dialect.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(body)
            )
        )

    def _on_mission_request_list(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        out.to_sender.append(
            dialect.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    def _on_timesync(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        if msg.tc1 == 0:
            out.to_sender.append(dialect.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))


class Vehicle(VehicleBase):
    """ArduPilot Copter."""

    AUTOPILOT = dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
    FLIGHT_SW_VERSION = telemetry.FLIGHT_SW_VERSION
    PARAMS = ARDUPILOT
    DEFAULT_RATES_HZ = telemetry.DEFAULT_RATES_HZ
    LOCAL_FRAMES = _LOCAL_FRAMES
    REFUSED = FAILED
    # COMMAND_LONG altitudes (takeoff) are relative to home, as ArduPilot takes them.
    COMMAND_LONG_ALT_FRAME = dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT
    LAND_MODE = Mode.LAND
    RTL_MODE = Mode.RTL
    NAN_IS_UNSET = False
    BOOT_MODE = Mode.STABILIZE
    mode: Mode

    def mode_flags(self) -> int:
        flags = dialect.MAV_MODE_FLAG_STABILIZE_ENABLED | dialect.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in GUIDED_LIKE:
            flags |= dialect.MAV_MODE_FLAG_GUIDED_ENABLED
        return int(flags)

    def _landing(self) -> bool:
        return self.mode == Mode.LAND or (self.mode == Mode.RTL and self._rtl_phase == "land")

    def _ground_disarm(self) -> tuple[float, str] | None:
        if self._landing():
            return 0.0, "Land complete: disarmed"
        delay = self.params["DISARM_DELAY"]
        return (delay, "Auto disarmed on the ground") if delay > 0.0 else None

    def _final_descent_mps(self) -> float:
        return self.params["LAND_SPEED"] / 100.0

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        if self._takeoff_alt is not None and snap.alt >= self._takeoff_alt - TARGET_REACHED_M:
            self._alt_hold, self._takeoff_alt = self._takeoff_alt, None
        if self.mode == Mode.GUIDED:
            return self._guided(snap, now_s)
        if self.mode == Mode.RTL:
            return self._rtl(snap)
        if self.mode == Mode.LAND:
            return self._land(snap)
        return self._hold(snap)

    def _guided(self, snap: Snapshot, now_s: float) -> CommandRow:
        sp = self.setpoint
        if (
            sp is not None
            and sp.position is None
            and now_s - sp.received_s > self.params["GUID_TIMEOUT"]
        ):
            # ArduPilot's GUIDED timeout: stop and hold when velocity setpoints stop coming.
            self.setpoint = None
            self._alt_hold = None
            self.counters["guided_timeouts"] += 1
            sp = None
        if sp is None:
            return self._hold(snap)
        return self._fly_setpoint(sp, snap, now_s)

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        if mode in NEEDS_POSITION and not self.ready(now_s):
            return f"Mode change to {mode.name} failed: no EKF"
        return None

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_ALT"] / 100.0

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        self.setpoint = None  # GUIDED starts afresh

    def _arm_refusal(self, now_s: float) -> str | None:
        if not self.ready(now_s):
            return "PreArm: EKF not ready, waiting for position"
        if self.mode not in ARMABLE:
            return f"Arm: Mode {self.mode.name} not armable"
        return None

    def _disarm(self, reason: str) -> None:
        super()._disarm(reason)
        self.setpoint = None

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        above_home = self._takeoff_alt_above_home(alt, frame)
        if above_home is None:
            return int(DENIED)
        if not _finite(above_home) or not 0.0 < above_home <= MAX_TAKEOFF_ALT_M:
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: bad altitude")
            return int(DENIED)
        if not self.armed or self.mode not in USER_TAKEOFF or not snap.on_ground:
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: arm on ground in GUIDED")
            return int(FAILED)
        self._takeoff_alt = above_home
        self._landed_since = None
        return int(ACCEPTED)

    def _do_set_mode(self, p: tuple[float, ...], snap: Snapshot, now_s: float) -> int:
        if not _finite(p[0], p[1]) or p[1] < 0 or p[1] > 2**32:
            return int(DENIED)
        if not int(p[0]) & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(UNSUPPORTED)
        return self._mode_result(int(p[1]), snap, now_s)

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        if msg.base_mode & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._mode_result(msg.custom_mode, snap, now_s)
        else:
            result = int(UNSUPPORTED)
        # ArduPilot acks the SET_MODE message with its message id as the command.
        self._ack(msg, dialect.MAVLINK_MSG_ID_SET_MODE, result, out)

    def _accept_setpoint(self, kind: str) -> bool:
        if self.mode != Mode.GUIDED:
            self.counters["setpoint_not_guided"] += 1
            return False
        self.counters[kind] += 1
        return True


class Px4Vehicle(VehicleBase):
    """PX4 multicopter. Setpoints are recorded in every mode (they are PX4's offboard signal)
    and flown in OFFBOARD; without RC, a manual offboard-loss action falls to NAV_RCL_ACT, as
    PX4 does since its fix of offboard-to-Position without RC (PR 26289)."""

    AUTOPILOT = dialect.MAV_AUTOPILOT_PX4
    FLIGHT_SW_VERSION = telemetry.PX4_FLIGHT_SW_VERSION
    PARAMS = PX4
    DEFAULT_RATES_HZ = telemetry.PX4_DEFAULT_RATES_HZ
    LOCAL_FRAMES = _PX4_LOCAL_FRAMES
    REFUSED = TEMPORARILY_REJECTED
    COMMAND_LONG_ALT_FRAME = dialect.MAV_FRAME_GLOBAL  # PX4's NAV_TAKEOFF param7 is AMSL
    LAND_MODE = Px4Mode.AUTO_LAND
    RTL_MODE = Px4Mode.AUTO_RTL
    NAN_IS_UNSET = True
    BOOT_MODE = Px4Mode.AUTO_LOITER  # PX4's commander starts in Hold
    mode: Px4Mode
    _failsafe_pending: tuple[Px4Mode, float] | None = None
    """The failsafe action waiting out COM_FAIL_ACT_T in Hold, and when it is due."""

    def mode_flags(self) -> int:
        f = dialect
        flags = f.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in PX4_MANUAL_MODES:
            flags |= f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in PX4_NEEDS_POSITION:
            flags |= f.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode in PX4_AUTO_MODES:
            flags |= f.MAV_MODE_FLAG_AUTO_ENABLED
        return int(flags)

    def offboard_signal(self, now_s: float) -> bool:
        """PX4's offboard 'proof of life': a setpoint younger than COM_OF_LOSS_T."""
        sp = self.setpoint
        return sp is not None and now_s < sp.received_s + self.params["COM_OF_LOSS_T"]

    def _target(self) -> Setpoint | None:
        return self.setpoint if self.mode == Px4Mode.OFFBOARD else None

    def _landing(self) -> bool:
        return self.mode == Px4Mode.AUTO_LAND or (
            self.mode == Px4Mode.AUTO_RTL and self._rtl_phase == "land"
        )

    def _ground_disarm(self) -> tuple[float, str] | None:
        if self._flown:
            delay, reason = self.params["COM_DISARM_LAND"], "Landing detected: disarmed"
        else:
            delay, reason = self.params["COM_DISARM_PRFLT"], "No takeoff after arming: disarmed"
        return (delay, reason) if delay > 0.0 else None

    def _final_descent_mps(self) -> float:
        return self.params["MPC_LAND_SPEED"]

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        if self.mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            self._offboard_lost(snap, now_s)
        pending = self._failsafe_pending
        if pending is not None and now_s >= pending[1]:
            self._failsafe_pending = None
            self._say(dialect.MAV_SEVERITY_CRITICAL, f"Failsafe: {pending[0].name}")
            self._enter(pending[0], snap)
        if self.mode == Px4Mode.AUTO_TAKEOFF:
            return self._takeoff_climb(snap)
        if self.mode == Px4Mode.OFFBOARD and self.setpoint is not None:
            return self._fly_setpoint(self.setpoint, snap, now_s)
        if self.mode == Px4Mode.AUTO_RTL:
            return self._rtl(snap)
        if self.mode == Px4Mode.AUTO_LAND:
            return self._land(snap)
        return self._hold(snap)

    def _offboard_lost(self, snap: Snapshot, now_s: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        mode = _PX4_OFFBOARD_LOSS.get(action)
        if mode is None:  # a manual mode: no RC here, so the manual-control-loss action
            mode = _PX4_MANUAL_LOSS[int(self.params["NAV_RCL_ACT"])]
        self.counters["offboard_loss_failsafes"] += 1
        delay = self.params["COM_FAIL_ACT_T"]
        if delay > 0.0 and mode != Px4Mode.AUTO_LOITER:
            # PX4 holds first, so a pilot (or the GCS) can take over before the action.
            self._say(
                dialect.MAV_SEVERITY_CRITICAL,
                f"Offboard signal lost: hold, failsafe {mode.name} in {delay:g} s",
            )
            self._enter(Px4Mode.AUTO_LOITER, snap)
            self._failsafe_pending = (mode, now_s + delay)
            return
        self._say(dialect.MAV_SEVERITY_CRITICAL, f"Offboard signal lost: failsafe {mode.name}")
        self._enter(mode, snap)

    def _takeoff_climb(self, snap: Snapshot) -> CommandRow:
        target = self._takeoff_alt
        if target is None or snap.alt >= target - TARGET_REACHED_M:
            self._enter(Px4Mode.AUTO_LOITER, snap)  # PX4 holds once up
            self._alt_hold = target
            return self._hold(snap)
        # Straight up at MPC_TKO_SPEED, slowing into the altitude through the altitude loop.
        tau = self.params.gains().tau_alt_s
        climb = min(self.params["MPC_TKO_SPEED"], (target - snap.alt) / tau)
        return (0.0, 0.0, 0.0, _NAN, climb, _NAN, 0.0, True)

    def _takeoff_target(self, above_home: float, snap: Snapshot) -> float:
        """PX4's takeoff altitude: the one asked for but at least MIS_TAKEOFF_ALT (also for no
        altitude, NaN), and never below the present one."""
        least = self.params["MIS_TAKEOFF_ALT"]
        target = above_home if math.isfinite(above_home) and above_home > least else least
        return max(target, snap.alt)

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        reason = None
        if mode in PX4_NEEDS_POSITION and not self.ready(now_s):
            reason = "no position estimate yet"
        elif mode == Px4Mode.AUTO_MISSION:
            reason = "no mission"
        elif mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            reason = "no offboard setpoints"
        return f"{mode.name} refused: {reason}" if reason is not None else None

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_RETURN_ALT"]

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        # The setpoint record stays: it is the offboard signal, whatever the mode.
        self._failsafe_pending = None  # any mode change (a pilot's) ends a failsafe's hold
        if mode == Px4Mode.AUTO_TAKEOFF:
            self._takeoff_alt = self._takeoff_target(_NAN, snap)

    def _arm_refusal(self, now_s: float) -> str | None:
        if not self.ready(now_s):
            return "Arming denied: no position estimate yet"
        if self.mode in PX4_NO_ARMING:
            return f"Arming denied: {self.mode.name} prevents arming"
        if self.mode in PX4_MANUAL_MODES:
            return "Arming denied: no manual control input"
        if self.mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            return "Arming denied: no offboard setpoints"
        return None

    def set_mode(self, custom_mode: int, snap: Snapshot, now_s: float) -> bool:
        accepted = super().set_mode(custom_mode, snap, now_s)
        if accepted:  # someone chose a mode, even the Hold it is in: theirs, no failsafe action
            self._failsafe_pending = None
        return accepted

    def _disarm(self, reason: str) -> None:
        super()._disarm(reason)
        self._failsafe_pending = None  # or the next arming would fly it at once
        # After landing PX4 falls back to Hold rather than stay in a mode it cannot arm in.
        if self.mode in PX4_NO_ARMING or self.mode == Px4Mode.AUTO_TAKEOFF:
            self.mode = Px4Mode.AUTO_LOITER  # (the resets of a mode change are done)

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        above_home = self._takeoff_alt_above_home(alt, frame)
        if above_home is None:
            return int(DENIED)
        if above_home > MAX_TAKEOFF_ALT_M:  # NaN and a low altitude mean MIS_TAKEOFF_ALT
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: altitude too high")
            return int(DENIED)
        # Disarmed, this only selects AUTO.TAKEOFF: arming in it then takes off.
        if not self.set_mode(Px4Mode.AUTO_TAKEOFF, snap, now_s):
            return int(self.REFUSED)
        self._takeoff_alt = self._takeoff_target(above_home, snap)
        self._landed_since = None
        return int(ACCEPTED)

    def _do_set_mode(self, p: tuple[float, ...], snap: Snapshot, now_s: float) -> int:
        if not _finite(p[0], p[1]):
            return int(DENIED)
        # PX4 reads the three params as bytes; an unset sub mode (NaN) is none.
        sub = int(p[2]) & 0xFF if _finite(p[2]) else 0
        mode, valid = px4_requested_mode(int(p[0]) & 0xFF, int(p[1]) & 0xFF, sub)
        if not valid:
            self._say(dialect.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return int(self.REFUSED)
        if mode is None:
            self.counters["unknown_mode"] += 1
            return int(ACCEPTED)  # as PX4: nothing to change, and not refused
        return self._mode_result(mode, snap, now_s)

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        # PX4 turns SET_MODE into DO_SET_MODE (main and sub mode from custom_mode) and acks that.
        custom = int(msg.custom_mode)
        p = (float(msg.base_mode), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF))
        self._ack(msg, dialect.MAV_CMD_DO_SET_MODE, self._do_set_mode(p, snap, now_s), out)

    def _accept_setpoint(self, kind: str) -> bool:
        self.counters[kind] += 1
        return True

    def _on_request_data_stream(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        self.counters["ignored_REQUEST_DATA_STREAM"] += 1  # PX4 knows SET_MESSAGE_INTERVAL only


def _param_name(raw: object) -> str:
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0].strip()


def _parse_mask(type_mask: int) -> tuple[bool, bool, bool, bool] | None:
    """(use position, use velocity, use yaw, use yaw rate), or None when unsupported.

    Position and velocity are all-or-nothing per vector; acceleration is not supported; at
    least one of position and velocity must be given.
    """
    m = int(type_mask)
    pos_bits, vel_bits, acc_bits = m & 0x7, (m >> 3) & 0x7, (m >> 6) & 0x7
    if pos_bits not in (0, 7) or vel_bits not in (0, 7) or acc_bits != 7:
        return None
    use_pos, use_vel = pos_bits == 0, vel_bits == 0
    if not (use_pos or use_vel):
        return None
    use_yaw = not m & dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    use_rate = not m & dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    return use_pos, use_vel, use_yaw, use_rate


_HANDLERS = {
    "COMMAND_LONG": "_on_command_long",
    "COMMAND_INT": "_on_command_int",
    "SET_MODE": "_on_set_mode",
    "SET_POSITION_TARGET_LOCAL_NED": "_on_position_target_local",
    "SET_POSITION_TARGET_GLOBAL_INT": "_on_position_target_global",
    "PARAM_REQUEST_LIST": "_on_param_request_list",
    "PARAM_REQUEST_READ": "_on_param_request_read",
    "PARAM_SET": "_on_param_set",
    "REQUEST_DATA_STREAM": "_on_request_data_stream",
    "FILE_TRANSFER_PROTOCOL": "_on_ftp",
    "MISSION_REQUEST_LIST": "_on_mission_request_list",
    "TIMESYNC": "_on_timesync",
}
"""Message type -> handler method name (looked up on the instance)."""


VEHICLE_CLASSES: dict[str, type[VehicleBase]] = {"ardupilot": Vehicle, "px4": Px4Vehicle}
"""Personality name (sitl-fleet --autopilot) -> vehicle class."""
