"""The in-process simulator: every agent's own decision step against a simulated fleet, with
the sockets left out, measured and optionally recorded.

Each agent is what the agent process runs: its `Guidance` (the guidance tick, the setpoint
shaping, the failure fallback) deciding from its own `PeerTable`, which a simulated bus fills
with the others' states as the Zenoh bus would (after a latency, within a communication range,
with random loss, all per scenario; by default every state reaches everyone at once). A peer
not heard from is extrapolated along its last velocity, flagged stale after `PEER_STALE_S` and
forgotten after `PEER_DROP_S`, exactly as on board. The fleet is a `sitl.plant.FleetPlant`: the
paper's ideal vehicle (eq. 1 with the inputs applied exactly), or with `[sim] vehicle = "sitl"`
the built-in SITL's closed loop following each agent's velocity setpoints after an actuation
delay, as the vehicles of a live run do.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage
from agent.decision import Decision, Guidance
from agent.guidance.qp import SolveStatus
from agent.guidance.saa import Topology, d_mean, swarm_topology
from agent.guidance.tick import Mission
from agent.mission import MissionSpec
from agent.peers import PEER_DROP_S, PEER_STALE_S, PeerTable
from agent.scenario import Scenario, initial_states
from agent.vehicle import ARDUCOPTER_PARAMS, HEADING, SPEED, response_from_params, tuned_for
from gcs.metrics import CommandLimits, RunMetrics
from gcs.record.schema import SAFETY_OVERRIDE_EVENT
from gcs.summary import RunSummary, run_summary
from gcs.trace import MissionGeometry, SwarmFrame
from sitl.params import ARDUPILOT, ParamStore
from sitl.plant import FleetPlant, IdealFleet, SetpointFleet

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PHYSICS_SUBSTEP_S = 0.02
"""Fleet integration step (50 Hz); separation is checked at every sub-step."""


class FrameSink(Protocol):
    """Where a run's frames go (the rerun recorder, or a test's list)."""

    def log_mission(self, mission: MissionGeometry) -> None: ...

    def log_frame(self, frame: SwarmFrame) -> None: ...


@runtime_checkable
class DiagSink(Protocol):
    """A sink that also takes the agents' per-tick diagnostics (the rerun recorder): the
    simulator gives it each agent's `active_constraints`, as a live run's agents do."""

    def log_diag(self, time_s: float, agent_id: int, values: Mapping[str, float]) -> None: ...


BLOCKED_HOLD_S = 10.0
"""A run in which a vehicle found itself blocked goes on this long (the vehicles braking to a
hold), then ends."""


@runtime_checkable
class EventSink(Protocol):
    """A sink that also takes text events (the rerun recorder)."""

    def log_event(
        self, time_s: float, text: str, *, level: str = "INFO", agent_id: int | None = None
    ) -> None: ...


@dataclass(frozen=True)
class Measured:
    """A vehicle's measured horizontal state, as its agent reads it from telemetry."""

    x: float
    y: float
    vx: float
    vy: float
    speed: float
    heading: float


@dataclass
class SimBus:
    """The bus between the simulated agents: every agent's state, broadcast each tick, reaches
    the others `delay_ticks` later if they are within `comm_range_m` and the message is not
    lost (independently per receiver, with `loss_probability`)."""

    n: int
    comm_range_m: float
    delay_ticks: int
    loss_probability: float
    rng: np.random.Generator

    def __post_init__(self) -> None:
        self._sent: deque[list[StateMessage]] = deque(maxlen=self.delay_ticks + 1)

    def deliver(self, broadcast: list[StateMessage]) -> Iterator[tuple[int, StateMessage]]:
        """Send this tick's states; (receiver row, state) of what arrives now."""
        self._sent.append(broadcast)
        if len(self._sent) <= self.delay_ticks:
            return
        sent = self._sent[0]
        xy = np.array([(m.x, m.y) for m in sent])
        received = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2) <= self.comm_range_m
        if self.loss_probability > 0.0:
            received &= self.rng.random((self.n, self.n)) >= self.loss_probability
        np.fill_diagonal(received, False)
        for receiver, sender in zip(*np.nonzero(received), strict=True):
            yield int(receiver), sent[sender]


@dataclass(frozen=True)
class RunOutcome:
    summary: RunSummary
    final_states: FloatArray


def mission_geometry(scenario: Scenario) -> MissionGeometry:
    return MissionGeometry(
        name=scenario.name,
        target=scenario.target_array,
        arrival_radius_m=scenario.arrival_radius_m,
        obstacles=scenario.obstacles_at(math.inf),  # the map shows obstacles reported later too
        desired_distance_m=scenario.params.desired_distance_m,
        aircraft_radius_m=scenario.params.aircraft_radius_m,
        ids=np.arange(1, scenario.swarm.n + 1, dtype=np.int64),
    )


