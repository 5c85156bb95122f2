"""One guidance tick's diagnostics as the agent publishes them (`wire.DiagMessage`): pure, from
the tick's decision and the agent's running counts."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from agent.bus import wire
from agent.config import Stats
from agent.decision import Decision


@dataclass(frozen=True)
class SolveOutcome:
    """What the tick's MPC solve came to, as the diag reports it."""

    solver_ms: float
    slack: bool
    fallback: bool
    """The fallback command was flown (solver failed, or no solution at all for a decision)."""
    status: str
    active_constraints: int
    predicted: tuple[tuple[float, float], ...]
    """The predicted positions, when every one is finite (at most `wire.MAX_PREDICTED`)."""


def solve_outcome(decision: Decision | None) -> SolveOutcome:
    result = decision.result if decision is not None else None
    solution = result.solution if result is not None else None
    if solution is None:
        return SolveOutcome(0.0, False, decision is not None, "none", 0, ())
    predicted: tuple[tuple[float, float], ...] = ()
    pts = np.asarray(solution.predicted_positions, dtype=np.float64).reshape(-1, 2)
    if np.all(np.isfinite(pts)):
        predicted = tuple((float(a), float(b)) for a, b in pts[: wire.MAX_PREDICTED])
    return SolveOutcome(
        float(solution.solver_ms), bool(solution.slack_used), bool(solution.fallback),
        solution.status.value, min(solution.active_threats, 255), predicted,
    )  # fmt: skip


def count_outcome(stats: Stats, outcome: SolveOutcome) -> None:
    """Add a guiding tick's outcome to the running counts the diags carry (what the GCS sums,
    counted here once for all)."""
    stats.slack_ticks += outcome.slack
    stats.fallback_ticks += outcome.fallback
    stats.inaccurate_ticks += outcome.status == "inaccurate"


@dataclass(frozen=True)
class DiagContext:
    """The agent's side of a diag: who, which state, and its running figures."""

    agent_id: int
    seq: int
    time_boot_ms: int
    status: wire.AgentStatus
    rejected: Mapping[str, int]
    safety_overrides: int
    interval_ms: int


def tick_diag(
    context: DiagContext,
    decision: Decision | None,
    outcome: SolveOutcome,
    tick_ms: float,
    stats: Stats,
) -> wire.DiagMessage:
    """The diag of one tick, every number clipped into what the wire encodes."""
    result = decision.result if decision is not None else None
    return wire.DiagMessage(
        id=context.agent_id,
        seq=context.seq,
        time_boot_ms=context.time_boot_ms,
        status=context.status,
        tick_ms=_within(tick_ms, 0.0, wire.MAX_DIAG_MS),
        solver_ms=_within(outcome.solver_ms, 0.0, wire.MAX_DIAG_MS),
        solver_status=outcome.status,
        slack_used=outcome.slack,
        fallback=outcome.fallback,
        active_constraints=outcome.active_constraints,
        visible_neighbours=decision.neighbour_ids if decision is not None else (),
        predicted=outcome.predicted,
        missed_deadlines=stats.missed_deadlines,
        rejected=context.rejected,
        command=_finite_pair(result.u_speed, result.u_heading, wire.MAX_INPUT)
        if result is not None
        else (0.0, 0.0),
        setpoint=_finite_pair(decision.v_east, decision.v_north, wire.MAX_SPEED_MPS)
        if decision is not None and not decision.arrived
        else (0.0, 0.0),
        safety_overrides=context.safety_overrides,
        overridden=decision is not None and decision.safety_override,
        slack_ticks=stats.slack_ticks,
        fallback_ticks=stats.fallback_ticks,
        inaccurate_ticks=stats.inaccurate_ticks,
        interval_ms=context.interval_ms,
    )


def _within(value: float, low: float, high: float) -> float:
    """value clipped to [low, high], a non-finite one as low: a diag must always encode."""
    return min(max(float(value), low), high) if math.isfinite(value) else low


def _finite_pair(a: float, b: float, bound: float) -> tuple[float, float]:
    """(a, b) clipped to +-bound, non-finite values as 0: a diag must always encode."""

    def clean(v: float) -> float:
        return min(max(float(v), -bound), bound) if math.isfinite(v) else 0.0

    return clean(a), clean(b)
