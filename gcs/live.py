"""The live ground station: fly a scenario with real `swarm-agent` processes against `sitl-fleet`,
watch every vehicle over MAVLink and every agent over the bus, record and summarise the run.

The mission goes out on the bus (the agents start without --mission), repeated until every agent
has left `waiting_mission`, because a Zenoh put is not retained for late joiners. The run's clock
is the vehicles' own (GLOBAL_POSITION_INT time_boot_ms), t = 0 when every agent is guiding, so
the recording and the summary line up with the in-process simulator's.
"""

from __future__ import annotations

import contextlib
import math
import select
import signal
import socket
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from agent import frames, wire
from agent.bus import Bus, BusSettings
from agent.guidance.saa import d_mean, swarm_topology
from agent.loop import MissionSpec
from agent.mavlink_link import FlightMode, autopilot_of, custom_mode
from gcs.launch import GCS_SLOT, SwarmLauncher
from gcs.metrics import RunMetrics
from gcs.recorder import RunRecorder
from gcs.scenario import Scenario
from gcs.sim import FloatArray, mission_geometry, run_summary
from gcs.trace import SwarmFrame
from sitl.mav import MavCodec, Message, dialect

Outcome = Literal["arrived", "aborted", "collision", "lost_vehicle", "timeout"]

GCS_BUS_ID = 250
"""Bus id of the ground station's session (agents use 1..N; the wire schema stops at 250)."""
LINK_LOST_S = 3.0
"""Wall seconds without any message from a vehicle before it counts as lost."""
DIAG_FRESH_S = 1.0
"""Wall seconds a diag stays the agent's current one in the frames."""
MISSION_REPEAT_S = 1.0
HELLO_EVERY_S = 2.0
"""GCS heartbeats keep the vehicles streaming to us."""
ABORT_CONFIRM_S = 5.0


@dataclass
class Vehicle:
    """What the GCS last heard from one vehicle over MAVLink."""

    xyz: tuple[float, float, float] | None = None
    speed: float = 0.0
    heading: float = 0.0
    time_boot_ms: int = 0
    mode: str = "?"
    armed: bool = False
    heard_at: float = -math.inf


@dataclass
class DiagLog:
    """Agents' diagnostics from the bus (filled from Zenoh's thread)."""

    latest: dict[int, tuple[wire.DiagMessage, float]] = field(default_factory=dict)
    solver_ms: list[float] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    slack_ticks: int = 0
    fallback_ticks: int = 0
    inaccurate_ticks: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, diag: wire.DiagMessage, now: float) -> None:
        with self.lock:
            self.latest[diag.id] = (diag, now)
            if diag.status != "guiding":
                return
            self.solver_ms.append(diag.solver_ms)
            self.tick_ms.append(diag.tick_ms)
            self.slack_ticks += diag.slack_used
            self.fallback_ticks += diag.fallback
            self.inaccurate_ticks += diag.solver_status == "inaccurate"


