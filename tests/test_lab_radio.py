"""The bus over a lossy radio-like link, across the network lab (issue 13): Zenoh over QUIC with
mixed reliability (`quic/HOST:PORT?mixed_rel=1`, mutual TLS) carries the agents' best-effort
states as QUIC datagrams, so a lost one is simply lost and the next one is not held back behind
its retransmission, as it is over TCP (where 30 % loss each way stalled states for 6-9 s)."""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gcs.certs import make_swarm_certificates
from tests.support.netlab import NetLab, open_lab

PORT = 7447
PROBE_S = 30.0
"""The measured window, once the session is up and the loss is on."""
OPEN_S = 2.0
"""The probes open their session over the clean link for this long before the loss goes on."""
SETTLE_S = 5.0
"""The probes count what they take from this long after their start."""
PUBLISH_HZ = 20.0
"""`tests.support.bus_probe` publishes its state every 50 ms."""


@pytest.fixture
def lab() -> Iterator[NetLab]:
    yield from open_lab()


@pytest.mark.slow
def test_states_cross_a_30_percent_lossy_quic_link_lost_not_late(
    lab: NetLab, tmp_path: Path
) -> None:
    one, two = lab.add_host("uav1"), lab.add_host("uav2")
    configs = make_swarm_certificates(
        tmp_path / "pki", ["agent-1", "agent-2"], hosts=[one.ip, two.ip]
    )
    endpoint = f"quic/{one.ip}:{PORT}?mixed_rel=1"
    # The session is opened over the clean link: what is measured is an established link's
    # states. (Opening a QUIC session through this loss took 1-15 s, or more than 30 s in
    # 1 of 4 tries: a separate matter, see the issue notes.)
    window = ("--seconds", str(SETTLE_S + PROBE_S), "--count-after", str(SETTLE_S))
    probes = {
        1: one.popen_python(
            "tests.support.bus_probe", "--id", "1", *window,
            "--zenoh-config", str(configs["agent-1"]), "--zenoh-listen", endpoint,
            stdout=subprocess.PIPE, text=True,
        ),
        2: two.popen_python(
            "tests.support.bus_probe", "--id", "2", *window,
            "--zenoh-config", str(configs["agent-2"]), "--zenoh-connect", endpoint,
            stdout=subprocess.PIPE, text=True,
        ),
    }  # fmt: skip
    time.sleep(OPEN_S)
    for host in (one, two):
        host.set_loss(0.3)
    results = {}
    for k, proc in probes.items():
        out, _ = proc.communicate(timeout=SETTLE_S + PROBE_S + 30)
        results[k] = json.loads(out.strip().splitlines()[-1])
    for k, other in ((1, "2"), (2, "1")):
        result = results[k]
        heard = result["heard"].get(other, 0)
        # A message crosses both hosts' loss rules (0.7 x 0.7 of them pass), so about half of
        # the states sent arrive; retransmitted best effort would be near all of them.
        assert 0.1 * PROBE_S * PUBLISH_HZ < heard < 0.8 * PROBE_S * PUBLISH_HZ, result
        # Never a stall: over TCP the same loss held states back 6-9 s.
        assert result["max_gap_s"][other] < 1.5, result
