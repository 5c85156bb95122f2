"""How a run becomes rerun entities, for `RunRecorder`: a logged frame sanitised, the static
mission layer, and the column-wise sends of buffered frames and diagnostics (on the recorder's
worker thread). The entity layout itself is `gcs.record.schema`'s."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pyarrow as pa  # type: ignore[import-untyped]  # rerun-sdk's own dependency
import rerun as rr
from numpy.typing import NDArray

from gcs.metrics import pair_distances, pair_rows, pairwise_distances
from gcs.record.schema import (
    ARROW_SECONDS,
    FRAME_BOOL,
    FRAME_FLOAT,
    FRAME_INT,
    HIDDEN_ARC_COLOR,
    MIN_DISTANCE_PATH,
    NEAREST_PATH,
    OBSTACLE_COLOR,
    PAIRS_PATH,
    PER_VEHICLE_SERIES,
    PREDICTED_PATH,
    SUBSWARM_COLORS,
    TARGET_COLOR,
    TIMELINE,
    VEHICLES_PATH,
    VISIBLE_ARC_COLOR,
    diag_path,
    fit_length,
)
from gcs.trace import FloatArray, IntArray, MissionGeometry, SwarmFrame

DiagBuffer = dict[tuple[str, int], list[tuple[float, float]]]
"""Buffered diagnostics: (series, agent id) -> (time, value) samples."""


# ---------------------------------------------------------------------------------------------
# Sanitising (odd input is coerced, never raised on, so a recording never stops a run) and the
# per-frame geometry the sends need.


def _n(frame: SwarmFrame) -> int:
    return int(frame.positions.shape[0])


def sanitize(frame: SwarmFrame) -> SwarmFrame:
    """`frame` with every field of the shape and dtype the recording expects."""
    positions = np.array(frame.positions, dtype=np.float64).reshape(-1, 2)
    n = positions.shape[0]
    arcs = np.array(frame.arcs if frame.arcs is not None else [], dtype=np.int64).reshape(-1, 2)
    visible = fit_length(frame.arc_visible, arcs.shape[0], np.bool_, False)
    keep = np.all((arcs >= 0) & (arcs < n), axis=1)  # drop arcs naming rows that do not exist
    predicted = np.array(frame.predicted if frame.predicted is not None else [], dtype=np.float64)
    if n == 0 or predicted.size == 0 or predicted.size % (2 * n) != 0:
        predicted = np.full((n, 0, 2), np.nan)  # missing or malformed: no predictions
    else:
        predicted = predicted.reshape(n, -1, 2)
    return SwarmFrame(
        time_s=float(frame.time_s),
        positions=positions,
        speeds=fit_length(frame.speeds, n, np.float64, np.nan),
        headings=fit_length(frame.headings, n, np.float64, np.nan),
        u_speed=fit_length(frame.u_speed, n, np.float64, np.nan),
        u_heading=fit_length(frame.u_heading, n, np.float64, np.nan),
        arcs=arcs[keep],
        arc_visible=visible[keep],
        subswarm=fit_length(frame.subswarm, n, np.int64, 0),
        predicted=predicted,
        solve_ms=fit_length(frame.solve_ms, n, np.float64, np.nan),
        slack_used=fit_length(frame.slack_used, n, np.bool_, False),
        fallback=fit_length(frame.fallback, n, np.bool_, False),
        d_mean_m=float(frame.d_mean_m) if frame.d_mean_m is not None else float("nan"),
    )


def _arrow(values: NDArray[Any]) -> Any:
    """A typed arrow array: rerun cannot infer the type of an empty numpy array and would drop
    the component (e.g. a mission without obstacles, a batch of ticks without arcs)."""
    return pa.array(values, type=pa.from_numpy_dtype(values.dtype))


def _subswarm_colors(labels: IntArray) -> NDArray[np.uint8]:
    return SUBSWARM_COLORS[np.mod(labels, len(SUBSWARM_COLORS))]


def _arc_segments(f: SwarmFrame, visible: bool) -> list[FloatArray]:
    sel = f.arcs[f.arc_visible == visible]
    return [f.positions[[i, j]] for i, j in sel]


def _nearest_distances(positions: FloatArray) -> FloatArray:
    """(N, 2) positions -> (N,) each vehicle's distance to its nearest neighbour."""
    distance = pairwise_distances(positions)
    np.fill_diagonal(distance, np.inf)
    return np.asarray(distance.min(axis=1), dtype=np.float64)


# ---------------------------------------------------------------------------------------------


