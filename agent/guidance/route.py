"""A way round the obstacle map for the target term of the swarm field (a departure from the
paper, see the README's "How the paper became code").

The paper's field pulls every vehicle straight at the target (eq. 7) and leaves obstacles to the
MPC's constraints. That works round lone circles; in front of a wall of overlapping circles, or
inside a concave group, the pull and the constraints balance and the swarm stops or is pressed
into the wall. Every agent knows all obstacles (they come with the mission), so it can plan:
obstacles are grown by the aircraft radius and a margin, overlapping grown discs form groups
(walls, traps), and where the straight line to the target crosses a group the target term
points instead at the first corner of the shortest path round the grown discs, found on a
visibility graph (corners of polygons circumscribing each disc, plus points through the gaps
between neighbouring discs), recomputed every tick from where the vehicle is. Where the straight
way crosses no group the waypoint is the target itself: the paper's field, unchanged.

Pure numpy and scipy; no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from agent.guidance.geometry import segment_circle_distance
from agent.guidance.params import ConfigError

if TYPE_CHECKING:
    from agent.guidance.tick import Mission

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

POLYGON_SIDES = 16
"""Corners per grown disc: the circumscribed 16-gon lengthens a path round it by under 2 %."""
CORNER_STANDOFF = 1.0e-3
"""Corners sit this share beyond the circumscribed polygon so its edges clear the disc."""
GAP_NODE_MAX_M = 60.0
"""Gaps between grown discs up to this wide get their own nodes (a path through a gap would
otherwise need two corners that see each other across it)."""
_EDGE_CHUNK = 20_000
"""Segments tested per batch when the visibility graph is built (bounds the memory)."""


class UnflyableMissionError(ConfigError):
    """No way exists from a start to the target round the grown obstacles; names them."""


@dataclass(frozen=True)
class RouteStep:
    """Where the field's target term points this tick."""

    waypoint: FloatArray
    """(2,) the target itself on a straight way, else the first corner of the way round."""
    remaining_m: float
    """Length of the way from the vehicle to the target; inf when there is none."""
    direct: bool
    """The straight line to the target crosses no group of obstacles (the paper's case)."""

    @property
    def blocked(self) -> bool:
        return not math.isfinite(self.remaining_m)


