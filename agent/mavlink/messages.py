"""MAVLink messages <-> the swarm's states and commands: pure converters, no sockets.

Telemetry in (GLOBAL_POSITION_INT -> `PositionFix` -> `OwnState` in the mission frame, through
`agent.frames` only), commands out (velocity and hold setpoints, COMMAND_LONG, heartbeats), and
the header of a packet read without decoding it. The agent, the SITL's tests and the ground
station decode and build these messages here and nowhere else.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

from agent import frames
from agent.guidance.geometry import COURSE_MIN_SPEED_MPS
from agent.mavlink.codec import Message, dialect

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


def param_name(raw: object) -> str:
    """A PARAM_* message's param_id as text (pymavlink gives str or NUL-padded bytes)."""
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)
    return text.split("\x00", 1)[0].strip()


def gcs_heartbeat() -> Message:
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
    )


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


class PacketHeader(NamedTuple):
    """The header fields of one MAVLink packet the watch reads without decoding it."""

    msg_id: int
    seq: int
    system: int
    size: int
    """Bytes of the whole packet (header, payload, checksum, signature)."""


def packet_header(data: bytes) -> PacketHeader | None:
    """The header of the MAVLink (v1 or v2) packet at the start of `data`, or None if it does
    not start with one. Nothing is checked beyond the framing: no checksum, no signature."""
    if len(data) >= 8 and data[0] == 0xFE:  # v1: STX LEN SEQ SYS COMP MSGID payload CRC
        return PacketHeader(data[5], data[2], data[3], data[1] + 8)
    if len(data) >= 12 and data[0] == 0xFD:
        # v2: STX LEN INCOMPAT COMPAT SEQ SYS COMP MSGID(3, little-endian) payload CRC [SIG]
        signed = data[2] & 0x01
        msg_id = data[7] | data[8] << 8 | data[9] << 16
        return PacketHeader(msg_id, data[4], data[5], data[1] + 12 + (13 if signed else 0))
    return None
