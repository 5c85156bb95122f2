"""The SITL vehicle and fleet core on simulated time, no sockets: deterministic and fast."""

from __future__ import annotations

import cmath
import math
from collections.abc import Iterator

import numpy as np
import pytest

from agent import frames
from agent.mavlink.codec import MavCodec, SigningConfig, dialect
from agent.mavlink.modes import CopterMode as Mode
from agent.vehicle import VehicleLimits
from sitl import dynamics
from sitl.autopilot import ArduCopterVehicle as Vehicle
from tests.support.fleet_sim import GUIDED, HOME, MASK_POS, MASK_VEL_YAW, MASK_VEL_YAWRATE, Sim
from tests.support.hostile import hostile_message


@pytest.fixture
def sim() -> Iterator[Sim]:
    yield Sim()


def test_streams_every_default_message(sim: Sim) -> None:
    sim.run(5.2)
    kinds = {m.get_type() for m in sim.telemetry[0]}
    for name in (
        "HEARTBEAT",
        "SYS_STATUS",
        "GPS_RAW_INT",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "ATTITUDE",
        "VFR_HUD",
        "EXTENDED_SYS_STATE",
        "HOME_POSITION",
        "BATTERY_STATUS",
    ):
        assert name in kinds
    beats = [m for m in sim.telemetry[0] if m.get_type() == "HEARTBEAT"]
    assert len(beats) in (5, 6)  # 1 Hz
    hb = beats[-1]
    assert (hb.type, hb.autopilot) == (
        dialect.MAV_TYPE_QUADROTOR,
        dialect.MAV_AUTOPILOT_ARDUPILOTMEGA,
    )
    assert hb.custom_mode == Mode.STABILIZE
    assert sim.last("LOCAL_POSITION_NED").time_boot_ms == pytest.approx(5000, abs=300)


def test_takeoff_guided_velocity_moves_north_east_and_yaws_clockwise(sim: Sim) -> None:
    sim.fly(10.0)
    ext = sim.last("EXTENDED_SYS_STATE")
    assert ext.landed_state == dialect.MAV_LANDED_STATE_IN_AIR
    assert sim.last("HEARTBEAT").base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED
    start = sim.snap()
    yaw0 = sim.last("ATTITUDE").yaw
    for _ in range(20):  # 4 s of north + east at 5 Hz, turning clockwise at 0.3 rad/s
        sim.setpoint(MASK_VEL_YAWRATE, vx=3.0, vy=2.0, yaw_rate=0.3)
        sim.run(0.2)
    sim.run(0.1)
    lp = sim.last("LOCAL_POSITION_NED")
    x0, y0, _ = frames.enu_to_ned(start.east, start.north, start.alt)
    assert lp.x - x0 > 2.0 and lp.y - y0 > 1.0  # moved north and east
    assert lp.vx == pytest.approx(3.0, abs=0.3) and lp.vy == pytest.approx(2.0, abs=0.3)
    assert lp.z == pytest.approx(-10.0, abs=0.1)  # altitude held
    att = sim.last("ATTITUDE")
    assert att.yawspeed == pytest.approx(0.3, abs=1e-6)
    assert frames.wrap_pi(att.yaw - yaw0) == pytest.approx(0.3 * 4.1, abs=0.1)  # clockwise
    target = sim.last("POSITION_TARGET_LOCAL_NED")
    assert (target.vx, target.vy, target.type_mask) == (3.0, 2.0, MASK_VEL_YAWRATE)


def test_guided_velocity_stops_three_seconds_after_last_setpoint(sim: Sim) -> None:
    sim.fly()
    # A 4 m/s step settles in about 4.5 s (WPNAV_ACCEL 2.5 m/s/s, then 0.5 s = accel / jerk to
    # 0.1 %): longer than GUID_TIMEOUT, so it is streamed; the last setpoint goes 0.2 s before.
    sim.stream(MASK_VEL_YAW, 5.0, vx=4.0, yaw=0.0)
    sim.run(2.7)  # 2.9 s after the last setpoint: still flying it
    assert sim.snap().speed == pytest.approx(4.0, abs=0.05)
    assert sim.core.vehicles[0].counters["guided_timeouts"] == 0
    sim.run(0.2)  # past GUID_TIMEOUT = 3 s: stop and hold
    assert sim.core.vehicles[0].counters["guided_timeouts"] == 1
    sim.run(1.0)  # braking, at no more than WPNAV_ACCEL over the at most 1.1 s since
    accel = sim.core.model.gains(0).accel_max_mps2
    assert 4.0 - accel * 1.1 < sim.snap().speed < 4.0
    sim.run(5.5)  # the integrator unwinds the drag it had learnt: within 0.1 m/s by 6.2 s
    assert sim.snap().speed < 0.1
    assert sim.core.vehicles[0].counters["guided_timeouts"] == 1
    assert sim.core.vehicles[0].mode == Mode.GUIDED
    assert sim.snap().alt == pytest.approx(10.0, abs=0.1)


