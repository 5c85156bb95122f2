"""The swarm over a real network (issue 13's table): a scenario (default s1_n10) flown in the
network lab at speed-up 1, every vehicle and its agent in a namespace of its own, the GCS
joining them (`swarm-gcs run --join`), peer to peer and through `swarm-gcs router`, on each of
the impairments of `tests.support.labswarm.LAB_CASES` (clean, 10 % and 30 % loss, 200 +- 50 ms
delay, a 250 kbit/s cap per vehicle link); beside each, its in-process twin (`swarm-gcs sim`
with the built-in SITL's vehicle, the same seed and the same impairment on the simulated bus).
Prints one row per case: outcome, arrival time, closest pair, obstacle clearance, the bytes
each vehicle's link carried per second, and the twin's figures.

Needs root and network namespaces (as the lab tests do). Long: about (duration + 1 min) per
lab run.

    python -m benchmarks.bench_lab                       # everything (about 1.5 h for s1_n10)
    python -m benchmarks.bench_lab --topology peer --case clean "loss 30 %"
    python -m benchmarks.bench_lab --transport quic      # QUIC, mTLS, states as datagrams
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

from agent.scenario import LinkOptions, Scenario, load_scenario, scenario_dir
from gcs.sim import simulate
from tests.support.labswarm import (
    LAB_CASES,
    Impairment,
    LabSwarm,
    Topology,
    Transport,
    bus_delay_s,
)  # fmt: skip
from tests.support.netlab import NetLab, lab_unavailable_reason


def twin_scenario(scenario: Scenario, impairment: Impairment, topology: Topology) -> Scenario:
    """The scenario as the in-process simulator flies the lab's case: the live run's vehicle
    (the built-in SITL's loop), clocks booted apart (one sitl-fleet per host) and the same
    impairment on every vehicle's link (a message between two vehicles crosses both links'
    loss rules, so the shares compound; its delay is the relay's, twice through the router)."""
    hops = 2 if topology == "router" else 1
    links = LinkOptions(
        ids=tuple(range(1, scenario.swarm.n + 1)),
        loss_probability=impairment.loss,
        bandwidth_bps=impairment.rate_kbit * 1000.0 if impairment.rate_kbit else None,
    )
    sim = dataclasses.replace(
        scenario.sim,
        vehicle="sitl",
        peer_clock="own",
        latency_s=scenario.sim.latency_s + bus_delay_s(impairment, topology),
        jitter_s=hops * impairment.jitter_ms / 1000.0,
        links=(links,),
    )
    return dataclasses.replace(scenario, sim=sim)


def _fmt(value: Any, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default=str(scenario_dir() / "s1_n10.toml"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--speedup", type=float, default=1.0)
    parser.add_argument("--topology", nargs="+", default=["peer", "router"])
    parser.add_argument(
        "--case", nargs="+", default=[c.name for c in LAB_CASES],
        help="impairment names: " + ", ".join(c.name for c in LAB_CASES),
    )  # fmt: skip
    parser.add_argument(
        "--transport", choices=("tcp", "quic"), default="tcp",
        help="the bus's links: tcp (plain) or quic (mutual TLS, access control, the states as "
        "datagrams)",
    )  # fmt: skip
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temp dir)")
    args = parser.parse_args(argv)
    if (why := lab_unavailable_reason()) is not None:
        print(f"bench_lab: the network lab cannot run here: {why}", file=sys.stderr)
        return 2
    cases = {c.name: c for c in LAB_CASES}
    unknown = [name for name in args.case if name not in cases]
    if unknown:
        parser.error(f"unknown case(s) {unknown}")
    path = Path(args.scenario)
    scenario = load_scenario(path)
    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_lab-"))
    rows: list[dict[str, Any]] = []
    header = (
        f"{'topology':8} {'case':18} {'exit':>4} {'outcome':9} {'T [s]':>6} {'sep [m]':>7} "
        f"{'clr [m]':>7} {'coll':>4} {'kB/s out':>8} {'kB/s in':>7} | twin: "
        f"{'outcome':9} {'T [s]':>6} {'sep [m]':>7} {'clr [m]':>7}"
    )
    transport: Transport = args.transport
    print(
        f"{scenario.name} seed {args.seed} at speed-up {args.speedup:g} over {transport}; "
        f"runs in {root}"
    )
    print(header)
    for topology in args.topology:
        for name in args.case:
            impairment = cases[name]
            workdir = root / f"{topology}-{name.replace(' ', '_').replace('/', '_')}"
            with NetLab() as lab:
                swarm = LabSwarm(
                    lab, path, scenario, args.seed, topology, impairment, workdir,
                    speedup=args.speedup, transport=transport,
                )  # fmt: skip
                swarm.build()
                swarm.start()
                run = swarm.fly()
            twin = simulate(twin_scenario(scenario, impairment, topology), args.seed).summary
            live = run.summary or {}
            out_rates = [tx for tx, _ in run.link_bytes_per_s.values()]
            in_rates = [rx for _, rx in run.link_bytes_per_s.values()]
            row = {
                "topology": topology, "transport": transport, "case": name, "exit": run.exit_code,
                "live": live, "twin": dict(twin),
                "kBps_out_mean": statistics.fmean(out_rates) / 1e3 if out_rates else None,
                "kBps_in_mean": statistics.fmean(in_rates) / 1e3 if in_rates else None,
            }  # fmt: skip
            rows.append(row)
            coll = None
            if live:
                coll = live["collisions_uav"] + live["collisions_obstacle"]
            print(
                f"{topology:8} {name:18} {_fmt(run.exit_code, 'd'):>4} "
                f"{live.get('outcome', '-'):9} {_fmt(live.get('time_to_target_s')):>6} "
                f"{_fmt(live.get('min_separation_m')):>7} "
                f"{_fmt(live.get('min_obstacle_clearance_m'), '.2f'):>7} {_fmt(coll, 'd'):>4} "
                f"{_fmt(row['kBps_out_mean'], '.2f'):>8} {_fmt(row['kBps_in_mean'], '.2f'):>7} | "
                f"{twin.get('outcome', '-'):15} {_fmt(twin.get('time_to_target_s')):>6} "
                f"{_fmt(twin.get('min_separation_m')):>7} "
                f"{_fmt(twin.get('min_obstacle_clearance_m'), '.2f'):>7}",
                flush=True,
            )
    (root / "bench_lab.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    print(f"rows: {root / 'bench_lab.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
