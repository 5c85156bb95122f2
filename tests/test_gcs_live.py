"""`swarm-gcs run` end to end on loopback: the ground station starts sitl-fleet and one
swarm-agent per vehicle, flies s1_n3 sped up, records it, and ends every child by its pid."""

from __future__ import annotations

import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import (
    EXIT_ABORTED,
    EXIT_BAD_INPUT,
    EXIT_LOST_VEHICLE,
    EXIT_OK,
    EXIT_TIMEOUT,
    main,
)
from gcs.metrics import obstacle_clearances
from gcs.recorder import load_run
from gcs.scenario import load_scenario

pytestmark = pytest.mark.slow

SCENARIO_PATH = Path(__file__).resolve().parents[1] / "configs" / "scenarios" / "s1_n3.toml"


def child_pids(parent: int | None = None) -> set[int]:
    """Live children of `parent` (default: this process), from Linux /proc."""
    parent = os.getpid() if parent is None else parent
    out: set[int] = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # exited while we looked
        if int(fields[1]) == parent and fields[0] != "Z":
            out.add(int(stat.parent.name))
    return out


def test_live_run_arrives_and_its_recording_agrees_with_its_summary(tmp_path: Path) -> None:
    scenario = load_scenario(SCENARIO_PATH)
    before = child_pids()
    argv = ["run", str(SCENARIO_PATH), "--seed", "1", "--speedup", "3", "--out", str(tmp_path)]
    code = main(argv)
    assert child_pids() <= before, "a child process was left running"
    result = json.loads((tmp_path / "summary.json").read_text())
    summary = result["runs"][0]
    assert code == EXIT_OK, summary
    assert summary["outcome"] == "arrived" and summary["arrived"]
    assert result["aggregate"]["runs"] == 1 and result["aggregate"]["all_arrived"]

    run = load_run(tmp_path / "run.rrd")
    assert list(run.ids) == [1, 2, 3]
    assert run.times.shape[0] > 100
    assert np.isfinite(run.positions).all()  # every vehicle's track, at every tick
    final = run.positions[-1].mean(axis=0)
    assert np.linalg.norm(final - scenario.target_array) <= scenario.arrival_radius_m

    # The summary samples every telemetry update, the recording every tick: the summary's
    # minimum is never above the recording's, and not far below it (one tick of closing).
    radius = scenario.params.aircraft_radius_m
    pairs = list(itertools.combinations(range(run.n), 2))
    recorded = min(
        float(np.linalg.norm(run.positions[:, a] - run.positions[:, b], axis=1).min())
        for a, b in pairs
    )
    dt = scenario.params.sample_period_s
    closing = 2.0 * float(np.nanmax(run.speeds)) * dt
    assert summary["min_separation_m"] <= recorded + 1e-6
    assert recorded - summary["min_separation_m"] <= closing
    recorded_contacts = recorded < 2.0 * radius
    assert recorded_contacts <= (summary["collisions_uav"] > 0)
    assert summary["collisions_uav"] == 0
    clearance = float(obstacle_clearances(run.positions, scenario.obstacle_array, radius).min())
    assert summary["min_obstacle_clearance_m"] <= clearance + 1e-6
    assert (clearance < 0.0) <= (summary["collisions_obstacle"] > 0)
    assert summary["collisions_obstacle"] == 0


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


class LiveGcs:
    """`swarm-gcs run` as a child process, read through its one-line-a-second status."""

    def __init__(self, scenario_path: Path, out: Path) -> None:
        argv = [sys.executable, "-m", "gcs.cli", "run", str(scenario_path), "--seed", "1",
                "--speedup", "5", "--out", str(out)]  # fmt: skip
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        stdout = self.proc.stdout

        def read() -> None:
            for line in stdout:
                self.lines.put(line)

        threading.Thread(target=read, daemon=True).start()

    def wait_flying(self, flight_s: float, timeout_s: float = 60.0) -> set[int]:
        """Until every agent has guided for flight_s of run time; returns the GCS's children."""
        deadline = time.monotonic() + timeout_s
        while True:
            line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.1))
            flying = line.startswith("t=") and line.count(" guiding ") == 3
            if flying and float(line.split("s", 1)[0][2:]) >= flight_s:
                return child_pids(self.proc.pid)

    def end(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def test_ctrl_c_mid_run_holds_every_vehicle_and_leaves_no_child(tmp_path: Path) -> None:
    gcs = LiveGcs(SCENARIO_PATH, tmp_path)
    try:
        children = gcs.wait_flying(10.0)
        assert len(children) == 4  # the fleet and three agents
        gcs.proc.send_signal(signal.SIGINT)
        assert gcs.proc.wait(timeout=40) == EXIT_ABORTED
    finally:
        gcs.end()
    assert not [pid for pid in children if alive(pid)], "a child process was left running"
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "aborted" and not summary["arrived"]
    # Every agent confirmed the abort (hold) before it was ended.
    events = [text for _, _, text in load_run(tmp_path / "run.rrd").events]
    for k in (1, 2, 3):
        assert f"[{k}] agent status aborted" in events, events


def test_an_agent_killed_mid_run_ends_the_run_as_lost_vehicle(tmp_path: Path) -> None:
    gcs = LiveGcs(SCENARIO_PATH, tmp_path)
    try:
        children = gcs.wait_flying(10.0)
        agents = sorted(pid for pid in children if "agent.cli" in cmdline(pid))
        assert len(agents) == 3
        os.kill(agents[0], signal.SIGKILL)
        assert gcs.proc.wait(timeout=40) == EXIT_LOST_VEHICLE
    finally:
        gcs.end()
    assert not [pid for pid in children if alive(pid)], "a child process was left running"
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "lost_vehicle" and "exited" in summary["reason"]


def test_duration_reached_ends_the_run_as_timeout(tmp_path: Path) -> None:
    short = tmp_path / "short.toml"
    short.write_text(
        SCENARIO_PATH.read_text().replace("duration_s = 300.0", "duration_s = 10.0", 1)
    )
    assert main(["run", str(short), "--speedup", "5", "--out", str(tmp_path)]) == EXIT_TIMEOUT
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "timeout" and summary["sim_time_s"] >= 10.0


def test_bad_input_exits_2(tmp_path: Path) -> None:
    missing = tmp_path / "missing.toml"
    assert main(["run", str(missing), "--out", str(tmp_path)]) == EXIT_BAD_INPUT
    assert main(["run", str(SCENARIO_PATH), "--speedup", "0", "--out", str(tmp_path)]) == 2
