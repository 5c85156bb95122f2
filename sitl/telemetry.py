"""Pure state-to-message functions: what a SITL vehicle says about itself.

Every time field is simulated time since the vehicle booted. Positions go through
`agent.frames`: LOCAL_POSITION_NED is NED about the vehicle's home, GLOBAL_POSITION_INT the same
point on the WGS-84 ellipsoid (the home altitude is taken as both AMSL and ellipsoidal height;
the geoid separation is not modelled).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from agent import frames
from agent.mavlink.codec import Message, dialect
from sitl.dynamics import Snapshot

# Sensors the vehicle has, all enabled. No fence is present, but its health bit is set as on
# ArduPilot (healthy = not breached): MAVProxy reports a breach when that bit drops.
_SENSORS = (
    dialect.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | dialect.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | dialect.MAV_SYS_STATUS_SENSOR_3D_MAG
    | dialect.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | dialect.MAV_SYS_STATUS_SENSOR_GPS
    | dialect.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | dialect.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | dialect.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | dialect.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | dialect.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | dialect.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | dialect.MAV_SYS_STATUS_AHRS
    | dialect.MAV_SYS_STATUS_SENSOR_BATTERY
    | dialect.MAV_SYS_STATUS_PREARM_CHECK
)
# Until the (simulated) EKF is ready, position estimate and pre-arm health are reported bad.
_NOT_READY = (
    dialect.MAV_SYS_STATUS_AHRS
    | dialect.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | dialect.MAV_SYS_STATUS_PREARM_CHECK
)

# AUTOPILOT_VERSION.flight_sw_version: major << 24 | minor << 16 | patch << 8 | 255 (official).
FLIGHT_SW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # reported as ArduPilot 4.5.0
PX4_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0
CAPABILITIES = (
    dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | dialect.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | dialect.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | dialect.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
)


@dataclass(frozen=True)
class TargetEcho:
    """The setpoint being flown, as POSITION_TARGET_LOCAL_NED reports it (LOCAL_NED)."""

    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    yaw: float
    yaw_rate: float


@dataclass(frozen=True)
class VehicleStatus:
    """What telemetry needs to know of a vehicle besides its kinematics."""

    system_id: int
    home: frames.GeoPoint
    custom_mode: int
    mode_flags: int
    """HEARTBEAT base_mode flags of the flight mode (besides custom-mode and armed)."""
    armed: bool
    ready: bool
    landed_state: int
    target: TargetEcho | None
    autopilot: int
    """MAV_AUTOPILOT_* of the personality."""
    flight_sw_version: int
    param_capability: int
    """How parameter values travel (`sitl.params.ParamTable.param_capability`)."""
    glitch_east_m: float = 0.0
    glitch_north_m: float = 0.0
    """A GPS glitch: how far the reported position is off (SIM_GPS_GLITCH_E / _N)."""


def _ms(now_s: float) -> int:
    return int(now_s * 1000.0) & 0xFFFFFFFF


def _us(now_s: float) -> int:
    return int(now_s * 1e6)


def _cdeg_0_36000(angle_rad: float) -> int:
    return round(math.degrees(angle_rad) * 100.0) % 36000


def _position(snap: Snapshot, status: VehicleStatus) -> frames.GeoPoint:
    """Where the vehicle says it is (its estimate: the truth, unless a glitch is injected)."""
    east, north = snap.east + status.glitch_east_m, snap.north + status.glitch_north_m
    return frames.enu_to_geodetic(east, north, snap.alt, status.home)


def heartbeat(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    base = dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | status.mode_flags
    if status.armed:
        base |= dialect.MAV_MODE_FLAG_SAFETY_ARMED
    state = dialect.MAV_STATE_ACTIVE if status.armed else dialect.MAV_STATE_STANDBY
    return dialect.MAVLink_heartbeat_message(
        dialect.MAV_TYPE_QUADROTOR,
        status.autopilot,
        base,
        status.custom_mode,
        state,
        3,
    )


def sys_status(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    health = _SENSORS if status.ready else _SENSORS & ~_NOT_READY
    health |= dialect.MAV_SYS_STATUS_GEOFENCE
    return dialect.MAVLink_sys_status_message(
        _SENSORS, _SENSORS, health, 100, 12600, 1000 if status.armed else 0, 100, 0, 0, 0, 0, 0, 0
    )


def gps_raw_int(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    p = _position(snap, status)
    alt_mm = round(p.alt_m * 1000.0)
    return dialect.MAVLink_gps_raw_int_message(
        _us(now_s),
        dialect.GPS_FIX_TYPE_3D_FIX,
        frames.deg_to_e7(p.lat_deg),
        frames.deg_to_e7(p.lon_deg),
        alt_mm,
        80,  # HDOP x100
        120,
        round(snap.speed * 100.0),
        _cdeg_0_36000(frames.psi_to_yaw(snap.course)),
        14,
        alt_mm,
        300,
        500,
        100,
        0,
        0,
    )


def global_position_int(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    p = _position(snap, status)
    vn, ve, vd = frames.enu_to_ned(snap.vel_east, snap.vel_north, snap.climb)
    return dialect.MAVLink_global_position_int_message(
        _ms(now_s),
        frames.deg_to_e7(p.lat_deg),
        frames.deg_to_e7(p.lon_deg),
        round(p.alt_m * 1000.0),
        round(snap.alt * 1000.0),
        round(vn * 100.0),
        round(ve * 100.0),
        round(vd * 100.0),
        _cdeg_0_36000(frames.psi_to_yaw(snap.yaw)),
    )


def local_position_ned(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    east, north = snap.east + status.glitch_east_m, snap.north + status.glitch_north_m
    x, y, z = frames.enu_to_ned(east, north, snap.alt)
    vx, vy, vz = frames.enu_to_ned(snap.vel_east, snap.vel_north, snap.climb)
    return dialect.MAVLink_local_position_ned_message(_ms(now_s), x, y, z, vx, vy, vz)


def attitude(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    roll, pitch = snap.tilt()
    return dialect.MAVLink_attitude_message(
        _ms(now_s),
        roll,
        pitch,
        frames.psi_to_yaw(snap.yaw),
        0.0,
        0.0,
        frames.psi_rate_to_yaw_rate(snap.yaw_rate),
    )


def vfr_hud(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    heading = round(math.degrees(frames.psi_to_yaw(snap.yaw))) % 360
    throttle = 0 if snap.on_ground else 50
    return dialect.MAVLink_vfr_hud_message(
        snap.speed, snap.speed, heading, throttle, status.home.alt_m + snap.alt, snap.climb
    )


def extended_sys_state(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    return dialect.MAVLink_extended_sys_state_message(
        dialect.MAV_VTOL_STATE_UNDEFINED, status.landed_state
    )


def home_position(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    h = status.home
    return dialect.MAVLink_home_position_message(
        frames.deg_to_e7(h.lat_deg),
        frames.deg_to_e7(h.lon_deg),
        round(h.alt_m * 1000.0),
        0.0,
        0.0,
        0.0,
        [1.0, 0.0, 0.0, 0.0],
        0.0,
        0.0,
        0.0,
        _us(now_s),
    )


def battery_status(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    cells = [4200, 4200, 4200] + [65535] * 7
    return dialect.MAVLink_battery_status_message(
        0,
        dialect.MAV_BATTERY_FUNCTION_ALL,
        dialect.MAV_BATTERY_TYPE_LIPO,
        32767,
        cells,
        1000 if status.armed else 0,
        -1,
        -1,
        100,
        0,
        dialect.MAV_BATTERY_CHARGE_STATE_OK,
        [0, 0, 0, 0],
        0,
        0,
    )


def position_target_local_ned(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    t = status.target
    if t is None:
        return None
    return dialect.MAVLink_position_target_local_ned_message(
        _ms(now_s),
        dialect.MAV_FRAME_LOCAL_NED,
        t.type_mask,
        t.x,
        t.y,
        t.z,
        t.vx,
        t.vy,
        t.vz,
        0.0,
        0.0,
        0.0,
        t.yaw,
        t.yaw_rate,
    )


def autopilot_version(status: VehicleStatus, snap: Snapshot, now_s: float) -> Message:
    return dialect.MAVLink_autopilot_version_message(
        CAPABILITIES | status.param_capability,
        status.flight_sw_version,
        0,
        0,
        0,
        [0] * 8,
        [0] * 8,
        [0] * 8,
        0,
        0,
        status.system_id,
        [0] * 18,
    )


Builder = Callable[[VehicleStatus, Snapshot, float], Message]

BUILDERS: dict[int, Builder] = {
    dialect.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    dialect.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    dialect.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    dialect.MAVLINK_MSG_ID_ATTITUDE: attitude,
    dialect.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    dialect.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    dialect.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
    dialect.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: position_target_local_ned,
    dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
}
"""Message id -> builder; a builder may return None when it has nothing to say."""

DEFAULT_RATES_HZ: dict[int, float] = {
    dialect.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    dialect.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    dialect.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 5.0,
    dialect.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    dialect.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    dialect.MAVLINK_MSG_ID_HOME_POSITION: 0.2,
    dialect.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    dialect.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 2.0,
}
"""Streams sent unasked (simulated time), changeable with SET_MESSAGE_INTERVAL."""

PX4_DEFAULT_RATES_HZ: dict[int, float] = {
    dialect.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    dialect.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    dialect.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
    dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    dialect.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    dialect.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    dialect.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    dialect.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    dialect.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.5,
}
"""The same streams at the rates of PX4's 'Normal' MAVLink mode (the GCS link's default)."""

# REQUEST_DATA_STREAM groups, after ArduPilot's stream assignment.
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    dialect.MAV_DATA_STREAM_EXTENDED_STATUS: (
        dialect.MAVLINK_MSG_ID_SYS_STATUS,
        dialect.MAVLINK_MSG_ID_GPS_RAW_INT,
        dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        dialect.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    ),
    dialect.MAV_DATA_STREAM_POSITION: (
        dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    ),
    dialect.MAV_DATA_STREAM_EXTRA1: (dialect.MAVLINK_MSG_ID_ATTITUDE,),
    dialect.MAV_DATA_STREAM_EXTRA2: (dialect.MAVLINK_MSG_ID_VFR_HUD,),
    dialect.MAV_DATA_STREAM_EXTRA3: (dialect.MAVLINK_MSG_ID_BATTERY_STATUS,),
}
