"""The in-process simulator: every agent's own decision step against a simulated fleet, with
the sockets left out, measured and optionally recorded.

Each agent is what the agent process runs: its `Guidance` (the guidance tick, the setpoint
shaping, the failure fallback) deciding from its own `PeerTable`, which a simulated bus fills
with the others' states as the network lab's links would carry them (`LinkModel`, from the
scenario's `[sim]`: a communication range, loss, delay with jitter kept in order per link, and
a bandwidth cap per vehicle link dropping the excess; by default every state reaches everyone
at once). The agent's own peer table then ages each state from when it was measured (on the
simulator's one clock; with `peer_clock = "own"` on each vehicle's, as an agent does whose
peers' clocks are not its own), extrapolates it along its last velocity, grows it into the
threat it poses, flags it stale after `PEER_STALE_S` of silence and lost after `PEER_DROP_S`.
The fleet is a `sitl.plant.FleetPlant`: the
paper's ideal vehicle (eq. 1 with the inputs applied exactly), or with `[sim] vehicle = "sitl"`
the built-in SITL's closed loop following each agent's velocity setpoints after an actuation
delay, as the vehicles of a live run do.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage, encode_state
from agent.decision import Decision, Guidance
from agent.faults import Fault
from agent.guidance.qp import SolveStatus
from agent.guidance.saa import Topology, d_mean, swarm_topology
from agent.guidance.tick import Mission
from agent.mission import MissionSpec
from agent.peers import PEER_DROP_S, PEER_STALE_S, PeerTable
from agent.scenario import Scenario, SimOptions, initial_states
from agent.vehicle import ARDUCOPTER_PARAMS, HEADING, SPEED, response_from_params, tuned_for
from gcs.faults_sim import FaultRun, arrival_reach_m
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


BOOT_STREAM = 0xB007
"""Second seed word of the generator drawing the vehicles' boot times (peer_clock "own")."""
MAX_BOOT_S = 60.0
"""With peer_clock "own", each vehicle booted up to this long before the run."""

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


FRAMING_BYTES = 76
"""Bytes a state message takes on a vehicle's link besides its payload, as the lab's tbf counts
a frame (from its Ethernet header on): Ethernet 14, IPv4 20, TCP 32 (20 and the timestamps
option Linux sends), Zenoh about 10 (the stream's 2-byte length, the frame header with its
sequence number, the push with a declared publisher's key id, the put). TCP's acknowledgements
ride on the peer's own states, which cross the same connection at the same rate."""

_TICK_EPS = 1e-9
"""Arrival times within this share of a tick of a tick boundary arrive on it (float noise)."""


def state_wire_bytes() -> int:
    """Bytes one state message takes on a vehicle's link: the bus's own encoding of a
    representative state (measured now, whatever the wire schema is) plus FRAMING_BYTES."""
    sample = _state_message(
        250, 123_456, 1_234_567, Measured(-512.34, 987.65, -4.32, 2.1, 4.81, -2.68)
    )
    return len(encode_state(sample)) + FRAMING_BYTES


