"""The obstacle safety layer: the last word on every velocity setpoint (a departure from the
paper, see the README's "How the paper became code").

The MPC keeps obstacles out through soft constraints (an exact penalty), and its minimum speed
keeps the vehicle moving; when a wall, the speed floor and the acceleration bounds cannot all
hold, the solver buys feasibility with obstacle slack. This layer never does. For each obstacle
it bounds the setpoint's speed towards it so that the vehicle, after the time it takes to answer
(the actuation delay and its velocity lag, during which it keeps closing at what it flies now),
can still brake to a hover at its real deceleration before its disc touches the obstacle plus a
small buffer. A multicopter may stop: the minimum speed is a preference given up here, never
the clearance. The setpoint sent is the one nearest the MPC's that meets every bound (a
two-dimensional projection onto half-planes); it differs only when a bound is met.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np
from numpy.typing import NDArray

from agent.guidance.params import GuidanceParams

FloatArray = NDArray[np.float64]

SAFETY_BUFFER_M = 1.0
"""Clearance the layer keeps in hand beyond the aircraft's disc touching the obstacle."""
BRAKE_SHARE = 1.0 / math.sqrt(2.0)
"""Share of the vehicle's acceleration the layer counts on for braking. An autopilot spends
its acceleration along the whole velocity error, so a setpoint that also swerves brakes less;
an overriding setpoint keeps its sideways error no larger than its braking one (within 45 deg
of the obstacle's normal), which leaves at least this share for the brake."""
RETREAT_MAX_MPS = 1.0
"""Fastest the layer backs a vehicle out of its buffer: gently, it is already close."""
_FEASIBLE_TOL = 1e-9


@dataclass(frozen=True)
class StoppingModel:
    """How a vehicle answers a setpoint, as the safety layer bounds it."""

    brake_mps2: float
    """Deceleration the vehicle makes when told to stop."""
    lag_s: float
    """Its velocity loop's lag: it keeps closing at its current speed about this long."""
    delay_s: float
    """From the state measured to the setpoint acting."""
    period_s: float
    """How long a setpoint is held before the next one (or the autopilot's stop, when the link
    to it is lost: `setpoint_hold_s`)."""

    @classmethod
    def from_params(cls, params: GuidanceParams) -> StoppingModel:
        brake = min(-params.accel_tangential_min_mps2, params.accel_tangential_max_mps2)
        return cls(
            BRAKE_SHARE * brake,
            params.velocity_lag_s,
            params.actuation_delay_s,
            max(params.sample_period_s, params.setpoint_hold_s),
        )

    @property
    def response_s(self) -> float:
        """How long a new setpoint's speed is flown before a stop that follows it bites."""
        return self.period_s + self.lag_s

    def closing_speed_limits(self, clearance_m: FloatArray) -> FloatArray:
        """Highest speed towards each obstacle `clearance_m` away (after the vehicle's own
        answer time) from which it can still stop short: w T + w^2 / (2 a) <= clearance.
        Negative clearance (already too close) asks for a retreat, at clearance / T, which
        joins the stopping bound smoothly at 0."""
        t, a = self.response_s, self.brake_mps2
        clearance = np.asarray(clearance_m, dtype=np.float64)
        stopping = a * (-t + np.sqrt(t * t + 2.0 * np.maximum(clearance, 0.0) / a))
        retreat = np.maximum(clearance / t, -RETREAT_MAX_MPS)
        return np.asarray(np.where(clearance <= 0.0, retreat, stopping), dtype=np.float64)

    def clearance_after_answer(
        self, clearance_m: FloatArray, closing_mps: FloatArray
    ) -> FloatArray:
        """Clearance left once the vehicle has flown its current velocity for its answer time."""
        return np.asarray(clearance_m - np.maximum(closing_mps, 0.0) * (self.delay_s + self.lag_s))


@dataclass(frozen=True)
class SafeSetpoint:
    velocity: FloatArray
    """(2,) the setpoint to send."""
    overridden: bool
    """The MPC's setpoint broke a bound and was replaced."""
    obstacle: int
    """The obstacle whose bound bit hardest (-1: none)."""