class ObstacleMap:
    """The mission's obstacles grown by `clearance_m` (the aircraft radius plus a margin), their
    groups, and the shortest ways round them to one target."""

    def __init__(self, obstacles: FloatArray, target: FloatArray, clearance_m: float) -> None:
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        self.centres = obstacles[:, :2].copy()
        self.radii = obstacles[:, 2] + clearance_m
        self.target = np.asarray(target, dtype=np.float64).reshape(2)
        self.clearance_m = clearance_m
        self.group_of, self.grouped = self._groups()
        self._nodes: FloatArray | None = None
        self._to_target: FloatArray | None = None
        self._next: IntArray | None = None

    # --- groups ---------------------------------------------------------------------------

    def _groups(self) -> tuple[IntArray, BoolArray]:
        """Connected components of overlapping grown discs; `grouped` marks members of a group
        of two or more (a lone disc is the MPC's to fly round, as in the paper)."""
        k = self.radii.shape[0]
        if k == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
        gap = self._gaps()
        overlap = gap < 0.0
        np.fill_diagonal(overlap, False)
        _, labels = connected_components(csr_matrix(overlap), directed=False)
        sizes = np.bincount(labels)
        return labels.astype(np.int64), np.asarray(sizes[labels] >= 2)

    def _gaps(self) -> FloatArray:
        """(K, K) distance between the edges of each pair of grown discs (negative: overlap)."""
        distance = np.linalg.norm(self.centres[:, None, :] - self.centres[None, :, :], axis=2)
        return np.asarray(distance - self.radii[:, None] - self.radii[None, :])

    def group_members(self, obstacle: int) -> list[int]:
        return [int(i) for i in np.flatnonzero(self.group_of == self.group_of[obstacle])]

    # --- visibility -----------------------------------------------------------------------

    def _radii_seen_from(self, *points: FloatArray) -> FloatArray:
        """The grown radii, each shrunk to leave the given points just outside: a vehicle (or a
        target) inside a disc's margin may still leave it."""
        radii = self.radii.copy()
        for point in points:
            distance = np.linalg.norm(self.centres - point[None, :], axis=1)
            radii = np.minimum(radii, distance - 1e-6)
        return radii

    def _clear(
        self, starts: FloatArray, ends: FloatArray, radii: FloatArray, mask: BoolArray | None = None
    ) -> BoolArray:
        """Which segments (M,) keep clear of the discs (those in `mask`, default all)."""
        if self.radii.shape[0] == 0 or (mask is not None and not mask.any()):
            return np.ones(starts.shape[0], dtype=bool)
        centres, radii = (
            (self.centres, radii) if mask is None else (self.centres[mask], radii[mask])
        )
        distance = segment_circle_distance(starts, ends, centres)
        return np.asarray(np.all(distance >= radii[None, :], axis=1))

    # --- the graph ------------------------------------------------------------------------

    def _corner_nodes(self) -> FloatArray:
        angles = 2.0 * np.pi * np.arange(POLYGON_SIDES) / POLYGON_SIDES
        ring = np.column_stack((np.cos(angles), np.sin(angles)))
        scale = (1.0 + CORNER_STANDOFF) / math.cos(math.pi / POLYGON_SIDES)
        nodes = self.centres[:, None, :] + (self.radii * scale)[:, None, None] * ring[None, :, :]
        return np.asarray(nodes.reshape(-1, 2), dtype=np.float64)

    def _gap_nodes(self) -> FloatArray:
        """Through each gap between two grown discs: its midpoint and points on the line
        across it, which clears both discs all along."""
        gaps = self._gaps()
        rows: list[FloatArray] = []
        for i, j in zip(*np.nonzero(np.triu((gaps > 0.0) & (gaps <= GAP_NODE_MAX_M), k=1)),
                        strict=True):  # fmt: skip
            axis = self.centres[j] - self.centres[i]
            axis /= np.linalg.norm(axis)
            across = np.array([-axis[1], axis[0]])
            middle = self.centres[i] + axis * (self.radii[i] + gaps[i, j] / 2.0)
            reach = min(self.radii[i], self.radii[j])
            for offset in (0.0, 0.5 * reach, -0.5 * reach, reach, -reach):
                rows.append(middle + offset * across)
        return np.array(rows, dtype=np.float64).reshape(-1, 2)

    def _build(self) -> None:
        nodes = np.vstack((self._corner_nodes(), self._gap_nodes()))
        if nodes.shape[0]:
            inside = np.linalg.norm(nodes[:, None, :] - self.centres[None, :, :], axis=2)
            nodes = nodes[np.all(inside >= self.radii[None, :], axis=1)]
        count = nodes.shape[0]
        target_row = count
        points = np.vstack((nodes, self.target[None, :]))
        i_idx, j_idx = np.triu_indices(count, k=1)
        keep_i, keep_j = [], []
        for lo in range(0, i_idx.shape[0], _EDGE_CHUNK):
            i, j = i_idx[lo : lo + _EDGE_CHUNK], j_idx[lo : lo + _EDGE_CHUNK]
            clear = self._clear(points[i], points[j], self.radii)
            keep_i.append(i[clear])
            keep_j.append(j[clear])
        # Edges into the target may start inside a disc's margin round it.
        to_target = self._clear(
            nodes,
            np.repeat(self.target[None, :], count, axis=0),
            self._radii_seen_from(self.target),
        )
        keep_i.append(np.flatnonzero(to_target))
        keep_j.append(np.full(int(to_target.sum()), target_row))
        rows, cols = np.concatenate(keep_i), np.concatenate(keep_j)
        lengths = np.linalg.norm(points[rows] - points[cols], axis=1)
        graph = csr_matrix((lengths, (rows, cols)), shape=(count + 1, count + 1))
        distance, previous = dijkstra(
            graph, directed=False, indices=target_row, return_predecessors=True
        )
        self._nodes = points
        self._to_target = np.asarray(distance, dtype=np.float64)
        self._next = np.asarray(previous, dtype=np.int64)

    def _graph(self) -> tuple[FloatArray, FloatArray, IntArray]:
        if self._nodes is None:
            self._build()
        assert self._nodes is not None and self._to_target is not None and self._next is not None
        return self._nodes, self._to_target, self._next

    # --- queries --------------------------------------------------------------------------

    def step(self, position: FloatArray) -> RouteStep:
        """Where the target term points from `position` (2,)."""
        position = np.asarray(position, dtype=np.float64).reshape(2)
        radii = self._radii_seen_from(position, self.target)
        straight = float(np.linalg.norm(self.target - position))
        if self._clear(position[None, :], self.target[None, :], radii, self.grouped)[0]:
            return RouteStep(self.target.copy(), straight, direct=True)
        first, remaining = self._first_hop(position)
        if first is None:
            return RouteStep(position.copy(), math.inf, direct=False)
        return RouteStep(first, remaining, direct=False)

    def step_with(self, position: FloatArray, group_centre: FloatArray) -> RouteStep:
        """Where the target term of a vehicle at `position` points when it flies with the
        neighbours whose centre (its own position included) is `group_centre`: the first corner
        of the group's way, seen from the centre, so that neighbours pass a wall or leave a
        trap on the same side (each its own way, they could split and the mesh's cohesion
        then holds them in front of it), as long as the vehicle itself sees that corner;
        otherwise, and wherever its own straight way is open, its own step. `remaining_m` is
        always the vehicle's own way."""
        own = self.step(position)
        if own.direct or own.blocked:
            return own
        group = self.step(np.asarray(group_centre, dtype=np.float64).reshape(2))
        if group.direct or group.blocked:
            return own
        radii = self._radii_seen_from(position)
        if not self._clear(position[None, :], group.waypoint[None, :], radii)[0]:
            return own
        return RouteStep(group.waypoint, own.remaining_m, direct=False)

    def _first_hop(self, position: FloatArray) -> tuple[FloatArray | None, float]:
        nodes, to_target, _ = self._graph()
        radii = self._radii_seen_from(position)
        seen = self._clear(np.repeat(position[None, :], nodes.shape[0], axis=0), nodes, radii)
        # The target row's own clearance must also allow a target inside a margin.
        seen[-1] = self._clear(
            position[None, :], self.target[None, :], self._radii_seen_from(position, self.target)
        )[0]
        total = np.where(
            seen, np.linalg.norm(nodes - position[None, :], axis=1) + to_target, np.inf
        )
        best = int(np.argmin(total))
        if not math.isfinite(float(total[best])):
            return None, math.inf
        return nodes[best].copy(), float(total[best])

    def path(self, position: FloatArray) -> FloatArray:
        """(M, 2) the way from `position` to the target (position first); just the position
        when there is none."""
        position = np.asarray(position, dtype=np.float64).reshape(2)
        step = self.step(position)
        if step.direct:
            return np.vstack((position, self.target))
        if step.blocked:
            return position[None, :].copy()
        nodes, _, previous = self._graph()
        points = [position]
        row = int(np.flatnonzero(np.all(nodes == step.waypoint[None, :], axis=1))[0])
        while row >= 0:
            points.append(nodes[row])
            row = int(previous[row])
        return np.array(points)

    def reachable(self, position: FloatArray) -> bool:
        return not self.step(position).blocked

    def blocking_obstacles(self, position: FloatArray) -> list[int]:
        """The obstacles whose groups cut `position` off the target: each group that, taken
        away alone, would open a way."""
        names: list[int] = []
        for label in sorted({int(g) for g in self.group_of[self.grouped]}):
            keep = self.group_of != label
            rows = np.column_stack((self.centres[keep], self.radii[keep] - self.clearance_m))
            if ObstacleMap(rows, self.target, self.clearance_m).reachable(position):
                names.extend(int(i) for i in np.flatnonzero(~keep))
        return names

    def narrow_gaps(self, obstacles: list[int]) -> list[tuple[int, int, float]]:
        """Pairs among `obstacles` whose edges are apart but too close for the grown aircraft:
        (i, j, gap between the obstacles' own edges in m)."""
        gaps = self._gaps()
        found = []
        for a, i in enumerate(obstacles):
            for j in obstacles[a + 1 :]:
                own_gap = float(gaps[i, j]) + 2.0 * self.clearance_m
                if gaps[i, j] < 0.0 < own_gap:
                    found.append((i, j, own_gap))
        return found


