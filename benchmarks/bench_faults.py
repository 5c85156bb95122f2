"""The fault campaign of issue 14, in process: every single fault of `agent.faults` over
`s2_n10` and 10 seeds, each at a random time and on a random vehicle (seeded), against the bars.

    python -m benchmarks.bench_faults [--seeds 10] [--jobs 1] [--vehicle ideal|sitl]
                                      [--scenario s2_n10] [--kind KIND ...]
    python -m benchmarks.bench_faults --live [--scenario s1_n5] [--speedup 3] [--kind KIND ...]

Bars: 0 UAV and 0 obstacle collisions in every run, and every vehicle not itself failed
arrives (ends within the arrival reach of the target, `gcs.faults_sim.arrival_reach_m`, with
the swarm's arrival: the centroid of the vehicles flying the mission within the arrival
radius). Prints one row per fault: runs, swarm arrivals, unfailed vehicles arrived, collisions,
least separation and clearance, time to target (median; and of the same seeds with no fault),
peer and own positions the plausibility gates did not believe.

`--live` flies each fault a live run can inject on loopback once, seed 0, with `swarm-gcs run`'s
own code (sitl-fleet and one swarm-agent process per vehicle on loopback), and checks that each
ended with the documented behaviour (`EXPECTED`). `--live --lab` flies the bus faults instead, in
the network lab (needs root): every vehicle and its agent on a host of its own, peer to peer,
the GCS joined, striking the links between vehicles through its network hook
(`tests.support.labfaults`).

    python -m benchmarks.bench_faults --live --lab [--speedup 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from agent.faults import Fault
from agent.scenario import load_scenario, on_sitl_vehicle, scenario_dir
from gcs.faults_sim import GUIDED_TIMEOUT_S
from gcs.sim import simulate

CAMPAIGN = (
    "none", "kill_agent", "kill_agent+restart", "freeze_agent", "cut_mavlink", "cut_bus",
    "impair_bus", "partition_bus", "lose_gcs", "reboot_vehicle", "gps_glitch",
)  # fmt: skip
"""The faults flown: every kind once, kill_agent without and with a restart, and no fault."""
FAULT_WINDOW_S = (20.0, 120.0)
"""A fault begins at a random time in this window (the swarm meshed, well before arrival)."""
FAULT_STREAM = 0xFA17


def campaign_fault(kind: str, seed: int, n: int) -> Fault | None:
    """The fault of one campaign run: its time, vehicle, bearing and groups drawn from the
    seed (the same draw for every kind, so kinds are compared on the same time and vehicle)."""
    rng = np.random.default_rng((seed, FAULT_STREAM))
    at = round(float(rng.uniform(*FAULT_WINDOW_S)), 1)
    vehicle = int(rng.integers(1, n + 1))
    bearing = round(float(rng.uniform(0.0, 360.0)), 1)
    order = [int(k) for k in rng.permutation(np.arange(1, n + 1))]
    one = (vehicle,)
    match kind:
        case "none":
            return None
        case "kill_agent":
            return Fault("kill_agent", at, one)
        case "kill_agent+restart":
            return Fault("kill_agent", at, one, duration_s=20.0)
        case "freeze_agent" | "cut_mavlink":
            return Fault(kind, at, one, duration_s=10.0)
        case "cut_bus":
            return Fault(kind, at, one, duration_s=20.0)
        case "impair_bus":
            return Fault(kind, at, one, duration_s=30.0, loss_probability=0.5, latency_s=1.0)
        case "partition_bus":
            half = n // 2
            groups = (tuple(sorted(order[:half])), tuple(sorted(order[half:])))
            return Fault(kind, at, duration_s=30.0, groups=groups)
        case "lose_gcs":
            return Fault(kind, at)
        case "reboot_vehicle":
            return Fault(kind, at, one)
        case "gps_glitch":
            return Fault(kind, at, one, duration_s=8.0, offset_m=50.0, bearing_deg=bearing)
    raise ValueError(f"unknown campaign fault {kind!r}")


def fly(job: tuple[str, str, int, str]) -> dict[str, Any]:
    name, kind, seed, vehicle = job
    scenario = load_scenario(scenario_dir() / f"{name}.toml")
    if vehicle == "sitl":
        scenario = on_sitl_vehicle(scenario, 0.2, compensate_delay=True)
    fault = campaign_fault(kind, seed, scenario.swarm.n)
    summary = dict(simulate(scenario, seed, faults=() if fault is None else (fault,)).summary)
    summary["fault"] = fault.describe() if fault is not None else "none"
    return summary


LIVE_KINDS = (
    "kill_agent", "kill_agent+restart", "freeze_agent", "cut_mavlink", "lose_gcs",
    "reboot_vehicle", "gps_glitch",
)  # fmt: skip
EXPECTED = {
    "kill_agent": "held where it stopped",
    "kill_agent+restart": "rejoined and arrived with the swarm",
    "freeze_agent": "resumed and arrived with the swarm",
    "cut_mavlink": "resumed and arrived with the swarm",
    "lose_gcs": "the swarm arrived and held",
    "reboot_vehicle": "out of guided mode, not commanded",
    "gps_glitch": "gated and arrived with the swarm",
    "cut_bus": "its neighbours held, it rejoined and arrived with the swarm",
    "impair_bus": "arrived with the swarm",
    "partition_bus": "both sides held, rejoined and arrived with the swarm",
}
"""The documented behaviour (README, "Faults") each live run must end with."""


def behaved(kind: str, summary: dict[str, Any]) -> bool:
    """Whether a live run's summary shows the behaviour EXPECTED of its fault."""
    block = summary.get("faults")
    if not block or summary.get("outcome") != "arrived":
        return False
    row = block["schedule"][0]
    struck = [int(k) for k in row["vehicles"]]
    ends = [v["at_the_end"] for v in row["vehicles"].values()]
    if kind == "kill_agent":
        return all(v["speed_at_end_mps"] < 0.5 for v in row["vehicles"].values())
    if kind == "reboot_vehicle":
        return all(end.startswith("overridden") for end in ends)
    return all(k in block["arrived_vehicles"] for k in struck)