class MavlinkWatch:
    """One UDP socket per vehicle (system 255, component 190), read together with one select."""

    def __init__(self, addresses: dict[int, tuple[str, int]], origin: frames.GeoPoint) -> None:
        self.origin = origin
        self.vehicles = {k: Vehicle() for k in addresses}
        self.events: list[tuple[int, str]] = []
        """(id, text) of mode and arming changes since the last `take_events`."""
        self._links: dict[socket.socket, tuple[int, tuple[str, int], MavCodec]] = {}
        for k, address in addresses.items():
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            self._links[sock] = (k, address, MavCodec(255, 190, None, time.time))
        self._last_hello = -math.inf

    def close(self) -> None:
        for sock in self._links:
            sock.close()

    def hello(self, now: float) -> None:
        if now - self._last_hello < HELLO_EVERY_S:
            return
        self._last_hello = now
        for sock, (_, address, codec) in self._links.items():
            heartbeat = dialect.MAVLink_heartbeat_message(
                dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
            )
            sock.sendto(codec.encode(heartbeat), address)

    def poll(self, timeout_s: float, now: Callable[[], float]) -> bool:
        """Read what arrives within timeout_s; True if any position changed."""
        moved = False
        ready, _, _ = select.select(list(self._links), [], [], timeout_s)
        while ready:
            for sock in ready:
                k, _, codec = self._links[sock]
                for msg in codec.decode(sock.recv(4096)).messages:
                    moved |= self._apply(self.vehicles[k], k, msg, now())
            ready, _, _ = select.select(list(self._links), [], [], 0.0)
        return moved

    def _apply(self, v: Vehicle, k: int, msg: Message, now: float) -> bool:
        v.heard_at = now
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            autopilot = autopilot_of(msg)
            names = {custom_mode(autopilot, m): m.value for m in FlightMode} if autopilot else {}
            mode = names.get(int(msg.custom_mode), str(msg.custom_mode)).upper()
            armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            if mode != v.mode:
                self.events.append((k, f"mode {v.mode} -> {mode}"))
            if armed != v.armed:
                self.events.append((k, "armed" if armed else "disarmed"))
            v.mode, v.armed = mode, armed
        elif kind == "GLOBAL_POSITION_INT":
            point = frames.GeoPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            v.xyz = frames.geodetic_to_enu(point, self.origin)
            v_north, v_east = msg.vx * 0.01, msg.vy * 0.01
            v.speed = math.hypot(v_east, v_north)
            if v.speed > 0.5 or msg.hdg == 65535:
                v.heading = math.atan2(v_north, v_east)
            else:  # hovering: the velocity's direction is noise, the yaw is not
                v.heading = frames.yaw_to_psi(math.radians(msg.hdg * 0.01))
            v.time_boot_ms = int(msg.time_boot_ms)
            return True
        return False

    def take_events(self) -> list[tuple[int, str]]:
        out, self.events = self.events, []
        return out


@dataclass
class _Run:
    """The loop's state, so the phases and the ending share it."""

    scenario: Scenario
    launcher: SwarmLauncher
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
    arrived_at: float | None = None
    started_wall: float = 0.0
    reason: str = ""
    _last_print: float = -math.inf

    @property
    def ids(self) -> list[int]:
        return sorted(self.watch.vehicles)

    def pump(self, timeout_s: float = 0.05) -> bool:
        now = time.monotonic()
        self.watch.hello(now)
        moved = self.watch.poll(timeout_s, time.monotonic)
        for state, _ in self.bus.take_states():
            if self.status.get(state.id) != state.status:
                self.event(f"agent status {state.status}", state.id)
            self.status[state.id] = state.status
        for k, text in self.watch.take_events():
            self.event(text, k)
        self._print_status(now)
        return moved

    def event(self, text: str, agent_id: int | None = None, level: str = "INFO") -> None:
        if self.t0_ms is not None:  # before the run's t = 0 an event has no place on sim_time
            self.recorder.log_event(self.time_s, text, level=level, agent_id=agent_id)

    def lost(self) -> str | None:
        """Why a vehicle counts as lost (link silent or agent exited), or None."""
        now = time.monotonic()
        for k, v in self.watch.vehicles.items():
            if v.heard_at > -math.inf and now - v.heard_at > LINK_LOST_S:
                return f"vehicle {k}: no MAVLink for {now - v.heard_at:.1f} s"
        for k in self.launcher.exited():
            return f"agent {k} exited with code {self.launcher.agents[k].returncode}"
        return None

    def positions(self) -> FloatArray | None:
        xyz = [self.watch.vehicles[k].xyz for k in self.ids]
        if any(p is None for p in xyz):
            return None
        return np.array([p[:2] for p in xyz if p is not None])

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
        now = time.monotonic()
        with self.diags.lock:
            latest = dict(self.diags.latest)
        for row, k in enumerate(self.ids):
            if k not in latest or now - latest[k][1] > DIAG_FRESH_S:
                continue  # no current diag: NaN rather than a stale solution
            diag = latest[k][0]
            path = np.array(diag.predicted, dtype=np.float64).reshape(-1, 2)[:n_p]
            predicted[row, : path.shape[0]] = path
            solve_ms[row] = diag.solver_ms
            slack[row], fallback[row] = diag.slack_used, diag.fallback
        vehicles = [self.watch.vehicles[k] for k in self.ids]
        headings = np.array([v.heading for v in vehicles])
        swarm_d_mean = d_mean(positions, topology)
        self.metrics.observe_tick(
            self.time_s,
            positions,
            headings,
            topology.arcs[topology.visible],
            topology.n_subswarms,
            swarm_d_mean,
        )
        return SwarmFrame(
            time_s=self.time_s,
            positions=positions,
            speeds=np.array([v.speed for v in vehicles]),
            headings=headings,
            u_speed=np.full(n, np.nan),  # agents do not publish their command
            u_heading=np.full(n, np.nan),
            arcs=topology.arcs,
            arc_visible=topology.visible,
            subswarm=topology.subswarm,
            predicted=predicted,
            solve_ms=solve_ms,
            slack_used=slack,
            fallback=fallback,
            d_mean_m=swarm_d_mean,
        )

    def _print_status(self, now: float) -> None:
        if self.status_out is None or now - self._last_print < 1.0:
            return
        self._last_print = now
        parts = []
        for k in self.ids:
            v = self.watch.vehicles[k]
            age = max(now - v.heard_at, 0.0)  # heard_at may be later than this loop's now
            where = "(-)" if v.xyz is None else "({:.0f},{:.0f},{:.0f})".format(*v.xyz)
            parts.append(
                f"{k}:{v.mode} {'armed' if v.armed else 'disarmed'} {self.status.get(k, '-')} "
                f"link {age:.1f}s {where} {v.speed:.1f}m/s"
            )
        print(f"t={self.time_s:6.1f}s  " + " | ".join(parts), file=self.status_out, flush=True)


