"""A live run's state (`LiveRun`), which its phases share: what it heard, its clocks (the
vehicles' for the run's time, an injected wall clock for the rest), and how it records, warns
and prints as it pumps the links."""

from __future__ import annotations

import math
import subprocess
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal, Protocol, TextIO

import numpy as np
from numpy.typing import NDArray

from agent.bus import Bus, wire
from agent.bus.session import VehicleSubscription
from agent.guidance.geometry import heading_vector
from agent.guidance.saa import d_mean, swarm_topology
from agent.peers import MESH_STATUSES
from agent.scenario import Scenario
from gcs.live.faults import LiveFaults
from gcs.live.monitor import (
    DIAG_FRESH_S,
    Alert,
    Alerts,
    DiagFeed,
    DiagLog,
    diag_values,
    lost_link,
)
from gcs.live.table import status_table
from gcs.live.watch import MavlinkWatch
from gcs.metrics import RunMetrics
from gcs.record import SAFETY_OVERRIDE_EVENT, RunRecorder
from gcs.sim import PHYSICS_SUBSTEP_S, FloatArray
from gcs.trace import SwarmFrame

Outcome = Literal[
    "arrived", "aborted", "collision", "lost_vehicle", "timeout", "failed", "blocked"
]
"""How a run ended; "failed": the swarm could not be started (fleet or bus); "blocked": a
vehicle found no way left to the target and held."""

STATUS_EVERY_S = 1.0
AGENT_SILENT_S = 2.0
"""Wall seconds without an agent's state after which its vehicle no longer counts as flying the
mission (agents say their state every tick, 0.2 s of vehicle time)."""
CONTACT_CHECK_MS = round(1000.0 * PHYSICS_SUBSTEP_S)
"""Vehicle milliseconds between contact checks at most: the in-process simulator's step."""
COMMAND_FILL_FRAMES = 256
"""Frames whose commands a diag heard late may still complete (51 s of 5 Hz frames, beyond any
agent's interval between diags)."""


@dataclass
class _FlightRow:
    """A frame's row of the flight metrics (`RunMetrics.flight`), whose commands come from the
    agents' diags: for each agent its newest tick at or before the frame, whenever it is heard
    (an agent sends its diags a second apart, so most come after the frame)."""

    index: int
    """Its place in `RunMetrics.flight`."""
    vehicle_ms: int
    """The vehicles' time at the frame."""
    rows: dict[int, int]
    """Agent id -> its row in the frame."""
    used_ms: dict[int, int]
    """Agent id -> time of the tick whose command the row holds (none yet: absent)."""


@dataclass
class StopRequest:
    """Set by the SIGINT/SIGTERM handler; the loop acts on it at its next poll."""

    reason: str | None = None


class StopError(Exception):
    """Raised by the loop, at a poll, when a stop was requested."""


class AgentProcesses(Protocol):
    """What a run needs of whoever started its agents: `gcs.launch.SwarmLauncher`, or a
    benchmark's stand-in for agents that are no processes."""

    @property
    def swarm(self) -> str: ...

    @property
    def agents(self) -> Mapping[int, subprocess.Popen[bytes]]: ...

    def start_agents(self, target_systems: dict[int, int] | None = None) -> None: ...

    def exited(self) -> list[int]:
        """Agents that exited on their own."""
        ...


