"""The schema of `summary.json`: one `RunSummary` per run, the same keys computed the same way by
the in-process simulator and the live ground station (which adds how the run ended), and the
file's shape, `{"runs": [...], "aggregate": {...}}`."""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any, NotRequired, TypedDict

import numpy as np

from agent.scenario import Scenario
from gcs.metrics import CommandLimits, RunMetrics, Smoothness

FINAL_WINDOW_S = 10.0
"""d_mean_final_m averages eq. 30 over this last stretch of the run."""


class Percentiles(TypedDict):
    p50: float
    p99: float
    max: float


class RunSummary(TypedDict):
    """One run: what it was, how it went, how safe and how cheap it was."""

    scenario: str
    seed: int
    n: int
    solver: str
    sim_time_s: float
    wall_time_s: float
    arrived: bool
    time_to_target_s: float | None
    collisions_uav: int
    """Pairs closer than the collision distance (two aircraft radii), counted once each."""
    collisions_obstacle: int
    min_separation_m: float | None
    min_obstacle_clearance_m: float | None
    """Distance from an aircraft's disc to the nearest obstacle's edge; negative is contact."""
    d_mean_final_m: float | None
    """Eq. 30 averaged over the last FINAL_WINDOW_S."""
    max_subswarms: int
    qp_slack_ticks: int
    fallback_ticks: int
    qp_inaccurate_ticks: int
    mpc_solve_ms: Percentiles
    agent_tick_ms: Percentiles
    safety: float
    order: float
    union: float
    connectivity: float
    smoothness: Smoothness
    """How smoothly the vehicles were commanded and flew (`gcs.metrics.smoothness`)."""
    real_time_factor: NotRequired[float]
    recording: NotRequired[str]
    """The run's rerun recording, relative to summary.json."""
    outcome: NotRequired[str]
    """arrived, timeout or blocked; live runs also aborted, collision, lost_vehicle, failed."""
    safety_overrides: NotRequired[int]
    """Setpoints the obstacle safety layer replaced, over every vehicle."""
    blocked: NotRequired[list[int]]
    """Ids of the vehicles that found no way left to the target and held (the run ended)."""
    reason: NotRequired[str]
    speedup: NotRequired[float]
    vehicle_models: NotRequired[dict[str, dict[str, Any]]]
    """Live runs: what each agent read of its vehicle (by agent id) and the model it flew by."""
    faults: NotRequired[dict[str, Any]]
    """Runs with faults injected: each fault and what the vehicles it struck did
    (`gcs.faults_sim.FaultRun.summary`; live, `gcs.live.faults`)."""
    peer_positions_not_believed: NotRequired[int]
    """Peer positions the agents' plausibility gates replaced by dead reckoning."""


def percentiles_ms(samples: list[float]) -> Percentiles:
    if not samples:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    data = np.asarray(samples)
    return {
        "p50": float(np.percentile(data, 50)),
        "p99": float(np.percentile(data, 99)),
        "max": float(data.max()),
    }