def run_live(
    scenario: Scenario,
    seed: int,
    out_dir: Path,
    speedup: float,
    *,
    status_out: TextIO | None = sys.stdout,
    preflight_timeout_s: float = 120.0,
) -> dict[str, Any]:
    """Fly one live run; returns its summary (the `swarm-gcs sim` row plus `outcome`,
    `reason` and `recording`). Ends every child process before returning, on any exit."""
    out_dir.mkdir(parents=True, exist_ok=True)
    swarm = f"live-{uuid.uuid4().hex[:8]}"  # a fresh key space: no stray swarm can join in
    mission = wire.encode_mission(MissionSpec.from_scenario(scenario).to_wire())
    with contextlib.ExitStack() as shield, contextlib.ExitStack() as stack:
        launcher = stack.enter_context(
            SwarmLauncher(
                out_dir, swarm, scenario, speedup, seed, agent_args=("--abort-action", "hold")
            )
        )
        launcher.start_fleet()
        bus = stack.enter_context(
            Bus(
                BusSettings(listen=(launcher.endpoint(GCS_SLOT),)),
                swarm,
                GCS_BUS_ID,
                time.monotonic,
                3.0,
            )
        )
        diags = DiagLog()

        def on_diag(sample: Any) -> None:
            # Monitoring only: a malformed diag is dropped (the agents' filters count theirs).
            with contextlib.suppress(wire.WireError):
                diags.add(wire.decode_diag(sample.payload.to_bytes()), time.monotonic())

        sub = bus.session.declare_subscriber(f"meshswarm/{swarm}/uav/*/diag", on_diag)
        stack.callback(sub.undeclare)
        watch = MavlinkWatch(launcher.addresses, launcher.origin)
        stack.callback(watch.close)
        recorder = stack.enter_context(
            RunRecorder(
                out_dir / "run.rrd", name=f"{scenario.name}_seed{seed}_live", batch_frames=5
            )
        )
        recorder.log_mission(mission_geometry(scenario))
        run = _Run(
            scenario, launcher, bus, watch, diags, recorder, status_out,
            RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m),
        )  # fmt: skip
        launcher.start_agents()
        outcome: Outcome
        try:
            outcome = _fly(run, mission, preflight_timeout_s)
        except KeyboardInterrupt:
            outcome, run.reason = "aborted", "interrupted by the user"
        if run.metrics.collided_pairs or run.metrics.obstacle_hits:
            outcome = "collision"  # the most important fact about a run, whatever ended it
        run.event(f"mission ended: {outcome} ({run.reason})", level="WARN")
        # From here to the last child ended, a second Ctrl-C must not cut the clean-up short.
        shield.enter_context(_sigint_ignored())
        _hold_all(run)
        wall = time.monotonic() - run.started_wall if run.started_wall else 0.0
    with diags.lock:
        summary = run_summary(
            scenario,
            seed,
            run.metrics,
            sim_time_s=run.time_s,
            wall_time_s=wall,
            arrived_at_s=run.arrived_at,
            qp_slack_ticks=diags.slack_ticks,
            fallback_ticks=diags.fallback_ticks,
            qp_inaccurate_ticks=diags.inaccurate_ticks,
            solver_ms=list(diags.solver_ms),
            tick_ms=list(diags.tick_ms),
        )
    summary["real_time_factor"] = run.time_s / max(wall, 1e-9)
    summary.update(outcome=outcome, reason=run.reason, recording="run.rrd", speedup=speedup)
    return summary


