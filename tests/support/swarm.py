"""Helpers that fly real `swarm-agent` processes against a real `sitl-fleet` on loopback, for the
end-to-end tests and the benchmark.

`SwarmRun` starts the fleet (homes at the scenario's start positions about its geodetic origin),
one agent process per vehicle and an observer bus session; it watches the vehicles' own
telemetry (the truth) and the bus, and ends every process by its pid. Waits take deadlines.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agent import frames
from agent.bus import Bus, BusSettings, wire
from agent.mavlink.messages import position_fix
from agent.scenario import Scenario
from gcs.launch import GCS_SLOT, SwarmLauncher
from gcs.metrics import obstacle_clearances
from sitl.process import FleetProcess
from tests.support.mavlink import UdpClient

__all__ = ["OBSERVER_ID", "SwarmRun", "Watch", "read_rss_mb"]

OBSERVER_ID = 255  # outside the agents' ids 1..250, as the GCS's own session
"""Bus id of the watching session (no agent uses it)."""


@dataclass
class Watch:
    """What was seen: truth from MAVLink, statuses and diagnostics from the bus."""

    positions: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    """Latest (x, y, up) per vehicle in the mission frame, from its GLOBAL_POSITION_INT."""
    min_separation_m: float = math.inf
    min_clearance_m: float = math.inf
    """Smallest edge-to-edge distance between an airborne vehicle and an obstacle."""
    status: dict[int, str] = field(default_factory=dict)
    states: dict[int, wire.StateMessage] = field(default_factory=dict)
    diags: dict[int, wire.DiagMessage] = field(default_factory=dict)
    tick_ms: list[float] = field(default_factory=list)
    """tick_ms of every diag published while guiding."""


class SwarmRun:
    """sitl-fleet + one agent per vehicle (`gcs.launch.SwarmLauncher`) + an observer on the bus;
    a context manager."""

    def __init__(
        self,
        workdir: Path,
        swarm: str,
        scenario: Scenario,
        scenario_path: Path,
        speedup: float,
        seed: int = 1,
        agent_args: tuple[str, ...] = (),
        mission_file: bool = True,
        fleet_args: tuple[str, ...] = (),
    ) -> None:
        """fleet_args: extra sitl-fleet arguments, e.g. ("--autopilot", "px4")."""
        self.workdir, self.swarm, self.scenario = workdir, swarm, scenario
        self.scenario_path, self.speedup, self.seed = scenario_path, speedup, seed
        self.agent_args = agent_args
        self.mission_file = mission_file
        """False: agents start without --mission and wait for it on the bus."""
        self.n = scenario.swarm.n
        self.launcher = SwarmLauncher(
            workdir, swarm, scenario, speedup, seed, fleet_args=fleet_args,
            mission_path=scenario_path if mission_file else None, agent_args=agent_args,
        )  # fmt: skip
        self.origin = self.launcher.origin
        self.watch = Watch()
        self._stack = contextlib.ExitStack()

    @property
    def agents(self) -> dict[int, subprocess.Popen[bytes]]:
        return self.launcher.agents

    @property
    def ended(self) -> set[int]:
        """Agents ended on purpose (killed or stopped)."""
        return self.launcher.ended

    @property
    def fleet(self) -> FleetProcess:
        return self.launcher.fleet

    def endpoint(self, k: int) -> str:
        return self.launcher.endpoint(k)

    def __enter__(self) -> SwarmRun:
        try:
            self._start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _start(self) -> None:
        self._stack.enter_context(self.launcher)
        self.launcher.start_fleet()
        self.observer = self._stack.enter_context(
            Bus(
                BusSettings(listen=(self.endpoint(GCS_SLOT),)),
                self.swarm,
                OBSERVER_ID,
                time.monotonic,
                3.0,
            )
        )
        self.diag_feed = self.observer.subscribe_diags(4096)
        self.truth = {
            # signed with the run's key (the launcher signs its fleet), so it may command too
            k: self._stack.enter_context(
                UdpClient(self.fleet.addresses[k], signing=self.launcher.signing.get(k))
            )
            for k in range(1, self.n + 1)
        }
        for client in self.truth.values():
            client.hello()
        self._stack.callback(self.stop_agents)
        self.launcher.start_agents()

    def start_agent(self, k: int) -> None:
        self.launcher.start_agent(k)

    def stop_agents(self) -> None:
        """SIGTERM every agent still running (by pid) and wait; kill any that hangs."""
        self.launcher.stop_agents()

    def kill_agent(self, k: int) -> None:
        self.launcher.kill_agent(k)

    def log(self, k: int) -> str:
        return self.launcher.log(k)

    def pump(self, timeout_s: float = 0.02) -> None:
        """Read truth and bus once; update separation and clearance."""
        w = self.watch
        for k, client in self.truth.items():
            for msg in client.poll(timeout_s / self.n):
                fix = position_fix(msg) if msg.get_type() == "GLOBAL_POSITION_INT" else None
                if fix is not None:
                    w.positions[k] = frames.geodetic_to_enu(fix.point, self.origin)
        for state, _ in self.observer.take_states():
            w.status[state.id] = state.status
            w.states[state.id] = state
        for diag in self.diag_feed.drain():
            w.diags[diag.id] = diag
            if diag.status == "guiding":
                w.tick_ms.append(diag.tick_ms)
        if len(w.positions) < self.n:
            return
        ids = sorted(w.positions)
        xy = np.array([w.positions[k][:2] for k in ids])
        for a, b in itertools.combinations(range(self.n), 2):
            w.min_separation_m = min(w.min_separation_m, float(np.linalg.norm(xy[a] - xy[b])))
        airborne = np.array([w.positions[k][2] > 5.0 for k in ids])
        if airborne.any() and self.scenario.obstacles:
            radius = self.scenario.params.aircraft_radius_m
            clearance = obstacle_clearances(xy[airborne], self.scenario.obstacle_array, radius)
            w.min_clearance_m = min(w.min_clearance_m, float(clearance.min()))

    def until(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Pump until condition() holds; AssertionError with the agents' logs at the deadline
        or when an agent not killed on purpose exits."""
        deadline = time.monotonic() + timeout_s
        last_hello = time.monotonic()
        while not condition():
            for k, proc in self.agents.items():
                if proc.poll() is not None and k not in self.ended:
                    raise AssertionError(f"agent {k} exited early:\n{self.log(k)[-3000:]}")
            if time.monotonic() > deadline:
                logs = "\n".join(self.log(k)[-1500:] for k in self.agents)
                raise AssertionError(
                    f"{what}: not before the deadline; {self.watch.status}\n{logs}"
                )
            if time.monotonic() - last_hello > 5.0:  # stay a client of every vehicle
                last_hello = time.monotonic()
                for client in self.truth.values():
                    client.hello()
            self.pump()

    def pump_for(self, vehicle_s: float) -> None:
        """Keep watching for about vehicle_s of simulated time (wall time x speedup)."""
        wall_s = vehicle_s / self.speedup
        start = time.monotonic()
        self.until(lambda: time.monotonic() - start > wall_s, wall_s + 10.0, f"{vehicle_s:g} s")

    def all_status(self, status: str, ids: set[int] | None = None) -> bool:
        ids = ids if ids is not None else set(range(1, self.n + 1))
        return all(self.watch.status.get(k) == status for k in ids)

    def centroid_distance(self, ids: set[int]) -> float:
        xy = np.array([self.watch.positions[k][:2] for k in sorted(ids)])
        return float(np.linalg.norm(xy.mean(axis=0) - self.scenario.target_array))


def read_rss_mb(pid: int) -> float:
    """Resident memory of a process, MB (Linux /proc)."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan
