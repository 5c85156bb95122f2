"""Plane geometry and swarm awareness (section 3): segment-circle distance, line of sight
(eqs. 3-4), the Delaunay triangulation graph, its degenerate inputs, sub-swarms and d_mean
(eq. 30). Properties are checked against brute force written here, not against the code's own
helpers."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given
from hypothesis import strategies as st
from matplotlib.path import Path
from numpy.typing import NDArray
from scipy.spatial import Delaunay

from agent.guidance.geometry import heading_vector, segment_circle_distance, unit, wrap_angle
from agent.guidance.saa import (
    Topology,
    d_mean,
    delaunay_arcs,
    line_of_sight,
    subswarms,
    swarm_topology,
)
from tests.support.strategies import FloatArray, points, property_settings

IntArray = NDArray[np.int64]

PROPERTY = property_settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
NO_OBSTACLES = np.zeros((0, 3))

coordinate = st.floats(-500.0, 500.0, allow_nan=False)
point = points(500.0)


def brute_segment_distance(a: FloatArray, b: FloatArray, c: FloatArray, samples: int) -> float:
    t = np.linspace(0.0, 1.0, samples)[:, None]
    return float(np.linalg.norm(a + t * (b - a) - c, axis=1).min())


def generic_points(seed: int, n: int, spread: float = 300.0) -> FloatArray:
    """Random points in general position (no four cocircular, no three collinear, a.s.)."""
    return np.random.default_rng(seed).uniform(-spread, spread, size=(n, 2))


def arc_set(arcs: IntArray) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in arcs}


def scipy_arcs(points: FloatArray) -> set[tuple[int, int]]:
    edges: set[tuple[int, int]] = set()
    for simplex in Delaunay(points).simplices:
        for a, b in itertools.combinations(sorted(int(v) for v in simplex), 2):
            edges.add((a, b))
    return edges


def has_empty_circle(points: FloatArray, i: int, j: int, tol: float = 1e-7) -> bool:
    """True if some circle through points i and j has no other point strictly inside.

    Centres lie on the perpendicular bisector c(t) = m + t n; point k is inside the circle iff
    b_k + t a_k < 0 with the coefficients below, so the empty circles form an interval of t."""
    pi, pj = points[i], points[j]
    m = 0.5 * (pi + pj)
    d = pj - pi
    n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    lo, hi = -np.inf, np.inf
    scale = float(np.dot(d, d))
    for k in range(points.shape[0]):
        if k in (i, j):
            continue
        pk = points[k]
        b = float(np.dot(m - pk, m - pk) - np.dot(m - pi, m - pi))
        a = float(2.0 * np.dot(n, pi - pk))
        if abs(a) < 1e-12:
            if b < -tol * scale:
                return False
            continue
        bound = -b / a
        if a > 0:
            lo = max(lo, bound)
        else:
            hi = min(hi, bound)
    return lo <= hi + tol * (1.0 + abs(hi) + abs(lo))


def bfs_components(n: int, arcs: IntArray) -> list[int]:
    """Component labels by plain breadth-first search, numbered in order of first node."""
    adjacency: list[list[int]] = [[] for _ in range(n)]
    for a, b in arcs:
        adjacency[int(a)].append(int(b))
        adjacency[int(b)].append(int(a))
    labels = [-1] * n
    current = 0
    for start in range(n):
        if labels[start] >= 0:
            continue
        labels[start] = current
        queue = deque([start])
        while queue:
            node = queue.popleft()
            for other in adjacency[node]:
                if labels[other] < 0:
                    labels[other] = current
                    queue.append(other)
        current += 1
    return labels


# ---------------------------------------------------------------- geometry helpers


@PROPERTY
@given(a=point, b=point, c=point)
def test_segment_circle_distance_matches_brute_force_sampling(
    a: FloatArray, b: FloatArray, c: FloatArray
) -> None:
    samples = 4001
    exact = float(segment_circle_distance(a[None], b[None], c[None])[0, 0])
    brute = brute_segment_distance(a, b, c, samples)
    step = float(np.linalg.norm(b - a)) / (samples - 1)
    # The exact minimum is never above any sampled point and at most half a step below.
    assert exact <= brute + 1e-9
    assert brute - exact <= 0.5 * step + 1e-9


def test_segment_circle_distance_shapes_and_degenerate_segment() -> None:
    starts = np.array([[0.0, 0.0], [5.0, 5.0], [1.0, 1.0]])
    ends = np.array([[10.0, 0.0], [5.0, 5.0], [1.0, 3.0]])
    centres = np.array([[5.0, 3.0], [-3.0, 0.0], [12.0, -4.0]])
    distance = segment_circle_distance(starts, ends, centres)
    assert distance.shape == (3, 3)
    # Row 0: the x axis from 0 to 10.
    np.testing.assert_allclose(distance[0], [3.0, 3.0, np.hypot(2.0, 4.0)])
    # Row 1: a zero-length segment is its start point.
    np.testing.assert_allclose(distance[1], np.linalg.norm(centres - [5.0, 5.0], axis=1))
    assert np.all(np.isfinite(distance))


def test_wrap_angle_and_unit_and_heading_vector() -> None:
    angles = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 7.0, -7.0])
    wrapped = wrap_angle(angles)
    assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-12)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-12)
    vectors = np.array([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(
        unit(vectors, np.array([1.0, 0.0])), [[0.6, 0.8], [1.0, 0.0]], atol=1e-12
    )
    np.testing.assert_allclose(heading_vector(np.pi / 2), [0.0, 1.0], atol=1e-12)


# ---------------------------------------------------------------- line of sight


@PROPERTY
@given(
    a=point,
    b=point,
    centre=point,
    radius=st.floats(1.0, 200.0),
)
def test_visibility_symmetric_and_false_exactly_when_segment_crosses_circle(
    a: FloatArray, b: FloatArray, centre: FloatArray, radius: float
) -> None:
    positions = np.vstack((a, b))
    obstacles = np.array([[centre[0], centre[1], radius]])
    forward = line_of_sight(positions, np.array([[0, 1]]), obstacles)
    backward = line_of_sight(positions, np.array([[1, 0]]), obstacles)
    assert forward.shape == (1,)
    assert forward[0] == backward[0]
    brute = brute_segment_distance(a, b, centre, 4001)
    step = float(np.linalg.norm(b - a)) / 4000
    # Stay clear of grazing contact, where sampling cannot decide.
    assume(abs(brute - radius) > step + 1e-6)
    crosses = brute < radius
    assert bool(forward[0]) == (not crosses)


def test_visibility_blocked_by_any_of_several_obstacles() -> None:
    positions = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]])
    arcs = np.array([[0, 1], [0, 2], [1, 2]])
    obstacles = np.array([[50.0, 3.0, 5.0], [500.0, 500.0, 10.0]])  # only the first matters
    np.testing.assert_array_equal(line_of_sight(positions, arcs, obstacles), [False, True, True])
    np.testing.assert_array_equal(line_of_sight(positions, arcs, NO_OBSTACLES), [True] * 3)
    assert line_of_sight(positions, np.zeros((0, 2), dtype=np.int64), obstacles).shape == (0,)


# ---------------------------------------------------------------- Delaunay


@pytest.mark.parametrize("n", [3, 4, 7, 15, 40])
@pytest.mark.parametrize("seed", range(5))
def test_delaunay_arcs_match_scipy_on_generic_points(n: int, seed: int) -> None:
    points = generic_points(seed, n)
    arcs = delaunay_arcs(points)
    assert arcs.dtype == np.int64
    assert np.all(arcs[:, 0] < arcs[:, 1])
    # Lexicographically ordered and unique.
    assert [tuple(r) for r in arcs.tolist()] == sorted({tuple(r) for r in arcs.tolist()})
    assert arc_set(arcs) == scipy_arcs(points)


@pytest.mark.parametrize("seed", range(8))
def test_delaunay_arcs_satisfy_the_empty_circle_property(seed: int) -> None:
    """An edge is Delaunay iff some circle through its ends is empty: every arc has one, and
    every pair that is not an arc has none (generic points)."""
    points = generic_points(100 + seed, 12)
    arcs = arc_set(delaunay_arcs(points))
    for i, j in itertools.combinations(range(points.shape[0]), 2):
        assert has_empty_circle(points, i, j) == ((i, j) in arcs), (i, j)


def test_delaunay_triangles_have_empty_circumcircles() -> None:
    points = generic_points(7, 20)
    arcs = arc_set(delaunay_arcs(points))
    # Triangles of the graph whose three edges are arcs and which contain no other point.
    checked = 0
    for i, j, k in itertools.combinations(range(points.shape[0]), 3):
        if not {(i, j), (i, k), (j, k)} <= arcs:
            continue
        a, b, c = points[i], points[j], points[k]
        # Circumcentre.
        d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]))
        ux = (
            np.dot(a, a) * (b[1] - c[1])
            + np.dot(b, b) * (c[1] - a[1])
            + np.dot(c, c) * (a[1] - b[1])
        ) / d
        uy = (
            np.dot(a, a) * (c[0] - b[0])
            + np.dot(b, b) * (a[0] - c[0])
            + np.dot(c, c) * (b[0] - a[0])
        ) / d
        centre = np.array([ux, uy])
        radius = np.linalg.norm(a - centre)
        others = np.delete(points, [i, j, k], axis=0)
        inside_triangle = Path(np.vstack((a, b, c))).contains_points(others)
        if inside_triangle.any():
            continue  # a 3-cycle around other vertices, not a face
        checked += 1
        assert np.all(np.linalg.norm(others - centre, axis=1) >= radius - 1e-7 * radius)
    assert checked >= points.shape[0]  # a triangulation of 20 points has at least 20 faces


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 25))
def test_delaunay_arcs_are_translation_and_permutation_invariant(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-300.0, 300.0, size=(n, 2))
    perm = rng.permutation(n)
    base = arc_set(delaunay_arcs(points))
    shifted = arc_set(delaunay_arcs(points[perm] + np.array([123.4, -56.7])))
    mapped = {tuple(sorted((int(perm[a]), int(perm[b])))) for a, b in shifted}
    assert mapped == base


# ---------------------------------------------------------------- degenerate inputs


def test_no_vehicle() -> None:
    topology = swarm_topology(np.zeros((0, 2)), NO_OBSTACLES)
    assert topology.arcs.shape == (0, 2)
    assert topology.visible.shape == (0,)
    assert topology.n_vehicles == 0
    assert topology.n_subswarms == 0
    assert np.isnan(d_mean(np.zeros((0, 2)), topology))


def test_one_vehicle() -> None:
    positions = np.array([[3.0, 4.0]])
    topology = swarm_topology(positions, np.array([[0.0, 0.0, 1.0]]))
    assert topology.arcs.shape == (0, 2)
    assert topology.subswarm.tolist() == [0]
    assert topology.n_subswarms == 1
    assert topology.neighbours(0).size == 0
    assert topology.visible_neighbours(0).size == 0
    assert np.isnan(d_mean(positions, topology))


def test_two_vehicles_linked_unless_hidden() -> None:
    positions = np.array([[0.0, 0.0], [30.0, 40.0]])
    topology = swarm_topology(positions, NO_OBSTACLES)
    assert topology.arcs.tolist() == [[0, 1]]
    assert topology.visible.tolist() == [True]
    assert topology.visible_neighbours(0).tolist() == [1]
    assert topology.visible_neighbours(1).tolist() == [0]
    assert topology.n_subswarms == 1
    assert d_mean(positions, topology) == pytest.approx(50.0)
    hidden = swarm_topology(positions, np.array([[15.0, 20.0, 5.0]]))
    assert hidden.arcs.tolist() == [[0, 1]]
    assert hidden.visible.tolist() == [False]
    assert hidden.neighbours(0).tolist() == [1]
    assert hidden.visible_neighbours(0).size == 0
    assert hidden.subswarm.tolist() == [0, 1]
    assert np.isnan(d_mean(positions, hidden))


@PROPERTY
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(3, 30),
    angle=st.floats(-np.pi, np.pi),
    offset=st.tuples(coordinate, coordinate),
)
def test_collinear_points_form_a_path_along_the_line(
    seed: int, n: int, angle: float, offset: tuple[float, float]
) -> None:
    rng = np.random.default_rng(seed)
    s = rng.permutation(np.cumsum(rng.uniform(1.0, 50.0, size=n)))
    points = np.asarray(offset)[None, :] + s[:, None] * heading_vector(angle)[None, :]
    topology = swarm_topology(points, NO_OBSTACLES)
    order = np.argsort(s)
    expected = {tuple(sorted((int(a), int(b)))) for a, b in itertools.pairwise(order)}
    assert arc_set(topology.arcs) == expected
    assert topology.n_subswarms == 1
    # Ends have one neighbour, the rest two.
    degree = sorted(len(topology.neighbours(i)) for i in range(n))
    assert degree == [1, 1] + [2] * (n - 2)


def test_collinear_path_is_cut_by_an_obstacle_on_the_line() -> None:
    points = np.array([[0.0, 0.0], [40.0, 0.0], [80.0, 0.0], [120.0, 0.0]])
    topology = swarm_topology(points, np.array([[60.0, 0.0, 5.0]]))
    assert arc_set(topology.arcs) == {(0, 1), (1, 2), (2, 3)}
    assert topology.visible.tolist() == [True, False, True]
    assert topology.subswarm.tolist() == [0, 0, 1, 1]


@pytest.mark.parametrize(
    "points",
    [
        [[0.0, 0.0], [0.0, 0.0]],
        [[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]],
        [[0.0, 0.0], [0.0, 0.0], [10.0, 0.0]],
        [[0.0, 0.0], [0.0, 0.0], [10.0, 0.0], [20.0, 0.0]],
        [[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [0.0, 10.0], [0.0, 10.0]],
        [[5.0, 5.0]] * 6 + [[100.0, 5.0]],
    ],
)
def test_coincident_points_are_linked_and_share_neighbours(points: list[list[float]]) -> None:
    positions = np.array(points)
    topology = swarm_topology(positions, NO_OBSTACLES)
    n = positions.shape[0]
    for i, j in itertools.combinations(range(n), 2):
        if np.array_equal(positions[i], positions[j]):
            assert (i, j) in arc_set(topology.arcs)
            others_i = set(topology.neighbours(i).tolist()) - {j}
            others_j = set(topology.neighbours(j).tolist()) - {i}
            assert others_i == others_j
    assert topology.n_subswarms == 1
    assert np.isfinite(d_mean(positions, topology))


@pytest.mark.parametrize("seed", range(6))
def test_a_duplicate_of_a_generic_point_takes_its_neighbours(seed: int) -> None:
    points = generic_points(200 + seed, 10)
    copy_of = seed % 10
    with_copy = np.vstack((points, points[copy_of]))
    base = arc_set(delaunay_arcs(points))
    arcs = arc_set(delaunay_arcs(with_copy))
    new = 10
    # Arcs among the original points are unchanged; the copy has its original's neighbours
    # plus the original itself.
    assert {a for a in arcs if new not in a} == base
    copy_neighbours = {a if b == new else b for a, b in arcs if new in (a, b)}
    original_neighbours = {a if b == copy_of else b for a, b in base if copy_of in (a, b)}
    assert copy_neighbours == original_neighbours | {copy_of}


@pytest.mark.parametrize(
    "points",
    [
        [[0.0, 0.0], [100.0, 1e-8], [200.0, 0.0], [300.0, -1e-8]],  # flat within tolerance
        [[0.0, 0.0], [100.0, 1e-5], [200.0, 0.0], [300.0, -1e-5]],  # nearly flat, past it
        [[0.0, 0.0], [1e-7, 0.0], [0.0, 1e-7], [50.0, 50.0]],  # nearly coincident
        [[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [2.0, 2.0]],  # coincident + collinear
        [[1e6, 1e6], [1e6 + 40.0, 1e6], [1e6 + 20.0, 1e6 + 34.64]],  # far from the origin
    ],
)
def test_near_degenerate_inputs_never_crash(points: list[list[float]]) -> None:
    positions = np.array(points)
    topology = swarm_topology(positions, np.array([[1e5, 1e5, 1.0]]))
    n = positions.shape[0]
    assert topology.n_vehicles == n
    assert topology.arcs.shape[1] == 2
    assert np.all(topology.arcs[:, 0] < topology.arcs[:, 1])
    assert np.all((topology.arcs >= 0) & (topology.arcs < n))
    assert topology.n_subswarms == 1  # nothing hides anything: still one swarm
    assert np.isfinite(d_mean(positions, topology))


def test_points_within_coincidence_tolerance_share_neighbours() -> None:
    # Four points all within 5.1e-7 m of each other (below COINCIDENT_TOLERANCE_M = 1e-6 m).
    cluster = np.array([[0.0, 0.0], [1e-7, 0.0], [4.9e-7, 0.0], [5.1e-7, 0.0]])
    positions = np.vstack((cluster, [[10.0, 0.0], [0.0, 10.0]]))
    topology = swarm_topology(positions, NO_OBSTACLES)
    shared = [set(topology.neighbours(i).tolist()) - {0, 1, 2, 3} for i in range(4)]
    assert all(s == shared[0] for s in shared), shared


# ---------------------------------------------------------------- sub-swarms


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30), density=st.floats(0.0, 1.5))
def test_subswarm_labels_are_connected_components(seed: int, n: int, density: float) -> None:
    rng = np.random.default_rng(seed)
    m = int(density * n)
    arcs = np.sort(rng.integers(0, n, size=(m, 2)), axis=1).astype(np.int64)
    arcs = arcs[arcs[:, 0] != arcs[:, 1]]
    labels = subswarms(n, arcs)
    assert labels.tolist() == bfs_components(n, arcs)


@PROPERTY
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 25), k=st.integers(0, 6))
def test_topology_subswarms_follow_visible_arcs(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    positions = rng.uniform(0.0, 400.0, size=(n, 2))
    obstacles = np.column_stack((rng.uniform(0.0, 400.0, size=(k, 2)), rng.uniform(5, 60, k)))
    topology = swarm_topology(positions, obstacles)
    assert topology.visible.tolist() == line_of_sight(positions, topology.arcs, obstacles).tolist()
    assert topology.subswarm.tolist() == bfs_components(n, topology.arcs[topology.visible])
    for i in range(n):
        visible = topology.visible_neighbours(i)
        assert set(visible.tolist()) <= set(topology.neighbours(i).tolist())
        for j in visible:
            assert topology.subswarm[j] == topology.subswarm[i]
    # d_mean averages exactly the visible arcs.
    arcs = topology.arcs[topology.visible]
    if arcs.shape[0]:
        lengths = [np.linalg.norm(positions[a] - positions[b]) for a, b in arcs]
        assert d_mean(positions, topology) == pytest.approx(float(np.mean(lengths)))
    else:
        assert np.isnan(d_mean(positions, topology))


def test_an_obstacle_between_two_groups_splits_them() -> None:
    rng = np.random.default_rng(3)
    left = np.column_stack((rng.uniform(-110, -90, 6), rng.uniform(-20, 20, 6)))
    right = np.column_stack((rng.uniform(90, 110, 5), rng.uniform(-20, 20, 5)))
    positions = np.vstack((left, right))
    open_field = swarm_topology(positions, NO_OBSTACLES)
    assert open_field.n_subswarms == 1
    # Any segment from one group to the other crosses x = 0 with |y| <= 20 < 50.
    split = swarm_topology(positions, np.array([[0.0, 0.0, 50.0]]))
    assert np.array_equal(split.arcs, open_field.arcs)  # the DTG ignores obstacles
    assert split.n_subswarms == 2
    assert split.subswarm.tolist() == [0] * 6 + [1] * 5
    for i in range(11):
        same_side = set(range(6)) if i < 6 else set(range(6, 11))
        assert set(split.visible_neighbours(i).tolist()) <= same_side
    hidden = split.arcs[~split.visible]
    assert hidden.shape[0] >= 1
    assert np.all((hidden[:, 0] < 6) & (hidden[:, 1] >= 6))


def test_d_mean_of_an_equilateral_mesh() -> None:
    side = 40.0
    positions = np.array([[0.0, 0.0], [side, 0.0], [side / 2, side * np.sqrt(3) / 2]])
    topology = swarm_topology(positions, NO_OBSTACLES)
    assert d_mean(positions, topology) == pytest.approx(side)


def test_topology_type() -> None:
    topology = swarm_topology(generic_points(0, 5), NO_OBSTACLES)
    assert isinstance(topology, Topology)
    assert topology.subswarm.dtype == np.int64