class Encoder:
    """Writes one recording's entities to `rec`: `log_mission` from the caller's thread (before
    the frames), `send_frames` and `send_diags` from the worker's. A send that fails is counted
    through `failed` and does not stop the other entities of its batch."""

    def __init__(
        self, rec: rr.RecordingStream, *, pairwise_max_n: int, failed: Callable[[str], None]
    ) -> None:
        self.rec = rec
        self._pairwise_max_n = pairwise_max_n
        self._failed = failed
        self._ids: IntArray | None = None
        self._desired_distance = float("nan")
        self._aircraft_radius = 1.0
        self._styled: dict[str, list[str]] = {}
        """Series names logged per entity (the worker's own)."""

    def log_mission(self, mission: MissionGeometry) -> None:
        """Static data: obstacles, target, arrival circle, ids; call once before the frames."""
        try:
            self._ids = np.asarray(mission.ids, dtype=np.int64).reshape(-1)
            self._desired_distance = float(mission.desired_distance_m)
            self._aircraft_radius = float(mission.aircraft_radius_m)
            obstacles = np.asarray(mission.obstacles, dtype=np.float64).reshape(-1, 3)
            target = np.asarray(mission.target, dtype=np.float64).reshape(2)
            log = self.rec.log
            # Rotate the map half a turn about x: the 2D view draws y down, the mission frame
            # has y north.
            log(
                "world",
                rr.Transform3D(rotation=rr.RotationAxisAngle(axis=[1, 0, 0], degrees=180.0)),
                static=True,
            )
            log(
                "world/obstacles",
                rr.Ellipses2D(
                    centers=obstacles[:, :2],
                    half_sizes=np.repeat(obstacles[:, 2:3], 2, axis=1),
                    colors=[OBSTACLE_COLOR],
                    line_radii=[1.0],
                    draw_order=[10.0],
                ),
                static=True,
            )
            log(
                "world/target",
                rr.Points2D([target], colors=[TARGET_COLOR], radii=[4.0], labels=["target"]),
                static=True,
            )
            log(
                "world/target/arrival",
                rr.Ellipses2D(
                    centers=[target],
                    half_sizes=[[mission.arrival_radius_m] * 2],
                    colors=[TARGET_COLOR],
                    line_radii=[0.5],
                ),
                static=True,
            )
            log(
                "world/arcs/visible",
                rr.LineStrips2D.from_fields(
                    colors=[VISIBLE_ARC_COLOR], radii=[0.6], draw_order=20.0
                ),
                static=True,
            )
            log(
                "world/arcs/hidden",
                rr.LineStrips2D.from_fields(
                    colors=[HIDDEN_ARC_COLOR], radii=[0.3], draw_order=19.0
                ),
                static=True,
            )
            log(
                VEHICLES_PATH,
                rr.Points2D.from_fields(
                    labels=[str(k) for k in self._ids],
                    show_labels=True,  # the viewer would hide the labels of a large swarm
                    radii=[self._aircraft_radius],  # one value: it holds for every instance
                    draw_order=30.0,
                ),
                static=True,
            )
            log(
                "metrics/d_bar",
                rr.SeriesLines(names=["d_bar"], colors=[[220, 40, 40]]),
                static=True,
            )
            log(
                "metrics/d_mean",
                rr.SeriesLines(names=["d_mean"], colors=[[31, 119, 180]]),
                static=True,
            )
            log(
                "trace/mission",
                rr.AnyValues(
                    name=mission.name,
                    target=_arrow(target),
                    arrival_radius_m=float(mission.arrival_radius_m),
                    obstacles=_arrow(obstacles.reshape(-1)),
                    desired_distance_m=self._desired_distance,
                    aircraft_radius_m=self._aircraft_radius,
                    ids=_arrow(self._ids),
                    drop_untyped_nones=False,
                ),
                static=True,
            )
        except Exception:
            self._failed("log_mission")

    def _vehicle_ids(self, n: int) -> IntArray:
        if self._ids is not None and self._ids.size == n:
            return self._ids
        return np.arange(1, n + 1, dtype=np.int64)

    def _send(self, path: str, times: FloatArray, columns: Sequence[rr.ComponentColumn]) -> None:
        try:
            self.rec.send_columns(
                path, indexes=[rr.TimeColumn(TIMELINE, duration=times)], columns=columns
            )
        except Exception:
            self._failed(f"send {path}")

    def _style(self, path: str, names: list[str]) -> None:
        """Name the series of an entity (static), once per set of names."""
        if self._styled.get(path) != names:
            self._styled[path] = names
            self.rec.log(path, rr.SeriesLines(names=names), static=True)

    def _send_series_rows(
        self, path: str, times: FloatArray, rows: Sequence[NDArray[Any]], names: list[str]
    ) -> None:
        """One entity of several series: row k holds every series' value at times[k]."""
        try:
            self._style(path, names)
        except Exception:
            self._failed(f"style {path}")
        flat = np.concatenate([np.asarray(r, dtype=np.float64).reshape(-1) for r in rows])
        columns = rr.Scalars.columns(scalars=flat).partition([np.size(r) for r in rows])
        self._send(path, times, list(columns))

    def send_diags(self, diags: DiagBuffer) -> None:
        """Buffered diagnostics: one entity per (series, agent id)."""
        for (name, agent_id), samples in sorted(diags.items()):
            path = diag_path(name, agent_id)
            data = np.array(samples, dtype=np.float64)
            self._send_series_rows(path, data[:, 0], list(data[:, 1:]), [f"{name} {agent_id}"])

    def send_frames(self, frames: list[SwarmFrame]) -> None:
        """Sanitised frames, column-wise: the trace, the map, the plotted series."""
        times = np.array([f.time_s for f in frames], dtype=np.float64)
        self._send_trace(frames, times)
        self._send_map(frames, times)
        self._send_series(frames, times)

    def _send_trace(self, frames: list[SwarmFrame], times: FloatArray) -> None:
        cols: list[rr.ComponentColumn] = []

        def add(name: str, parts: list[NDArray[Any]], dtype: type) -> None:
            flat: NDArray[Any] = np.concatenate([p.reshape(-1) for p in parts]).astype(dtype)
            col = rr.AnyBatchValue.column(name, _arrow(flat), drop_untyped_nones=False)
            if col is not None:
                cols.append(col.partition([p.size for p in parts]))

        add("time_s", [np.array([f.time_s]) for f in frames], np.float64)
        add("d_mean_m", [np.array([f.d_mean_m]) for f in frames], np.float64)
        add("n_pred", [np.array([f.predicted.shape[1]]) for f in frames], np.int64)
        for names, dtype in (
            (FRAME_FLOAT, np.float64),
            (FRAME_INT, np.int64),
            (FRAME_BOOL, np.bool_),
        ):
            for name in names:
                add(name, [getattr(f, name) for f in frames], dtype)
        self._send("trace/frame", times, cols)

    def _send_map(self, frames: list[SwarmFrame], times: FloatArray) -> None:
        counts = [_n(f) for f in frames]  # the swarm may change size within a batch
        pos = np.concatenate([f.positions for f in frames])
        heading = np.concatenate([f.headings for f in frames])
        speed = np.nan_to_num(np.concatenate([f.speeds for f in frames]), nan=0.0)
        arrow = speed * ARROW_SECONDS
        vec = np.column_stack((arrow * np.cos(heading), arrow * np.sin(heading)))
        colors = _subswarm_colors(np.concatenate([f.subswarm for f in frames]))
        self._send(
            VEHICLES_PATH,
            times,
            [
                *rr.Points2D.columns(positions=pos, colors=colors).partition(counts),
                *rr.Arrows2D.columns(
                    origins=pos, vectors=np.nan_to_num(vec), colors=colors
                ).partition(counts),
            ],
        )
        strips: list[FloatArray] = []
        per_frame: list[int] = []
        for f in frames:
            row = [p[np.isfinite(p).all(axis=1)] for p in f.predicted]
            row = [p for p in row if p.shape[0] >= 2]
            strips.extend(row)
            per_frame.append(len(row))
        self._send(
            PREDICTED_PATH,
            times,
            list(rr.LineStrips2D.columns(strips=strips).partition(per_frame)),
        )
        for visible, leaf in ((True, "visible"), (False, "hidden")):
            segs = [_arc_segments(f, visible) for f in frames]
            flat = [s for row in segs for s in row]
            self._send(
                f"world/arcs/{leaf}",
                times,
                list(rr.LineStrips2D.columns(strips=flat).partition([len(r) for r in segs])),
            )

    def _send_series(self, frames: list[SwarmFrame], times: FloatArray) -> None:
        def scalars(path: str, values: FloatArray) -> None:
            self._send(path, times, list(rr.Scalars.columns(scalars=values)))

        scalars("metrics/d_mean", np.array([f.d_mean_m for f in frames]))
        scalars("metrics/d_bar", np.full(len(frames), self._desired_distance))
        n = max(_n(f) for f in frames)
        ids = [int(k) for k in self._vehicle_ids(n)]
        for path, attr in PER_VEHICLE_SERIES:
            rows = [np.asarray(getattr(f, attr), dtype=np.float64) for f in frames]
            self._send_series_rows(path, times, rows, [f"{attr} {k}" for k in ids])
        if n < 2:
            return
        if n <= self._pairwise_max_n:
            names = [f"d({ids[i]},{ids[j]})" for i, j in zip(*pair_rows(n), strict=True)]
            rows = [pair_distances(f.positions) for f in frames]
            self._send_series_rows(PAIRS_PATH, times, rows, names)
            return
        nearest = [_nearest_distances(f.positions) for f in frames]
        self._send_series_rows(NEAREST_PATH, times, nearest, [f"nearest {k}" for k in ids])
        lowest = [np.min(r, initial=np.inf, keepdims=True) for r in nearest]
        self._send_series_rows(MIN_DISTANCE_PATH, times, lowest, ["min separation"])