def _fly(run: _Run, mission: bytes, preflight_timeout_s: float) -> Outcome:
    """Preflight (mission out, every agent guiding), then the watched flight."""
    swarm = run.launcher.swarm
    deadline = time.monotonic() + preflight_timeout_s
    last_mission = -math.inf
    while not all(run.status.get(k) == "guiding" for k in run.ids):
        now = time.monotonic()
        waiting = any(run.status.get(k) in (None, "waiting_mission") for k in run.ids)
        if waiting and now - last_mission >= MISSION_REPEAT_S:
            last_mission = now
            run.bus.put_raw(wire.mission_key(swarm), mission)
        if (why := run.lost()) is not None:
            run.reason = why
            return "lost_vehicle"
        if now > deadline:
            run.reason = f"preflight not done in {preflight_timeout_s:.0f} s: {run.status}"
            return "timeout"
        run.pump()
    while run.positions() is None:
        run.pump()
    run.t0_ms = run.vehicle_time_ms()
    run.started_wall = time.monotonic()
    dt = run.scenario.params.sample_period_s
    target = run.scenario.target_array
    obstacles = run.scenario.obstacle_array
    run.event("all agents guiding: t = 0")
    while True:
        moved = run.pump()
        positions = run.positions()
        assert positions is not None
        # Every telemetry update, not only ticks: no contact slips by between frames.
        if moved:
            run.metrics.observe_positions(positions, obstacles)
        if (why := run.lost()) is not None:
            run.reason = why
            return "lost_vehicle"
        # Tick on the vehicles' clock; a poll that spans several periods yields one frame.
        tick = math.floor((run.vehicle_time_ms() - run.t0_ms) / 1000.0 / dt + 1e-9)
        if tick < run.ticks:
            continue
        run.time_s = tick * dt
        run.ticks = tick + 1
        if not moved:  # what a frame records, the metrics have seen (t = 0 included)
            run.metrics.observe_positions(positions, obstacles)
        run.recorder.log_frame(run.frame(positions))
        if np.linalg.norm(positions.mean(axis=0) - target) <= run.scenario.arrival_radius_m:
            run.arrived_at = run.time_s
            run.reason = f"centroid within {run.scenario.arrival_radius_m:.0f} m of the target"
            return "arrived"
        if run.time_s >= run.scenario.duration_s:
            run.reason = f"duration {run.scenario.duration_s:.0f} s reached"
            return "timeout"


def _hold_all(run: _Run) -> None:
    """Abort (the agents' abort action is hold) and wait a bounded time for the agents to say
    so; then the launcher ends every process. An agent that never heard it still holds: SIGTERM
    makes a guiding agent leave its vehicle holding."""
    run.bus.put_raw(
        wire.command_key(run.launcher.swarm), wire.encode_command(wire.CommandMessage("abort"))
    )
    deadline = time.monotonic() + ABORT_CONFIRM_S
    flying = ("guiding", "arrived", "ready")
    while time.monotonic() < deadline and any(run.status.get(k) in flying for k in run.ids):
        run.pump()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while inside (signal handlers belong to the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
