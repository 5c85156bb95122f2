"""RunRecorder writes what the viewer and the tools need; load_run gives back what was logged."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr

from gcs.metrics import pairwise_distances
from gcs.record import (
    DIAG_SERIES,
    MIN_DISTANCE_PATH,
    NEAREST_PATH,
    PAIRS_PATH,
    PER_VEHICLE_SERIES,
    PREDICTED_PATH,
    VEHICLES_PATH,
    RunRecorder,
    check_viewer_url,
    default_blueprint,
    diag_path,
    load_run,
    verify_recording,
)
from gcs.trace import FloatArray, MissionGeometry, SwarmFrame

IDS = np.array([3, 5, 7, 9], dtype=np.int64)
OBSTACLES = np.array([[50.0, 20.0, 6.0], [400.0, 400.0, 30.0]])


def _mission(ids: np.ndarray = IDS) -> MissionGeometry:
    return MissionGeometry(
        name="synthetic",
        target=np.array([500.0, 450.0]),
        arrival_radius_m=25.0,
        obstacles=OBSTACLES,
        desired_distance_m=40.0,
        aircraft_radius_m=1.5,
        ids=ids,
    )


def _segment_hits_circle(a: FloatArray, b: FloatArray, c: FloatArray, r: float) -> bool:
    ab = b - a
    s = float(np.clip(np.dot(c - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return bool(np.linalg.norm(a + s * ab - c) < r)


def _frames(n_ticks: int = 6, dt: float = 0.2) -> list[SwarmFrame]:
    """Four vehicles flying east in a square; obstacle 0 sits between rows 0 and 3."""
    rng = np.random.default_rng(7)
    base = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 40.0], [100.0, 40.0]])
    arcs = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [0, 3], [1, 3]], dtype=np.int64)
    frames = []
    for k in range(n_ticks):
        pos = base + np.array([0.5 * k, 0.0]) + rng.normal(scale=0.01, size=base.shape)
        visible = np.array(
            [
                not _segment_hits_circle(pos[i], pos[j], OBSTACLES[0, :2], OBSTACLES[0, 2])
                for i, j in arcs
            ]
        )
        predicted = pos[:, None, :] + np.arange(1, 11)[None, :, None] * np.array([3.0, 0.1])
        predicted[2] = np.nan  # agent 7 computed nothing this tick
        frames.append(
            SwarmFrame(
                time_s=k * dt,
                positions=pos,
                speeds=np.full(4, 15.0) + k,
                headings=np.array([0.0, 0.1, -0.1, np.pi / 2]),
                u_speed=rng.normal(size=4),
                u_heading=rng.normal(size=4) * 0.1,
                arcs=arcs,
                arc_visible=visible,
                subswarm=np.array([0, 0, 0, 1 if k % 2 else 0]),
                predicted=predicted,
                solve_ms=rng.uniform(0.1, 0.9, size=4),
                slack_used=np.array([False, k == 2, False, False]),
                fallback=np.array([False, False, False, k == 4]),
                d_mean_m=40.0 + 0.1 * k,
            )
        )
    return frames


def _record(path: Path, frames: list[SwarmFrame], **kw: Any) -> RunRecorder:
    with RunRecorder(path, recording_id="test-run", name="synthetic", **kw) as rec:
        rec.log_mission(_mission())
        for f in frames:
            rec.log_frame(f)
    return rec


def test_synthetic_frames_hide_one_arc() -> None:
    # The fixture itself: the obstacle must hide the arc between rows 0 and 3, only that one.
    for f in _frames():
        assert list(f.arc_visible) == [True, True, True, True, False, True]


@pytest.mark.parametrize("batch_frames", [1, 4, 50])
def test_read_back_equals_logged(tmp_path: Path, batch_frames: int) -> None:
    frames = _frames()
    rec = _record(tmp_path / "run.rrd", frames, batch_frames=batch_frames)
    assert rec.errors == 0
    run = load_run(tmp_path / "run.rrd")

    np.testing.assert_array_equal(run.times, [f.time_s for f in frames])
    np.testing.assert_array_equal(run.positions, np.array([f.positions for f in frames]))
    for name in (
        "speeds",
        "headings",
        "u_speed",
        "u_heading",
        "solve_ms",
        "subswarm",
        "slack_used",
        "fallback",
    ):
        np.testing.assert_array_equal(
            getattr(run, name), [getattr(f, name) for f in frames], err_msg=name
        )
    np.testing.assert_array_equal(run.d_mean, [f.d_mean_m for f in frames])
    for k, f in enumerate(frames):
        back = run.frame(k)
        for name in SwarmFrame.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(back, name), getattr(f, name), err_msg=name)
        np.testing.assert_array_equal(run.arcs[k], f.arcs)
        np.testing.assert_array_equal(run.arc_visible[k], f.arc_visible)
        np.testing.assert_array_equal(run.predicted[k], f.predicted)  # NaN rows included
    assert run.mission.name == "synthetic"
    np.testing.assert_array_equal(run.mission.obstacles, OBSTACLES)
    np.testing.assert_array_equal(run.mission.target, [500.0, 450.0])
    np.testing.assert_array_equal(run.ids, IDS)
    assert run.mission.arrival_radius_m == 25.0
    assert run.mission.desired_distance_m == 40.0
    assert run.mission.aircraft_radius_m == 1.5


def _entity_chunks(path: Path) -> dict[str, list[rr.chunk.Chunk]]:
    out: dict[str, list[rr.chunk.Chunk]] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _rows(chunks: list[rr.chunk.Chunk], component: str) -> list[Any]:
    """The rows of one component over an entity's temporal chunks, in time order."""
    rows: list[tuple[int, Any]] = []
    for c in chunks:
        if c.is_static:
            continue
        batch = c.to_record_batch()
        times = batch.column("sim_time").cast("int64").to_pylist()
        rows.extend(zip(times, batch.column(component).to_pylist(), strict=True))
    return [v for _, v in sorted(rows, key=lambda r: r[0])]