def run_summary(
    scenario: Scenario,
    seed: int,
    metrics: RunMetrics,
    *,
    sim_time_s: float,
    wall_time_s: float,
    arrived_at_s: float | None,
    qp_slack_ticks: int,
    fallback_ticks: int,
    qp_inaccurate_ticks: int,
    solver_ms: list[float],
    tick_ms: list[float],
    limits: CommandLimits,
) -> RunSummary:
    """One run's summary (the `runs` rows of summary.json), shared by the in-process simulator
    and the live ground station so both report the same keys computed the same way; `limits`:
    the command bounds the agents flew by (for the smoothness block's shares at a limit)."""
    averages = metrics.averages()
    return {
        "scenario": scenario.name,
        "seed": seed,
        "n": scenario.swarm.n,
        "solver": scenario.params.solver,
        "sim_time_s": sim_time_s,
        "wall_time_s": wall_time_s,
        "arrived": arrived_at_s is not None,
        "time_to_target_s": arrived_at_s,
        "collisions_uav": len(metrics.collided_pairs),
        "collisions_obstacle": len(metrics.obstacle_hits),
        "min_separation_m": _finite_or_none(metrics.min_separation_m),
        "min_obstacle_clearance_m": _finite_or_none(metrics.min_obstacle_clearance_m),
        "d_mean_final_m": _finite_or_none(metrics.d_mean_over_last(FINAL_WINDOW_S)),
        "max_subswarms": metrics.max_subswarms,
        "qp_slack_ticks": qp_slack_ticks,
        "fallback_ticks": fallback_ticks,
        "qp_inaccurate_ticks": qp_inaccurate_ticks,
        "mpc_solve_ms": percentiles_ms(solver_ms),
        "agent_tick_ms": percentiles_ms(tick_ms),
        "safety": averages["safety"],
        "order": averages["order"],
        "union": averages["union"],
        "connectivity": averages["connectivity"],
        "smoothness": metrics.smoothness(limits),
    }


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def aggregate(runs: Sequence[RunSummary]) -> dict[str, Any]:
    """Counts summed, worst cases and medians over a list of run summaries."""

    rows: list[Mapping[str, Any]] = list(runs)  # read by key name below

    def values(key: str) -> list[float]:
        found = (r.get(key) for r in rows)
        return [float(v) for v in found if v is not None and math.isfinite(float(v))]

    def median(key: str) -> float | None:
        data = values(key)
        return statistics.median(data) if data else None

    def extreme(key: str, pick: Any) -> float | None:
        data = values(key)
        return pick(data) if data else None

    solve = [r["mpc_solve_ms"] for r in runs]
    d_mean = values("d_mean_final_m")
    return {
        "runs": len(runs),
        "arrived": sum(bool(r["arrived"]) for r in runs),
        "all_arrived": all(bool(r["arrived"]) for r in runs),
        "collisions_uav": sum(int(r["collisions_uav"]) for r in runs),
        "collisions_obstacle": sum(int(r["collisions_obstacle"]) for r in runs),
        "min_separation_m": extreme("min_separation_m", min),
        "min_obstacle_clearance_m": extreme("min_obstacle_clearance_m", min),
        "time_to_target_s": {
            "median": median("time_to_target_s"),
            "max": extreme("time_to_target_s", max),
        },
        "d_mean_final_m": {
            "median": statistics.median(d_mean) if d_mean else None,
            "min": min(d_mean) if d_mean else None,
            "max": max(d_mean) if d_mean else None,
        },
        "max_subswarms": max((int(r["max_subswarms"]) for r in runs), default=0),
        "qp_slack_ticks": sum(int(r["qp_slack_ticks"]) for r in runs),
        "fallback_ticks": sum(int(r["fallback_ticks"]) for r in runs),
        "mpc_solve_ms": {
            "p50": statistics.median(s["p50"] for s in solve) if solve else None,
            "p99": max((s["p99"] for s in solve), default=None),
            "max": max((s["max"] for s in solve), default=None),
        },
        "real_time_factor": median("real_time_factor"),
        **{key: median(key) for key in ("safety", "order", "union", "connectivity")},
        "smoothness": aggregate_smoothness(runs),
    }


def aggregate_smoothness(runs: Sequence[RunSummary]) -> dict[str, dict[str, float | None]]:
    """Per smoothness figure, its median over the runs and its largest (for the rates, shares
    at a limit, RMS, ratios and energy: the roughest run's); runs without the block, or without
    the figure, are left out."""
    blocks: list[Mapping[str, Any]] = [b for r in runs if (b := r.get("smoothness")) is not None]
    out: dict[str, dict[str, float | None]] = {}
    for key in Smoothness.__annotations__:
        data = [float(v) for b in blocks if (v := b.get(key)) is not None and math.isfinite(v)]
        out[key] = {
            "median": statistics.median(data) if data else None,
            "max": max(data) if data else None,
        }
    return out
