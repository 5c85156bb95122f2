"""Bus traffic per agent (issue 13, deliverable 4): the bytes per second each agent sends and
receives on the bus at N = 10 and N = 50, peer-to-peer and through a router, schema 3's JSON
against schema 4's binary.

    .venv/bin/python -m benchmarks.bench_bus [--seconds 4] [--diag-hz 1] [--measure-n 10 50]

Two parts.

- The model: each message's payload (schema 3's as its encoder wrote it, `json.dumps` of the same
  fields: `tests.support.hostile.schema3_state`; schema 4's `wire.encode_state` and
  `wire.encode_diags`) times its rate: the state at the tick rate (5 Hz) to every peer and the
  GCS, the diag to the GCS (schema 3: every tick; schema 4: at --diag-hz, with the ticks since
  the last), the vehicle model to the GCS every 25 states; plus the framing Zenoh adds to every
  message and its keep-alives, as measured below. Through a router an agent sends each message
  once, to the router, and still receives every peer's state.
- The measurement, which the model's framing comes from: real Zenoh sessions on loopback (the
  agents' own `Bus`, explicit tcp endpoints on free ports, multicast and gossip scouting off, so
  each member has only the links it is given), N agents and a GCS, each agent publishing on its
  own publishers at the real rates for --seconds. Every link of agent 1 goes through a counting
  TCP relay, whose byte counts are Zenoh's TCP payload (the issue's measure: 41.7 kB/s sent and
  received per agent over a live s1_n10 run at schema 3). The idle rate (keep-alives) is counted
  first, over one second with nothing published.

What the framing is (measured here): about 22 bytes a message peer-to-peer, 9 of them the part of
the key past the subscribers' wildcard (`meshswarm/<swarm>/uav/*/state`: Zenoh sends the suffix
`/<id>/state` with every message); to a router 13; from a router 25 to 49 (as it happens to
batch), as it stamps every message it forwards with its own timestamp (about 20 bytes) unless
its configuration turns `timestamping` off. Idle links cost nothing measurable (keep-alives go only
on a link with no traffic).

The bar of issue 13: at N = 10, at most 8 kB/s per agent sent and received together, diagnostics
included; a state of at most 64 bytes of payload.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import socket
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from agent import frames
from agent.bus import Bus, BusSettings, DiagSubscription, wire
from agent.config import DEFAULT_DIAG_HZ, ticks_per_diag
from agent.loop import VEHICLE_REPEAT_STATES
from gcs.launch import free_port
from gcs.router import open_router
from tests.support.hostile import schema3_diag, schema3_state

TICK_HZ = 5.0
"""The agents' tick rate (the shipped scenarios' sample_period_s = 0.2 s)."""
GCS_ID = 255
BAR_KBPS = 8.0
ORIGIN = frames.GeoPoint(40.85, 14.27, 0.0)
VEHICLE = wire.VehicleMessage(
    1, "ArduCopter parameters",
    {"WPNAV_ACCEL": 250.0, "PSC_JERK_XY": 5.0, "ANGLE_MAX": 3000.0, "WPNAV_SPEED": 1000.0},
    2.5, 5.0, 30.0, 10.0, 0.7000000000000001,
)  # fmt: skip
"""What an agent says of its vehicle (the SITL's stock ArduCopter)."""


# --- what the agents send ----------------------------------------------------------------------


@dataclass(frozen=True)
class Traffic:
    """One schema's messages of one agent: payload sizes (bytes) and rates (per second)."""

    name: str
    state_bytes: float
    diag_bytes: float
    diag_hz: float
    vehicle_bytes: float = float(len(wire.encode_vehicle(VEHICLE)))
    vehicle_hz: float = TICK_HZ / VEHICLE_REPEAT_STATES


def state_of(k: int, seq: int, rng: np.random.Generator) -> wire.StateMessage:
    """A flying agent's state, its values as a live run's (no round numbers)."""
    x, y = (float(v) for v in rng.uniform(-900.0, 900.0, 2))
    point = frames.enu_to_geodetic(x, y, 20.0 + float(rng.uniform(-0.5, 0.5)), ORIGIN)
    speed, heading = float(rng.uniform(3.0, 10.0)), float(rng.uniform(-math.pi, math.pi))
    return wire.StateMessage(
        k, seq, 123_456 + 200 * seq, x, y, point.lat_deg, point.lon_deg, point.alt_m, speed,
        heading, speed * math.cos(heading), speed * math.sin(heading), "guiding", "GUIDED", True,
    )  # fmt: skip


def diag_of(k: int, seq: int, n: int, rng: np.random.Generator) -> wire.DiagMessage:
    """A guiding tick's diag: 10 predicted points, about six Delaunay neighbours."""
    x, y = (float(v) for v in rng.uniform(-900.0, 900.0, 2))
    step = rng.uniform(-2.0, 2.0, 2)
    predicted = tuple((x + step[0] * j, y + step[1] * j) for j in range(1, 11))
    neighbours = tuple(sorted({int(v) for v in rng.integers(1, n + 1, 6)} - {k}))
    return wire.DiagMessage(
        k, seq, 123_456 + 200 * seq, "guiding", float(rng.uniform(2.0, 6.0)),
        float(rng.uniform(0.3, 1.5)), "solved", False, False, int(rng.integers(0, 3)), neighbours,
        predicted, 0, {}, (float(rng.uniform(-2, 2)), float(rng.uniform(-1, 1))),
        (float(rng.uniform(-8, 8)), float(rng.uniform(-8, 8))), slack_ticks=3,
    )  # fmt: skip


def schemas(diag_hz: float, n: int = 10) -> tuple[Traffic, Traffic]:
    """Schema 3 and 4's payload sizes, averaged over a few hundred realistic messages."""
    rng = np.random.default_rng(0)
    states = [state_of(1, s, rng) for s in range(1, 201)]
    diags = [diag_of(1, s, n, rng) for s in range(1, 201)]
    per = ticks_per_diag(diag_hz, 1.0 / TICK_HZ)
    batches = [diags[i : i + per] for i in range(0, len(diags) - per + 1, per)]
    old = Traffic(
        "schema 3 (JSON)",
        float(np.mean([len(schema3_state(s)) for s in states])),
        float(np.mean([len(schema3_diag(d)) for d in diags])),
        TICK_HZ,
    )  # the vehicle model was and is the same JSON
    new = Traffic(
        "schema 4 (binary)",
        float(np.mean([len(wire.encode_state(s)) for s in states])),
        float(np.mean([len(wire.encode_diags(b)) for b in batches])),
        TICK_HZ / per,
    )
    return old, new


@dataclass(frozen=True)
class Framing:
    """What Zenoh adds on the wire, measured: bytes per message the agent sends and per message
    it receives (through a router: as the router forwards it), and keep-alives per link."""

    sent: float
    received: float
    idle_per_link: float
    """Bytes per second each way on an idle link."""


def per_agent(t: Traffic, n: int, topology: str, framing: Framing) -> tuple[float, float]:
    """(sent, received) bytes per second of one agent of n. Peer: its state goes to its n - 1
    peers and the GCS, each over its own link; router: once, to the router, which sends it on."""
    o = framing.sent
    links = copies = n if topology == "peer" else 1
    sent = (
        TICK_HZ * copies * (t.state_bytes + o)
        + t.diag_hz * (t.diag_bytes + o)
        + t.vehicle_hz * (t.vehicle_bytes + o)
    )
    received = TICK_HZ * (n - 1) * (t.state_bytes + framing.received)
    idle = links * framing.idle_per_link
    return sent + idle, received + idle


def gcs_link(t: Traffic, n: int, framing: Framing) -> float:
    """Bytes per second into the ground station (either topology: every state, diag, model,
    framed as an agent receives its peers' states)."""
    o = framing.received
    return n * (
        TICK_HZ * (t.state_bytes + o) + t.diag_hz * (t.diag_bytes + o)
        + t.vehicle_hz * (t.vehicle_bytes + o)
    )  # fmt: skip


# --- measuring on real sessions ----------------------------------------------------------------


class CountingRelay:
    """A TCP relay on a free loopback port, forwarding every connection to `target`, counting
    what the member it stands for sends and receives: the member listens at `target` (others
    connect to it through the relay), or, `member_connects`, it is the one connecting."""

    def __init__(self, target: int, member_connects: bool = False) -> None:
        self.target = target
        self.member_connects = member_connects
        self.to_member = 0
        self.from_member = 0
        self._lock = threading.Lock()
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._listener.getsockname()[1])
        self._closed = False
        self._sockets: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def counts(self) -> tuple[int, int]:
        """(bytes the member sent, bytes it received) so far."""
        with self._lock:
            return self.from_member, self.to_member

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            member = socket.create_connection(("127.0.0.1", self.target))
            for s in (client, member):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sockets += [client, member]
            inbound = self.member_connects  # bytes from the target: to the member if it connects
            threading.Thread(
                target=self._pump, args=(client, member, not inbound), daemon=True
            ).start()
            threading.Thread(target=self._pump, args=(member, client, inbound), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket, to_member: bool) -> None:
        with contextlib.suppress(OSError):
            while chunk := source.recv(65536):
                sink.sendall(chunk)
                with self._lock:
                    if to_member:
                        self.to_member += len(chunk)
                    else:
                        self.from_member += len(chunk)
        with contextlib.suppress(OSError):
            sink.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        self._closed = True
        self._listener.close()
        for s in self._sockets:
            with contextlib.suppress(OSError):
                s.close()


