"""The in-process simulator: every agent's guidance tick against the eq. 1 fleet model, with the
bus and the sockets left out, measured and optionally recorded.

The vehicles fly eq. 1 with the guidance inputs applied exactly (the paper's ideal flight
control), or, with `[sim] vehicle = "sitl"`, the built-in SITL's closed loop following each
agent's velocity setpoints after an actuation delay, as the vehicles of a live run do.

Each agent decides from what it has heard of the others. By default every agent hears every
other's latest state (one shared triangulation then serves all); a communication range, a
latency and a loss probability can be set per scenario, and each agent then builds its own.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from agent.guidance.mpc import SolveStatus, TrackingMpc
from agent.guidance.saa import Topology, d_mean, swarm_topology
from agent.guidance.setpoint import SetpointShaper
from agent.guidance.tick import Mission, TickResult, agent_tick
from gcs.metrics import RunMetrics
from gcs.scenario import Scenario, initial_states
from gcs.trace import MissionGeometry, SwarmFrame
from sitl.model import HEADING, SPEED, step_fleet_traced
from sitl.plant import SetpointFleet

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PEER_TIMEOUT_S = 1.0
"""A peer not heard from for this long is forgotten by the agent (sim knowledge model)."""
PHYSICS_SUBSTEP_S = 0.02
"""Fleet integration step (50 Hz); separation is checked at every sub-step."""
FINAL_WINDOW_S = 10.0
"""d_mean_final_m averages eq. 30 over this last stretch of the run."""


class FrameSink(Protocol):
    """Where a run's frames go (the rerun recorder, or a test's list)."""

    def log_mission(self, mission: MissionGeometry) -> None: ...

    def log_frame(self, frame: SwarmFrame) -> None: ...


@dataclass
class Knowledge:
    """What each agent has heard of the others: last state and when it was heard."""

    n: int
    comm_range_m: float
    delay_ticks: int
    loss_probability: float
    rng: np.random.Generator

    def __post_init__(self) -> None:
        self.heard = np.zeros((self.n, self.n, 4))
        self.heard_at = np.full((self.n, self.n), -math.inf)
        self.history: deque[FloatArray] = deque(maxlen=self.delay_ticks + 1)

    @property
    def perfect(self) -> bool:
        return (
            math.isinf(self.comm_range_m) and self.delay_ticks == 0 and self.loss_probability == 0.0
        )

    def deliver(self, time_s: float, states: FloatArray) -> None:
        """Messages broadcast delay_ticks ago arrive now, if in range and not lost."""
        self.history.append(states.copy())
        if len(self.history) <= self.delay_ticks:
            return
        sent = self.history[0]
        distance = np.linalg.norm(sent[:, None, :2] - sent[None, :, :2], axis=2)
        received = distance <= self.comm_range_m
        if self.loss_probability > 0.0:
            received &= self.rng.random((self.n, self.n)) >= self.loss_probability
        receiver, sender = np.nonzero(received)
        self.heard[receiver, sender] = sent[sender]
        self.heard_at[receiver, sender] = time_s

    def view(self, i: int, time_s: float, states: FloatArray) -> tuple[IntArray, FloatArray]:
        """Rows of the agents i knows (itself included, first) and their (x, y, V, psi)."""
        fresh = self.heard_at[i] >= time_s - PEER_TIMEOUT_S
        fresh[i] = False
        rows = np.concatenate(([i], np.flatnonzero(fresh))).astype(np.int64)
        known = self.heard[i, rows].copy()
        known[0] = states[i]  # an agent always knows its own measured state
        return rows, known


@dataclass(frozen=True)
class RunOutcome:
    summary: dict[str, Any]
    final_states: FloatArray


def mission_geometry(scenario: Scenario) -> MissionGeometry:
    return MissionGeometry(
        name=scenario.name,
        target=scenario.target_array,
        arrival_radius_m=scenario.arrival_radius_m,
        obstacles=scenario.obstacle_array,
        desired_distance_m=scenario.params.desired_distance_m,
        aircraft_radius_m=scenario.params.aircraft_radius_m,
        ids=np.arange(1, scenario.swarm.n + 1, dtype=np.int64),
    )


def percentiles_ms(samples: list[float]) -> dict[str, float]:
    if not samples:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    data = np.asarray(samples)
    return {
        "p50": float(np.percentile(data, 50)),
        "p99": float(np.percentile(data, 99)),
        "max": float(data.max()),
    }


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
    states = initial_states(scenario, seed)
    mission = Mission(scenario.target_array, scenario.obstacle_array)
    obstacles = mission.obstacles
    controllers = [TrackingMpc(params) for _ in range(n)]
    plant: SetpointFleet | None = None
    shapers: list[SetpointShaper] = []
    if scenario.sim.vehicle == "sitl":
        plant = SetpointFleet(
            states, limits, scenario.geo.altitude_m, scenario.sim.actuation_delay_s
        )
        shapers = [
            SetpointShaper(
                dt, params.speed_max_mps, params.velocity_lag_s, params.accel_tangential_max_mps2
            )
            for _ in range(n)
        ]
    knowledge = Knowledge(
        n,
        scenario.sim.comm_range_m,
        round(scenario.sim.latency_s / dt),
        scenario.sim.loss_probability,
        rng,
    )
    metrics = RunMetrics(aircraft_radius=params.aircraft_radius_m)
    if sink is not None:
        sink.log_mission(mission_geometry(scenario))

    solver_ms: list[float] = []
    tick_ms: list[float] = []
    slack_ticks = fallback_ticks = inaccurate_ticks = 0
    steps_per_tick = max(1, round(dt / PHYSICS_SUBSTEP_S))
    max_ticks = math.floor(scenario.duration_s / dt + 1e-9)
    arrived_at: float | None = None
    started = wall_clock()
    metrics.observe_positions(states[:, :2], obstacles)
    tick = 0
    for tick in range(max_ticks):
        now = tick * dt
        positions = states[:, :2]
        truth = swarm_topology(positions, obstacles)
        knowledge.deliver(now, states)
        shared = truth if knowledge.perfect else None
        results: list[TickResult] = []
        measured = plant.velocities() if plant is not None else None
        setpoints = np.zeros((n, 2))
        for i in range(n):
            began = wall_clock()
            base = shapers[i].base(measured[i]) if measured is not None else None
            result = _tick_one(i, now, states, knowledge, mission, controllers[i], shared, base)
            if base is not None:
                setpoints[i] = shapers[i](base, result.solution.accel)
            tick_ms.append(1e3 * (wall_clock() - began))
            results.append(result)
            solver_ms.append(result.solution.solver_ms)
            slack_ticks += result.solution.slack_used
            fallback_ticks += result.solution.fallback
            inaccurate_ticks += result.solution.status is SolveStatus.INACCURATE
        u_speed = np.array([r.u_speed for r in results])
        u_heading = np.array([r.u_heading for r in results])
        swarm_d_mean = d_mean(positions, truth)
        metrics.observe_tick(
            now,
            positions,
            states[:, HEADING],
            truth.arcs[truth.visible],
            truth.n_subswarms,
            swarm_d_mean,
        )
        if sink is not None:
            sink.log_frame(_frame(now, states, u_speed, u_heading, truth, results, swarm_d_mean))
        if np.linalg.norm(positions.mean(axis=0) - mission.target) <= scenario.arrival_radius_m:
            arrived_at = now
            break
        if plant is not None:
            plant.command(setpoints)
            trace = plant.advance(dt)
            states = plant.horizontal.copy()
        else:
            states, trace = step_fleet_traced(
                states, u_speed, u_heading, limits, dt, dt / steps_per_tick
            )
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
    )
    return RunOutcome(summary=summary, final_states=states)


def run_summary(
    scenario: Scenario,
    seed: int,
    metrics: RunMetrics,
    *,
    sim_time_s: float,
    wall_time_s: float,
    arrived_at_s: float | None,
    qp_slack_ticks: int,
    fallback_ticks: int,
    qp_inaccurate_ticks: int,
    solver_ms: list[float],
    tick_ms: list[float],
) -> dict[str, Any]:
    """One run's summary (the `runs` rows of summary.json), shared by the in-process simulator
    and the live ground station so both report the same keys computed the same way."""
    return {
        "scenario": scenario.name,
        "seed": seed,
        "n": scenario.swarm.n,
        "solver": scenario.params.solver,
        "sim_time_s": sim_time_s,
        "wall_time_s": wall_time_s,
        "arrived": arrived_at_s is not None,
        "time_to_target_s": arrived_at_s,
        "collisions_uav": len(metrics.collided_pairs),
        "collisions_obstacle": len(metrics.obstacle_hits),
        "min_separation_m": _finite_or_none(metrics.min_separation_m),
        "min_obstacle_clearance_m": _finite_or_none(metrics.min_obstacle_clearance_m),
        "d_mean_final_m": _finite_or_none(metrics.d_mean_over_last(FINAL_WINDOW_S)),
        "max_subswarms": metrics.max_subswarms,
        "qp_slack_ticks": qp_slack_ticks,
        "fallback_ticks": fallback_ticks,
        "qp_inaccurate_ticks": qp_inaccurate_ticks,
        "mpc_solve_ms": percentiles_ms(solver_ms),
        "agent_tick_ms": percentiles_ms(tick_ms),
        **metrics.averages(),
    }


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _tick_one(
    i: int,
    now: float,
    states: FloatArray,
    knowledge: Knowledge,
    mission: Mission,
    controller: TrackingMpc,
    shared: Topology | None,
    setpoint: FloatArray | None = None,
) -> TickResult:
    if shared is not None:
        return agent_tick(
            i, states[:, :2], states[:, SPEED], states[:, HEADING], mission, controller, shared,
            setpoint,
        )  # fmt: skip
    rows, known = knowledge.view(i, now, states)
    result = agent_tick(
        0, known[:, :2], known[:, SPEED], known[:, HEADING], mission, controller,
        setpoint_velocity=setpoint,
    )  # fmt: skip
    # Report neighbours as fleet rows, not as rows of this agent's private view.
    return TickResult(
        result.u_speed,
        result.u_heading,
        result.demand,
        result.solution,
        rows[result.visible_neighbours],
        result.threats,
    )


def _frame(
    now: float,
    states: FloatArray,
    u_speed: FloatArray,
    u_heading: FloatArray,
    truth: Topology,
    results: list[TickResult],
    swarm_d_mean: float,
) -> SwarmFrame:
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
        predicted=np.stack([r.solution.predicted_positions for r in results]),
        solve_ms=np.array([r.solution.solver_ms for r in results]),
        slack_used=np.array([r.solution.slack_used for r in results]),
        fallback=np.array([r.solution.fallback for r in results]),
        d_mean_m=swarm_d_mean,
    )
