"""Swarm metrics: what the paper measures (d_mean, eq. 30; packing density, eq. 31) and the
common swarm measures (safety, order, union, connectivity, clearance). Pure numpy."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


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
