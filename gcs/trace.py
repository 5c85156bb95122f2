"""What the ground station knows of a run, tick by tick: the data every recorder, metric and
figure works on, whether it came from the in-process simulator or from a live swarm."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class MissionGeometry:
    """The static part of a run, logged once."""

    name: str
    target: FloatArray
    """(2,) target point P^f in the mission frame (x east, y north), metres."""
    arrival_radius_m: float
    obstacles: FloatArray
    """(K, 3) circles as rows (x, y, radius), metres."""
    desired_distance_m: float
    aircraft_radius_m: float
    ids: IntArray
    """(N,) agent ids (= MAVLink system ids), in the row order of every SwarmFrame."""


@dataclass(frozen=True)
class SwarmFrame:
    """The swarm at one guidance tick. Row i of every per-vehicle array is agent ids[i]."""

    time_s: float
    """Simulation (or vehicle) time since the start of the run."""
    positions: FloatArray
    """(N, 2) mission-frame positions, metres."""
    speeds: FloatArray
    """(N,) speed along the path, m/s."""
    headings: FloatArray
    """(N,) heading psi, radians counter-clockwise from +x (east)."""
    u_speed: FloatArray
    """(N,) commanded acceleration along the path u_V, m/s^2."""
    u_heading: FloatArray
    """(N,) commanded turn rate u_psi, rad/s."""
    arcs: IntArray
    """(M, 2) DTG arcs as row-index pairs (i < j)."""
    arc_visible: BoolArray
    """(M,) whether each arc survives the line-of-sight pruning."""
    subswarm: IntArray
    """(N,) sub-swarm label of each vehicle (connected components of the visible arcs)."""
    predicted: FloatArray
    """(N, n_p, 2) each agent's predicted MPC positions; NaN where none was computed."""
    solve_ms: FloatArray
    """(N,) MPC solve time of each agent this tick, milliseconds."""
    slack_used: BoolArray
    """(N,) whether a softened constraint was violated in the agent's solution."""
    fallback: BoolArray
    """(N,) whether the agent flew its fallback command (solver failed)."""
    d_mean_m: float
    """Eq. 30 over the visible arcs; NaN when there is none."""
