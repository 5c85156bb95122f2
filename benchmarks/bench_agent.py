"""Benchmark of `swarm-agent` against the bars of issue 4, on this machine.

1. Tick latency, telemetry received -> setpoint sent, with N agent processes (default 10, s1_n10)
   flying a real `sitl-fleet` at speedup 1: each agent's own measurement (diag `tick_ms`, from
   the arrival of the GLOBAL_POSITION_INT datagram to the SET_POSITION_TARGET_LOCAL_NED sent),
   p50/p99/max over a window of guided flight. Bar: p99 <= 5 ms.
2. Resident memory of every agent process over the same run (/proc VmRSS). Bar: < 200 MB.
3. Bus latency: a state published by one Zenoh session reaches another (separate sessions over
   tcp loopback, multicast scouting off), one-way, p50/p99/max. Bar: p99 <= 5 ms. Measured in
   one process (both sessions share the monotonic clock), so it includes the GIL hand-over.

    .venv/bin/python -m benchmarks.bench_agent [--scenario configs/scenarios/s1_n10.toml]
                                              [--window 20] [--bus-samples 2000]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agent.bus import Bus, BusSettings, wire
from agent.scenario import load_scenario
from gcs.launch import free_port
from tests.support.swarm import SwarmRun, read_rss_mb

ROOT = Path(__file__).resolve().parents[1]


def percentiles(samples: list[float]) -> str:
    a = np.asarray(samples)
    return (
        f"p50 {np.percentile(a, 50):.2f}  p99 {np.percentile(a, 99):.2f}  max {a.max():.2f} ms"
        f"  (n={a.size})"
    )


def bench_agents(
    scenario_path: Path, window_s: float, speedup: float, realtime_priority: int | None
) -> None:
    scenario = load_scenario(scenario_path)
    extra = ("--realtime-priority", str(realtime_priority)) if realtime_priority else ()
    with (
        tempfile.TemporaryDirectory() as tmp,
        SwarmRun(Path(tmp), "bench", scenario, scenario_path, speedup, agent_args=extra) as run,
    ):
        n = scenario.swarm.n
        rss: dict[int, float] = {}

        def sample_rss() -> None:
            for k, proc in run.agents.items():
                if proc.poll() is None:
                    rss[k] = max(rss.get(k, 0.0), read_rss_mb(proc.pid))

        run.until(lambda: run.all_status("guiding"), 120.0, "preflight")
        run.watch.tick_ms.clear()
        started = time.monotonic()
        last_rss = 0.0

        def done() -> bool:
            nonlocal last_rss
            if time.monotonic() - last_rss > 1.0:
                last_rss = time.monotonic()
                sample_rss()
            return time.monotonic() - started > window_s or run.all_status("arrived")

        run.until(done, window_s + 10.0, "measuring window")
        with run.watch.lock:
            ticks = list(run.watch.tick_ms)
        missed = {k: d.missed_deadlines for k, d in run.watch.diags.items()}
        policy = f"real-time priority {realtime_priority}" if realtime_priority else "normal"
        print(
            f"{n} agents ({policy} scheduling), speedup {speedup:g}, "
            f"{time.monotonic() - started:.1f} s guided"
        )
        print(f"  tick latency telemetry->setpoint: {percentiles(ticks)}")
        print(f"  missed deadlines per agent: {missed}")
        print(f"  RSS per agent (max over run): {max(rss.values()):.1f} MB max, "
              f"{np.mean(list(rss.values())):.1f} MB mean")  # fmt: skip
        print(f"  min separation {run.watch.min_separation_m:.1f} m, "
              f"min obstacle clearance {run.watch.min_clearance_m:.2f} m")  # fmt: skip
        run.stop_agents()
        for k in sorted(run.agents):
            lines = [line for line in run.log(k).splitlines() if "stopped after" in line]
            print("  " + (lines[-1].split(" INFO swarm-agent ")[-1] if lines else f"agent {k}: ?"))


def bench_bus(samples: int, rate_hz: float) -> None:
    pa, pb = free_port(), free_port()
    latencies: list[float] = []
    with (
        Bus(BusSettings(listen=(f"tcp/127.0.0.1:{pa}",)), "bench", 1, time.monotonic, 5.0) as a,
        Bus(
            BusSettings(listen=(f"tcp/127.0.0.1:{pb}",), connect=(f"tcp/127.0.0.1:{pa}",)),
            "bench", 2, time.monotonic, 5.0,
        ) as b,
    ):  # fmt: skip
        base = wire.StateMessage(1, 0, 0, 500.0, 100.0, 40.85, 14.26, 20.0, 5.0, 1.5, 0.3, 5.0,
                                 "guiding")  # fmt: skip

        def arrival(seq: int, timeout_s: float) -> float | None:
            """When b takes state `seq`, polling as an agent's loop does (here every 0.1 ms)."""
            deadline = time.perf_counter() + timeout_s
            while time.perf_counter() < deadline:
                if any(state.seq == seq for state, _ in b.take_states()):
                    return time.perf_counter()
                time.sleep(1e-4)
            return None

        seq = 0
        for _ in range(200):  # link up
            seq += 1
            a.publish_state(replace(base, seq=seq))
            if arrival(seq, 0.05) is not None:
                break
        period = 1.0 / rate_hz
        lost = 0
        for _ in range(samples):
            seq += 1
            sent = time.perf_counter()
            a.publish_state(replace(base, seq=seq))
            got = arrival(seq, period)
            if got is None:
                lost += 1
                continue
            latencies.append(1e3 * (got - sent))
            time.sleep(max(period - (time.perf_counter() - sent), 0.0))
        if lost:
            print(f"  bus: {lost} of {samples} states not heard within a period")
    print(f"bus one-way latency at {rate_hz:g} Hz: {percentiles(latencies)}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", type=Path, default=ROOT / "configs/scenarios/s1_n10.toml")
    p.add_argument("--window", type=float, default=20.0, help="wall seconds of guided flight")
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--bus-samples", type=int, default=2000)
    p.add_argument("--bus-rate", type=float, default=50.0)
    p.add_argument(
        "--realtime-priority", type=int, default=None, metavar="N",
        help="also fly the agents with --realtime-priority N (a second run)",
    )
    args = p.parse_args()
    bench_bus(args.bus_samples, args.bus_rate)
    bench_agents(args.scenario, args.window, args.speedup, None)
    if args.realtime_priority:
        bench_agents(args.scenario, args.window, args.speedup, args.realtime_priority)


if __name__ == "__main__":
    main()