def simulate(
    scenario: Scenario,
    seed: int,
    sink: FrameSink | None = None,
    wall_clock: Callable[[], float] = time.perf_counter,
) -> RunOutcome:
    """Fly one run of a scenario; stops on arrival (centroid within the arrival radius of the
    target) or at duration_s. Deterministic for a given scenario and seed."""
    params, limits = scenario.params, scenario.vehicle
    n, dt = scenario.swarm.n, params.sample_period_s
    rng = np.random.default_rng(seed)
    spec = MissionSpec.from_scenario(scenario)
    # Contacts count against the obstacles there at the time (one reported in flight appears
    # when it is reported).
    obstacles = scenario.obstacles_at(0.0)
    reported = deque(scenario.obstacle_changes_s)
    peers = [PeerTable(i + 1, PEER_STALE_S, PEER_DROP_S) for i in range(n)]
    physics_dt = dt / max(1, round(dt / PHYSICS_SUBSTEP_S))
    plant: FleetPlant
    if scenario.sim.vehicle == "sitl":
        # The built-in SITL's ArduCopter with its stock parameters; each agent reads them and
        # flies its MPC by them, as on board.
        vehicle = ParamStore(1, table=ARDUPILOT)
        plant = SetpointFleet(
            initial_states(scenario, seed), vehicle.limits(), scenario.geo.altitude_m,
            scenario.sim.actuation_delay_s, gains=vehicle.gains(), physics_dt=physics_dt,
        )  # fmt: skip
        response = response_from_params(False, {k: vehicle[k] for k in ARDUCOPTER_PARAMS})
        assert response is not None  # the SITL's own defaults are in range
        spec = dataclasses.replace(spec, params=tuned_for(spec.params, response))
    else:
        plant = IdealFleet(initial_states(scenario, seed), limits, physics_dt)
    agents = [Guidance(i + 1, spec) for i in range(n)]
    bus = SimBus(
        n, scenario.sim.comm_range_m, round(scenario.sim.latency_s / dt),
        scenario.sim.loss_probability, rng,
    )  # fmt: skip
    metrics = RunMetrics(aircraft_radius=params.aircraft_radius_m)
    if sink is not None:
        sink.log_mission(mission_geometry(scenario))
    diag_sink: DiagSink | None = sink if isinstance(sink, DiagSink) else None
    event_sink: EventSink | None = sink if isinstance(sink, EventSink) else None
    blocked: list[int] = []
    ends_at: float | None = None
    overriding = [False] * n

    solver_ms: list[float] = []
    tick_ms: list[float] = []
    slack_ticks = fallback_ticks = inaccurate_ticks = 0
    max_ticks = math.floor(scenario.duration_s / dt + 1e-9)
    arrived_at: float | None = None
    started = wall_clock()
    states = plant.horizontal.copy()
    metrics.observe_positions(states[:, :2], obstacles)
    tick = 0
    for tick in range(max_ticks):
        now = tick * dt
        positions = states[:, :2]
        velocities = plant.velocities().copy()
        measured = [_measured(row, v) for row, v in zip(states, velocities, strict=True)]
        while reported and reported[0] <= now + 1e-9:
            reported.popleft()
            obstacles = scenario.obstacles_at(now + 1e-9)
            known = Mission(spec.mission.target, obstacles)
            for agent in agents:
                agent.set_mission(known)  # as the GCS republishes the mission in a live run
            if event_sink is not None:
                event_sink.log_event(
                    now, f"obstacle map updated: {known.obstacles.shape[0]} obstacles"
                )
        for receiver, state in bus.deliver(_broadcast(tick, now, measured)):
            peers[receiver].update(state, now)
        decisions: list[Decision] = []
        for i in range(n):
            began = wall_clock()
            decision = agents[i].step(measured[i], peers[i].view(now))
            tick_ms.append(1e3 * (wall_clock() - began))
            decisions.append(decision)
            if decision.result is not None:
                solution = decision.result.solution
                solver_ms.append(solution.solver_ms)
                slack_ticks += solution.slack_used
                fallback_ticks += solution.fallback
                inaccurate_ticks += solution.status is SolveStatus.INACCURATE
        truth = swarm_topology(positions, obstacles)
        swarm_d_mean = d_mean(positions, truth)
        metrics.observe_tick(
            now,
            positions,
            states[:, HEADING],
            truth.arcs[truth.visible],
            truth.n_subswarms,
            swarm_d_mean,
        )
        threats = np.array(
            [d.result.solution.active_threats if d.result is not None else 0 for d in decisions]
        )
        metrics.observe_flight(now, positions, velocities, *_commands(decisions), threats > 0)
        if sink is not None:
            sink.log_frame(_frame(now, states, truth, decisions, swarm_d_mean))
        if event_sink is not None:
            for i, d in enumerate(decisions):
                if d.safety_override and not overriding[i]:
                    event_sink.log_event(now, SAFETY_OVERRIDE_EVENT, level="WARN", agent_id=i + 1)
        overriding = [d.safety_override for d in decisions]
        if diag_sink is not None:
            for i, count in enumerate(threats):
                values = {
                    "active_constraints": float(count),
                    "safety_override": float(decisions[i].safety_override),
                }
                diag_sink.log_diag(now, i + 1, values)
        if np.linalg.norm(positions.mean(axis=0) - spec.mission.target) <= spec.arrival_radius_m:
            arrived_at = now
            break
        blocked = [i + 1 for i, d in enumerate(decisions) if d.blocked]
        if blocked and ends_at is None:
            # The swarm cannot make its mission: it holds, and the run ends once the vehicles
            # had time to stop (their braking is flown and checked for contact, as live).
            ends_at = now + BLOCKED_HOLD_S
            if event_sink is not None:
                why = f"mission ended: blocked (vehicles {blocked}); holding"
                event_sink.log_event(now, why, level="WARN")
        if ends_at is not None and now >= ends_at:
            break
        plant.follow(decisions)
        trace = plant.advance(dt)
        states = plant.horizontal.copy()
        metrics.observe_positions(trace, obstacles)
    sim_time = arrived_at if arrived_at is not None else (tick + 1) * dt
    summary = run_summary(
        scenario,
        seed,
        metrics,
        sim_time_s=sim_time,
        wall_time_s=wall_clock() - started,
        arrived_at_s=arrived_at,
        qp_slack_ticks=slack_ticks,
        fallback_ticks=fallback_ticks,
        qp_inaccurate_ticks=inaccurate_ticks,
        solver_ms=solver_ms,
        tick_ms=tick_ms,
        limits=CommandLimits.of(spec.params),
    )
    summary["safety_overrides"] = sum(agent.safety_overrides for agent in agents)
    summary["blocked"] = blocked
    summary["outcome"] = (
        "arrived" if arrived_at is not None else ("blocked" if blocked else "timeout")
    )
    return RunOutcome(summary=summary, final_states=states)


