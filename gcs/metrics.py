"""Swarm metrics: what the paper measures (d_mean, eq. 30; packing density, eq. 31), the
common swarm measures (safety, order, union, connectivity, clearance) and how smoothly the
vehicles were commanded and flew (`smoothness`). Pure numpy."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TypedDict

import numpy as np
import shapely
from numpy.typing import NDArray

from agent.guidance.geometry import COURSE_MIN_SPEED_MPS, unit, wrap_angle
from agent.guidance.params import GuidanceParams

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def pairwise_distances(positions: FloatArray) -> FloatArray:
    """(..., N, 2) positions -> (..., N, N) centre distances."""
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    return np.asarray(np.hypot(diff[..., 0], diff[..., 1]), dtype=np.float64)


@functools.cache
def pair_rows(n: int) -> tuple[IntArray, IntArray]:
    """Rows (i, j) of the pairs i < j of n vehicles, row-major; cached, as a live run asks for
    the same n a thousand times a second (read-only arrays)."""
    i, j = (np.asarray(a, dtype=np.int64) for a in np.triu_indices(n, k=1))
    i.flags.writeable = j.flags.writeable = False
    return i, j


def pair_distances(positions: FloatArray) -> FloatArray:
    """(..., N, 2) positions -> (..., N(N-1)/2) centre distances of the pairs of `pair_rows`:
    half the work of `pairwise_distances`."""
    i, j = pair_rows(positions.shape[-2])
    diff = positions[..., i, :] - positions[..., j, :]
    return np.asarray(np.hypot(diff[..., 0], diff[..., 1]), dtype=np.float64)


def obstacle_clearances(
    positions: FloatArray, obstacles: FloatArray, aircraft_radius: float
) -> FloatArray:
    """(..., N, K) centre distance minus obstacle radius minus aircraft radius, for positions of
    shape (..., N, 2)."""
    centre = np.linalg.norm(positions[..., :, None, :] - obstacles[:, :2], axis=-1)
    return np.asarray(centre - obstacles[:, 2] - aircraft_radius, dtype=np.float64)


def order_parameter(headings: FloatArray) -> float:
    """Mean pairwise cosine of the headings: 1 all aligned, about 0 disordered."""
    n = headings.shape[0]
    if n < 2:
        return 1.0
    unit = np.column_stack((np.cos(headings), np.sin(headings)))
    total = unit.sum(axis=0)
    return float((total @ total - n) / (n * (n - 1)))


def union_measure(n_subswarms: int, n: int) -> float:
    """1 - (components - 1) / (N - 1): 1 for one connected swarm, 0 when every vehicle is alone."""
    if n < 2:
        return 1.0
    return 1.0 - (n_subswarms - 1) / (n - 1)


def algebraic_connectivity(n: int, arcs: IntArray) -> float:
    """Second-smallest Laplacian eigenvalue of the visible DTG, over N (1 for a complete graph)."""
    if n < 2:
        return 1.0
    laplacian = np.zeros((n, n))
    laplacian[arcs[:, 0], arcs[:, 1]] = -1.0
    laplacian[arcs[:, 1], arcs[:, 0]] = -1.0
    laplacian[np.diag_indices(n)] = -laplacian.sum(axis=1)
    eigenvalues = np.linalg.eigvalsh(laplacian)
    return float(max(eigenvalues[1], 0.0) / n)


def packing_density(positions: FloatArray, desired_distance: float) -> float:
    """Eq. 31: N pi d_bar^2 / (4 A_c), A_c the area of the union of the discs of diameter d_bar."""
    radius = 0.5 * desired_distance
    discs = shapely.buffer(shapely.points(positions), radius, quad_segs=32)
    union_area = float(shapely.union_all(discs).area)
    # Buffered polygons fall short of true discs; divide by the polygon disc area so that
    # non-overlapping discs give exactly 1.
    disc_area = float(shapely.buffer(shapely.Point(0.0, 0.0), radius, quad_segs=32).area)
    return float(positions.shape[0] * disc_area / union_area)


# ---------------------------------------------------------------------------------------------
# Smoothness: how the vehicles were commanded and how they flew

SIGN_DEADBAND = 0.05
"""A sign change of a command is two consecutive ticks of opposite signs, each beyond this in
magnitude (rad/s for u_psi, m/s^2 for u_V): a tick-to-tick flip, not noise about zero nor a
slow swing through it. It is how issue 11 measured the chatter (its table reproduces with it)."""
AT_LIMIT_TOLERANCE = 0.01
"""A command within this share of its bound counts as at the bound (the QP's bounds are met to
solver accuracy, not exactly)."""
SPEED_FLOOR_MPS = 0.5
"""The speed u_psi is divided by at least (eq. 22, `output_postprocessing`'s speed_floor): its
limit is the lateral bound over max(V, this)."""
MIN_STRAIGHT_M = 1.0
"""A vehicle that ended closer than this to where it started has no path ratio."""


@dataclass(frozen=True)
class CommandLimits:
    """The bounds the guidance holds its command to (eq. 19, the MPC's first move along and across
    the heading): u_V within [along_min, along_max]; u_psi max(V, SPEED_FLOOR_MPS) within
    [across_min, across_max] (eq. 22). Each a scalar, or (N,) one per vehicle (live runs: each
    agent's vehicle model)."""

    along_min_mps2: float | FloatArray
    along_max_mps2: float | FloatArray
    across_min_mps2: float | FloatArray
    across_max_mps2: float | FloatArray

    @classmethod
    def of(cls, params: GuidanceParams, accel_cap_mps2: float = math.inf) -> CommandLimits:
        """The bounds of the guidance parameters an agent flew by, each within +-accel_cap_mps2
        (a live agent's vehicle model: `agent.vehicle.tuned_for` holds every bound within the
        vehicle's acceleration, and the agent publishes the bound along the path it flew as
        `accel_max_mps2`)."""
        return cls(
            max(params.accel_tangential_min_mps2, -accel_cap_mps2),
            min(params.accel_tangential_max_mps2, accel_cap_mps2),
            max(params.accel_normal_min_mps2, -accel_cap_mps2),
            min(params.accel_normal_max_mps2, accel_cap_mps2),
        )

    @classmethod
    def stacked(cls, rows: Sequence[CommandLimits]) -> CommandLimits:
        """One vehicle's bounds per row."""

        def column(name: str) -> FloatArray:
            return np.array([getattr(r, name) for r in rows], dtype=np.float64).reshape(-1)

        return cls(
            column("along_min_mps2"), column("along_max_mps2"),
            column("across_min_mps2"), column("across_max_mps2"),
        )  # fmt: skip


class Smoothness(TypedDict):
    """How smoothly a run's vehicles were commanded and flew (`smoothness`); the `smoothness`
    block of a run in summary.json. None where the run has nothing to measure it on."""

    vehicle_minutes: float
    """Vehicle time with a command, the exposure the rates below are per."""
    u_psi_sign_changes_per_min: float | None
    """Sign changes (`SIGN_DEADBAND`) of the turn-rate command u_psi per vehicle-minute."""
    u_v_sign_changes_per_min: float | None
    """Sign changes of the speed command u_V (acceleration along the path) per vehicle-minute."""
    u_psi_sign_changes_per_min_quiet: float | None
    """The same for u_psi while no threat is constrained (nothing to avoid)..."""
    u_v_sign_changes_per_min_quiet: float | None
    """...and for u_V."""
    avoidance_share: float | None
    """Share of vehicle-ticks with at least one threat constrained in the MPC (avoiding)."""
    u_psi_at_limit_share: float | None
    """Share of vehicle-ticks with u_psi at +-its limit (the lateral bound over the speed)."""
    u_v_at_limit_share: float | None
    """Share of vehicle-ticks with u_V at its bounds."""
    turn_rate_rms_rps: float | None
    """RMS of the turn rate flown (the velocity's direction), while faster than
    COURSE_MIN_SPEED_MPS."""
    accel_along_rms_mps2: float | None
    """RMS of the acceleration flown along the path (the velocity's change along it)..."""
    accel_across_rms_mps2: float | None
    """...and across it, while faster than COURSE_MIN_SPEED_MPS."""
    path_ratio_mean: float | None
    """Path length over the straight line from start to final position, mean over vehicles..."""
    path_ratio_max: float | None
    """...and the largest."""
    energy_mean_m2ps3: float | None
    """Integral of the squared acceleration flown, per vehicle, mean over vehicles."""


def smoothness(
    times: FloatArray,
    positions: FloatArray,
    velocities: FloatArray,
    u_speed: FloatArray,
    u_heading: FloatArray,
    limits: CommandLimits,
    avoiding: BoolArray | None = None,
) -> Smoothness:
    """The smoothness of a run from its ticks: times (T,), positions and velocities flown
    (T, N, 2), the commands u_V and u_psi (T, N; NaN where none was flown) and whether each
    vehicle was avoiding (T, N: a threat constrained; None: never).

    Commands are counted per tick: shares of the vehicle-ticks with a command, sign changes
    (SIGN_DEADBAND) between consecutive ones per minute of the time between them. The flight is
    measured per interval between ticks: the acceleration is the change of
    velocity over the interval, split along and across the interval's mean velocity, the turn
    rate the change of the velocity's direction; an interval with a missing velocity counts for
    nothing, one slower than COURSE_MIN_SPEED_MPS at either end only for the energy."""
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    n_ticks = t.size
    pos = np.asarray(positions, dtype=np.float64)
    n = pos.shape[1]
    pos = pos.reshape(n_ticks, n, 2)
    vel = np.asarray(velocities, dtype=np.float64).reshape(n_ticks, n, 2)
    u_v = np.asarray(u_speed, dtype=np.float64).reshape(n_ticks, n)
    u_psi = np.asarray(u_heading, dtype=np.float64).reshape(n_ticks, n)
    avoid = (
        np.zeros((n_ticks, n), dtype=np.bool_)
        if avoiding is None
        else np.asarray(avoiding, dtype=np.bool_).reshape(n_ticks, n)
    )
    dt = np.diff(t)[:, None] * np.ones((1, n))  # (T-1, N)
    step = np.isfinite(dt) & (dt > 0.0)
    commanded = np.isfinite(u_v) & np.isfinite(u_psi)
    exposure = step & commanded[1:] & commanded[:-1]
    quiet = exposure & ~avoid[1:] & ~avoid[:-1]
    minutes = float(np.sum(dt, where=exposure)) / 60.0
    quiet_minutes = float(np.sum(dt, where=quiet)) / 60.0

    def per_minute(flips: BoolArray, where: BoolArray, span: float) -> float | None:
        return float(np.count_nonzero(flips & where)) / span if span > 0.0 else None

    flips_psi, flips_v = _sign_flips(u_psi), _sign_flips(u_v)

    speed = np.linalg.norm(vel, axis=-1)
    across_cmd = u_psi * np.maximum(speed, SPEED_FLOOR_MPS)
    at_psi = _at_bounds(across_cmd, limits.across_min_mps2, limits.across_max_mps2)
    at_v = _at_bounds(u_v, limits.along_min_mps2, limits.along_max_mps2)
    psi_ticks = commanded & np.isfinite(speed)

    flown = step & np.all(np.isfinite(vel[1:]) & np.isfinite(vel[:-1]), axis=-1)
    safe_dt = np.where(flown, dt, 1.0)
    accel = np.where(flown[..., None], (vel[1:] - vel[:-1]) / safe_dt[..., None], 0.0)
    moving = flown & (speed[1:] >= COURSE_MIN_SPEED_MPS) & (speed[:-1] >= COURSE_MIN_SPEED_MPS)
    course = np.arctan2(vel[..., 1], vel[..., 0])
    turn = np.where(moving, wrap_angle(course[1:] - course[:-1]) / safe_dt, 0.0)
    direction = unit(vel[1:] + vel[:-1], np.zeros(2))  # of the interval's mean velocity
    along = np.einsum("tni,tni->tn", accel, direction)
    across = direction[..., 0] * accel[..., 1] - direction[..., 1] * accel[..., 0]
    energy = np.sum(np.sum(accel * accel, axis=-1) * dt, axis=0, where=flown)  # (N,)
    flew = np.any(flown, axis=0)

    ratios = _path_ratios(pos)
    return {
        "vehicle_minutes": minutes,
        "u_psi_sign_changes_per_min": per_minute(flips_psi, exposure, minutes),
        "u_v_sign_changes_per_min": per_minute(flips_v, exposure, minutes),
        "u_psi_sign_changes_per_min_quiet": per_minute(flips_psi, quiet, quiet_minutes),
        "u_v_sign_changes_per_min_quiet": per_minute(flips_v, quiet, quiet_minutes),
        "avoidance_share": _share(avoid & commanded, commanded),
        "u_psi_at_limit_share": _share(at_psi & psi_ticks, psi_ticks),
        "u_v_at_limit_share": _share(at_v & commanded, commanded),
        "turn_rate_rms_rps": _rms(turn, dt, moving),
        "accel_along_rms_mps2": _rms(along, dt, moving),
        "accel_across_rms_mps2": _rms(across, dt, moving),
        "path_ratio_mean": float(ratios.mean()) if ratios.size else None,
        "path_ratio_max": float(ratios.max()) if ratios.size else None,
        "energy_mean_m2ps3": float(energy[flew].mean()) if flew.any() else None,
    }


def _sign_flips(command: FloatArray) -> BoolArray:
    """(T-1, N): whether the command went from beyond -SIGN_DEADBAND at tick k to beyond
    +SIGN_DEADBAND at tick k + 1, or back."""
    value = np.nan_to_num(command)  # no command: no sign
    sign = np.where(np.abs(value) > SIGN_DEADBAND, np.sign(value), 0.0)
    return np.asarray(sign[1:] * sign[:-1] < 0.0, dtype=np.bool_)


def _at_bounds(value: FloatArray, low: float | FloatArray, high: float | FloatArray) -> BoolArray:
    """Where `value` (T, N) is within AT_LIMIT_TOLERANCE of its bound `low` (< 0) or `high`."""
    if value.size == 0:  # no tick flown: per-vehicle bounds have nothing to broadcast onto
        return np.zeros(value.shape, dtype=np.bool_)
    keep = 1.0 - AT_LIMIT_TOLERANCE
    return np.asarray(
        (value >= keep * np.asarray(high)) | (value <= keep * np.asarray(low)), dtype=np.bool_
    )


def _share(hits: BoolArray, of: BoolArray) -> float | None:
    total = int(np.count_nonzero(of))
    return float(np.count_nonzero(hits)) / total if total else None


def _rms(values: FloatArray, dt: FloatArray, where: BoolArray) -> float | None:
    """Time-weighted RMS of the intervals `where`."""
    span = float(np.sum(dt, where=where))
    if span <= 0.0:
        return None
    return math.sqrt(float(np.sum(values * values * dt, where=where)) / span)


def _path_ratios(positions: FloatArray) -> FloatArray:
    """Each vehicle's path length (through its known positions) over the straight line from its
    first to its last, for the vehicles that ended at least MIN_STRAIGHT_M from their start."""
    out = []
    for track in positions.transpose(1, 0, 2):
        known = track[np.all(np.isfinite(track), axis=1)]
        if known.shape[0] < 2:
            continue
        straight = float(np.linalg.norm(known[-1] - known[0]))
        if straight >= MIN_STRAIGHT_M:
            out.append(float(np.sum(np.linalg.norm(np.diff(known, axis=0), axis=1))) / straight)
    return np.array(out, dtype=np.float64)


@dataclass
class RunMetrics:
    """Accumulates per-tick measures over a run."""

    aircraft_radius: float
    collided_pairs: set[tuple[int, int]] = field(default_factory=set)
    obstacle_hits: set[tuple[int, int]] = field(default_factory=set)
    min_separation_m: float = math.inf
    min_obstacle_clearance_m: float = math.inf
    max_subswarms: int = 0
    ticks: int = 0
    unsafe_pair_fraction_sum: float = 0.0
    order_sum: float = 0.0
    union_sum: float = 0.0
    connectivity_sum: float = 0.0
    d_mean_series: list[tuple[float, float]] = field(default_factory=list)
    flight: list[tuple[float, FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]] = field(
        default_factory=list
    )
    """Per tick (time, positions, velocities, u_V, u_psi, avoiding), for `smoothness`."""

    def observe_positions(self, positions: FloatArray, obstacles: FloatArray) -> None:
        """Separation and clearance of (N, 2) positions, or of (S, N, 2) sub-step positions;
        call at every physics sub-step so no contact slips by."""
        trace = positions.reshape(-1, *positions.shape[-2:])
        n = trace.shape[1]
        if n >= 2:
            pair_distance = pair_distances(trace)  # (S, pairs)
            self.min_separation_m = min(self.min_separation_m, float(pair_distance.min()))
            rows_i, rows_j = pair_rows(n)
            for k in np.flatnonzero((pair_distance < 2.0 * self.aircraft_radius).any(axis=0)):
                self.collided_pairs.add((int(rows_i[k]), int(rows_j[k])))
        if obstacles.shape[0]:
            clearance = obstacle_clearances(trace, obstacles, self.aircraft_radius).min(axis=0)
            self.min_obstacle_clearance_m = min(
                self.min_obstacle_clearance_m, float(clearance.min())
            )
            for i, k in zip(*np.nonzero(clearance < 0.0), strict=True):
                self.obstacle_hits.add((int(i), int(k)))

    def observe_tick(
        self,
        time_s: float,
        positions: FloatArray,
        headings: FloatArray,
        visible_arcs: IntArray,
        n_subswarms: int,
        d_mean: float,
    ) -> None:
        n = positions.shape[0]
        self.ticks += 1
        self.max_subswarms = max(self.max_subswarms, n_subswarms)
        if n >= 2:
            distance = pair_distances(positions)
            self.unsafe_pair_fraction_sum += float(np.mean(distance < 2.0 * self.aircraft_radius))
        self.order_sum += order_parameter(headings)
        self.union_sum += union_measure(n_subswarms, n)
        self.connectivity_sum += algebraic_connectivity(n, visible_arcs)
        self.d_mean_series.append((time_s, d_mean))

    def observe_flight(
        self,
        time_s: float,
        positions: FloatArray,
        velocities: FloatArray,
        u_speed: FloatArray,
        u_heading: FloatArray,
        avoiding: BoolArray,
    ) -> None:
        """One tick of every vehicle's flight, rows in a fixed order: (N, 2) positions and
        velocities flown, (N,) commands (NaN where none was flown) and whether each vehicle
        was avoiding (a threat constrained in its MPC)."""
        self.flight.append(
            (
                float(time_s),
                np.array(positions, dtype=np.float64),
                np.array(velocities, dtype=np.float64),
                np.array(u_speed, dtype=np.float64),
                np.array(u_heading, dtype=np.float64),
                np.array(avoiding, dtype=np.bool_),
            )
        )

    def smoothness(self, limits: CommandLimits) -> Smoothness:
        """`smoothness` of the ticks observed so far."""
        if not self.flight:
            return smoothness(
                np.zeros(0), np.zeros((0, 0, 2)), np.zeros((0, 0, 2)), np.zeros((0, 0)),
                np.zeros((0, 0)), limits,
            )  # fmt: skip
        times, positions, velocities, u_speed, u_heading, avoiding = zip(*self.flight, strict=True)
        return smoothness(
            np.array(times), np.stack(positions), np.stack(velocities), np.stack(u_speed),
            np.stack(u_heading), limits, np.stack(avoiding),
        )  # fmt: skip

    def d_mean_over_last(self, window_s: float) -> float:
        """Mean of d_mean over the last window_s seconds of the run (NaN samples skipped)."""
        if not self.d_mean_series:
            return math.nan
        series = np.array(self.d_mean_series)
        recent = series[series[:, 0] >= series[-1, 0] - window_s, 1]
        recent = recent[np.isfinite(recent)]
        return float(recent.mean()) if recent.size else math.nan

    def averages(self) -> dict[str, float]:
        ticks = max(self.ticks, 1)
        return {
            "safety": 1.0 - self.unsafe_pair_fraction_sum / ticks,
            "order": self.order_sum / ticks,
            "union": self.union_sum / ticks,
            "connectivity": self.connectivity_sum / ticks,
        }
