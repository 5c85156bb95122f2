"""Swarm metrics (gcs/metrics.py): packing density (eq. 31), order, union, algebraic
connectivity, clearance and the per-run accumulator."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.metrics import (
    RunMetrics,
    algebraic_connectivity,
    obstacle_clearances,
    order_parameter,
    packing_density,
    pair_distances,
    pair_rows,
    pairwise_distances,
    union_measure,
)

D_BAR = 40.0


# ---------------------------------------------------------------- packing density


@pytest.mark.parametrize("n", [1, 2, 5, 12])
def test_packing_density_is_one_for_non_overlapping_discs(n: int) -> None:
    positions = np.column_stack((np.arange(n) * (D_BAR + 1.0), np.zeros(n)))
    assert packing_density(positions, D_BAR) == pytest.approx(1.0, abs=1e-9)


def test_packing_density_of_touching_discs_is_one() -> None:
    positions = np.array([[0.0, 0.0], [D_BAR, 0.0], [D_BAR / 2, D_BAR * math.sqrt(3) / 2]])
    assert packing_density(positions, D_BAR) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("spacing_fraction", [0.0, 0.25, 0.5, 0.9])
def test_packing_density_exceeds_one_for_overlapping_discs(spacing_fraction: float) -> None:
    positions = np.array([[0.0, 0.0], [spacing_fraction * D_BAR, 0.0]])
    density = packing_density(positions, D_BAR)
    assert density > 1.0
    # Closed form: union of two discs of radius r at distance d.
    r, d = D_BAR / 2, spacing_fraction * D_BAR
    lens = 2 * r * r * math.acos(d / (2 * r)) - 0.5 * d * math.sqrt(4 * r * r - d * d)
    union = 2 * math.pi * r * r - lens
    assert density == pytest.approx(2 * math.pi * r * r / union, rel=2e-3)


def test_packing_density_of_coincident_discs_is_n() -> None:
    assert packing_density(np.zeros((4, 2)), D_BAR) == pytest.approx(4.0)


def test_packing_density_grows_as_a_swarm_is_squeezed() -> None:
    base = np.array(
        [[i * D_BAR + 0.5 * D_BAR * (j % 2), j * D_BAR * 0.866] for i in range(4) for j in range(3)]
    )
    densities = [packing_density(base * s, D_BAR) for s in (1.0, 0.8, 0.6)]
    assert densities[0] == pytest.approx(1.0, abs=1e-2)
    assert densities[0] < densities[1] < densities[2]


# ---------------------------------------------------------------- order


def brute_order(headings: np.ndarray) -> float:
    pairs = list(itertools.permutations(range(len(headings)), 2))
    return float(np.mean([math.cos(headings[i] - headings[j]) for i, j in pairs]))


def test_order_is_one_when_aligned() -> None:
    assert order_parameter(np.full(7, 0.9)) == pytest.approx(1.0)
    assert order_parameter(np.array([0.3])) == 1.0
    assert order_parameter(np.zeros(0)) == 1.0


def test_order_of_opposite_pairs() -> None:
    # Mean pairwise cosine: one opposite pair is -1; many opposite pairs tend to 0 (-1/(N-1)).
    assert order_parameter(np.array([0.0, math.pi])) == pytest.approx(-1.0)
    many = np.tile([0.4, 0.4 + math.pi], 50)
    assert order_parameter(many) == pytest.approx(-1.0 / 99.0)
    assert abs(order_parameter(many)) < 0.02


@settings(derandomize=True, max_examples=100, deadline=None)
@given(headings=st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=12))
def test_order_is_the_mean_pairwise_cosine(headings: list[float]) -> None:
    values = np.array(headings)
    assert order_parameter(values) == pytest.approx(brute_order(values), abs=1e-9)
    assert -1.0 - 1e-9 <= order_parameter(values) <= 1.0 + 1e-9


# ---------------------------------------------------------------- union and connectivity


def test_union_measure() -> None:
    assert union_measure(1, 10) == 1.0
    assert union_measure(10, 10) == 0.0
    assert union_measure(2, 5) == pytest.approx(0.75)
    assert union_measure(1, 1) == 1.0


@pytest.mark.parametrize("n", [2, 3, 5, 10, 30])
def test_algebraic_connectivity_of_a_path(n: int) -> None:
    arcs = np.array([[i, i + 1] for i in range(n - 1)], dtype=np.int64)
    expected = 2.0 * (1.0 - math.cos(math.pi / n)) / n
    assert algebraic_connectivity(n, arcs) == pytest.approx(expected, rel=1e-9)
    # Listing an arc twice or backwards changes nothing.
    doubled = np.vstack((arcs, arcs[:, ::-1]))
    assert algebraic_connectivity(n, doubled) == pytest.approx(expected, rel=1e-9)


def test_algebraic_connectivity_of_complete_and_split_graphs() -> None:
    n = 6
    complete = np.array(list(itertools.combinations(range(n), 2)), dtype=np.int64)
    assert algebraic_connectivity(n, complete) == pytest.approx(1.0)
    split = np.array([[0, 1], [1, 2], [3, 4], [4, 5]], dtype=np.int64)
    assert algebraic_connectivity(n, split) == pytest.approx(0.0, abs=1e-12)
    assert algebraic_connectivity(1, np.zeros((0, 2), dtype=np.int64)) == 1.0


# ---------------------------------------------------------------- distances and the run


def test_pairwise_distances_and_clearances() -> None:
    positions = np.array([[0.0, 0.0], [3.0, 4.0]])
    np.testing.assert_allclose(pairwise_distances(positions), [[0.0, 5.0], [5.0, 0.0]])
    clearance = obstacle_clearances(positions, np.array([[0.0, 10.0, 2.0]]), 1.0)
    np.testing.assert_allclose(clearance, [[7.0], [np.hypot(3, 6) - 3.0]])
    assert obstacle_clearances(positions, np.zeros((0, 3)), 1.0).shape == (2, 0)


@settings(max_examples=30, deadline=None)
@given(st.integers(min_value=2, max_value=12), st.integers(min_value=1, max_value=3))
def test_pair_distances_are_the_upper_triangle_of_pairwise(n: int, steps: int) -> None:
    positions = np.random.default_rng(n * 10 + steps).normal(scale=50.0, size=(steps, n, 2))
    rows_i, rows_j = pair_rows(n)
    assert list(zip(rows_i, rows_j, strict=True)) == list(itertools.combinations(range(n), 2))
    full = pairwise_distances(positions)  # (S, N, N) for a stack of positions
    np.testing.assert_allclose(pair_distances(positions), full[:, rows_i, rows_j], atol=1e-12)
    np.testing.assert_allclose(full[0], pairwise_distances(positions[0]), atol=1e-12)
    assert not rows_i.flags.writeable  # cached: shared by every caller


def test_run_metrics_counts_contacts_once_and_keeps_minima() -> None:
    metrics = RunMetrics(aircraft_radius=5.0)
    obstacles = np.array([[100.0, 0.0, 10.0]])
    metrics.observe_positions(np.array([[0.0, 0.0], [9.0, 0.0], [50.0, 0.0]]), obstacles)
    metrics.observe_positions(np.array([[0.0, 0.0], [9.5, 0.0], [86.0, 0.0]]), obstacles)
    assert metrics.collided_pairs == {(0, 1)}
    assert metrics.min_separation_m == pytest.approx(9.0)
    assert metrics.obstacle_hits == {(2, 0)}
    assert metrics.min_obstacle_clearance_m == pytest.approx(-1.0)


def test_run_metrics_d_mean_window_and_averages() -> None:
    metrics = RunMetrics(aircraft_radius=5.0)
    positions = np.array([[0.0, 0.0], [40.0, 0.0]])
    arcs = np.array([[0, 1]], dtype=np.int64)
    for k in range(30):
        d = 30.0 if k < 10 else 40.0
        metrics.observe_tick(float(k), positions, np.zeros(2), arcs, 1, d)
    metrics.observe_tick(30.0, positions, np.zeros(2), arcs, 1, math.nan)
    assert metrics.d_mean_over_last(10.0) == pytest.approx(40.0)  # NaN skipped
    assert metrics.d_mean_over_last(100.0) == pytest.approx((10 * 30 + 20 * 40) / 30)
    averages = metrics.averages()
    assert averages["safety"] == pytest.approx(1.0)
    assert averages["order"] == pytest.approx(1.0)
    assert averages["union"] == pytest.approx(1.0)
    assert averages["connectivity"] == pytest.approx(1.0)  # two nodes, one arc
    assert math.isnan(RunMetrics(aircraft_radius=5.0).d_mean_over_last(10.0))
