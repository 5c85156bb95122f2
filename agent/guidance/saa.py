"""Swarm awareness (section 3): the Delaunay triangulation graph of the known positions, its arcs
pruned by line of sight through circular obstacles (eqs. 2-4), each vehicle's visible neighbours
and the sub-swarms the pruning leaves.

Degenerate inputs have defined answers instead of Qhull errors:
- fewer than two vehicles: no arc;
- all positions on one line: each vehicle is linked to its nearest neighbours along the line
  (the limit of a Delaunay triangulation as the points flatten);
- coincident positions: they are linked to each other and share their neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import Delaunay, QhullError, cKDTree

from agent.guidance.geometry import segment_circle_distance

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

COINCIDENT_TOLERANCE_M = 1e-6


@dataclass(frozen=True)
class Topology:
    """The modified DTG at one instant, over row indices of the positions it was built from."""

    arcs: IntArray
    """(M, 2) Delaunay arcs as sorted index pairs (i < j), lexicographically ordered."""
    visible: BoolArray
    """(M,) Phi_ij of eq. 4 for each arc."""
    subswarm: IntArray
    """(N,) connected-component label over the visible arcs, numbered from 0."""

    @property
    def n_vehicles(self) -> int:
        return int(self.subswarm.shape[0])

    @property
    def n_subswarms(self) -> int:
        return int(self.subswarm.max()) + 1 if self.subswarm.size else 0

    def neighbours(self, i: int) -> IntArray:
        """Q_i of eq. 2: every DTG neighbour of vehicle i."""
        return _adjacent(self.arcs, i)

    def visible_neighbours(self, i: int) -> IntArray:
        """Q-bar_i of eq. 3: the DTG neighbours of vehicle i in line of sight."""
        return _adjacent(self.arcs[self.visible], i)


def _adjacent(arcs: IntArray, i: int) -> IntArray:
    left = arcs[arcs[:, 0] == i, 1]
    right = arcs[arcs[:, 1] == i, 0]
    return np.sort(np.concatenate((left, right))).astype(np.int64)


def _pairs(a: IntArray, b: IntArray) -> IntArray:
    """Sorted, de-duplicated index pairs from two equal-length index arrays (self-pairs dropped)."""
    low = np.minimum(a, b).astype(np.int64)
    high = np.maximum(a, b).astype(np.int64)
    keep = low != high
    if not keep.any():
        return np.empty((0, 2), dtype=np.int64)
    # One integer key per pair: a 1-D unique is several times faster than unique(axis=0).
    width = int(high.max()) + 1
    keys = np.unique(low[keep] * width + high[keep])
    return np.column_stack((keys // width, keys % width))


def _arcs_of_distinct(points: FloatArray) -> IntArray:
    """Delaunay arcs of pairwise-distinct points, with the collinear case handled."""
    n = points.shape[0]
    if n < 2:
        return np.empty((0, 2), dtype=np.int64)
    if n == 2:
        return np.array([[0, 1]], dtype=np.int64)
    centred = points - points.mean(axis=0)
    _, singular, axes = np.linalg.svd(centred, full_matrices=False)
    if singular[-1] <= 1e-9 * max(singular[0], 1.0):
        order = np.argsort(centred @ axes[0])
        return _pairs(order[:-1], order[1:])
    try:
        simplices = Delaunay(points).simplices
    except QhullError:
        # Nearly flat but past the tolerance above: let Qhull joggle the input.
        simplices = Delaunay(points, qhull_options="QJ").simplices
    a, b, c = simplices[:, 0], simplices[:, 1], simplices[:, 2]
    return _pairs(np.concatenate((a, b, a)), np.concatenate((b, c, c)))


def delaunay_arcs(positions: FloatArray) -> IntArray:
    """Arc set A of the Delaunay triangulation graph (Definition 2) of (N, 2) positions."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[0] < 2:
        return np.empty((0, 2), dtype=np.int64)
    # Points closer than the tolerance (chained) form one group, triangulated once.
    close = np.array(sorted(cKDTree(positions).query_pairs(COINCIDENT_TOLERANCE_M)), dtype=np.int64)
    if close.size == 0:  # the usual case: every point distinct
        return _arcs_of_distinct(positions)
    group_of = subswarms(positions.shape[0], close.reshape(-1, 2))
    members = [np.flatnonzero(group_of == g) for g in range(int(group_of.max()) + 1)]
    distinct_arcs = _arcs_of_distinct(positions[[group[0] for group in members]])
    a_parts: list[IntArray] = []
    b_parts: list[IntArray] = []
    for u, v in distinct_arcs:
        aa, bb = np.meshgrid(members[u], members[v], indexing="ij")
        a_parts.append(aa.ravel())
        b_parts.append(bb.ravel())
    for group in members:
        if group.size > 1:
            aa, bb = np.meshgrid(group, group, indexing="ij")
            a_parts.append(aa.ravel())
            b_parts.append(bb.ravel())
    if not a_parts:
        return np.empty((0, 2), dtype=np.int64)
    return _pairs(np.concatenate(a_parts), np.concatenate(b_parts))


def line_of_sight(positions: FloatArray, arcs: IntArray, obstacles: FloatArray) -> BoolArray:
    """Phi of eq. 4 for each arc: True where the segment misses every (x, y, r) obstacle."""
    if arcs.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    if obstacles.shape[0] == 0:
        return np.ones(arcs.shape[0], dtype=bool)
    distance = segment_circle_distance(
        positions[arcs[:, 0]], positions[arcs[:, 1]], obstacles[:, :2]
    )
    return np.asarray(np.all(distance > obstacles[None, :, 2], axis=1))


def subswarms(n: int, arcs: IntArray) -> IntArray:
    """Connected-component labels of n nodes joined by arcs, numbered in order of first node."""
    # Union-find: for swarm-sized graphs far cheaper than building a sparse matrix.
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in arcs.tolist():
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    # Numbered in order of each component's first vehicle: stable colours in recordings.
    labels = np.empty(n, dtype=np.int64)
    number: dict[int, int] = {}
    for i in range(n):
        labels[i] = number.setdefault(root(i), len(number))
    return labels


def swarm_topology(positions: FloatArray, obstacles: FloatArray) -> Topology:
    """The SAA of one tick: DTG arcs, their visibility, and the sub-swarms."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
    arcs = delaunay_arcs(positions)
    visible = line_of_sight(positions, arcs, obstacles)
    return Topology(
        arcs=arcs, visible=visible, subswarm=subswarms(positions.shape[0], arcs[visible])
    )


def d_mean(positions: FloatArray, topology: Topology) -> float:
    """Eq. 30: mean length of the visible arcs (each counted from both ends); NaN if none."""
    arcs = topology.arcs[topology.visible]
    if arcs.shape[0] == 0:
        return float("nan")
    return float(np.linalg.norm(positions[arcs[:, 0]] - positions[arcs[:, 1]], axis=1).mean())
