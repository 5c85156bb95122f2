"""The viewer layout a recording carries: `default_blueprint` (map, metrics, solver health)."""

from __future__ import annotations

import rerun.blueprint as rrb


def default_blueprint(*, live: bool = False) -> rrb.Blueprint:
    """Map on the left; d_mean, distances and solver health on the right; the rest in tabs, so
    `rerun run.rrd` opens ready to read. live: solver health from the agents' own diagnostics
    (and no controls tab: agents do not publish their command); else from the simulator's,
    with the threats each agent constrained (the one diagnostic the simulator records)."""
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
            rrb.TimeSeriesView(origin="diag/active_constraints", name="Active constraints"),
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
