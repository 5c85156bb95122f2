"""Fault schedules and the defined behaviour under each fault (issue 14): the schedule's checks,
the plausibility gate, the peer table's handling of silent, held, rebooted and jumping peers,
the simulator's twin of every fault, the SITL's reboot and GPS glitch, and the link cutter."""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from agent import frames
from agent.bus.wire import StateMessage
from agent.faults import Fault, load_faults
from agent.guidance.params import ConfigError
from agent.peers import (
    PEER_BRAKE_RANGE_MPS2,
    PEER_DROP_S,
    PEER_STALE_S,
    PeerTable,
)
from agent.plausibility import GATE_MARGIN_M, TRUST_RESET_S, PositionGate
from agent.scenario import Scenario, SwarmSpec, load_scenario, scenario_dir
from gcs.cli import EXIT_BAD_INPUT, main
from gcs.faults_sim import GUIDED_TIMEOUT_S, FaultTwin
from gcs.linkcut import LinkCutter
from gcs.live.faults import check_live_faults
from gcs.sim import simulate
from tests.support.fleet_sim import HOME, Sim
from tests.support.scenarios import S1_N3
from tests.test_sim_knowledge import STOP_X

# --- the schedule ------------------------------------------------------------------------------



def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "faults.toml"
    path.write_text(text)
    return path


def test_a_schedule_loads_sorted_by_time_and_describes_itself(tmp_path: Path) -> None:
    path = write(tmp_path, """
[[faults]]
kind = "gps_glitch"
at_s = 50
ids = [2]
duration_s = 8
offset_m = 40
bearing_deg = 90

[[faults]]
kind = "kill_agent"
at_s = 20
ids = [3]
duration_s = 15

[[faults]]
kind = "partition_bus"
at_s = 30
duration_s = 10
groups = [[1, 2], [3, 4]]
""")
    faults = load_faults(path, n=5)
    assert [f.kind for f in faults] == ["kill_agent", "partition_bus", "gps_glitch"]
    assert faults[0].describe() == "kill_agent [3] at 20 s for 15 s"
    assert faults[1].vehicles == (1, 2, 3, 4) and faults[1].failed == ()
    assert faults[2].failed == (2,) and faults[2].ends_at_s == 58.0
    assert "40 m at 90 deg" in faults[2].describe()


@pytest.mark.parametrize(
    ("table", "complaint"),
    [
        ('kind = "explode"\nat_s = 1\nids = [1]', "kind"),
        ('kind = "kill_agent"\nat_s = -1\nids = [1]', "at_s"),
        ('kind = "kill_agent"\nat_s = 1', "ids"),
        ('kind = "kill_agent"\nat_s = 1\nids = [1, 1]', "ids"),
        ('kind = "kill_agent"\nat_s = 1\nids = [9]', "beyond n = 5"),
        ('kind = "freeze_agent"\nat_s = 1\nids = [1]\nduration_s = 0', "duration_s"),
        ('kind = "lose_gcs"\nat_s = 1\nids = [1]', "ids"),
        ('kind = "impair_bus"\nat_s = 1\nids = [1]', "loss_probability"),
        ('kind = "impair_bus"\nat_s = 1\nids = [1]\nloss_probability = 1.5', "loss_probability"),
        ('kind = "cut_bus"\nat_s = 1\nids = [1]\nlatency_s = 1', "latency_s"),
        ('kind = "partition_bus"\nat_s = 1\ngroups = [[1, 2]]', "groups"),
        ('kind = "partition_bus"\nat_s = 1\ngroups = [[1, 2], [2, 3]]', "groups"),
        ('kind = "gps_glitch"\nat_s = 1\nids = [1]', "offset_m"),
        ('kind = "gps_glitch"\nat_s = 1\nids = [1]\noffset_m = 1e9', "offset_m"),
        ('kind = "kill_agent"\nat_s = 1\nids = [1]\nsurprise = 1', "surprise"),
    ],
)
def test_a_bad_fault_is_refused_naming_its_key(tmp_path: Path, table: str, complaint: str) -> None:
    with pytest.raises(ConfigError, match=complaint):
        load_faults(write(tmp_path, f"[[faults]]\n{table}\n"), n=5)