def _series_names(chunks: list[rr.chunk.Chunk]) -> list[str]:
    (static,) = [c for c in chunks if c.is_static]
    return list(static.to_record_batch().column("SeriesLines:names").to_pylist()[-1])


def test_viewer_entities_one_per_quantity(tmp_path: Path) -> None:
    frames = _frames()
    _record(tmp_path / "run.rrd", frames)
    chunks = _entity_chunks(tmp_path / "run.rrd")
    # The vehicles: one instance each, labelled with their ids, the positions as logged.
    positions = _rows(chunks["/" + VEHICLES_PATH], "Points2D:positions")
    np.testing.assert_allclose(positions, [f.positions for f in frames], atol=1e-4)
    (labels,) = [c for c in chunks["/" + VEHICLES_PATH] if c.is_static]
    assert labels.to_record_batch().column("Points2D:labels").to_pylist()[-1] == [
        str(k) for k in IDS
    ]
    # Agent 7 (row 2) predicted nothing: three strips a tick.
    strips = _rows(chunks["/" + PREDICTED_PATH], "LineStrips2D:strips")
    assert [len(s) for s in strips] == [3] * len(frames)
    np.testing.assert_allclose(strips[0][2], frames[0].predicted[3], atol=1e-4)
    # Per-vehicle series: one entity each, one named series a vehicle.
    for path, attr in PER_VEHICLE_SERIES:
        names = _series_names(chunks["/" + path])
        assert names == [f"{attr} {k}" for k in IDS]
        values = _rows(chunks["/" + path], "Scalars:scalars")
        expected = np.array([getattr(f, attr) for f in frames], dtype=np.float64)
        np.testing.assert_array_equal(values, expected, err_msg=path)
    for path in ("/world/obstacles", "/world/target", "/world/target/arrival"):
        assert all(c.is_static for c in chunks[path])
    assert "/world/arcs/visible" in chunks and "/world/arcs/hidden" in chunks

    # Every pair's distance (i < j by row), in float64, named by the vehicles' ids.
    dist = pairwise_distances(np.array([f.positions for f in frames]))
    pairs = np.array(_rows(chunks["/" + PAIRS_PATH], "Scalars:scalars"))
    upper = np.triu_indices(len(IDS), k=1)
    np.testing.assert_allclose(pairs, dist[:, upper[0], upper[1]], rtol=0, atol=1e-12)
    assert _series_names(chunks["/" + PAIRS_PATH])[:3] == ["d(3,5)", "d(3,7)", "d(3,9)"]
    assert "/" + NEAREST_PATH not in chunks

    # Hidden arcs: one segment per tick (rows 0-3), drawn between those vehicles.
    hidden = _rows(chunks["/world/arcs/hidden"], "LineStrips2D:strips")
    assert [len(s) for s in hidden] == [1] * len(frames)
    np.testing.assert_allclose(hidden[0][0], frames[0].positions[[0, 3]], atol=1e-4)


def test_a_large_swarm_records_nearest_neighbour_distances(tmp_path: Path) -> None:
    frames = _frames()
    _record(tmp_path / "run.rrd", frames, record_pairwise_max_n=3)
    chunks = _entity_chunks(tmp_path / "run.rrd")
    assert "/" + PAIRS_PATH not in chunks
    dist = pairwise_distances(np.array([f.positions for f in frames]))
    dist[:, np.arange(4), np.arange(4)] = np.inf
    nearest = np.array(_rows(chunks["/" + NEAREST_PATH], "Scalars:scalars"))
    np.testing.assert_allclose(nearest, dist.min(axis=2), rtol=0, atol=1e-12)
    assert _series_names(chunks["/" + NEAREST_PATH]) == [f"nearest {k}" for k in IDS]
    least = np.array(_rows(chunks["/" + MIN_DISTANCE_PATH], "Scalars:scalars"))
    np.testing.assert_allclose(least[:, 0], dist.min(axis=(1, 2)), rtol=0, atol=1e-12)


