"""Bus faults flown live in the network lab (issue 14): the GCS hands cut_bus, impair_bus and
partition_bus to its network hook (`gcs.live.nethook`), and the lab's hook
(`tests.support.labfaults`) strikes the links between vehicles on the lab's bridge. Measured
with plain datagrams between lab hosts, then in one flight of a swarm on its own hosts."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from agent.faults import Fault
from agent.scenario import load_scenario
from gcs.cli import EXIT_OK
from gcs.live.nethook import NetworkHook, fault_json
from tests.support import labfaults
from tests.support.labswarm import CLEAN, LabSwarm
from tests.support.netlab import Host, NetLab, open_lab
from tests.test_lab_flight import short_s1_n3
from tests.test_netlab import binomial_band, count_datagrams, send_datagrams, udp_socket

PORT = 7447


@pytest.fixture
def lab() -> Iterator[NetLab]:
    yield from open_lab()


def peers_said(log: str, agent_id: int, what: str) -> set[int]:
    """The peers an agent's log says fell silent (`what` "silent") or were heard again."""
    said = re.findall(rf"agent {agent_id}: peer\(s\) \[([0-9, ]+)\] {what}", log)
    return {int(i) for ids in said for i in ids.split(",")}


def delivered(sender: Host, receiver: Host, n: int = 200) -> float:
    with udp_socket(sender, sender.ip) as out, udp_socket(receiver, receiver.ip, PORT) as into:
        send_datagrams(out, (receiver.ip, PORT), n)
        return count_datagrams(into) / n


def hook(lab_map: Path, phase: str, index: int, fault: Fault) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "tests.support.labfaults", "--lab", str(lab_map)]
    return subprocess.run(
        [*argv, phase, fault_json(index, fault)], capture_output=True, text=True, timeout=30
    )


def lab_map(tmp_path: Path, lab: NetLab, vehicles: dict[int, Host], **extra: Any) -> Path:
    path = tmp_path / "lab.json"
    ports = {str(k): h.switch_port for k, h in vehicles.items()}
    path.write_text(json.dumps({"switch": lab.switch_netns, "vehicle_ports": ports, **extra}))
    return path


def test_the_hook_strikes_vehicle_paths_only_and_each_fault_ends_alone(
    lab: NetLab, tmp_path: Path
) -> None:
    gcs = lab.add_host("gcs")
    uav = {k: lab.add_host(f"uav{k}") for k in (1, 2, 3)}
    path = lab_map(tmp_path, lab, uav)
    cut = Fault("cut_bus", 0.0, (1,), 10.0)
    partition = Fault("partition_bus", 0.0, duration_s=10.0, groups=((1, 2), (3,)))
    assert hook(path, "begin", 0, cut).returncode == 0
    assert delivered(uav[1], uav[2]) == 0.0 and delivered(uav[3], uav[1]) == 0.0
    # The ground station's link and the paths between the others are left alone.
    assert delivered(uav[1], gcs) == 1.0 and delivered(gcs, uav[1]) == 1.0
    assert delivered(uav[2], uav[3]) == 1.0
    assert hook(path, "begin", 1, partition).returncode == 0
    assert delivered(uav[2], uav[3]) == 0.0
    assert hook(path, "end", 0, cut).returncode == 0  # the partition is still on
    assert delivered(uav[1], uav[2]) == 1.0 and delivered(uav[3], uav[1]) == 0.0
    assert hook(path, "end", 1, partition).returncode == 0
    assert delivered(uav[3], uav[1]) == 1.0 and delivered(uav[2], uav[3]) == 1.0
    # An end whose begin never took leaves nothing behind and is no error.
    assert hook(path, "end", 7, cut).returncode == 0


def test_the_hook_impairs_loss_and_latency_and_refuses_what_it_cannot(
    lab: NetLab, tmp_path: Path
) -> None:
    uav = {k: lab.add_host(f"uav{k}") for k in (1, 2)}
    relay = uav[2].delay_inbound(PORT + 1, 0.0)
    relays = {"2": [{"pid": relay.process.pid, "settings": str(relay.settings_file)}]}
    path = lab_map(tmp_path, lab, uav, relays=relays)
    impair = Fault("impair_bus", 0.0, (2,), 10.0, loss_probability=0.5, latency_s=0.3)
    assert hook(path, "begin", 0, impair).returncode == 0
    n = 2000
    low, high = binomial_band(n, 0.5)  # nft's random numbers cannot be seeded
    assert low <= delivered(uav[1], uav[2], n) <= high
    assert relay._stdout.line(5.0) == "settings delay_ms=300 jitter_ms=0"
    assert hook(path, "end", 0, impair).returncode == 0
    assert delivered(uav[1], uav[2]) == 1.0
    assert relay._stdout.line(5.0) == "settings delay_ms=0 jitter_ms=0"
    # A latency for a vehicle whose links cross no relay, or one not in the lab: said, exit 1.
    for fault in (
        Fault("impair_bus", 0.0, (1,), 10.0, latency_s=0.3),
        Fault("cut_bus", 0.0, (5,), 10.0),
    ):
        done = hook(path, "begin", 3, fault)
        assert done.returncode == 1 and "labfaults: begin failed" in done.stderr