def test_a_scenario_carries_its_own_faults(tmp_path: Path) -> None:
    text = (scenario_dir() / "s1_n3.toml").read_text()
    path = tmp_path / "s.toml"
    path.write_text(text + '\n[[faults]]\nkind = "lose_gcs"\nat_s = 10\n')
    assert [f.kind for f in load_scenario(path).faults] == ["lose_gcs"]
    path.write_text(text + '\n[[faults]]\nkind = "kill_agent"\nat_s = 10\nids = [4]\n')
    with pytest.raises(ConfigError, match="beyond n = 3"):
        load_scenario(path)


def test_a_live_run_refuses_what_it_cannot_inject() -> None:
    bus = Fault("cut_bus", 10.0, (1,), 5.0)
    with pytest.raises(ConfigError, match="--network-hook"):
        check_live_faults([bus], joined=False, attached=False)
    check_live_faults([bus], joined=True, attached=False, network_hook=True)  # the hook's
    with pytest.raises(ConfigError, match="started no agent"):
        check_live_faults([Fault("kill_agent", 1.0, (1,))], joined=True, attached=False)
    with pytest.raises(ConfigError, match="built-in SITL"):
        check_live_faults([Fault("reboot_vehicle", 1.0, (1,))], joined=False, attached=True)
    check_live_faults([Fault("lose_gcs", 1.0)], joined=True, attached=False)  # fine


# --- the plausibility gate ---------------------------------------------------------------------


def test_the_gate_dead_reckons_over_a_jump_and_takes_the_track_back() -> None:
    gate = PositionGate()
    for k in range(10):  # 5 m/s east, one report a tick
        assert gate.check(0.2 * k, 1.0 * k, 0.0, 5.0, 0.0).trusted
    jumped = gate.check(2.0, 10.0 + 50.0, 0.0, 5.0, 0.0)  # a 50 m glitch
    assert not jumped.trusted and jumped.x == pytest.approx(10.0)
    for k in range(11, 30):  # the glitch goes on: the estimate follows the velocity
        gated = gate.check(0.2 * k, 1.0 * k + 50.0, 0.0, 5.0, 0.0)
        assert not gated.trusted and gated.x == pytest.approx(1.0 * k)
    back = gate.check(6.0, 30.0, 0.0, 5.0, 0.0)  # the glitch ends: the truth is plausible
    assert back.trusted and back.x == 30.0
    assert gate.rejected_total == 20 and gate.resets_total == 0


def test_the_gate_allows_noise_and_what_a_long_silence_allows() -> None:
    gate = PositionGate()
    gate.check(0.0, 0.0, 0.0, 0.0, 0.0)
    assert gate.check(0.2, GATE_MARGIN_M, 0.0, 0.0, 0.0).trusted  # within the margin
    assert gate.check(10.2, 100.0, 0.0, 0.0, 0.0).trusted  # 10 s of silence: could be there
    assert not gate.check(10.4, 200.0, 0.0, 0.0, 0.0).trusted


def test_a_jump_that_holds_is_trusted_after_the_reset_time_and_a_reboot_restarts() -> None:
    gate = PositionGate()
    gate.check(0.0, 0.0, 0.0, 0.0, 0.0)
    k = 1
    while not gate.check(0.2 * k, 80.0, 0.0, 0.0, 0.0).trusted:
        k += 1
        assert k < 200
    assert 0.2 * k == pytest.approx(0.2 + TRUST_RESET_S) and gate.resets_total == 1
    assert gate.check(1.0, -500.0, 0.0, 0.0, 0.0).trusted  # its clock went back: a reboot
    with pytest.raises(ValueError):
        gate.check(2.0, math.nan, 0.0, 0.0, 0.0)


# --- the peer table ----------------------------------------------------------------------------


def peer(agent_id: int, seq: int, sent_s: float, x: float, **changes: object) -> StateMessage:
    values: dict[str, object] = dict(
        id=agent_id, seq=seq, time_boot_ms=round(1e3 * sent_s), x=x, y=0.0, lat_deg=0.0,
        lon_deg=0.0, alt_m=0.0, speed=5.0, heading=0.0, vx=5.0, vy=0.0, status="guiding",
    )  # fmt: skip
    values.update(changes)
    return StateMessage(**values)  # type: ignore[arg-type]