@contextlib.contextmanager
def swarm_bus(
    n: int, topology: str, workdir: Path
) -> Iterator[tuple[dict[int, Bus], CountingRelay]]:
    """n agents' sessions and the GCS's, agent 1's every link through a CountingRelay. Peer:
    a full mesh (each member connects to those opened before it; gossip off, so no other
    link); router: every member a client of one router."""
    swarm = f"bench-{uuid.uuid4().hex[:8]}"
    no_gossip = workdir / "no_gossip.json5"
    no_gossip.write_text('{"scouting": {"gossip": {"enabled": false}}}')
    with contextlib.ExitStack() as stack:
        buses: dict[int, Bus] = {}
        if topology == "router":
            port = free_port()
            router = open_router(BusSettings(mode="router", listen=(f"tcp/127.0.0.1:{port}",)))
            stack.callback(router.close)
            relay = CountingRelay(port, member_connects=True)
            stack.callback(relay.close)
            for k in [*range(1, n + 1), GCS_ID]:
                via = relay.port if k == 1 else port
                settings = BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{via}",))
                buses[k] = stack.enter_context(Bus(settings, swarm, k, time.monotonic, 3.0))
        else:
            first = free_port()
            relay = CountingRelay(first)  # agent 1 listens behind it; nobody reaches it else
            stack.callback(relay.close)
            ports = {1: relay.port}
            for k in [*range(1, n + 1), GCS_ID]:
                listen = first if k == 1 else free_port()
                settings = BusSettings(
                    listen=(f"tcp/127.0.0.1:{listen}",),
                    connect=tuple(f"tcp/127.0.0.1:{ports[j]}" for j in buses),
                    config_file=no_gossip,
                )  # fmt: skip
                buses[k] = stack.enter_context(Bus(settings, swarm, k, time.monotonic, 3.0))
                ports[k] = listen if k != 1 else relay.port
        yield buses, relay


