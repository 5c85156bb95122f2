"""`swarm-gcs run --join`: the GCS flies a swarm it did not start. The vehicles (one sitl-fleet)
and one `swarm-agent` per vehicle are started here by hand, as a service manager would on each
companion computer, each waiting for a mission on the bus; the GCS joins their bus with its own
endpoint, publishes the mission, gives the go, watches every vehicle through its agent's state,
and ends, records and summarises as in any run. It starts no process, and when it has gone the
agents are still running, holding their vehicles."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agent import frames
from agent.scenario import initial_states, load_scenario
from gcs.cli import EXIT_BAD_INPUT, EXIT_OK, EXIT_TIMEOUT, main
from gcs.launch import free_port
from gcs.record import load_run
from sitl.process import FleetProcess
from tests.support.fleet import placed_fleet_args
from tests.support.scenarios import S1_N3
from tests.test_gcs_live import alive, child_pids

SWARM = "joined-test"


def short_s1_n3(tmp_path: Path) -> Path:
    """s1_n3 with the target short of the second obstacle: one avoidance, half the flight."""
    short = tmp_path / "s1_n3_short.toml"
    short.write_text(
        S1_N3.read_text().replace("target = [500.0, 900.0]", "target = [500.0, 430.0]")
    )
    return short


def agent_command(k: int, vehicle: tuple[str, int], ports: dict[int, int]) -> list[str]:
    """What an operator writes on vehicle k's companion computer: its autopilot link, the swarm's
    name, its own bus endpoint and its neighbours' (the GCS's among them); no mission."""
    host, port = vehicle
    args = [
        sys.executable, "-m", "agent.cli", "--id", str(k), "--mavlink", f"udpout:{host}:{port}",
        "--swarm", SWARM, "--zenoh-listen", f"tcp/127.0.0.1:{ports[k]}", "--abort-action", "hold",
    ]  # fmt: skip
    for j, other in ports.items():
        if j != k:
            args += ["--zenoh-connect", f"tcp/127.0.0.1:{other}"]
    return args


@contextlib.contextmanager
def agents_by_hand(
    tmp_path: Path, addresses: dict[int, tuple[str, int]], ports: dict[int, int]
) -> Iterator[dict[int, subprocess.Popen[bytes]]]:
    procs: dict[int, subprocess.Popen[bytes]] = {}
    try:
        for k, address in addresses.items():
            log = (tmp_path / f"agent{k}.log").open("wb")
            procs[k] = subprocess.Popen(
                agent_command(k, address, ports), stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,
            )  # fmt: skip
            log.close()
        yield procs
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc in procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def test_join_needs_a_way_onto_the_bus_and_starts_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def refused(*args: str) -> str:
        assert main(["run", str(S1_N3), "--out", str(tmp_path), *args]) == EXIT_BAD_INPUT
        return capsys.readouterr().err

    assert "a way onto the swarm's bus" in refused("--join", SWARM)
    assert "only with --join" in refused("--zenoh-connect", "tcp/127.0.0.1:7447")
    assert "starts no process" in refused(
        "--join", SWARM, "--zenoh-connect", "tcp/127.0.0.1:7447", "--agent-arg=--abort-action"
    )
    assert "swarm name" in refused("--join", "a/b", "--zenoh-connect", "tcp/127.0.0.1:7447")
    assert "no such file" in refused("--join", SWARM, "--zenoh-config", str(tmp_path / "x"))
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow
def test_a_joined_gcs_without_agents_ends_its_preflight_as_timeout(tmp_path: Path) -> None:
    before = child_pids()
    code = main([
        "run", str(S1_N3), "--join", SWARM, "--out", str(tmp_path),
        "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--preflight-timeout", "3",
    ])  # fmt: skip
    assert code == EXIT_TIMEOUT
    summary = json.loads((tmp_path / "summary.json").read_text())["runs"][0]
    assert summary["outcome"] == "timeout" and "1 not heard" in summary["reason"]
    assert child_pids() == before


@pytest.mark.slow
def test_a_joined_gcs_flies_agents_started_by_hand_and_leaves_them_holding(
    tmp_path: Path,
) -> None:
    short = short_s1_n3(tmp_path)
    scenario = load_scenario(short)
    starts = initial_states(scenario, 1)[:, :2]
    origin = frames.GeoPoint(*scenario.geo.origin)
    ports = {k: free_port() for k in range(4)}  # 0: the GCS's own endpoint
    out = tmp_path / "run"
    fleet_args = placed_fleet_args(tmp_path, origin, starts, 3, "--ready-after", "2")
    with (
        FleetProcess([*fleet_args, "--speedup", "3"]) as fleet,
        agents_by_hand(tmp_path, {k: fleet.addresses[k] for k in (1, 2, 3)}, ports) as agents,
    ):
        before = child_pids()
        code = main(["run", str(short), "--join", SWARM, "--out", str(out),
                     "--zenoh-listen", f"tcp/127.0.0.1:{ports[0]}"])  # fmt: skip
        assert child_pids() == before, "a joined GCS started or ended a process"
        time.sleep(1.0)
        assert all(alive(p.pid) for p in agents.values()), "the GCS's end stopped an agent"
        logs = {k: (tmp_path / f"agent{k}.log").read_text(errors="replace") for k in agents}
    summary = json.loads((out / "summary.json").read_text())["runs"][0]
    assert code == EXIT_OK and summary["outcome"] == "arrived", (summary, logs)
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    run = load_run(out / "run.rrd")
    assert list(run.ids) == [1, 2, 3] and np.isfinite(run.positions).all()
    assert np.linalg.norm(run.positions[-1].mean(axis=0) - scenario.target_array) <= 30.0
    assert any(f"joined swarm {SWARM}" in text for _, _, text in run.events)
    # Every agent heard the GCS's hold at the end and holds its vehicle, still running.
    assert all("hold" in log for log in logs.values()), logs
