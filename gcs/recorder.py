"""Record a run with rerun, on simulation time, and read it back.

One `RunRecorder` per run, wrapping its own `rr.RecordingStream` (never the global one). Two
layers are written:

- for the viewer: `world/...` (map: obstacles, target, the vehicles as the instances of
  `world/uav`, DTG arcs, MPC predictions), `metrics/...`, `distances/...`, `controls/...`,
  `solver/...`, `state/...`, `events`. A per-vehicle quantity is one entity whose instances are
  the vehicles (one named line each in a plot), the distances one entity of every pair
  (`distances/pairs`) or, for a large swarm, of each vehicle's nearest neighbour
  (`distances/nearest`). A live run adds each agent's own diagnostics, `diag/<series>/<id>`
  (`DIAG_SERIES`), on the time of the agent's tick rather than the GCS's;
- for tools: `trace/mission` (static) and `trace/frame` (one row per tick), the `SwarmFrame`
  fields in float64, so `load_run` gives back exactly what was logged (the viewer layer stores
  positions as float32); `load_run` reads the `diag/` series back too.

Frames are buffered and sent column-wise every `batch_frames` ticks, by a worker thread: the
cost of a send is per entity (about one `log` call each), and the caller's loop (the simulator's
physics, the live ground station's watch) never waits for it. `flush()` and `close()` wait until
everything handed over is sent.
"""

from __future__ import annotations

import atexit
import logging
import math
import queue
import socket
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np
import pyarrow as pa  # type: ignore[import-untyped]  # rerun-sdk's own dependency
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray
from rerun.sinks import LogSinkLike

from gcs.metrics import pair_distances, pair_rows, pairwise_distances
from gcs.trace import BoolArray, FloatArray, IntArray, MissionGeometry, SwarmFrame

_log = logging.getLogger(__name__)

APPLICATION_ID = "meshswarm"
TIMELINE = "sim_time"

# Sub-swarm colours (matplotlib tab10), cycled by label.
SUBSWARM_COLORS: NDArray[np.uint8] = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)
SUBSWARM_COLORS.flags.writeable = False  # shared module constant: nobody may edit it
_VISIBLE_ARC_COLOR = (0, 170, 0)
_HIDDEN_ARC_COLOR = (150, 150, 150)
_OBSTACLE_COLOR = (220, 40, 40)
_TARGET_COLOR = (230, 160, 0)
_ARROW_SECONDS = 1.0
"""A heading arrow is the distance flown in this time at the current speed."""

# The trace/frame fields and their dtypes: the contract between RunRecorder and load_run.
_FRAME_FLOAT = ("positions", "speeds", "headings", "u_speed", "u_heading", "solve_ms", "predicted")
_FRAME_INT = ("arcs", "subswarm")
_FRAME_BOOL = ("arc_visible", "slack_used", "fallback")

DIAG_SERIES = (
    "solve_ms",
    "tick_ms",
    "slack",
    "fallback",
    "active_constraints",
    "visible_neighbours",
    "missed_deadlines",
)
"""An agent's per-tick diagnostics as recorded by a live run (`log_diag`): MPC solve and whole
tick time (ms), slack used and fallback flown (0/1), threats constrained, visible neighbours
and missed deadlines so far (counts)."""
_DIAG_FLUSH_SAMPLES = 20_000
"""Diagnostics buffered beyond this are sent whatever their time span (a memory bound)."""
_DiagBuffer = dict[tuple[str, int], list[tuple[float, float]]]
"""Buffered diagnostics: (series, agent id) -> (time, value) samples."""

VEHICLES_PATH = "world/uav"
"""The vehicles on the map: one instance each, in the row order of the frames."""
PREDICTED_PATH = "world/uav/predicted"
"""The MPC predictions: one strip per vehicle that has one."""
PAIRS_PATH = "distances/pairs"
"""Every pair's distance, one series per pair (i < j by row), up to `record_pairwise_max_n`..."""
NEAREST_PATH = "distances/nearest"
"""...beyond it each vehicle's distance to its nearest neighbour, one series per vehicle, and
the swarm's least separation."""
MIN_DISTANCE_PATH = "distances/min"
PER_VEHICLE_SERIES: tuple[tuple[str, str], ...] = (
    ("controls/u_heading", "u_heading"),
    ("controls/u_speed", "u_speed"),
    ("state/speed", "speeds"),
    ("solver/solve_ms", "solve_ms"),
    ("solver/slack", "slack_used"),
    ("solver/fallback", "fallback"),
)
"""(entity, SwarmFrame field) of the per-vehicle series: one entity each, one series a vehicle."""


