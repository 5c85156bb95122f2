"""The agent's one pymavlink adapter: pure message<->state functions, and the socket shell.

The dialect is picked explicitly (ardupilotmega, MAVLink 2) by importing its generated module;
`mavutil` is used only for its transports (udp:, udpin:, udpout:, tcp:, serial), and its
connection's codec is replaced by our own MAVLink 2 instance, so no module globals or the
MAVLINK20 environment variable decide the protocol.

The top half is pure: telemetry messages -> `PositionFix`/`OwnState` in the mission frame
(through `agent.frames` only), commands -> messages, autopilot mode numbers. The bottom half,
`MavlinkLink`, owns the connection: heartbeat wait, stream requests, commands checked against
COMMAND_ACK with retries and deadlines, and setpoints. Every wait takes an `idle` callback that
runs between polls, so the caller can publish, stream setpoints or cancel (by raising).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import select
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as _dialect

from agent import frames
from agent.guidance.geometry import COURSE_MIN_SPEED_MPS

log = logging.getLogger(__name__)

dialect: Any = _dialect
Message = Any
"""A pymavlink message object (the generated classes are untyped)."""

AGENT_COMPONENT_ID = int(dialect.MAV_COMP_ID_ONBOARD_COMPUTER)
AUTOPILOT_COMPONENT_ID = 1

# Velocity + yaw rate; position, acceleration and yaw ignored (ArduPilot and PX4 agree on it).
VELOCITY_YAW_RATE_MASK = (
    dialect.POSITION_TARGET_TYPEMASK_X_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)
# Position only (a hold at a point); velocity, acceleration, yaw and yaw rate ignored.
POSITION_ONLY_MASK = (
    dialect.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

ACCEPTED = int(dialect.MAV_RESULT_ACCEPTED)
IN_PROGRESS = int(dialect.MAV_RESULT_IN_PROGRESS)
# Results worth retrying: a not-yet-ready EKF answers FAILED or TEMPORARILY_REJECTED.
RETRYABLE = frozenset(
    {int(dialect.MAV_RESULT_TEMPORARILY_REJECTED), int(dialect.MAV_RESULT_FAILED)}
)
HOVER_PERIOD_MS = 100
"""Vehicle time between the hover setpoints that keep PX4 in OFFBOARD while nothing else is
flown (PX4 wants > 2 Hz and leaves OFFBOARD after COM_OF_LOSS_T, 1 s by default, without)."""
OFFBOARD_PRESTREAM_MS = 1000
"""Vehicle time setpoints stream before the switch to OFFBOARD (PX4's docs: over a second)."""


class LinkError(RuntimeError):
    """The vehicle did not do what was asked before the deadline; the message says what."""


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
    FlightMode.GUIDED: 4,
    FlightMode.HOLD: 5,
    FlightMode.RTL: 6,
    FlightMode.LAND: 9,
}
# PX4 custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h).
_PX4_MAIN_AUTO, _PX4_MAIN_OFFBOARD = 4, 6
_PX4_MODES = {
    FlightMode.GUIDED: (_PX4_MAIN_OFFBOARD, 0),
    FlightMode.HOLD: (_PX4_MAIN_AUTO, 3),
    FlightMode.RTL: (_PX4_MAIN_AUTO, 5),
    FlightMode.LAND: (_PX4_MAIN_AUTO, 6),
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
        return _ARDUPILOT_MODES[mode]
    main, sub = _PX4_MODES[mode]
    return (main << 16) | (sub << 24)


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


# --- telemetry -> state (pure) -----------------------------------------------------------------


@dataclass(frozen=True)
class PositionFix:
    """One GLOBAL_POSITION_INT, decoded and checked."""

    time_boot_ms: int
    point: frames.GeoPoint
    relative_alt_m: float
    vel_ned: tuple[float, float, float]
    heading_yaw: float | None
    """Yaw (NED, rad) from the message's hdg field, None when unknown."""


def position_fix(msg: Message) -> PositionFix | None:
    """GLOBAL_POSITION_INT -> PositionFix; None for a message without a usable position
    (ArduPilot sends zeros before its EKF has an origin)."""
    if msg.lat == 0 and msg.lon == 0:
        return None
    try:
        point = frames.GeoPoint(
            frames.e7_to_deg(msg.lat), frames.e7_to_deg(msg.lon), msg.alt * 1e-3
        )
    except ValueError:
        return None
    hdg = int(msg.hdg)
    yaw = None if hdg == 65535 else frames.wrap_pi(math.radians(hdg * 0.01))
    return PositionFix(
        time_boot_ms=int(msg.time_boot_ms),
        point=point,
        relative_alt_m=msg.relative_alt * 1e-3,
        vel_ned=(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
        heading_yaw=yaw,
    )


@dataclass(frozen=True)
class OwnState:
    """The vehicle in the mission frame (ENU about the mission origin, psi CCW from east)."""

    time_boot_ms: int
    x: float
    y: float
    up: float
    """Height above the mission origin."""
    vx: float
    vy: float
    speed: float
    heading: float
    """psi: the course when moving, else the body yaw."""
    point: frames.GeoPoint


def own_state(fix: PositionFix, yaw: float | None, origin: frames.GeoPoint) -> OwnState:
    """Mission-frame state of a fix; `yaw` (NED, rad, from ATTITUDE) stands in for the course
    when hovering."""
    x, y, up = frames.geodetic_to_enu(fix.point, origin)
    vx, vy, _ = frames.ned_to_enu(*fix.vel_ned)
    speed = math.hypot(vx, vy)
    if speed >= COURSE_MIN_SPEED_MPS:
        heading = math.atan2(vy, vx)
    else:
        body = yaw if yaw is not None else fix.heading_yaw
        heading = frames.yaw_to_psi(body) if body is not None else math.pi / 2.0
    return OwnState(fix.time_boot_ms, x, y, up, vx, vy, speed, frames.wrap_pi(heading), fix.point)


# --- commands -> messages (pure) ---------------------------------------------------------------


def velocity_setpoint(
    target_system: int,
    time_boot_ms: int,
    v_east: float,
    v_north: float,
    psi_rate: float,
    v_up: float = 0.0,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED: mission-frame velocity and turn rate, converted to NED."""
    vn, ve, vd = frames.enu_to_ned(v_east, v_north, v_up)
    return dialect.MAVLink_set_position_target_local_ned_message(
        time_boot_ms & 0xFFFFFFFF, target_system, AUTOPILOT_COMPONENT_ID,
        dialect.MAV_FRAME_LOCAL_NED, VELOCITY_YAW_RATE_MASK,
        0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, frames.psi_rate_to_yaw_rate(psi_rate),
    )  # fmt: skip


def position_hold_setpoint(
    target_system: int, time_boot_ms: int, point: frames.GeoPoint
) -> Message:
    """SET_POSITION_TARGET_GLOBAL_INT at a point (AMSL): GUIDED holds it with no timeout."""
    return dialect.MAVLink_set_position_target_global_int_message(
        time_boot_ms & 0xFFFFFFFF, target_system, AUTOPILOT_COMPONENT_ID,
        dialect.MAV_FRAME_GLOBAL_INT, POSITION_ONLY_MASK,
        frames.deg_to_e7(point.lat_deg), frames.deg_to_e7(point.lon_deg), point.alt_m,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
    )  # fmt: skip


def command_long(
    target_system: int, command: int, params: Iterable[float], confirmation: int
) -> Message:
    p = [*params]
    p += [0.0] * (7 - len(p))
    return dialect.MAVLink_command_long_message(
        target_system, AUTOPILOT_COMPONENT_ID, command, confirmation & 0xFF, *p
    )


def companion_heartbeat() -> Message:
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_ONBOARD_CONTROLLER, dialect.MAV_AUTOPILOT_INVALID, 0, 0,
        dialect.MAV_STATE_ACTIVE, 3,
    )  # fmt: skip


STREAMED = (
    int(dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT),
    int(dialect.MAVLINK_MSG_ID_ATTITUDE),
)
"""Messages the agent asks for at the guidance rate (>= 10 Hz)."""
STATUS_STREAMED = (int(dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),)
LEGACY_STREAMS = (
    int(dialect.MAV_DATA_STREAM_POSITION),
    int(dialect.MAV_DATA_STREAM_EXTRA1),
    int(dialect.MAV_DATA_STREAM_EXTENDED_STATUS),
)


# --- the socket shell --------------------------------------------------------------------------


@dataclass
class Heartbeat:
    autopilot: Autopilot | None
    custom_mode: int
    armed: bool
    received_s: float


class ShutdownError(Exception):
    """Raised by an `idle` callback to abandon a wait (shutdown)."""


Idle = Callable[[], None]


def _no_idle() -> None:
    return None


class MavlinkLink:
    """One MAVLink connection to one vehicle (`target_system`, component 1).

    `clock` is the wall clock for deadlines and retries (monotonic seconds); vehicle time comes
    from the telemetry itself."""

    def __init__(
        self,
        connection: str,
        target_system: int,
        source_system: int,
        baud: int = 115200,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.target_system = target_system
        self.source_system = source_system
        self.clock = clock
        try:
            self._conn = mavutil.mavlink_connection(
                connection, baud=baud, source_system=source_system,
                source_component=AGENT_COMPONENT_ID, autoreconnect=True,
            )  # fmt: skip
        except Exception as exc:  # pymavlink raises anything from serial, socket or parsing
            raise LinkError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
        self._mav = dialect.MAVLink(
            self._conn, srcSystem=source_system, srcComponent=AGENT_COMPONENT_ID
        )
        self._mav.robust_parsing = True
        self._conn.mav = self._mav  # mavutil's own codec (and dialect globals) stay unused
        self._confirmation = 0
        self.heartbeat: Heartbeat | None = None
        self.fix: PositionFix | None = None
        self.fix_received_s = -math.inf
        """Wall time the latest fix arrived (for tick latency)."""
        self.yaw: float | None = None
        self.landed_state: int | None = None
        self._acks: deque[tuple[int, int]] = deque(maxlen=64)
        self.counters: Counter[str] = Counter()
        self._last_heartbeat_sent = -math.inf
        self._setpoint_sent_ms: int | None = None
        """Vehicle time (time_boot_ms) of the latest setpoint sent."""

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.close()

    # --- I/O -----------------------------------------------------------------------------------

    def send(self, msg: Message) -> None:
        try:
            self._mav.send(msg)
        except OSError as exc:  # e.g. nobody listening yet on udpout; the next tick retries
            self.counters["send_errors"] += 1
            log.debug("mavlink send failed: %s", exc)

    def _read(self, timeout_s: float) -> bytes:
        fd = getattr(self._conn, "fd", None)
        if fd is not None:
            try:
                ready, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
            except (OSError, ValueError):
                ready = []
            if not ready:
                return b""
        try:
            data = self._conn.recv()
        except Exception:  # a closed or broken transport; autoreconnect handles tcp
            self.counters["bad"] += 1
            return b""
        if not data and fd is None:
            time.sleep(min(timeout_s, 0.005))  # transports without a file descriptor
        return bytes(data) if data else b""

    def poll(self, timeout_s: float) -> list[Message]:
        """Receive what arrives within timeout_s (returning once something did), update the
        telemetry, and keep our companion heartbeat going (1 Hz)."""
        now = self.clock()
        if now - self._last_heartbeat_sent >= 1.0:
            self._last_heartbeat_sent = now
            self.send(companion_heartbeat())
        out: list[Message] = []
        data = self._read(timeout_s)
        while data:
            received = self.clock()
            try:
                msgs = self._mav.parse_buffer(data) or []
            except Exception:  # pymavlink can raise beyond MAVError on hostile bytes
                self.counters["bad"] += 1
                msgs = []
            for msg in msgs:
                if self._accept(msg, received):
                    out.append(msg)
            data = self._read(0.0)
        return out

    def _accept(self, msg: Message, received_s: float) -> bool:
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            self.counters["bad"] += 1
            return False
        if msg.get_srcSystem() != self.target_system:
            self.counters["other_system"] += 1
            return False
        self.counters["messages"] += 1
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
            return True
        if kind == "GLOBAL_POSITION_INT":
            fix = position_fix(msg)
            if fix is not None:
                self.fix, self.fix_received_s = fix, received_s
        elif kind == "ATTITUDE":
            if math.isfinite(msg.yaw):
                self.yaw = float(msg.yaw)
        elif kind == "HEARTBEAT":
            if msg.type != dialect.MAV_TYPE_GCS:
                self.heartbeat = Heartbeat(
                    autopilot_of(msg),
                    int(msg.custom_mode),
                    bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED),
                    received_s,
                )
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "COMMAND_ACK":
            if int(getattr(msg, "target_system", 0)) in (0, self.source_system):
                self._acks.append((int(msg.command), int(msg.result)))
        elif kind == "STATUSTEXT":
            text = bytes(msg.text).split(b"\0", 1)[0] if isinstance(msg.text, bytes) else msg.text
            log.info("vehicle %d: %s", self.target_system, str(text).strip())
        return True

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str, idle: Idle) -> None:
        """Poll until condition() holds; LinkError naming `what` at the deadline."""
        deadline = self.clock() + timeout_s
        while not condition():
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                raise LinkError(f"vehicle {self.target_system}: no {what} within {timeout_s:g} s")
            self.poll(min(remaining, 0.05))
            idle()

    # --- protocol ------------------------------------------------------------------------------

    @property
    def autopilot(self) -> Autopilot:
        hb = self.heartbeat
        return hb.autopilot if hb is not None and hb.autopilot is not None else Autopilot.ARDUPILOT

    def wait_heartbeat(self, timeout_s: float, idle: Idle = _no_idle) -> Heartbeat:
        self.wait(lambda: self.heartbeat is not None, timeout_s, "heartbeat", idle)
        assert self.heartbeat is not None
        return self.heartbeat

    def command(
        self,
        command: int,
        params: Iterable[float] = (),
        timeout_s: float = 10.0,
        retry_s: float = 1.0,
        idle: Idle = _no_idle,
    ) -> int:
        """COMMAND_LONG until ACCEPTED, retried every retry_s on no answer or a retryable
        refusal; returns ACCEPTED or raises LinkError with the last result."""
        params = tuple(params)
        deadline = self.clock() + timeout_s
        last: int | None = None
        attempt = 0
        while self.clock() < deadline:
            self._acks.clear()
            self.send(command_long(self.target_system, command, params, attempt))
            attempt += 1
            # After a retryable refusal this waits out retry_s too, rather than spin on it.
            resend_at = min(self.clock() + retry_s, deadline)
            while self.clock() < resend_at:
                self.poll(min(resend_at - self.clock(), 0.05))
                idle()
                results = [r for c, r in self._acks if c == command]
                self._acks.clear()
                for result in results:
                    last = result
                    if result == ACCEPTED:
                        return ACCEPTED
                    if result == IN_PROGRESS:
                        resend_at = deadline  # keep listening for the final answer
                    elif result in RETRYABLE:
                        self.counters["refused"] += 1
                    else:
                        raise LinkError(f"command {command} refused with result {result}")
        raise LinkError(
            f"vehicle {self.target_system}: command {command} not accepted within "
            f"{timeout_s:g} s (last result {last})"
        )

    def request_streams(
        self,
        rate_hz: float,
        timeout_s: float = 10.0,
        idle: Idle = _no_idle,
        legacy: bool = False,
    ) -> None:
        """Ask for position and attitude at rate_hz with SET_MESSAGE_INTERVAL; an autopilot
        that refuses it (or `legacy`) gets REQUEST_DATA_STREAM. Returns once positions arrive."""
        interval_us = 1e6 / rate_hz
        wanted = [(m, interval_us) for m in STREAMED] + [(m, 1e6) for m in STATUS_STREAMED]
        try:
            if legacy:
                raise LinkError("REQUEST_DATA_STREAM asked for")
            for msg_id, period in wanted:
                self.command(
                    dialect.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, period),
                    timeout_s=min(3.0, timeout_s), idle=idle,
                )  # fmt: skip
        except LinkError as exc:
            log.info("SET_MESSAGE_INTERVAL not used (%s); REQUEST_DATA_STREAM instead", exc)
            for stream in LEGACY_STREAMS:
                self.send(
                    dialect.MAVLink_request_data_stream_message(
                        self.target_system, AUTOPILOT_COMPONENT_ID, stream, round(rate_hz), 1
                    )
                )
        self.wait(lambda: self.fix is not None, timeout_s, "position telemetry", idle)

    def set_mode(self, mode: FlightMode, timeout_s: float, idle: Idle = _no_idle) -> None:
        """Switch mode, retried while refused (an EKF without position refuses GUIDED), and
        confirmed by the heartbeat."""
        deadline = self.clock() + timeout_s
        params = set_mode_params(self.autopilot, mode)
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                raise LinkError(f"vehicle {self.target_system}: mode {mode.value} not reached")
            self.command(dialect.MAV_CMD_DO_SET_MODE, params, timeout_s=remaining, idle=idle)
            try:
                self._wait_mode(mode, min(3.0, max(deadline - self.clock(), 0.0)), idle)
                return
            except LinkError:
                continue

    def arm(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        self.command(dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=timeout_s, idle=idle)
        self.wait(
            lambda: self.heartbeat is not None and self.heartbeat.armed, 5.0, "armed state", idle
        )

    def takeoff(self, relative_alt_m: float, timeout_s: float, idle: Idle = _no_idle) -> None:
        """MAV_CMD_NAV_TAKEOFF to relative_alt_m above home (PX4 takes it AMSL)."""
        alt = relative_alt_m
        if self.autopilot is Autopilot.PX4 and self.fix is not None:
            alt = self.fix.point.alt_m - self.fix.relative_alt_m + relative_alt_m
        self.command(
            dialect.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt),
            timeout_s=timeout_s, idle=idle,
        )  # fmt: skip

    def send_velocity(
        self, v_east: float, v_north: float, psi_rate: float, v_up: float = 0.0
    ) -> None:
        t = self.fix.time_boot_ms if self.fix is not None else 0
        self._setpoint_sent_ms = t
        self.send(velocity_setpoint(self.target_system, t, v_east, v_north, psi_rate, v_up))

    def keep_guided(self) -> None:
        """Call often while in guided mode with nothing to fly. PX4 leaves OFFBOARD without a
        setpoint stream, so it gets a hover setpoint every HOVER_PERIOD_MS of vehicle time (paced
        by telemetry, so a faster SITL gets them as often in its time, and a silent one none);
        ArduPilot's GUIDED holds by itself."""
        fix = self.fix
        if self.autopilot is not Autopilot.PX4 or fix is None:
            return
        last = self._setpoint_sent_ms
        if last is None or not 0 <= fix.time_boot_ms - last < HOVER_PERIOD_MS:
            self.send_velocity(0.0, 0.0, 0.0)

    def _keeping_guided(self, idle: Idle) -> Idle:
        def streaming() -> None:
            self.keep_guided()
            idle()

        return streaming

    def enter_guided(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """Switch to the mode the agent flies its setpoints in: GUIDED on ArduPilot; OFFBOARD on
        PX4, which refuses it unless setpoints already stream, so hover setpoints stream for
        OFFBOARD_PRESTREAM_MS of vehicle time first and go on during the switch."""
        if self.autopilot is Autopilot.PX4:
            streaming = self._keeping_guided(idle)
            self.wait(lambda: self.fix is not None, timeout_s, "position telemetry", idle)
            assert self.fix is not None
            start = self.fix.time_boot_ms
            self.wait(
                lambda: self.fix is not None
                and self.fix.time_boot_ms - start >= OFFBOARD_PRESTREAM_MS,
                timeout_s, "setpoint stream", streaming,
            )  # fmt: skip
            idle = streaming
        self.set_mode(FlightMode.GUIDED, timeout_s, idle)

    def hold(self, timeout_s: float = 5.0, idle: Idle = _no_idle) -> None:
        """Leave the vehicle holding where it is: on ArduPilot a GUIDED position target (no
        timeout, no RC needed), on PX4 AUTO.LOITER (with hover setpoints until it is there, so a
        slow switch cannot trip the offboard-loss failsafe first)."""
        if self.autopilot is Autopilot.PX4:
            self.set_mode(FlightMode.HOLD, timeout_s, self._keeping_guided(idle))
            return
        if self.fix is not None:
            self.send(
                position_hold_setpoint(self.target_system, self.fix.time_boot_ms, self.fix.point)
            )

    def return_to_launch(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """NAV_RETURN_TO_LAUNCH (ArduPilot RTL, PX4 AUTO.RTL), confirmed by the heartbeat."""
        self._mode_command(dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH, FlightMode.RTL, timeout_s, idle)

    def land(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """NAV_LAND (ArduPilot LAND, PX4 AUTO.LAND), confirmed by the heartbeat."""
        self._mode_command(dialect.MAV_CMD_NAV_LAND, FlightMode.LAND, timeout_s, idle)

    def _mode_command(self, command: int, mode: FlightMode, timeout_s: float, idle: Idle) -> None:
        deadline = self.clock() + timeout_s
        self.command(command, (), timeout_s=timeout_s, idle=idle)
        self._wait_mode(mode, max(deadline - self.clock(), 0.5), idle)

    def _wait_mode(self, mode: FlightMode, timeout_s: float, idle: Idle) -> None:
        wanted = custom_mode(self.autopilot, mode)
        self.wait(
            lambda: self.heartbeat is not None and self.heartbeat.custom_mode == wanted,
            timeout_s, f"mode {mode.value}", idle,
        )  # fmt: skip
