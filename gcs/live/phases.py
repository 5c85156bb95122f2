"""The phases of a live run, on its `LiveRun`: preflight (heartbeats, agents started, mission
out, every agent ready), the go and the watched flight (`flight_step`), and the ending. Every
wall time is read on the run's clock."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from agent.bus import wire
from agent.guidance.tick import Mission
from agent.mission import MissionSpec
from gcs.live.faults import LiveFaults
from gcs.live.state import LiveRun, Outcome

MISSION_REPEAT_S = 1.0
GO_REPEAT_S = 0.5
GO_TIMEOUT_S = 20.0
"""Wall seconds for every agent to report guiding after the go."""
ABORT_CONFIRM_S = 5.0


def fly(run: LiveRun, mission: bytes, preflight_timeout_s: float) -> Outcome:
    """Preflight (heartbeats, agents started, mission out, every agent ready), then the go and
    the watched flight."""
    outcome = preflight(run, mission, preflight_timeout_s)
    return outcome if outcome is not None else flight(run, mission)


def preflight(run: LiveRun, mission: bytes, timeout_s: float) -> Outcome | None:
    """Until every agent is ready and every vehicle's position known; an outcome if the run
    ends before (a vehicle lost, or the time is up)."""
    deadline = run.clock() + timeout_s

    def ended(waiting_for: str) -> Outcome | None:
        if (why := run.lost()) is not None:
            run.reason = why
            return "lost_vehicle"
        if run.clock() > deadline:
            run.reason = f"preflight not done in {timeout_s:.0f} s: {waiting_for}"
            return "timeout"
        return None

    vehicles = run.watch.vehicles
    while silent := [k for k, v in vehicles.items() if not v.via_bus and v.system_id is None]:
        if (outcome := ended(f"no heartbeat from vehicle(s) {silent}")) is not None:
            return outcome
        run.pump()
    run.launcher.start_agents(run.watch.system_ids())
    if run.launcher.agents:
        run.event("agents started")
    else:  # joined: they run on their vehicles already
        run.event(f"joined swarm {run.launcher.swarm}: waiting for agents {run.ids}")
    last_mission = -math.inf
    early: set[int] = set()
    while True:
        ready = all(run.status.get(k) in ("ready", "guiding") for k in run.ids)
        if ready and run.positions() is not None:
            return None
        now = run.clock()
        waiting = any(run.status.get(k) in (None, "waiting_mission") for k in run.ids)
        if waiting and now - last_mission >= MISSION_REPEAT_S:
            last_mission = now
            run.bus.put_raw(wire.mission_key(run.launcher.swarm), mission)
        for k in run.ids:
            if run.status.get(k) == "guiding" and k not in early:
                early.add(k)
                run.event("started guiding before the go", k, level="WARN")
        if (outcome := ended(run.describe_agents())) is not None:
            return outcome
        run.pump()


def flight(run: LiveRun, mission: bytes) -> Outcome:
    """The go (t = 0), repeated until every agent guides, and the watched flight. An agent
    that restarts in flight (waiting for its mission, then ready) is given the mission flown
    (its obstacles as known now) and the go again: it rejoins, the mission goes on."""
    run.start_clock()
    run.event("go: every agent ready, t = 0")
    run.mission = mission
    go = wire.encode_command(wire.CommandMessage("go"))
    go_deadline = run.clock() + GO_TIMEOUT_S
    last_go = last_mission = -math.inf
    all_guiding = False
    while True:
        now = run.clock()
        if not all_guiding:
            if all(run.status.get(k) in ("guiding", "arrived") for k in run.ids):
                all_guiding = True
                run.event("every agent guiding")
            elif now > go_deadline:
                run.reason = f"not every agent guiding {GO_TIMEOUT_S:.0f} s after the go: " + (
                    run.describe_agents()
                )
                return "timeout"
        statuses = [run.status.get(k) for k in run.ids]
        if run.on_bus and (not all_guiding or "ready" in statuses) and now - last_go >= GO_REPEAT_S:
            last_go = now
            run.bus.put_raw(wire.command_key(run.launcher.swarm), go)
        # A restarted agent says nothing until it has a mission: any agent silent gets it too.
        missing = "waiting_mission" in statuses or not run.flying().all()
        if run.on_bus and missing and now - last_mission >= MISSION_REPEAT_S:
            last_mission = now
            run.bus.put_raw(wire.mission_key(run.launcher.swarm), run.mission)
        if (outcome := flight_step(run)) is not None:
            return outcome


def flight_step(run: LiveRun) -> Outcome | None:
    """One pass of the watched flight, after the go: poll the links and the bus, check for
    contacts, and on each tick of the vehicles' clock record a frame and test for arrival and
    the time limit. The outcome once the run is over (why in `run.reason`), else None. The
    flight loop and the GCS benchmark both run on it."""
    assert run.t0_ms is not None
    moved = run.pump()
    if run.faults is not None:
        step_faults(run, run.faults)
    positions = run.positions()
    assert positions is not None  # every vehicle's position was known before the go
    # Between ticks too (every CONTACT_CHECK_MS): no contact slips by between frames.
    run.observe(positions, moved)
    if (why := run.lost()) is not None:
        run.reason = why
        return "lost_vehicle"
    # Tick on the vehicles' clock; a poll that spans several periods yields one frame.
    dt = run.scenario.params.sample_period_s
    tick = math.floor((run.vehicle_time_ms() - run.t0_ms) / 1000.0 / dt + 1e-9)
    if tick < run.ticks:
        return None
    run.skipped_ticks += tick - run.ticks
    previous_s, run.time_s = run.time_s, tick * dt
    for change in run.scenario.obstacle_changes_s:
        if previous_s < change <= run.time_s:
            report_obstacles(run, change)
    run.ticks = tick + 1
    run.observe(positions, moved, tick=True)
    frame = run.frame(positions)
    run.recorder.log_frame(frame)
    if run.faults is not None:
        run.faults.observe(run.time_s, positions, frame.speeds)
    radius = run.scenario.arrival_radius_m
    flying = run.flying()
    centroid = positions[flying].mean(axis=0) if flying.any() else None
    if centroid is not None and np.linalg.norm(centroid - run.scenario.target_array) <= radius:
        run.arrived_at = run.time_s
        run.reason = f"centroid within {radius:.0f} m of the target"
        return "arrived"
    if stuck := [k for k in run.ids if run.status.get(k) == "blocked"]:
        run.reason = f"vehicle(s) {stuck} found no way left to the target"
        return "blocked"
    if run.time_s >= run.scenario.duration_s:
        run.reason = f"duration {run.scenario.duration_s:.0f} s reached"
        return "timeout"
    return None


def step_faults(run: LiveRun, faults: LiveFaults) -> None:
    """Inject and end what the schedule says now, and say so; a GCS back on the bus
    republishes the mission (an obstacle reported meanwhile reaches the swarm now)."""
    back = faults.step(run.clock_s())
    run.on_bus = not faults.gcs_silent
    for level, text in faults.take_events():
        run.event(text, level=level)
        run.say(f"{run.stamp()} {text}")
    if back and run.mission:
        run.bus.put_raw(wire.mission_key(run.launcher.swarm), run.mission)


def report_obstacles(run: LiveRun, at_s: float) -> None:
    """Republish the mission with the obstacles known from `at_s` on (one reported in flight):
    the agents take it as an update of the mission they fly."""
    spec = MissionSpec.from_scenario(run.scenario)
    known = Mission(spec.mission.target, run.scenario.obstacles_at(at_s))
    update = dataclasses.replace(spec, mission=known).to_wire()
    run.mission = wire.encode_mission(update)
    if run.on_bus:  # a GCS off the bus reports it when it is back
        run.bus.put_raw(wire.mission_key(run.launcher.swarm), run.mission)
    run.event(f"obstacle map updated: {known.obstacles.shape[0]} obstacles", level="WARN")
    run.say(f"{run.stamp()} obstacle map updated: {known.obstacles.shape[0]} obstacles")


def end_run(run: LiveRun, outcome: Outcome) -> None:
    """Record and say how the run ended, then end the flight: "hold" after an arrival, "abort"
    otherwise (the agents' abort action: hold for the vehicles this GCS started), and wait a
    bounded time for the agents to say so; the launcher then ends every process. An agent that
    never heard it still holds: SIGTERM makes a flying agent leave its vehicle holding."""
    run.ending = True
    if run.t0_ms is None:  # ended before the go: its events still go on sim_time
        run.start_clock()
    level = "INFO" if outcome == "arrived" else "WARN"
    run.event(f"mission ended: {outcome} ({run.reason})", level=level)
    run.say(f"{run.stamp()} mission ended: {outcome} ({run.reason}); holding every vehicle")
    # Blocked vehicles hold where they stopped, short of the obstacle: never sent home through it.
    command = wire.CommandMessage("hold" if outcome in ("arrived", "blocked") else "abort")
    if run.on_bus:  # a lost GCS commands nothing: arrived agents hold by themselves
        run.bus.put_raw(wire.command_key(run.launcher.swarm), wire.encode_command(command))
    deadline = run.clock() + ABORT_CONFIRM_S
    flying = ("guiding", "arrived", "ready")  # a blocked agent already holds its vehicle
    while run.clock() < deadline and any(run.status.get(k) in flying for k in run.ids):
        run.pump()
