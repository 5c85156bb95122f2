"""The swarm's bus through a router (`swarm-gcs router`): real Zenoh sessions on loopback, the
router in router mode, members as its clients (tls endpoints on free ports, multicast scouting
off). Members' states reach each other through it; the router's access control, checking each
client's puts against that client's certificate, stops a captured vehicle's certificate from
speaking for another vehicle; a session with another CA's certificate gets nothing through."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from agent.bus import Bus, BusConfigError, BusSettings
from gcs.certs import CA_CERT, make_swarm_certificates, zenoh_tls_config
from gcs.launch import free_port
from gcs.router import open_router, serve
from tests.support.bus import SWARM, exchange, state
from tests.test_bus_tls import WINDOW_S, heard_during_window, spoof_state_of

ROUTER_UP_S = 10.0


def client(own_id: int, config: Path | None, port: int, *, tls: bool = True) -> Bus:
    scheme = "tls" if tls else "tcp"
    return Bus(
        BusSettings(mode="client", connect=(f"{scheme}/127.0.0.1:{port}",), config_file=config),
        SWARM, own_id, time.monotonic, forget_after_s=5.0,
    )  # fmt: skip


@pytest.fixture
def swarm(tmp_path: Path) -> dict[str, Path]:
    return make_swarm_certificates(
        tmp_path / "swarm", ["gcs", "agent-1", "agent-2", "agent-3", "router"]
    )


@contextlib.contextmanager
def run_router(config: Path | None, port: int, scheme: str = "tls") -> Iterator[None]:
    """A router in a thread of this process until the test is done."""
    stop = threading.Event()
    up = threading.Event()
    settings = BusSettings(
        mode="router", listen=(f"{scheme}/127.0.0.1:{port}",), config_file=config
    )
    thread = threading.Thread(target=serve, args=(settings, stop, lambda _: up.set()))
    thread.start()
    try:
        assert up.wait(ROUTER_UP_S), "the router did not open its session"
        yield
    finally:
        stop.set()
        thread.join(timeout=10)
        assert not thread.is_alive()


@pytest.fixture
def router(swarm: dict[str, Path]) -> Iterator[int]:
    port = free_port()
    with run_router(swarm["router"], port):
        yield port


def test_a_router_session_needs_router_mode_and_an_endpoint() -> None:
    with pytest.raises(BusConfigError, match="router mode"):
        open_router(BusSettings(mode="peer", listen=("tcp/127.0.0.1:1",)))
    with pytest.raises(BusConfigError, match="--zenoh-listen"):
        open_router(BusSettings(mode="router"))


@pytest.mark.slow
def test_clients_exchange_states_through_a_plain_router() -> None:
    port = free_port()
    with (
        run_router(None, port, scheme="tcp"),
        client(1, None, port, tls=False) as a,
        client(2, None, port, tls=False) as b,
    ):
        assert exchange(a, b, state(1, 0))[0].id == 1
        assert exchange(b, a, state(2, 0))[0].id == 2


@pytest.mark.slow
def test_members_exchange_states_through_a_secured_router(
    swarm: dict[str, Path], router: int
) -> None:
    with client(1, swarm["agent-1"], router) as a, client(2, swarm["agent-2"], router) as b:
        assert exchange(a, b, state(1, 0))[0].id == 1
        assert exchange(b, a, state(2, 0))[0].id == 2


@pytest.mark.slow
def test_the_router_stops_a_vehicle_certificate_speaking_for_another(
    swarm: dict[str, Path], router: int
) -> None:
    with (
        client(1, swarm["agent-1"], router) as a,
        client(3, swarm["agent-3"], router) as captured,
    ):
        exchange(captured, a, state(3, 0))  # its link is up, its own states get through
        began = time.monotonic()
        heard = heard_during_window(a, [captured], also=spoof_state_of(captured, 5))
        assert set(heard) == {3}, f"the router forwarded a spoofed state: {heard}"
        assert len(heard[3]) >= 5 and max(heard[3]) > began + WINDOW_S - 0.5


@pytest.mark.slow
def test_without_its_access_control_the_router_forwards_a_spoof(
    tmp_path: Path, swarm: dict[str, Path]
) -> None:
    # The same spoof through a router whose configuration has TLS only: it gets through, so the
    # router's section is what stops it (the clients' own sections take anything the router sends).
    certs = swarm["router"].parent
    tls_only = tmp_path / "router-tls-only.json5"
    tls_only.write_text(json.dumps(zenoh_tls_config(
        certs / CA_CERT, certs / "router.pem", certs / "router-key.pem"
    )))  # fmt: skip
    port = free_port()
    with (
        run_router(tls_only, port), client(1, swarm["agent-1"], port) as a,
        client(3, swarm["agent-3"], port) as captured,
    ):
        exchange(captured, a, state(3, 0))
        heard = heard_during_window(a, [captured], also=spoof_state_of(captured, 5))
        assert set(heard) == {3, 5}


@pytest.mark.slow
def test_another_ca_gets_nothing_through_the_router(
    tmp_path: Path, swarm: dict[str, Path], router: int
) -> None:
    foreign = make_swarm_certificates(tmp_path / "foreign", ["agent-2"])
    with client(1, swarm["agent-1"], router) as a:
        try:
            outsider = client(2, foreign["agent-2"], router)
        except BusConfigError:
            return  # refused at the handshake, so its session never opened: nothing got in
        with outsider:
            heard = heard_during_window(a, [outsider])
        assert heard == {}, f"accepted from another CA's member: {heard}"


@pytest.mark.slow
def test_swarm_gcs_router_runs_and_stops_by_itself(swarm: dict[str, Path]) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "router", "--zenoh-config", str(swarm["router"]),
         "--zenoh-listen", f"tls/127.0.0.1:{port}", "--duration", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.5)
        with client(1, swarm["agent-1"], port) as a, client(2, swarm["agent-2"], port) as b:
            assert exchange(a, b, state(1, 0))[0].id == 1
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 0, out
    assert "routing the swarm's bus" in out and "router stopped" in out
