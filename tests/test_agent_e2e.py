"""End to end on loopback: a real `sitl-fleet` and one real `swarm-agent` process per vehicle,
flying scenario s1_n3, watched through the vehicles' own telemetry (the truth) and the bus.
Every process is started by the harness and ended by its pid; every wait has a deadline."""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent import frames
from agent.bus import Bus, BusSettings, wire
from agent.mavlink.codec import dialect
from agent.mavlink.messages import position_hold_setpoint
from agent.mavlink.modes import CopterMode as Mode
from agent.mission import MissionSpec
from agent.scenario import Scenario
from gcs.launch import free_port
from tests.support.hostile import flood
from tests.support.scenarios import S1_N3, s1_n3_of
from tests.support.swarm import SwarmRun

pytestmark = pytest.mark.slow

ACCEPTED = dialect.MAV_RESULT_ACCEPTED
SPEEDUP = 3.0  # wall-clock latency counts SPEEDUP times in vehicle time: keep margin
PREFLIGHT_DEADLINE_S = 40.0
RUN_DEADLINE_S = 300.0 / SPEEDUP + 30.0
ALL = {1, 2, 3}


def swarm_run(tmp_path: Path, name: str, scenario: Scenario, **options: Any) -> SwarmRun:
    mission = S1_N3 if scenario.swarm.n == 3 else s1_n3_of(tmp_path, scenario.swarm.n)
    return SwarmRun(tmp_path, name, scenario, mission, SPEEDUP, **options)


def assert_arrived_safely(run: SwarmRun, ids: set[int]) -> None:
    w = run.watch
    print(f"min separation {w.min_separation_m:.2f} m, clearance {w.min_clearance_m:.2f} m")
    assert run.centroid_distance(ids) <= run.scenario.arrival_radius_m + 5.0
    assert w.min_separation_m >= 2.0 * run.scenario.params.aircraft_radius_m
    assert w.min_clearance_m >= 0.0  # edge to edge: no body touched an obstacle


def test_three_agents_fly_s1_n3_to_arrival_then_abort(tmp_path: Path, s1_n3: Scenario) -> None:
    with swarm_run(tmp_path, "e2e_clean", s1_n3, agent_args=("--abort-action", "land")) as run:
        run.until(lambda: run.all_status("guiding"), PREFLIGHT_DEADLINE_S, "preflight")
        run.until(lambda: run.all_status("arrived"), RUN_DEADLINE_S, "arrival")
        for _ in range(10):
            run.pump()
        assert_arrived_safely(run, ALL)
        # The agents' mission-frame positions agree with the vehicles' own telemetry.
        for k, state in run.watch.states.items():
            x, y, _ = run.watch.positions[k]
            assert math.hypot(state.x - x, state.y - y) < 2.0
        diags = run.watch.diags
        assert all(not d.fallback and sum(d.rejected.values()) == 0 for d in diags.values())
        assert len(run.watch.tick_ms) > 300
        print("tick_ms p99", np.percentile(run.watch.tick_ms, 99))
        # The mission over, the GCS says hold: every agent holds, whatever its abort action.
        hold = wire.encode_command(wire.CommandMessage("hold"))
        run.observer.put_raw(wire.command_key(run.swarm), hold)
        run.until(lambda: run.all_status("holding"), 5.0, "hold")
        held = {k: p[2] for k, p in run.watch.positions.items()}
        run.pump_for(6.0)  # a landing at LAND_SPEED would be metres down by now
        for k, p in run.watch.positions.items():
            assert p[2] == pytest.approx(held[k], abs=0.5), (k, held[k], p[2])
        # Then an abort: every agent flies its configured action (land).
        abort = wire.encode_command(wire.CommandMessage("abort"))
        run.observer.put_raw(wire.command_key(run.swarm), abort)
        run.until(lambda: run.all_status("aborted"), 5.0, "abort")
        run.until(lambda: all(p[2] < 0.3 for p in run.watch.positions.values()), 20.0, "landing")
        run.stop_agents()
        assert all(p.returncode == 0 for p in run.agents.values())
        assert all("stopped after" in run.log(k) for k in run.agents)
        run.until(lambda: run.all_status("stopped"), 5.0, "stopped states")


def test_agent_flies_on_and_drops_a_killed_peer(tmp_path: Path, s1_n3: Scenario) -> None:
    with swarm_run(tmp_path, "e2e_kill", s1_n3) as run:
        run.until(lambda: run.all_status("guiding"), PREFLIGHT_DEADLINE_S, "preflight")
        start = {k: s.time_boot_ms for k, s in run.watch.states.items()}
        run.until(
            lambda: all(s.time_boot_ms > start[k] + 30_000 for k, s in run.watch.states.items()),
            30.0, "30 s of flight",
        )  # fmt: skip
        # Kill the rearmost agent: its vehicle then holds (GUIDED timeout) behind the others.
        victim = min(run.watch.positions, key=lambda k: run.watch.positions[k][1])
        survivors = ALL - {victim}
        run.kill_agent(victim)
        killed_at = {k: run.watch.states[k].time_boot_ms for k in survivors}
        run.until(
            lambda: all(
                run.watch.diags[k].time_boot_ms > killed_at[k] + 4_000
                and victim not in run.watch.diags[k].visible_neighbours
                for k in survivors
            ),
            30.0, "survivors dropping the killed peer",
        )  # fmt: skip
        run.until(lambda: run.all_status("arrived", survivors), RUN_DEADLINE_S, "arrival")
        assert_arrived_safely(run, survivors)


def test_garbage_flood_leaves_the_swarm_flying(tmp_path: Path, s1_n3: Scenario) -> None:
    with swarm_run(tmp_path, "e2e_flood", s1_n3) as run:
        attacker = Bus(
            BusSettings(
                listen=(f"tcp/127.0.0.1:{free_port()}",),
                connect=tuple(run.endpoint(k) for k in ALL),
            ),
            run.swarm, 249, time.monotonic, 3.0,
        )  # fmt: skip
        stop = threading.Event()
        sent: list[int] = []
        thread = threading.Thread(
            target=lambda: sent.append(
                flood(attacker, run.swarm, sorted(ALL), stop, lambda: dict(run.watch.states),
                      np.random.default_rng(3))
            ),
            daemon=True,
        )  # fmt: skip
        try:
            run.until(lambda: run.all_status("guiding"), PREFLIGHT_DEADLINE_S, "preflight")
            thread.start()
            run.until(lambda: run.all_status("arrived"), RUN_DEADLINE_S, "arrival under flood")
        finally:
            stop.set()
            thread.join(timeout=5)
            attacker.close()
        assert sent and sent[0] > 2000  # about 500/s: 30 times the swarm's own state traffic
        assert_arrived_safely(run, ALL)
        for k in ALL:
            rejected = run.watch.diags[k].rejected
            print(k, "rejected", rejected, "missed", run.watch.diags[k].missed_deadlines)
            for reason in ("malformed", "spoofed_own_id", "version", "out_of_range", "wrong_kind"):
                assert rejected.get(reason, 0) > 0, (k, rejected)
            assert rejected.get("replay", 0) + rejected.get("seq_jump", 0) > 0, (k, rejected)
        assert all(not d.fallback for d in run.watch.diags.values())


