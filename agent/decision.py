"""The agent's decision step, pure: its own measured state and its peer view in, the velocity and
turn-rate setpoint of the next period out, through the guidance tick (`agent_tick`), the setpoint
shaping and the failure fallback. The agent process and the in-process simulator both fly it.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import heading_vector
from agent.guidance.mpc import TrackingMpc
from agent.guidance.route import ObstacleMap, RouteStep, obstacle_map
from agent.guidance.saa import swarm_topology
from agent.guidance.safety import StoppingModel, safe_setpoint
from agent.guidance.setpoint import SetpointShaper
from agent.guidance.tick import Mission, TickResult, agent_tick
from agent.mission import MissionSpec
from agent.peers import PeerView

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

PROGRESS_WINDOW_S = 60.0
"""A vehicle on a detour whose way to the target has not shortened by PROGRESS_MIN_M over this
long, while still far from it, is blocked (a peer parked in the only gap of a wall)."""
PROGRESS_MIN_M = 10.0
LOST_NEAR_M = 80.0
"""A lost peer this near (twice the paper's desired distance) when lost makes a vehicle hold."""


class Kinematics(Protocol):
    """A vehicle's measured horizontal state in the mission frame (`OwnState` is one)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def vx(self) -> float: ...
    @property
    def vy(self) -> float: ...
    @property
    def speed(self) -> float: ...
    @property
    def heading(self) -> float: ...


@dataclass(frozen=True)
class Decision:
    """One tick's output: the setpoint (mission frame) and what produced it."""

    v_east: float
    v_north: float
    psi_rate: float
    arrived: bool
    result: TickResult | None
    """None when the tick failed or the vehicle is blocked, and a stop was commanded."""
    neighbour_ids: tuple[int, ...] = ()
    route: RouteStep | None = None
    """Where the field's target term pointed, and how far the way still is."""
    safety_override: bool = False
    """The safety layer replaced the MPC's setpoint this tick (it would have closed on an
    obstacle faster than the vehicle can stop)."""
    blocked: bool = False
    """No way to the target is left (or none was made good for PROGRESS_WINDOW_S): the
    vehicle holds where it is."""


class SafetyBodies(NamedTuple):
    """What the safety layer brakes short of, rows aligned (see `agent.guidance.safety`)."""

    bodies: FloatArray
    """(K, 3) x, y, radius."""
    peer_velocities: FloatArray
    """(K, 2) the velocity of each peer flying the mission; NaN for the still bodies."""


def safety_bodies(obstacles: FloatArray, peers: PeerView, aircraft_radius_m: float) -> SafetyBodies:
    """The obstacles; every peer not flying the mission (silent, held, down, overridden) as a
    still body of the mission's aircraft radius where it is predicted; every peer flying it as
    a moving one, which shares the braking (`agent.guidance.safety.obstacle_bounds`).

    The MPC keeps clear of aircraft through a soft constraint, and it gave way twice: where a
    stopped peer and an obstacle squeezed a vehicle between them (a live reboot next to an
    obstacle: 6.7 m between centres), and where two vehicles that follow their setpoints late
    (ArduCopter's 0.7 s) turned into each other faster than a 2 s plan could undo (issue 11:
    3.5 m). So the layer bounds aircraft as it bounds obstacles."""
    obstacles = obstacles.reshape(-1, 3)
    stopped = np.column_stack((peers.lost[:, :2], np.full(peers.lost.shape[0], aircraft_radius_m)))
    flying = np.column_stack(
        (peers.positions.reshape(-1, 2), np.full(peers.positions.shape[0], aircraft_radius_m))
    )
    still = np.full((obstacles.shape[0] + stopped.shape[0], 2), np.nan)
    velocities = np.vstack((still, peers.speeds[:, None] * heading_vector(peers.headings)))
    return SafetyBodies(np.vstack((obstacles, stopped, flying)), velocities)


class Guidance:
    """The guidance of one agent over its mission; stateful through its warm-started MPC, its
    setpoint shaper and its watch on progress."""

    def __init__(self, agent_id: int, spec: MissionSpec) -> None:
        self.agent_id = agent_id
        self.spec = spec
        p = spec.params
        self.mpc = TrackingMpc(p)
        self.shaper = SetpointShaper(
            p.sample_period_s, p.speed_max_mps, p.velocity_lag_s, p.accel_tangential_max_mps2
        )
        self.stopping = StoppingModel.from_params(p)
        self.world: ObstacleMap = obstacle_map(spec.mission, p.inflated_aircraft_radius_m)
        self.tick_errors = 0
        self.safety_overrides = 0
        self.last_override = False
        self.blocked = False
        self.last_demand: float | None = None
        """The heading the last tick demanded (None after a stop): the heading inertia's h_i
        on a lagging vehicle (`GuidanceParams.heading_inertia_reference`)."""
        self.holding_for: tuple[int, ...] = ()
        """Lost peers, near when lost, for whom this vehicle holds (none: it flies)."""
        self._progress: deque[float] = deque(
            maxlen=max(2, round(PROGRESS_WINDOW_S / p.sample_period_s))
        )

    def set_mission(self, mission: Mission) -> None:
        """The obstacle map changed in flight (an obstacle reported, one removed)."""
        self.spec = dataclasses.replace(self.spec, mission=mission)
        self.world = obstacle_map(mission, self.spec.params.inflated_aircraft_radius_m)
        self._progress.clear()
        self.blocked = False

    def _hold(
        self, own: Kinematics, peers: PeerView, arrived: bool, route: RouteStep
    ) -> Decision:
        """Stop where the vehicle is (backing out of an obstacle's buffer if inside it)."""
        self.restart()
        hold = self._safe(own, peers, np.zeros(2))
        return Decision(float(hold[0]), float(hold[1]), 0.0, arrived, None, route=route,
                        blocked=True)  # fmt: skip

    def restart(self) -> None:
        """Plan afresh from the measured state: after a stop, a hold or a gap in commanding."""
        self.shaper.reset()
        self.last_demand = None

    def _safe(self, own: Kinematics, peers: PeerView, setpoint: np.ndarray) -> np.ndarray:
        radius = self.spec.params.aircraft_radius_m
        bodies = safety_bodies(self.spec.mission.obstacles, peers, radius)
        safe = safe_setpoint(
            np.array([own.x, own.y]), np.array([own.vx, own.vy]), setpoint, bodies.bodies,
            radius, self.stopping, bodies.peer_velocities,
        )  # fmt: skip
        self.last_override = safe.overridden
        if safe.overridden:
            self.safety_overrides += 1
        return np.asarray(safe.velocity)

    def _watch_progress(self, route: RouteStep, peers: int) -> None:
        """Sticky: a vehicle that found itself blocked holds until its mission changes."""
        if self.blocked:
            return
        if route.blocked:
            log.warning("agent %d: no way to the target is left; holding", self.agent_id)
            self.blocked = True
            return
        self._progress.append(route.remaining_m)
        p = self.spec.params
        far = self.spec.arrival_radius_m + p.desired_distance_m * math.sqrt(peers + 1)
        full = len(self._progress) == self._progress.maxlen
        stalled = full and self._progress[0] - route.remaining_m < PROGRESS_MIN_M
        # Only on a detour: where the straight way is open the field is the paper's, and a slow
        # passage (a swarm queueing through a channel) is its to resolve, or to time out.
        if stalled and not route.direct and route.remaining_m > far:
            log.warning(
                "agent %d: no progress to the target in %.0f s; holding", self.agent_id,
                PROGRESS_WINDOW_S,
            )  # fmt: skip
            self.blocked = True

    def _near_a_lost_peer(self, own: Kinematics, peers: PeerView) -> bool:
        """Whether a peer lost while it flew the mission, still tracked, was near when lost.
        This vehicle cannot tell whether it is down (held where it stopped) or flying on behind
        a partition, where it cannot see this one either: both hold (a multicopter can) until
        they hear each other again or the track ends, and each is then where the other's
        static threat says."""
        if not peers.tracked.size:
            self.holding_for = ()
            return False
        tracked = np.isin(peers.lost_ids, peers.tracked)
        gaps = np.hypot(peers.lost[tracked, 0] - own.x, peers.lost[tracked, 1] - own.y)
        near = tuple(int(k) for k in peers.lost_ids[tracked][gaps <= LOST_NEAR_M])
        if near and near != self.holding_for:
            log.info("agent %d: peer(s) %s lost nearby; holding", self.agent_id, list(near))
        self.holding_for = near
        return bool(near)

    def step(self, own: Kinematics, peers: PeerView) -> Decision:
        positions = np.vstack([[own.x, own.y], peers.positions])
        speeds = np.concatenate([[own.speed], peers.speeds])
        headings = np.concatenate([[own.heading], peers.headings])
        fresh = positions[np.concatenate([[True], ~peers.stale])]
        arrived = bool(
            np.linalg.norm(fresh.mean(axis=0) - self.spec.mission.target)
            <= self.spec.arrival_radius_m
        )
        topology = swarm_topology(positions, self.spec.mission.obstacles)
        group = positions[np.concatenate(([0], topology.visible_neighbours(0)))]
        route = self.world.step_with(positions[0], group.mean(axis=0))
        self._watch_progress(route, int(peers.positions.shape[0]))
        if self.blocked:
            return self._hold(own, peers, arrived, route)
        if self._near_a_lost_peer(own, peers):
            return dataclasses.replace(self._hold(own, peers, arrived, route), blocked=False)
        base = self.shaper.base(np.array([own.vx, own.vy]))
        try:
            result = agent_tick(
                0, positions, speeds, headings, self.spec.mission, self.mpc,
                topology=topology, setpoint_velocity=base,
                waypoint=None if route.direct else route.waypoint,
                ages=np.concatenate([[0.0], peers.ages]), lost=peers.lost,
                previous_demand=self.last_demand,
            )  # fmt: skip
        except Exception:
            # The MPC has its own fallback for an infeasible QP; this is for anything else.
            # A multicopter is safest stopped: its own controller then holds it.
            self.tick_errors += 1
            log.exception("agent %d: guidance tick failed; commanding a stop", self.agent_id)
            self.restart()
            return Decision(0.0, 0.0, 0.0, arrived, None, route=route)
        self.last_demand = result.demand.heading
        shaped = np.array(self.shaper(base, result.solution.accel))
        ve, vn = (float(v) for v in self._safe(own, peers, shaped))
        if self.last_override:
            self.shaper.replace(np.array([ve, vn]))
        rate = result.u_heading  # the body turns with the path (eq. 22's u_psi)
        if not all(math.isfinite(v) for v in (ve, vn, rate)):
            self.tick_errors += 1
            self.restart()
            return Decision(0.0, 0.0, 0.0, arrived, result)
        ids = np.concatenate([[self.agent_id], peers.ids])
        neighbours = tuple(int(ids[r]) for r in result.visible_neighbours)
        return Decision(ve, vn, rate, arrived, result, neighbours, route, self.last_override)