def fly_live(name: str, kind: str, speedup: float, out: Path) -> dict[str, Any]:
    from gcs.live import run_live

    scenario = load_scenario(scenario_dir() / f"{name}.toml")
    # Every setpoint safe to fly for the autopilot's guided timeout (README, "Faults").
    hold = dataclasses.replace(scenario.params, setpoint_hold_s=GUIDED_TIMEOUT_S)
    scenario = dataclasses.replace(scenario, params=hold)
    fault = campaign_fault(kind, 0, scenario.swarm.n)
    assert fault is not None
    summary = dict(run_live(scenario, 0, out / kind, speedup, status_out=None, faults=(fault,)))
    summary["fault"] = fault.describe()
    return summary


LAB_KINDS = ("cut_bus", "impair_bus", "partition_bus")


def fault_toml(fault: Fault) -> str:
    """A `[[faults]]` table for a schedule file."""
    lines = ["[[faults]]", f'kind = "{fault.kind}"', f"at_s = {fault.at_s}"]
    if fault.ids:
        lines.append(f"ids = {list(fault.ids)}")
    for key in ("duration_s", "loss_probability", "latency_s"):
        if (value := getattr(fault, key)) is not None:
            lines.append(f"{key} = {value}")
    if fault.groups:
        lines.append(f"groups = {[list(g) for g in fault.groups]}")
    return "\n".join(lines) + "\n"


def fly_lab(name: str, kind: str, speedup: float, out: Path) -> dict[str, Any]:
    from tests.support.labswarm import CLEAN, LabSwarm
    from tests.support.netlab import NetLab

    path = scenario_dir() / f"{name}.toml"
    scenario = load_scenario(path)
    fault = campaign_fault(kind, 0, scenario.swarm.n)
    assert fault is not None
    workdir = out / f"lab-{kind}"
    workdir.mkdir(parents=True, exist_ok=True)
    schedule = workdir / "faults.toml"
    schedule.write_text(fault_toml(fault))
    with NetLab() as lab:
        swarm = LabSwarm(
            lab, path, scenario, 0, "peer", CLEAN, workdir, speedup=speedup,
            faults_path=schedule,
        )  # fmt: skip
        swarm.build()
        swarm.start()
        run = swarm.fly()
    summary = dict(run.summary or {"outcome": f"no summary (exit {run.exit_code})"})
    summary.setdefault("collisions_uav", -1)
    summary.setdefault("collisions_obstacle", -1)
    summary.setdefault("min_separation_m", None)
    summary["fault"] = fault.describe()
    return summary


def main_live(args: argparse.Namespace) -> None:
    if args.lab:
        from tests.support.netlab import lab_unavailable_reason

        if (why := lab_unavailable_reason()) is not None:
            raise SystemExit(f"bench_faults --lab: the network lab cannot run here: {why}")
    pool = LAB_KINDS if args.lab else LIVE_KINDS
    kinds = [k for k in pool if not args.kind or k in args.kind]
    out = Path(args.out)
    where = "in the network lab (peer, GCS joined)" if args.lab else "on loopback"
    print(f"{args.scenario} live {where} at {args.speedup:g}x, seed 0, one run per fault")
    print(f"{'fault':38s} {'outcome':9s} {'uav':>4s} {'obst':>4s} {'min sep':>7s} "
          f"{'unfailed':>9s}  behaviour")  # fmt: skip
    failures = []
    for kind in kinds:
        fly_one = fly_lab if args.lab else fly_live
        s = fly_one(args.scenario, kind, args.speedup, out)
        block = s.get("faults") or {}
        ok = behaved(kind, s) and s["collisions_uav"] == 0 and s["collisions_obstacle"] == 0
        unfailed = f"{block.get('unfailed_arrived', 0)}/{block.get('unfailed', 0)}"
        separation = s["min_separation_m"] if s["min_separation_m"] is not None else math.nan
        print(
            f"{s['fault']:38s} {s['outcome']:9s} {s['collisions_uav']:4d} "
            f"{s['collisions_obstacle']:4d} {separation:7.2f} {unfailed:>9s}  "
            f"{EXPECTED[kind] if ok else 'NOT as documented: ' + s.get('reason', '')}"
        )
        if not ok:
            failures.append(kind)
    print("bars met" if not failures else "BARS MISSED: " + ", ".join(failures))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--vehicle", choices=("ideal", "sitl"), default="ideal")
    parser.add_argument("--scenario", help="default s2_n10, live s1_n5")
    parser.add_argument("--kind", action="append", choices=CAMPAIGN, help="only these")
    parser.add_argument("--live", action="store_true", help="one live run per fault instead")
    parser.add_argument("--lab", action="store_true", help="live: the bus faults, in the lab")
    parser.add_argument("--speedup", type=float, default=3.0, help="live: SITL speed-up")
    parser.add_argument("--out", default="runs/bench_faults", help="live: run directories")
    args = parser.parse_args()
    if args.live:
        args.scenario = args.scenario or "s1_n5"
        main_live(args)
        return
    args.scenario = args.scenario or "s2_n10"
    kinds = [k for k in CAMPAIGN if not args.kind or k in args.kind or k == "none"]
    jobs = [(args.scenario, k, s, args.vehicle) for k in kinds for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(fly, jobs))
    print(f"{args.scenario}, {args.vehicle} vehicle, seeds 0..{args.seeds - 1}")
    print(
        f"{'fault':19s} {'runs':>4s} {'swarm':>5s} {'unfailed':>9s} {'uav':>4s} {'obst':>4s} "
        f"{'min sep':>7s} {'min clr':>7s} {'T median':>8s} {'T none':>6s} {'peer':>5s} {'own':>4s}"
    )
    baseline = [r for (_, k, _, _), r in zip(jobs, rows, strict=True) if k == "none"]
    t_none = statistics.median(r["sim_time_s"] for r in baseline)
    failures: list[str] = []
    for kind in kinds:
        runs = [r for (_, k, _, _), r in zip(jobs, rows, strict=True) if k == kind]
        swarm = sum(r["arrived"] for r in runs)
        blocks = [r.get("faults") for r in runs]
        unfailed = sum(b["unfailed"] if b else r["n"] for b, r in zip(blocks, runs, strict=True))
        arrived = sum(
            b["unfailed_arrived"] if b else (r["n"] if r["arrived"] else 0)
            for b, r in zip(blocks, runs, strict=True)
        )
        uav = sum(r["collisions_uav"] for r in runs)
        obstacle = sum(r["collisions_obstacle"] for r in runs)
        separation = min(r["min_separation_m"] for r in runs)
        clearance = min(r["min_obstacle_clearance_m"] for r in runs)
        t_med = statistics.median(r["sim_time_s"] for r in runs)
        peer = sum(r.get("peer_positions_not_believed", 0) for r in runs)
        own = sum(b["own_positions_not_believed"] for b in blocks if b)
        print(
            f"{kind:19s} {len(runs):4d} {swarm:5d} {arrived:4d}/{unfailed:<4d} {uav:4d} "
            f"{obstacle:4d} {separation:7.2f} {clearance:7.2f} {t_med:8.1f} {t_none:6.1f} "
            f"{peer:5d} {own:4d}"
        )
        if uav or obstacle or arrived != unfailed or swarm != len(runs):
            failures.append(f"{kind}: {arrived}/{unfailed} unfailed arrived, {uav}+{obstacle} "
                            f"collisions, {swarm}/{len(runs)} swarm arrivals")  # fmt: skip
    print("bars met" if not failures else "BARS MISSED: " + "; ".join(failures))


if __name__ == "__main__":
    main()
