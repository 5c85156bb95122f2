"""A swarm flown over a real network (issue 13): every vehicle and its agent in a network
namespace of its own, the GCS in another, joined by veth links to a bridge; the GCS joins the
running swarm (`swarm-gcs run --join`). Peer to peer on clean links, and through
`swarm-gcs router` with lossy, delayed vehicle links; and over QUIC (mutual TLS, the states as
datagrams) with 30 % loss each way on every vehicle link, where TCP's retransmissions stalled the
bus for seconds. The full table (s1_n10 at 1x, every
impairment, both topologies) is `benchmarks/bench_lab.py`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from agent.scenario import load_scenario
from gcs.cli import EXIT_OK
from tests.support.labswarm import CLEAN, Impairment, LabSwarm, Topology, Transport
from tests.support.netlab import NetLab, open_lab
from tests.support.scenarios import S1_N3


@pytest.fixture
def lab() -> Iterator[NetLab]:
    yield from open_lab()


def short_s1_n3(tmp_path: Path) -> Path:
    short = tmp_path / "s1_n3_short.toml"
    short.write_text(
        S1_N3.read_text().replace("target = [500.0, 900.0]", "target = [500.0, 430.0]")
    )
    return short


@pytest.mark.slow
@pytest.mark.parametrize(
    ("topology", "impairment", "transport"),
    [
        ("peer", CLEAN, "tcp"),
        ("router", Impairment("loss 10 %, delay 100+-20 ms", loss=0.1, delay_ms=100, jitter_ms=20),
         "tcp"),
        ("peer", Impairment("loss 30 %", loss=0.3), "quic"),
    ],
    ids=["peer-clean", "router-lossy-delayed", "peer-quic-loss-30"],
)  # fmt: skip
def test_a_swarm_on_its_own_hosts_arrives_over_the_network(
    lab: NetLab, tmp_path: Path, topology: Topology, impairment: Impairment, transport: Transport
) -> None:
    path = short_s1_n3(tmp_path)
    swarm = LabSwarm(
        lab, path, load_scenario(path), seed=1, topology=topology, impairment=impairment,
        workdir=tmp_path / "lab", speedup=2.0, transport=transport,
    )  # fmt: skip
    swarm.build()
    swarm.start()
    run = swarm.fly()
    assert run.exit_code == EXIT_OK and run.summary is not None, run.logs
    summary = run.summary
    assert summary["outcome"] == "arrived", summary
    assert summary["collisions_uav"] == 0 and summary["collisions_obstacle"] == 0
    assert summary["min_separation_m"] > 10.0
    # Every vehicle was watched through its agent's state, over the network.
    assert summary["n"] == 3
