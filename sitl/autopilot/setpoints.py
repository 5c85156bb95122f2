"""SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT: which fields a setpoint uses, whether they are
sane, and the setpoint they make in the mission convention about home.

Pure: a decoded message and the vehicle's snapshot (or home) go in, a `Target` or the `Refusal`
a vehicle counts comes out; `accepted_setpoint` turns an accepted target into the `Setpoint` flown.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple

from agent import frames
from agent.mavlink.codec import Message, dialect
from sitl import telemetry
from sitl.autopilot.common import finite
from sitl.dynamics import Snapshot

# Sanity bounds on setpoints; beyond them a setpoint is refused as absurd.
MAX_SETPOINT_SPEED_MPS = 100.0
MAX_SETPOINT_RANGE_M = 100_000.0
MAX_SETPOINT_ALT_M = 10_000.0
MIN_SETPOINT_ALT_M = -1_000.0
MAX_SETPOINT_YAW_RATE_RPS = 20.0

LOCAL_FRAMES = frozenset(
    {
        dialect.MAV_FRAME_LOCAL_NED,
        dialect.MAV_FRAME_LOCAL_OFFSET_NED,
        dialect.MAV_FRAME_BODY_NED,
        dialect.MAV_FRAME_BODY_OFFSET_NED,
    }
)
"""The local frames ArduPilot flies."""
PX4_LOCAL_FRAMES = frozenset({dialect.MAV_FRAME_LOCAL_NED, dialect.MAV_FRAME_BODY_NED})
BODY_FRAMES = frozenset({dialect.MAV_FRAME_BODY_NED, dialect.MAV_FRAME_BODY_OFFSET_NED})
GLOBAL_AMSL_FRAMES = frozenset({dialect.MAV_FRAME_GLOBAL, dialect.MAV_FRAME_GLOBAL_INT})
GLOBAL_REL_FRAMES = frozenset(
    {dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT, dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
)

Vector = tuple[float, float, float]


@dataclass
class Setpoint:
    """The latest accepted setpoint, converted to the mission convention about home."""

    position: Vector | None
    velocity: Vector | None
    yaw: float | None
    yaw_rate: float | None
    received_s: float
    echo: telemetry.TargetEcho


class MaskUse(NamedTuple):
    """The fields of a setpoint its type mask says to use."""

    position: bool
    velocity: bool
    yaw: bool
    yaw_rate: bool


class Refusal(enum.Enum):
    """Why a setpoint is not flown; the value is the vehicle's counter."""

    UNSUPPORTED = "setpoint_unsupported"
    """A frame or type mask the vehicle does not fly."""
    INVALID = "setpoint_invalid"
    """Not finite, or beyond the sanity bounds."""


@dataclass(frozen=True)
class Target:
    """A setpoint's fields in the mission convention (ENU about home, psi), before it is
    accepted."""

    position: Vector | None
    velocity: Vector | None
    yaw: float | None
    use_rate: bool