@dataclass
class LiveRun:
    """The loop's state, so the phases and the ending share it."""

    scenario: Scenario
    launcher: AgentProcesses
    bus: Bus
    watch: MavlinkWatch
    diags: DiagLog
    recorder: RunRecorder
    status_out: TextIO | None
    metrics: RunMetrics
    status: dict[int, str] = field(default_factory=dict)
    t0_ms: int | None = None
    time_s: float = 0.0
    ticks: int = 0
    skipped_ticks: int = 0
    """Ticks of the vehicles' clock that got no frame (a poll spanned several)."""
    arrived_at: float | None = None
    started_wall: float = 0.0
    reason: str = ""
    stop: StopRequest = field(default_factory=StopRequest)
    diag_feed: DiagFeed | None = None
    """Where `diags` is filled from at each pump (None: filled by whoever made the run)."""
    vehicle_feed: VehicleSubscription | None = None
    """The agents' vehicle models (what each read of its vehicle), recorded as they change."""
    vehicle_models: dict[int, wire.VehicleMessage] = field(default_factory=dict)
    faults: LiveFaults | None = None
    """The run's fault schedule, acted on as the flight goes (None: none)."""
    mission: bytes = b""
    """The mission flown, as last published (its obstacles as known now)."""
    on_bus: bool = True
    """Whether the GCS is on the bus (False while a lose_gcs fault keeps it off)."""
    ending: bool = False
    """Set once the run's outcome is decided: polls no longer act on a stop request."""
    agent_heard: dict[int, float] = field(default_factory=dict)
    """Wall time each agent's state was last heard."""
    alerts: Alerts = field(default_factory=Alerts)
    last_frame: SwarmFrame | None = None
    clock: Callable[[], float] = time.monotonic
    """The wall clock: every wall time of the run (timeouts, silences, repeats) is read here."""
    _observed_ms: int | None = None
    """Vehicle time of the last contact check (`observe`)."""
    _unobserved: bool = False
    """Whether a position changed since."""
    _pending: list[tuple[int, str, int | None, str]] = field(default_factory=list)
    """Events before t = 0: (vehicle time ms, text, agent id, level), recorded at the go."""
    _last_print: float = -math.inf
    _overriding: dict[int, bool] = field(default_factory=dict)
    """Whether each agent's latest diag said its safety layer overrode the MPC."""
    _flight_rows: deque[_FlightRow] = field(
        default_factory=lambda: deque(maxlen=COMMAND_FILL_FRAMES)
    )
    """The latest frames' flight rows, whose commands later diags complete."""

    @property
    def ids(self) -> list[int]:
        return sorted(self.watch.vehicles)

    def pump(self, timeout_s: float = 0.05) -> bool:
        if self.stop.reason is not None and not self.ending:
            raise StopError(self.stop.reason)
        now = self.clock()
        self.watch.hello(now)
        moved = self.watch.poll(timeout_s, self.clock)
        for state, heard in self.bus.take_states():
            self.agent_heard[state.id] = heard
            moved |= self.watch.apply_state(state, heard)
            if self.status.get(state.id) != state.status:
                self.event(f"agent status {state.status}", state.id)
            self.status[state.id] = state.status
        for k, text in self.watch.take_events():
            self.event(text, k)
        if self.diag_feed is not None:
            self.diag_feed.drain()
        if self.vehicle_feed is not None:
            for model in self.vehicle_feed.drain():
                if self.vehicle_models.get(model.id) != model:
                    self.vehicle_models[model.id] = model
                    self.event(vehicle_model_text(model), model.id)
        self._record_diags()
        silence = self.alerts.check_silence(
            self.clock(), self.watch.vehicles, self.agent_heard, self.diags
        )
        self._alert(silence)
        self._print_status(now)
        return moved

    def observe(self, positions: FloatArray, moved: bool, *, tick: bool = False) -> None:
        """Contact checks (the metrics' separation and clearance, the low-separation warnings)
        of the positions now, if any changed since the last check: at most every
        CONTACT_CHECK_MS of vehicle time, as the in-process simulator checks at each physics
        sub-step (50 vehicles' positions come much more often), and at a tick always, so what a
        frame records the metrics have seen (t = 0 included)."""
        self._unobserved |= moved
        now_ms = self.vehicle_time_ms()
        if self._observed_ms is not None:
            if not self._unobserved:
                return
            if not tick and now_ms - self._observed_ms < CONTACT_CHECK_MS:
                return
        self._observed_ms, self._unobserved = now_ms, False
        self.metrics.observe_positions(positions, self.scenario.obstacle_array)
        radius = self.metrics.aircraft_radius
        self._alert(self.alerts.check_separation(self.ids, positions, radius))

    def clock_s(self) -> float:
        """Run time now (vehicle seconds since the go); 0 before it."""
        return 0.0 if self.t0_ms is None else (self.vehicle_time_ms() - self.t0_ms) / 1000.0

    def stamp(self) -> str:
        return "preflight" if self.t0_ms is None else f"t={self.clock_s():.1f}s"

    def event(self, text: str, agent_id: int | None = None, level: str = "INFO") -> None:
        if self.t0_ms is None:  # t = 0 is not known yet: placed on sim_time at the go
            self._pending.append((self.vehicle_time_ms(), text, agent_id, level))
            return
        self.recorder.log_event(self.clock_s(), text, level=level, agent_id=agent_id)

    def start_clock(self) -> None:
        """t = 0 now: the events so far go on sim_time at their (negative) times."""
        self.t0_ms = self.vehicle_time_ms()
        self.started_wall = self.clock()
        pending, self._pending = self._pending, []
        for stamp_ms, text, agent_id, level in pending:
            self.recorder.log_event(
                (stamp_ms - self.t0_ms) / 1000.0, text, level=level, agent_id=agent_id
            )

    def say(self, line: str) -> None:
        if self.status_out is not None:
            print(line, file=self.status_out, flush=True)

    def lost(self) -> str | None:
        """Why a vehicle counts as lost (link silent or agent exited), or None."""
        if (why := lost_link(self.watch.vehicles, self.clock())) is not None:
            return why
        for k in self.launcher.exited():
            return f"agent {k} exited with code {self.launcher.agents[k].returncode}"
        return None

    def describe_agents(self) -> str:
        return ", ".join(f"{k} {self.status.get(k, 'not heard')}" for k in self.ids)

    def positions(self) -> FloatArray | None:
        """Where every vehicle is, as watched (less the offset of a GPS glitch the run itself
        injected: the truth is known there)."""
        xyz = [self.watch.vehicles[k].xyz for k in self.ids]
        if any(p is None for p in xyz):
            return None
        positions = np.array([p[:2] for p in xyz if p is not None])
        if self.faults is not None and self.faults.truth_offsets:
            for row, k in enumerate(self.ids):
                positions[row] = self.faults.truth(k, positions[row])
        return positions

    def flying(self) -> NDArray[np.bool_]:
        """Which vehicles fly the mission with the swarm (rows of `ids`): their agent heard
        within AGENT_SILENT_S and in a mission status. The swarm's arrival counts only them: a
        vehicle whose agent died, or whose autopilot rebooted, is held where it stopped."""
        now = self.clock()
        return np.array([
            self.status.get(k) in MESH_STATUSES
            and now - self.agent_heard.get(k, -math.inf) <= AGENT_SILENT_S
            for k in self.ids
        ], dtype=np.bool_)  # fmt: skip

    def vehicle_time_ms(self) -> int:
        return max(v.time_boot_ms for v in self.watch.vehicles.values())

    def frame(self, positions: FloatArray) -> SwarmFrame:
        n, n_p = len(self.ids), self.scenario.params.horizon_steps
        obstacles = self.scenario.obstacle_array
        topology = swarm_topology(positions, obstacles)
        predicted = np.full((n, n_p, 2), np.nan)
        solve_ms = np.full(n, np.nan)
        slack = np.zeros(n, dtype=bool)
        fallback = np.zeros(n, dtype=bool)
        command = np.full((n, 2), np.nan)
        avoiding = np.zeros(n, dtype=bool)
        current = self.diags.current(self.clock())
        used_ms: dict[int, int] = {}
        for row, k in enumerate(self.ids):
            if k not in current:
                continue  # no current diag: NaN rather than a stale solution
            diag = current[k]
            path = np.array(diag.predicted, dtype=np.float64).reshape(-1, 2)[:n_p]
            predicted[row, : path.shape[0]] = path
            solve_ms[row] = diag.solver_ms
            slack[row], fallback[row] = diag.slack_used, diag.fallback
            used_ms[k] = diag.time_boot_ms
            if diag.status == "guiding":  # otherwise no command was flown this tick
                command[row] = diag.command
                avoiding[row] = diag.active_constraints > 0
        vehicles = [self.watch.vehicles[k] for k in self.ids]
        headings = np.array([v.heading for v in vehicles])
        speeds = np.array([v.speed for v in vehicles])
        swarm_d_mean = d_mean(positions, topology)
        self.metrics.observe_tick(
            self.time_s,
            positions,
            headings,
            topology.arcs[topology.visible],
            topology.n_subswarms,
            swarm_d_mean,
        )
        # The velocity flown: speed and course as the vehicle reports them (GLOBAL_POSITION_INT)
        velocities = speeds[:, None] * heading_vector(headings)
        self.metrics.observe_flight(
            self.time_s, positions, velocities, command[:, 0], command[:, 1], avoiding
        )
        self._flight_rows.append(
            _FlightRow(
                len(self.metrics.flight) - 1, self.vehicle_time_ms(),
                {k: row for row, k in enumerate(self.ids)}, used_ms,
            )
        )  # fmt: skip
        self.last_frame = SwarmFrame(
            time_s=self.time_s,
            positions=positions,
            speeds=speeds,
            headings=headings,
            u_speed=command[:, 0],  # each agent's latest (u_V, u_psi), from its diag
            u_heading=command[:, 1],
            arcs=topology.arcs,
            arc_visible=topology.visible,
            subswarm=topology.subswarm,
            predicted=predicted,
            solve_ms=solve_ms,
            slack_used=slack,
            fallback=fallback,
            d_mean_m=swarm_d_mean,
        )
        return self.last_frame

    def _record_diags(self) -> None:
        fresh = self.diags.take_fresh()
        if self.t0_ms is None:
            return  # only the flight's diagnostics are series on sim_time
        for diag in fresh:
            t = (diag.time_boot_ms - self.t0_ms) / 1000.0
            if t >= 0.0:
                self.recorder.log_diag(t, diag.id, diag_values(diag))
            if diag.overridden and not self._overriding.get(diag.id, False):
                # at its own tick, as the simulator records it: the diag may come a second late
                self.recorder.log_event(
                    max(t, 0.0), SAFETY_OVERRIDE_EVENT, level="WARN", agent_id=diag.id
                )
            self._overriding[diag.id] = diag.overridden
            self._fill_commands(diag)

    def _fill_commands(self, diag: wire.DiagMessage) -> None:
        """Put a tick heard after the frames it belongs to into their flight rows: a frame's
        command from an agent is that of its newest tick at or before the frame (within
        DIAG_FRESH_S of vehicle time), as if every diag had come at once."""
        fresh_ms = 1000.0 * DIAG_FRESH_S
        for row in reversed(self._flight_rows):
            if diag.time_boot_ms > row.vehicle_ms:
                break  # this frame and every earlier one came before the tick
            if row.vehicle_ms - diag.time_boot_ms > fresh_ms:
                continue  # too old a tick for this frame
            used = row.used_ms.get(diag.id)
            if diag.id not in row.rows or (used is not None and diag.time_boot_ms <= used):
                continue
            row.used_ms[diag.id] = diag.time_boot_ms
            _, _, _, u_speed, u_heading, avoiding = self.metrics.flight[row.index]
            i = row.rows[diag.id]
            guiding = diag.status == "guiding"  # otherwise no command was flown that tick
            u_speed[i], u_heading[i] = diag.command if guiding else (math.nan, math.nan)
            avoiding[i] = guiding and diag.active_constraints > 0

    def _alert(self, changes: list[Alert]) -> None:
        """Record and say each alert that started or cleared."""
        for agent_id, started, text in changes:
            self.event(text, agent_id, level="WARN" if started else "INFO")
            self.say(f"{'WARN' if started else 'ok  '} {self.stamp()} vehicle {agent_id}: {text}")

    def _print_status(self, now: float) -> None:
        if self.status_out is None or now - self._last_print < STATUS_EVERY_S:
            return
        self._last_print = now
        self.say(self.status_table(now))

    def status_table(self, now: float) -> str:
        """A plain-text status block: one summary line, one row per vehicle."""
        clock_s = None if self.t0_ms is None else self.clock_s()
        return status_table(
            self.watch.vehicles, self.status, self.diags, self.metrics, now,
            clock_s=clock_s, frame=self.last_frame,
        )  # fmt: skip


def vehicle_model_text(m: wire.VehicleMessage) -> str:
    """One line of what an agent read of its vehicle and the model its MPC flies by."""
    read = ", ".join(f"{k}={v:g}" for k, v in m.read.items())
    return (
        f"vehicle model from {m.source}{f' ({read})' if read else ''}: accel "
        f"{m.accel_max_mps2:.2f} m/s^2, jerk {m.jerk_max_mps3:.1f} m/s^3, lean "
        f"{m.lean_max_deg:.0f} deg, speed {m.speed_max_mps:.1f} m/s, MPC lag {m.lag_s:.2f} s"
    )
