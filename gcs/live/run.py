"""`run_live`: one live run from start to summary. It starts the fleet (unless attached or
joined), the GCS's bus session and watch, flies the phases on a `LiveRun`, ends every process
and summarises; Ctrl-C and SIGTERM only request the abort (`_stop_on_signals`).

Joined (`JoinSettings`, `swarm-gcs run --join`), the GCS starts no process: the agents run on
their vehicles already, each waiting for a mission on the bus under the swarm's name. The GCS
joins the bus as it is told (its own Zenoh configuration: a peer among them or a router's
client), publishes the mission, gives the go and watches every vehicle through its agent's state,
then ends, records and summarises as in any other run; at the end the agents hold their
vehicles and keep running."""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

import numpy as np

from agent import frames
from agent.bus import Bus, BusConfigError, BusSettings, wire
from agent.faults import Fault
from agent.mission import MissionSpec
from agent.scenario import Scenario
from gcs.faults_sim import arrival_reach_m, fault_summary
from gcs.launch import GCS_SLOT, JoinedSwarm, SwarmLauncher
from gcs.live.faults import LiveFaults, check_live_faults
from gcs.live.monitor import DiagFeed, DiagLog
from gcs.live.nethook import NetworkHook
from gcs.live.phases import end_run, fly
from gcs.live.state import AgentProcesses, LiveRun, Outcome, StopError, StopRequest
from gcs.live.watch import MavlinkWatch
from gcs.metrics import CommandLimits, RunMetrics
from gcs.record import RunRecorder, SinkFactory, default_blueprint
from gcs.sim import mission_geometry
from gcs.summary import RunSummary, run_summary

GCS_BUS_ID = 255
"""Bus id of the ground station's session: its MAVLink system id, outside the agents' ids
(1..wire.MAX_AGENT_ID = 250), so no agent's state is ever refused as the GCS's own."""


@dataclass(frozen=True)
class JoinSettings:
    """How the GCS joins a swarm whose agents are already running."""

    swarm: str
    """The swarm name the agents were started with (their --swarm)."""
    bus: BusSettings
    """The GCS's own way onto the bus: its endpoints, mode and Zenoh configuration (for a
    secured swarm the `gcs` member's file of `swarm-gcs certs`)."""


def _loopback_agent_args(scenario: Scenario) -> tuple[str, ...]:
    """What the GCS adds to the agents it starts itself: hold on abort, and, their bus being
    loopback rather than a radio, diagnostics every tick (full detail in the recording)."""
    tick_hz = 1.0 / scenario.params.sample_period_s
    return ("--abort-action", "hold", "--diag-hz", f"{tick_hz:g}")


class _StartError(Exception):
    """The fleet or the bus session could not be started."""