@pytest.mark.slow
def test_every_pair_of_peers_hears_again_after_a_cut_near_the_lease_time(lab: NetLab) -> None:
    """A vehicle's bus cut for 10 s (Zenoh's lease): with gossip's autoconnect racing the
    configured dial, a pair of peers stayed deaf to each other for good (2 of 2 trials)."""
    hosts = {k: lab.add_host(f"uav{k}") for k in range(1, 6)}
    probes = {}
    for k, host in hosts.items():
        dial = [a for j in range(1, k) for a in ("--zenoh-connect", f"tcp/{hosts[j].ip}:{PORT}")]
        probes[k] = host.popen_python(
            "tests.support.bus_probe", "--id", str(k), "--seconds", "52", "--last-seconds",
            "5", "--zenoh-listen", f"tcp/{host.ip}:{PORT}", *dial,
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
    ports = {str(k): h.switch_port for k, h in hosts.items()}
    lab_map = {"switch": lab.switch_netns, "vehicle_ports": ports}
    cut = json.loads(fault_json(0, Fault("cut_bus", 0.0, (4,), 10.0)))
    time.sleep(20.0)  # the bus settled (with a shorter wait the race did not show)
    labfaults.apply(lab_map, "begin", cut)
    time.sleep(10.0)
    labfaults.apply(lab_map, "end", cut)
    for k, probe in probes.items():
        out, _ = probe.communicate(timeout=60)
        heard = json.loads(out.strip().splitlines()[-1])["heard_last"]
        assert heard == [j for j in hosts if j != k], (k, out)


def test_the_gcs_runs_its_hook_without_waiting_and_reports_what_failed(tmp_path: Path) -> None:
    log = tmp_path / "calls.txt"
    script = tmp_path / "hook.py"
    script.write_text(
        "import sys, time\n"
        f"open({str(log)!r}, 'a').write(' '.join(sys.argv[1:]) + '\\n')\n"
        "if 'cut_bus' in sys.argv[2]: sys.exit(0)\n"
        "if 'partition' in sys.argv[2]: time.sleep(30)\n"
        "print('no such link', file=sys.stderr); sys.exit(3)\n"
    )
    network = NetworkHook([sys.executable, str(script)], timeout_s=2.0)
    network.start(0, Fault("cut_bus", 5.0, (2,), 10.0), True)
    network.start(1, Fault("impair_bus", 5.0, (3,), 10.0, loss_probability=0.2), True)
    network.start(2, Fault("partition_bus", 5.0, duration_s=3.0, groups=((1,), (2,))), False)
    failures = network.wait()
    assert len(failures) == 2
    assert any("impair_bus [3]" in f and "exit 3: no such link" in f for f in failures)
    assert any("end partition_bus" in f and "no answer in 2 s" in f for f in failures)
    calls = sorted(log.read_text().splitlines())  # the three ran at once, in any order
    assert [c.split(" ", 1)[0] for c in calls] == ["begin", "begin", "end"]
    told = [json.loads(c.split(" ", 1)[1]) for c in calls]
    assert {(t["index"], t["kind"]) for t in told} == {
        (0, "cut_bus"), (1, "impair_bus"), (2, "partition_bus"),
    }  # fmt: skip
    cut = next(t for t in told if t["kind"] == "cut_bus")
    assert cut["ids"] == [2] and cut["duration_s"] == 10.0


@pytest.mark.slow
def test_bus_faults_live_in_the_lab_leave_the_swarm_whole(lab: NetLab, tmp_path: Path) -> None:
    path = short_s1_n3(tmp_path)
    faults = tmp_path / "faults.toml"
    faults.write_text(
        '[[faults]]\nkind = "partition_bus"\nat_s = 15\nduration_s = 10\ngroups = [[1], [2, 3]]\n'
        '[[faults]]\nkind = "cut_bus"\nat_s = 40\nduration_s = 8\nids = [3]\n'
        '[[faults]]\nkind = "impair_bus"\nat_s = 55\nduration_s = 10\nids = [2]\n'
        "loss_probability = 0.3\nlatency_s = 0.3\n"
    )
    swarm = LabSwarm(
        lab, path, load_scenario(path), seed=1, topology="peer", impairment=CLEAN,
        workdir=tmp_path / "lab", speedup=2.0, faults_path=faults,
    )  # fmt: skip
    swarm.build()
    swarm.start()
    run = swarm.fly()
    assert run.exit_code == EXIT_OK and run.summary is not None, run.logs["gcs"]
    summary = run.summary
    assert summary["outcome"] == "arrived", summary
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    # Every fault was over before the swarm arrived.
    assert summary["time_to_target_s"] > 65.0
    gcs_log = run.logs["gcs"]
    assert "network hook" not in gcs_log and "not injected" not in gcs_log, gcs_log
    assert [f["kind"] for f in summary["faults"]["schedule"]] == [
        "partition_bus", "cut_bus", "impair_bus",
    ]  # fmt: skip
    # Each side of the partition lost the other (and vehicle 3 its peers when cut), and heard
    # them again afterwards.
    # Peers that fall silent on different ticks are said in separate lines.
    agent1, agent3 = run.logs["agent1"], run.logs["agent3"]
    assert peers_said(agent1, 1, "silent") == {2, 3}, agent1
    assert peers_said(agent1, 1, "heard again") == {2, 3}, agent1
    assert {1, 2} <= peers_said(agent3, 3, "silent"), agent3
