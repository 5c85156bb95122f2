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

Departure from the paper: a neighbour's state is a timed measurement, not the truth. The
caller predicts it to now along its last velocity; what it may have done since it was measured
is grown into its circle (`uncertainty_growth`) as a band the MPC keeps clear of while it can
(`Threat.band`): the older the state, the more room. A peer gone silent stays a static threat,
grown alike, until its table forgets it.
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
    """Row of the obstacle, or of the aircraft among the others the caller passed (the lost
    peers' rows after them)."""
    centres: FloatArray
    """(n_p + 1, 2) predicted centre at steps 0..n_p (constant for an obstacle)."""
    radius: float
    """Inflated radius R = r_threat + r_own + margin the vehicle's centre must stay outside
    (an aircraft's grown by the age of its state)."""
    clearance: float
    """Current edge-to-edge distance |P - C| - r_threat - r_own (eq. 23), less the growth."""
    band: float = 0.0
    """Of the radius, the part that is uncertainty, not body (an aircraft's growth): the MPC
    prices it below a body's (`agent.guidance.mpc.BAND_SLACK_SHARE`)."""


def predict_aircraft(
    positions: FloatArray, velocities: FloatArray, steps: int, dt: float
) -> FloatArray:
    """Constant speed and heading prediction: (M, steps + 1, 2) centres for steps 0..steps."""
    k = np.arange(steps + 1, dtype=np.float64)
    return positions[:, None, :] + k[None, :, None] * dt * velocities[:, None, :]


def peer_accel_bound(params: GuidanceParams) -> float:
    """The acceleration a peer is taken to stray from its straight track with, m/s^2: its
    guidance's bound across its path (every vehicle flies the mission's limits). A vehicle of
    the mesh holds its speed near the cruise and leaves its predicted track by turning: at 30 %
    loss and 1 s latency (s2_n10, seed 1) 99 % of the prediction errors measured stayed within
    this bound's a age^2 / 2 at every age, none beyond 1.6 times it. The hard worst case (along
    and across at once, 11 m/s^2 by default) keeps more room than was ever needed: flown
    with it (before the band was priced softer, `agent.guidance.mpc.BAND_SLACK_SHARE`) that
    seed took 255 s instead of 218 s and came within 0.65 m of an obstacle instead of 2.0 m."""
    return max(-params.accel_normal_min_mps2, params.accel_normal_max_mps2)


def uncertainty_cap(params: GuidanceParams) -> float:
    """The most a peer's circle is grown: d_bar - 2 r - d_safety (15 m by default), so that
    uncertainty alone never makes a neighbour at the mesh's spacing a threat."""
    return max(
        params.desired_distance_m - 2.0 * params.aircraft_radius_m - params.safety_distance_m,
        0.0,
    )


def uncertainty_growth(age_s: FloatArray, params: GuidanceParams) -> FloatArray:
    """Metres a peer may be from where its state of `age_s` seconds ago predicts it (constant
    velocity): with its acceleration bounded by a (`peer_accel_bound`) it strays at most
    a age^2 / 2, capped (`uncertainty_cap`). A state from this tick has grown nothing."""
    age = np.maximum(np.asarray(age_s, dtype=np.float64), 0.0)
    grown = 0.5 * peer_accel_bound(params) * age * age
    return np.asarray(np.minimum(grown, uncertainty_cap(params)))


def threat_set(
    own_position: FloatArray,
    other_positions: FloatArray,
    other_velocities: FloatArray,
    obstacles: FloatArray,
    params: GuidanceParams,
    other_ages: FloatArray | None = None,
    lost: FloatArray | None = None,
) -> list[Threat]:
    """O_i of eq. 23, nearest first, at most params.max_threats long (with room for the nearest
    of each kind, `_keeping_each_kind`).

    other_positions/velocities: (M, 2) of the other aircraft, predicted to now; obstacles:
    (K, 3) rows (x, y, r). other_ages: (M,) seconds since each one's state was measured (None:
    all fresh); lost: (G, 3) rows (x, y, age) of peers gone silent, static threats, indexed
    M.. after the others. An aircraft's circle and clearance count its `uncertainty_growth`.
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
    m_others = other_positions.shape[0]
    centres = other_positions
    velocities = other_velocities
    ages = np.zeros(m_others) if other_ages is None else np.asarray(other_ages, np.float64)
    if lost is not None and lost.shape[0]:
        # A lost peer is where it was last predicted, still: its autopilot holds it.
        centres = np.vstack((centres, lost[:, :2]))
        velocities = np.vstack((velocities, np.zeros((lost.shape[0], 2))))
        ages = np.concatenate((ages, lost[:, 2]))
    if centres.shape[0]:
        growth = uncertainty_growth(ages, params)
        clearance = np.linalg.norm(centres - own_position, axis=1) - 2.0 * own_r - growth
        close = np.flatnonzero(clearance <= params.safety_distance_m)
        predicted = predict_aircraft(centres[close], velocities[close], n_p, params.sample_period_s)
        base = 2.0 * own_r + params.threat_margin_m
        for row, m in enumerate(close):
            band = float(growth[m])
            threat = Threat(
                ThreatKind.AIRCRAFT, int(m), predicted[row], base + band, float(clearance[m]), band
            )
            threats.append(threat)
    threats.sort(key=lambda t: t.clearance)
    return _keeping_each_kind(threats, params.max_threats)


def _keeping_each_kind(threats: list[Threat], limit: int) -> list[Threat]:
    """The `limit` nearest threats, but never all of one kind while the other is near: the
    nearest obstacle keeps a place among crowding aircraft (grown by their age, say, with the
    swarm lost in a partition), and the nearest aircraft among obstacles (a narrow passage)."""
    chosen = threats[:limit]
    if limit < 2:
        return chosen
    for kind in (ThreatKind.OBSTACLE, ThreatKind.AIRCRAFT):
        if any(t.kind is kind for t in chosen):
            continue
        nearest = next((t for t in threats if t.kind is kind), None)
        if nearest is not None:
            chosen = sorted([*chosen[: limit - 1], nearest], key=lambda t: t.clearance)
    return chosen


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