@dataclass(frozen=True)
class LinkModel:
    """Every path's impairment, resolved from the scenario's `[sim]` and `[[sim.links]]`:
    (receiver, sender) matrices, one bandwidth per vehicle link."""

    comm_range_m: float
    loss: FloatArray
    """(n, n) probability a message from the column's vehicle to the row's is lost."""
    latency_s: FloatArray
    """(n, n) its one-way delay."""
    jitter_s: FloatArray
    """(n, n) the spread of that delay, +- uniform."""
    bandwidth_bps: FloatArray
    """(n,) each vehicle link's cap, each way, bits per second (inf: none)."""

    @classmethod
    def uniform(
        cls, n: int, comm_range_m: float = math.inf, latency_s: float = 0.0,
        loss_probability: float = 0.0, jitter_s: float = 0.0, bandwidth_bps: float = math.inf,
    ) -> LinkModel:  # fmt: skip
        sim = SimOptions(
            comm_range_m=comm_range_m, latency_s=latency_s, loss_probability=loss_probability,
            jitter_s=jitter_s, bandwidth_bps=bandwidth_bps,
        )  # fmt: skip
        return cls.from_options(sim, n)

    @classmethod
    def from_options(cls, sim: SimOptions, n: int) -> LinkModel:
        """A path takes [sim]'s values unless one of its ends is listed in [[sim.links]]: then
        the listed ends' (loss compounding over both links, the larger latency and jitter)."""
        loss, latency, jitter = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        bandwidth = np.full(n, sim.bandwidth_bps)
        for link in sim.links:
            rows = np.asarray(link.ids, dtype=np.int64) - 1
            settings = (
                (loss, link.loss_probability), (latency, link.latency_s),
                (jitter, link.jitter_s), (bandwidth, link.bandwidth_bps),
            )  # fmt: skip
            for column, value in settings:
                if value is not None:
                    column[rows] = value

        def path(
            ends: FloatArray, default: float, combine: Callable[..., FloatArray]
        ) -> FloatArray:
            unset = np.isnan(ends)
            both = combine(ends[:, None], ends[None, :])
            return np.where(unset[:, None] & unset[None, :], default, both)

        def compound(a: FloatArray, b: FloatArray) -> FloatArray:
            return 1.0 - (1.0 - np.nan_to_num(a)) * (1.0 - np.nan_to_num(b))

        return cls(
            sim.comm_range_m,
            path(loss, sim.loss_probability, compound),
            path(latency, sim.latency_s, np.fmax),
            path(jitter, sim.jitter_s, np.fmax),
            bandwidth,
        )


