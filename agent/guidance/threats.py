"""Collision-avoidance geometry (section 5.2): the threat set of eq. 23, the constant-velocity
prediction of other aircraft, and the half-planes r1 (eqs. 24-25, 28) and r2 (eqs. 26-27, 29).

Each half-plane is returned as (normal, offset) meaning  normal . P <= offset  for the vehicle's
predicted position P, so its sign follows the geometry and can be tested:
- r1: normal c points from the vehicle to the threat's predicted centre C; the line is tangent to
  the threat circle inflated by the vehicle's own radius and margin: c . P <= c . C - R.
- r2: the tangent from the look-ahead reference point P* to the inflated circle, on the side that
  deviates least from the desired heading; its normal points towards the circle's side, so the
  admissible side is the one away from the threat whichever tangent was chosen (as printed,
  eq. 29 is right for phi'' only).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from agent.guidance.geometry import wrap_angle
from agent.guidance.params import GuidanceParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class ThreatKind(Enum):
    OBSTACLE = "obstacle"
    AIRCRAFT = "aircraft"


@dataclass(frozen=True)
class Threat:
    """One body the vehicle must keep clear of over the prediction horizon."""

    kind: ThreatKind
    index: int
    """Row of the obstacle, or of the aircraft among the others the caller passed."""
    centres: FloatArray
    """(n_p + 1, 2) predicted centre at steps 0..n_p (constant for an obstacle)."""
    radius: float
    """Inflated radius R = r_threat + r_own + margin the vehicle's centre must stay outside."""
    clearance: float
    """Current edge-to-edge distance |P - C| - r_threat - r_own (eq. 23)."""


def predict_aircraft(
    positions: FloatArray, velocities: FloatArray, steps: int, dt: float
) -> FloatArray:
    """Constant speed and heading prediction: (M, steps + 1, 2) centres for steps 0..steps."""
    k = np.arange(steps + 1, dtype=np.float64)
    return positions[:, None, :] + k[None, :, None] * dt * velocities[:, None, :]


def threat_set(
    own_position: FloatArray,
    other_positions: FloatArray,
    other_velocities: FloatArray,
    obstacles: FloatArray,
    params: GuidanceParams,
) -> list[Threat]:
    """O_i of eq. 23, nearest first, at most params.max_threats long.

    other_positions/velocities: (M, 2) of the other aircraft; obstacles: (K, 3) rows (x, y, r).
    """
    own_r = params.aircraft_radius_m
    n_p = params.horizon_steps
    threats: list[Threat] = []
    if obstacles.shape[0]:
        clearance = (
            np.linalg.norm(obstacles[:, :2] - own_position, axis=1) - obstacles[:, 2] - own_r
        )
        for k in np.flatnonzero(clearance <= params.safety_distance_m):
            centres = np.broadcast_to(obstacles[k, :2], (n_p + 1, 2)).copy()
            threats.append(
                Threat(
                    ThreatKind.OBSTACLE,
                    int(k),
                    centres,
                    float(obstacles[k, 2] + own_r + params.threat_margin_m),
                    float(clearance[k]),
                )
            )
    if other_positions.shape[0]:
        clearance = np.linalg.norm(other_positions - own_position, axis=1) - 2.0 * own_r
        close = np.flatnonzero(clearance <= params.safety_distance_m)
        predicted = predict_aircraft(
            other_positions[close], other_velocities[close], n_p, params.sample_period_s
        )
        radius = 2.0 * own_r + params.threat_margin_m
        for row, m in enumerate(close):
            threats.append(
                Threat(ThreatKind.AIRCRAFT, int(m), predicted[row], radius, float(clearance[m]))
            )
    threats.sort(key=lambda t: t.clearance)
    return threats[: params.max_threats]


def collision_halfplanes(own_position: FloatArray, threat: Threat) -> tuple[FloatArray, FloatArray]:
    """r1 of eqs. 24-25/28 at every step: normals (n_p + 1, 2) and offsets (n_p + 1,)."""
    offset = threat.centres - own_position[None, :]
    norm = np.linalg.norm(offset, axis=1, keepdims=True)
    # A threat centre on top of the vehicle has no direction: push along +x (defined, rare).
    normal = np.where(norm > 1e-9, offset / np.maximum(norm, 1e-9), np.array([1.0, 0.0]))
    bound = np.einsum("pi,pi->p", normal, threat.centres) - threat.radius
    return normal, bound


def lookahead_halfplanes(
    lookahead_point: FloatArray,
    own_heading: float,
    desired_heading: float,
    threat: Threat,
    params: GuidanceParams,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """r2 of eqs. 26-27/29 at every step: normals (n_p + 1, 2), offsets and the activation
    Lambda (n_p + 1,); inactive where P* lies inside the inflated circle (no tangent exists) or
    the threat is not within the activation angle of the heading."""
    offset = threat.centres - lookahead_point[None, :]
    distance = np.linalg.norm(offset, axis=1)
    outside = distance > threat.radius
    beta = np.arctan2(offset[:, 1], offset[:, 0])
    phi = np.arcsin(np.clip(threat.radius / np.maximum(distance, 1e-9), 0.0, 1.0))
    theta_ccw = beta + phi  # phi''
    theta_cw = beta - phi  # phi'
    pick_ccw = np.abs(wrap_angle(theta_ccw - desired_heading)) <= np.abs(
        wrap_angle(theta_cw - desired_heading)
    )
    theta = np.where(pick_ccw, theta_ccw, theta_cw)
    normal = np.column_stack((np.sin(theta), -np.cos(theta)))
    # Orient the normal towards the threat centre: the admissible side is the other one.
    side = np.sign(np.einsum("pi,pi->p", normal, offset))
    normal = normal * np.where(side == 0.0, 1.0, side)[:, None]
    bound = normal @ lookahead_point
    active = outside & (np.abs(wrap_angle(beta - own_heading)) <= params.lookahead_activation_rad)
    return normal, bound, np.asarray(active)
