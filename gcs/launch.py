"""Starting a swarm on loopback: one `sitl-fleet` process (homes at the scenario's start positions
about its geodetic origin) and one `swarm-agent` process per vehicle, each on explicit Zenoh
endpoints (free loopback ports, no multicast scouting). Every child is ended by its own pid, and
runs in its own session: a Ctrl-C at the terminal reaches only the parent, which then commands
the swarm and ends the children itself.

The fleet and the agents start in two steps so the caller can open its own bus session (on
`endpoint(0)`, which every agent connects to) before the agents come up. Attached (`attach`,
one MAVLink connection per vehicle), no fleet is started: agent k flies the k-th connection.

MAVLink signing: the fleet it starts is signed by default, with a fresh random key per vehicle
for this run only (`workdir/mavlink-keys/vehicle-<k>.key`, mode 0o600, deleted at the end);
the fleet and agent k get vehicle k's key, and `signing` holds them for the ground station's
own links. Attached vehicles are signed only with the keys given (`key_dir`, the same file
names, vehicle k = agent k's vehicle): their autopilots must already hold them.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from agent import frames
from agent.bus import wire
from agent.mavlink.codec import VEHICLE_KEY_FILE, SigningConfig, read_key_file
from agent.scenario import Scenario, initial_states
from gcs.certs import make_vehicle_keys
from gcs.linkcut import LinkCutter
from sitl.process import FleetProcess

GCS_SLOT = 0
"""Endpoint slot of the ground station's (or observer's) own bus session."""


def udp_client_address(connection: str) -> tuple[str, int] | None:
    """(host, port) of a `udpout:HOST:PORT` connection, the one kind of link a second client (the
    ground station) can open to the same vehicle port; None for any other connection."""
    kind, sep, rest = connection.partition(":")
    host, sep2, port = rest.rpartition(":")
    if kind != "udpout" or not sep or not sep2 or not host or not port.isdigit():
        return None
    if not 0 < int(port) < 65536:
        return None
    return host, int(port)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class SwarmLauncher:
    """sitl-fleet + one agent per vehicle; a context manager whose exit ends every child."""

    def __init__(
        self,
        workdir: Path,
        swarm: str,
        scenario: Scenario,
        speedup: float,
        seed: int,
        mission_path: Path | None = None,
        agent_args: Sequence[str] = (),
        ready_after_s: float = 2.0,
        attach: Sequence[str] = (),
        fleet_args: Sequence[str] = (),
        sign: bool = True,
        key_dir: Path | None = None,
    ) -> None:
        """mission_path: passed to the agents as --mission; None: they wait for it on the bus.
        attach: one MAVLink connection per vehicle (vehicle k = the k-th); no fleet is started.
        agent_args: extra swarm-agent arguments for every agent, before the scenario's
        `[agent] args`; fleet_args: extra sitl-fleet arguments, e.g. ("--autopilot", "px4").
        sign: sign the fleet it starts, a fresh key per vehicle (False: unsigned links).
        key_dir: attached, the vehicles' keys (vehicle-<k>.key); None: unsigned links."""
        self.workdir, self.swarm, self.scenario = workdir, swarm, scenario
        self.speedup, self.seed, self.mission_path = speedup, seed, mission_path
        self.agent_args = tuple(agent_args)
        self.ready_after_s = ready_after_s
        self.attach = tuple(attach)
        self.fleet_args = tuple(fleet_args)
        self.n = len(self.attach) if self.attach else scenario.swarm.n
        lat, lon, alt = scenario.geo.origin
        self.origin = frames.GeoPoint(lat, lon, alt)
        self.agents: dict[int, subprocess.Popen[bytes]] = {}
        self._target_systems: dict[int, int | None] = {}
        self.ended: set[int] = set()
        """Agents ended on purpose (killed or stopped)."""
        self.ports = {k: free_port() for k in range(self.n + 1)}
        self.sign = sign and not self.attach
        self.key_files: dict[int, Path] = {}
        """Each agent's signing key file, by agent id (none: an unsigned link)."""
        self.signing: dict[int, SigningConfig] = {}
        """Each vehicle's signing, by agent id, for the ground station's own links to it."""
        if self.attach and key_dir is not None:
            self._use_keys({k: key_dir / VEHICLE_KEY_FILE.format(k) for k in range(1, self.n + 1)})
        self._fleet: FleetProcess | None = None
        self._stack = contextlib.ExitStack()
        self.cutters: dict[int, LinkCutter] = {}
        """Relays an agent's MAVLink link runs through, so a fault can cut it (by agent id)."""

    def endpoint(self, k: int) -> str:
        return f"tcp/127.0.0.1:{self.ports[k]}"

    @property
    def fleet(self) -> FleetProcess:
        if self._fleet is None:
            raise RuntimeError("the fleet is not started")
        return self._fleet

    @property
    def connections(self) -> dict[int, str]:
        """The MAVLink connection each agent flies, by agent id."""
        if self.attach:
            return dict(enumerate(self.attach, start=1))
        addresses = dict(self.fleet.addresses)
        addresses.update({k: cutter.address for k, cutter in self.cutters.items()})
        return {k: f"udpout:{host}:{port}" for k, (host, port) in addresses.items()}

    @property
    def addresses(self) -> dict[int, tuple[str, int]]:
        """MAVLink UDP address of each vehicle the ground station can open its own link to, by
        agent id: every fleet vehicle; attached, those given as udpout:HOST:PORT."""
        if not self.attach:
            return self.fleet.addresses
        found = {k: udp_client_address(conn) for k, conn in self.connections.items()}
        return {k: address for k, address in found.items() if address is not None}

    def __enter__(self) -> SwarmLauncher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the agents, then the fleet (so no vehicle is left without its agent's hold)."""
        self._stack.close()

    def _use_keys(self, files: dict[int, Path]) -> None:
        """Read every key now: a missing one fails before anything starts."""
        self.signing = {k: SigningConfig(read_key_file(path)) for k, path in files.items()}
        self.key_files = files

    def _fresh_keys(self) -> Path:
        """A new key per vehicle for this run, deleted when the launcher closes."""
        key_dir = self.workdir / "mavlink-keys"
        files = make_vehicle_keys(key_dir, self.n, overwrite=True)
        self._stack.callback(_delete_keys, key_dir, list(files.values()))
        self._use_keys(files)
        return key_dir

    def start_fleet(self) -> None:
        starts = initial_states(self.scenario, self.seed)[:, :2]
        positions = self.workdir / "positions.txt"
        positions.write_text("".join(f"{e},{n}\n" for e, n in starts))
        o = self.origin
        signing = ["--signing-key-dir", str(self._fresh_keys())] if self.sign else []
        self._fleet = self._stack.enter_context(
            FleetProcess(
                ["--n", str(self.n), "--base-port", "0", "--speedup", str(self.speedup),
                 "--ready-after", str(self.ready_after_s),
                 "--home", f"{o.lat_deg},{o.lon_deg},{o.alt_m}", "--positions", str(positions),
                 *signing, *self.fleet_args],
                new_session=True,
            )
        )  # fmt: skip

    def start_agents(self, target_systems: dict[int, int] | None = None) -> None:
        """target_systems: a vehicle's MAVLink system id where it is not its agent id."""
        for k in range(1, self.n + 1):
            self.start_agent(k, (target_systems or {}).get(k))

    def agent_command(self, k: int, target_system: int | None = None) -> list[str]:
        """The command line of agent k: the launcher's own wiring (id, vehicle link, swarm, bus
        endpoints, mission), then the caller's `agent_args`, then the scenario's `[agent] args`
        (so where argparse takes the last value, the operator's wins)."""
        args = [
            sys.executable, "-m", "agent.cli", "--id", str(k), "--mavlink", self.connections[k],
            "--swarm", self.swarm, "--zenoh-listen", self.endpoint(k), "--log-level", "INFO",
        ]  # fmt: skip
        if target_system is not None and target_system != k:
            args += ["--target-system", str(target_system)]
        if self.mission_path is not None:
            args += ["--mission", str(self.mission_path)]
        if k in self.key_files:
            args += ["--signing-key", str(self.key_files[k])]
        if not self.attach:  # one sitl-fleet process: every vehicle's clock counts from one boot
            args += ["--peer-clock", "shared"]
        for j in range(self.n + 1):
            if j != k:
                args += ["--zenoh-connect", self.endpoint(j)]
        return [*args, *self.agent_args, *self.scenario.agent.args]

    def start_agent(self, k: int, target_system: int | None = None) -> None:
        args = self.agent_command(k, target_system)
        if not self.agents:
            # Registered after the fleet, so it runs first on close: agents end before vehicles.
            self._stack.callback(self.stop_agents)
        # A restarted agent's log goes on after the one it replaces.
        log = (self.workdir / f"agent{k}.log").open("ab" if k in self.agents else "wb")
        self._stack.callback(log.close)
        self._target_systems[k] = target_system
        self.agents[k] = subprocess.Popen(
            args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def restart_agent(self, k: int) -> None:
        """A new process for agent k (its last one ended): it takes the mission from the bus."""
        old = self.agents.get(k)
        if old is not None and old.poll() is None:
            raise RuntimeError(f"agent {k} is still running (pid {old.pid})")
        self.ended.discard(k)
        self.start_agent(k, self._target_systems.get(k))

    def agent_pid(self, k: int) -> int | None:
        proc = self.agents.get(k)
        return proc.pid if proc is not None and proc.poll() is None else None

    def use_link_cutters(self, ids: Sequence[int]) -> None:
        """Run these agents' MAVLink links through relays a fault can cut (before they start)."""
        for k in ids:
            if k not in self.cutters:
                self.cutters[k] = self._stack.enter_context(
                    contextlib.closing(LinkCutter(self.fleet.addresses[k]))
                )

    def cut_link(self, k: int, cut: bool) -> None:
        cutter = self.cutters.get(k)
        if cutter is None:
            raise RuntimeError(f"agent {k}'s MAVLink link has no relay to cut")
        cutter.cut = cut

    def stop_agents(self) -> None:
        """SIGTERM every agent still running (by pid) and wait; kill any that hangs."""
        self.ended.update(self.agents)
        for proc in self.agents.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.agents.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)

    def kill_agent(self, k: int) -> None:
        self.ended.add(k)
        self.agents[k].kill()
        self.agents[k].wait(timeout=10)

    def exited(self) -> list[int]:
        """Agents that exited without being ended on purpose."""
        return [
            k for k, proc in self.agents.items() if proc.poll() is not None and k not in self.ended
        ]

    def log(self, k: int) -> str:
        return (self.workdir / f"agent{k}.log").read_text(errors="replace")


def _delete_keys(key_dir: Path, files: list[Path]) -> None:
    for path in files:
        path.unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # not empty: someone else's files, left alone
        key_dir.rmdir()


class JoinedSwarm:
    """The agents of a swarm the GCS joins (`swarm-gcs run --join`): started by hand or by a
    service manager on each vehicle's companion computer, so the GCS starts, and ends, none of
    them; it sees them only through the bus."""

    def __init__(self, swarm: str) -> None:
        self.swarm = wire.check_swarm_name(swarm)
        self.agents: Mapping[int, subprocess.Popen[bytes]] = {}

    def start_agents(self, target_systems: dict[int, int] | None = None) -> None:
        """They are already running: there is nothing to start."""

    def exited(self) -> list[int]:
        """Not ours to watch: a silent agent shows as a vehicle lost on the bus instead."""
        return []