def test_a_peer_whose_position_jumps_is_not_believed_beyond_its_speed() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    for k in range(5):
        table.update(peer(2, k + 1, 0.2 * k, 1.0 * k), 0.2 * k)
    table.update(peer(2, 6, 1.0, 5.0 + 60.0), 1.0)  # 60 m off in one tick
    view = table.view(1.0)
    assert view.positions[0, 0] == pytest.approx(5.0) and table.implausible_total == 1


def test_a_peer_that_is_heard_but_not_flying_the_mission_is_only_an_obstacle() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(peer(2, 1, 0.0, 0.0, status="failsafe_telemetry"), 10.0)  # old, cut off
    table.update(peer(3, 1, 10.0, 40.0), 10.0)
    view = table.view(10.0)
    assert view.ids.tolist() == [3] and view.lost_ids.tolist() == [2]
    # Its old state is flown on no further than a guided timeout and a stop, though ten
    # seconds old.
    assert view.lost[0, 0] == pytest.approx(STOP_X) and view.lost[0, 2] == 10.0


def test_a_lost_peer_stops_at_the_deceleration_its_vehicle_message_says() -> None:
    def stop_x(braking: float | None) -> float:
        table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
        if braking is not None:
            table.set_braking(2, braking)
        table.update(peer(2, 1, 0.0, 0.0), 0.0)
        return float(table.view(10.0).lost[0, 0])

    assert stop_x(None) == pytest.approx(STOP_X)  # unheard: the gentlest stock loop
    # The paper's ideal vehicle brakes at 10 m/s^2: it stops 3.75 m short of the default.
    assert stop_x(10.0) == pytest.approx(5.0 * PEER_DROP_S + 25.0 / 20.0)
    # A claim no multicopter flies is clamped to PEER_BRAKE_RANGE_MPS2.
    low, high = PEER_BRAKE_RANGE_MPS2
    assert stop_x(1e-3) == pytest.approx(5.0 * PEER_DROP_S + 25.0 / (2.0 * low))
    assert stop_x(1e3) == pytest.approx(5.0 * PEER_DROP_S + 25.0 / (2.0 * high))
    assert stop_x(math.nan) == pytest.approx(STOP_X)


def test_a_rebooted_peer_on_a_shared_clock_is_not_taken_for_an_ancient_one() -> None:
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(peer(2, 1, 100.0, 0.0), 100.0)
    table.update(peer(2, 2, 0.5, 0.0, status="overridden", vx=0.0, speed=0.0), 100.6)
    view = table.view(100.6)
    assert view.lost_ids.tolist() == [2] and view.lost[0, 2] < 1.0


# --- the simulator's twin ----------------------------------------------------------------------


def test_the_twin_strikes_the_paths_and_agents_a_fault_names() -> None:
    partition = Fault("partition_bus", 10.0, duration_s=5.0, groups=((1, 2), (3,)))
    twin = FaultTwin([partition, Fault("freeze_agent", 12.0, (4,), 1.0)], n=4)
    assert twin.at(9.9).loss is None
    tick = twin.at(12.5)
    assert tick.loss is not None
    struck = [(r + 1, s + 1) for r, s in zip(*np.nonzero(tick.loss), strict=True)]
    assert sorted(struck) == [(1, 3), (2, 3), (3, 1), (3, 2)]
    assert tick.commanding.tolist() == [True, True, True, False]
    assert twin.at(13.0).commanding.all() and twin.at(15.0).loss is None
    said = [(f.kind, began) for f, began in twin.changes(16.0)]
    assert said == [("partition_bus", True), ("partition_bus", False),
                    ("freeze_agent", True), ("freeze_agent", False)]  # fmt: skip
    assert twin.changes(20.0) == []  # each said once


def three(duration_s: float = 300.0) -> Scenario:
    return Scenario(
        name="three", duration_s=duration_s, target=(0.0, 600.0), arrival_radius_m=20.0,
        swarm=SwarmSpec(n=3, positions=((-40.0, 0.0), (0.0, 0.0), (40.0, 0.0))),
    )  # fmt: skip


class Events:
    def __init__(self) -> None:
        self.events: list[tuple[float, str]] = []

    def log_mission(self, mission: object) -> None: ...

    def log_frame(self, frame: object) -> None: ...

    def log_event(
        self, time_s: float, text: str, *, level: str = "INFO", agent_id: int | None = None
    ) -> None:
        self.events.append((time_s, text))