def _measured(state: FloatArray, velocity: FloatArray) -> Measured:
    return Measured(
        float(state[0]), float(state[1]), float(velocity[0]), float(velocity[1]),
        float(state[SPEED]), float(state[HEADING]),
    )  # fmt: skip


def _broadcast(tick: int, now: float, measured: list[Measured]) -> list[StateMessage]:
    """Every agent's state message of this tick (the simulated vehicles have no geodetic
    position: only the mission-frame fields are read by the peers)."""
    boot_ms = round(1e3 * now)
    return [_state_message(i + 1, tick + 1, boot_ms, m) for i, m in enumerate(measured)]


def _state_message(agent_id: int, seq: int, boot_ms: int, m: Measured) -> StateMessage:
    return StateMessage(
        agent_id, seq, boot_ms, m.x, m.y, 0.0, 0.0, 0.0, m.speed, m.heading, m.vx, m.vy,
        "guiding",
    )  # fmt: skip


def _commands(decisions: list[Decision]) -> tuple[FloatArray, FloatArray]:
    """(N,) u_V and (N,) u_psi of the tick; zeros for a failed tick (it flew the fallback)."""
    results = [d.result for d in decisions]
    return (
        np.array([r.u_speed if r is not None else 0.0 for r in results]),
        np.array([r.u_heading if r is not None else 0.0 for r in results]),
    )


def _frame(
    now: float,
    states: FloatArray,
    truth: Topology,
    decisions: list[Decision],
    swarm_d_mean: float,
) -> SwarmFrame:
    results = [d.result for d in decisions]
    u_speed, u_heading = _commands(decisions)
    n_p = max(
        (r.solution.predicted_positions.shape[0] for r in results if r is not None), default=1
    )
    # A failed tick predicts nothing: its vehicle is drawn where it is.
    predicted = np.stack(
        [
            r.solution.predicted_positions if r is not None else np.tile(states[i, :2], (n_p, 1))
            for i, r in enumerate(results)
        ]
    )
    return SwarmFrame(
        time_s=now,
        positions=states[:, :2].copy(),
        speeds=states[:, SPEED].copy(),
        headings=states[:, HEADING].copy(),
        u_speed=u_speed,
        u_heading=u_heading,
        arcs=truth.arcs,
        arc_visible=truth.visible,
        subswarm=truth.subswarm,
        predicted=predicted,
        solve_ms=np.array([r.solution.solver_ms if r is not None else 0.0 for r in results]),
        slack_used=np.array([r is not None and r.solution.slack_used for r in results]),
        fallback=np.array([r is None or r.solution.fallback for r in results]),
        d_mean_m=swarm_d_mean,
    )
