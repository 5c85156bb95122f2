"""One guidance tick of one agent (Figure 1): SAA -> SGA -> TTCAA -> OPP.

The agent process, the in-process simulator and the tests all call `agent_tick`; nothing here
touches sockets or clocks.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import COURSE_MIN_SPEED_MPS, heading_vector
from agent.guidance.mpc import MpcSolution, TrackingMpc, output_postprocessing
from agent.guidance.saa import Topology, swarm_topology
from agent.guidance.setpoint import state_after_delay
from agent.guidance.sga import GuidanceDemand, guidance_demand, reference_trajectory
from agent.guidance.threats import Threat, threat_set

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Mission:
    """What every agent is told: where to go and what to keep out of."""

    target: FloatArray
    """(2,) target point P^f in the mission frame."""
    obstacles: FloatArray
    """(K, 3) circular obstacles, rows (x, y, radius)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", np.asarray(self.target, dtype=np.float64).reshape(2))
        object.__setattr__(
            self, "obstacles", np.asarray(self.obstacles, dtype=np.float64).reshape(-1, 3)
        )


@dataclass(frozen=True)
class TickResult:
    u_speed: float
    """u_V for the flight control system, m/s^2."""
    u_heading: float
    """u_psi for the flight control system, rad/s."""
    demand: GuidanceDemand
    solution: MpcSolution
    visible_neighbours: IntArray
    """Rows (of the known positions) of the visible neighbours used by the SGA."""
    threats: list[Threat]


def agent_tick(
    own_row: int,
    positions: FloatArray,
    speeds: FloatArray,
    headings: FloatArray,
    mission: Mission,
    mpc: TrackingMpc,
    topology: Topology | None = None,
    setpoint_velocity: FloatArray | None = None,
    waypoint: FloatArray | None = None,
    ages: FloatArray | None = None,
    lost: FloatArray | None = None,
    previous_demand: float | None = None,
) -> TickResult:
    """Guidance of the vehicle at row `own_row` of what it knows.

    positions (N, 2), speeds (N,), headings (N,): every known aircraft including itself (its
    own measured state at own_row), as the ADS-B surrogate shares them. `topology` may be
    passed when it was built from exactly these positions; otherwise it is computed.
    `setpoint_velocity`: the velocity setpoint the own vehicle is following, for an MPC that
    models its velocity lag. `waypoint`: where the field's target term points (the first
    corner of the way round a wall, `agent.guidance.route`, flown without heading inertia); None:
    the target (the paper's target term). `ages` (N,): seconds since each row's state was
    measured (the own row's is not read; None: all fresh), grown into the aircraft threats;
    `lost`: (G, 3) rows (x, y, age) of peers gone silent, static threats only (never
    neighbours of the field). `previous_demand`: the heading this vehicle's guidance demanded
    the tick before (None: none since it started or held), what the heading inertia holds to
    where params.heading_inertia_reference is "demand".
    """
    params = mpc.params
    if topology is None:
        topology = swarm_topology(positions, mission.obstacles)
    speed, heading = float(speeds[own_row]), float(headings[own_row])
    velocities = speeds[:, None] * heading_vector(headings)
    # Guidance acts when its setpoint does: every position actuation_delay_s on (who sees whom
    # changes slowly; the topology stays the one measured).
    delay = params.actuation_delay_s
    ahead = positions
    if delay > 0.0:
        ahead = positions + velocities * delay
        own_ahead, own_velocity = state_after_delay(
            positions[own_row], velocities[own_row], setpoint_velocity, params.velocity_lag_s,
            delay,
        )  # fmt: skip
        ahead[own_row] = own_ahead
        speed = float(np.hypot(*own_velocity))
        if speed >= COURSE_MIN_SPEED_MPS:
            heading = float(np.arctan2(own_velocity[1], own_velocity[0]))
    own_position = ahead[own_row]

    neighbours = topology.visible_neighbours(own_row)
    goal, field_params = mission.target, params
    if waypoint is not None:
        # On a detour the target term must be able to turn the vehicle round (out of a U, back
        # along a wall): the heading inertia, which holds a formed mesh's cruise, is off.
        goal, field_params = waypoint, dataclasses.replace(params, heading_inertia=0.0)
    if field_params.swarm_backward_share < 1.0 and (
        np.hypot(*(own_position - mission.target)) < params.backward_pull_full_within_m
    ):
        field_params = dataclasses.replace(field_params, swarm_backward_share=1.0)
    held = previous_demand if params.heading_inertia_reference == "demand" else None
    demand = guidance_demand(own_position, heading, ahead[neighbours], goal, field_params, held)
    reference = reference_trajectory(own_position, demand, params)

    others = np.arange(positions.shape[0]) != own_row
    # The threats are placed `delay` on like everything else: their states are that much older
    # by the time the setpoint acts.
    other_ages = None if ages is None else np.asarray(ages, np.float64)[others] + delay
    if lost is not None and delay > 0.0:
        lost = lost + np.array([0.0, 0.0, delay])
    threats = threat_set(
        own_position, ahead[others], velocities[others], mission.obstacles, params, other_ages,
        lost,
    )  # fmt: skip
    solution = mpc.solve(
        own_position, speed, heading, reference, demand.heading, threats, setpoint_velocity
    )
    u_speed, u_heading = output_postprocessing(speed, heading, solution.accel)
    return TickResult(u_speed, u_heading, demand, solution, neighbours, threats)