def obstacle_bounds(
    position: FloatArray,
    velocity: FloatArray,
    obstacles: FloatArray,
    aircraft_radius_m: float,
    model: StoppingModel,
    peer_velocities: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Half-planes normal . w <= bound on the setpoint w, one per body (rows x, y, radius):
    (K, 2), (K,). The normal points from the vehicle to the body's centre.

    `peer_velocities` (K, 2), NaN rows for still bodies (None: all still): a row with a
    velocity is a peer that runs this same law, and the two share the braking. Their closing
    speed is held to the one from which both, braking at once, stop short of each other; each
    takes half of the change of closing speed that needs (as reciprocal collision avoidance
    splits it), so two vehicles closing head-on at 8 m/s each slow to half the limit, and a
    peer flying along at the vehicle's own velocity asks for nothing, however close."""
    offset = obstacles[:, :2] - position[None, :]
    distance = np.linalg.norm(offset, axis=1)
    normals = offset / np.maximum(distance, 1e-9)[:, None]
    clearance = distance - obstacles[:, 2] - aircraft_radius_m - SAFETY_BUFFER_M
    own = normals @ velocity
    if peer_velocities is None:
        peer_velocities = np.full((obstacles.shape[0], 2), np.nan)
    moving = np.isfinite(peer_velocities[:, 0])
    still = ~moving
    bounds = np.empty(obstacles.shape[0])
    bounds[still] = model.closing_speed_limits(
        model.clearance_after_answer(clearance[still], own[still])
    )
    if moving.any():
        theirs = np.einsum("ki,ki->k", normals[moving], peer_velocities[moving])
        pair = dataclasses.replace(model, brake_mps2=2.0 * model.brake_mps2)
        left = pair.clearance_after_answer(clearance[moving], own[moving] - theirs)
        bounds[moving] = 0.5 * (pair.closing_speed_limits(left) + own[moving] + theirs)
    return normals, bounds


def nearest_in_halfplanes(point: FloatArray, normals: FloatArray, bounds: FloatArray) -> FloatArray:
    """The point nearest `point` with normals . w <= bounds, by enumerating the candidates of a
    two-dimensional projection (the point, its projection on each line, each pair of lines'
    crossing); None of them feasible (bounds that contradict, e.g. squeezed between two
    obstacles) gives the candidate breaking them least."""
    candidates: list[FloatArray] = [point]
    for n, b in zip(normals, bounds, strict=True):
        candidates.append(np.asarray(point - (float(n @ point) - b) * n, dtype=np.float64))
    for i, j in combinations(range(normals.shape[0]), 2):
        matrix = normals[[i, j]]
        if abs(float(np.linalg.det(matrix))) > 1e-9:
            candidates.append(np.asarray(np.linalg.solve(matrix, bounds[[i, j]]), dtype=np.float64))
    stacked = np.array(candidates)
    excess = np.max(stacked @ normals.T - bounds[None, :], axis=1)
    feasible = excess <= _FEASIBLE_TOL
    if feasible.any():
        distance = np.where(feasible, np.linalg.norm(stacked - point[None, :], axis=1), np.inf)
        return np.asarray(stacked[int(np.argmin(distance))])
    return np.asarray(stacked[int(np.argmin(excess))])


def safe_setpoint(
    position: FloatArray,
    velocity: FloatArray,
    setpoint: FloatArray,
    obstacles: FloatArray,
    aircraft_radius_m: float,
    model: StoppingModel,
    peer_velocities: FloatArray | None = None,
) -> SafeSetpoint:
    """The setpoint nearest `setpoint` (2,) from which the vehicle at `position` flying
    `velocity` can stop short of every body (rows x, y, radius; peers flying, with their
    velocities, as in `obstacle_bounds`)."""
    setpoint = np.asarray(setpoint, dtype=np.float64)
    if obstacles.shape[0] == 0:
        return SafeSetpoint(setpoint, False, -1)
    normals, bounds = obstacle_bounds(
        position, velocity, obstacles, aircraft_radius_m, model, peer_velocities
    )
    excess = normals @ setpoint - bounds
    if float(excess.max()) <= _FEASIBLE_TOL:
        return SafeSetpoint(setpoint, False, -1)
    hardest = int(np.argmax(excess))
    # Only obstacles near enough to bind can shape the answer; keeps the enumeration small.
    near = np.flatnonzero(bounds < float(np.linalg.norm(setpoint)) + 1.0)
    safe = nearest_in_halfplanes(setpoint, normals[near], bounds[near])
    braking = _brake_first(safe, velocity, normals[hardest])
    if float(np.max(normals @ braking - bounds)) <= _FEASIBLE_TOL:
        safe = braking
    elif float(np.max(normals @ safe - bounds)) > _FEASIBLE_TOL:
        safe = nearest_in_halfplanes(setpoint, normals, bounds)
    return SafeSetpoint(safe, True, hardest)


def _brake_first(setpoint: FloatArray, velocity: FloatArray, normal: FloatArray) -> FloatArray:
    """`setpoint` with its error from `velocity` across `normal` cut to no more than its
    braking error along it (see BRAKE_SHARE)."""
    error = setpoint - velocity
    along = float(normal @ error)
    if along >= 0.0:
        return setpoint
    across_dir = np.array([-normal[1], normal[0]])
    across = float(across_dir @ error)
    across = math.copysign(min(abs(across), -along), across)
    return np.asarray(velocity + along * normal + across * across_dir)