def diag_path(series: str, agent_id: int) -> str:
    """Entity path of one agent's diagnostic series (one of `DIAG_SERIES`)."""
    return f"diag/{series}/{agent_id}"


def default_blueprint(*, live: bool = False) -> rrb.Blueprint:
    """Map on the left; d_mean, distances and solver health on the right; the rest in tabs, so
    `rerun run.rrd` opens ready to read. live: solver health from the agents' own diagnostics
    (and no controls tab: agents do not publish their command); else from the simulator's."""
    source = "diag" if live else "solver"
    health: list[rrb.TimeSeriesView] = [
        rrb.TimeSeriesView(origin=f"{source}/solve_ms", name="MPC solve ms"),
        rrb.TimeSeriesView(
            origin=source, contents=["$origin/slack/**", "$origin/fallback/**"],
            name="Slack / fallback",
        ),
    ]  # fmt: skip
    if live:
        health += [
            rrb.TimeSeriesView(origin="diag/tick_ms", name="Agent tick ms"),
            rrb.TimeSeriesView(origin="diag/active_constraints", name="Active constraints"),
            rrb.TimeSeriesView(origin="diag/visible_neighbours", name="Visible neighbours"),
            rrb.TimeSeriesView(origin="diag/missed_deadlines", name="Missed deadlines"),
        ]
    else:
        health += [
            rrb.TimeSeriesView(origin="controls/u_heading", name="u_psi"),
            rrb.TimeSeriesView(origin="controls/u_speed", name="u_V"),
        ]
    health.append(rrb.TimeSeriesView(origin="state/speed", name="Speed"))
    return rrb.Blueprint(
        rrb.Horizontal(
            # Origin at the root so the y-flip logged on "world" applies (a transform logged
            # at a view's own origin is not).
            rrb.Spatial2DView(origin="/", contents="/world/**", name="Map"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics", name="d_mean vs d_bar"),
                rrb.TimeSeriesView(origin="distances", name="Pairwise distances"),
                rrb.Tabs(*health),
                rrb.TextLogView(origin="events", name="Events"),
                row_shares=[2, 2, 2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


# ---------------------------------------------------------------------------------------------
# Sanitising: odd input is coerced, never raised on, so a recording never stops a run.


def _vec(a: Any, n: int, dtype: type, fill: Any) -> NDArray[Any]:
    """`a` as a 1-D array of length `n`: truncated or padded with `fill`."""
    flat: NDArray[Any] = np.asarray(a if a is not None else [], dtype=dtype).reshape(-1)
    out: NDArray[Any] = np.full(n, fill, dtype=dtype)
    k = min(n, flat.size)
    out[:k] = flat[:k]
    return out


def _n(frame: SwarmFrame) -> int:
    return int(frame.positions.shape[0])


def _sanitize(frame: SwarmFrame) -> SwarmFrame:
    positions = np.array(frame.positions, dtype=np.float64).reshape(-1, 2)
    n = positions.shape[0]
    arcs = np.array(frame.arcs if frame.arcs is not None else [], dtype=np.int64).reshape(-1, 2)
    visible = _vec(frame.arc_visible, arcs.shape[0], np.bool_, False)
    keep = np.all((arcs >= 0) & (arcs < n), axis=1)  # drop arcs naming rows that do not exist
    predicted = np.array(frame.predicted if frame.predicted is not None else [], dtype=np.float64)
    if n == 0 or predicted.size == 0 or predicted.size % (2 * n) != 0:
        predicted = np.full((n, 0, 2), np.nan)  # missing or malformed: no predictions
    else:
        predicted = predicted.reshape(n, -1, 2)
    return SwarmFrame(
        time_s=float(frame.time_s),
        positions=positions,
        speeds=_vec(frame.speeds, n, np.float64, np.nan),
        headings=_vec(frame.headings, n, np.float64, np.nan),
        u_speed=_vec(frame.u_speed, n, np.float64, np.nan),
        u_heading=_vec(frame.u_heading, n, np.float64, np.nan),
        arcs=arcs[keep],
        arc_visible=visible[keep],
        subswarm=_vec(frame.subswarm, n, np.int64, 0),
        predicted=predicted,
        solve_ms=_vec(frame.solve_ms, n, np.float64, np.nan),
        slack_used=_vec(frame.slack_used, n, np.bool_, False),
        fallback=_vec(frame.fallback, n, np.bool_, False),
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


# ---------------------------------------------------------------------------------------------
# Sinks: the .rrd file always; a viewer optionally (issue 5's --viewer / --connect).

SinkFactory = Callable[[rr.RecordingStream], Sequence[LogSinkLike]]
"""Called once with the recording when the recorder opens; returns the extra sinks (besides
the .rrd file)."""


def check_viewer_url(url: str) -> str:
    """`url` if rerun accepts it as a viewer's gRPC address (rerun+http://HOST:PORT/proxy);
    ValueError naming the problem otherwise."""
    try:
        rr.GrpcSink(url)  # parses the address; connects only once it is a recording's sink
    except RuntimeError as exc:
        raise ValueError(f"--connect {url!r}: {exc}") from None
    return url


def _rerun_executable() -> str | None:
    """The `rerun` beside the running interpreter (a venv's bin/ is often not on PATH)."""
    candidate = Path(sys.executable).parent / "rerun"
    return str(candidate) if candidate.is_file() else None


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def viewer_sinks(
    *, spawn: bool = False, connect_url: str | None = None, port: int = 9876
) -> SinkFactory:
    """Extra sinks for a live viewer: `spawn` starts a local viewer (left open for the user when
    the run ends) unless one already listens on `port`; `connect_url` streams to a running one
    (e.g. "rerun+http://127.0.0.1:9876/proxy")."""

    def factory(rec: rr.RecordingStream) -> list[LogSinkLike]:
        url = connect_url
        if spawn and url is None:
            rr.spawn(port=port, connect=False, recording=rec, executable_path=_rerun_executable())
            if not _listening(port):
                # e.g. no display: an unreachable sink would only hold up the end of the run
                _log.warning("recorder: the rerun viewer did not start; recording to file only")
                return []
            url = f"rerun+http://127.0.0.1:{port}/proxy"
        return [rr.GrpcSink(url)] if url is not None else []

    return factory


# ---------------------------------------------------------------------------------------------


class RunRecorder:
    """Records one run to `path` (.rrd) on the `sim_time` timeline.

    Use as a context manager (or call `close()`): what was logged reaches the file even when the
    run raises. Logging never raises on odd input; problems are logged and counted in `errors`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        recording_id: str | None = None,
        name: str | None = None,
        extra_sinks: SinkFactory | None = None,
        blueprint: rrb.Blueprint | None = None,
        batch_frames: int = 50,
        record_pairwise_max_n: int = 20,
        flush_timeout_s: float = 5.0,
        max_queued_batches: int = 64,
        drop_when_behind: bool = False,
        diag_batch_s: float = 2.0,
    ) -> None:
        """
        path: the .rrd file to write (overwritten).
        recording_id: rerun recording id; a random UUID if None.
        name: recording name shown in the viewer (e.g. "s1_n5-seed3").
        extra_sinks: more sinks next to the file, e.g. `viewer_sinks(spawn=True)`, called with
            the recording stream.
        blueprint: viewer layout; `default_blueprint()` if None.
        batch_frames: ticks buffered before they are sent column-wise; 1-5 for live viewing
            (a batch costs ~0.1-0.2 ms per entity, about 20 entities whatever N).
        record_pairwise_max_n: up to this N every pair's distance is a series; above it each
            vehicle's nearest-neighbour distance and the swarm's minimum are (the trace still
            holds every position).
        flush_timeout_s: the longest `flush()`/`close()` waits for the sinks (an unreachable
            viewer must not hold up the end of a run).
        max_queued_batches: batches waiting for the worker thread, at most.
        drop_when_behind: with that many waiting, drop a new batch (counted in `dropped_frames`
            and `dropped_diags`, and said in an event) rather than wait: for a live loop that
            must keep watching; otherwise the caller waits for the worker.
        diag_batch_s: diagnostics are sent once they span this much sim time: their cost is
            per series (50 agents have 350), whatever the samples, so a batch takes a few
            seconds' worth (the viewer sees them that much later).
        """
        self.path = Path(path)
        self.errors = 0
        self.dropped_frames = 0
        self.dropped_diags = 0
        self._errors_lock = threading.Lock()
        self._batch_frames = max(1, int(batch_frames))
        self._pairwise_max_n = record_pairwise_max_n
        self._flush_timeout_s = flush_timeout_s
        self._drop_when_behind = drop_when_behind
        self._ids: IntArray | None = None
        self._desired_distance = float("nan")
        self._aircraft_radius = 1.0
        self._buffer: list[SwarmFrame] = []
        self._diag_buffer: _DiagBuffer = {}
        self._diag_samples = 0
        self._diag_span = (math.inf, -math.inf)
        """Earliest and latest sim time buffered in `_diag_buffer`."""
        self._diag_batch_s = diag_batch_s
        self._last_time = 0.0
        self._styled: dict[str, list[str]] = {}
        """Series names logged per entity (the worker's own)."""
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(
            APPLICATION_ID,
            recording_id=recording_id or str(uuid.uuid4()),
            send_properties=True,
        )
        sinks: list[LogSinkLike] = [rr.FileSink(self.path)]
        if extra_sinks is not None:
            sinks.extend(extra_sinks(self.rec))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint or default_blueprint())
        if name:
            self.rec.send_recording_name(name)
        # log_time/log_tick would make two recordings of one seed differ; sim_time is the clock.
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self._queue: queue.Queue[_Batch | None] = queue.Queue(maxsize=max(1, max_queued_batches))
        # A daemon, so a recorder left open cannot hang the interpreter's exit; the atexit hook
        # still sends what it holds.
        self._worker = threading.Thread(target=self._work, name="run-recorder", daemon=True)
        self._worker.start()
        atexit.register(self.close)

    @property
    def thread_id(self) -> int | None:
        """Native id of the thread that sends the batches (a benchmark reads its CPU)."""
        return self._worker.native_id

    # -- context manager -----------------------------------------------------------------------

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None:
            self.log_event(
                self._last_time,
                f"run aborted: {exc_type.__name__ if exc_type else ''}: {exc}",
                level="ERROR",
            )
        self.close()

    # -- public API ----------------------------------------------------------------------------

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
                    colors=[_OBSTACLE_COLOR],
                    line_radii=[1.0],
                    draw_order=[10.0],
                ),
                static=True,
            )
            log(
                "world/target",
                rr.Points2D([target], colors=[_TARGET_COLOR], radii=[4.0], labels=["target"]),
                static=True,
            )
            log(
                "world/target/arrival",
                rr.Ellipses2D(
                    centers=[target],
                    half_sizes=[[mission.arrival_radius_m] * 2],
                    colors=[_TARGET_COLOR],
                    line_radii=[0.5],
                ),
                static=True,
            )
            log(
                "world/arcs/visible",
                rr.LineStrips2D.from_fields(
                    colors=[_VISIBLE_ARC_COLOR], radii=[0.6], draw_order=20.0
                ),
                static=True,
            )
            log(
                "world/arcs/hidden",
                rr.LineStrips2D.from_fields(
                    colors=[_HIDDEN_ARC_COLOR], radii=[0.3], draw_order=19.0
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

    def log_frame(self, frame: SwarmFrame) -> None:
        """One guidance tick. Buffered; handed to the worker every `batch_frames` ticks and on
        flush or close."""
        if self._closed:
            return
        try:
            f = _sanitize(frame)
            self._buffer.append(f)
            self._last_time = f.time_s
        except Exception:
            self._failed("log_frame")
            return
        if len(self._buffer) >= self._batch_frames:
            self._hand_over(frames=True, diags=self._diags_due(), wait=not self._drop_when_behind)

    def log_event(
        self, time_s: float, text: str, *, level: str = "INFO", agent_id: int | None = None
    ) -> None:
        """A text event (mode change, link lost, arming, ...) at `time_s` of sim_time."""
        if self._closed:
            return
        try:
            path = "events" if agent_id is None else f"events/uav/{agent_id}"
            prefix = "" if agent_id is None else f"[{agent_id}] "
            self.rec.set_time(TIMELINE, duration=float(time_s))
            self.rec.log(path, rr.TextLog(prefix + text, level=level))
        except Exception:
            self._failed("log_event")

    def log_diag(self, time_s: float, agent_id: int, values: Mapping[str, float]) -> None:
        """One agent's diagnostics at `time_s` (its own tick), series name (`DIAG_SERIES`) ->
        value. Buffered like the frames; unknown names and non-finite values are dropped."""
        if self._closed:
            return
        try:
            t = float(time_s)
            for name, value in values.items():
                v = float(value)
                if name in DIAG_SERIES and np.isfinite(v):
                    self._diag_buffer.setdefault((name, int(agent_id)), []).append((t, v))
                    self._diag_samples += 1
            if np.isfinite(t):
                self._diag_span = (min(self._diag_span[0], t), max(self._diag_span[1], t))
        except Exception:
            self._failed("log_diag")
        if self._diag_samples >= _DIAG_FLUSH_SAMPLES:
            self._hand_over(frames=False, diags=True, wait=not self._drop_when_behind)

    def flush(self) -> None:
        """Send the buffered frames and wait until they reach the sinks."""
        if self._closed:
            return
        self._hand_over(frames=True, diags=True, wait=True)
        self._queue.join()
        try:
            self.rec.flush(timeout_sec=self._flush_timeout_s)
        except Exception:
            self._failed("flush")

    def close(self) -> None:
        """Flush and finalise the file (its footer is written). Idempotent."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        self._queue.put(None)
        self._worker.join()
        atexit.unregister(self.close)
        try:
            # Replacing the sinks finalises the file sink (footer written, file closed).
            self.rec.disconnect()
        except Exception:
            self._failed("close")

    # -- internals -----------------------------------------------------------------------------

    def _failed(self, where: str) -> None:
        with self._errors_lock:  # the caller's thread and the worker both count
            self.errors += 1
            errors = self.errors
        # Full traceback once, then one line each time: a broken tick must not flood the log.
        _log.warning("recorder: %s failed (%d so far)", where, errors, exc_info=errors == 1)

    def _diags_due(self) -> bool:
        first, last = self._diag_span
        return last - first >= self._diag_batch_s

    def _hand_over(self, *, frames: bool, diags: bool, wait: bool) -> None:
        """The buffered frames and/or diagnostics to the worker; if it is that far behind and
        `wait` is False, they are dropped, counted and said in an event."""
        batch = _Batch(self._buffer if frames else [], self._diag_buffer if diags else {})
        if not batch.frames and not batch.diags:
            return
        samples = 0
        if frames:
            self._buffer = []
        if diags:
            self._diag_buffer, self._diag_span = {}, (math.inf, -math.inf)
            samples, self._diag_samples = self._diag_samples, 0
        try:
            self._queue.put(batch, block=wait)
        except queue.Full:
            self.dropped_frames += len(batch.frames)
            self.dropped_diags += samples
            self.log_event(
                self._last_time,
                f"recorder behind: {len(batch.frames)} frame(s) and {samples} diagnostic(s) not "
                f"recorded ({self.dropped_frames} frames, {self.dropped_diags} diagnostics so far)",
                level="WARN",
            )

    def _work(self) -> None:
        """The worker thread: send each batch, in order, until the closing None."""
        while (batch := self._queue.get()) is not None:
            try:
                if batch.diags:
                    self._send_diags(batch.diags)
                if batch.frames:
                    self._send_frames(batch.frames)
            except Exception:
                self._failed("send batch")
            finally:
                self._queue.task_done()
        self._queue.task_done()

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

    def _send_diags(self, diags: _DiagBuffer) -> None:
        for (name, agent_id), samples in sorted(diags.items()):
            path = diag_path(name, agent_id)
            data = np.array(samples, dtype=np.float64)
            self._send_series_rows(path, data[:, 0], list(data[:, 1:]), [f"{name} {agent_id}"])

    def _send_frames(self, frames: list[SwarmFrame]) -> None:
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
            (_FRAME_FLOAT, np.float64),
            (_FRAME_INT, np.int64),
            (_FRAME_BOOL, np.bool_),
        ):
            for name in names:
                add(name, [getattr(f, name) for f in frames], dtype)
        self._send("trace/frame", times, cols)

    def _send_map(self, frames: list[SwarmFrame], times: FloatArray) -> None:
        counts = [_n(f) for f in frames]  # the swarm may change size within a batch
        pos = np.concatenate([f.positions for f in frames])
        heading = np.concatenate([f.headings for f in frames])
        speed = np.nan_to_num(np.concatenate([f.speeds for f in frames]), nan=0.0)
        arrow = speed * _ARROW_SECONDS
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


@dataclass(frozen=True)
class _Batch:
    """What the worker sends at once: frames, and diagnostics keyed (series, agent id)."""

    frames: list[SwarmFrame]
    diags: _DiagBuffer


def _nearest_distances(positions: FloatArray) -> FloatArray:
    """(N, 2) positions -> (N,) each vehicle's distance to its nearest neighbour."""
    distance = pairwise_distances(positions)
    np.fill_diagonal(distance, np.inf)
    return np.asarray(distance.min(axis=1), dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# Read-back


@dataclass(frozen=True)
class RunData:
    """A recorded run as arrays; T ticks, N vehicles (row order of `mission.ids`)."""

    mission: MissionGeometry
    times: FloatArray
    """(T,) sim_time of each tick, seconds, increasing."""
    positions: FloatArray
    """(T, N, 2) metres; NaN where a vehicle was missing from a tick."""
    speeds: FloatArray
    headings: FloatArray
    u_speed: FloatArray
    u_heading: FloatArray
    solve_ms: FloatArray
    """(T, N) each; NaN where missing."""
    subswarm: IntArray
    slack_used: BoolArray
    fallback: BoolArray
    """(T, N) each."""
    d_mean: FloatArray
    """(T,) eq. 30 as logged."""
    arcs: list[IntArray] = field(repr=False)
    """Per tick, (M_t, 2) row-index pairs."""
    arc_visible: list[BoolArray] = field(repr=False)
    """Per tick, (M_t,) visibility of each arc."""
    predicted: list[FloatArray] = field(repr=False)
    """Per tick, (N, n_p, 2) predicted positions."""
    events: list[tuple[float, str, str]] = field(default_factory=list, repr=False)
    """(time_s, level, text) of every logged event, in time order."""
    diag: dict[tuple[str, int], tuple[FloatArray, FloatArray]] = field(
        default_factory=dict, repr=False
    )
    """(series, agent id) -> (times, values) of a live run's agent diagnostics, in time order."""

    def diag_series(self, series: str, agent_id: int) -> tuple[FloatArray, FloatArray]:
        """(times, values) of one agent's diagnostic series; empty if it was not recorded."""
        empty = np.zeros(0, dtype=np.float64)
        return self.diag.get((series, agent_id), (empty, empty))

    @property
    def n(self) -> int:
        return int(self.positions.shape[1])

    @property
    def ids(self) -> IntArray:
        return self.mission.ids

    def frame(self, k: int) -> SwarmFrame:
        """Tick `k` as the SwarmFrame that was logged (for metrics computed from a recording)."""
        return SwarmFrame(
            time_s=float(self.times[k]),
            positions=self.positions[k],
            speeds=self.speeds[k],
            headings=self.headings[k],
            u_speed=self.u_speed[k],
            u_heading=self.u_heading[k],
            arcs=self.arcs[k],
            arc_visible=self.arc_visible[k],
            subswarm=self.subswarm[k],
            predicted=self.predicted[k],
            solve_ms=self.solve_ms[k],
            slack_used=self.slack_used[k],
            fallback=self.fallback[k],
            d_mean_m=float(self.d_mean[k]),
        )


def _column_rows(batch: Any, name: str) -> list[NDArray[Any]] | None:
    """The rows of a list-typed component column as numpy arrays, or None if absent."""
    if name not in batch.schema.names:
        return None
    col = batch.column(name)
    return [np.asarray(v if v is not None else []) for v in col.to_pylist()]


def verify_recording(path: str | Path, timeout_s: float = 120.0) -> str:
    """The rerun viewer's own check (`rerun rrd verify`) that a recording loads and every chunk,
    the blueprint's included, is interpreted: what the viewer would do, without a display.
    Returns its report; raises ValueError with it if the check fails."""
    cli = Path(sys.executable).with_name("rerun")  # rerun-sdk installs it beside python
    command = [str(cli) if cli.exists() else "rerun", "rrd", "verify", str(path)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ValueError(f"cannot run {' '.join(command)}: {exc}") from exc
    report = (done.stdout + done.stderr).strip()
    if done.returncode != 0:
        raise ValueError(f"{path}: rerun rrd verify failed ({done.returncode}): {report[-2000:]}")
    return report


def load_run(path: str | Path) -> RunData:
    """Read a recording written by `RunRecorder` back into arrays.

    Raises ValueError if the file holds no meshswarm trace. Works on a file whose writer died
    (no footer), as far as the data reached the disk.
    """
    reader = rr.chunk.RrdReader(Path(path))
    mission_row: dict[str, NDArray[Any]] = {}
    frame_rows: dict[str, list[NDArray[Any]]] = {}
    events: list[tuple[float, str, str]] = []
    diag: dict[tuple[str, int], list[tuple[FloatArray, FloatArray]]] = {}
    for chunk in reader.stream():
        entity = chunk.entity_path
        if entity == "/trace/mission":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                rows = _column_rows(batch, name)
                if rows and batch.schema.field(name).metadata.get(b"rerun:kind") == b"data":
                    mission_row[name] = rows[-1]
        elif entity == "/trace/frame":
            batch = chunk.to_record_batch()
            n_rows = batch.num_rows
            for name in batch.schema.names:
                if batch.schema.field(name).metadata.get(b"rerun:kind") != b"data":
                    continue
                rows = _column_rows(batch, name)
                if rows is not None:
                    frame_rows.setdefault(name, []).extend(rows)
            # a component absent from a whole chunk (all empty) still has one row per tick
            for name in (*_FRAME_FLOAT, *_FRAME_INT, *_FRAME_BOOL):
                if name not in batch.schema.names:
                    frame_rows.setdefault(name, []).extend([np.zeros(0)] * n_rows)
        elif entity.startswith("/events") and not chunk.is_static:
            events.extend(_read_events(chunk))
        elif entity.startswith("/diag/") and not chunk.is_static:
            series = _read_diag(chunk)
            if series is not None:
                diag.setdefault(series[0], []).append(series[1])
    if "time_s" not in frame_rows and not mission_row:
        raise ValueError(f"{path}: no meshswarm trace (trace/mission, trace/frame) found")
    mission = _mission_from_row(mission_row)
    run = _assemble(mission, frame_rows, sorted(events, key=lambda e: e[0]))
    for key, parts in diag.items():
        times = np.concatenate([t for t, _ in parts])
        values = np.concatenate([v for _, v in parts])
        order = np.argsort(times, kind="stable")
        run.diag[key] = (times[order], values[order])
    return run


def _read_diag(chunk: Any) -> tuple[tuple[str, int], tuple[FloatArray, FloatArray]] | None:
    """((series, agent id), (times, values)) of one `/diag/<series>/<id>` chunk, or None."""
    parts = chunk.entity_path.split("/")
    batch = chunk.to_record_batch()
    names = batch.schema.names
    if len(parts) != 4 or parts[2] not in DIAG_SERIES or not parts[3].isdigit():
        return None
    if TIMELINE not in names or "Scalars:scalars" not in names:
        return None
    t_ns = batch.column(TIMELINE).cast("int64").to_pylist()
    rows = batch.column("Scalars:scalars").to_pylist()
    pairs = [
        (t * 1e-9, float(v[0])) for t, v in zip(t_ns, rows, strict=True) if t is not None and v
    ]
    data = np.array(pairs, dtype=np.float64).reshape(-1, 2)
    return (parts[2], int(parts[3])), (data[:, 0], data[:, 1])


def _read_events(chunk: Any) -> list[tuple[float, str, str]]:
    batch = chunk.to_record_batch()
    names = batch.schema.names
    if TIMELINE not in names or "TextLog:text" not in names:
        return []
    t_ns = batch.column(TIMELINE).cast("int64").to_pylist()
    texts = batch.column("TextLog:text").to_pylist()
    levels = (
        batch.column("TextLog:level").to_pylist()
        if "TextLog:level" in names
        else [None] * len(texts)
    )
    out: list[tuple[float, str, str]] = []
    for t, text, level in zip(t_ns, texts, levels, strict=True):
        if t is None or not text:
            continue
        out.append((t * 1e-9, str(level[0]) if level else "", str(text[0])))
    return out


def _scalar(row: Mapping[str, NDArray[Any]], name: str, default: float) -> float:
    v = row.get(name)
    return float(v[0]) if v is not None and v.size else default


def _mission_from_row(row: Mapping[str, NDArray[Any]]) -> MissionGeometry:
    name = row.get("name")
    return MissionGeometry(
        name=str(name[0]) if name is not None and name.size else "",
        target=np.asarray(row.get("target", np.full(2, np.nan)), dtype=np.float64),
        arrival_radius_m=_scalar(row, "arrival_radius_m", float("nan")),
        obstacles=np.asarray(row.get("obstacles", np.zeros(0)), dtype=np.float64).reshape(-1, 3),
        desired_distance_m=_scalar(row, "desired_distance_m", float("nan")),
        aircraft_radius_m=_scalar(row, "aircraft_radius_m", float("nan")),
        ids=np.asarray(row.get("ids", np.zeros(0)), dtype=np.int64),
    )


def _stack(
    rows: list[NDArray[Any]], order: IntArray, width: int, dtype: type, fill: Any
) -> NDArray[Any]:
    """Per-tick rows (possibly ragged) -> (T, width) padded with `fill`."""
    return np.array([_vec(rows[k], width, dtype, fill) for k in order], dtype=dtype).reshape(
        len(order), width
    )


def _assemble(
    mission: MissionGeometry,
    rows: dict[str, list[NDArray[Any]]],
    events: list[tuple[float, str, str]],
) -> RunData:
    t_rows = rows.get("time_s", [])
    times = np.array([r[0] if r.size else np.nan for r in t_rows], dtype=np.float64)
    order = np.argsort(times, kind="stable").astype(np.int64)
    times = times[order]
    n_seen = max((r.size // 2 for r in rows.get("positions", [])), default=0)
    n = mission.ids.size if mission.ids.size else n_seen
    if not mission.ids.size:
        mission = MissionGeometry(
            **{**mission.__dict__, "ids": np.arange(1, n + 1, dtype=np.int64)}
        )

    def get(name: str) -> list[NDArray[Any]]:
        r = rows.get(name, [])
        return r + [np.zeros(0)] * (len(t_rows) - len(r))

    positions = _stack(get("positions"), order, 2 * n, np.float64, np.nan).reshape(-1, n, 2)
    per_vehicle = {
        name: _stack(get(name), order, n, np.float64, np.nan)
        for name in ("speeds", "headings", "u_speed", "u_heading", "solve_ms")
    }
    arcs_rows, vis_rows, pred_rows = get("arcs"), get("arc_visible"), get("predicted")
    n_pred = get("n_pred")
    arcs = [np.asarray(arcs_rows[k], dtype=np.int64).reshape(-1, 2) for k in order]
    visible = [_vec(vis_rows[k], arcs[j].shape[0], np.bool_, False) for j, k in enumerate(order)]
    predicted: list[FloatArray] = []
    for k in order:
        n_p = int(n_pred[k][0]) if n_pred[k].size else 0
        p = np.asarray(pred_rows[k], dtype=np.float64)
        predicted.append(
            p.reshape(n, n_p, 2) if n_p and p.size == n * n_p * 2 else np.full((n, 0, 2), np.nan)
        )
    return RunData(
        mission=mission,
        times=times,
        positions=positions,
        speeds=per_vehicle["speeds"],
        headings=per_vehicle["headings"],
        u_speed=per_vehicle["u_speed"],
        u_heading=per_vehicle["u_heading"],
        solve_ms=per_vehicle["solve_ms"],
        subswarm=_stack(get("subswarm"), order, n, np.int64, -1),
        slack_used=_stack(get("slack_used"), order, n, np.bool_, False),
        fallback=_stack(get("fallback"), order, n, np.bool_, False),
        d_mean=np.array(
            [_vec(get("d_mean_m")[k], 1, np.float64, np.nan)[0] for k in order], dtype=np.float64
        ),
        arcs=arcs,
        arc_visible=visible,
        predicted=predicted,
        events=events,
    )
