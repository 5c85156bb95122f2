"""Who gets onto the bus, across the network lab (issue 13): each member a process in a host of
its own, mutual TLS with the certificates of `swarm-gcs certs` (over TLS and over QUIC), peer to
peer and through `swarm-gcs router`. A member of another CA gets nothing through; a captured
vehicle's certificate (agent-3) publishing agent 5's state gets its own states through, never
agent 5's."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.certs import make_swarm_certificates
from tests.support.labswarm import ROUTER_PORT
from tests.support.netlab import Host, NetLab, open_lab

PORT = 7447
PROBE_S = 8.0


@pytest.fixture
def lab() -> Iterator[NetLab]:
    yield from open_lab()


def probe(host: Host, agent_id: int, config: Path, *bus: str, spoof: int | None = None) -> Any:
    args = ["--id", str(agent_id), "--seconds", str(PROBE_S), "--zenoh-config", str(config), *bus]
    if spoof is not None:
        args += ["--spoof", str(spoof)]
    return host.popen_python("tests.support.bus_probe", *args, stdout=subprocess.PIPE, text=True)


def result(proc: Any) -> dict[str, Any]:
    out, _ = proc.communicate(timeout=PROBE_S + 30)
    return dict(json.loads(out.strip().splitlines()[-1]))


@pytest.mark.slow
@pytest.mark.parametrize("topology", ["peer", "router"])
@pytest.mark.parametrize("transport", ["tls", "quic"])
def test_only_members_get_through_and_only_as_themselves(
    lab: NetLab, tmp_path: Path, topology: str, transport: str
) -> None:
    # quic: the radio's transport (`tests.support.labswarm`), its states as datagrams.
    def endpoint(ip: str, port: int) -> str:
        return f"tls/{ip}:{port}" if transport == "tls" else f"quic/{ip}:{port}?mixed_rel=1"

    gcs, uav1, uav3, outsider = (lab.add_host(n) for n in ("gcs", "uav1", "uav3", "outsider"))
    hosts = [h.ip for h in (gcs, uav1, uav3, outsider)]
    ours = make_swarm_certificates(
        tmp_path / "pki", ["gcs", "agent-1", "agent-3", "router"], hosts=hosts
    )
    theirs = make_swarm_certificates(tmp_path / "other", ["agent-2"], hosts=hosts)
    if topology == "router":
        router = gcs.popen_python(
            "gcs.cli", "router", "--zenoh-config", str(ours["router"]),
            "--zenoh-listen", endpoint(gcs.ip, ROUTER_PORT), "--duration", str(PROBE_S + 20),
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        assert router.stdout is not None and "routing" in router.stdout.readline()
        via = ["--zenoh-mode", "client", "--zenoh-connect", endpoint(gcs.ip, ROUTER_PORT)]
        receiver = probe(uav1, 1, ours["agent-1"], *via)
        dial = via
    else:
        receiver = probe(uav1, 1, ours["agent-1"], "--zenoh-listen", endpoint(uav1.ip, PORT))
        dial = ["--zenoh-connect", endpoint(uav1.ip, PORT)]
    captured = probe(uav3, 3, ours["agent-3"], *dial, spoof=5)
    # A client refused by the router dials again until its connect timeout.
    foreign = probe(outsider, 2, theirs["agent-2"], *dial, "--zenoh-connect-timeout", "5")
    heard = result(receiver)
    captured_result, foreign_result = result(captured), result(foreign)
    assert set(heard["heard"]) == {"3"}, heard
    assert heard["heard"]["3"] >= 20, heard  # the captured vehicle's own states did get through
    # The member of another CA heard nothing either (or could not even open its session).
    assert foreign_result.get("heard", {}) == {}, foreign_result
    assert "1" in captured_result["heard"], captured_result
