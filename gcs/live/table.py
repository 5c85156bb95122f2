"""The live run's plain-text status block: one summary line, one row per vehicle."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping

import numpy as np

from agent.bus import wire
from gcs.live.monitor import DiagLog
from gcs.live.watch import Vehicle
from gcs.metrics import RunMetrics
from gcs.trace import SwarmFrame


def status_table(
    vehicles: Mapping[int, Vehicle],
    status: Mapping[int, str],
    diags: DiagLog,
    metrics: RunMetrics,
    now: float,
    *,
    clock_s: float | None,
    frame: SwarmFrame | None,
) -> str:
    """The status at wall time `now`; clock_s: the run's time (None before the go), frame: the
    last one recorded."""
    ids = sorted(vehicles)
    n = len(ids)
    count = Counter(status.get(k) for k in ids)
    if clock_s is None:
        head = f"preflight  ready {count['ready']}/{n}  guiding {count['guiding']}/{n}"
    else:
        head = f"t={clock_s:7.1f}s  guiding {count['guiding']}/{n}"
        head += f"  arrived {count['arrived']}/{n}"
        if frame is not None:
            labels = np.unique(frame.subswarm).size
            head += f"  d_mean {frame.d_mean_m:.1f} m  sub-swarms {labels}"
        if math.isfinite(metrics.min_separation_m):
            head += f"  min separation {metrics.min_separation_m:.1f} m"
    current = diags.current(now)
    with diags.lock:
        slack, fallback = Counter(diags.slack_by_id), Counter(diags.fallback_by_id)
    lines = [
        head,
        f"{'id':>4} {'sys':>4} {'mode':<9} {'armed':<5} {'link':>6} {'agent':<18} "
        f"{'x [m]':>8} {'y [m]':>8} {'alt':>6} {'V':>5} {'nbrs':>4} {'sub':>3} "
        f"{'solve ms':>8} {'slack':>5} {'fallback':>8}",
    ]
    for row, k in enumerate(ids):
        v = vehicles[k]
        link = "-" if v.heard_at == -math.inf else f"{max(now - v.heard_at, 0.0):.1f}s"
        x, y, alt = ("-", "-", "-") if v.xyz is None else (f"{c:.1f}" for c in v.xyz)
        diag = current.get(k)
        nbrs = "-" if diag is None else str(len(diag.visible_neighbours))
        solve = "-" if diag is None else f"{diag.solver_ms:.2f}"
        sub = "-" if frame is None or row >= frame.subswarm.size else str(int(frame.subswarm[row]))
        if v.mode == wire.UNKNOWN_MODE:  # no heartbeat yet (bus-watched: no report yet)
            mode, armed = v.mode, "-"
        else:
            mode, armed = v.mode, "yes" if v.armed else "no"
        # A bus-watched vehicle's id is its agent's word (marked *), not heard by the GCS.
        system = "-" if v.system_id is None else f"{v.system_id}{'*' if v.via_bus else ''}"
        lines.append(
            f"{k:>4} {system:>4} {mode:<9} {armed:<5} {link:>6} "
            f"{status.get(k, '-'):<18} {x:>8} {y:>8} {alt:>6} {v.speed:>5.1f} "
            f"{nbrs:>4} {sub:>3} {solve:>8} {slack[k]:>5} {fallback[k]:>8}"
        )
    return "\n".join(lines)
