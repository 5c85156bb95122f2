"""N simulated vehicles in one process: the fleet core (pure, simulated time) and its UDP loop.

`FleetCore` owns the vehicles, the fleet arrays and one MAVLink codec per vehicle; it turns
datagrams into replies and advances physics and telemetry by one tick, with time passed in.
`FleetServer` is the thin shell: one UDP socket per vehicle, a selector, the wall clock scaled by
the speedup. Every per-vehicle call is isolated: an exception is logged and counted against that
vehicle, and the others fly on.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agent import frames
from agent.mavlink.codec import (
    REFUSALS,
    MavCodec,
    Message,
    RefusalLog,
    SigningConfig,
    describe_refusals,
)
from agent.vehicle import HEADING
from sitl import dynamics
from sitl.autopilot import VEHICLE_CLASSES, Outbox
from sitl.dynamics import MOTORS_OFF, CommandRow

log = logging.getLogger(__name__)

Address = tuple[str, int]


@dataclass(frozen=True)
class VehicleSpec:
    """Where one vehicle starts: its system id, home, and initial yaw (mission convention)."""

    system_id: int
    home: frames.GeoPoint
    yaw: float = math.pi / 2.0  # facing north


@dataclass(frozen=True)
class FleetConfig:
    """Everything `sitl-fleet` needs, already validated."""

    vehicles: tuple[VehicleSpec, ...]
    host: str = "127.0.0.1"
    base_port: int = 5760
    """Vehicle k listens on base_port + 10 * (k - 1); 0 = an ephemeral port per vehicle."""
    outs: tuple[Address, ...] = ()
    """Addresses that get every vehicle's telemetry unasked (a GCS listening on 14550)."""
    speedup: float = 1.0
    physics_hz: float = 50.0
    ready_after_s: float = 0.0
    signing: SigningConfig | None = None
    """One key for every vehicle (`--signing-key`)."""
    vehicle_signing: tuple[SigningConfig | None, ...] = ()
    """A key per vehicle, in the order of `vehicles` (`--signing-key-dir`); replaces
    `signing` where given."""
    client_timeout_s: float = 30.0
    """Wall seconds of silence after which a client stops getting telemetry."""
    max_clients: int = 16
    autopilot: str = "ardupilot"
    """The vehicles' personality: "ardupilot" (Copter) or "px4" (see `sitl.autopilot`)."""

    def __post_init__(self) -> None:
        if not self.vehicles:
            raise ValueError("a fleet needs at least one vehicle")
        if self.autopilot not in VEHICLE_CLASSES:
            raise ValueError(f"autopilot must be one of {', '.join(VEHICLE_CLASSES)}")
        ids = [v.system_id for v in self.vehicles]
        if len(set(ids)) != len(ids):
            raise ValueError("vehicle system ids must be unique")
        if not (math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0):
            raise ValueError("speedup must be in (0, 1000]")
        if not (math.isfinite(self.physics_hz) and 1.0 <= self.physics_hz <= 1000.0):
            raise ValueError("physics_hz must be in [1, 1000]")
        if not 0 <= self.base_port <= 65535 - 10 * (len(self.vehicles) - 1):
            raise ValueError("base port leaves no room for every vehicle's port")
        if self.vehicle_signing and len(self.vehicle_signing) != len(self.vehicles):
            raise ValueError("vehicle_signing needs one entry per vehicle")

    def signing_of(self, index: int) -> SigningConfig | None:
        """The signing of vehicle `index` (None: an unsigned vehicle)."""
        if self.vehicle_signing and self.vehicle_signing[index] is not None:
            return self.vehicle_signing[index]
        return self.signing

    def port_of(self, index: int) -> int:
        return 0 if self.base_port == 0 else self.base_port + 10 * index


@dataclass
class Packets:
    """Encoded replies of one vehicle: to the sender of the message handled, and to all."""

    to_sender: list[bytes] = field(default_factory=list)
    to_all: list[bytes] = field(default_factory=list)


