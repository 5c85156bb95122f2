"""Live runs against the in-process simulator, for the bars of issue 5:

    `s1_n5` live at --speedup 5 and `s2_n10` live at --speedup 2 complete with zero collisions
    and arrival, and their summaries agree with `swarm-gcs sim` on the same scenario and seed.

Each case flies `swarm-gcs run` (a real sitl-fleet, one swarm-agent process per vehicle, the
GCS) and then the same scenario and seed in process twice: on the paper's ideal vehicle
(`swarm-gcs sim` as shipped) and on the SITL's vehicle with the agent's velocity-lag model
(`[sim] vehicle = "sitl"`), which is what the live run flies. One line per run.

    .venv/bin/python -m benchmarks.bench_live [--seeds 0 1] [--case s1_n5:5 s2_n10:2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from agent.scenario import load_scenario, on_sitl_vehicle
from gcs.sim import simulate

ROOT = Path(__file__).resolve().parents[1]


def live(scenario_path: Path, seed: int, speedup: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        started = time.monotonic()
        proc = subprocess.run(
            [sys.executable, "-m", "gcs.cli", "run", str(scenario_path), "--seed", str(seed),
             "--speedup", str(speedup), "--out", str(out)],
            capture_output=True, text=True, timeout=1800, check=False,
        )  # fmt: skip
        summary_file = out / "summary.json"
        if not summary_file.is_file():
            raise RuntimeError(f"no summary (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
        row: dict[str, Any] = json.loads(summary_file.read_text())["runs"][0]
        row["exit"] = proc.returncode
        row["wall"] = time.monotonic() - started
        return row


def line(label: str, row: dict[str, Any]) -> str:
    def num(key: str, fmt: str) -> str:
        value = row.get(key)
        return "-" if value is None else format(value, fmt)

    return (
        f"  {label:<22} arrived {row['arrived']!s:<5} t {num('time_to_target_s', '6.1f')} s"
        f"  collisions uav/obs {row['collisions_uav']}/{row['collisions_obstacle']}"
        f"  min sep {num('min_separation_m', '5.1f')} m"
        f"  min clearance {num('min_obstacle_clearance_m', '5.2f')} m"
        f"  d_mean final {num('d_mean_final_m', '5.1f')} m  slack ticks {row['qp_slack_ticks']}"
        f"  {smoothness(row)}"
    )


def smoothness(row: dict[str, Any]) -> str:
    """Issue 11's figures of the run: u_psi sign changes per vehicle-minute, flown turn rate."""
    block = row.get("smoothness") or {}
    changes, rms = block.get("u_psi_sign_changes_per_min"), block.get("turn_rate_rms_rps")
    if changes is None or rms is None:
        return "u_psi sc/min -  turn rms -"
    return f"u_psi sc/min {changes:.1f}  turn rms {rms:.2f} rad/s"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--case", nargs="+", default=["s1_n5:5", "s2_n10:2"], help="SCENARIO:SPEEDUP")
    args = p.parse_args()
    for case in args.case:
        name, speedup_text = case.split(":")
        speedup = float(speedup_text)
        path = ROOT / "configs" / "scenarios" / f"{name}.toml"
        scenario = load_scenario(path)
        for seed in args.seeds:
            print(f"{name} seed {seed}, live at --speedup {speedup:g}:", flush=True)
            row = live(path, seed, speedup)
            tick_p99_s = row["agent_tick_ms"]["p99"] * 1e-3
            print(
                line("live", row) + f"  exit {row['exit']}  wall {row['wall']:.0f} s"
                f"  tick p99 {row['agent_tick_ms']['p99']:.1f} ms", flush=True,
            )  # fmt: skip
            ideal = simulate(scenario, seed).summary
            print(line("sim, ideal vehicle", ideal), flush=True)
            flown = on_sitl_vehicle(scenario, speedup * tick_p99_s)
            sitl = simulate(flown, seed).summary
            print(line("sim, SITL vehicle", sitl), flush=True)
            safe = row["collisions_uav"] == 0 and row["collisions_obstacle"] == 0
            agree = row["arrived"] == ideal["arrived"] and safe == (
                ideal["collisions_uav"] == 0 and ideal["collisions_obstacle"] == 0
            )
            ok = row["arrived"] and safe and agree
            print(f"  bar {'met' if ok else 'NOT met'} (arrived, no collision, agrees with sim)")


if __name__ == "__main__":
    main()