def test_a_killed_agents_vehicle_holds_and_the_others_arrive_round_it() -> None:
    sink = Events()
    outcome = simulate(three(), 0, sink, faults=(Fault("kill_agent", 20.0, (2,)),))
    s = outcome.summary
    assert s["outcome"] == "arrived" and s["collisions_uav"] == 0
    block = s["faults"]
    assert block["failed_vehicles"] == [2] and block["unfailed_arrived"] == 2
    row = block["schedule"][0]
    assert row["vehicles"]["2"]["speed_at_end_mps"] == pytest.approx(0.0, abs=0.05)
    # Its last command flown until the guided timeout, then braked (at most 5 m/s for 3 s).
    assert 1.0 < row["vehicles"]["2"]["moved_m"] < 5.0 * GUIDED_TIMEOUT_S + 2.0
    assert "agent down, held" in row["vehicles"]["2"]["at_the_end"]
    assert (20.0, "fault injected: kill_agent [2] at 20 s") in sink.events
    others = np.delete(outcome.final_states[:, :2], 1, axis=0)
    assert np.linalg.norm(others - outcome.final_states[1, :2], axis=1).min() > 100.0


@pytest.mark.slow
def test_a_restarted_agent_rejoins_and_its_vehicle_arrives() -> None:
    restart = Fault("kill_agent", 20.0, (2,), duration_s=10.0)
    s = simulate(three(), 0, faults=(restart,)).summary
    assert s["outcome"] == "arrived" and s["collisions_uav"] == 0
    assert 2 in s["faults"]["arrived_vehicles"]  # with the swarm at the end, not left behind
    assert "guiding" in s["faults"]["schedule"][0]["vehicles"]["2"]["at_the_end"]


def test_a_gps_glitch_is_dead_reckoned_over_by_the_vehicle_and_its_peers() -> None:
    glitch = Fault("gps_glitch", 20.0, (2,), duration_s=6.0, offset_m=60.0)
    base = simulate(three(), 0).summary
    s = simulate(three(), 0, faults=(glitch,)).summary
    assert s["faults"]["own_positions_not_believed"] == 30  # every tick of the glitch
    assert s["collisions_uav"] == 0 and s["outcome"] == "arrived"
    assert s["min_separation_m"] == pytest.approx(base["min_separation_m"], abs=1.0)


@pytest.mark.slow
def test_a_partition_between_neighbours_leaves_no_contact() -> None:
    split = Fault("partition_bus", 20.0, duration_s=20.0, groups=((1, 3), (2,)))
    s = simulate(three(), 0, faults=(split,)).summary
    assert s["outcome"] == "arrived" and s["collisions_uav"] == 0


# --- the SITL's reboot and glitch --------------------------------------------------------------


def test_the_sitl_reboots_its_vehicle_clock_and_all_and_glitches_its_position() -> None:
    sim = Sim()
    sim.fly(10.0)
    before = sim.last("GLOBAL_POSITION_INT")
    sim.send(sim_param("SIM_GPS_GLITCH_E", 50.0))
    sim.run(0.5)
    glitched = sim.last("GLOBAL_POSITION_INT")
    east_before = frames.geodetic_to_enu(position(before), HOME)[0]
    east_glitched = frames.geodetic_to_enu(position(glitched), HOME)[0]
    assert east_glitched - east_before == pytest.approx(50.0, abs=0.5)
    assert sim.snap().east == pytest.approx(0.0, abs=0.5)  # it is where it was
    assert sim.ack(246, 1.0) == 0  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, accepted
    sim.run(1.0)
    after = sim.last("GLOBAL_POSITION_INT")
    beat = sim.last("HEARTBEAT")
    assert after.time_boot_ms < 1500 < before.time_boot_ms  # its clock from zero
    assert not beat.base_mode & 128  # disarmed
    assert sim.core.reboots[0] == 1 and sim.core.vehicles[0].params["SIM_GPS_GLITCH_E"] == 50.0


def sim_param(name: str, value: float) -> object:
    from agent.mavlink.codec import dialect

    return dialect.MAVLink_param_set_message(1, 1, name.encode(), value, 9)