@dataclass
class Measured:
    """Agent 1's bytes per second over the window, and what it put on the bus."""

    sent: float
    received: float
    idle_sent: float
    idle_received: float
    payload_sent: float
    payload_received: float
    messages_sent: float
    messages_received: float

    def framing(self, links: int) -> Framing:
        """Zenoh's bytes per message each way, beyond the payload and the idle bytes."""
        sent = (self.sent - self.idle_sent - self.payload_sent) / max(self.messages_sent, 1e-9)
        received = (self.received - self.idle_received - self.payload_received) / max(
            self.messages_received, 1e-9
        )
        return Framing(sent, received, 0.5 * (self.idle_sent + self.idle_received) / links)


def measure(n: int, topology: str, schema: int, seconds: float, diag_hz: float) -> Measured:
    """Run n agents' traffic for `seconds` and count agent 1's."""
    rng = np.random.default_rng(n)
    per_diag = ticks_per_diag(diag_hz, 1.0 / TICK_HZ)
    with tempfile.TemporaryDirectory() as tmp, swarm_bus(n, topology, Path(tmp)) as (buses, relay):
        gcs = buses[GCS_ID]
        diags, _ = gcs.subscribe_diags(4096), gcs.subscribe_vehicles()
        agents = {k: b for k, b in buses.items() if k != GCS_ID}
        seq = _bring_up(buses, diags, rng)
        idle0, idle_t0 = relay.counts(), time.monotonic()
        time.sleep(1.0)
        idle1, idle_t1 = relay.counts(), time.monotonic()
        idle = [(b - a) / (idle_t1 - idle_t0) for a, b in zip(idle0, idle1, strict=True)]
        payload, messages = [0, 0], [0, 0]
        copies = n if topology == "peer" else 1  # agent 1's state goes over this many links
        pending: dict[int, list[wire.DiagMessage]] = {k: [] for k in agents}
        ticks = round(seconds * TICK_HZ)
        start, counted0 = time.monotonic(), relay.counts()
        for tick in range(ticks):
            seq += 1
            for k, bus in agents.items():
                state = state_of(k, seq, rng)
                data = wire.encode_state(state) if schema == 4 else schema3_state(state)
                bus.publish_encoded("state", data)
                diag, out = diag_of(k, seq, n, rng), b""
                if schema == 3:
                    out = schema3_diag(diag)  # one per tick
                else:
                    pending[k].append(diag)
                    if len(pending[k]) >= per_diag:
                        out, pending[k] = wire.encode_diags(pending[k]), []
                if out:
                    bus.publish_encoded("diag", out)
                vehicle = b""
                if seq % VEHICLE_REPEAT_STATES == 0:
                    vehicle = wire.encode_vehicle(replace(VEHICLE, id=k))
                    bus.publish_encoded("vehicle", vehicle)
                if k == 1:
                    payload[0] += copies * len(data) + len(out) + len(vehicle)
                    messages[0] += copies + bool(out) + bool(vehicle)
                else:  # every peer's state comes to agent 1 (through the router too)
                    payload[1] += len(data)
                    messages[1] += 1
            time.sleep(max(0.0, start + (tick + 1) / TICK_HZ - time.monotonic()))
        span = time.monotonic() - start
        time.sleep(0.5)  # the last messages through the relay; idle bytes of it taken out
        counted1 = relay.counts()
        tail = time.monotonic() - start - span
        rate = [
            ((b - a) - i * tail) / span for a, b, i in zip(counted0, counted1, idle, strict=True)
        ]
        return Measured(
            sent=rate[0], received=rate[1], idle_sent=idle[0], idle_received=idle[1],
            payload_sent=payload[0] / span, payload_received=payload[1] / span,
            messages_sent=messages[0] / span, messages_received=messages[1] / span,
        )  # fmt: skip