def parse_mask(type_mask: int) -> MaskUse | None:
    """The fields a type mask uses, or None when unsupported.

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
    return MaskUse(use_pos, use_vel, use_yaw, use_rate)


def _valid(msg: Message, use: MaskUse, enu_position: Vector | None = None) -> bool:
    """Whether the fields `use` names (the position from x, y, z; a global one already in ENU
    as enu_position) are finite and within the sanity bounds."""
    ok = True
    if use.position:
        ok = finite(msg.x, msg.y, msg.z)
        ok = ok and max(abs(msg.x), abs(msg.y)) <= MAX_SETPOINT_RANGE_M
        ok = ok and MIN_SETPOINT_ALT_M <= -msg.z <= MAX_SETPOINT_ALT_M
    if enu_position is not None:
        e, n, u = enu_position
        ok = ok and max(abs(e), abs(n)) <= MAX_SETPOINT_RANGE_M
        ok = ok and MIN_SETPOINT_ALT_M <= u <= MAX_SETPOINT_ALT_M
    if use.velocity:
        ok = ok and finite(msg.vx, msg.vy, msg.vz)
        ok = ok and max(abs(msg.vx), abs(msg.vy), abs(msg.vz)) <= MAX_SETPOINT_SPEED_MPS
    if use.yaw:
        ok = ok and finite(msg.yaw)
    if use.yaw_rate:
        ok = ok and finite(msg.yaw_rate) and abs(msg.yaw_rate) <= MAX_SETPOINT_YAW_RATE_RPS
    return ok


def local_target(msg: Message, snap: Snapshot, frames_flown: frozenset[int]) -> Target | Refusal:
    """A SET_POSITION_TARGET_LOCAL_NED read as ArduPilot reads it, for a vehicle flying the
    local frames `frames_flown`."""
    frame = msg.coordinate_frame
    use = parse_mask(msg.type_mask) if frame in frames_flown else None
    if use is None:
        return Refusal.UNSUPPORTED
    if not _valid(msg, use):
        return Refusal.INVALID
    yaw_ned = frames.psi_to_yaw(snap.yaw)
    position = None
    if use.position:
        x, y = msg.x, msg.y
        if frame in BODY_FRAMES:  # ArduPilot turns BODY_NED positions with the yaw too
            x, y = frames.body_to_ned(msg.x, msg.y, yaw_ned)
        if frame == dialect.MAV_FRAME_LOCAL_NED:
            position = frames.ned_to_enu(x, y, msg.z)
        else:  # offsets from the current position, as ArduPilot reads them
            e, n, u = frames.ned_to_enu(x, y, msg.z)
            position = (snap.east + e, snap.north + n, snap.alt + u)
    velocity = None
    if use.velocity:
        vx, vy = msg.vx, msg.vy
        if frame in BODY_FRAMES:  # forward/right -> north/east with the current yaw
            vx, vy = frames.body_to_ned(msg.vx, msg.vy, yaw_ned)
        velocity = frames.ned_to_enu(vx, vy, msg.vz)
    yaw = None
    if use.yaw:
        yaw_abs = msg.yaw + (yaw_ned if frame == dialect.MAV_FRAME_BODY_OFFSET_NED else 0.0)
        yaw = frames.yaw_to_psi(yaw_abs)
    return Target(position, velocity, yaw, use.yaw_rate)


def global_target(msg: Message, home: frames.GeoPoint) -> Target | Refusal:
    """A SET_POSITION_TARGET_GLOBAL_INT about `home`."""
    frame = msg.coordinate_frame
    flown = frame in GLOBAL_AMSL_FRAMES or frame in GLOBAL_REL_FRAMES
    use = parse_mask(msg.type_mask) if flown else None
    if use is None:
        return Refusal.UNSUPPORTED
    position = None
    if use.position:
        alt = msg.alt if frame in GLOBAL_AMSL_FRAMES else msg.alt + home.alt_m
        try:
            point = frames.GeoPoint(msg.lat_int * 1e-7, msg.lon_int * 1e-7, alt)
        except ValueError:
            return Refusal.INVALID
        position = frames.geodetic_to_enu(point, home)
    if not _valid(msg, use._replace(position=False), position):
        return Refusal.INVALID
    velocity = frames.ned_to_enu(msg.vx, msg.vy, msg.vz) if use.velocity else None
    yaw = frames.yaw_to_psi(msg.yaw) if use.yaw else None
    return Target(position, velocity, yaw, use.yaw_rate)


def accepted_setpoint(msg: Message, target: Target, now_s: float) -> Setpoint:
    """The setpoint an accepted target makes, with its echo."""
    position, velocity, yaw = target.position, target.velocity, target.yaw
    use_rate = target.use_rate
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
    return Setpoint(position, velocity, yaw, yaw_rate, now_s, echo)
