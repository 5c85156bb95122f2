"""The figures: the series they draw are right, and write_figures writes every PNG it should."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import same_color

from gcs.figures import main, plot_controls, plot_distances, smoothness_text, write_figures
from gcs.figures_series import (
    avoiding_series,
    distance_rows,
    distance_series,
    held_series,
    snapshot_indices,
    split_by_mask,
    subswarm_change_indices,
    true_intervals,
    visibility_series,
)
from gcs.record import RunRecorder, load_run
from gcs.trace import MissionGeometry, SwarmFrame

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _write_run(path: Path, n_ticks: int = 40) -> None:
    """Three UAVs flying east; UAV 3 drifts behind an obstacle for a while (arc 1-3 hidden
    for ticks 10..19, while it has a threat constrained), UAV 4 is never a neighbour of UAV 1."""
    ids = np.array([1, 2, 3, 4])
    mission = MissionGeometry(
        name="fig-test",
        target=np.array([400.0, 0.0]),
        arrival_radius_m=20.0,
        obstacles=np.array([[100.0, 20.0, 10.0]]),
        desired_distance_m=40.0,
        aircraft_radius_m=1.5,
        ids=ids,
    )
    with RunRecorder(path, recording_id=path.stem, batch_frames=16) as rec:
        rec.log_mission(mission)
        for k in range(n_ticks):
            x = 2.0 * k
            pos = np.array([[x, 0.0], [x + 40.0, 0.0], [x + 20.0, 35.0 + 0.1 * k], [x + 60, 35]])
            arcs = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]])
            visible = np.array([True, not 10 <= k < 20, True, True, True])
            rec.log_frame(
                SwarmFrame(
                    time_s=0.5 * k,
                    positions=pos,
                    speeds=np.full(4, 10.0),
                    headings=np.zeros(4),
                    u_speed=np.sin(np.arange(4) + k),
                    u_heading=0.01 * np.cos(np.arange(4) + k),
                    arcs=arcs,
                    arc_visible=visible,
                    subswarm=np.array([0, 0, 1 if 10 <= k < 20 else 0, 0]),
                    predicted=np.full((4, 5, 2), np.nan),
                    solve_ms=np.full(4, 0.2 + 0.01 * k),
                    slack_used=np.zeros(4, dtype=np.bool_),
                    fallback=np.zeros(4, dtype=np.bool_),
                    d_mean_m=39.0 + 0.05 * k,
                )
            )
            rec.log_diag(0.5 * k, 3, {"active_constraints": float(10 <= k < 20)})


# -- pure helpers --------------------------------------------------------------------------


def test_distance_series_matches_positions() -> None:
    rng = np.random.default_rng(3)
    pos = rng.normal(size=(7, 5, 2)) * 100
    d = distance_series(pos, 2)
    for j in range(5):
        np.testing.assert_allclose(d[:, j], np.hypot(*(pos[:, j] - pos[:, 2]).T))
    assert np.all(d[:, 2] == 0.0)


def test_visibility_series_uses_only_visible_arcs_of_the_reference() -> None:
    arcs = [np.array([[0, 1], [1, 2], [0, 2]]), np.array([[0, 1], [1, 2]]), np.zeros((0, 2))]
    vis = [np.array([True, True, False]), np.array([False, True]), np.zeros(0, dtype=bool)]
    v = visibility_series(arcs, vis, 1, 3)  # from row 1: arcs (0,1) and (1,2) count
    np.testing.assert_array_equal(v, [[True, False, True], [False, False, True], [False] * 3])
    v0 = visibility_series(arcs, vis, 0, 3)
    np.testing.assert_array_equal(v0, [[False, True, False], [False] * 3, [False] * 3])


def test_true_intervals_and_split() -> None:
    mask = np.array([True, True, False, False, True, False, True])
    assert true_intervals(mask) == [(0, 2), (4, 5), (6, 7)]
    assert true_intervals(np.zeros(3, dtype=bool)) == []
    values = np.arange(7, dtype=float)
    on, off = split_by_mask(values, mask)
    # Solid runs reach one sample into the hidden part so the two line styles meet.
    np.testing.assert_array_equal(np.isfinite(on), [1, 1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(np.isfinite(off), ~mask)
    on2, _ = split_by_mask(values, np.array([False, False, True, False, False, False, False]))
    np.testing.assert_array_equal(np.isfinite(on2), [0, 1, 1, 1, 0, 0, 0])


def test_held_series_holds_each_sample_until_it_is_too_old() -> None:
    times = np.array([-0.5, 0.0, 0.5, 1.0, 2.0, 3.5])
    held = held_series(times, np.array([0.0, 1.0, 2.0]), np.array([1.0, 0.0, 3.0]), 1.0)
    np.testing.assert_array_equal(held, [np.nan, 1.0, 1.0, 0.0, 3.0, np.nan])
    assert np.isnan(held_series(times, np.zeros(0), np.zeros(0), 1.0)).all()


def test_smoothness_text_shows_what_the_block_has() -> None:
    text = smoothness_text(
        {"u_psi_sign_changes_per_min": 12.345, "u_psi_at_limit_share": 0.25, "path_ratio_max": None}
    )
    assert text.splitlines() == ["u_psi sign changes / veh-min: 12.3", "u_psi at its limit: 25.0%"]


def test_snapshot_choice() -> None:
    times = np.arange(0.0, 100.0, 0.2)
    idx = snapshot_indices(times, 5)
    assert idx[0] == 0 and idx[-1] == times.size - 1 and idx.size == 5
    assert snapshot_indices(np.array([3.0]), 5).tolist() == [0]
    labels = np.zeros((10, 3), dtype=np.int64)
    labels[4:7, 2] = 1
    assert subswarm_change_indices(labels).tolist() == [4, 7]


def test_distance_rows() -> None:
    ids = np.array([4, 8, 15, 16])
    assert distance_rows(ids) == [0, 3]
    assert distance_rows(ids, [15, 42, 15]) == [2]
    assert distance_rows(np.array([1])) == []


# -- figures ---------------------------------------------------------------------------------


def test_distance_figure_draws_the_distances(tmp_path: Path) -> None:
    _write_run(tmp_path / "r.rrd")
    run = load_run(tmp_path / "r.rrd")
    fig = plot_distances(run, 0)
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    d = distance_series(run.positions, 0)

    # d_{1,3}: solid while visible (with one joining sample each side), dashed grey while hidden
    solid = lines["$d_{1,3}$"]
    assert solid.get_linestyle() == "-"
    y = np.asarray(solid.get_ydata(), dtype=float)
    shown = np.isfinite(y)
    np.testing.assert_allclose(y[shown], d[shown, 2])
    assert not shown[11:19].any() and shown[:11].all() and shown[19:].all()
    grey = [
        ln
        for ln in ax.get_lines()
        if ln.get_linestyle() == "--"
        and same_color(ln.get_color(), "grey")
        and np.isfinite(np.asarray(ln.get_ydata(), dtype=float)).any()
    ]
    (hidden,) = grey
    yh = np.asarray(hidden.get_ydata(), dtype=float)
    np.testing.assert_array_equal(np.isfinite(yh[10:20]), True)
    np.testing.assert_allclose(yh[10:20], d[10:20, 2])

    # d_{1,4}: never visible, dashed in its own colour, the whole way
    never = lines["$d_{1,4}$ (never)"]
    assert never.get_linestyle() == "--" and not same_color(never.get_color(), "grey")
    np.testing.assert_allclose(np.asarray(never.get_ydata(), dtype=float), d[:, 3])

    dbar = lines[r"$\bar d$"]
    assert dbar.get_linestyle() == ":" and np.allclose(dbar.get_ydata(), 40.0)


def test_controls_figure_shades_where_a_vehicle_avoided(tmp_path: Path) -> None:
    _write_run(tmp_path / "r.rrd")
    run = load_run(tmp_path / "r.rrd")
    avoiding = avoiding_series(run)
    np.testing.assert_array_equal(avoiding[:, 2], (run.times >= 5.0) & (run.times < 10.0))
    assert not avoiding[:, [0, 1, 3]].any()
    fig = plot_controls(run, {"turn_rate_rms_rps": 0.5})
    u_psi, u_v, count = fig.axes[:3]
    for ax in (u_psi, u_v, count):
        (span,) = ax.patches  # one avoidance phase, from its first tick to the tick after it
        assert span.get_x() == pytest.approx(5.0) and span.get_width() == pytest.approx(5.0)
    np.testing.assert_array_equal(count.get_lines()[0].get_ydata(), avoiding.sum(axis=1))
    assert "turn rate flown, RMS [rad/s]: 0.50" in fig.texts[0].get_text()
    assert not plot_controls(run).texts  # no block, no text


def _assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert len(data) > 1000, path
    assert data[:8] == PNG_MAGIC, path


@pytest.mark.slow
def test_write_figures_writes_every_png(tmp_path: Path) -> None:
    _write_run(tmp_path / "s1_n3-seed0.rrd")
    _write_run(tmp_path / "s1_n3-seed1.rrd", n_ticks=12)
    (tmp_path / "broken.rrd").write_bytes(b"not a recording")
    (tmp_path / "summary.json").write_text(
        json.dumps(
            {
                "runs": [
                    {
                        "scenario": "s1_n3",
                        "seed": s,
                        "mpc_solve_ms": {"p50": 0.2, "p99": 0.5, "max": 0.9},
                        "recording": f"s1_n3-seed{s}.rrd",
                        "smoothness": {
                            "u_psi_sign_changes_per_min": 10.0 + s,
                            "path_ratio_max": None,
                        },
                    }
                    for s in (0, 1)
                ],
                "aggregate": {},
            }
        )
    )
    (tmp_path / "packing.json").write_text(
        json.dumps(
            {
                "desired_distance_m": 40.0,
                "results": [
                    {"n": n, "density_min": 0.9, "density_max": 1.1, "n_triangles": 2 * n - 5}
                    for n in (5, 10, 20)
                ],
            }
        )
    )
    written = write_figures(tmp_path)
    out = tmp_path / "figures"
    expected = {
        f"{run}_{fig}.png"
        for run in ("s1_n3-seed0", "s1_n3-seed1")
        for fig in ("trajectories", "snapshots", "distances_uav1", "d_mean", "controls")
    } | {"solve_time_histogram.png", "smoothness.png", "packing_density.png"}
    names = {p.name for p in written}
    assert expected <= names
    assert "s1_n3-seed0_distances_uav4.png" in names  # the last UAV
    chosen = write_figures(tmp_path, tmp_path / "chosen", distance_uavs=[3, 99])
    assert {p.name for p in chosen if "distances" in p.name} == {
        "s1_n3-seed0_distances_uav3.png",
        "s1_n3-seed1_distances_uav3.png",
    }
    assert not any(n.startswith("broken") for n in names)
    for p in written:
        assert p.parent == out
        _assert_png(p)


@pytest.mark.slow
def test_cli_entry(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_run(tmp_path / "cli.rrd", n_ticks=3)
    assert main([str(tmp_path), "--uav", "2"]) == 0
    assert "cli_distances_uav2.png" in capsys.readouterr().out


@pytest.mark.slow
def test_write_figures_without_packing_or_summary(tmp_path: Path) -> None:
    _write_run(tmp_path / "only.rrd", n_ticks=3)
    names = {p.name for p in write_figures(tmp_path, tmp_path / "png")}
    assert "packing_density.png" not in names
    assert "solve_time_histogram.png" in names  # from the recorded solve times alone
    assert all((tmp_path / "png" / n).is_file() for n in names)


@pytest.mark.slow
@pytest.mark.parametrize("n_vehicles", [1, 2])
def test_tiny_swarms_still_draw(tmp_path: Path, n_vehicles: int) -> None:
    with RunRecorder(tmp_path / "tiny.rrd", recording_id="tiny") as rec:
        rec.log_mission(
            MissionGeometry(
                "tiny",
                np.array([10.0, 10.0]),
                5.0,
                np.zeros((0, 3)),
                40.0,
                1.0,
                np.arange(1, n_vehicles + 1),
            )
        )
        for k in range(3):
            n = n_vehicles
            rec.log_frame(
                SwarmFrame(
                    k * 0.2,
                    np.arange(2.0 * n).reshape(n, 2) + k,
                    np.ones(n),
                    np.zeros(n),
                    np.zeros(n),
                    np.zeros(n),
                    np.array([[0, 1]]) if n == 2 else np.zeros((0, 2), dtype=np.int64),
                    np.ones(1 if n == 2 else 0, dtype=bool),
                    np.zeros(n, dtype=np.int64),
                    np.full((n, 4, 2), np.nan),
                    np.full(n, np.nan),
                    np.zeros(n, dtype=bool),
                    np.zeros(n, dtype=bool),
                    float("nan"),
                )
            )
    written = write_figures(tmp_path)
    assert any(p.name == "tiny_trajectories.png" for p in written)
    assert any(p.name.startswith("tiny_distances") for p in written) == (n_vehicles == 2)
    for p in written:
        _assert_png(p)
