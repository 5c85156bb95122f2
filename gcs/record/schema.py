"""The layout of a recording: what `RunRecorder` writes and `load_run` reads must agree on.

Application id and timeline, entity paths, the `trace/frame` fields and their dtypes, the agent
diagnostics series, the map's colours, and how odd-length input is fitted to a vehicle count.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

APPLICATION_ID = "meshswarm"
TIMELINE = "sim_time"

# Sub-swarm colours (matplotlib tab10), cycled by label.
SUBSWARM_COLORS: NDArray[np.uint8] = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.uint8,
)
SUBSWARM_COLORS.flags.writeable = False  # shared module constant: nobody may edit it
VISIBLE_ARC_COLOR = (0, 170, 0)
HIDDEN_ARC_COLOR = (150, 150, 150)
OBSTACLE_COLOR = (220, 40, 40)
TARGET_COLOR = (230, 160, 0)
ARROW_SECONDS = 1.0
"""A heading arrow is the distance flown in this time at the current speed."""

# The trace/frame fields and their dtypes: the contract between RunRecorder and load_run.
FRAME_FLOAT = ("positions", "speeds", "headings", "u_speed", "u_heading", "solve_ms", "predicted")
FRAME_INT = ("arcs", "subswarm")
FRAME_BOOL = ("arc_visible", "slack_used", "fallback")

DIAG_SERIES = (
    "solve_ms",
    "tick_ms",
    "slack",
    "fallback",
    "active_constraints",
    "visible_neighbours",
    "missed_deadlines",
    "safety_override",
)
"""An agent's per-tick diagnostics as recorded by a live run (`log_diag`): MPC solve and whole
tick time (ms), slack used, fallback flown and the obstacle safety layer's override (0/1),
threats constrained, visible neighbours and missed deadlines so far (counts). The in-process
simulator records `active_constraints` and `safety_override` (the rest is in its frames)."""

SAFETY_OVERRIDE_EVENT = (
    "safety layer overrides the MPC: braking short of an obstacle or a peer"
)
"""The event recorded when a vehicle's safety layer starts replacing its MPC's setpoints."""

VEHICLES_PATH = "world/uav"
"""The vehicles on the map: one instance each, in the row order of the frames."""
PREDICTED_PATH = "world/uav/predicted"
"""The MPC predictions: one strip per vehicle that has one."""
PAIRS_PATH = "distances/pairs"
"""Every pair's distance, one series per pair (i < j by row), up to `record_pairwise_max_n`..."""
NEAREST_PATH = "distances/nearest"
"""...beyond it each vehicle's distance to its nearest neighbour, one series per vehicle, and
the swarm's least separation."""
MIN_DISTANCE_PATH = "distances/min"
PER_VEHICLE_SERIES: tuple[tuple[str, str], ...] = (
    ("controls/u_heading", "u_heading"),
    ("controls/u_speed", "u_speed"),
    ("state/speed", "speeds"),
    ("solver/solve_ms", "solve_ms"),
    ("solver/slack", "slack_used"),
    ("solver/fallback", "fallback"),
)
"""(entity, SwarmFrame field) of the per-vehicle series: one entity each, one series a vehicle."""


def diag_path(series: str, agent_id: int) -> str:
    """Entity path of one agent's diagnostic series (one of `DIAG_SERIES`)."""
    return f"diag/{series}/{agent_id}"


def fit_length(a: Any, n: int, dtype: type, fill: Any) -> NDArray[Any]:
    """`a` as a 1-D array of length `n`: truncated or padded with `fill`."""
    flat: NDArray[Any] = np.asarray(a if a is not None else [], dtype=dtype).reshape(-1)
    out: NDArray[Any] = np.full(n, fill, dtype=dtype)
    k = min(n, flat.size)
    out[:k] = flat[:k]
    return out