def test_guid_timeout_param_changes_the_timeout(sim: Sim) -> None:
    sim.fly()
    replies = sim.send(dialect.MAVLink_param_set_message(1, 1, b"GUID_TIMEOUT", 1.0, 9))
    assert replies[0].param_value == pytest.approx(1.0)
    sim.setpoint(MASK_VEL_YAW, vy=4.0, yaw=0.0)
    sim.run(1.5)
    assert sim.core.vehicles[0].counters["guided_timeouts"] == 1


def test_body_frame_velocity_is_rotated_by_yaw(sim: Sim) -> None:
    sim.fly()
    sim.setpoint(MASK_VEL_YAW, vx=0.0, vy=0.0, yaw=math.pi / 2)  # face east
    sim.run(4.0)
    assert sim.last("ATTITUDE").yaw == pytest.approx(math.pi / 2, abs=0.02)
    # Forward at 2 m/s, streamed for the 7.2 s a 2 m/s step takes to settle within 1 %.
    sim.stream(MASK_VEL_YAWRATE, 8.0, frame=dialect.MAV_FRAME_BODY_NED, vx=2.0)
    lp = sim.last("LOCAL_POSITION_NED")
    assert lp.vy == pytest.approx(2.0, abs=0.02) and abs(lp.vx) < 0.02  # forward is east now


def test_position_setpoint_flies_there(sim: Sim) -> None:
    sim.fly()
    sim.setpoint(MASK_POS, x=-20.0, y=15.0, z=-20.0)
    sim.run(15.0)
    lp = sim.last("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((-20.0, 15.0, -20.0), abs=0.3)


def test_global_int_setpoint_matches_local(sim: Sim) -> None:
    sim.fly()
    goal = frames.ned_to_geodetic(30.0, -10.0, -15.0, HOME)
    sim.send(
        dialect.MAVLink_set_position_target_global_int_message(
            0,
            1,
            1,
            dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
            MASK_POS,
            frames.deg_to_e7(goal.lat_deg),
            frames.deg_to_e7(goal.lon_deg),
            15.0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )
    )
    sim.run(15.0)
    lp = sim.last("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((30.0, -10.0, -15.0), abs=0.3)


def test_global_and_local_position_agree(sim: Sim) -> None:
    sim.fly(12.0)
    sim.setpoint(MASK_POS, x=40.0, y=-25.0, z=-12.0)
    sim.run(15.0)
    gp, lp = sim.last("GLOBAL_POSITION_INT"), sim.last("LOCAL_POSITION_NED")
    point = frames.GeoPoint(frames.e7_to_deg(gp.lat), frames.e7_to_deg(gp.lon), gp.alt / 1000.0)
    n, e, d = frames.geodetic_to_ned(point, HOME)
    assert (n, e, d) == pytest.approx((lp.x, lp.y, lp.z), abs=0.05)
    assert gp.relative_alt == pytest.approx(-lp.z * 1000.0, abs=20)


def test_arming_refused_until_ready_then_accepted() -> None:
    sim = Sim(ready_after_s=2.0)
    failed = dialect.MAV_RESULT_FAILED
    assert sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1) == failed
    assert any(m.get_type() == "STATUSTEXT" and "PreArm" in m.text for m in sim.replies)
    assert sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED) == failed
    sim.run(0.5)
    prearm = dialect.MAV_SYS_STATUS_PREARM_CHECK
    assert not sim.last("SYS_STATUS").onboard_control_sensors_health & prearm
    sim.run(1.6)
    assert sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED) == dialect.MAV_RESULT_ACCEPTED
    assert sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1) == dialect.MAV_RESULT_ACCEPTED
    sim.run(1.1)
    assert sim.last("SYS_STATUS").onboard_control_sensors_health & prearm


