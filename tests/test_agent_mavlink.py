"""The agent's MAVLink adapter against a real `sitl-fleet` process over UDP loopback."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agent import frames
from agent.mavlink.codec import Message, dialect
from agent.mavlink.link import LinkError, MavlinkLink
from agent.mavlink.messages import own_state
from agent.mavlink.modes import Autopilot, FlightMode, custom_mode
from agent.vehicle import ARDUCOPTER_PARAMS, response_from_params
from sitl.process import FleetProcess
from tests.support.fleet import placed_fleet_args
from tests.support.scenarios import ORIGIN

pytestmark = pytest.mark.slow

OFFSET = (30.0, 40.0)  # the vehicle's home, east/north of the mission origin
SPEEDUP = 10.0


@contextlib.contextmanager
def one_vehicle(tmp_path: Path, *extra: str) -> Iterator[MavlinkLink]:
    """A one-vehicle sitl-fleet process (EKF ready after 4 s) and a link to it."""
    args = placed_fleet_args(tmp_path, ORIGIN, [OFFSET], SPEEDUP, "--ready-after", "4", *extra)
    with FleetProcess(args) as fleet:
        host, port = fleet.addresses[1]
        mav = MavlinkLink(f"udpout:{host}:{port}", target_system=1, source_system=1)
        try:
            yield mav
        finally:
            mav.close()


@pytest.fixture
def link(tmp_path: Path) -> Iterator[MavlinkLink]:
    with one_vehicle(tmp_path) as mav:
        yield mav


def collect(link: MavlinkLink, vehicle_s: float, timeout_s: float = 10.0) -> list[Message]:
    """Messages received while the vehicle's clock advances by vehicle_s."""
    assert link.fix is not None
    end = link.fix.time_boot_ms + vehicle_s * 1000
    out: list[Message] = []
    deadline = time.monotonic() + timeout_s
    while link.fix.time_boot_ms < end:
        assert time.monotonic() < deadline, "vehicle time did not advance"
        out.extend(link.poll(0.05))
    return out


def fly(link: MavlinkLink, v_east: float, v_north: float, rate: float, vehicle_s: float) -> None:
    assert link.fix is not None
    end = link.fix.time_boot_ms + vehicle_s * 1000

    def streaming() -> None:
        link.send_velocity(v_east, v_north, rate)

    link.wait(lambda: link.fix is not None and link.fix.time_boot_ms >= end, 10.0, "t", streaming)


def take_off(link: MavlinkLink, alt: float) -> None:
    link.wait_heartbeat(5.0)
    link.request_streams(20.0, 5.0)
    link.set_mode(FlightMode.GUIDED, 10.0)
    link.arm(5.0)
    link.takeoff(alt, 5.0)
    link.wait(lambda: link.fix is not None and link.fix.relative_alt_m >= alt - 0.3, 10.0,
              "altitude", lambda: None)  # fmt: skip


def test_heartbeat_streams_and_frames_agree_with_sitl(link: MavlinkLink) -> None:
    hb = link.wait_heartbeat(5.0)
    assert hb.autopilot is not None and hb.autopilot.value == "ardupilot"
    assert not hb.armed
    link.request_streams(20.0, 5.0)
    msgs = collect(link, 2.0)
    positions = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    attitudes = [m for m in msgs if m.get_type() == "ATTITUDE"]
    assert len(positions) >= 2 * 15 and len(attitudes) >= 2 * 15  # asked 20 Hz, >= 10 needed
    local = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert link.fix is not None
    state = own_state(link.fix, link.yaw, ORIGIN)
    # The mission frame from the geodetic fix = the vehicle's local NED about its home + home.
    assert state.x == pytest.approx(OFFSET[0] + local.y, abs=0.05)
    assert state.y == pytest.approx(OFFSET[1] + local.x, abs=0.05)
    assert state.heading == pytest.approx(math.pi / 2, abs=1e-3)  # SITL starts facing north


def test_request_data_stream_fallback_gives_the_rate(link: MavlinkLink) -> None:
    link.wait_heartbeat(5.0)
    link.request_streams(20.0, 5.0, legacy=True)
    msgs = collect(link, 2.0)
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) >= 2 * 15
    assert sum(m.get_type() == "ATTITUDE" for m in msgs) >= 2 * 15


def test_guided_is_retried_until_the_ekf_is_ready_then_flies_the_right_way(
    link: MavlinkLink,
) -> None:
    take_off(link, 10.0)
    assert link.counters["refused"] >= 1  # GUIDED refused before the EKF was ready
    assert link.heartbeat is not None and link.heartbeat.armed and link.heartbeat.custom_mode == 4
    assert link.fix is not None
    start = own_state(link.fix, link.yaw, ORIGIN)
    yaw0 = link.yaw
    fly(link, 4.0, 0.0, 0.5, 3.0)  # east, turning counter-clockwise
    moved = own_state(link.fix, link.yaw, ORIGIN)
    assert moved.x - start.x > 6.0
    assert abs(moved.y - start.y) < 1.0
    assert moved.heading == pytest.approx(0.0, abs=0.1)  # course east
    assert yaw0 is not None and link.yaw is not None
    assert frames.wrap_pi(link.yaw - yaw0) < -0.5  # CCW psi rate = yaw decreasing (NED)
    fly(link, 0.0, 4.0, 0.0, 4.0)  # a 90 degree turn at 4 m/s: about 2.5 s at 2.5 m/s^2
    north = own_state(link.fix, link.yaw, ORIGIN)
    assert north.y - moved.y > 6.0
    assert north.up == pytest.approx(10.0, abs=0.5)  # altitude held with vz = 0
    link.hold()  # at the point where it is now
    # Beyond GUIDED's 3 s velocity timeout the point target holds. From 4 m/s the vehicle
    # brakes 4-5 m past the point, flies back and swings through it once more (the cascade's
    # integrator unwinds the drag it had learned): 0.2 m/s at 8 s, under 0.06 m/s from 9.5 s.
    collect(link, 11.0)
    still = own_state(link.fix, link.yaw, ORIGIN)
    assert math.hypot(still.x - north.x, still.y - north.y) < 1.0
    assert still.speed < 0.1
    link.land(5.0)
    link.wait(lambda: link.fix is not None and link.fix.relative_alt_m < 0.2, 10.0, "land",
              lambda: None)  # fmt: skip


