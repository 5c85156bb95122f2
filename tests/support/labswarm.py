"""A swarm flown in the network lab (`tests.support.netlab`), as it is fielded: one host per
vehicle running its own `sitl-fleet --n 1 --first-id K` and its `swarm-agent` (the companion
computer), one ground-station host running `swarm-gcs run --join` (and, for the router topology,
`swarm-gcs router`), every vehicle's link impaired as asked. The test or benchmark then reads the
GCS's exit code and summary.

Impairments are per vehicle link (the GCS's link stays clean): loss each way (nftables), a
bandwidth cap each way (tbf) and an added delay with jitter (the lab's delay relay in front of
every bus listener on the link). Peer to peer, every bus connection between two members crosses
one relay: +D one way between any two of them. Through the router, the relay sits in front of
the router's listener, so each client's link gains D and vehicle to vehicle, through the router,
gains 2 D (the in-process twin is given the same: `bus_delay_s`).

Transports (`Transport`): "tcp", Zenoh over plain TCP; "quic", what a radio link wants: Zenoh
over QUIC with mutual TLS and the access control of `swarm-gcs certs` (every member, the router
too, holds its own certificate), mixed reliability (`?mixed_rel=1`: the agents' best-effort
states go as QUIC datagrams, missions and commands on a reliable stream), relays in UDP mode.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from agent.bus.access import GCS_MEMBER, ROUTER_MEMBER, agent_member
from agent.faults import Fault, load_faults
from agent.scenario import Scenario, initial_states
from gcs.certs import make_swarm_certificates
from tests.support.netlab import DelayRelay, Host, NetLab

Topology = Literal["peer", "router"]
Transport = Literal["tcp", "quic"]

BUS_PORT = 7447
"""Every member's bus listener (each host has its own port space)."""
ROUTER_PORT = 7448
"""The router's listener on the ground-station host."""
VEHICLE_PORT = 5760
"""The vehicle's MAVLink UDP port inside its host."""
SWARM = "lab"
DIAL_RELAY_PORT = 9000
"""Agent k dials peer j through a relay of its own on 127.0.0.1:(DIAL_RELAY_PORT + j) when an
impair_bus with latency names k (so every bus connection of k crosses one of k's relays)."""
DIALER_PORT_BASE = 7500
"""On lossy QUIC links every listener takes one dialer only, on (DIALER_PORT_BASE + its id):
a Zenoh QUIC listener finishes one handshake before the next, so a handshake dragging across
the loss held back every other (ten hosts in a full mesh, 30 % loss, 60 s: 48 of 90 pairs heard
each other through one shared listener each, 80 with one listener per dialer; through the
router, the GCS on a clean link could not open its session in 60 s)."""
BUS_FAULT_KINDS = frozenset({"cut_bus", "impair_bus", "partition_bus"})
ROUTER_UP_S = 30.0
LOSSY_LINK_SESSION: dict[str, Any] = {
    "transport": {
        "unicast": {"open_timeout": 30_000, "accept_timeout": 30_000},
        "link": {"tx": {"lease": 60_000}},
    }
}
"""Zenoh session settings for a lossy radio link, in every "quic" member's configuration: a
handshake across 30 % loss each way takes longer than Zenoh's 10 s open timeout (ten lab hosts
in a full mesh for 60 s: 20 of 90 pairs heard each other with the defaults, 48 with these), and
a reliable stream stalled by retransmissions must not outlive the lease (s1_n10 peer to peer,
30 % loss: with a 30 s lease the GCS's link to one vehicle died in flight and stayed down 15 s,
the run ended lost_vehicle; with 60 s it arrived)."""
GCS_MARGIN_S = 240.0
"""Wall seconds the GCS gets beyond the scenario's duration (preflight, ending)."""


@dataclass(frozen=True)
class Impairment:
    """What every vehicle link suffers."""

    name: str = "clean"
    loss: float = 0.0
    """Share of packets lost each way."""
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    rate_kbit: float | None = None

    @property
    def delayed(self) -> bool:
        return self.delay_ms > 0.0 or self.jitter_ms > 0.0


CLEAN = Impairment()
LAB_CASES = (
    CLEAN,
    Impairment("loss 10 %", loss=0.10),
    Impairment("loss 30 %", loss=0.30),
    Impairment("delay 200+-50 ms", delay_ms=200.0, jitter_ms=50.0),
    Impairment("cap 250 kbit/s", rate_kbit=250.0),
)
"""The cases of issue 13's table."""


