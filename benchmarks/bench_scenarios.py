"""Every shipped scenario over 10 seeds in the in-process simulator, against issue 2's bars.

    python -m benchmarks.bench_scenarios [--seeds 10] [--jobs 2] [--out runs/bench]
                                         [--sitl-vehicle DELAY [--compensate-delay]]
                                         [--scenario NAME ...] [--sim KEY=VALUE ...]

Bars: 0 UAV and 0 obstacle collisions, every run arrives, d_mean_final_m within 10 % of d_bar,
and s2_n10 at least 20 times faster than real time (measured on a run of its own, since
parallel runs share the cores). Writes the per-run summaries to OUT/scenarios.json.
With --sitl-vehicle every run flies the built-in SITL's ArduCopter (stock parameters) instead of
the ideal vehicle, the agents' MPC modelling its velocity loop from those parameters as the agent
does on board, each setpoint acting DELAY s late (a live run's conditions); with
--compensate-delay the guidance also knows DELAY and predicts ahead over it. `--sim KEY=VALUE`
(repeatable) sets a `[sim]` field of every scenario, the value read as TOML, e.g. `--sim
loss_probability=0.3 --sim latency_s=1.0` for impaired links (the speed run stays clean).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
import typing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from agent.guidance.params import ConfigError, coerce_value
from agent.scenario import Scenario, SimOptions, load_scenario, on_sitl_vehicle, shipped_scenarios
from gcs.sim import simulate
from gcs.summary import RunSummary, aggregate_smoothness

SMOOTHNESS_COLUMNS = (
    ("u_psi_sign_changes_per_min", "psi sc/min", "{:10.1f}"),
    ("u_v_sign_changes_per_min", "V sc/min", "{:8.1f}"),
    ("u_psi_sign_changes_per_min_quiet", "psi quiet", "{:9.1f}"),
    ("u_psi_at_limit_share", "psi@lim", "{:7.1%}"),
    ("u_v_at_limit_share", "V@lim", "{:6.1%}"),
    ("turn_rate_rms_rps", "turn rms", "{:8.2f}"),
    ("accel_along_rms_mps2", "a along", "{:7.2f}"),
    ("accel_across_rms_mps2", "a across", "{:8.2f}"),
    ("path_ratio_mean", "path mean", "{:9.3f}"),
    ("path_ratio_max", "path max", "{:8.3f}"),
    ("energy_mean_m2ps3", "energy", "{:7.0f}"),
)
"""(smoothness key, column head, format) of the smoothness table: medians over the seeds."""


def sim_overrides(assignments: list[str]) -> dict[str, Any]:
    """`--sim key=value` pairs as `SimOptions` fields, each value read as TOML and checked."""
    hints = typing.get_type_hints(SimOptions)
    overrides: dict[str, Any] = {}
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        key = key.strip()
        if not sep or key not in hints or key == "links":
            raise ConfigError(f"--sim expects KEY=VALUE with KEY a [sim] field, got {assignment!r}")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"--sim {key}: not a TOML value: {text!r} ({err})") from None
        overrides[key] = coerce_value(hints[key], value, f"--sim {key}")
    return overrides


def with_sim(scenario: Scenario, overrides: dict[str, Any]) -> Scenario:
    try:
        sim = dataclasses.replace(scenario.sim, **overrides)
    except ConfigError as err:
        raise ConfigError(f"--sim: {err}") from None
    return dataclasses.replace(scenario, sim=sim)


def fly(job: tuple[Path, int, float | None, bool, dict[str, Any]]) -> dict[str, Any]:
    path, seed, sitl_vehicle, compensate, sim = job
    scenario = with_sim(load_scenario(path), sim)
    if sitl_vehicle is not None:
        scenario = on_sitl_vehicle(scenario, sitl_vehicle, compensate_delay=compensate)
    return dict(simulate(scenario, seed).summary)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", default="runs/bench")
    parser.add_argument("--sitl-vehicle", type=float, metavar="DELAY")
    parser.add_argument(
        "--compensate-delay", action="store_true",
        help="with --sitl-vehicle: the guidance predicts ahead over DELAY (actuation_delay_s)",
    )  # fmt: skip
    parser.add_argument("--scenario", action="append", help="only these (names); default all")
    parser.add_argument(
        "--sim", action="append", default=[], metavar="KEY=VALUE",
        help="set a [sim] field of every scenario, e.g. --sim latency_s=1.0 (repeatable)",
    )  # fmt: skip
    args = parser.parse_args()
    try:
        sim = sim_overrides(args.sim)
        for path in shipped_scenarios():
            with_sim(load_scenario(path), sim)  # refuse a bad value before flying anything
    except ConfigError as err:
        parser.error(str(err))
    sitl = args.sitl_vehicle
    paths = [p for p in shipped_scenarios() if not args.scenario or p.stem in args.scenario]
    jobs = [
        (path, seed, sitl, args.compensate_delay, sim)
        for path in paths
        for seed in range(args.seeds)
    ]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        runs = list(pool.map(fly, jobs))
    print(
        f"{'scenario':8s} {'runs':>4s} {'arrived':>7s} {'coll uav':>8s} {'coll obs':>8s} "
        f"{'min sep':>7s} {'min clr':>7s} {'d_mean min':>10s} {'max':>6s} {'t_target':>8s} "
        f"{'slack':>6s} {'fallbk':>6s}"
    )
    failures = []
    for path in paths:
        name = path.stem
        rows = [r for r in runs if r["scenario"] == name]
        d_bar = load_scenario(path).params.desired_distance_m
        d_means = [r["d_mean_final_m"] for r in rows]
        arrived = sum(r["arrived"] for r in rows)
        c_uav = sum(r["collisions_uav"] for r in rows)
        c_obs = sum(r["collisions_obstacle"] for r in rows)
        clearances = [
            r["min_obstacle_clearance_m"] for r in rows if r["min_obstacle_clearance_m"] is not None
        ]
        t_target = [r["time_to_target_s"] for r in rows if r["time_to_target_s"] is not None]
        print(
            f"{name:8s} {len(rows):4d} {arrived:7d} {c_uav:8d} {c_obs:8d} "
            f"{min(r['min_separation_m'] for r in rows):7.1f} "
            f"{min(clearances) if clearances else float('nan'):7.1f} "
            f"{min(d_means):10.1f} {max(d_means):6.1f} "
            f"{max(t_target) if t_target else float('nan'):8.0f} "
            f"{sum(r['qp_slack_ticks'] for r in rows):6d} "
            f"{sum(r['fallback_ticks'] for r in rows):6d}"
        )
        if arrived < len(rows) or c_uav or c_obs:
            failures.append(f"{name}: arrival or collision bar")
        if any(abs(d - d_bar) > 0.1 * d_bar for d in d_means):
            failures.append(f"{name}: d_mean_final_m outside 10 % of {d_bar}")
    print("\nsmoothness, median over the seeds (sc: sign changes per vehicle-minute; @lim: share")
    print("of ticks at the bound; rms of the flown turn rate [rad/s] and acceleration [m/s^2];")
    print("path / straight line; energy: integral of |a|^2 per vehicle [m^2/s^3])")
    widths = [len(f.format(0.0)) for _, _, f in SMOOTHNESS_COLUMNS]
    print(f"{'scenario':8s} " + " ".join(f"{h:>{w}s}" for (_, h, _), w in
                                        zip(SMOOTHNESS_COLUMNS, widths, strict=True)))  # fmt: skip
    for path in paths:
        summaries = [typing.cast(RunSummary, r) for r in runs if r["scenario"] == path.stem]
        medians = aggregate_smoothness(summaries)
        cells = []
        for (key, _, fmt), width in zip(SMOOTHNESS_COLUMNS, widths, strict=True):
            value = medians[key]["median"]
            cells.append(f"{'n/a':>{width}s}" if value is None else fmt.format(value))
        print(f"{path.stem:8s} " + " ".join(cells))
    speed_run = simulate(
        load_scenario(next(p for p in shipped_scenarios() if p.stem == "s2_n10")), 0
    )
    factor = speed_run.summary["sim_time_s"] / speed_run.summary["wall_time_s"]
    print(f"s2_n10 seed 0 alone: {factor:.1f} x real time (bar: >= 20)")
    if factor < 20.0:
        failures.append("s2_n10 real-time factor below 20")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenarios.json").write_text(json.dumps(runs, indent=2) + "\n")
    print("all bars met" if not failures else "bars missed: " + "; ".join(failures))


if __name__ == "__main__":
    main()
