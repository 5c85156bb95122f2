"""The trap layouts of `configs/traps/` (walls, a U, a single-file opening, a way that closes in
flight, no way at all) over 10 seeds, on the ideal vehicle and on the built-in SITL's ArduCopter,
against issue 12's bars.

    python -m benchmarks.bench_traps [--seeds 10] [--jobs 1] [--vehicle ideal|sitl|both]
                                     [--delay 0.2] [--scenario NAME ...]

Bars: 0 UAV and 0 obstacle collisions in every run; arrival wherever a way exists; a run whose
way closes ends `blocked`; a layout with no way is refused at load. The SITL vehicle flies
ArduCopter's stock parameters with setpoints acting DELAY s late and guidance that knows it.
Prints one row per layout and vehicle: runs, arrivals, blocked ends, collisions, the lowest
obstacle clearance, safety-layer overrides (median per run) and times to target.
"""

from __future__ import annotations

import argparse
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from agent.guidance.params import ConfigError
from agent.scenario import load_scenario, on_sitl_vehicle, trap_scenarios
from gcs.sim import simulate

EXPECTED = {"closing_gap": "blocked", "no_way": "refused"}
"""How a layout must end when it is not an arrival."""


def fly(job: tuple[Path, int, str, float]) -> dict[str, Any]:
    path, seed, vehicle, delay = job
    scenario = load_scenario(path)
    if vehicle == "sitl":
        scenario = on_sitl_vehicle(scenario, delay, compensate_delay=True)
    return dict(simulate(scenario, seed).summary)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--vehicle", choices=("ideal", "sitl", "both"), default="both")
    parser.add_argument("--delay", type=float, default=0.2)
    parser.add_argument("--scenario", action="append", help="only these (names); default all")
    args = parser.parse_args()
    paths = [p for p in trap_scenarios() if not args.scenario or p.stem in args.scenario]
    vehicles = ("ideal", "sitl") if args.vehicle == "both" else (args.vehicle,)
    flyable: list[Path] = []
    failures: list[str] = []
    for path in paths:
        try:
            load_scenario(path)
            flyable.append(path)
            refused = None
        except ConfigError as exc:
            refused = str(exc)
        expected = EXPECTED.get(path.stem, "arrived")
        if (refused is not None) != (expected == "refused"):
            failures.append(f"{path.stem}: refused={refused is not None}, expected {expected}")
        if refused is not None:
            print(f"{path.stem:12s} refused at load: {refused.split(': ', 1)[-1]}")
    jobs = [(p, s, v, args.delay) for v in vehicles for p in flyable for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(fly, jobs))
    head = (
        f"{'layout':12s} {'vehicle':7s} {'runs':>4s} {'arrived':>7s} {'blocked':>7s} "
        f"{'uav':>4s} {'obst':>4s} {'min clr':>7s} {'overr':>5s} {'T median':>8s} {'T max':>6s}"
    )
    print(head)
    for vehicle in vehicles:
        for path in flyable:
            runs = [
                r for (p, _, v, _), r in zip(jobs, rows, strict=True) if p == path and v == vehicle
            ]
            arrived = [r for r in runs if r["arrived"]]
            blocked = [r for r in runs if r.get("outcome") == "blocked"]
            uav = sum(r["collisions_uav"] for r in runs)
            obstacle = sum(r["collisions_obstacle"] for r in runs)
            clearance = min(r["min_obstacle_clearance_m"] for r in runs)
            overrides = statistics.median(r.get("safety_overrides", 0) for r in runs)
            times = [r["time_to_target_s"] for r in arrived]
            t_med = f"{statistics.median(times):8.1f}" if times else f"{'-':>8s}"
            t_max = f"{max(times):6.1f}" if times else f"{'-':>6s}"
            print(
                f"{path.stem:12s} {vehicle:7s} {len(runs):4d} {len(arrived):7d} {len(blocked):7d} "
                f"{uav:4d} {obstacle:4d} {clearance:7.2f} {overrides:5.0f} {t_med} {t_max}"
            )
            expected = EXPECTED.get(path.stem, "arrived")
            ended = len(arrived) if expected == "arrived" else len(blocked)
            if uav or obstacle or ended != len(runs):
                failures.append(f"{path.stem} on {vehicle}: {ended}/{len(runs)} {expected}")
    print("bars met" if not failures else "BARS MISSED: " + "; ".join(failures))


if __name__ == "__main__":
    main()