def test_lone_agent_mission_from_bus_failsafe_and_sigterm_hold(
    tmp_path: Path, s1_n3: Scenario
) -> None:
    """One agent started without --mission waits for it on the bus; with no peers (the bus
    silent) it flies alone; telemetry stopping (the fleet paused by SIGSTOP) stops its
    commanding until telemetry returns; SIGTERM mid-flight exits cleanly, vehicle holding."""
    alone = replace(s1_n3, swarm=replace(s1_n3.swarm, n=1))
    with swarm_run(tmp_path, "e2e_alone", alone, mission_file=False) as run:
        mission = wire.encode_mission(MissionSpec.from_scenario(alone).to_wire())
        run.observer.put_raw(wire.mission_key(run.swarm), b"not a mission")

        def published_and_ready() -> bool:
            if run.watch.status.get(1) in (None, "waiting_mission"):
                run.observer.put_raw(wire.mission_key(run.swarm), mission)  # as a GCS repeats it
            return run.all_status("ready")

        run.until(published_and_ready, PREFLIGHT_DEADLINE_S, "mission and preflight")
        # A mission from the bus waits for the go: still ready, hovering, a while later.
        hover_from = run.watch.states[1].time_boot_ms
        run.until(lambda: run.watch.states[1].time_boot_ms > hover_from + 3_000, 10.0, "hover")
        assert run.all_status("ready") and run.watch.states[1].speed < 0.5
        # Another ground station sinks it 6 m below the mission altitude (as a take-off cut
        # short or baro drift would): once guiding, the altitude loop climbs it back.
        altitude = s1_n3.geo.altitude_m
        x, y, _ = run.watch.positions[1]
        low = frames.enu_to_geodetic(x, y, altitude - 6.0, run.origin)
        run.truth[1].send(position_hold_setpoint(1, 0, low))
        run.until(lambda: run.watch.positions[1][2] < altitude - 5.5, 15.0, "sinking")
        go = wire.encode_command(wire.CommandMessage("go"))

        def gone() -> bool:
            run.observer.put_raw(wire.command_key(run.swarm), go)
            return run.all_status("guiding")

        run.until(gone, 10.0, "go")
        assert "mission refused" not in run.log(1)
        t0 = run.watch.states[1].time_boot_ms
        run.until(lambda: run.watch.states[1].time_boot_ms > t0 + 10_000, 10.0, "flight")
        assert run.watch.states[1].speed > 2.0
        assert run.watch.positions[1][2] == pytest.approx(altitude, abs=0.5)
        fleet = run.fleet.proc
        assert fleet is not None
        fleet.send_signal(signal.SIGSTOP)
        try:
            run.until(lambda: run.all_status("failsafe_telemetry"), 10.0, "telemetry failsafe")
        finally:
            fleet.send_signal(signal.SIGCONT)
        run.until(lambda: run.all_status("guiding"), 10.0, "guidance resumed")
        run.stop_agents()
        assert run.agents[1].returncode == 0
        run.until(lambda: run.all_status("stopped"), 5.0, "stopped state")
        held = run.watch.states[1]  # published right after the hold was sent: the hold point
        t1 = time.monotonic()
        run.until(lambda: time.monotonic() - t1 > 10.0 / SPEEDUP, 15.0, "10 vehicle s of hold")
        x1, y1, _ = run.watch.positions[1]
        t2 = time.monotonic()
        run.until(lambda: time.monotonic() - t2 > 5.0 / SPEEDUP, 15.0, "5 more vehicle s")
        x2, y2, _ = run.watch.positions[1]
        # Stopped from about 5 m/s it brakes, comes back to the hold point and stays there.
        assert math.hypot(x1 - held.x, y1 - held.y) < 1.5
        assert math.hypot(x2 - x1, y2 - y1) < 0.3
        assert run.watch.min_clearance_m >= 0.0


def test_a_pilot_taking_the_vehicle_out_of_guided_is_never_fought(
    tmp_path: Path, s1_n3: Scenario
) -> None:
    """Mid-flight another ground station switches the vehicle to LOITER: the agent says it is
    overridden, stops commanding (the vehicle holds where it was) and does not switch back."""
    alone = replace(s1_n3, swarm=replace(s1_n3.swarm, n=1))
    with swarm_run(tmp_path, "e2e_override", alone) as run:
        run.until(lambda: run.all_status("guiding"), PREFLIGHT_DEADLINE_S, "preflight")
        run.pump_for(5.0)
        assert run.watch.states[1].speed > 2.0
        loiter = float(Mode.LOITER)
        assert run.truth[1].command(1, dialect.MAV_CMD_DO_SET_MODE, (1, loiter)) == ACCEPTED
        run.until(lambda: run.all_status("overridden"), 10.0, "override noticed")
        assert "left guided mode" in run.log(1)
        run.pump_for(8.0)  # LOITER brakes to a stop; no setpoint drags it on
        x1, y1, _ = run.watch.positions[1]
        run.pump_for(4.0)
        x2, y2, _ = run.watch.positions[1]
        assert math.hypot(x2 - x1, y2 - y1) < 0.5
        heartbeat = next(m for m in reversed(run.truth[1].received) if m.get_type() == "HEARTBEAT")
        assert heartbeat.custom_mode == int(Mode.LOITER)  # still the pilot's mode
        assert run.all_status("overridden")
