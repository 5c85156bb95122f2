"""The pure series the figures draw (`gcs.figures`), computed from a recorded run's arrays:
distances, DTG-arc visibility, avoidance held from the agents' diagnostics, the snapshot
instants. No matplotlib here: the tests check these on plain arrays."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gcs.record import RunData
from gcs.trace import BoolArray, FloatArray, IntArray

DIAG_HOLD_S = 1.0
"""An agent's diagnostic stands for it this long after its tick (as the live view's
`DIAG_FRESH_S`); beyond, nothing is known."""


def distance_series(positions: FloatArray, ref: int) -> FloatArray:
    """(T, N, 2) positions -> (T, N) distance of every vehicle from row `ref` (0 for itself)."""
    return np.asarray(np.linalg.norm(positions - positions[:, ref : ref + 1, :], axis=-1))


def visibility_series(
    arcs: Sequence[IntArray], arc_visible: Sequence[BoolArray], ref: int, n: int
) -> BoolArray:
    """(T, N): True where row `ref` and row j share a visible DTG arc at that tick."""
    out = np.zeros((len(arcs), n), dtype=np.bool_)
    for k, (a, v) in enumerate(zip(arcs, arc_visible, strict=True)):
        a = np.asarray(a, dtype=np.int64).reshape(-1, 2)
        sel = a[np.asarray(v, dtype=np.bool_) & np.any(a == ref, axis=1)]
        others = np.where(sel[:, 0] == ref, sel[:, 1], sel[:, 0])
        out[k, others[(others >= 0) & (others < n)]] = True
    return out


def true_intervals(mask: BoolArray) -> list[tuple[int, int]]:
    """Maximal runs of True in a 1-D mask as (start, stop) index pairs, stop exclusive."""
    m = np.concatenate([[False], np.asarray(mask, dtype=np.bool_), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def split_by_mask(values: FloatArray, mask: BoolArray) -> tuple[FloatArray, FloatArray]:
    """(on, off) copies of `values`, NaN outside their part. Each `on` run is extended by one
    sample at its ends so the solid and dashed pieces of one curve meet."""
    v = np.asarray(values, dtype=np.float64)
    on_mask = np.zeros(v.shape, dtype=np.bool_)
    for a, b in true_intervals(mask):
        on_mask[max(a - 1, 0) : min(b + 1, v.size)] = True
    on = np.where(on_mask, v, np.nan)
    off = np.where(np.asarray(mask, dtype=np.bool_), np.nan, v)
    return on, off


def held_series(
    times: FloatArray, sample_times: FloatArray, values: FloatArray, max_age_s: float
) -> FloatArray:
    """`values` sampled at `sample_times` (increasing), held: at each of `times` the latest
    sample at or before it, NaN before the first or once older than max_age_s."""
    t = np.asarray(times, dtype=np.float64)
    st = np.asarray(sample_times, dtype=np.float64)
    if st.size == 0:
        return np.full(t.shape, np.nan)
    k = np.searchsorted(st, t + 1e-9, side="right") - 1  # a sample at a tick's own time counts
    last = np.maximum(k, 0)
    fresh = (k >= 0) & (t - st[last] <= max_age_s)
    return np.asarray(np.where(fresh, np.asarray(values, dtype=np.float64)[last], np.nan))


def avoiding_series(run: RunData) -> BoolArray:
    """(T, N): whether each vehicle had a threat constrained in its MPC at each tick (its
    recorded `active_constraints`, held DIAG_HOLD_S); False where none was recorded."""
    out = np.zeros((run.times.size, run.n), dtype=np.bool_)
    for row, agent_id in enumerate(run.ids):
        sample_times, values = run.diag_series("active_constraints", int(agent_id))
        held = held_series(run.times, sample_times, values, DIAG_HOLD_S)
        out[:, row] = np.nan_to_num(held) > 0.0
    return out


def snapshot_indices(times: FloatArray, count: int = 5) -> IntArray:
    """`count` ticks evenly spread in time, first and last included, without repeats."""
    if times.size == 0:
        return np.zeros(0, dtype=np.int64)
    wanted = np.linspace(times[0], times[-1], max(count, 1))
    idx = np.searchsorted(times, wanted).clip(0, times.size - 1)
    return np.unique(idx).astype(np.int64)


def subswarm_change_indices(subswarm: IntArray, count: int = 6) -> IntArray:
    """Ticks where the number of sub-swarms changes (the paper's snapshot instants), thinned to
    at most `count`; evenly spread ticks when it never changes."""
    t = subswarm.shape[0]
    if t == 0:
        return np.zeros(0, dtype=np.int64)
    groups = np.array([np.unique(row[row >= 0]).size for row in subswarm])
    changes = np.flatnonzero(np.diff(groups) != 0) + 1
    if changes.size == 0:
        return np.unique(np.linspace(0, t - 1, min(count, t)).astype(np.int64))
    pick = np.unique(np.linspace(0, changes.size - 1, min(count, changes.size)).astype(np.int64))
    return np.asarray(changes[pick], dtype=np.int64)


def distance_rows(ids: IntArray, wanted: Sequence[int] | None = None) -> list[int]:
    """Rows whose distance figures are drawn: the agents `wanted` (ids) that exist, else UAV 1
    (the first row) and the last one, as the paper's figures 17-18 do."""
    if ids.size < 2:
        return []
    if wanted is not None:
        return [int(np.flatnonzero(ids == w)[0]) for w in dict.fromkeys(wanted) if w in ids]
    return [0, int(ids.size - 1)]
