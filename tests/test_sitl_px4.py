"""The SITL's PX4 personality (`sitl-fleet --autopilot px4`) on simulated time, in process: mode
encoding, OFFBOARD entry and loss, takeoff to an AMSL altitude, arming rules, landing."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent.mavlink.codec import dialect
from agent.mavlink.modes import Px4Mode, px4_custom_mode
from agent.scenario import load_scenario
from sitl.autopilot import Px4Vehicle
from sitl.params import float_bits_as_int, int_as_float_bits
from sitl.process import FleetProcess
from tests.support.fleet import fleet_args
from tests.support.fleet_sim import HOME, MASK_VEL_YAWRATE, Sim
from tests.support.hostile import hostile_message
from tests.support.scenarios import S1_N3, s1_n3_of
from tests.support.swarm import SwarmRun

C = dialect
ACCEPTED = C.MAV_RESULT_ACCEPTED
REJECTED = C.MAV_RESULT_TEMPORARILY_REJECTED
CUSTOM = C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAIN_AUTO, MAIN_OFFBOARD = 4, 6
SUB_TAKEOFF, SUB_LOITER, SUB_RTL, SUB_LAND = 2, 3, 5, 6


def px4_sim(**config: object) -> Sim:
    return Sim(autopilot="px4", **config)


def px4_sim_with(**params: float) -> Sim:
    """A PX4 vehicle with these parameters set over MAVLink, half a second on."""
    sim = px4_sim()
    for name, value in params.items():
        sim.send(C.MAVLink_param_set_message(1, 1, name.encode(), value, 9))
    sim.run(0.5)
    return sim


def vehicle(sim: Sim) -> Px4Vehicle:
    v = sim.core.vehicles[0]
    assert isinstance(v, Px4Vehicle)
    return v


def set_mode(sim: Sim, main: int, sub: int = 0) -> int:
    return sim.ack(C.MAV_CMD_DO_SET_MODE, CUSTOM, main, sub)


def hover(sim: Sim, seconds: float, rate_hz: float = 10.0, **velocity: float) -> None:
    """Stream velocity setpoints (LOCAL_NED, with yaw rate) for `seconds` at rate_hz."""
    for _ in range(round(seconds * rate_hz)):
        sim.setpoint(MASK_VEL_YAWRATE, **velocity)
        sim.run(1.0 / rate_hz)


def take_off(sim: Sim, alt: float) -> None:
    """Arm in Hold, NAV_TAKEOFF to alt above home (param7 AMSL), wait until held there."""
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert sim.ack(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                   HOME.alt_m + alt) == ACCEPTED  # fmt: skip
    sim.run(alt / 1.5 + 4.0)
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER
    assert sim.snap().alt == pytest.approx(alt, abs=0.15)


def enter_offboard(sim: Sim) -> None:
    hover(sim, 1.0)
    assert set_mode(sim, MAIN_OFFBOARD) == ACCEPTED


def test_heartbeat_is_px4_with_its_mode_encoding() -> None:
    sim = px4_sim()
    sim.run(1.1)
    hb = sim.last("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (C.MAV_TYPE_QUADROTOR, C.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == (MAIN_AUTO << 16) | (SUB_LOITER << 24)  # boots in Hold
    assert hb.base_mode & CUSTOM and not hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED
    assert set_mode(sim, MAIN_AUTO, SUB_LAND) == ACCEPTED
    sim.run(1.0)
    assert sim.last("HEARTBEAT").custom_mode == 6 << 24 | 4 << 16 == Px4Mode.AUTO_LAND
    # SET_MODE (the message) carries the whole custom_mode; PX4 acks it as DO_SET_MODE.
    replies = sim.send(C.MAVLink_set_mode_message(1, CUSTOM, px4_custom_mode(2)))
    ack = next(m for m in replies if m.get_type() == "COMMAND_ACK")
    assert (ack.command, ack.result) == (C.MAV_CMD_DO_SET_MODE, ACCEPTED)
    assert vehicle(sim).mode == Px4Mode.ALTCTL
    assert set_mode(sim, MAIN_AUTO, 1) == REJECTED  # AUTO.READY: "unsupported auto mode"
    assert set_mode(sim, MAIN_AUTO, SUB_RTL + 40) == REJECTED
    assert set_mode(sim, 9) == ACCEPTED and vehicle(sim).mode == Px4Mode.ALTCTL  # no such main
    assert set_mode(sim, MAIN_AUTO, 4) == REJECTED  # AUTO.MISSION without a mission
    assert sim.ack(C.MAV_CMD_DO_SET_MODE, CUSTOM, math.nan, 0) == C.MAV_RESULT_DENIED
    assert sim.ack(C.MAV_CMD_DO_SET_MODE, CUSTOM, 7, math.nan) == ACCEPTED  # sub mode unset
    assert vehicle(sim).mode == Px4Mode.STABILIZED


def test_offboard_is_refused_without_a_setpoint_stream_and_accepted_with_one() -> None:
    sim = px4_sim()
    sim.run(0.5)
    assert set_mode(sim, MAIN_OFFBOARD) == REJECTED
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    take_off(sim, 5.0)
    assert set_mode(sim, MAIN_OFFBOARD) == REJECTED  # still nothing streamed
    hover(sim, 1.0)
    sim.run(1.05)  # the stream stopped more than COM_OF_LOSS_T (1 s) ago
    assert set_mode(sim, MAIN_OFFBOARD) == REJECTED
    enter_offboard(sim)
    sim.run(0.5)
    hb = sim.last("HEARTBEAT")
    assert hb.custom_mode == MAIN_OFFBOARD << 16 and hb.base_mode & C.MAV_MODE_FLAG_SAFETY_ARMED


def test_offboard_flies_velocity_and_yaw_rate_as_guided_does() -> None:
    """The same setpoint stream gives the same flight in PX4 OFFBOARD and ArduPilot GUIDED when
    PX4's velocity loop has ArduCopter's limits (the same loop; PX4's stock ones are faster)."""
    px4 = px4_sim_with(MPC_ACC_HOR_MAX=2.5, MPC_JERK_MAX=5.0, MPC_TILTMAX_AIR=30.0)
    ardupilot = Sim()
    assert vars(px4.core.model.gains(0)) == pytest.approx(vars(ardupilot.core.model.gains(0)))
    take_off(px4, 10.0)
    enter_offboard(px4)
    ardupilot.fly(10.0)
    ardupilot.run(px4.core.now_s - ardupilot.core.now_s)  # the same time in the air
    start = [s.snap() for s in (px4, ardupilot)]
    for k in range(40):  # 4 s east then turning north, yawing counter-clockwise in NED
        for s in (px4, ardupilot):
            s.setpoint(MASK_VEL_YAWRATE, vx=0.1 * k, vy=3.0, yaw_rate=-0.2)
            s.run(0.1)
    moved = [(s.snap().east - a.east, s.snap().north - a.north, s.snap().yaw - a.yaw)
             for s, a in zip((px4, ardupilot), start, strict=True)]  # fmt: skip
    assert moved[0] == pytest.approx(moved[1], abs=1e-6)
    assert moved[0][0] > 8.0 and moved[0][1] > 5.0 and moved[0][2] > 0.5
    assert px4.snap().alt == pytest.approx(10.0, abs=0.05)
    target = px4.last("POSITION_TARGET_LOCAL_NED")
    assert (target.vy, target.type_mask) == (3.0, MASK_VEL_YAWRATE)


@pytest.mark.parametrize(
    ("obl_rc_act", "failsafe"),
    [
        (None, Px4Mode.AUTO_RTL),  # default 0 (Position): no RC here, so NAV_RCL_ACT = Return
        (5, Px4Mode.AUTO_LOITER),
        (4, Px4Mode.AUTO_LAND),
    ],
    ids=["default-return", "hold", "land"],
)
def test_losing_the_stream_for_com_of_loss_t_triggers_the_failsafe(
    obl_rc_act: int | None, failsafe: Px4Mode
) -> None:
    sim = px4_sim()
    if obl_rc_act is not None:
        sim.send(
            C.MAVLink_param_set_message(
                1, 1, b"COM_OBL_RC_ACT", int_as_float_bits(obl_rc_act), C.MAV_PARAM_TYPE_INT32
            )
        )
    sim.run(0.5)
    take_off(sim, 8.0)
    enter_offboard(sim)
    hover(sim, 2.0, vx=2.0)
    sim.run(0.8)  # within COM_OF_LOSS_T the last velocity is flown on
    assert vehicle(sim).mode == Px4Mode.OFFBOARD
    assert sim.snap().speed == pytest.approx(2.0, abs=0.1)  # (still settling: within 5 %)
    sim.run(0.3)
    # PX4 holds for COM_FAIL_ACT_T (5 s) first, so a pilot can take over, then acts.
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER
    assert vehicle(sim).counters["offboard_loss_failsafes"] == 1
    sim.run(4.5)
    assert sim.last("HEARTBEAT").custom_mode == Px4Mode.AUTO_LOITER
    assert sim.snap().speed < 0.2  # braked and holding
    sim.run(1.0)
    assert vehicle(sim).mode == failsafe
    sim.run(1.0)
    assert sim.last("HEARTBEAT").custom_mode == failsafe
    texts = [m.text for m in sim.telemetry[0] if m.get_type() == "STATUSTEXT"]
    assert any("Offboard signal lost" in t for t in texts)


def lose_offboard(sim: Sim) -> None:
    """Fly OFFBOARD for a second, then stop the stream for 2 s: the failsafe has begun."""
    enter_offboard(sim)
    hover(sim, 1.0)
    sim.run(2.0)


def airborne_in_failsafe_hold() -> Sim:
    """A vehicle in the failsafe's Hold after losing offboard, Return due in 5 s."""
    sim = px4_sim()
    sim.run(0.5)
    take_off(sim, 8.0)
    lose_offboard(sim)
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER
    return sim


def test_a_mode_change_during_the_failsafe_hold_cancels_the_action() -> None:
    sim = airborne_in_failsafe_hold()
    assert set_mode(sim, MAIN_AUTO, SUB_LAND) == ACCEPTED
    sim.run(6.0)
    assert vehicle(sim).mode == Px4Mode.AUTO_LAND  # the pilot's choice, not the Return


def test_choosing_hold_during_the_failsafe_hold_or_disarming_also_cancels_it() -> None:
    sim = airborne_in_failsafe_hold()
    assert set_mode(sim, MAIN_AUTO, SUB_LOITER) == ACCEPTED  # a GCS says: hold here
    sim.run(6.0)
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER
    # Pending when disarming: the next arming does not fly it.
    lose_offboard(sim)
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == ACCEPTED  # forced disarm
    sim.run(6.0)
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    sim.run(1.0)
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER


def test_without_a_failsafe_delay_the_action_is_at_once() -> None:
    sim = px4_sim_with(COM_FAIL_ACT_T=0.0)
    take_off(sim, 8.0)
    lose_offboard(sim)
    assert vehicle(sim).mode == Px4Mode.AUTO_RTL


def test_takeoff_altitude_is_amsl_at_least_mis_takeoff_alt() -> None:
    sim = px4_sim()
    sim.run(0.5)
    take_off(sim, 12.0)
    assert sim.last("EXTENDED_SYS_STATE").landed_state == C.MAV_LANDED_STATE_IN_AIR
    for param7, expected in ((math.nan, 2.5), (HOME.alt_m + 1.0, 2.5)):
        low = px4_sim()
        low.run(0.5)
        assert low.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
        assert low.ack(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                       param7) == ACCEPTED  # fmt: skip
        low.run(0.5)
        assert vehicle(low).mode == Px4Mode.AUTO_TAKEOFF
        assert low.last("EXTENDED_SYS_STATE").landed_state == C.MAV_LANDED_STATE_TAKEOFF
        low.run(6.0)
        assert vehicle(low).mode == Px4Mode.AUTO_LOITER
        assert low.snap().alt == pytest.approx(expected, abs=0.15)
    # A takeoff selected disarmed waits for the arming, then climbs.
    waiting = px4_sim()
    assert waiting.ack(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, HOME.alt_m + 4.0) == ACCEPTED
    waiting.run(2.0)
    assert vehicle(waiting).mode == Px4Mode.AUTO_TAKEOFF and waiting.snap().alt == 0.0
    assert waiting.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    waiting.run(6.0)
    assert waiting.snap().alt == pytest.approx(4.0, abs=0.15)
    assert waiting.ack(C.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, HOME.alt_m + 5e3) == (
        C.MAV_RESULT_DENIED
    )


def test_arming_rules_and_auto_disarm_without_takeoff() -> None:
    sim = px4_sim(ready_after_s=3.0)
    sim.run(0.5)
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == REJECTED  # no position estimate yet
    assert set_mode(sim, MAIN_AUTO, SUB_LOITER) == REJECTED
    sim.run(3.0)
    assert set_mode(sim, MAIN_AUTO, SUB_LAND) == ACCEPTED
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == REJECTED  # Land prevents arming
    assert set_mode(sim, 3) == ACCEPTED  # POSCTL: needs sticks, and this SITL has no RC
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1) == REJECTED
    assert set_mode(sim, MAIN_AUTO, SUB_LOITER) == ACCEPTED
    # A NaN param2 is "not given" to PX4 (MAVSDK sends it so), not a malformed command.
    assert sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 1, math.nan) == ACCEPTED
    sim.run(9.8)
    assert vehicle(sim).armed  # COM_DISARM_PRFLT = 10 s
    sim.run(0.4)
    assert not vehicle(sim).armed


