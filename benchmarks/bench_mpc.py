"""MPC solve time per tick, per QP back-end, on a shipped scenario flown in-process.

    python -m benchmarks.bench_mpc [--scenario configs/scenarios/s2_n10.toml] [--seed 0]
                                   [--solvers daqp osqp]

Prints, per solver: the solver's own solve time (p50 / p99 / max, ms), the whole agent tick
(topology share, potential field, constraint build, solve, post-processing), iterations and the
real-time factor of the run. The bars of issue 2 are p99 <= 1 ms and max <= 5 ms for the solve.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from agent.scenario import load_scenario
from gcs.sim import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="configs/scenarios/s2_n10.toml")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--solvers", nargs="+", default=["daqp", "osqp"])
    args = parser.parse_args()
    base = load_scenario(Path(args.scenario))
    print(f"scenario {base.name}, seed {args.seed}, N = {base.swarm.n}")
    print(
        f"{'solver':10s} {'solve p50':>10s} {'p99':>8s} {'max':>8s} {'tick p50':>9s} {'p99':>8s} "
        f"{'max':>8s} {'x real time':>12s}  bars"
    )
    for solver in args.solvers:
        scenario = dataclasses.replace(base, params=dataclasses.replace(base.params, solver=solver))
        started = time.perf_counter()
        summary = simulate(scenario, args.seed).summary
        wall = time.perf_counter() - started
        solve, tick = summary["mpc_solve_ms"], summary["agent_tick_ms"]
        bars = "PASS" if solve["p99"] <= 1.0 and solve["max"] <= 5.0 else "FAIL"
        print(
            f"{solver:10s} {solve['p50']:10.3f} {solve['p99']:8.3f} {solve['max']:8.3f} "
            f"{tick['p50']:9.3f} {tick['p99']:8.3f} {tick['max']:8.3f} "
            f"{summary['sim_time_s'] / wall:12.1f}  {bars}"
        )


if __name__ == "__main__":
    main()