def test_mode_and_arming_refusals(sim: Sim) -> None:
    res = dialect
    assert sim.ack(res.MAV_CMD_DO_SET_MODE, 1, 99) == res.MAV_RESULT_FAILED  # unknown mode
    assert sim.ack(res.MAV_CMD_DO_SET_MODE, 0, GUIDED) == res.MAV_RESULT_UNSUPPORTED  # no custom
    assert sim.ack(res.MAV_CMD_DO_SET_MODE, math.nan, GUIDED) == res.MAV_RESULT_DENIED
    assert (
        sim.ack(res.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == res.MAV_RESULT_FAILED
    )  # disarmed
    assert sim.ack(res.MAV_CMD_DO_SET_MODE, 1, int(Mode.RTL)) == res.MAV_RESULT_ACCEPTED
    assert sim.ack(res.MAV_CMD_COMPONENT_ARM_DISARM, 1) == res.MAV_RESULT_FAILED  # RTL not armable
    assert sim.ack(res.MAV_CMD_DO_SET_MODE, 1, GUIDED) == res.MAV_RESULT_ACCEPTED
    assert sim.ack(res.MAV_CMD_COMPONENT_ARM_DISARM, 1) == res.MAV_RESULT_ACCEPTED
    assert sim.ack(res.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, math.nan) == res.MAV_RESULT_DENIED
    assert sim.ack(res.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1e6) == res.MAV_RESULT_DENIED
    assert sim.ack(res.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == res.MAV_RESULT_ACCEPTED
    sim.run(4.0)
    assert sim.ack(res.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == res.MAV_RESULT_FAILED  # flying
    assert sim.ack(res.MAV_CMD_COMPONENT_ARM_DISARM, 0) == res.MAV_RESULT_FAILED  # in the air
    assert sim.ack(res.MAV_CMD_COMPONENT_ARM_DISARM, 2) == res.MAV_RESULT_UNSUPPORTED
    assert sim.ack(12345) == res.MAV_RESULT_UNSUPPORTED
    set_mode = sim.send(dialect.MAVLink_set_mode_message(1, 1, int(Mode.LOITER)))
    assert [(m.command, m.result) for m in set_mode if m.get_type() == "COMMAND_ACK"] == [
        (dialect.MAVLINK_MSG_ID_SET_MODE, res.MAV_RESULT_ACCEPTED)
    ]
    assert sim.core.vehicles[0].mode == Mode.LOITER


def test_force_disarm_in_flight_and_fall(sim: Sim) -> None:
    sim.fly(5.0)
    assert sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == dialect.MAV_RESULT_ACCEPTED
    sim.run(3.0)
    assert sim.snap().alt == 0.0 and not sim.core.vehicles[0].armed


@pytest.mark.slow
def test_land_disarms_and_rtl_returns_home(sim: Sim) -> None:
    sim.fly(10.0)
    sim.setpoint(MASK_POS, x=20.0, y=20.0, z=-10.0)
    sim.run(10.0)
    assert sim.ack(dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH) == dialect.MAV_RESULT_ACCEPTED
    highest = 0.0
    for _ in range(20):  # climbs to RTL_ALT = 15 m first, then returns at that altitude
        sim.run(0.5)
        highest = max(highest, sim.snap().alt)
    assert highest == pytest.approx(15.0, abs=0.2)
    sim.run(30.0)
    s = sim.snap()
    assert math.hypot(s.east, s.north) < 0.6 and s.alt == 0.0
    assert not sim.core.vehicles[0].armed
    sim2 = Sim()
    sim2.fly(4.0)
    assert sim2.ack(dialect.MAV_CMD_NAV_LAND) == dialect.MAV_RESULT_ACCEPTED
    sim2.run(1.0)
    assert sim2.last("EXTENDED_SYS_STATE").landed_state == dialect.MAV_LANDED_STATE_LANDING
    sim2.run(10.0)
    assert sim2.snap().alt == 0.0 and not sim2.core.vehicles[0].armed


def test_auto_disarm_on_the_ground(sim: Sim) -> None:
    sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    sim.run(9.5)
    assert sim.core.vehicles[0].armed
    sim.run(1.0)
    assert not sim.core.vehicles[0].armed


def test_parameter_protocol(sim: Sim) -> None:
    values = sim.send(dialect.MAVLink_param_request_list_message(1, 1))
    assert len(values) == values[0].param_count >= 10
    assert [v.param_index for v in values] == list(range(len(values)))
    names = {v.param_id: v.param_value for v in values}
    assert names["WPNAV_SPEED"] == 1000.0 and names["GUID_TIMEOUT"] == 3.0
    # The horizontal velocity loop is ArduCopter's, with its stock parameters.
    assert names["WPNAV_ACCEL"] == 250.0 and names["PSC_JERK_XY"] == 5.0
    assert names["ANGLE_MAX"] == 3000.0 and names["SIM_TAU_ATT"] == pytest.approx(0.2)
    gone = {"SIM_TAU_SPD", "SIM_TAU_CRS", "SIM_SNAP_SPD", "SIM_SPD_MIN", "SIM_LAT_ACC"}
    assert not (gone | {"SIM_TURN_DEG"}) & names.keys()
    for name, value, gain, si in (
        ("WPNAV_ACCEL", 400.0, "accel_max_mps2", 4.0),
        ("PSC_JERK_XY", 8.0, "jerk_max_mps3", 8.0),
        ("ANGLE_MAX", 4500.0, "lean_max_rad", math.radians(45.0)),
        ("SIM_TAU_ATT", 0.3, "tau_attitude_s", 0.3),
    ):
        ok = sim.send(dialect.MAVLink_param_set_message(1, 1, name.encode(), value, 9))
        assert ok[0].param_value == pytest.approx(value)
        assert getattr(sim.core.model.gains(0), gain) == pytest.approx(si)
    for name, bad, kept in (  # outside the table's range: refused, the value set above kept
        ("WPNAV_ACCEL", 40.0, 400.0),
        ("PSC_JERK_XY", 0.5, 8.0),
        ("PSC_JERK_XY", 25.0, 8.0),
        ("ANGLE_MAX", 500.0, 4500.0),
        ("ANGLE_MAX", 9000.0, 4500.0),
        ("SIM_TAU_ATT", 0.0, 0.3),
    ):
        refused = sim.send(dialect.MAVLink_param_set_message(1, 1, name.encode(), bad, 9))
        assert refused[0].param_value == pytest.approx(kept)
    stock = {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0, "SIM_TAU_ATT": 0.2}
    for name, value in stock.items():
        sim.send(dialect.MAVLink_param_set_message(1, 1, name.encode(), value, 9))
    assert vars(sim.core.model.gains(0)) == pytest.approx(vars(dynamics.Gains()))  # float32
    by_name = sim.send(dialect.MAVLink_param_request_read_message(1, 1, b"WPNAV_SPEED", -1))
    by_index = sim.send(
        dialect.MAVLink_param_request_read_message(1, 1, b"", by_name[0].param_index)
    )
    assert by_index[0].param_id == "WPNAV_SPEED"
    assert sim.send(dialect.MAVLink_param_request_read_message(1, 1, b"NOPE", -1)) == []
    ok = sim.send(dialect.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 300.0, 9))
    assert ok[0].param_value == 300.0
    for bad in (math.nan, 1e9, -5.0):
        refused = sim.send(dialect.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", bad, 9))
        assert refused[0].param_value == 300.0  # echo of the unchanged value
    refused = sim.send(dialect.MAVLink_param_set_message(1, 1, b"SYSID_THISMAV", 7, 9))
    assert refused[0].param_value == 1.0
    assert sim.core.model.limits(0).speed_max_mps == pytest.approx(3.0)
    sim.fly()
    top = 0.0
    for _ in range(40):  # 8 s: a 3 m/s step is within 1 % of it by 7.4 s
        sim.setpoint(MASK_VEL_YAW, vx=8.0)
        sim.run(0.2)
        top = max(top, sim.snap().speed)
    assert sim.snap().speed == pytest.approx(3.0, abs=0.03)  # the new speed limit holds
    # The setpoint is cut to it; the vehicle overshoots it a little as its position loop
    # catches up the lag, as the firmware does (5.14 m/s on a 5 m/s step).
    assert 3.0 < top <= 3.0 * 1.04


def test_message_interval_and_data_streams(sim: Sim) -> None:
    att = dialect.MAVLINK_MSG_ID_ATTITUDE
    assert sim.ack(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, att, 500_000) == 0
    sim.run(2.01)
    assert sum(m.get_type() == "ATTITUDE" for m in sim.telemetry[0]) in (4, 5)
    assert sim.ack(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, att, -1) == 0
    sim.telemetry[0].clear()
    sim.run(1.0)
    assert not any(m.get_type() == "ATTITUDE" for m in sim.telemetry[0])
    # As ArduPilot: a message it does not stream is FAILED, and HEARTBEAT cannot be switched off.
    assert sim.ack(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == dialect.MAV_RESULT_FAILED
    hb = dialect.MAVLINK_MSG_ID_HEARTBEAT
    assert sim.ack(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, hb, -1) == dialect.MAV_RESULT_DENIED
    sim.telemetry[0].clear()
    sim.run(2.0)
    assert any(m.get_type() == "HEARTBEAT" for m in sim.telemetry[0])
    assert sim.ack(dialect.MAV_CMD_SET_MESSAGE_INTERVAL, att, math.nan) == dialect.MAV_RESULT_DENIED
    sim.send(dialect.MAVLink_request_data_stream_message(1, 1, dialect.MAV_DATA_STREAM_ALL, 20, 1))
    sim.telemetry[0].clear()
    sim.run(1.0)
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for m in sim.telemetry[0]) in (20, 21)
    assert sum(m.get_type() == "ATTITUDE" for m in sim.telemetry[0]) in (20, 21)


def test_request_message_and_capabilities(sim: Sim) -> None:
    replies = sim.send(
        dialect.MAVLink_command_long_message(
            1,
            1,
            dialect.MAV_CMD_REQUEST_MESSAGE,
            0,
            dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0,
            0,
            0,
            0,
            0,
            0,
        )
    )
    kinds = [m.get_type() for m in replies]
    assert "AUTOPILOT_VERSION" in kinds and "COMMAND_ACK" in kinds
    version = next(m for m in replies if m.get_type() == "AUTOPILOT_VERSION")
    assert version.capabilities & dialect.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    home = sim.send(
        dialect.MAVLink_command_long_message(
            1, 1, dialect.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    hp = next(m for m in home if m.get_type() == "HOME_POSITION")
    assert hp.latitude == frames.deg_to_e7(HOME.lat_deg)
    assert sim.ack(dialect.MAV_CMD_REQUEST_MESSAGE, 60000) == dialect.MAV_RESULT_FAILED
    assert sim.ack(dialect.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0


def test_command_int_takeoff_amsl(sim: Sim) -> None:
    sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    replies = sim.send(
        dialect.MAVLink_command_int_message(
            1,
            1,
            dialect.MAV_FRAME_GLOBAL_INT,
            dialect.MAV_CMD_NAV_TAKEOFF,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            HOME.alt_m + 6.0,
        )
    )
    assert replies[0].result == dialect.MAV_RESULT_ACCEPTED
    sim.run(7.0)
    assert sim.snap().alt == pytest.approx(6.0, abs=0.1)


def test_ftp_is_refused_with_a_nak(sim: Sim) -> None:
    payload = bytes([5, 0, 0, 4, 0, 0, 0, 0, 0, 0, 0, 0]).ljust(251, b"\0")  # OpenFileRO, seq 5
    replies = sim.send(dialect.MAVLink_file_transfer_protocol_message(0, 1, 1, list(payload)))
    body = bytes(replies[0].payload)
    assert body[0] == 6 and body[3] == 129 and body[5] == 4 and body[12] == 10  # NAK FileNotFound


@pytest.mark.parametrize(
    "fields",
    [
        {"vx": math.nan},
        {"vy": math.inf},
        {"vx": 1e6},
        {"yaw_rate": math.nan},
        {"yaw_rate": 1e3},
    ],
)
def test_bad_setpoints_are_ignored_and_counted(sim: Sim, fields: dict[str, float]) -> None:
    sim.fly()
    sim.setpoint(MASK_VEL_YAWRATE, **fields)
    sim.run(1.0)
    v = sim.core.vehicles[0]
    assert v.counters["setpoint_invalid"] == 1 and v.setpoint is None
    assert np.isfinite(sim.core.state.horizontal).all() and sim.snap().speed == 0.0


def test_unsupported_masks_and_frames_are_counted(sim: Sim) -> None:
    sim.fly()
    sim.setpoint(0x0000)  # accelerations too
    sim.setpoint(0x0FFE)  # x only
    sim.setpoint(0x0FFF)  # nothing at all
    sim.setpoint(MASK_VEL_YAW, frame=dialect.MAV_FRAME_GLOBAL)  # wrong frame for LOCAL_NED
    sim.setpoint(MASK_POS, z=-1e6)  # absurd altitude
    v = sim.core.vehicles[0]
    assert v.counters["setpoint_unsupported"] == 4 and v.counters["setpoint_invalid"] == 1
    assert v.setpoint is None


def test_setpoints_outside_guided_are_ignored(sim: Sim) -> None:
    sim.fly()
    sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, int(Mode.LOITER))
    sim.setpoint(MASK_VEL_YAW, vx=3.0)
    sim.run(1.0)
    assert sim.snap().speed == 0.0
    assert sim.core.vehicles[0].counters["setpoint_not_guided"] == 1


def test_messages_for_other_systems_are_ignored() -> None:
    sim = Sim(n=2)
    replies = sim.send(
        dialect.MAVLink_command_long_message(
            2, 1, dialect.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        ),
        index=0,
    )
    assert replies == [] and sim.core.vehicles[0].counters["other_target"] == 1


def test_garbage_is_counted_not_raised(sim: Sim) -> None:
    rng = np.random.default_rng(1)
    good = sim.gcs.encode(dialect.MAVLink_param_request_list_message(1, 1))
    for _ in range(300):
        sim.send_raw(rng.bytes(int(rng.integers(0, 300))))
        mutated = bytearray(good)
        mutated[int(rng.integers(0, len(mutated)))] ^= 1 << int(rng.integers(0, 8))
        sim.send_raw(bytes(mutated))
        sim.send_raw(good[: int(rng.integers(0, len(good)))])
    counters = sim.core.link_counters[0]
    assert counters["bad_packets"] > 300
    assert sim.core.faults[0] == 0


def test_one_failing_vehicle_does_not_stop_the_others(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    sim = Sim(n=3)
    broken = sim.core.vehicles[1]

    def explode(*args: object) -> None:
        raise RuntimeError("simulated vehicle fault")

    monkeypatch.setattr(broken, "control", explode)
    monkeypatch.setattr(broken, "handle", explode)
    sim.send(dialect.MAVLink_param_request_list_message(2, 1), index=1)
    sim.run(2.0)
    assert sim.core.faults[1] > 0 and sim.core.faults[0] == sim.core.faults[2] == 0
    assert any(m.get_type() == "HEARTBEAT" for m in sim.telemetry[0])
    assert any(m.get_type() == "HEARTBEAT" for m in sim.telemetry[2])


def test_a_non_finite_state_is_contained_to_its_vehicle() -> None:
    sim = Sim(n=3)
    sim.core.state.alt[1] = math.nan
    sim.core.state.horizontal[1, 0] = math.inf
    sim.run(0.1)
    assert np.isfinite(sim.core.state.alt).all() and np.isfinite(sim.core.state.horizontal).all()
    assert sim.core.faults == {1: 1}


def test_signing_accepts_signed_and_refuses_unsigned() -> None:
    key = bytes(range(32))
    sim = Sim(signing=SigningConfig(key))
    arm = dialect.MAVLink_command_long_message(
        1, 1, dialect.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED, 0, 0, 0, 0, 0
    )
    assert sim.send(arm) == []  # the GCS codec does not sign: refused silently
    assert sim.core.link_counters[0]["unsigned_rejected"] == 1
    radio = dialect.MAVLink_radio_status_message(200, 200, 100, 0, 0, 0, 0)
    sim.send(radio)  # RADIO_STATUS may come unsigned
    assert sim.core.link_counters[0]["unsigned_rejected"] == 1
    signed_gcs = MavCodec(255, 190, SigningConfig(key, link_id=1), wall_clock=lambda: 1.7e9)
    packets, _ = sim.core.receive(0, signed_gcs.encode(arm))
    acks = [m for p in packets.to_sender for m in signed_gcs.decode(p).messages]
    assert acks[0].result == dialect.MAV_RESULT_ACCEPTED and acks[0]._signed
    wrong = MavCodec(255, 190, SigningConfig(bytes(32)), wall_clock=lambda: 1.7e9)
    packets, _ = sim.core.receive(0, wrong.encode(arm))
    assert packets.to_sender == []
    assert sim.core.link_counters[0]["unsigned_rejected"] == 2


def test_dynamics_limits_and_ground() -> None:
    state = dynamics.FleetState.zeros(2)
    model = dynamics.FleetModel(
        [VehicleLimits(), VehicleLimits(speed_max_mps=2.0)], [dynamics.Gains()] * 2
    )
    cmd = dynamics.FleetCommands.hold(2)
    cmd.motors_on[:] = True
    cmd.alt_target[:] = 5.0
    cmd.vel_east[:] = 9.0
    for _ in range(750):
        state = dynamics.step(state, cmd, model, 0.02)
    assert state.alt == pytest.approx([5.0, 5.0], abs=0.05)
    assert state.horizontal[:, 2] == pytest.approx([9.0, 2.0], rel=0.01)
    cmd.motors_on[:] = False
    for _ in range(200):
        state = dynamics.step(state, cmd, model, 0.02)
    assert (state.alt == 0.0).all() and (state.horizontal[:, 2] == 0.0).all()


def test_vehicle_refuses_bad_construction() -> None:
    with pytest.raises(ValueError, match="system id"):
        Vehicle(0, HOME)
    with pytest.raises(ValueError, match="ready_after"):
        Vehicle(1, HOME, ready_after_s=math.nan)
    assert Vehicle(1, HOME).mode == Mode.STABILIZE


@pytest.mark.slow
def test_hostile_messages_cause_no_fault_and_it_still_flies() -> None:
    sim = Sim(n=2)
    rng = np.random.default_rng(7)
    sim.fly()
    for i in range(6000):
        sim.send(hostile_message(rng, int(rng.choice([0, 1, 1, 2]))))
        if i % 20 == 0:
            sim.run(0.02)
    assert sim.core.faults == {}
    assert np.isfinite(sim.core.state.horizontal).all() and np.isfinite(sim.core.state.alt).all()
    assert sim.core.vehicles[0].counters["setpoint_unsupported"] > 100
    # Put back what the fuzz may legally have changed, then fly again.
    # (hostile_message sets WPNAV_SPEED, GUID_TIMEOUT, PSC_JERK_XY and SIM_TAU_ATT by name)
    stock = {"WPNAV_SPEED": 1000.0, "GUID_TIMEOUT": 3.0, "PSC_JERK_XY": 5.0, "SIM_TAU_ATT": 0.2}
    for name, value in stock.items():
        sim.send(dialect.MAVLink_param_set_message(1, 1, name.encode(), value, 9))
    assert vars(sim.core.model.gains(0)) == pytest.approx(vars(dynamics.Gains()))  # float32
    sim.ack(dialect.MAV_CMD_DO_SET_MODE, 1, int(Mode.STABILIZE))
    sim.ack(dialect.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    sim.run(5.0)
    sim.fly(5.0)
    sim.stream(MASK_VEL_YAW, 8.0, vx=2.0)  # a 2 m/s step is within 1 % by 7.2 s
    assert sim.last("LOCAL_POSITION_NED").vx == pytest.approx(2.0, abs=0.02)


def test_attitude_tilts_into_the_acceleration_and_the_drag(sim: Sim) -> None:
    sim.fly()
    sim.telemetry[0].clear()
    gains = sim.core.model.gains(0)
    lean_max = gains.lean_max_rad
    # A 5 m/s step: a second in, the target accelerates at WPNAV_ACCEL and the airframe leans
    # further, for the drag and for the lag its loop catches up; never past ANGLE_MAX.
    ramp_lean = math.atan(gains.accel_max_mps2 / dynamics.GRAVITY_MPS2)
    sim.stream(MASK_VEL_YAW, 1.0, vx=5.0, yaw=0.0)  # accelerate north while facing north
    att = sim.last("ATTITUDE")
    assert -lean_max < att.pitch < -ramp_lean and abs(att.roll) < 1e-3  # nose down
    # Face west, fly north (north is right). Settled, the lean holds the drag off, as a real
    # multicopter cruises leaning (ArduCopter's telemetry: 10-12 degrees at 5 m/s).
    sim.stream(MASK_VEL_YAW, 9.0, vx=5.0, yaw=-math.pi / 2)
    att = sim.last("ATTITUDE")
    cruise_lean = math.atan(gains.drag_per_s * 5.0 / dynamics.GRAVITY_MPS2)
    assert att.roll == pytest.approx(cruise_lean, abs=0.01) and abs(att.pitch) < 0.005
    sim.stream(MASK_VEL_YAW, 1.2, vx=0.0, yaw=-math.pi / 2)  # brake, still at 3 m/s
    att = sim.last("ATTITUDE")
    # Decelerating = accelerating south = to the left: left wing down (the drag brakes too).
    assert att.roll < -0.05 and abs(att.pitch) < 1e-3
    attitudes = [m for m in sim.telemetry[0] if m.get_type() == "ATTITUDE"]
    leans = [math.atan(math.hypot(math.tan(m.roll), math.tan(m.pitch))) for m in attitudes]
    assert len(leans) > 50 and max(leans) <= lean_max + 1e-3


def test_fixed_velocity_with_yaw_rate_flies_straight_while_the_body_turns(sim: Sim) -> None:
    sim.fly()
    # 8 s of the same north velocity with a yaw rate, at 5 Hz (a 4 m/s step is within 1 % by
    # 7.6 s)
    sim.stream(MASK_VEL_YAWRATE, 8.0, vx=4.0, yaw_rate=0.5)
    lp, att = sim.last("LOCAL_POSITION_NED"), sim.last("ATTITUDE")
    assert lp.vx == pytest.approx(4.0, abs=0.04) and abs(lp.vy) < 1e-3  # course stays north
    assert att.yawspeed == pytest.approx(0.5)


def velocity_loop_response(gains: dynamics.Gains, rate: float) -> complex:
    """The velocity the loop holds for a unit setpoint turning at `rate`: its linear transfer
    function at s = j rate, unsaturated. The shaping is first order, K / (s + K), K = jerk /
    accel; the cascade C(s) (1 + P_pos / s), C = P + I / s + D s w_f / (s + w_f), flies an
    airframe (s + drag)(1 + tau s) with the target acceleration s fed forward."""
    s = 1j * rate
    k = gains.jerk_max_mps3 / gains.accel_max_mps2
    w_f = 2.0 * math.pi * dynamics.VEL_D_FILTER_HZ
    cascade = (gains.vel_p_per_s + gains.vel_i_per_s2 / s + gains.vel_d * s * w_f / (s + w_f)) * (
        1.0 + gains.pos_p_per_s / s
    )
    airframe = (s + gains.drag_per_s) * (1.0 + gains.tau_attitude_s * s)
    return k / (s + k) * (s + cascade) / (airframe + cascade)


def test_turning_setpoint_stream_is_followed_with_a_bounded_lag(sim: Sim) -> None:
    """As ArduCopter: a velocity stream turning at a steady rate is not predicted, it is
    followed. Unsaturated (the turn needs speed * rate = 2 m/s/s < WPNAV_ACCEL), the loop is
    linear, so the course settles behind the turning setpoint by the phase of its response at
    the turn rate (less half the 0.2 s stream period it holds each one for), and the speed at
    its gain."""
    sim.fly()
    rate, speed, period = 0.4, 5.0, 0.2  # turning clockwise seen from above (NED yaw sense)
    gains = sim.core.model.gains(0)
    response = velocity_loop_response(gains, rate)
    lag = -cmath.phase(response) - rate * period / 2.0
    held = speed * abs(response)
    errors, speeds, accels = [], [], []
    for k in range(100):  # 20 s, 8 rad of turn
        heading = rate * period * k  # of the velocity, clockwise from north
        vx, vy = speed * math.cos(heading), speed * math.sin(heading)
        sim.setpoint(MASK_VEL_YAWRATE, vx=vx, vy=vy, yaw_rate=rate)
        sim.run(period)
        s = sim.snap()
        # The course behind the setpoint held, just before the next one comes.
        errors.append(frames.wrap_pi(frames.psi_to_yaw(s.course) - heading))
        speeds.append(s.speed)
        accels.append(math.hypot(s.accel_east, s.accel_north))
    steady = slice(50, None)  # after 10 s: the 5 m/s start-up step has settled
    # lagging, and no more (the 20 ms physics step adds a few mrad to the continuous loop's)
    assert errors[steady] == pytest.approx([-lag] * 50, abs=0.015)
    # a steady lag, not a growing one (the integrator, its slowest mode, settles the last mrad)
    assert max(errors[steady]) - min(errors[steady]) < 2e-3
    assert speeds[steady] == pytest.approx([held] * 50, abs=0.02)  # the speed held
    assert max(accels) <= gains.lean_accel_mps2 + 1e-9


@pytest.mark.parametrize("frame", [dialect.MAV_FRAME_BODY_NED, dialect.MAV_FRAME_BODY_OFFSET_NED])
def test_body_frame_position_is_turned_by_the_yaw(sim: Sim, frame: int) -> None:
    """As ArduPilot: BODY_NED and BODY_OFFSET_NED positions are forward/right of the vehicle."""
    sim.fly()
    start = sim.last("LOCAL_POSITION_NED")
    yaw = frames.psi_to_yaw(sim.snap().yaw)
    sim.setpoint(MASK_POS, frame=frame, x=12.0, y=0.0, z=0.0)
    sim.run(12.0)
    north, east = frames.body_to_ned(12.0, 0.0, yaw)
    lp = sim.last("LOCAL_POSITION_NED")
    assert (lp.x, lp.y) == pytest.approx((start.x + north, start.y + east), abs=0.4)


def test_stop_before_run_still_ends_it() -> None:
    """A signal that lands between start-up and the serving loop must not be lost."""
    from sitl.fleet import FleetServer

    server = FleetServer(Sim(base_port=0).core)
    server.open()
    try:
        server.stop()
        server.run()  # returns at once instead of serving forever
    finally:
        server.close()


def test_a_malformed_command_row_is_contained_to_its_vehicle() -> None:
    sim = Sim(n=2)
    broken = sim.core.vehicles[0]
    broken.control = lambda snap, now: (0.0, 0.0)  # type: ignore[method-assign,assignment,return-value]
    sim.run(1.0)  # the fleet keeps ticking
    assert sim.core.faults[0] >= 1 and sim.core.faults[1] == 0
    assert any(m.get_type() == "HEARTBEAT" for m in sim.telemetry[1])
