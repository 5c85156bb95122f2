"""`swarm-gcs sim` and `swarm-gcs figures` end to end on a short scenario."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from gcs.record import load_run
from gcs.summary import aggregate
from tests.support.scenarios import scenario_toml

SHORT_SCENARIO = scenario_toml(
    "short", 12.0, (0.0, 400.0), 20.0, n=4, start=(0.0, 0.0), start_radius_m=40.0,
    obstacles=[(0.0, 90.0, 15.0)],
)  # fmt: skip

REQUIRED_RUN_KEYS = {
    "scenario",
    "seed",
    "n",
    "sim_time_s",
    "wall_time_s",
    "arrived",
    "time_to_target_s",
    "collisions_uav",
    "collisions_obstacle",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "d_mean_final_m",
    "max_subswarms",
    "qp_slack_ticks",
    "fallback_ticks",
    "mpc_solve_ms",
    "safety",
    "order",
    "union",
    "connectivity",
}


@pytest.fixture
def scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text(SHORT_SCENARIO)
    return path


@pytest.mark.slow
def test_sim_writes_summary_and_recordings_that_agree(scenario_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["sim", str(scenario_file), "--seed", "3", "--runs", "2", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [run["seed"] for run in summary["runs"]] == [3, 4]
    for run in summary["runs"]:
        assert run.keys() >= REQUIRED_RUN_KEYS
        assert set(run["mpc_solve_ms"]) == {"p50", "p99", "max"}
        assert run["arrived"] is False  # 12 s cannot cover 400 m
        assert run["sim_time_s"] == pytest.approx(12.0)
        recording = load_run(out / run["recording"])
        # Every vehicle's track is in the recording, and the separation the summary reports is
        # the one the recorded positions show (sampled at ticks, so never below the summary's).
        assert recording.positions.shape[1] == 4
        pairs = np.linalg.norm(
            recording.positions[:, :, None, :] - recording.positions[:, None, :, :], axis=3
        )
        pairs[:, np.arange(4), np.arange(4)] = np.inf
        assert pairs.min() >= run["min_separation_m"] - 1e-9
        assert pairs.min() == pytest.approx(run["min_separation_m"], abs=1.0)
    assert summary["aggregate"]["runs"] == 2
    assert summary["aggregate"]["collisions_uav"] == sum(
        r["collisions_uav"] for r in summary["runs"]
    )


@pytest.mark.slow
def test_same_seed_gives_the_same_run(scenario_file: Path, tmp_path: Path) -> None:
    for name in ("a", "b"):
        assert main(["sim", str(scenario_file), "--no-record", "--out", str(tmp_path / name)]) == 0
    runs = [json.loads((tmp_path / n / "summary.json").read_text())["runs"][0] for n in "ab"]
    for key in ("min_separation_m", "d_mean_final_m", "qp_slack_ticks", "order"):
        assert runs[0][key] == runs[1][key]


@pytest.mark.slow
def test_figures_from_a_sim_directory(scenario_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert main(["sim", str(scenario_file), "--out", str(out)]) == 0
    assert main(["figures", str(out)]) == 0
    pngs = sorted((out / "figures").glob("*.png"))
    assert any("trajectories" in p.name for p in pngs)
    assert any("d_mean" in p.name for p in pngs)
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_parameter_override_reaches_the_run(scenario_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    code = main(
        ["sim", str(scenario_file), "--no-record", "--out", str(out), "--set", "solver='osqp'"]
    )
    assert code == 0
    assert json.loads((out / "summary.json").read_text())["runs"][0]["solver"] == "osqp"


@pytest.mark.slow
def test_sitl_vehicle_option_reaches_the_run(scenario_file: Path, tmp_path: Path) -> None:
    """The same scenario and seed on the SITL's lagging vehicle flies differently, safely."""
    rows = {}
    for name, extra in (("ideal", []), ("sitl", ["--vehicle", "sitl", "--actuation-delay",
                        "0.1", "--set", "velocity_lag_s=0.5"])):  # fmt: skip
        out = tmp_path / name
        assert main(["sim", str(scenario_file), "--no-record", "--out", str(out), *extra]) == 0
        rows[name] = json.loads((out / "summary.json").read_text())["runs"][0]
    separation = rows["ideal"]["min_separation_m"]
    assert rows["sitl"]["min_separation_m"] != pytest.approx(separation, abs=1e-3)
    assert rows["sitl"]["collisions_uav"] == 0 and rows["sitl"]["collisions_obstacle"] == 0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "missing.toml"], "cannot read"),
        (["sim", "{scenario}", "--set", "k_target=-1"], "k_target"),
        (["sim", "{scenario}", "--set", "no_such_key=1"], "no_such_key"),
        (["sim", "{scenario}", "--runs", "0"], "--runs"),
        (["sim", "{scenario}", "--vehicle", "sitl", "--actuation-delay", "-1"], "actuation_delay"),
        (["figures", "{tmp}/nothing"], "not a directory"),
    ],
)
def test_bad_input_exits_2_with_a_message(
    argv: list[str],
    message: str,
    scenario_file: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = [a.format(scenario=scenario_file, tmp=tmp_path) for a in argv]
    assert main([*argv, "--out", str(tmp_path / "o")] if argv[0] == "sim" else argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_malformed_scenario_file_is_refused_by_the_console_script(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT_SCENARIO.replace("duration_s = 12.0", 'duration_s = "long"'))
    result = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "sim", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 2
    assert "duration_s" in result.stderr


def test_aggregate_sums_counts_and_keeps_worst_cases() -> None:
    base = {
        "arrived": True,
        "collisions_uav": 1,
        "collisions_obstacle": 0,
        "min_separation_m": 12.0,
        "min_obstacle_clearance_m": 3.0,
        "time_to_target_s": 100.0,
        "d_mean_final_m": 40.0,
        "max_subswarms": 2,
        "qp_slack_ticks": 5,
        "fallback_ticks": 0,
        "mpc_solve_ms": {"p50": 0.1, "p99": 0.5, "max": 1.0},
        "real_time_factor": 20.0,
        "safety": 1.0,
        "order": 0.9,
        "union": 1.0,
        "connectivity": 0.2,
    }
    other = {
        **base,
        "arrived": False,
        "collisions_uav": 2,
        "min_separation_m": 8.0,
        "time_to_target_s": None,
        "mpc_solve_ms": {"p50": 0.3, "p99": 0.9, "max": 4.0},
    }
    agg = aggregate([base, other])
    assert agg["arrived"] == 1 and agg["all_arrived"] is False
    assert agg["collisions_uav"] == 3
    assert agg["min_separation_m"] == 8.0
    assert agg["time_to_target_s"]["median"] == 100.0
    assert agg["mpc_solve_ms"] == {"p50": pytest.approx(0.2), "p99": 0.9, "max": 4.0}
