"""Faults injected into a live run (`swarm-gcs run --faults`) on loopback: real processes killed,
restarted, frozen and resumed by their pids, a real MAVLink link cut by the GCS's relay, the
GCS silent on the bus, the built-in SITL's GPS glitch and reboot over MAVLink; each fault's
defined behaviour read back from the agents' logs, the recording and the summary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.cli import EXIT_OK, main
from gcs.record import load_run
from tests.support.scenarios import S1_N3

SCHEDULE = """
[[faults]]
kind = "kill_agent"
at_s = 12
ids = [1]
duration_s = 12

[[faults]]
kind = "gps_glitch"
at_s = 30
ids = [2]
duration_s = 6
offset_m = 50
bearing_deg = 90

[[faults]]
kind = "freeze_agent"
at_s = 45
ids = [3]
duration_s = 5

[[faults]]
kind = "cut_mavlink"
at_s = 60
ids = [2]
duration_s = 5

[[faults]]
kind = "lose_gcs"
at_s = 75
duration_s = 15

[[faults]]
kind = "reboot_vehicle"
at_s = 100
ids = [3]
"""


@pytest.mark.slow
def test_a_live_run_survives_every_process_and_vehicle_fault_with_the_defined_behaviour(
    tmp_path: Path,
) -> None:
    schedule = tmp_path / "faults.toml"
    schedule.write_text(SCHEDULE)
    out = tmp_path / "run"
    # Every setpoint safe to fly for the autopilot's guided timeout (3 s): a cut link leaves
    # the vehicle flying its last one that long (README, "Faults").
    code = main(["run", str(S1_N3), "--seed", "1", "--speedup", "3", "--out", str(out),
                 "--faults", str(schedule), "--set", "setpoint_hold_s=3"])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert code == EXIT_OK, summary["reason"]
    assert summary["outcome"] == "arrived"
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    block = summary["faults"]
    assert [row["kind"] for row in block["schedule"]] == [
        "kill_agent", "gps_glitch", "freeze_agent", "cut_mavlink", "lose_gcs", "reboot_vehicle",
    ]  # fmt: skip
    assert block["failed_vehicles"] == [1, 2, 3]  # every vehicle failed once, none for good
    reboot = block["schedule"][-1]["vehicles"]["3"]
    assert reboot["at_the_end"].startswith("overridden")  # its agent commands it no more

    # Each fault's behaviour, as the agents said it.
    log1 = (out / "agent1.log").read_text()
    assert log1.count("waiting for go") >= 2  # killed, restarted, took the mission and the go
    log2 = (out / "agent2.log").read_text()
    assert "own position jumped beyond what the speed allows" in log2  # the glitch gated
    assert "telemetry back, still in guided mode; resuming" in log2  # the cut link healed
    log3 = (out / "agent3.log").read_text()
    assert "vehicle left guided mode" in log3  # rebooted: its autopilot is not in guided

    # Every fault is an event of the recording, begun and (but the reboot) over.
    texts = [text for _, _, text in load_run(out / "run.rrd").events]
    for kind in ("kill_agent", "gps_glitch", "freeze_agent", "cut_mavlink", "lose_gcs"):
        assert any(t.startswith(f"fault injected: {kind}") for t in texts), kind
        assert any(t.startswith(f"fault over: {kind}") for t in texts), kind
    assert any(t.startswith("fault injected: reboot_vehicle") for t in texts)
    assert not [t for t in texts if " not injected" in t or " not over" in t]
