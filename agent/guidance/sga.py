"""Swarm guidance (section 4): the potential field that places each vehicle on a regular
triangular mesh of side d_bar while the swarm flies to the target (eqs. 5-9).

Sign of eq. 5: as extracted, the field would pull a vehicle towards a neighbour that is too close
and push it from one that is too far, with alpha_ij the bearing of P_j - P_i. The text, Figure 2
and eq. 9 all say the opposite (repulsive inside d_bar, attractive outside), so gamma_ij here is

    gamma_ij = -k1 (d_bar / d - 1) e_ij   if d <= d_bar   (away from j)
    gamma_ij =  k2 (d / d_bar - 1) e_ij   if d >  d_bar   (towards j)

with e_ij the unit vector from i to j: the printed formula with alpha measured from j to i.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import heading_vector, unit, wrap_angle
from agent.guidance.params import GuidanceParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class GuidanceDemand:
    """What the SGA asks of the tracking controller this tick."""

    heading: float
    """Desired heading psi-tilde (eq. 8), radians CCW from +x, wrapped to [-pi, pi)."""
    speed: float
    """Desired speed V-tilde (eq. 9), clipped to the speed limits."""


def neighbour_field(
    own_position: FloatArray, neighbour_positions: FloatArray, params: GuidanceParams
) -> FloatArray:
    """gamma_ij of eq. 5 for each neighbour: (K, 2).

    A neighbour at the very same position has no bearing; it gets a deterministic push along -x
    so that two coincident vehicles still separate (collision avoidance does the rest).
    """
    offset = neighbour_positions - own_position[None, :]
    distance = np.linalg.norm(offset, axis=1)
    toward = unit(offset, np.array([1.0, 0.0]))
    d_bar = params.desired_distance_m
    safe = np.maximum(distance, 1e-6)
    magnitude = np.where(
        distance <= d_bar,
        -params.k_repulsive * (d_bar / safe - 1.0),
        params.k_attractive * (distance / d_bar - 1.0),
    )
    return np.asarray(magnitude[:, None] * toward, dtype=np.float64)


def ahead_weight(
    own_position: FloatArray,
    own_heading: float,
    neighbour_positions: FloatArray,
    blend: float = 0.0,
) -> FloatArray:
    """Xi_ij of eq. 6: 1 where the neighbour's bearing is within 90 deg of the heading, else 0.

    With blend > 0 (radians) the step becomes a ramp over 90 deg +- blend. The step makes the
    field discontinuous: a neighbour abeam flips between ahead and behind as the heading moves a
    few degrees, which flips the demanded heading tick after tick (a limit cycle at the minimum
    speed); the ramp removes it and equals the paper's operator away from the beam.
    """
    offset = neighbour_positions - own_position[None, :]
    bearing = np.arctan2(offset[:, 1], offset[:, 0])
    off_heading = np.abs(wrap_angle(bearing - own_heading))
    if blend <= 0.0:
        return np.asarray(off_heading <= np.pi / 2, dtype=np.float64)
    return np.asarray(np.clip((np.pi / 2 + blend - off_heading) / (2.0 * blend), 0.0, 1.0))


def _backward_pull_cut(swarm_term: FloatArray, own_heading: float, share: float) -> FloatArray:
    """The swarm term with `share` of its component against the heading (where it has one)."""
    if share >= 1.0:
        return swarm_term
    h = heading_vector(own_heading)
    along = float(swarm_term @ h)
    if along >= 0.0:
        return swarm_term
    return np.asarray(swarm_term - (1.0 - share) * along * h, dtype=np.float64)


def guidance_demand(
    own_position: FloatArray,
    own_heading: float,
    neighbour_positions: FloatArray,
    target: FloatArray,
    params: GuidanceParams,
    inertia_heading: float | None = None,
) -> GuidanceDemand:
    """Eqs. 5-9 for one vehicle given its visible neighbours' positions (K, 2), K may be 0.
    `inertia_heading`: the h_i of the heading inertia (params.heading_inertia_reference);
    None: the own heading."""
    neighbour_positions = np.asarray(neighbour_positions, dtype=np.float64).reshape(-1, 2)
    gamma = neighbour_field(own_position, neighbour_positions, params)
    ahead = ahead_weight(
        own_position, own_heading, neighbour_positions, np.radians(params.ahead_blend_deg)
    )
    count = neighbour_positions.shape[0]
    swarm_term = (ahead @ gamma / count) if count else np.zeros(2)
    swarm_term = _backward_pull_cut(swarm_term, own_heading, params.swarm_backward_share)
    target_term = params.k_target * unit(target - own_position, np.zeros(2))
    direction = swarm_term + target_term  # Gamma_i, eq. 7
    # Eq. 8 on Gamma_i + c h_i: continuous where Gamma_i nearly cancels (params.heading_inertia).
    held = own_heading if inertia_heading is None else inertia_heading
    direction = direction + params.heading_inertia * heading_vector(held)
    if np.linalg.norm(direction) > 1e-9:
        heading = float(np.arctan2(direction[1], direction[0]))
    else:
        heading = float(own_heading)  # nothing pulls: keep flying straight
    distance = np.linalg.norm(neighbour_positions - own_position[None, :], axis=1)
    sign_ahead = 2.0 * ahead - 1.0
    speed_terms = sign_ahead * np.sign(distance - params.desired_distance_m)
    speed_terms = speed_terms * np.linalg.norm(gamma, axis=1)
    speed = params.cruise_speed_mps + params.k_speed * float(speed_terms.sum())
    speed = float(np.clip(speed, params.speed_min_mps, params.speed_max_mps))
    return GuidanceDemand(heading=float(wrap_angle(heading)), speed=speed)


def reference_trajectory(
    own_position: FloatArray, demand: GuidanceDemand, params: GuidanceParams
) -> FloatArray:
    """Eq. 14: (n_p + 1, 4) rows [x, y, vx, vy] for steps 0..n_p, starting at the own position
    and flying the demanded velocity."""
    velocity = demand.speed * heading_vector(demand.heading)
    steps = np.arange(params.horizon_steps + 1, dtype=np.float64)
    positions = own_position[None, :] + steps[:, None] * params.sample_period_s * velocity[None, :]
    return np.column_stack((positions, np.broadcast_to(velocity, positions.shape)))
