"""Pure parts of the agent: MAVLink message <-> state conversions, the setpoint, peer ageing,
the guidance step, the mission on the wire and the command line."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from agent import frames
from agent.autopilot import OverrideWatch
from agent.bus import wire
from agent.cli import CliError, build_parser, config_from_args, main
from agent.config import tick_phase_ms
from agent.decision import Guidance
from agent.guidance.params import GuidanceParams
from agent.guidance.setpoint import SetpointShaper, altitude_hold_climb_rate, state_after_delay
from agent.mavlink.codec import dialect
from agent.mavlink.link import Heartbeat
from agent.mavlink.messages import (
    VELOCITY_YAW_RATE_MASK,
    PositionFix,
    own_state,
    position_fix,
    velocity_setpoint,
)
from agent.mavlink.modes import Autopilot, FlightMode, custom_mode, set_mode_params
from agent.mission import MissionSpec
from agent.peers import PeerTable, unheard_members
from agent.scenario import Scenario
from agent.vehicle import (
    DEFAULT_RESPONSE,
    LAGGING_BACKWARD_SHARE,
    LAGGING_INERTIA_SHARE,
    TRACKING_LAG_S,
    field_gain_scale,
    response_from_params,
    tuned_for,
)
from tests.support.scenarios import ORIGIN, S1_N3


def gpi(east: float, north: float, v_east: float, v_north: float, hdg_cdeg: int = 0) -> object:
    point = frames.enu_to_geodetic(east, north, 20.0, ORIGIN)
    return dialect.MAVLink_global_position_int_message(
        1234, frames.deg_to_e7(point.lat_deg), frames.deg_to_e7(point.lon_deg),
        round(point.alt_m * 1000), 20_000, round(v_north * 100), round(v_east * 100), 0, hdg_cdeg,
    )  # fmt: skip


def test_position_fix_to_mission_frame() -> None:
    fix = position_fix(gpi(120.0, -35.0, 3.0, 4.0))
    assert fix is not None
    state = own_state(fix, None, ORIGIN)
    assert state.x == pytest.approx(120.0, abs=0.02)
    assert state.y == pytest.approx(-35.0, abs=0.02)
    assert state.up == pytest.approx(20.0, abs=0.01)
    assert (state.vx, state.vy, state.speed) == pytest.approx((3.0, 4.0, 5.0))
    assert state.heading == pytest.approx(math.atan2(4.0, 3.0))


def test_hovering_heading_comes_from_yaw() -> None:
    fix = position_fix(gpi(0.0, 0.0, 0.0, 0.0, hdg_cdeg=9000))  # facing east in NED
    assert fix is not None
    assert own_state(fix, None, ORIGIN).heading == pytest.approx(0.0, abs=1e-9)
    # ATTITUDE's yaw wins over hdg: yaw 0 = north = psi pi/2
    assert own_state(fix, 0.0, ORIGIN).heading == pytest.approx(math.pi / 2)


def test_position_fix_refuses_no_position() -> None:
    msg = dialect.MAVLink_global_position_int_message(1, 0, 0, 0, 0, 0, 0, 0, 65535)
    assert position_fix(msg) is None
    bad = dialect.MAVLink_global_position_int_message(1, 1_000_000_000, 10, 0, 0, 0, 0, 0, 0)
    assert position_fix(bad) is None  # latitude 100 deg


def test_velocity_setpoint_is_ned_with_clockwise_yaw_rate() -> None:
    msg = velocity_setpoint(3, 500, v_east=2.0, v_north=5.0, psi_rate=0.3)
    assert (msg.vx, msg.vy, msg.vz) == (5.0, 2.0, -0.0)
    assert msg.yaw_rate == pytest.approx(-0.3)
    assert msg.coordinate_frame == dialect.MAV_FRAME_LOCAL_NED
    assert msg.type_mask == VELOCITY_YAW_RATE_MASK
    assert msg.target_system == 3 and msg.target_component == 1
    mask = msg.type_mask
    assert mask & 0b111 == 0b111 and mask & (0b111 << 3) == 0  # position ignored, velocity used
    assert mask & dialect.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    assert not mask & dialect.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def test_altitude_loop_climbs_back_proportionally_within_its_authority() -> None:
    assert altitude_hold_climb_rate(20.0, 19.6) == pytest.approx(0.2)  # 0.5 /s x 0.4 m
    assert altitude_hold_climb_rate(20.0, 20.3) == pytest.approx(-0.15)
    assert altitude_hold_climb_rate(20.0, 10.0) == 1.0  # saturated, up
    assert altitude_hold_climb_rate(20.0, 35.0) == -1.0
    assert altitude_hold_climb_rate(20.0, math.nan) == 0.0  # no altitude: hold the climb rate


def test_state_after_delay_follows_the_setpoint_in_force_through_the_lag() -> None:
    p0, v0, w0 = np.array([10.0, 20.0]), np.array([4.0, 0.0]), np.array([0.0, 4.0])
    same = state_after_delay(p0, v0, w0, 0.5, 0.0)
    assert same[0] is p0 and same[1] is v0  # no delay: the measurement itself
    p_ideal, v_ideal = state_after_delay(p0, v0, None, 0.5, 0.2)  # no setpoint known
    np.testing.assert_allclose(p_ideal, [10.8, 20.0])
    np.testing.assert_allclose(v_ideal, v0)
    # Integrate v' = (w0 - v) / 0.5 finely: the closed form agrees.
    p, v, h = p0.copy(), v0.copy(), 1e-5
    for _ in range(round(0.2 / h)):
        v = v + h * (w0 - v) / 0.5
        p = p + h * v
    p_lag, v_lag = state_after_delay(p0, v0, w0, 0.5, 0.2)
    np.testing.assert_allclose(v_lag, v, atol=1e-4)
    np.testing.assert_allclose(p_lag, p, atol=1e-4)
    assert v_lag[1] > 0.0 and v_lag[0] < 4.0  # turning towards the setpoint, not there yet


def test_ideal_setpoint_is_the_planned_velocity_one_period_on() -> None:
    shaper = SetpointShaper(dt=0.2, speed_max=10.0)
    base = shaper.base(np.array([5.0, 0.0]))
    assert shaper(base, np.array([2.0, 1.0])) == pytest.approx((5.4, 0.2))
    # No lag: always from the measurement, however far the last setpoint was.
    assert shaper(shaper.base(np.array([5.0, 0.0])), np.zeros(2)) == pytest.approx((5.0, 0.0))
    # Capped at the top speed, direction kept.
    ve, vn = shaper(shaper.base(np.array([9.5, 0.0])), np.array([10.0, 0.0]))
    assert (ve, vn) == pytest.approx((10.0, 0.0))
    # Stopped, the MPC braking "backwards" becomes a setpoint backwards, not a stop
    # (with u_V, u_psi a stopped vehicle facing an obstacle could never leave).
    ve, vn = shaper(shaper.base(np.array([0.0, 0.0])), np.array([-10.0, 2.0]))
    assert (ve, vn) == pytest.approx((-2.0, 0.4))


def test_mode_numbers() -> None:
    assert custom_mode(Autopilot.ARDUPILOT, FlightMode.GUIDED) == 4
    assert custom_mode(Autopilot.PX4, FlightMode.GUIDED) == 6 << 16
    assert custom_mode(Autopilot.PX4, FlightMode.HOLD) == (4 << 16) | (3 << 24)
    assert set_mode_params(Autopilot.PX4, FlightMode.LAND) == (1.0, 4.0, 6.0)
    assert set_mode_params(Autopilot.ARDUPILOT, FlightMode.RTL)[:2] == (1.0, 6.0)


def peer(agent_id: int, seq: int, x: float = 0.0, vx: float = 0.0) -> wire.StateMessage:
    return wire.StateMessage(
        agent_id, seq, 0, x, 0.0, 40.0, 14.0, 20.0, abs(vx), 0.0, vx, 0.0, "guiding"
    )


def test_peer_table_predicts_then_drops() -> None:
    table = PeerTable(own_id=1, stale_after_s=1.0, drop_after_s=3.0)
    table.update(peer(2, 1, x=10.0, vx=2.0), heard_s=10.0)
    table.update(peer(3, 1, x=50.0), heard_s=10.0)
    table.update(peer(1, 5, x=99.0), heard_s=10.0)  # own id never enters
    view = table.view(10.5)
    assert list(view.ids) == [2, 3]
    assert view.positions[0, 0] == pytest.approx(11.0)  # extrapolated by the age
    assert not view.stale.any()
    table.update(peer(3, 2, x=50.0), heard_s=12.0)
    view = table.view(12.5)
    assert view.stale.tolist() == [True, False]
    assert view.positions[0, 0] == pytest.approx(15.0)
    view = table.view(13.5)
    assert list(view.ids) == [3] and table.dropped_total == 1
    table.update(peer(3, 1, x=0.0), heard_s=13.6)  # out of order: ignored
    assert table.view(13.6).positions[0, 0] == pytest.approx(50.0)


@pytest.fixture(scope="module")
def spec(s1_n3: Scenario) -> MissionSpec:
    return MissionSpec.from_scenario(s1_n3)


def test_mission_wire_round_trip(spec: MissionSpec) -> None:
    payload = wire.encode_mission(spec.to_wire())
    again = MissionSpec.from_wire(wire.decode_mission(payload))
    assert again.params == spec.params
    assert np.array_equal(again.mission.obstacles, spec.mission.obstacles)
    assert again.origin == spec.origin and again.altitude_m == spec.altitude_m
    assert again.members == spec.members == (1, 2, 3)


def test_an_agent_waits_for_every_member_heard_within_the_drop_time() -> None:
    # Agent 2 of (1, 2, 3), now 10 s, drop time 3 s: 1 heard at 8 s counts, 3 at 6 s does not.
    assert unheard_members((1, 2, 3), 2, {1: 8.0, 3: 6.0}, since_s=7.0) == [3]
    assert unheard_members((1, 2, 3), 2, {1: 8.0}, since_s=7.0) == [3]
    assert unheard_members((1, 2, 3), 2, {1: 8.0, 3: 9.5}, since_s=7.0) == []
    assert unheard_members((), 2, {}, since_s=7.0) == []  # not told the members: no wait


def test_guidance_step_flies_towards_target_and_reports_arrival(spec: MissionSpec) -> None:
    guidance = Guidance(1, spec)
    fix = PositionFix(0, frames.enu_to_geodetic(500.0, 100.0, 20.0, ORIGIN), 20.0, (5.0, 0, 0), 0)
    own = own_state(fix, 0.0, ORIGIN)
    table = PeerTable(1, 1.0, 3.0)
    table.update(peer(2, 1, x=540.0), 0.0)
    decision = guidance.step(own, table.view(0.0))
    assert decision.result is not None and not decision.arrived
    assert decision.v_north > abs(decision.v_east)  # the target is north
    assert 2 in decision.neighbour_ids
    near = PositionFix(0, frames.enu_to_geodetic(500.0, 890.0, 20.0, ORIGIN), 20.0, (5, 0, 0), 0)
    assert guidance.step(own_state(near, 0.0, ORIGIN), PeerTable(1, 1.0, 3.0).view(0)).arrived


def test_cli_refuses_bad_flags(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    parser = build_parser()
    base = ["--mavlink", "udpout:127.0.0.1:5760"]
    for argv, message in [
        (["--id", "0", *base], "--id"),
        (["--id", "251", *base], "--id"),
        (["--id", "1", *base, "--swarm", "a/b"], "--swarm"),
        (["--id", "1", *base, "--zenoh-mode", "client"], "client mode"),
        (["--id", "1", *base, "--zenoh-connect", "nowhere"], "endpoint"),
        (["--id", "1", *base, "--peer-stale", "5", "--peer-drop", "1"], "--peer-drop"),
        (["--id", "1", *base, "--stream-rate", "2"], "--stream-rate"),
        (["--id", "1", *base, "--telemetry-timeout", "nan"], "--telemetry-timeout"),
        (["--id", "1", *base, "--mission", str(tmp_path / "missing.toml")], "--mission"),
    ]:
        with pytest.raises(CliError, match=message.replace("-", r"\-")):
            config_from_args(parser.parse_args(argv))
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = 10.0\ntarget = [0.0, 0.0]\narrival_radius_m = -1.0\n')
    assert main(["--id", "1", *base, "--mission", str(bad)]) == 2
    assert "swarm-agent: --mission" in capsys.readouterr().err
    assert main(["--id", "1", *base, "--realtime-priority", "100"]) == 2
    assert "--realtime-priority" in capsys.readouterr().err
    with pytest.raises(CliError, match="velocity-lag"):
        config_from_args(parser.parse_args(["--id", "1", *base, "--velocity-lag", "-1"]))
    for delay in ("-0.1", "nan", "3"):
        with pytest.raises(CliError, match="actuation-delay"):
            config_from_args(parser.parse_args(["--id", "1", *base, "--actuation-delay", delay]))
    with pytest.raises(SystemExit):
        main(["--mavlink", "x"])  # --id missing


def test_cli_builds_config() -> None:
    args_base = ["--id", "3", "--mavlink", "udpout:127.0.0.1:5780", "--mission", str(S1_N3)]
    args = build_parser().parse_args(
        [*args_base, "--zenoh-listen", "tcp/127.0.0.1:7001", "--zenoh-connect",
         "tcp/127.0.0.1:7002", "--abort-action", "rtl"]
    )  # fmt: skip
    config = config_from_args(args)
    assert config.agent_id == 3 and config.vehicle_id == 3
    assert config.mission is not None and config.mission.name == "s1_n3"
    assert config.bus.connect == ("tcp/127.0.0.1:7002",)
    assert config.abort_action == "rtl"
    assert config.actuation_delay_s is None  # the mission's value
    delayed = config_from_args(build_parser().parse_args([*args_base, "--actuation-delay", "0.1"]))
    assert delayed.actuation_delay_s == pytest.approx(0.1)
    assert not config.wait_go  # a mission file starts at once
    assert config_from_args(build_parser().parse_args([*args_base, "--wait-go"])).wait_go
    assert config_from_args(build_parser().parse_args(args_base[:4])).wait_go  # bus mission


def test_shaper_with_lag_integrates_on_its_own_setpoints_within_the_vehicles_lead() -> None:
    shaper = SetpointShaper(dt=0.2, speed_max=10.0, lag_s=0.5, accel_max=2.5)
    assert shaper.lead_max_mps == pytest.approx(1.25)
    # The vehicle (still at 5 m/s) lags; the setpoint keeps the acceleration the plan asked for
    # until it leads the vehicle by what the vehicle's loop can follow, then no further.
    speeds = []
    for _ in range(5):
        speeds.append(shaper(shaper.base(np.array([5.0, 0.0])), np.array([2.0, 0.0]))[0])
    assert speeds == pytest.approx([5.4, 5.8, 6.2, 6.25, 6.25])
    assert shaper.pulled_back == 2
    # A vehicle far off the setpoint pulls it back to within the lead, in its own direction.
    base = shaper.base(np.array([0.0, -3.0]))
    assert np.linalg.norm(base - [0.0, -3.0]) == pytest.approx(1.25)
    assert base[0] > 0.0 and base[1] > -3.0
    shaper.reset()
    assert shaper.base(np.array([1.0, 1.0])) == pytest.approx([1.0, 1.0])


def test_shaper_never_leads_the_measured_velocity_by_more_than_the_vehicle_follows() -> None:
    rng = np.random.default_rng(4)
    shaper = SetpointShaper(dt=0.2, speed_max=10.0, lag_s=0.7, accel_max=2.5)
    for _ in range(200):
        measured = rng.uniform(-8.0, 8.0, 2)
        ve, vn = shaper(shaper.base(measured), rng.uniform(-10.0, 10.0, 2))
        assert np.linalg.norm(np.array([ve, vn]) - measured) <= 1.75 + 1e-9


def test_tick_phases_spread_over_the_period() -> None:
    phases = sorted(tick_phase_ms(k, 200) for k in range(1, 11))
    assert all(0 <= p < 200 for p in phases)
    assert len(set(phases)) == 10
    assert max(b - a for a, b in itertools.pairwise(phases)) < 50  # no big gap


def test_override_counts_only_after_guided_mode_was_seen() -> None:
    watch = OverrideWatch(Autopilot.PX4)
    guided = custom_mode(Autopilot.PX4, FlightMode.GUIDED)
    hold = custom_mode(Autopilot.PX4, FlightMode.HOLD)
    assert not watch.taken(None)
    assert not watch.taken(Heartbeat(Autopilot.PX4, hold, True, 0.0))  # an older heartbeat
    assert not watch.taken(Heartbeat(Autopilot.PX4, guided, True, 1.0))
    assert watch.taken(Heartbeat(Autopilot.PX4, hold, True, 2.0))


def test_cli_vehicle_response_defaults_leave_the_missions_values() -> None:
    """Without --velocity-lag / --actuation-delay the agent flies the mission's velocity_lag_s
    and actuation_delay_s (from the scenario or the bus); given, they replace them."""
    base = ["--id", "1", "--mavlink", "udpout:127.0.0.1:5760", "--mission", str(S1_N3)]
    config = config_from_args(build_parser().parse_args(base))
    assert config.velocity_lag_s is None and config.actuation_delay_s is None
    tuned = config_from_args(
        build_parser().parse_args([*base, "--velocity-lag", "0.4", "--actuation-delay", "0"])
    )
    assert tuned.velocity_lag_s == pytest.approx(0.4) and tuned.actuation_delay_s == 0.0
    ideal = config_from_args(build_parser().parse_args([*base, "--velocity-lag", "0"]))
    assert ideal.velocity_lag_s == 0.0  # 0 is a value (an ideal vehicle), not "not given"


def test_vehicle_response_from_the_autopilots_parameters_tunes_the_guidance() -> None:
    stock = response_from_params(
        False,
        {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0, "WPNAV_SPEED": 1000.0},
    )
    assert stock is not None
    assert stock.lag_s == pytest.approx(0.5 + TRACKING_LAG_S)
    params = tuned_for(GuidanceParams(), stock)
    assert params.velocity_lag_s == pytest.approx(0.7)
    assert (params.accel_tangential_max_mps2, params.accel_tangential_min_mps2) == (2.5, -2.5)
    assert (params.accel_normal_max_mps2, params.accel_normal_min_mps2) == (2.5, -2.5)
    assert params.speed_max_mps == pytest.approx(10.0)
    base = GuidanceParams()
    assert params.k_repulsive == pytest.approx(base.k_repulsive / 2.0)  # 0.7 s lag: half gains
    assert params.k_attractive == pytest.approx(base.k_attractive / 2.0)
    assert field_gain_scale(0.0) == 1.0 and field_gain_scale(1.4) == pytest.approx(1.0 / 3.0)
    # Its heading lags its plan: a share of the heading inertia stays, held to the last demand.
    assert params.heading_inertia == pytest.approx(base.heading_inertia * LAGGING_INERTIA_SHARE)
    assert params.heading_inertia_reference == "demand"
    # Its neighbours turn it aside, not round (a loop costs a lagging vehicle the mesh).
    assert params.swarm_backward_share == LAGGING_BACKWARD_SHARE < base.swarm_backward_share
    # A lean limit below the shaping's acceleration caps what the vehicle makes.
    steep = response_from_params(
        False,
        {"WPNAV_ACCEL": 1000.0, "PSC_JERK_XY": 20.0, "ANGLE_MAX": 3000.0, "WPNAV_SPEED": 600.0},
    )
    assert steep is not None
    assert steep.accel_limit_mps2 == pytest.approx(9.80665 * math.tan(math.radians(30.0)))
    tuned = tuned_for(GuidanceParams(), steep)
    assert tuned.speed_max_mps == pytest.approx(6.0)
    assert tuned.accel_tangential_max_mps2 == pytest.approx(steep.accel_limit_mps2)
    # PX4's names and units.
    px4 = response_from_params(
        True,
        {
            "MPC_ACC_HOR_MAX": 5.0,
            "MPC_JERK_MAX": 8.0,
            "MPC_TILTMAX_AIR": 45.0,
            "MPC_XY_VEL_MAX": 12.0,
        },
    )
    assert px4 is not None and px4.lag_s == pytest.approx(5.0 / 8.0 + TRACKING_LAG_S)
    # Missing or absurd: no response (the agent then warns and assumes the defaults).
    assert response_from_params(False, {"WPNAV_ACCEL": 250.0}) is None
    assert (
        response_from_params(
            False,
            {"WPNAV_ACCEL": 0.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0, "WPNAV_SPEED": 1000.0},
        )
        is None
    )
    assert DEFAULT_RESPONSE.accel_limit_mps2 == pytest.approx(2.5)