def test_land_lands_and_disarms_after_com_disarm_land() -> None:
    sim = px4_sim()
    sim.run(0.5)
    take_off(sim, 6.0)
    assert sim.ack(C.MAV_CMD_NAV_LAND) == ACCEPTED
    sim.run(1.0)
    assert sim.last("EXTENDED_SYS_STATE").landed_state == C.MAV_LANDED_STATE_LANDING
    assert sim.snap().climb == pytest.approx(-0.7, abs=0.05)  # MPC_LAND_SPEED
    sim.run(8.0)
    assert sim.snap().on_ground and vehicle(sim).armed  # landed, COM_DISARM_LAND = 2 s
    sim.run(2.1)
    assert not vehicle(sim).armed
    assert vehicle(sim).mode == Px4Mode.AUTO_LOITER  # back in Hold, where it can arm again


@pytest.mark.slow
def test_rtl_returns_home_and_lands() -> None:
    sim = px4_sim_with(RTL_RETURN_ALT=15.0)
    take_off(sim, 5.0)
    enter_offboard(sim)
    hover(sim, 5.0, vx=4.0, vy=3.0)  # 5 m/s less the ~1.2 s its step loses: 19 m out
    away = sim.snap()
    assert math.hypot(away.east, away.north) > 15.0
    assert sim.ack(C.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert vehicle(sim).mode == Px4Mode.AUTO_RTL
    sim.run(8.0)
    assert sim.snap().alt == pytest.approx(15.0, abs=0.3)  # climbed to RTL_RETURN_ALT first
    sim.run(50.0)
    end = sim.snap()
    assert math.hypot(end.east, end.north) < 0.5 and end.on_ground
    assert not vehicle(sim).armed


def test_px4_parameters_and_streams() -> None:
    sim = px4_sim()
    replies = sim.send(C.MAVLink_param_request_read_message(1, 1, b"COM_OF_LOSS_T", -1))
    assert replies[0].param_value == pytest.approx(1.0)
    replies = sim.send(C.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 7.0, 9))
    assert replies[0].param_type == C.MAV_PARAM_TYPE_INT32
    # disarm on offboard loss is not emulated: refused
    assert float_bits_as_int(replies[0].param_value) == 0
    # An INT32 set carries the int's bytes, as PX4 reads it; a float sent as the number is
    # read the same way (3.0's bytes: far out of range), so it is refused.
    three = int_as_float_bits(3)
    replies = sim.send(
        C.MAVLink_param_set_message(1, 1, b"NAV_RCL_ACT", three, C.MAV_PARAM_TYPE_INT32)
    )
    assert float_bits_as_int(replies[0].param_value) == 3
    replies = sim.send(C.MAVLink_param_set_message(1, 1, b"NAV_RCL_ACT", 1.0, 9))
    assert float_bits_as_int(replies[0].param_value) == 3
    # PX4 answers SET_MESSAGE_INTERVAL, not the old REQUEST_DATA_STREAM.
    sim.send(C.MAVLink_request_data_stream_message(1, 1, C.MAV_DATA_STREAM_ALL, 50, 1))
    assert sim.ack(C.MAV_CMD_SET_MESSAGE_INTERVAL, C.MAVLINK_MSG_ID_ATTITUDE, 1e5) == ACCEPTED
    sim.run(2.0)
    counts = {kind: sum(m.get_type() == kind for m in sim.telemetry[0])
              for kind in ("ATTITUDE", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE")}  # fmt: skip
    assert counts["ATTITUDE"] == pytest.approx(20, abs=1)  # 10 Hz as asked
    assert counts["GLOBAL_POSITION_INT"] == pytest.approx(10, abs=1)  # PX4's 5 Hz, not 50
    assert counts["EXTENDED_SYS_STATE"] >= 2
    assert vehicle(sim).counters["ignored_REQUEST_DATA_STREAM"] == 1
    assert sim.ack(C.MAV_CMD_REQUEST_MESSAGE, C.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == ACCEPTED
    version = next(m for m in sim.replies if m.get_type() == "AUTOPILOT_VERSION")
    assert version.flight_sw_version >> 24 == 1  # PX4 v1.x


def test_hostile_messages_cause_no_fault_and_it_still_flies() -> None:
    sim = px4_sim(n=2)
    rng = np.random.default_rng(11)
    sim.run(0.5)
    take_off(sim, 5.0)
    for i in range(3000):
        sim.send(hostile_message(rng, int(rng.choice([0, 1, 1, 2]))))
        if i % 20 == 0:
            sim.run(0.02)
    assert sim.core.faults == {}
    assert np.isfinite(sim.core.state.horizontal).all() and np.isfinite(sim.core.state.alt).all()
    assert vehicle(sim).counters["setpoint_unsupported"] > 50
    # Put back what the fuzz may legally have changed, then fly again from the ground.
    for name, value in {"MPC_ACC_HOR_MAX": 5.0, "SIM_TAU_ATT": 0.2, "COM_OF_LOSS_T": 1.0}.items():
        sim.send(C.MAVLink_param_set_message(1, 1, name.encode(), value, 9))
    assert set_mode(sim, MAIN_AUTO, SUB_LOITER) == ACCEPTED
    sim.ack(C.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    sim.run(5.0)
    take_off(sim, 5.0)
    enter_offboard(sim)
    # PX4's stock loop (MPC_ACC_HOR_MAX 5, MPC_JERK_MAX 8: a 0.625 s final approach) is within
    # 0.05 m/s of a 2 m/s step by about 7 s, its integrator learning the drag.
    hover(sim, 8.0, vx=2.0)
    assert sim.last("LOCAL_POSITION_NED").vx == pytest.approx(2.0, abs=0.05)


OFFBOARD = px4_custom_mode(MAIN_OFFBOARD)


@pytest.mark.slow
def test_agent_flies_the_px4_personality_then_sigterm_leaves_it_holding(tmp_path: Path) -> None:
    """One real swarm-agent process against `sitl-fleet --autopilot px4` (real UDP): preflight
    through Hold, arming, AUTO.TAKEOFF and OFFBOARD to guiding, flight towards the target on its
    setpoint stream, and SIGTERM leaving the vehicle in AUTO.LOITER where it stopped."""
    speedup = 3.0
    scenario = load_scenario(S1_N3)
    alone = replace(scenario, swarm=replace(scenario.swarm, n=1))
    with SwarmRun(tmp_path, "px4_e2e", alone, s1_n3_of(tmp_path, 1), speedup,
                  fleet_args=("--autopilot", "px4")) as run:  # fmt: skip
        truth = run.truth[1]

        def mode() -> int | None:
            beats = [m for m in truth.received[-200:] if m.get_type() == "HEARTBEAT"]
            return int(beats[-1].custom_mode) if beats else None

        run.until(lambda: run.all_status("guiding"), 40.0, "preflight")
        assert mode() == OFFBOARD
        assert "refused" not in run.log(1).lower()
        before = run.centroid_distance({1})
        t0 = run.watch.states[1].time_boot_ms
        run.until(lambda: run.watch.states[1].time_boot_ms > t0 + 15_000, 15.0, "15 s guiding")
        assert mode() == OFFBOARD  # the setpoint stream kept it there
        assert before - run.centroid_distance({1}) > 30.0  # flown towards the target
        assert run.watch.positions[1][2] == pytest.approx(alone.geo.altitude_m, abs=1.0)
        run.stop_agents()
        assert run.agents[1].returncode == 0 and "stopped after" in run.log(1)
        run.until(lambda: mode() == Px4Mode.AUTO_LOITER, 5.0, "Hold after SIGTERM")
        run.pump_for(8.0)  # braking from cruise
        x1, y1, z1 = run.watch.positions[1]
        run.pump_for(5.0)
        x2, y2, z2 = run.watch.positions[1]
        assert math.hypot(x2 - x1, y2 - y1) < 0.3 and z2 == pytest.approx(z1, abs=0.2)
        assert mode() == Px4Mode.AUTO_LOITER  # no failsafe without the stream: it holds


async def _fly_px4_with_mavsdk(port: int) -> list[str]:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def first(stream: Any, predicate: Any) -> Any:
        async for item in stream:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    async def mode_name() -> str:
        return str((await first(telemetry.subscribe_flight_mode(), lambda m: True)).name)

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    modes: list[str] = []
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = await mavsdk.first_autopilot(timeout_s=10.0)
        assert system is not None
        telemetry, action, offboard = (
            TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        )  # fmt: skip
        await first(telemetry.subscribe_position(), lambda p: not math.isnan(p.latitude_deg))
        # PX4's parameter encoding: integers travel bit for bit, floats as floats.
        param = ParamAsync(system)
        assert await param.get_param_int("NAV_RCL_ACT") == 2
        await param.set_param_int("NAV_RCL_ACT", 3)
        assert await param.get_param_int("NAV_RCL_ACT") == 3
        assert await param.get_param_float("COM_OF_LOSS_T") == 1.0
        await action.set_takeoff_altitude(5.0)  # MIS_TAKEOFF_ALT
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 4.7)
        # The takeoff ends a little higher (within 0.1 m of 5 m): wait for the mode it ends in.
        after = await first(telemetry.subscribe_flight_mode(), lambda m: m.name != "TAKEOFF")
        modes.append(str(after.name))
        await offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0))
        await offboard.start()
        await first(
            telemetry.subscribe_velocity_ned(), lambda v: v.north_m_s > 1.8 and v.east_m_s < -0.8
        )
        modes.append(await mode_name())
        await offboard.stop()
        modes.append(await mode_name())
        await action.land()
        await first(telemetry.subscribe_armed(), lambda armed: not armed)
    return modes


@pytest.mark.slow
def test_mavsdk_flies_the_px4_personality_offboard() -> None:
    """MAVSDK, PX4's own SDK, reads the PX4 modes and flies takeoff, offboard velocity, Hold
    and land with its PX4 code paths."""
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (PyPI 'mavsdk') is not installed")
    args = fleet_args(1, 2, "--autopilot", "px4")
    with FleetProcess(args) as fleet:
        port = fleet.addresses[1][1]
        modes = asyncio.run(asyncio.wait_for(_fly_px4_with_mavsdk(port), 60.0))
    assert modes == ["HOLD", "OFFBOARD", "HOLD"]