def bus_delay_s(impairment: Impairment, topology: Topology) -> float:
    """Added one-way delay between two vehicles' agents (see the module's docstring)."""
    hops = 2 if topology == "router" else 1
    return hops * impairment.delay_ms / 1000.0


@dataclass
class LabRun:
    """What one lab flight gave."""

    exit_code: int | None
    summary: dict[str, Any] | None
    out_dir: Path
    logs: dict[str, str] = field(default_factory=dict)
    link_bytes_per_s: dict[int, tuple[float, float]] = field(default_factory=dict)
    """Bytes each vehicle's link carried out and in per wall second over the GCS's run: its
    bus traffic on the wire (Zenoh, TCP and IP headers included; MAVLink stays inside the host)."""


def _merged(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """`base` with `extra`'s leaves written over it, nested sections merged."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out


def link_bytes(host: Host) -> tuple[int, int]:
    """(sent, received) bytes of a host's lab interface so far."""
    ip = shutil.which("ip") or "/usr/sbin/ip"
    out = host.run([ip, "-j", "-s", "link", "show", host.iface]).stdout
    stats = json.loads(out)[0]["stats64"]
    return int(stats["tx"]["bytes"]), int(stats["rx"]["bytes"])


@dataclass
class LabSwarm:
    """Builds the hosts, starts vehicles, agents (and router), then flies the GCS."""

    lab: NetLab
    scenario_path: Path
    scenario: Scenario
    seed: int
    topology: Topology
    impairment: Impairment
    workdir: Path
    speedup: float = 1.0
    agent_args: tuple[str, ...] = ()
    faults_path: Path | None = None
    """A fault schedule for the GCS (`--faults`); its bus faults are injected on the lab's links
    by `tests.support.labfaults`, the GCS's network hook (peer topology only)."""
    gcs: Host | None = None
    vehicles: dict[int, Host] = field(default_factory=dict)
    bus: dict[int, list[str]] = field(default_factory=dict)
    """Each member's --zenoh-* flags, by agent id (0: the GCS)."""
    _logs: dict[str, Path] = field(default_factory=dict)
    _bus_faults: list[Fault] | None = None
    relays: dict[int, list[DelayRelay]] = field(default_factory=dict)
    """The 0 ms relays on the bus connections of vehicles whose latency a fault changes."""
    transport: Transport = "tcp"
    _configs: dict[str, Path] = field(default_factory=dict)
    """Each member's Zenoh configuration file (certificates, access control) for "quic"."""

    def _endpoint(self, address: str) -> str:
        """A bus endpoint at HOST:PORT in this lab's transport."""
        return f"tcp/{address}" if self.transport == "tcp" else f"quic/{address}?mixed_rel=1"

    def _config_args(self, member: str) -> list[str]:
        if self.transport == "tcp":
            return []
        return ["--zenoh-config", str(self._configs[member])]

    def _relay(self, host: Host, listen: str, forward: str, delay_ms: float,
               jitter_ms: float = 0.0, seed: int = 0) -> DelayRelay:  # fmt: skip
        # QUIC is UDP: its relay carries datagrams (each delayed on its own, maybe reordered).
        return host.start_relay(
            listen, forward, delay_ms, jitter_ms, seed=seed, udp=self.transport == "quic"
        )

    def bus_faults(self) -> list[Fault]:
        """The schedule's bus faults (the file read once)."""
        if self._bus_faults is None:
            faults = (
                ()
                if self.faults_path is None
                else load_faults(self.faults_path, self.scenario.swarm.n)
            )
            self._bus_faults = [f for f in faults if f.kind in BUS_FAULT_KINDS]
        return self._bus_faults

    def _delayed_by_faults(self) -> set[int]:
        return {k for f in self.bus_faults() if f.kind == "impair_bus" and f.latency_s
                for k in f.ids}  # fmt: skip

    def build(self) -> None:
        self.gcs = self.lab.add_host("gcs")
        for k in range(1, self.scenario.swarm.n + 1):
            self.vehicles[k] = self.lab.add_host(f"uav{k}")
        for host in self.vehicles.values():
            if self.impairment.loss > 0.0:
                host.set_loss(self.impairment.loss)
            if self.impairment.rate_kbit is not None:
                host.set_rate(self.impairment.rate_kbit)

    def _listen(self, host: Host, port: int, seed: int) -> str:
        """The endpoint a bus listener on `host` binds: behind a delay relay when delayed."""
        if not self.impairment.delayed:
            return self._endpoint(f"{host.ip}:{port}")
        delay, jitter = self.impairment.delay_ms, self.impairment.jitter_ms
        self._relay(host, f"{host.ip}:{port}", f"127.0.0.1:{port}", delay, jitter, seed=seed)
        return self._endpoint(f"127.0.0.1:{port}")

    def _make_certificates(self) -> None:
        """One certificate per member, naming every lab address (each member is dialled at its
        host's address, or at 127.0.0.1 through a relay)."""
        hosts = [h.ip for h in (self.gcs, *self.vehicles.values()) if h is not None]
        members = [GCS_MEMBER, ROUTER_MEMBER, *(agent_member(k) for k in self.vehicles)]
        self._configs = make_swarm_certificates(
            self.workdir / "pki", members, hosts=[*hosts, "127.0.0.1"], overwrite=True
        )
        for path in self._configs.values():
            if path.suffix == ".json5":  # written as plain JSON
                config = json.loads(path.read_text())
                path.write_text(json.dumps(_merged(config, LOSSY_LINK_SESSION), indent=2) + "\n")

    @property
    def _listener_per_dialer(self) -> bool:
        """Whether every listener takes one dialer only (`DIALER_PORT_BASE`): lossy QUIC links
        without delay relays (a relay per listener would be one process per pair)."""
        return (
            self.transport == "quic" and self.impairment.loss > 0.0
            and not self.impairment.delayed and not self._delayed_by_faults()
        )  # fmt: skip

    def _log(self, name: str) -> Any:
        path = self.workdir / f"{name}.log"
        self._logs[name] = path
        return path.open("wb")

    def start(self) -> None:
        """Vehicles, router (if any) and agents; the agents then wait for the mission."""
        assert self.gcs is not None
        self.workdir.mkdir(parents=True, exist_ok=True)
        if self.transport == "quic":
            self._make_certificates()
        lat, lon, alt = self.scenario.geo.origin
        starts = initial_states(self.scenario, self.seed)[:, :2]
        for k, host in self.vehicles.items():
            east, north = starts[k - 1]
            positions = self.workdir / f"start{k}.txt"
            positions.write_text(f"{east},{north}\n")
            with self._log(f"fleet{k}") as log:
                host.popen_python(
                    "sitl.cli", "--n", "1", "--first-id", str(k), "--base-port", str(VEHICLE_PORT),
                    "--speedup", str(self.speedup), "--ready-after", "2",
                    "--home", f"{lat},{lon},{alt}", "--positions", str(positions),
                    stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
        self.bus = self._bus_args()
        for k, host in self.vehicles.items():
            with self._log(f"agent{k}") as log:
                host.popen_python(
                    "agent.cli", "--id", str(k), "--mavlink", f"udpout:127.0.0.1:{VEHICLE_PORT}",
                    "--swarm", SWARM, "--abort-action", "hold", "--log-level", "INFO",
                    *self.bus[k], *self.agent_args, stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip

    def _bus_args(self) -> dict[int, list[str]]:
        """Each agent's --zenoh-* flags, by id (0: the GCS); starts the router if there is one."""
        assert self.gcs is not None
        if self.topology == "router":
            if self.bus_faults():
                raise ValueError(
                    "bus faults in the lab need the peer topology: through the router every "
                    "vehicle's path crosses the ground station's link"
                )
            router_listen = self._listen(self.gcs, ROUTER_PORT, seed=self.seed)
            # Vehicles dial the router's relay (when delayed) or, on lossy QUIC, a port each.
            dials = {k: f"{self.gcs.ip}:{ROUTER_PORT}" for k in self.vehicles}
            listens = [router_listen]
            if self._listener_per_dialer:
                dials = {k: f"{self.gcs.ip}:{DIALER_PORT_BASE + k}" for k in self.vehicles}
                listens += [self._endpoint(dial) for dial in dials.values()]
            with self._log("router") as log:
                self.gcs.popen_python(
                    "gcs.cli", "router", *(w for ep in listens for w in ("--zenoh-listen", ep)),
                    *self._config_args(ROUTER_MEMBER), stdout=log, stderr=subprocess.STDOUT,
                )  # fmt: skip
            # A Zenoh client's session opens only once its router listens.
            self._wait_for("router", "routing the swarm's bus", ROUTER_UP_S)
            args = {
                k: ["--zenoh-mode", "client",
                    "--zenoh-connect", self._endpoint(dials[k]),
                    *self._config_args(agent_member(k))]
                for k in self.vehicles
            }  # fmt: skip
            # The GCS is on the router's host: it dials the router itself, not its relay.
            args[0] = ["--zenoh-mode", "client", "--zenoh-connect", router_listen,
                       *self._config_args(GCS_MEMBER)]  # fmt: skip
            return args
        members = {0: self.gcs, **self.vehicles}
        listens = {
            k: self._listen(host, BUS_PORT, seed=self.seed * 100 + k) for k, host in members.items()
        }
        relayed = self._delayed_by_faults()
        if relayed and self.impairment.delayed:
            raise ValueError("a latency fault in a delayed lab case would cross two relays")
        for k in sorted(relayed):
            host = self.vehicles[k]
            self.relays[k] = [
                self._relay(host, f"{host.ip}:{BUS_PORT}", f"127.0.0.1:{BUS_PORT}", 0.0)
            ]
            listens[k] = self._endpoint(f"127.0.0.1:{BUS_PORT}")
        args = {}
        per_dialer = self._listener_per_dialer
        for k, own in members.items():
            member = GCS_MEMBER if k == 0 else agent_member(k)
            args[k] = [*self._config_args(member)]
            if per_dialer:
                for j in (j for j in members if j > k):
                    args[k] += [
                        "--zenoh-listen",
                        self._endpoint(f"{own.ip}:{DIALER_PORT_BASE + j}"),
                    ]
            else:
                args[k] += ["--zenoh-listen", listens[k]]
            # Dial only the lower ids (the GCS, 0, is dialled by all): one link per pair.
            for j, host in members.items():
                if j >= k:
                    continue
                dial = f"{host.ip}:{DIALER_PORT_BASE + k if per_dialer else BUS_PORT}"
                if k in relayed and j > 0:  # its own relay on the way to another vehicle
                    local = f"127.0.0.1:{DIAL_RELAY_PORT + j}"
                    self.relays[k].append(self._relay(self.vehicles[k], local, dial, 0.0))
                    dial = local
                args[k] += ["--zenoh-connect", self._endpoint(dial)]
        return args

    def write_lab_map(self) -> Path:
        """What the network hook needs to strike the links (`tests.support.labfaults`)."""
        path = self.workdir / "lab.json"
        lab = {
            "switch": self.lab.switch_netns,
            "vehicle_ports": {str(k): h.switch_port for k, h in self.vehicles.items()},
            "relays": {
                str(k): [{"pid": r.process.pid, "settings": str(r.settings_file)} for r in rs]
                for k, rs in self.relays.items()
            },
        }
        path.write_text(json.dumps(lab, indent=2) + "\n")
        return path

    def fly(self, timeout_s: float | None = None) -> LabRun:
        """The GCS joins, flies and ends the run; its exit code and summary."""
        assert self.gcs is not None
        out = self.workdir / "gcs"
        before = {k: link_bytes(h) for k, h in self.vehicles.items()}
        faults: list[str] = []
        if self.faults_path is not None:
            faults = ["--faults", str(self.faults_path)]
            if self.bus_faults():
                hook = f"{sys.executable} -m tests.support.labfaults --lab {self.write_lab_map()}"
                faults += ["--network-hook", hook]
        started = time.monotonic()
        with self._log("gcs") as log:
            proc = self.gcs.popen_python(
                "gcs.cli", "run", str(self.scenario_path), "--seed", str(self.seed),
                "--join", SWARM, "--out", str(out), "--speedup", str(self.speedup), *self.bus[0],
                *faults, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        limit = timeout_s or self.scenario.duration_s / self.speedup + GCS_MARGIN_S
        code: int | None
        try:
            code = proc.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=30)
            code = None
        wall = max(time.monotonic() - started, 1e-9)
        rates = {}
        for k, host in self.vehicles.items():
            (tx0, rx0), (tx1, rx1) = before[k], link_bytes(host)
            rates[k] = ((tx1 - tx0) / wall, (rx1 - rx0) / wall)
        path = out / "summary.json"
        summary = json.loads(path.read_text())["runs"][0] if path.exists() else None
        return LabRun(code, summary, out, self.logs(), rates)

    def _wait_for(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self._logs[name].read_text(errors="replace"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"{name} did not say {text!r} in {timeout_s:.0f} s")
            time.sleep(0.1)

    def logs(self) -> dict[str, str]:
        return {name: p.read_text(errors="replace") for name, p in self._logs.items()}