@lru_cache(maxsize=16)
def _cached_map(obstacles: bytes, target: bytes, clearance_m: float) -> ObstacleMap:
    rows = np.frombuffer(obstacles, dtype=np.float64).reshape(-1, 3)
    return ObstacleMap(rows, np.frombuffer(target, dtype=np.float64), clearance_m)


def obstacle_map(mission: Mission, clearance_m: float) -> ObstacleMap:
    """The mission's map, shared by every agent flying it in one process (the simulator's ten
    agents build its graph once); an ObstacleMap is never changed once built."""
    obstacles = np.ascontiguousarray(mission.obstacles, dtype=np.float64)
    target = np.ascontiguousarray(mission.target, dtype=np.float64)
    return _cached_map(obstacles.tobytes(), target.tobytes(), float(clearance_m))


def check_flyable(
    obstacles: FloatArray, target: FloatArray, starts: FloatArray, clearance_m: float
) -> None:
    """Raise UnflyableMissionError, naming the obstacles, if a start (rows of (N, 2)) has no
    way to the target round the obstacles grown by `clearance_m`."""
    world = ObstacleMap(obstacles, target, clearance_m)
    for k, start in enumerate(np.asarray(starts, dtype=np.float64).reshape(-1, 2)):
        if world.reachable(start):
            continue
        culprits = world.blocking_obstacles(start)
        named = f"obstacles[{_index_ranges(culprits)}]" if culprits else "the obstacles"
        gaps = sorted(world.narrow_gaps(culprits), key=lambda pair: -pair[2])
        detail = "; ".join(
            f"obstacles[{i}] and [{j}] are {gap:.1f} m apart" for i, j, gap in gaps[:3]
        )
        need = 2.0 * clearance_m
        raise UnflyableMissionError(
            f"no way from start {k} at ({start[0]:.0f}, {start[1]:.0f}) to the target: "
            f"{named} close it off for an aircraft needing {need:.1f} m of gap"
            + (f" ({detail})" if detail else "")
        )


def _index_ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5] -> "0-2, 5": a wall of thirty circles is named in a few characters."""
    runs: list[list[int]] = []
    for i in sorted(indices):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)
