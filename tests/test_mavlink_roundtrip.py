"""The one MAVLink adapter, end to end through real packets: what the agent encodes, the SITL's
autopilots read as meant; what the SITL's telemetry says, the agent and the ground station
decode to the same state; the mode tables agree on every side."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent import frames
from agent.mavlink.codec import MavCodec, Message, dialect
from agent.mavlink.messages import own_state, position_fix, velocity_setpoint
from agent.mavlink.modes import Autopilot, FlightMode, custom_mode, mode_label, mode_name
from gcs.live import MavlinkWatch
from sitl.autopilot import ArduCopterVehicle, Px4Vehicle
from sitl.autopilot.setpoints import LOCAL_FRAMES, Target, local_target
from sitl.dynamics import Snapshot
from sitl.telemetry import VehicleStatus, global_position_int, heartbeat

HOME = frames.GeoPoint(40.8518, 14.2681, 12.0)
SPEED = st.floats(-20.0, 20.0, allow_nan=False)
ANGLE = st.floats(-math.pi, math.pi, allow_nan=False)


def over_the_wire(msg: Message) -> Message:
    """Encode with one endpoint, decode with another, as a real link does."""
    data = MavCodec(7, 1).encode(msg)
    decoded = MavCodec(255, 190).decode(data).messages
    assert len(decoded) == 1
    return decoded[0]


def status(custom: int = 4, autopilot: int = dialect.MAV_AUTOPILOT_ARDUPILOTMEGA) -> VehicleStatus:
    return VehicleStatus(
        system_id=7, home=HOME, custom_mode=custom, mode_flags=0, armed=True, ready=True,
        landed_state=dialect.MAV_LANDED_STATE_IN_AIR, target=None, autopilot=autopilot,
        flight_sw_version=0, param_capability=0,
    )  # fmt: skip


@given(ve=SPEED, vn=SPEED, rate=st.floats(-2.0, 2.0, allow_nan=False), yaw=ANGLE)
def test_agent_velocity_setpoint_is_flown_as_meant_by_the_sitl(
    ve: float, vn: float, rate: float, yaw: float
) -> None:
    msg = over_the_wire(velocity_setpoint(7, 1234, ve, vn, rate, v_up=0.5))
    snap = Snapshot(0.0, 0.0, 0.0, 0.0, 20.0, 0.0, yaw, 0.0)
    target = local_target(msg, snap, LOCAL_FRAMES)
    assert isinstance(target, Target)
    assert target.position is None and target.yaw is None and target.use_rate
    assert target.velocity is not None
    east, north, up = target.velocity
    # float32 on the wire: a few micrometres per second
    assert east == pytest.approx(ve, abs=1e-5) and north == pytest.approx(vn, abs=1e-5)
    assert up == pytest.approx(0.5, abs=1e-6)
    assert frames.yaw_rate_to_psi_rate(msg.yaw_rate) == pytest.approx(rate, abs=1e-6)


@given(
    east=st.floats(-3000.0, 3000.0), north=st.floats(-3000.0, 3000.0),
    speed=st.floats(0.5, 15.0), course=ANGLE,
)  # fmt: skip
def test_sitl_position_reads_the_same_in_agent_and_ground_station(
    east: float, north: float, speed: float, course: float
) -> None:
    snap = Snapshot(east, north, speed, course, 25.0, 0.0, course, 0.0)
    msg = over_the_wire(global_position_int(status(), snap, 12.5))
    fix = position_fix(msg)
    assert fix is not None and fix.time_boot_ms == 12500
    agent_view = own_state(fix, None, HOME)
    # 1e-7 degree is 1.1 cm; cm/s velocity steps
    assert agent_view.x == pytest.approx(east, abs=0.03)
    assert agent_view.y == pytest.approx(north, abs=0.03)
    assert agent_view.up == pytest.approx(25.0, abs=0.002)
    assert agent_view.speed == pytest.approx(speed, abs=0.02)
    assert math.cos(agent_view.heading - course) == pytest.approx(1.0, abs=1e-3)

    watch = MavlinkWatch({1: ("127.0.0.1", 9)}, HOME)  # nothing is sent: decoding only
    try:
        codec = MavCodec(7, 1)
        watch.receive(1, codec.encode(heartbeat(status(), snap, 12.5)), 0.0)
        assert watch.receive(1, codec.encode(msg), 0.0)
        seen = watch.vehicles[1]
    finally:
        watch.close()
    assert seen.system_id == 7 and seen.mode == "GUIDED" and seen.armed
    assert seen.xyz == (agent_view.x, agent_view.y, agent_view.up)
    assert (seen.speed, seen.heading) == (agent_view.speed, agent_view.heading)


@pytest.mark.parametrize("vehicle_class", [ArduCopterVehicle, Px4Vehicle])
@pytest.mark.parametrize("mode", list(FlightMode))
def test_mode_tables_agree_between_agent_sitl_and_ground_station(
    vehicle_class: type[ArduCopterVehicle] | type[Px4Vehicle], mode: FlightMode
) -> None:
    autopilot = Autopilot.PX4 if vehicle_class is Px4Vehicle else Autopilot.ARDUPILOT
    number = custom_mode(autopilot, mode)
    known = {int(m) for m in type(vehicle_class.BOOT_MODE)}
    assert number in known  # the SITL's personality flies the mode the agent asks for
    beat = over_the_wire(heartbeat(status(number, vehicle_class.AUTOPILOT), Snapshot(
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), 0.0))  # fmt: skip
    assert mode_name(beat) == mode_label(autopilot, number)
    if autopilot is Autopilot.PX4:
        assert mode_name(beat) == mode.value.upper()