def _bring_up(buses: dict[int, Bus], diags: DiagSubscription, rng: np.random.Generator) -> int:
    """Publish until every agent hears every other and the GCS every agent and a diag (the
    subscriptions have crossed every link); the last seq used."""
    agents = {k: b for k, b in buses.items() if k != GCS_ID}
    heard: dict[int, set[int]] = {k: set() for k in buses}
    deadline = time.monotonic() + 60.0
    seq = 0
    diag_heard = False
    while not diag_heard or any(heard[k] < set(agents) - {k} for k in buses):
        assert time.monotonic() < deadline, "the bus did not come up"
        seq += 1
        for k, bus in agents.items():
            bus.publish_state(state_of(k, seq, rng))
            bus.publish_diag(diag_of(k, seq, len(agents), rng))
        time.sleep(0.1)
        for k, bus in buses.items():
            heard[k] |= {s.id for s, _ in bus.take_states()}
        diag_heard |= bool(diags.drain())
    time.sleep(0.5)
    for bus in buses.values():
        bus.take_states()
    diags.drain()
    return seq


# --- the tables --------------------------------------------------------------------------------


def _kb(value: float) -> str:
    return f"{value / 1000.0:8.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="traffic window per run")
    parser.add_argument("--diag-hz", type=float, default=DEFAULT_DIAG_HZ)
    parser.add_argument(
        "--measure-n", type=int, nargs="+", default=[10, 50],
        help="swarm sizes to measure on real sessions (50: 51 sessions, 1275 links, a minute)",
    )  # fmt: skip
    args = parser.parse_args()
    logging.getLogger("agent.bus").setLevel(logging.ERROR)  # schema 3's states are refused
    old, new = schemas(args.diag_hz)
    print("payload per message, bytes         schema 3 (JSON)   schema 4 (binary)")
    print(f"  state (every tick, to each peer)  {old.state_bytes:15.0f}   {new.state_bytes:17.0f}")
    print(
        f"  diag (to the GCS)                 {old.diag_bytes:15.0f}   {new.diag_bytes:17.0f}"
        f"   schema 3 at {old.diag_hz:g} Hz, 4 at {new.diag_hz:g} Hz"
        f" ({ticks_per_diag(args.diag_hz, 1 / TICK_HZ)} ticks each)"
    )
    print(
        f"  vehicle model (to the GCS, 5 s)   {old.vehicle_bytes:15.0f}   "
        f"{new.vehicle_bytes:17.0f}"
    )

    print(f"\nmeasured on real Zenoh sessions, agent 1 of N through a counting relay, "
          f"{args.seconds:g} s each (kB/s = 1000 B/s)")  # fmt: skip
    print(f"{'N':>3} {'topology':8} {'schema':18} {'sent':>8} {'recv':>8} {'total':>8} "
          f"{'model':>8} {'framing B/msg out, in':>22} {'idle B/s/link':>14}")  # fmt: skip
    framing: dict[tuple[int, str, str], Framing] = {}
    """(N, topology, schema) -> as measured (Zenoh batches more at higher rates)."""
    for n in args.measure_n:
        for topology in ("peer", "router"):
            for schema, t in ((3, old), (4, new)):
                m = measure(n, topology, schema, args.seconds, args.diag_hz)
                f = m.framing(n if topology == "peer" else 1)
                framing[(n, topology, t.name)] = f
                model = sum(per_agent(t, n, topology, f))
                print(
                    f"{n:3d} {topology:8} {t.name:18} {_kb(m.sent)} {_kb(m.received)} "
                    f"{_kb(m.sent + m.received)} {_kb(model)} {f.sent:14.1f} {f.received:7.1f} "
                    f"{f.idle_per_link:14.1f}"
                )
    print("\nmodel per agent, Zenoh's framing and idle bytes as measured at the nearest N (kB/s)")
    print(f"{'N':>3} {'topology':8} {'schema':18} {'sent':>8} {'recv':>8} {'total':>8}  bar "
          f"(N = 10: <= {BAR_KBPS:g} kB/s)   GCS link in")  # fmt: skip
    for n in (10, 50):
        for topology in ("peer", "router"):
            for t in (old, new):
                nearest = min(args.measure_n, key=lambda m: abs(m - n))
                f = framing[(nearest, topology, t.name)]
                sent, received = per_agent(t, n, topology, f)
                total = sent + received
                verdict = ""
                if n == 10:
                    verdict = "PASS" if total <= 1000.0 * BAR_KBPS else "FAIL"
                print(
                    f"{n:3d} {topology:8} {t.name:18} {_kb(sent)} {_kb(received)} {_kb(total)}"
                    f"  {verdict:4}                 {_kb(gcs_link(t, n, f))}"
                )
    state = wire.STATE_SIZE
    print(f"\nstate payload: {state} bytes ({'PASS' if state <= 64 else 'FAIL'}: at most 64)")


if __name__ == "__main__":
    main()