class FleetCore:
    """The vehicles, their arrays and codecs; time is always passed in (simulated seconds)."""

    def __init__(self, config: FleetConfig, wall_clock: Callable[[], float] = time.time) -> None:
        self.config = config
        vehicle_class = VEHICLE_CLASSES[config.autopilot]
        self.vehicles = [
            vehicle_class(spec.system_id, spec.home, ready_after_s=config.ready_after_s)
            for spec in config.vehicles
        ]
        self.codecs = [
            MavCodec(spec.system_id, 1, config.signing_of(i), wall_clock)
            for i, spec in enumerate(config.vehicles)
        ]
        n = len(self.vehicles)
        self.state = dynamics.FleetState.zeros(n)
        self.state.yaw[:] = [spec.yaw for spec in config.vehicles]
        self.state.horizontal[:, HEADING] = self.state.yaw
        self.model = dynamics.FleetModel(
            [v.params.limits() for v in self.vehicles], [v.params.gains() for v in self.vehicles]
        )
        self._param_versions = [v.params_version for v in self.vehicles]
        self.dt = 1.0 / config.physics_hz
        self.now_s = 0.0
        self.booted_s = np.zeros(n)
        """Fleet time each vehicle's autopilot booted at: its own clock (time_boot_ms) counts
        from there."""
        self.reboots = [0] * n
        self.ticks = 0
        self.faults: Counter[int] = Counter()
        """Exceptions caught per vehicle index."""
        self.link_counters: list[Counter[str]] = [Counter() for _ in self.vehicles]
        self.refusals = [RefusalLog() for _ in self.vehicles]
        """Packets refused by each vehicle's signing, told at most every few seconds."""

    def snapshot(self, index: int) -> dynamics.Snapshot:
        return dynamics.snapshot(self.state, index)

    def _fault(self, index: int, what: str) -> None:
        self.faults[index] += 1
        log.exception("vehicle %d: %s failed", self.vehicles[index].system_id, what)

    def receive(self, index: int, datagram: bytes) -> tuple[Packets, bool]:
        """Handle one datagram for vehicle `index`; returns its replies and whether it held
        at least one well-formed MAVLink packet (so its sender counts as a client).

        On a signed vehicle a packet refused by signing (unsigned, wrongly signed, replayed)
        is not handled, but its sender still gets the (signed) telemetry, read only: as on
        ArduPilot, whose UDP port learns its peer below MAVLink, a ground station without the
        key can watch a signed vehicle but not command it. Signing authenticates; it does not
        hide the telemetry."""
        packets = Packets()
        counters = self.link_counters[index]
        codec = self.codecs[index]
        result = codec.decode(datagram)
        counters["bad_packets"] += result.bad
        counters["unsigned_rejected"] += result.unsigned_rejected
        counters.update(result.refused)
        self.refusals[index].add(result.refused)
        counters["unknown_messages"] += result.unknown
        vehicle = self.vehicles[index]
        for msg in result.messages:
            counters["messages"] += 1
            try:
                out: Outbox = vehicle.handle(msg, self.snapshot(index), self.clock_of(index))
                packets.to_sender.extend(codec.encode(m) for m in out.to_sender)
                packets.to_all.extend(codec.encode(m) for m in out.to_all)
            except Exception:
                self._fault(index, "message handling")
            if vehicle.reboot_requested:
                self._reboot(index)
                break  # the rest was sent to the autopilot that is gone
        self._refresh_model(index)
        return packets, bool(result.messages) or result.unsigned_rejected > 0

    def clock_of(self, index: int) -> float:
        """Vehicle `index`'s own time: seconds since its autopilot booted."""
        return self.now_s - float(self.booted_s[index])

    def _reboot(self, index: int) -> None:
        """A new autopilot for vehicle `index`: disarmed (a vehicle in the air falls), in its
        boot mode, its streams at their defaults and its clock from zero; its parameters, home
        and signing kept (they live in its storage)."""
        old = self.vehicles[index]
        new = type(old)(
            old.system_id, old.home, ready_after_s=self.config.ready_after_s, params=old.params
        )
        new.counters = old.counters  # the fleet's bookkeeping of the vehicle, not its state
        new.counters["reboots"] += 1
        self.vehicles[index] = new
        self.booted_s[index] = self.now_s
        self.reboots[index] += 1
        log.warning("vehicle %d: rebooted", old.system_id)

    def signing_summary(self, index: int) -> str | None:
        """'vehicle sysid=K signing: messages=N unsigned=U bad_signature=B replayed=R' for a
        signed vehicle (what it handled and what it refused), None for an unsigned one."""
        if not self.codecs[index].signing_enabled:
            return None
        c = self.link_counters[index]
        refused = " ".join(f"{r}={c.get(r, 0)}" for r in REFUSALS)
        sysid = self.vehicles[index].system_id
        return f"vehicle sysid={sysid} signing: messages={c['messages']} {refused}"

    def _refresh_model(self, index: int) -> None:
        vehicle = self.vehicles[index]
        if vehicle.params_version != self._param_versions[index]:
            self._param_versions[index] = vehicle.params_version
            self.model.set_vehicle(index, vehicle.params.limits(), vehicle.params.gains())

    def tick(self) -> list[list[bytes]]:
        """Advance by one physics period; returns each vehicle's telemetry to broadcast."""
        rows: list[CommandRow] = []
        for i, vehicle in enumerate(self.vehicles):
            try:
                row = vehicle.control(self.snapshot(i), self.clock_of(i))
                if len(row) != len(CommandRow._fields):
                    raise ValueError(f"command row of length {len(row)}")
                rows.append(row)
            except Exception:
                self._fault(i, "control")
                rows.append(MOTORS_OFF)
        cmd = dynamics.FleetCommands.from_rows(rows)
        self.state = self._contain(dynamics.step(self.state, cmd, self.model, self.dt))
        self.ticks += 1
        self.now_s = self.ticks * self.dt
        out: list[list[bytes]] = []
        for i, vehicle in enumerate(self.vehicles):
            try:
                msgs: list[Message] = vehicle.telemetry(self.snapshot(i), self.clock_of(i))
            except Exception:
                self._fault(i, "telemetry")
                out.append([])
                continue
            encoded: list[bytes] = []
            for message in msgs:
                try:  # one unencodable field must not silence the rest of the stream
                    encoded.append(self.codecs[i].encode(message))
                except Exception:
                    self._fault(i, "encode")
            out.append(encoded)
        return out

    def _contain(self, new: dynamics.FleetState) -> dynamics.FleetState:
        """Put any vehicle whose state stopped being finite back on the ground at home, so one
        broken vehicle cannot poison the shared arrays (it is counted as a fault)."""
        rows = np.column_stack(
            (new.horizontal, new.alt, new.climb, new.yaw, new.yaw_rate, *new.pairs())
        )
        bad = ~np.isfinite(rows).all(axis=1)
        for i in np.flatnonzero(bad):
            self.faults[int(i)] += 1
            log.error("vehicle %d: non-finite state, reset", self.vehicles[i].system_id)
            new.horizontal[i] = (0.0, 0.0, 0.0, math.pi / 2.0)
            new.alt[i] = new.climb[i] = new.yaw_rate[i] = 0.0
            new.yaw[i] = math.pi / 2.0
        if bad.any():
            new.settle(bad, self.model.drag_per_s)
        return new