def run_live(
    scenario: Scenario,
    seed: int,
    out_dir: Path,
    speedup: float,
    *,
    status_out: TextIO | None = sys.stdout,
    preflight_timeout_s: float = 120.0,
    attach: Sequence[str] = (),
    autopilot: str = "ardupilot",
    extra_sinks: SinkFactory | None = None,
    finish: Callable[[RunSummary], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    join: JoinSettings | None = None,
    mavlink_signing: bool = True,
    mavlink_keys: Path | None = None,
    faults: Sequence[Fault] = (),
    network_hook: Sequence[str] = (),
) -> RunSummary:
    """Fly one live run; returns its summary (the `swarm-gcs sim` row plus `outcome`,
    `reason` and `recording`). Ends every child process before returning, on any exit.

    attach: one MAVLink connection per vehicle (no fleet is started); join: fly the agents
    already running under that swarm name on that bus (nothing is started); extra_sinks: a
    live viewer besides DIR/run.rrd; finish: called with the summary before the signal handlers are
    restored, so what it writes cannot be cut short by a second Ctrl-C or SIGTERM; clock: the
    wall clock of the run, its bus session and its diagnostics; mavlink_signing: sign the
    fleet it starts (fresh keys per vehicle); mavlink_keys: attached, the vehicles' keys
    (vehicle-<k>.key); faults: injected besides the scenario's own (`gcs.live.faults`; one
    this run cannot inject raises ConfigError before anything starts); network_hook: the
    command that injects the bus faults (`gcs.live.nethook`)."""
    schedule = sorted((*scenario.faults, *faults), key=lambda f: f.at_s)
    check_live_faults(
        schedule, joined=join is not None, attached=bool(attach), network_hook=bool(network_hook)
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    # Started here: a fresh key space, so no stray swarm can join in.
    swarm = join.swarm if join is not None else f"live-{uuid.uuid4().hex[:8]}"
    mission = wire.encode_mission(MissionSpec.from_scenario(scenario).to_wire())
    stop = StopRequest()
    diags = DiagLog()
    metrics = RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m)
    run: LiveRun | None = None
    outcome: Outcome = "aborted"
    reason = ""
    with _stop_on_signals(stop):
        with contextlib.ExitStack() as stack:
            recorder = stack.enter_context(
                live_recorder(out_dir / "run.rrd", f"{scenario.name}_seed{seed}_live", extra_sinks)
            )
            recorder.log_mission(mission_geometry(scenario))
            try:
                try:
                    if join is not None:
                        launcher, bus, watch, feed = _join(stack, scenario, join, diags, clock)
                    else:
                        launcher, bus, watch, feed = _start(
                            stack, scenario, seed, out_dir, speedup, swarm, attach, diags,
                            autopilot, clock, mavlink_signing, mavlink_keys,
                        )  # fmt: skip
                    network = NetworkHook(network_hook, clock) if network_hook else None
                    injector = _injector(stack, schedule, launcher, watch, network)
                except (RuntimeError, OSError, BusConfigError) as exc:
                    raise _StartError(f"could not start the swarm: {exc}") from exc
                run = LiveRun(
                    scenario, launcher, bus, watch, diags, recorder, status_out, metrics,
                    stop=stop, diag_feed=feed, vehicle_feed=bus.subscribe_vehicles(), clock=clock,
                    faults=injector,
                )  # fmt: skip
                outcome = fly(run, mission, preflight_timeout_s)
                reason = run.reason
            except StopError as exc:
                outcome, reason = "aborted", str(exc)
            except _StartError as exc:
                outcome, reason = "failed", str(exc)
            if run is None and stop.reason is not None:  # stopped before the loop began
                outcome, reason = "aborted", stop.reason
            if metrics.collided_pairs or metrics.obstacle_hits:
                outcome = "collision"  # the most important fact about a run, whatever ended it
                reason = f"{_collisions(metrics)}; the run then ended: {reason}"
            if run is not None:
                run.reason = reason
                end_run(run, outcome)
            else:
                recorder.log_event(0.0, f"mission ended: {outcome} ({reason})", level="WARN")
        # Every child is ended and the recording closed.
        summary = _summary(scenario, seed, speedup, run, diags, metrics, outcome, reason)
        if finish is not None:
            finish(summary)
    return summary


def live_recorder(
    path: Path, name: str, extra_sinks: SinkFactory | None = None, **options: Any
) -> RunRecorder:
    """The recorder of a live run: small batches for live viewing; a batch the recorder's
    thread is too far behind to take is dropped (counted, and said in an event) rather than
    stall the watch. `options` go to RunRecorder (a benchmark's what-ifs)."""
    return RunRecorder(
        path, name=name, extra_sinks=extra_sinks, blueprint=default_blueprint(live=True),
        batch_frames=5, drop_when_behind=True, **options,
    )  # fmt: skip


def _start(
    stack: contextlib.ExitStack,
    scenario: Scenario,
    seed: int,
    out_dir: Path,
    speedup: float,
    swarm: str,
    attach: Sequence[str],
    diags: DiagLog,
    autopilot: str,
    clock: Callable[[], float],
    sign: bool,
    key_dir: Path | None,
) -> tuple[AgentProcesses, Bus, MavlinkWatch, DiagFeed]:
    """The fleet (unless attached), the GCS's bus session, its feed of the agents'
    diagnostics (into `diags`) and its MAVLink watch, each registered on `stack` to be ended.
    The agents start later, once their vehicles are heard."""
    launcher = stack.enter_context(
        SwarmLauncher(
            out_dir, swarm, scenario, speedup, seed, agent_args=_loopback_agent_args(scenario),
            attach=attach, fleet_args=("--autopilot", autopilot), sign=sign, key_dir=key_dir,
        )
    )  # fmt: skip
    if not attach:
        launcher.start_fleet()
    bus = stack.enter_context(
        Bus(
            BusSettings(listen=(launcher.endpoint(GCS_SLOT),)),
            swarm,
            GCS_BUS_ID,
            clock,
            3.0,
        )
    )

    feed = DiagFeed(bus, diags, clock)
    addresses = launcher.addresses
    bus_watched = [k for k in range(1, launcher.n + 1) if k not in addresses]
    # Signed vehicles: the GCS's own links sign too, and refuse what is not validly signed.
    watch = MavlinkWatch(
        addresses, launcher.origin, bus_watched=bus_watched, signing=launcher.signing
    )
    stack.callback(watch.close)
    return launcher, bus, watch, feed


def _join(
    stack: contextlib.ExitStack,
    scenario: Scenario,
    join: JoinSettings,
    diags: DiagLog,
    clock: Callable[[], float],
) -> tuple[AgentProcesses, Bus, MavlinkWatch, DiagFeed]:
    """The GCS's bus session on a running swarm, its diagnostics feed and a watch of vehicles
    1..n, every one through its agent's state on the bus."""
    bus = stack.enter_context(Bus(join.bus, join.swarm, GCS_BUS_ID, clock, 3.0))
    feed = DiagFeed(bus, diags, clock)
    origin = frames.GeoPoint(*scenario.geo.origin)
    watch = MavlinkWatch({}, origin, bus_watched=range(1, scenario.swarm.n + 1))
    stack.callback(watch.close)
    return JoinedSwarm(join.swarm), bus, watch, feed


def _injector(
    stack: contextlib.ExitStack,
    schedule: Sequence[Fault],
    launcher: AgentProcesses,
    watch: MavlinkWatch,
    network: NetworkHook | None,
) -> LiveFaults | None:
    """The run's fault injector (None without faults), with a cuttable relay in front of each
    vehicle a cut_mavlink names; closed (every frozen agent resumed, every link restored)
    before the launcher ends the processes."""
    if not schedule:
        return None
    processes: SwarmLauncher | None = None
    if isinstance(launcher, SwarmLauncher):  # joined: only what needs no process of ours
        processes = launcher
        processes.use_link_cutters(sorted({k for f in schedule if f.kind == "cut_mavlink"
                                           for k in f.ids}))  # fmt: skip
    injector = LiveFaults(schedule, processes, watch, network)
    stack.callback(injector.close)
    return injector


def _collisions(metrics: RunMetrics) -> str:
    parts = []
    if metrics.collided_pairs:
        parts.append(f"{len(metrics.collided_pairs)} vehicle pair(s) in contact")
    if metrics.obstacle_hits:
        parts.append(f"{len(metrics.obstacle_hits)} obstacle contact(s)")
    return ", ".join(parts)


def _summary(
    scenario: Scenario,
    seed: int,
    speedup: float,
    run: LiveRun | None,
    diags: DiagLog,
    metrics: RunMetrics,
    outcome: Outcome,
    reason: str,
) -> RunSummary:
    started = run is not None and run.started_wall > 0.0
    wall = run.clock() - run.started_wall if run is not None and started else 0.0
    sim_time = run.time_s if run is not None else 0.0
    with diags.lock:
        summary = run_summary(
            scenario,
            seed,
            metrics,
            sim_time_s=sim_time,
            wall_time_s=wall,
            arrived_at_s=run.arrived_at if run is not None else None,
            qp_slack_ticks=diags.slack_ticks,
            fallback_ticks=diags.fallback_ticks,
            qp_inaccurate_ticks=diags.inaccurate_ticks,
            solver_ms=list(diags.solver_ms),
            tick_ms=list(diags.tick_ms),
            limits=_command_limits(scenario, run),
        )
    summary["real_time_factor"] = sim_time / max(wall, 1e-9)
    summary["outcome"], summary["reason"] = outcome, reason
    with diags.lock:
        summary["safety_overrides"] = sum(diags.safety_overrides_by_id.values())
    if run is not None:
        summary["blocked"] = sorted(k for k in run.ids if run.status.get(k) == "blocked")
    summary["recording"], summary["speedup"] = "run.rrd", speedup
    if run is not None and run.faults is not None and (positions := run.positions()) is not None:
        speeds = np.array([run.watch.vehicles[k].speed for k in run.ids])
        params = scenario.params
        reach = arrival_reach_m(scenario.arrival_radius_m, params.desired_distance_m, len(run.ids))
        doing = {k: run.status.get(k, "not heard") for k in run.ids}
        summary["faults"] = fault_summary(
            run.faults.records, doing, positions, speeds, scenario.target_array, reach
        )
    if run is not None and run.vehicle_models:
        summary["vehicle_models"] = {
            str(k): {
                "source": m.source, "read": dict(m.read), "accel_max_mps2": m.accel_max_mps2,
                "jerk_max_mps3": m.jerk_max_mps3, "lean_max_deg": m.lean_max_deg,
                "speed_max_mps": m.speed_max_mps, "lag_s": m.lag_s,
            }
            for k, m in sorted(run.vehicle_models.items())
        }  # fmt: skip
    return summary


def _command_limits(scenario: Scenario, run: LiveRun | None) -> CommandLimits:
    """The command bounds each agent flew by (rows of `run.ids`): the mission's, within the
    acceleration of the agent's vehicle model as it published it (the mission's alone for an
    agent not heard)."""
    if run is None or not run.ids:
        return CommandLimits.of(scenario.params)
    models = run.vehicle_models
    return CommandLimits.stacked(
        [
            CommandLimits.of(scenario.params, models[k].accel_max_mps2)
            if k in models
            else CommandLimits.of(scenario.params)
            for k in run.ids
        ]
    )


@contextlib.contextmanager
def _stop_on_signals(stop: StopRequest) -> Iterator[None]:
    """SIGINT and SIGTERM request the abort while inside; the first one says why, later ones
    change nothing (the ending is bounded). Signal handlers belong to the main thread:
    elsewhere, nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.reason is None:
            ctrl_c = signum == signal.SIGINT
            stop.reason = "interrupted by the user (Ctrl-C)" if ctrl_c else "terminated (SIGTERM)"

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