def test_blueprint_is_saved_with_the_recording(tmp_path: Path) -> None:
    _record(tmp_path / "run.rrd", _frames(2))
    reader = rr.chunk.RrdReader(tmp_path / "run.rrd")
    (recording,) = reader.recordings()
    assert recording.application_id == "meshswarm"
    assert recording.recording_id == "test-run"
    assert len(reader.blueprints()) == 1
    assert isinstance(default_blueprint(), rr.blueprint.Blueprint)
    assert isinstance(default_blueprint(live=True), rr.blueprint.Blueprint)
    assert "verified without error" in verify_recording(tmp_path / "run.rrd")
    # The check can fail: a recording cut in the middle of its bytes does not verify.
    data = (tmp_path / "run.rrd").read_bytes()
    (tmp_path / "cut.rrd").write_bytes(data[: len(data) // 2] + b"\x00garbage" * 8)
    with pytest.raises(ValueError, match="verify failed"):
        verify_recording(tmp_path / "cut.rrd")


def test_extra_sinks_receive_the_same_data(tmp_path: Path) -> None:
    frames = _frames(3)
    tee = tmp_path / "tee.rrd"
    _record(tmp_path / "run.rrd", frames, extra_sinks=lambda rec: [rr.FileSink(tee)])
    a, b = load_run(tmp_path / "run.rrd"), load_run(tee)
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.times, b.times)


def test_agent_diagnostics_read_back_as_their_own_series(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    logged: dict[tuple[str, int], list[tuple[float, float]]] = {}
    with RunRecorder(tmp_path / "run.rrd", recording_id="d", batch_frames=2) as rec:
        rec.log_mission(_mission())
        frames = _frames(4)
        for frame in frames:
            rec.log_frame(frame)
            for agent_id in (3, 5):
                # an agent ticks on its own clock, between the GCS's frames
                t = frame.time_s + 0.05 * agent_id / 5
                values = {name: float(rng.uniform(0.0, 9.0)) for name in DIAG_SERIES}
                for name, v in values.items():
                    logged.setdefault((name, agent_id), []).append((t, v))
                rec.log_diag(t, agent_id, {**values, "no_such_series": 1.0})
        rec.log_diag(9.0, 3, {"solve_ms": float("nan")})  # dropped: not a value
    assert rec.errors == 0
    run = load_run(tmp_path / "run.rrd")
    assert {key for key in run.diag} == set(logged)
    for (name, agent_id), samples in logged.items():
        times, values = run.diag_series(name, agent_id)
        np.testing.assert_allclose(times, [t for t, _ in samples], atol=1e-9)
        np.testing.assert_allclose(values, [v for _, v in samples])
    assert run.diag_series("solve_ms", 7)[0].size == 0  # agent 7 sent none
    assert run.positions.shape == (4, 4, 2)  # the frames are untouched
    chunks = {c.entity_path for c in rr.chunk.RrdReader(tmp_path / "run.rrd").stream()}
    assert "/" + diag_path("tick_ms", 5) in chunks


def test_a_viewer_address_is_checked_before_use() -> None:
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert check_viewer_url(url) == url
    with pytest.raises(ValueError, match="scheme"):
        check_viewer_url("http://127.0.0.1:9876/proxy")


def test_odd_input_does_not_raise(tmp_path: Path) -> None:
    one = SwarmFrame(
        time_s=0.0,
        positions=np.array([[1.0, 2.0]]),
        speeds=np.array([10.0]),
        headings=np.array([0.0]),
        u_speed=np.array([0.0]),
        u_heading=np.array([0.0]),
        arcs=np.zeros((0, 2), dtype=np.int64),
        arc_visible=np.zeros(0, dtype=np.bool_),
        subswarm=np.array([0]),
        predicted=np.full((1, 10, 2), np.nan),
        solve_ms=np.array([np.nan]),
        slack_used=np.array([False]),
        fallback=np.array([False]),
        d_mean_m=float("nan"),
    )
    # Malformed on purpose: short per-vehicle arrays, arcs naming absent rows, bad shapes.
    broken = SwarmFrame(
        time_s=0.2,
        positions=np.array([[3.0, 4.0]]),
        speeds=np.zeros(0),
        headings=np.array([0.0, 1.0, 2.0]),
        u_speed=np.array([0.0]),
        u_heading=np.array([0.0]),
        arcs=np.array([[0, 5]]),
        arc_visible=np.array([True, False]),
        subswarm=np.array([0]),
        predicted=np.zeros(7),
        solve_ms=np.array([0.5]),
        slack_used=np.array([False]),
        fallback=np.array([True]),
        d_mean_m=float("nan"),
    )
    with RunRecorder(tmp_path / "one.rrd", recording_id="one") as rec:
        rec.log_mission(_mission(np.array([1])))
        rec.log_frame(one)
        rec.log_frame(broken)
        rec.log_event(0.1, "armed", agent_id=1)
    assert rec.errors == 0
    run = load_run(tmp_path / "one.rrd")
    assert run.positions.shape == (2, 1, 2)
    np.testing.assert_array_equal(run.positions[:, 0], [[1.0, 2.0], [3.0, 4.0]])
    assert run.arcs[1].shape == (0, 2)  # the out-of-range arc was dropped
    assert np.isnan(run.speeds[1, 0])
    assert np.isnan(run.d_mean).all()
    ((t, level, text),) = run.events
    assert abs(t - 0.1) < 1e-9
    assert (level, text) == ("INFO", "[1] armed")


def test_frames_survive_an_exception_in_the_run(tmp_path: Path) -> None:
    frames = _frames(5)
    with (
        pytest.raises(RuntimeError, match="boom"),
        RunRecorder(tmp_path / "run.rrd", recording_id="x", batch_frames=100) as rec,
    ):
        rec.log_mission(_mission())
        for f in frames[:3]:
            rec.log_frame(f)
        raise RuntimeError("boom")
    run = load_run(tmp_path / "run.rrd")
    np.testing.assert_array_equal(run.positions, np.array([f.positions for f in frames[:3]]))
    assert run.events[-1][1] == "ERROR" and "boom" in run.events[-1][2]


def test_logging_after_close_is_ignored(tmp_path: Path) -> None:
    rec = RunRecorder(tmp_path / "run.rrd", recording_id="x")
    rec.log_mission(_mission())
    rec.close()
    rec.log_frame(_frames(1)[0])
    rec.close()
    assert load_run(tmp_path / "run.rrd").times.size == 0


def test_load_run_refuses_a_foreign_recording(tmp_path: Path) -> None:
    other = rr.RecordingStream("someone-else", recording_id="o")
    other.save(tmp_path / "other.rrd")
    other.log("points", rr.Points2D([[0.0, 0.0]]))
    other.disconnect()
    with pytest.raises(ValueError, match="no meshswarm trace"):
        load_run(tmp_path / "other.rrd")


def test_a_recorder_far_behind_drops_whole_batches_and_says_so(tmp_path: Path) -> None:
    frames = _frames(3)
    release = threading.Event()
    rec = RunRecorder(
        tmp_path / "run.rrd", recording_id="b", batch_frames=1, max_queued_batches=1,
        drop_when_behind=True,
    )  # fmt: skip
    rec.log_mission(_mission())
    send = rec._send_frames

    def stalled(frames: list[SwarmFrame]) -> None:
        release.wait(10.0)
        send(frames)

    rec._send_frames = stalled  # type: ignore[method-assign]
    rec.log_frame(frames[0])  # the worker takes it and stalls
    deadline = time.monotonic() + 5.0
    while rec._queue.qsize() and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.log_frame(frames[1])  # waits in the queue
    rec.log_frame(frames[2])  # no room: dropped, and the caller does not wait
    release.set()
    rec.close()  # waits for the stalled worker: nothing handed over is lost
    assert (rec.dropped_frames, rec.errors) == (1, 0)
    run = load_run(tmp_path / "run.rrd")
    np.testing.assert_array_equal(run.times, [frames[0].time_s, frames[1].time_s])
    ((_, level, text),) = run.events
    assert level == "WARN" and text.startswith("recorder behind: 1 frame(s)")


def test_diagnostics_go_out_once_they_span_a_batch(tmp_path: Path) -> None:
    sent: list[int] = []
    with RunRecorder(
        tmp_path / "run.rrd", recording_id="s", batch_frames=1, diag_batch_s=1.0
    ) as rec:
        send = rec._send_diags

        def counted(diags: Any) -> None:
            sent.append(sum(len(v) for v in diags.values()))
            send(diags)

        rec._send_diags = counted  # type: ignore[method-assign]
        rec.log_mission(_mission())
        for k, frame in enumerate(_frames(10, dt=0.2)):
            rec.log_diag(frame.time_s, 3, {"solve_ms": 1.0 + k})
            rec.log_frame(frame)  # a batch each: the diagnostics go once they span 1 s
        rec._queue.join()
        assert sent == [6]  # t = 0 .. 1.0 s
    assert sent == [6, 4]  # the rest on close
    _, values = load_run(tmp_path / "run.rrd").diag_series("solve_ms", 3)
    np.testing.assert_allclose(values, 1.0 + np.arange(10))
