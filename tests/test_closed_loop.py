"""Closed loop in the in-process simulator: every shipped scenario over seeds 0 and 1 arrives
with no collision, holds the mesh spacing (d_mean over the last 10 s within 10 % of d_bar) and
never falls back. About 90 s on this machine, sequential."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from agent.scenario import load_scenario, shipped_scenarios
from gcs.sim import simulate

pytestmark = pytest.mark.slow

SEEDS = (0, 1)
SCENARIOS = shipped_scenarios()


def test_the_shipped_scenarios_are_the_five_of_the_paper() -> None:
    assert [p.stem for p in SCENARIOS] == ["s1_n10", "s1_n3", "s1_n5", "s2_n10", "s3_n10"]


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_scenario_flies_clean(path: Path, seed: int) -> None:
    scenario = load_scenario(path)
    summary: dict[str, Any] = simulate(scenario, seed).summary
    d_bar = scenario.params.desired_distance_m
    context = {k: summary[k] for k in ("scenario", "seed", "sim_time_s", "d_mean_final_m")}
    assert summary["arrived"], context
    assert summary["time_to_target_s"] is not None
    assert summary["time_to_target_s"] <= scenario.duration_s
    assert summary["collisions_uav"] == 0, summary["min_separation_m"]
    assert summary["collisions_obstacle"] == 0, summary["min_obstacle_clearance_m"]
    assert summary["min_separation_m"] >= 2.0 * scenario.params.aircraft_radius_m
    assert summary["min_obstacle_clearance_m"] is None or summary["min_obstacle_clearance_m"] >= 0
    assert summary["d_mean_final_m"] is not None
    assert abs(summary["d_mean_final_m"] - d_bar) <= 0.1 * d_bar, context
    assert summary["fallback_ticks"] == 0
    assert summary["n"] == scenario.swarm.n and summary["seed"] == seed


def test_a_run_is_deterministic_for_a_seed() -> None:
    scenario = load_scenario(SCENARIOS[1])  # s1_n3, the quickest
    volatile = {"wall_time_s", "mpc_solve_ms", "agent_tick_ms"}
    first = simulate(scenario, 3).summary
    second = simulate(scenario, 3).summary
    assert {k: v for k, v in first.items() if k not in volatile} == {
        k: v for k, v in second.items() if k not in volatile
    }