class FleetServer:
    """The UDP shell around a FleetCore: sockets, clients, and the (sped-up) wall clock."""

    def __init__(
        self,
        core: FleetCore,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = core
        self.clock = clock
        self.sockets: list[socket.socket] = []
        self.clients: list[dict[Address, float]] = [{} for _ in core.vehicles]
        self.overruns = 0
        """Times the loop fell so far behind that simulated time was let slip."""
        self.send_errors = 0
        self._selector = selectors.DefaultSelector()
        self._stop = False

    @property
    def addresses(self) -> list[Address]:
        return [s.getsockname()[:2] for s in self.sockets]

    def open(self) -> None:
        """Bind one socket per vehicle; raises OSError naming the port if one is taken."""
        cfg = self.core.config
        try:
            for i in range(len(self.core.vehicles)):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                try:
                    sock.bind((cfg.host, cfg.port_of(i)))
                except OSError as exc:
                    sock.close()
                    raise OSError(
                        exc.errno, f"cannot bind udp:{cfg.host}:{cfg.port_of(i)}: {exc.strerror}"
                    ) from exc
                sock.setblocking(False)
                # Room for bursts (a GCS's parameter writes, a fuzzer); the kernel may cap it.
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                self.sockets.append(sock)
                self._selector.register(sock, selectors.EVENT_READ, i)
        except OSError:
            self.close()
            raise

    def close(self) -> None:
        for sock in self.sockets:
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(sock)
            sock.close()
        self.sockets = []
        self._selector.close()

    def stop(self) -> None:
        """Ask `run` to return at its next wake-up (safe from a signal handler)."""
        self._stop = True

    def _send(self, index: int, data: bytes, addresses: list[Address]) -> None:
        sock = self.sockets[index]
        for addr in addresses:
            try:
                sock.sendto(data, addr)
            except OSError:  # a vanished peer or a full buffer must not stop the fleet
                self.send_errors += 1

    def _destinations(self, index: int, wall: float) -> list[Address]:
        clients = self.clients[index]
        timeout = self.core.config.client_timeout_s
        for addr in [a for a, seen in clients.items() if wall - seen > timeout]:
            del clients[addr]
        return list(clients) + [a for a in self.core.config.outs if a not in clients]

    def _drain(self, index: int, wall: float) -> None:
        sock = self.sockets[index]
        for _ in range(256):  # bounded, so one flooded vehicle cannot starve the others
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a later recv
                self.send_errors += 1
                continue
            addr = (addr[0], addr[1])
            packets, valid = self.core.receive(index, data)
            told = self.core.refusals[index].due(wall)
            if told:
                log.warning(
                    "vehicle %d: refused %s packet(s), the last from %s:%d",
                    self.core.vehicles[index].system_id, describe_refusals(told), *addr,
                )  # fmt: skip
            if valid:
                clients = self.clients[index]
                if addr not in clients and len(clients) >= self.core.config.max_clients:
                    del clients[min(clients, key=lambda a: clients[a])]
                clients[addr] = wall
            for pkt in packets.to_sender:
                self._send(index, pkt, [addr])
            if packets.to_all:
                dests = self._destinations(index, wall)
                if addr not in dests:
                    dests.append(addr)
                for pkt in packets.to_all:
                    self._send(index, pkt, dests)

    def run(self, max_catchup_ticks: int = 10) -> None:
        """Serve until `stop()`; simulated time runs `speedup` times the wall clock."""
        core = self.core
        speedup = core.config.speedup
        wall0 = self.clock() - core.now_s / speedup
        # _stop is not cleared here: a signal that came before run() must still end it.
        while not self._stop:
            wall = self.clock()
            sim_target = (wall - wall0) * speedup
            done = 0
            while core.now_s + core.dt <= sim_target and done < max_catchup_ticks:
                self._broadcast(core.tick(), wall)
                done += 1
            if core.now_s + core.dt <= sim_target:
                # Too far behind: let simulated time slip instead of spiralling.
                self.overruns += 1
                wall0 = wall - core.now_s / speedup
            next_wall = wall0 + (core.now_s + core.dt) / speedup
            timeout = min(max(next_wall - self.clock(), 0.0), 0.05)
            for key, _ in self._selector.select(timeout):
                self._drain(int(key.data), self.clock())

    def _broadcast(self, per_vehicle: list[list[bytes]], wall: float) -> None:
        for index, packets in enumerate(per_vehicle):
            if not packets:
                continue
            dests = self._destinations(index, wall)
            for pkt in packets:
                self._send(index, pkt, dests)
