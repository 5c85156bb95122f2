"""The trap layouts of configs/traps flown end to end: the detour through a wall's far opening
and out of a U, on the ideal vehicle and on the SITL's ArduCopter, without contact; the way that
closes in flight ends `blocked` in the simulator and in a live run (exit code 8) with every
vehicle holding clear; the layout with no way is refused by `swarm-gcs sim` naming the
obstacles. The full 10-seed campaign is `python -m benchmarks.bench_traps`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.scenario import load_scenario, on_sitl_vehicle, trap_dir
from gcs.cli import EXIT_BAD_INPUT, EXIT_BLOCKED, EXIT_OK, main
from gcs.record import load_run
from gcs.sim import simulate

TRAPS = trap_dir()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("layout", "vehicle"), [("wall_gap", "ideal"), ("u_trap", "sitl")], ids=lambda v: str(v)
)
def test_a_blocked_straight_way_is_flown_round_without_contact(layout: str, vehicle: str) -> None:
    scenario = load_scenario(TRAPS / f"{layout}.toml")
    if vehicle == "sitl":
        scenario = on_sitl_vehicle(scenario, 0.2, compensate_delay=True)
    summary = simulate(scenario, 0).summary
    assert summary["arrived"], summary
    assert summary["outcome"] == "arrived"
    assert summary["collisions_obstacle"] == 0 and summary["collisions_uav"] == 0
    assert summary["min_obstacle_clearance_m"] is not None
    assert summary["min_obstacle_clearance_m"] > 0.0


@pytest.mark.slow
def test_a_way_closing_in_flight_ends_the_simulated_run_blocked(tmp_path: Path) -> None:
    layout = TRAPS / "closing_gap.toml"
    assert main(["sim", str(layout), "--out", str(tmp_path)]) == EXIT_OK
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "blocked" and not summary["arrived"]
    assert summary["blocked"] == [1, 2, 3, 4, 5]
    assert summary["collisions_obstacle"] == 0 and summary["collisions_uav"] == 0
    (reported,) = load_scenario(layout).obstacle_changes_s
    # Blocked once the obstacle is reported, then held for the vehicles to stop.
    assert reported < summary["sim_time_s"] <= reported + 12.0
    run = load_run(tmp_path / summary["recording"])
    texts = [text for _, _, text in run.events]
    assert any("obstacle map updated" in text for text in texts), texts
    assert any("blocked" in text for text in texts), texts
    # Every vehicle is slowing to a hold by the end, not pressing on into the ring.
    final_speeds = run.speeds[-1]
    assert np.all(final_speeds < run.speeds[-50:].max(axis=0) + 1e-9)
    assert np.all(final_speeds < 1.0)


def test_a_layout_with_no_way_is_refused_by_the_simulator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["sim", str(TRAPS / "no_way.toml"), "--out", str(tmp_path)])
    assert code == EXIT_BAD_INPUT
    message = capsys.readouterr().err
    assert "no way from start" in message and "obstacles[0-23]" in message, message
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow
def test_a_way_closing_in_flight_ends_the_live_run_blocked(tmp_path: Path) -> None:
    soon = tmp_path / "closing_soon.toml"
    soon.write_text(
        (TRAPS / "closing_gap.toml")
        .read_text()
        .replace("appears_at_s = 80.0", "appears_at_s = 15.0")
    )
    out = tmp_path / "run"
    code = main(["run", str(soon), "--speedup", "5", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert code == EXIT_BLOCKED, summary
    assert summary["outcome"] == "blocked" and "no way left" in summary["reason"]
    assert summary["blocked"], summary
    assert summary["collisions_obstacle"] == 0 and summary["collisions_uav"] == 0
    assert isinstance(summary["safety_overrides"], int)  # counted in live runs too
    run = load_run(out / "run.rrd")
    texts = [text for _, _, text in run.events]
    assert any("obstacle map updated" in text for text in texts), texts
    assert 15.0 <= summary["sim_time_s"] <= 25.0