def test_refused_command_fails_at_its_deadline(link: MavlinkLink) -> None:
    link.wait_heartbeat(5.0)
    link.request_streams(20.0, 5.0)
    with pytest.raises(LinkError, match="not accepted"):
        link.takeoff(10.0, timeout_s=1.5)  # disarmed: refused, retried, then given up


def test_px4_path_hold_arm_takeoff_offboard_and_the_abort_modes(tmp_path: Path) -> None:
    """The agent's PX4 sequence against the SITL's PX4 personality: Hold (refused until the EKF
    is ready), arm, NAV_TAKEOFF (AMSL), OFFBOARD after a setpoint stream, velocity flight, and
    the abort actions as PX4 modes."""
    with one_vehicle(tmp_path, "--autopilot", "px4") as link:
        hb = link.wait_heartbeat(5.0)
        assert hb.autopilot is Autopilot.PX4
        link.request_streams(20.0, 5.0)
        link.set_mode(FlightMode.HOLD, 10.0)
        assert link.counters["refused"] >= 1  # TEMPORARILY_REJECTED before the EKF is ready
        link.arm(5.0)
        link.takeoff(10.0, 5.0)
        link.wait(lambda: link.fix is not None and link.fix.relative_alt_m >= 9.7, 15.0,
                  "altitude", lambda: None)  # fmt: skip
        link.wait(lambda: link.heartbeat is not None
                  and link.heartbeat.custom_mode == custom_mode(Autopilot.PX4, FlightMode.HOLD),
                  5.0, "Hold after the takeoff", lambda: None)  # fmt: skip
        link.enter_guided(10.0)
        assert link.heartbeat is not None and link.heartbeat.custom_mode == 6 << 16  # OFFBOARD
        assert link.fix is not None
        start = own_state(link.fix, link.yaw, ORIGIN)
        fly(link, 4.0, 0.0, 0.0, 3.0)
        moved = own_state(link.fix, link.yaw, ORIGIN)
        assert moved.x - start.x > 6.0 and abs(moved.y - start.y) < 1.0
        assert moved.up == pytest.approx(10.0, abs=0.5)
        # Guided with nothing to fly: keep_guided's hover setpoints hold OFFBOARD past
        # COM_OF_LOSS_T (1 s), where a silent link would fail safe.
        end = link.fix.time_boot_ms + 4000  # (braking from 4 m/s: 0.22 m/s at 3 s, < 0.1 at 4 s)
        link.wait(lambda: link.fix is not None and link.fix.time_boot_ms >= end, 10.0, "hover",
                  link.keep_guided)  # fmt: skip
        assert link.heartbeat.custom_mode == 6 << 16
        assert own_state(link.fix, link.yaw, ORIGIN).speed < 0.3
        for abort, mode in ((link.hold, FlightMode.HOLD), (link.return_to_launch, FlightMode.RTL),
                            (link.land, FlightMode.LAND)):  # fmt: skip
            abort(5.0)
            assert link.heartbeat.custom_mode == custom_mode(Autopilot.PX4, mode)
        link.wait(lambda: link.heartbeat is not None and not link.heartbeat.armed, 20.0,
                  "disarmed after landing", lambda: None)  # fmt: skip


def test_the_agent_reads_its_vehicles_velocity_loop_and_a_changed_parameter(
    link: MavlinkLink,
) -> None:
    """The parameters the agent derives its MPC's vehicle model from, read from the SITL's
    ArduCopter over the parameter protocol: its stock values, then a ground station's change."""
    link.wait_heartbeat(10.0)
    values = link.read_params(ARDUCOPTER_PARAMS, 5.0)
    assert values == {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0,
                      "WPNAV_SPEED": 1000.0}  # fmt: skip
    stock = response_from_params(False, values)
    assert stock is not None and stock.source == "ArduCopter parameters"
    assert (stock.accel_limit_mps2, stock.lag_s) == pytest.approx((2.5, 0.7))
    link.send(
        dialect.MAVLink_param_set_message(
            1, 1, b"WPNAV_ACCEL", 500.0, dialect.MAV_PARAM_TYPE_REAL32
        )
    )
    link.wait(
        lambda: link.param_values.get("WPNAV_ACCEL") == 500.0, 5.0, "PARAM_VALUE", lambda: None
    )
    brisk = response_from_params(False, link.read_params(ARDUCOPTER_PARAMS, 5.0))
    assert brisk is not None and brisk.accel_limit_mps2 == pytest.approx(5.0)
    assert link.read_params(("NO_SUCH_PARAM",), 1.5) == {}  # answered by silence, bounded
