"""RunRecorder writes what the viewer and the tools need; load_run gives back what was logged."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr

from gcs.recorder import (
    DIAG_SERIES,
    RunRecorder,
    check_viewer_url,
    default_blueprint,
    diag_path,
    distance_path,
    load_run,
    pairwise_distances,
    vehicle_path,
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


def test_viewer_entities_per_vehicle_and_pair(tmp_path: Path) -> None:
    frames = _frames()
    _record(tmp_path / "run.rrd", frames)
    chunks = _entity_chunks(tmp_path / "run.rrd")
    for agent_id in IDS:
        assert "/" + vehicle_path(int(agent_id)) in chunks
        assert f"/{vehicle_path(int(agent_id))}/predicted" in chunks
        for prefix in (
            "controls/u_heading",
            "controls/u_speed",
            "solver/solve_ms",
            "solver/slack",
            "solver/fallback",
        ):
            assert f"/{prefix}/{agent_id}" in chunks
    for path in ("/world/obstacles", "/world/target", "/world/target/arrival"):
        assert all(c.is_static for c in chunks[path])
    assert "/world/arcs/visible" in chunks and "/world/arcs/hidden" in chunks

    # The distance series hold the distances between the named vehicles, in float64.
    dist = pairwise_distances(np.array([f.positions for f in frames]))
    for i, j in ((0, 1), (0, 3), (2, 3)):
        rows = [c for c in chunks["/" + distance_path(int(IDS[i]), int(IDS[j]))] if not c.is_static]
        values = [
            v[0] for c in rows for v in c.to_record_batch().column("Scalars:scalars").to_pylist()
        ]
        np.testing.assert_allclose(values, dist[:, i, j], rtol=0, atol=1e-12)

    # Hidden arcs: one segment per tick (rows 0-3), drawn between those vehicles.
    hidden = [c for c in chunks["/world/arcs/hidden"] if not c.is_static]
    strips = [
        s for c in hidden for s in c.to_record_batch().column("LineStrips2D:strips").to_pylist()
    ]
    assert [len(s) for s in strips] == [1] * len(frames)
    np.testing.assert_allclose(strips[0][0], frames[0].positions[[0, 3]], atol=1e-4)


def test_blueprint_is_saved_with_the_recording(tmp_path: Path) -> None:
    _record(tmp_path / "run.rrd", _frames(2))
    reader = rr.chunk.RrdReader(tmp_path / "run.rrd")
    (recording,) = reader.recordings()
    assert recording.application_id == "meshswarm"
    assert recording.recording_id == "test-run"
    assert len(reader.blueprints()) == 1
    assert isinstance(default_blueprint(), rr.blueprint.Blueprint)
    assert isinstance(default_blueprint(live=True), rr.blueprint.Blueprint)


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