class _Buckets:
    """One token bucket per vehicle link direction: each tick adds the cap's worth of bytes,
    holding at most a tick's worth and one message (so a cap below one message a tick still
    passes one now and then, and a fraction left over is not lost)."""

    def __init__(self, bandwidth_bps: FloatArray, dt: float, message_bytes: int) -> None:
        self.per_tick = bandwidth_bps / 8.0 * dt
        self.depth = self.per_tick + message_bytes
        self.tokens = self.depth.copy()
        self.message_bytes = message_bytes
        self.capped = bool(np.isfinite(bandwidth_bps).any())

    def refill(self) -> None:
        if self.capped:
            self.tokens = np.minimum(self.tokens + self.per_tick, self.depth)

    def admit(self, link: int, count: int, rng: np.random.Generator) -> NDArray[np.bool_]:
        """Which of `count` messages on `link` this tick fit its budget (a random choice of
        them, when not all do)."""
        keep = np.ones(count, dtype=np.bool_)
        if not self.capped or not math.isfinite(self.per_tick[link]):
            return keep
        fit = min(count, int(self.tokens[link] // self.message_bytes))
        if fit < count:
            keep[:] = False
            keep[rng.choice(count, size=fit, replace=False)] = True
        self.tokens[link] -= fit * self.message_bytes
        return keep


class SimBus:
    """The bus between the simulated agents, called once a tick with every agent's state.

    A state reaches another agent within `comm_range_m` (positions when sent) unless its
    sender's link is over its cap this tick, it is lost on the path, or its receiver's link
    is over its cap when it arrives. It arrives `latency + uniform(-jitter, +jitter)` after it
    was sent (at least 0), but never before the one sent before it on the same link (TCP
    keeps a stream in order), and is delivered at the first tick at or after that time.
    Deterministic for the generator given: the losses are drawn from it exactly as before
    jitter and caps existed (so older runs keep their results); the jitter and the caps'
    choices from streams spawned from it."""

    def __init__(
        self, links: LinkModel, dt: float, rng: np.random.Generator, message_bytes: int
    ) -> None:
        self.links, self.dt, self.rng = links, dt, rng
        n = links.loss.shape[0]
        self.n = n
        self._jitter_rng, self._cap_rng = rng.spawn(2)
        self._lossy = bool((links.loss > 0.0).any())
        self._jittery = bool((links.jitter_s > 0.0).any())
        self._up = _Buckets(links.bandwidth_bps, dt, message_bytes)
        self._down = _Buckets(links.bandwidth_bps, dt, message_bytes)
        self._last_arrival = np.full((n, n), -math.inf)
        self._pending: dict[int, list[tuple[int, int, int, StateMessage]]] = {}
        self._tick = 0
        self.extra_loss: FloatArray | None = None
        """(n, n) loss share a fault adds on each path this tick (None: none)."""
        self.extra_latency_s: FloatArray | None = None
        """(n, n) delay a fault adds on each path this tick (None: none)."""
        self.sent = self.lost = self.capped = 0
        """Messages put on the links, lost on a path, dropped by a cap (over the run)."""

    def deliver(
        self, broadcast: list[StateMessage], deaf: NDArray[np.bool_] | None = None
    ) -> list[tuple[int, StateMessage]]:
        """Send this tick's states; (receiver row, state) of what arrives now, by receiver,
        then sender, then age. `deaf`: vehicles whose agent is down this tick: they send
        nothing and what reaches them is lost."""
        tick, n, links = self._tick, self.n, self.links
        self._tick += 1
        now = tick * self.dt
        xy = np.array([(m.x, m.y) for m in broadcast])
        heard = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=2) <= links.comm_range_m
        np.fill_diagonal(heard, False)
        if deaf is not None:
            heard[:, deaf] = False
        kept = np.ones((n, n), dtype=np.bool_)
        loss = links.loss
        if self.extra_loss is not None:
            loss = 1.0 - (1.0 - loss) * (1.0 - self.extra_loss)
        if self._lossy or self.extra_loss is not None:
            kept = self.rng.random((n, n)) >= loss
        self._up.refill()
        self._down.refill()
        if self._up.capped:
            for sender in range(n):
                receivers = np.flatnonzero(heard[:, sender])
                fits = self._up.admit(sender, receivers.size, self._cap_rng)
                self.capped += int((~fits).sum())
                heard[receivers[~fits], sender] = False
        self.sent += int(heard.sum())
        self.lost += int((heard & ~kept).sum())
        heard &= kept
        delay = links.latency_s
        if self.extra_latency_s is not None:
            delay = delay + self.extra_latency_s
        if self._jittery:
            spread = self._jitter_rng.uniform(-1.0, 1.0, (n, n))
            delay = np.maximum(delay + links.jitter_s * spread, 0.0)
        arrival = np.maximum(now + delay, self._last_arrival)
        self._last_arrival = np.where(heard, arrival, self._last_arrival)
        for receiver, sender in zip(*np.nonzero(heard), strict=True):
            wait = math.ceil((arrival[receiver, sender] - now) / self.dt - _TICK_EPS)
            self._pending.setdefault(tick + max(wait, 0), []).append(
                (int(receiver), int(sender), tick, broadcast[sender])
            )
        arriving = sorted(self._pending.pop(tick, []), key=lambda a: a[:3])
        if deaf is not None and deaf.any():
            arriving = [a for a in arriving if not deaf[a[0]]]
        if self._down.capped and arriving:
            admitted = []
            for receiver, group in itertools.groupby(arriving, key=lambda a: a[0]):
                mine = list(group)
                fits = self._down.admit(receiver, len(mine), self._cap_rng)
                self.capped += int((~fits).sum())
                admitted += [a for a, fit in zip(mine, fits, strict=True) if fit]
            arriving = admitted
        return [(receiver, state) for receiver, _, _, state in arriving]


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
    faults: Sequence[Fault] = (),
) -> RunOutcome:
    """Fly one run of a scenario; stops on arrival (centroid of the vehicles flying the mission
    within the arrival radius of the target) or at duration_s. Deterministic for a given
    scenario and seed. `faults` are injected besides the scenario's own (`gcs.faults_sim`)."""
    params, limits = scenario.params, scenario.vehicle
    n, dt = scenario.swarm.n, params.sample_period_s
    rng = np.random.default_rng(seed)
    spec = MissionSpec.from_scenario(scenario)
    # Contacts count against the obstacles there at the time (one reported in flight appears
    # when it is reported).
    obstacles = scenario.obstacles_at(0.0)
    reported = deque(scenario.obstacle_changes_s)
    # Every vehicle's clock booted at its own time before the run, for the agents to find out.
    boot_s = (
        np.random.default_rng((seed, BOOT_STREAM)).uniform(0.0, MAX_BOOT_S, n)
        if scenario.sim.peer_clock == "own"
        else None
    )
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

    def peer_table(i: int) -> PeerTable:
        """Agent i's peer table, every peer's vehicle message heard (each agent publishes its
        model at preflight and repeats it in flight)."""
        table = PeerTable(i + 1, PEER_STALE_S, PEER_DROP_S, clock=scenario.sim.peer_clock)
        for k in range(1, n + 1):
            table.set_braking(k, spec.params.accel_tangential_max_mps2)
        return table

    peers = [peer_table(i) for i in range(n)]
    schedule = sorted((*scenario.faults, *faults), key=lambda f: f.at_s)
    faulted = FaultRun(schedule, n)
    known = spec.mission
    bus = SimBus(LinkModel.from_options(scenario.sim, n), dt, rng, state_wire_bytes())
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
        changes, restarts = faulted.begin(now)
        for fault, starting in changes:
            if event_sink is not None:
                text = f"fault {'injected' if starting else 'over'}: {fault.describe()}"
                event_sink.log_event(now, text, level="WARN" if starting else "INFO")
        for i in restarts:  # a new process: the mission as known now, no peers yet
            agents[i] = Guidance(i + 1, dataclasses.replace(spec, mission=known))
            peers[i] = peer_table(i)
        # The obstacles the swarm hears of while the GCS is lost are reported once it is back.
        while reported and reported[0] <= now + 1e-9 and not faulted.now.gcs_lost:
            reported.popleft()
            obstacles = scenario.obstacles_at(now + 1e-9)
            known = Mission(spec.mission.target, obstacles)
            for agent in agents:
                agent.set_mission(known)  # as the GCS republishes the mission in a live run
            if event_sink is not None:
                event_sink.log_event(
                    now, f"obstacle map updated: {known.obstacles.shape[0]} obstacles"
                )
        believed = faulted.believe(measured, now) if faulted.active else measured
        broadcast = _broadcast(tick, now, believed, boot_s)
        if faulted.active:
            broadcast = faulted.messages(broadcast, now)
            bus.extra_loss, bus.extra_latency_s = faulted.now.loss, faulted.now.latency_s
        deaf = faulted.now.agent_down if faulted.active else None
        for receiver, state in bus.deliver(broadcast, deaf):
            peers[receiver].update(state, now)
        decisions: list[Decision] = []
        for i in range(n):
            began = wall_clock()
            decision = faulted.uncommanded(i, now)
            if decision is None:
                decision = agents[i].step(believed[i], peers[i].view(now))
                faulted.commanded(i, now, decision)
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
        if faulted.active:
            faulted.observe(now, positions, states[:, SPEED])
        flying = faulted.flying()
        centroid = positions[flying].mean(axis=0) if flying.any() else None
        if centroid is not None and (
            np.linalg.norm(centroid - spec.mission.target) <= spec.arrival_radius_m
        ):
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
        if faulted.active and faulted.coasting.any():
            plant.coast(faulted.coasting)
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
    if faulted.active:
        reach = arrival_reach_m(spec.arrival_radius_m, params.desired_distance_m, n)
        summary["faults"] = faulted.summary(
            states[:, :2], states[:, SPEED], spec.mission.target, reach
        )
        summary["peer_positions_not_believed"] = sum(t.implausible_total for t in peers)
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


def _broadcast(
    tick: int, now: float, measured: list[Measured], boot_s: FloatArray | None = None
) -> list[StateMessage]:
    """Every agent's state message of this tick (the simulated vehicles have no geodetic
    position: only the mission-frame fields are read by the peers), stamped with the
    simulator's clock, or each vehicle's own one booted `boot_s` before the run."""
    boot = np.zeros(len(measured)) if boot_s is None else boot_s
    return [
        _state_message(i + 1, tick + 1, round(1e3 * (now + boot[i])), m)
        for i, m in enumerate(measured)
    ]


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
