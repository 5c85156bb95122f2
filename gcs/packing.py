"""The packing-density experiment (section 6, eq. 31, Figure 30): obstacle-free swarms of growing
N fly towards a far target; once the mesh has settled, the density of every tick is measured and
the minimum and maximum per N reported."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.guidance.params import GuidanceParams
from agent.scenario import Scenario, SwarmSpec
from agent.vehicle import VehicleLimits
from gcs.metrics import packing_density
from gcs.sim import simulate
from gcs.trace import MissionGeometry, SwarmFrame

SETTLE_S = 100.0
"""Time given to an out-of-formation start to settle into the mesh before measuring."""
MEASURE_S = 60.0
"""Length of the measuring window after SETTLE_S."""


@dataclass
class _DensityProbe:
    """Frame sink that measures eq. 31 on every tick of the measuring window."""

    desired_distance_m: float
    densities: list[float] = dataclasses.field(default_factory=list)
    triangles: list[int] = dataclasses.field(default_factory=list)

    def log_mission(self, mission: MissionGeometry) -> None:
        return None

    def log_frame(self, frame: SwarmFrame) -> None:
        if frame.time_s < SETTLE_S:
            return
        self.densities.append(packing_density(frame.positions, self.desired_distance_m))
        n, arcs = frame.positions.shape[0], frame.arcs.shape[0]
        # Euler's formula for a triangulated point set: triangles = arcs - n + 1 (one component).
        self.triangles.append(max(arcs - n + 1, 0))


def open_field_scenario(n: int, params: GuidanceParams, vehicle: VehicleLimits) -> Scenario:
    """N vehicles out of formation in a disc, heading for a target too far to reach."""
    start_radius = 20.0 * math.sqrt(n) + 10.0
    duration = SETTLE_S + MEASURE_S
    far = start_radius + params.speed_max_mps * duration + 500.0
    return Scenario(
        name=f"packing_n{n}",
        duration_s=duration,
        target=(0.0, far),
        arrival_radius_m=1.0,
        swarm=SwarmSpec(n=n, start=(0.0, 0.0), start_radius_m=start_radius),
        params=params,
        vehicle=vehicle,
    )


def packing_experiment(
    sizes: list[int], seeds: list[int], params: GuidanceParams, vehicle: VehicleLimits
) -> dict[str, Any]:
    """Min and max density per swarm size over the measuring windows of every seed."""
    results = []
    for n in sizes:
        probe = _DensityProbe(params.desired_distance_m)
        for seed in seeds:
            simulate(open_field_scenario(n, params, vehicle), seed, probe)
        densities = np.asarray(probe.densities)
        results.append(
            {
                "n": n,
                "density_min": float(densities.min()),
                "density_max": float(densities.max()),
                "density_median": float(np.median(densities)),
                "n_triangles": int(np.median(probe.triangles)),
                "seeds": list(seeds),
            }
        )
    return {"desired_distance_m": params.desired_distance_m, "results": results}
