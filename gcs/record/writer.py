"""`RunRecorder`: one run's recording, written by a worker thread.

Frames are buffered and sent column-wise every `batch_frames` ticks, by a worker thread: the
cost of a send is per entity (about one `log` call each), and the caller's loop (the simulator's
physics, the live ground station's watch) never waits for it. `flush()` and `close()` wait until
everything handed over is sent. What a batch becomes in rerun is `gcs.record.encode`'s.
"""

from __future__ import annotations

import atexit
import logging
import math
import queue
import threading
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.sinks import LogSinkLike

from gcs.record.blueprint import default_blueprint
from gcs.record.encode import DiagBuffer, Encoder, sanitize
from gcs.record.schema import APPLICATION_ID, DIAG_SERIES, TIMELINE
from gcs.record.viewer import SinkFactory
from gcs.trace import MissionGeometry, SwarmFrame

_log = logging.getLogger(__name__)

_DIAG_FLUSH_SAMPLES = 20_000
"""Diagnostics buffered beyond this are sent whatever their time span (a memory bound)."""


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
        self._flush_timeout_s = flush_timeout_s
        self._drop_when_behind = drop_when_behind
        self._buffer: list[SwarmFrame] = []
        self._diag_buffer: DiagBuffer = {}
        self._diag_samples = 0
        self._diag_span = (math.inf, -math.inf)
        """Earliest and latest sim time buffered in `_diag_buffer`."""
        self._diag_batch_s = diag_batch_s
        self._last_time = 0.0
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
        self._encoder = Encoder(self.rec, pairwise_max_n=record_pairwise_max_n, failed=self._failed)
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
        self._encoder.log_mission(mission)

    def log_frame(self, frame: SwarmFrame) -> None:
        """One guidance tick. Buffered; handed to the worker every `batch_frames` ticks and on
        flush or close."""
        if self._closed:
            return
        try:
            f = sanitize(frame)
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

    def _send_diags(self, diags: DiagBuffer) -> None:
        """On the worker thread (a seam the tests stall or count)."""
        self._encoder.send_diags(diags)

    def _send_frames(self, frames: list[SwarmFrame]) -> None:
        """On the worker thread (a seam the tests stall or count)."""
        self._encoder.send_frames(frames)


@dataclass(frozen=True)
class _Batch:
    """What the worker sends at once: frames, and diagnostics keyed (series, agent id)."""

    frames: list[SwarmFrame]
    diags: DiagBuffer