def position(msg: object) -> frames.GeoPoint:
    return frames.GeoPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)  # type: ignore[attr-defined]


# --- the link cutter ---------------------------------------------------------------------------


def test_the_link_cutter_relays_both_ways_and_drops_everything_while_cut() -> None:
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    agent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    agent.bind(("127.0.0.1", 0))
    agent.settimeout(0.5)
    cutter = LinkCutter(vehicle.getsockname())
    try:
        agent.sendto(b"up", cutter.address)
        data, relay = vehicle.recvfrom(100)
        assert data == b"up"
        vehicle.sendto(b"down", relay)
        assert agent.recv(100) == b"down"
        cutter.cut = True
        agent.sendto(b"lost", cutter.address)
        vehicle.sendto(b"lost too", relay)
        with pytest.raises(TimeoutError):
            agent.recv(100)
        vehicle.settimeout(0.3)
        with pytest.raises(TimeoutError):
            vehicle.recv(100)
        deadline = time.monotonic() + 2.0
        while cutter.dropped < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cutter.dropped == 2
        cutter.cut = False
        agent.sendto(b"back", cutter.address)
        vehicle.settimeout(2.0)
        assert vehicle.recv(100) == b"back"
    finally:
        cutter.close()
        vehicle.close()
        agent.close()


# --- the command line --------------------------------------------------------------------------


def test_swarm_gcs_sim_takes_a_fault_file_and_refuses_a_bad_one(tmp_path: Path) -> None:
    table = '[[faults]]\nkind = "freeze_agent"\nat_s = 15\nids = [1]\nduration_s = 5\n'
    good = write(tmp_path, table)
    out = tmp_path / "sim"
    assert main(["sim", str(S1_N3), "--faults", str(good), "--no-record", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert summary["faults"]["schedule"][0]["fault"] == "freeze_agent [1] at 15 s for 5 s"
    bad = write(tmp_path, '[[faults]]\nkind = "freeze_agent"\nat_s = 15\nids = [7]\n')
    assert main(["sim", str(S1_N3), "--faults", str(bad), "--out", str(out)]) == EXIT_BAD_INPUT


def test_a_vehicle_holds_while_a_peer_lost_nearby_is_tracked_then_flies_on() -> None:
    from agent.decision import Guidance
    from agent.mission import MissionSpec
    from agent.peers import LOST_TRACK_S
    from tests.support.decisions import Own

    spec = MissionSpec.from_scenario(three())
    guidance = Guidance(1, spec)
    table = PeerTable(1, PEER_STALE_S, PEER_DROP_S, clock="shared")
    table.update(peer(2, 1, 0.0, 30.0), 0.0)  # 30 m east, flying east at 5 m/s
    table.update(peer(3, 1, 0.0, 400.0), 0.0)  # far off
    own = Own(0.0, 0.0, 0.0, 4.0)
    assert guidance.step(own, table.view(0.2)).result is not None  # heard: the field's way
    view = table.view(PEER_DROP_S + 1.0)  # both silent past the drop time: lost, tracked
    assert view.tracked.tolist() == [2, 3] and view.ids.tolist() == []
    decision = guidance.step(own, view)
    assert decision.result is None and not decision.blocked  # held, not blocked
    assert guidance.holding_for == (2,)  # for the near one only
    later = table.view(LOST_TRACK_S + 1.0)  # its track over: a static threat, flown round
    assert later.tracked.tolist() == [] and later.lost_ids.tolist() == [2, 3]
    assert guidance.step(own, later).result is not None and guidance.holding_for == ()


def test_the_gcs_takes_a_glitch_it_injected_out_of_the_position_only_where_it_shows() -> None:
    from gcs.live.faults import LiveFaults

    faults = LiveFaults([], processes=None, vehicles=None)  # type: ignore[arg-type]
    faults.truth_offsets[2] = np.array([0.0, -50.0])
    truth = [np.array([0.0, 1.0 * t]) for t in range(6)]
    reported = [truth[0], truth[1], truth[2] + (0.0, -50.0), truth[3] + (0.0, -50.0), truth[4],
                truth[5]]  # fmt: skip  # the glitch reaches the vehicle late, and ends
    for t, r in zip(truth, reported, strict=True):
        np.testing.assert_allclose(faults.truth(2, r), t)
