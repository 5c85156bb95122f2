"""Fuzzing as a benchmark (issue 14, deliverable 4): mutated bus payloads of every kind and
mutated MAVLink packets thrown at a flying swarm, its ground station's decoders, its
`sitl-fleet` and its agents' autopilot links; then whether anything crashed, hung, took a
malformed input or flew differently.

    .venv/bin/python -m benchmarks.bench_fuzz [--count 100000] [--mavlink-count 100000]
        [--seed 1] [--speedup 1] [--no-baseline]

About 7 minutes at the defaults on 2 cores: two flights of s1_n3 at 1x (the baseline, then the
fuzzed one), each about 3 minutes with its start-up. --count and --mavlink-count scale it down.

The swarm: scenario s1_n3 flown live (`tests.support.swarm.SwarmRun`: a signed `sitl-fleet`,
one `swarm-agent` process per vehicle, each on explicit tcp endpoints on free loopback ports,
multicast scouting off), the agents waiting for their mission on the bus; the campaign plays the
GCS (the mission, then the go) and the attacker. First, unless --no-baseline, the same scenario,
seed and speed-up flown without fuzz, for comparison and to pace the campaign over the flight.

Bus (--count, default 100 000): `tests.support.fuzz.bus_mutant`s of states (30 %), diags (20 %),
vehicle models (15 %), missions (15 %) and commands (20 %), from payloads captured from the
flight itself (a raw Zenoh subscriber on the observer's session) and, for the GCS's mission and
commands, made by the real encoders; put by an attacker's session connected to every member on
the agents' keys (`uav/<id>/state|diag|vehicle`, now and then another id's) and the GCS's
(`mission`, `command`). They reach the agents (states, mission, commands) and the GCS-side
monitor: the observer's session with the live GCS's own decoding path (`gcs.live.DiagFeed`
into a `DiagLog`, the vehicle-model ring, the state filter). Every mutant is first judged in
process by the same decoder (`fuzz.bus_verdict`): refused (by reason), identical to what it was
made from, another well-formed message, or malformed (out of the schema's bounds: must be 0).
A well-formed message other than what the real sender sends now is a spoof no decoder can tell
from the real one (the bus's authentication, `swarm-gcs certs`, is what refuses it): it is
counted and not delivered, or it would fly the swarm elsewhere by design (a forged abort, an
obstacle). Delivered: everything refused, replays of real states (the admission filter refuses
them), real diags and vehicle models again, and the go.

MAVLink (--mavlink-count, default 100 000): `fuzz.mavlink_mutant`s, a third each to the flying
fleet's vehicle ports (signed: every packet must be refused), to the agents' own sockets (each
agent's ephemeral UDP port, read from /proc/net/udp by its pid; signed links), and to a spare
unsigned `sitl-fleet` of two vehicles, where the mutants that pass the CRC reach the vehicles'
handlers. The corpus: the fleets' telemetry captured over UDP, and the agent's commands made by
its own message builders and MavCodec (signed with the vehicle's key but dated 30 s back: a
capture being replayed; and unsigned). Each mutant is also fed to a twin in process
(`fuzz.VehicleShadow`: the fleet core `sitl-fleet` runs; `fuzz.LinkShadow`: the agent's
`MavlinkLink` on a loopback socket), which names the packet that changed its target.

It prints per target the inputs sent and their verdicts, then the bars: crashes (a process that
exited, an exception out of a GCS decoder, an exception logged by the fleet or an agent), hangs
(an agent publishing no state, a flying vehicle streaming no telemetry, the spare fleet not
answering a command, a GCS drain taking longer, for more than 2 s), inputs wrongly accepted
(malformed bus messages decoded or reaching the GCS; MAVLink packets that changed a twin not
validly signed or not addressed to it; a flying vehicle changing mode or arming, or an agent
publishing a position its vehicle did not send), and the flight against the baseline.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import random
import re
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from agent import frames
from agent.bus import Bus, BusSettings, wire
from agent.mavlink.codec import MavCodec, dialect
from agent.mavlink.messages import AGENT_COMPONENT_ID, gcs_heartbeat, param_name, position_fix
from agent.mission import MissionSpec
from agent.scenario import Scenario, load_scenario
from gcs.launch import free_port
from gcs.live import DiagFeed, DiagLog
from sitl.process import FleetProcess
from tests.support import fuzz
from tests.support.fleet import fleet_args
from tests.support.mavlink import UdpClient
from tests.support.scenarios import S1_N3
from tests.support.swarm import SwarmRun

HANG_S = 2.0
"""Wall seconds of silence that count as a hang."""
FUZZ_MARK = b"fuzz"
"""Zenoh attachment of every mutant put (the receivers ignore attachments)."""
ATTACKER_ID = 249
"""Bus id of the attacker's session (no agent of s1_n3)."""
BUS_SHARES = {"state": 0.30, "diag": 0.20, "vehicle": 0.15, "mission": 0.15, "command": 0.20}
STALE_SEQ = 10
"""A decodable state is delivered only this far behind its agent's latest (2 s at 5 Hz): every
receiver's admission filter has moved past it, so it must be refused as a replay."""
PREFLIGHT_S = 90.0
CORPUS_PER_SOURCE = 16
"""Captured payloads kept per (kind, agent) or per vehicle: the freshest..."""
STATES_PER_AGENT = 48
"""...but for states, some old enough to be replays (see STALE_SEQ)."""
TELEMETRY_AGE_S = 0.05
"""Captured telemetry is used only once this old, so the agents have surely had it first."""
MARKER_COMMAND = 42000
"""A command id nothing uses: the spare fleet's answer (UNSUPPORTED) shows it is not hung."""
LINK_POSITION_TOLERANCE_M = 0.05
"""An agent's state and its vehicle's GLOBAL_POSITION_INT of the same time_boot_ms agree to the
wire's centimetre; a fuzzed fix taken for real would not."""

# --- the report --------------------------------------------------------------------------------


@dataclass
class Target:
    """One target's inputs and what became of them."""

    name: str
    sent: int = 0
    verdicts: Counter[str] = field(default_factory=Counter)
    withheld: int = 0
    """Well-formed spoofs judged in process and not delivered (bus)."""


@dataclass
class Flight:
    arrived: bool = False
    time_s: float | None = None
    """Vehicle seconds from the go until every agent arrived."""
    min_separation_m: float = math.inf
    min_clearance_m: float = math.inf
    guiding_wall_s: float = math.nan
    statuses: dict[int, str] = field(default_factory=dict)
    """The agents' statuses once the fuzz was over."""
    tick_p99_ms: float = math.nan
    """The agents' tick time (their diags), p99 over the guided flight."""
    missed_deadlines: int = 0
    """Ticks the agents missed (the most of any, from its last diag)."""
    exit_codes: dict[str, int | None] = field(default_factory=dict)


@dataclass
class Report:
    bus: dict[str, Target] = field(default_factory=dict)
    mavlink: dict[str, Target] = field(default_factory=dict)
    crashes: list[str] = field(default_factory=list)
    hangs: list[str] = field(default_factory=list)
    wrongly_accepted: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    flight: Flight = field(default_factory=Flight)
    baseline: Flight | None = None
    sent_after_arrival: int = 0
    wall_s: float = 0.0
    collision_distance_m: float = 10.0


# --- helpers -----------------------------------------------------------------------------------


def udp_ports_of(pid: int) -> list[int]:
    """Local ports of the UDP sockets process `pid` holds (its fds matched in /proc/net/udp)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        match = re.fullmatch(r"socket:\[(\d+)\]", target)
        if match:
            inodes.add(match[1])
    ports = []
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if cols[9] in inodes:
                ports.append(int(cols[1].split(":")[1], 16))
    return ports


class Silence:
    """The longest gap between signs of life of one thing, on the wall clock."""

    def __init__(self, name: str, now: float) -> None:
        self.name, self.last, self.longest = name, now, 0.0

    def alive(self, now: float) -> None:
        self.longest = max(self.longest, now - self.last)
        self.last = now

    def check(self, now: float) -> float:
        return max(self.longest, now - self.last)


# --- the GCS's part: mission, go, the monitor under fuzz ---------------------------------------


def publish_until(
    run: SwarmRun, key: str, payload: bytes, done: Callable[[], bool], timeout_s: float, what: str
) -> None:
    """Publish `payload` on `key` every half second until done(), as the GCS repeats itself."""
    last = -math.inf

    def condition() -> bool:
        nonlocal last
        if time.monotonic() - last > 0.5:
            last = time.monotonic()
            run.observer.put_raw(key, payload)
        return done()

    run.until(condition, timeout_s, what)


class GcsMonitor:
    """The live GCS's own decoding of the bus on the observer's session: diagnostics through
    `DiagFeed` into a `DiagLog`, the vehicle-model ring, and the states the observer's filter
    took (via `SwarmRun.pump`); every message out of them checked against the schema."""

    def __init__(self, run: SwarmRun, report: Report) -> None:
        self.run, self.report = run, report
        self.diags = DiagLog()
        self.feed = DiagFeed(run.observer, self.diags)
        self.vehicles = run.observer.subscribe_vehicles()
        self.longest_drain_s = 0.0
        self.checked = 0
        self._seen: dict[int, int] = {}
        self.refused_by: dict[int, tuple[int, dict[str, int]]] = {}
        """Each agent's own count of bus payloads refused, by reason, from its newest diag."""

    def drain(self) -> None:
        started = time.monotonic()
        try:
            self.feed.drain()
            vehicles = self.vehicles.drain()
        except Exception as exc:  # the GCS's loop would have died here
            self.report.crashes.append(f"GCS decoder raised {type(exc).__name__}: {exc}"[:200])
            return
        self.longest_drain_s = max(self.longest_drain_s, time.monotonic() - started)
        for diag in self.diags.take_fresh():
            self._check("diag", (diag,))
            if diag.seq > self.refused_by.get(diag.id, (-1, {}))[0]:
                self.refused_by[diag.id] = (diag.seq, dict(diag.rejected))
        for model in vehicles:
            self._check("vehicle", model)
        for state in self.run.watch.states.values():
            if self._seen.get(state.id) != state.seq:
                self._seen[state.id] = state.seq
                self._check("state", state)
        if self.run.observer.callback_errors:
            self.report.crashes.append(
                f"GCS session: {self.run.observer.callback_errors} callback errors"
            )
            self.run.observer.callback_errors = 0

    def _check(self, kind: str, message: Any) -> None:
        self.checked += 1
        problems = fuzz.bus_problems(kind, message)
        if problems:
            self.report.wrongly_accepted.append(f"GCS took a malformed {kind}: {problems[0]}")


# --- bus --------------------------------------------------------------------------------------


class BusFuzzer:
    """Captures the flight's payloads and puts mutants of them from an attacker's session."""

    def __init__(self, run: SwarmRun, seed: int, report: Report) -> None:
        self.run, self.seed, self.report = run, seed, report
        self.swarm = run.swarm
        self.ids = tuple(range(1, run.n + 1))
        endpoints = tuple(run.endpoint(k) for k in range(run.n + 1))
        self.attacker = Bus(
            BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",), connect=endpoints),
            run.swarm, ATTACKER_ID, time.monotonic, 3.0,
        )  # fmt: skip
        self.capture = run.observer.session.declare_subscriber(
            f"meshswarm/{run.swarm}/uav/**", zenoh.handlers.RingChannel(4096)
        )
        self.captured: dict[tuple[str, int], deque[bytes]] = {}
        spec = MissionSpec.from_scenario(run.scenario)
        self.mission = wire.encode_mission(spec.to_wire())
        self.commands = [
            wire.encode_command(wire.CommandMessage(action, target))
            for action in ("go", "hold", "abort")
            for target in (0, *self.ids)
        ]
        self.go = {wire.CommandMessage("go", k) for k in (0, *self.ids)}
        self.latest_seq: dict[int, int] = {}
        self.index = 0
        self.rng = random.Random(f"bus-keys:{seed}")
        for kind in fuzz.BUS_KINDS:
            report.bus[kind] = Target(kind)

    def close(self) -> None:
        self.capture.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stubs
        self.attacker.close()

    def take_captured(self) -> None:
        while (sample := self.capture.try_recv()) is not None:
            if sample.attachment is not None:
                continue  # one of ours
            key, payload = str(sample.key_expr), sample.payload.to_bytes()
            kind = key.rsplit("/", 1)[-1]
            parts = key.split("/")
            if kind in ("state", "diag", "vehicle") and parts[-2].isdigit():
                try:
                    fuzz.decode_bus(kind, payload)
                except wire.WireError:
                    continue  # a real agent's is valid: someone else's
                keep = STATES_PER_AGENT if kind == "state" else CORPUS_PER_SOURCE
                queue = self.captured.setdefault((kind, int(parts[-2])), deque(maxlen=keep))
                queue.append(payload)
        for state in self.run.watch.states.values():
            self.latest_seq[state.id] = max(self.latest_seq.get(state.id, 0), state.seq)

    def corpus(self) -> dict[str, list[bytes]]:
        out: dict[str, list[bytes]] = {k: [] for k in fuzz.BUS_KINDS}
        for (kind, _), payloads in self.captured.items():
            out[kind] += payloads
        out["mission"] = [self.mission]
        out["command"] = list(self.commands)
        return out

    def ready(self) -> bool:
        corpus = self.corpus()
        return all(corpus[k] for k in fuzz.BUS_KINDS)

    def _kind(self) -> fuzz.BusKind:
        x, total = self.rng.random(), 0.0
        for kind, share in BUS_SHARES.items():
            total += share
            if x < total:
                return kind  # type: ignore[return-value]
        return "command"

    def _key(self, kind: str, payload: bytes) -> tuple[str, int | None]:
        """The key a mutant goes on: that of the agent whose payload (`payload`, the original)
        it was made from, now and then another id's."""
        if kind == "mission":
            return wire.mission_key(self.swarm), None
        if kind == "command":
            return wire.command_key(self.swarm), None
        k = self.rng.choice((*self.ids, 4, 250)) if self.rng.random() < 0.1 else None
        if k is None:
            k = payload[2] if kind != "vehicle" and len(payload) > 2 else self.rng.choice(self.ids)
            if kind == "vehicle":
                match = re.search(rb'"id":(\d+)', payload)
                k = int(match[1]) if match else k
        k = k if 1 <= k <= wire.MAX_AGENT_ID else 1
        make = {"state": wire.state_key, "diag": wire.diag_key, "vehicle": wire.vehicle_key}
        return make[kind](self.swarm, k), k

    def _deliverable(self, kind: str, verdict: fuzz.BusVerdict, key_id: int | None) -> bool:
        """Whether the real sender could have sent this now (or every receiver must refuse it)."""
        if verdict.outcome == "refused":
            return True
        if verdict.outcome in ("malformed", "crash"):
            return True  # a bug already; let the live targets show what it does
        message = verdict.message
        if kind == "state":
            if message.id != key_id:
                return True  # every receiver refuses it: key_mismatch
            latest = self.latest_seq.get(message.id)
            return latest is not None and message.seq <= latest - STALE_SEQ
        if kind == "command":
            return message in self.go  # what the GCS sends; in flight it changes nothing
        if kind in ("diag", "vehicle"):
            return verdict.outcome == "identical"  # a real one again
        return False  # a mission: any decodable one replaces or updates the map in flight

    def send(self, count: int, corpus: dict[str, list[bytes]]) -> None:
        originals: dict[tuple[str, int], Any] = {}
        for _ in range(count):
            kind = self._kind()
            mutant = fuzz.bus_mutant(corpus, kind, self.seed, self.index)
            self.index += 1
            ref = (kind, mutant.origin)
            if ref not in originals:
                originals[ref] = fuzz.decode_bus(kind, corpus[kind][mutant.origin])
            verdict = fuzz.bus_verdict(kind, mutant.data, originals[ref])
            target = self.report.bus[kind]
            target.verdicts[verdict.outcome] += 1
            if verdict.outcome == "refused":
                target.verdicts["refused:" + verdict.reason] += 1
            if verdict.outcome in ("malformed", "crash"):
                self.report.wrongly_accepted.append(
                    f"bus {kind} mutant {mutant.index} (seed {self.seed}, {mutant.mutator}): "
                    f"{verdict.outcome}: {verdict.reason}"
                )
            key, key_id = self._key(kind, corpus[kind][mutant.origin])
            if not self._deliverable(kind, verdict, key_id):  # a spoof: authentication's job
                target.withheld += 1
                continue
            # Marked, so the capture leaves it out of the corpus.
            self.attacker.session.put(key, mutant.data, attachment=FUZZ_MARK)
            target.sent += 1


# --- MAVLink -----------------------------------------------------------------------------------


class MavlinkFuzzer:
    """Mutants to the flying fleet's ports, the agents' sockets and a spare unsigned fleet, each
    also fed to its twin in process."""

    def __init__(self, run: SwarmRun, spare: FleetProcess, seed: int, report: Report) -> None:
        self.run, self.spare, self.seed, self.report = run, spare, seed, report
        self.ids = tuple(range(1, run.n + 1))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.keys = {k: run.launcher.signing[k] for k in self.ids}
        self.vehicle_of = {addr: k for k, addr in run.fleet.addresses.items()}
        self.spare_of = {addr: k for k, addr in spare.addresses.items()}
        self.agent_ports = self._agent_ports()
        self.telemetry: dict[tuple[str, int], deque[tuple[float, bytes]]] = defaultdict(
            lambda: deque(maxlen=CORPUS_PER_SOURCE)
        )
        point = frames.GeoPoint(*run.scenario.geo.origin)
        # The agent's commands, as a capture of 30 s ago would hold them (signed), and unsigned.
        self.commands: dict[int, list[bytes]] = {}
        signed: dict[int, list[bytes]] = {}
        for k in self.ids:
            messages = fuzz.agent_commands(k, point)
            codec = MavCodec(k, AGENT_COMPONENT_ID, self.keys[k], lambda: time.time() - 30.0)
            signed[k] = [codec.encode(m) for m in messages]
            self.commands[k] = signed[k] + fuzz.unsigned(k, AGENT_COMPONENT_ID, messages)
        self.spare_commands = [
            p for k in (1, 2) for p in fuzz.unsigned(k, AGENT_COMPONENT_ID,
                                                     fuzz.agent_commands(k, point))
        ]  # fmt: skip
        self.vehicle_twin = fuzz.VehicleShadow(run.n, [self.keys[k] for k in self.ids])
        for k in self.ids:  # the twin heard them 30 s ago, as the vehicle did
            self.vehicle_twin.prime(k - 1, signed[k])
        self.spare_twin = fuzz.VehicleShadow(2)
        self.link_twins = {k: fuzz.LinkShadow(k, self.keys[k]) for k in self.ids}
        self.index = 0
        for name in ("sitl-fleet (signed, flying)", "agents' links (signed)",
                     "spare sitl-fleet (unsigned)"):  # fmt: skip
            report.mavlink[name] = Target(name)
        self.hello()

    def _agent_ports(self) -> dict[int, int]:
        ports = {}
        for k, proc in self.run.agents.items():
            found = [p for p in udp_ports_of(proc.pid) if p != 0]
            if len(found) != 1:
                raise RuntimeError(f"agent {k}: UDP sockets on ports {found}, expected one")
            ports[k] = found[0]
        return ports

    def close(self) -> None:
        for twin in self.link_twins.values():
            twin.close()
        self.sock.close()

    def hello(self) -> None:
        """An unsigned heartbeat to every vehicle: we get their telemetry to capture (read
        only, on the signed fleet)."""
        hb = MavCodec(255, 190).encode(gcs_heartbeat())
        for addr in (*self.vehicle_of, *self.spare_of):
            self.sock.sendto(hb, addr)

    def take_captured(self) -> None:
        now = time.monotonic()
        for _ in range(2048):
            try:
                data, addr = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            addr = (addr[0], addr[1])
            if addr in self.vehicle_of:
                k = self.vehicle_of[addr]
                self.telemetry[("fleet", k)].append((now, data))
                self.link_twins[k].prime([data])  # it is the agent's real telemetry too
            elif addr in self.spare_of:
                self.telemetry[("spare", self.spare_of[addr])].append((now, data))

    def _telemetry(self, fleet: str) -> list[bytes]:
        old = time.monotonic() - TELEMETRY_AGE_S
        return [d for (f, _), q in self.telemetry.items() if f == fleet for t, d in q if t < old]

    def ready(self) -> bool:
        return bool(self._telemetry("fleet")) and bool(self._telemetry("spare"))

    def send(self, count: int) -> None:
        fleet_tm, spare_tm = self._telemetry("fleet"), self._telemetry("spare")
        all_commands = [p for k in self.ids for p in self.commands[k]]
        names = list(self.report.mavlink)
        for _ in range(count):
            which = self.index % 3
            k = self.ids[(self.index // 3) % len(self.ids)]
            if which == 0:  # a flying vehicle's port
                corpus = self.commands[k] + all_commands[::3] + fleet_tm
                mutant = fuzz.mavlink_mutant(corpus, self.seed, self.index, self.ids)
                self.sock.sendto(mutant.data, self.run.fleet.addresses[k])
                outcome = self.vehicle_twin.feed(mutant, k - 1)
                bugs = self.vehicle_twin.bugs
            elif which == 1:  # an agent's own socket
                corpus = fleet_tm + self.commands[k]
                mutant = fuzz.mavlink_mutant(corpus, self.seed, self.index, self.ids)
                self.sock.sendto(mutant.data, ("127.0.0.1", self.agent_ports[k]))
                outcome = self.link_twins[k].feed(mutant)
                bugs = self.link_twins[k].bugs
            else:  # the spare unsigned fleet: the handlers
                j = 1 + (self.index // 3) % 2
                corpus = self.spare_commands + spare_tm
                mutant = fuzz.mavlink_mutant(corpus, self.seed, self.index, (1, 2))
                self.sock.sendto(mutant.data, self.spare.addresses[j])
                outcome = self.spare_twin.feed(mutant, j - 1)
                bugs = self.spare_twin.bugs
            self.index += 1
            target = self.report.mavlink[names[which]]
            target.sent += 1
            target.verdicts[outcome] += 1
            if outcome in ("wrongly_accepted", "fault", "malformed"):
                self.report.wrongly_accepted.append(
                    f"MAVLink mutant {mutant.index} (seed {self.seed}, {mutant.mutator}) to "
                    f"{names[which]}: {outcome}"
                )
                bugs.clear()


class SpareProbe:
    """Asks the spare fleet's vehicle 1 a command nothing uses, once a second; an answer shows
    it is alive and not hung."""

    def __init__(self, spare: FleetProcess) -> None:
        self.client = UdpClient(spare.addresses[1])
        self.client.hello()
        self.asked_at: float | None = None
        self.silence = Silence("spare sitl-fleet", time.monotonic())

    def close(self) -> None:
        self.client.close()

    def poll(self, now: float) -> None:
        for msg in self.client.poll(0.0):
            if msg.get_type() == "COMMAND_ACK" and msg.command == MARKER_COMMAND:
                self.silence.alive(now)
                self.asked_at = None
        if self.asked_at is None or now - self.asked_at > 1.0:
            self.client.hello()
            self.client.send(
                dialect.MAVLink_command_long_message(1, 1, MARKER_COMMAND, 0, 0, 0, 0, 0, 0, 0, 0)
            )
            self.asked_at = now


# --- the flight --------------------------------------------------------------------------------


def read_params(run: SwarmRun, step: Callable[[], None]) -> dict[int, dict[str, float]]:
    """Every parameter of every flying vehicle, asked over the observer's own (signed) links:
    a fuzzed PARAM_SET that got through shows as a value changed."""
    marks = {k: len(c.received) for k, c in run.truth.items()}
    for k, client in run.truth.items():
        client.send(dialect.MAVLink_param_request_list_message(k, 1))
    out: dict[int, dict[str, float]] = {k: {} for k in run.truth}
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        step()
        total = {}
        for k, client in run.truth.items():
            for msg in client.received[marks[k] :]:
                if msg.get_type() == "PARAM_VALUE":
                    out[k][param_name(msg.param_id)] = float(msg.param_value)
                    total[k] = int(msg.param_count)
            marks[k] = len(client.received)
        if all(out[k] and len(out[k]) >= total.get(k, 10**6) for k in out):
            break
    return out


class Liveness:
    """Signs of life of the flying swarm: each agent's states on the bus, each vehicle's
    telemetry to the observer; each vehicle's mode and arming, which nobody changes in flight;
    and each agent's published position against its vehicle's own fix of the same time."""

    def __init__(self, run: SwarmRun) -> None:
        now = time.monotonic()
        self.run = run
        self.agents = {k: Silence(f"agent {k} state", now) for k in run.agents}
        self.vehicles = {k: Silence(f"vehicle {k} telemetry", now) for k in run.truth}
        self._seq: dict[int, int] = {}
        self._received = {k: len(c.received) for k, c in run.truth.items()}
        self.modes: dict[int, set[tuple[int, bool]]] = defaultdict(set)
        self.fixes: dict[int, dict[int, tuple[float, float]]] = defaultdict(dict)
        self.worst_position_m = 0.0
        self.compared = 0

    def update(self) -> None:
        now = time.monotonic()
        run = self.run
        for k, state in run.watch.states.items():
            if state.seq != self._seq.get(k) and k in self.agents:
                self._seq[k] = state.seq
                self.agents[k].alive(now)
                self._compare(k, state)
        for k, client in run.truth.items():
            new = client.received[self._received[k] :]
            self._received[k] = len(client.received)
            if new:
                self.vehicles[k].alive(now)
            for msg in new:
                kind = msg.get_type()
                if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                    armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
                    self.modes[k].add((int(msg.custom_mode), armed))
                elif kind == "GLOBAL_POSITION_INT":
                    fix = position_fix(msg)
                    if fix is not None:
                        x, y, _ = frames.geodetic_to_enu(fix.point, run.origin)
                        fixes = self.fixes[k]
                        fixes[fix.time_boot_ms] = (x, y)
                        if len(fixes) > 400:
                            del fixes[min(fixes)]

    def _compare(self, k: int, state: wire.StateMessage) -> None:
        truth = self.fixes[k].get(state.time_boot_ms)
        if truth is not None:
            self.compared += 1
            error = math.hypot(state.x - truth[0], state.y - truth[1])
            self.worst_position_m = max(self.worst_position_m, error)

    def hangs(self) -> list[str]:
        now = time.monotonic()
        return [
            f"{s.name} silent {s.check(now):.1f} s"
            for s in (*self.agents.values(), *self.vehicles.values())
            if s.check(now) > HANG_S
        ]


def fly(
    workdir: Path,
    scenario: Scenario,
    seed: int,
    speedup: float,
    report: Report,
    fuzz_counts: tuple[int, int] | None,
    fuzz_seed: int = 1,
    pace_s: float | None = None,
    to_arrival: bool = True,
    fuzz_for_s: float | None = None,
) -> Flight:
    """Fly s1_n3 live; with fuzz_counts (bus, MAVLink) fuzz it in flight, paced to be done
    pace_s wall seconds after the go (default: by an estimate of the flight). to_arrival=False:
    stop once the fuzz is done (or after fuzz_for_s) instead of flying on to the arrival."""
    flight = Flight()
    spare: FleetProcess | None = None
    closers: list[Callable[[], None]] = []
    swarm = "fuzz" if fuzz_counts else "fuzzbase"
    run = SwarmRun(workdir, swarm, scenario, S1_N3, speedup, seed, mission_file=False)
    with run:
        try:
            if fuzz_counts:
                spare = FleetProcess(fleet_args(2, speedup))
                spare.start()
            mission = wire.encode_mission(MissionSpec.from_scenario(scenario).to_wire())
            ids = set(run.agents)
            publish_until(
                run, wire.mission_key(swarm), mission,
                lambda: all(run.watch.status.get(k) not in (None, "waiting_mission") for k in ids),
                PREFLIGHT_S, "mission taken",
            )  # fmt: skip
            run.until(lambda: run.all_status("ready"), PREFLIGHT_S, "ready")
            go = wire.encode_command(wire.CommandMessage("go"))
            publish_until(
                run, wire.command_key(swarm), go, lambda: run.all_status("guiding"), 20.0, "go"
            )
            go_ms = {k: s.time_boot_ms for k, s in run.watch.states.items()}
            guiding_at = time.monotonic()
            if fuzz_counts:
                ends = None if pace_s is None else guiding_at + pace_s
                _fuzz(run, spare, report, fuzz_counts, fuzz_seed, ends, to_arrival,
                      fuzz_for_s, closers)  # fmt: skip
                flight.statuses = dict(run.watch.status)
            if to_arrival:
                try:
                    run.until(lambda: run.all_status("arrived"), 400 / speedup + 60, "arrival")
                    flight.arrived = True
                except AssertionError as exc:  # an agent exited, or no arrival: the verdict
                    report.crashes.append(str(exc).splitlines()[0][:300])
                flight.guiding_wall_s = time.monotonic() - guiding_at
                arrived_ms = {k: s.time_boot_ms for k, s in run.watch.states.items()}
                flight.time_s = max(arrived_ms[k] - go_ms[k] for k in ids) / 1000.0
            flight.min_separation_m = run.watch.min_separation_m
            flight.min_clearance_m = run.watch.min_clearance_m
            if run.watch.tick_ms:
                flight.tick_p99_ms = float(np.percentile(run.watch.tick_ms, 99))
            flight.missed_deadlines = max(
                (d.missed_deadlines for d in run.watch.diags.values()), default=0
            )
            for k, proc in run.agents.items():
                if proc.poll() is not None:
                    report.crashes.append(f"agent {k} exited with {proc.returncode} in flight")
            hold = wire.encode_command(wire.CommandMessage("hold"))
            if flight.arrived:
                publish_until(
                    run, wire.command_key(swarm), hold, lambda: run.all_status("holding"), 10.0,
                    "hold",
                )  # fmt: skip
            run.stop_agents()
        finally:
            for close in reversed(closers):
                close()
            if spare is not None:
                flight.exit_codes["spare sitl-fleet"] = spare.stop()
                _fleet_faults(spare, "spare sitl-fleet", report)
    for k, proc in run.agents.items():
        flight.exit_codes[f"agent {k}"] = proc.returncode
        _agent_log(run.log(k), k, report, fuzzed=bool(fuzz_counts))
    fleet_proc = run.fleet.proc
    flight.exit_codes["sitl-fleet"] = None if fleet_proc is None else fleet_proc.returncode
    _fleet_faults(run.fleet, "sitl-fleet", report)
    if fuzz_counts:
        for line in run.fleet.output:
            if "signing:" in line:
                report.notes.append("sitl-fleet " + line.strip())
    return flight


def _fuzz(
    run: SwarmRun,
    spare: FleetProcess | None,
    report: Report,
    counts: tuple[int, int],
    seed: int,
    ends_at: float | None,
    to_arrival: bool,
    fuzz_for_s: float | None,
    closers: list[Callable[[], None]],
) -> None:
    assert spare is not None
    bus_count, mav_count = counts
    monitor = GcsMonitor(run, report)
    bus = BusFuzzer(run, seed, report)
    closers.append(bus.close)
    mav = MavlinkFuzzer(run, spare, seed, report)
    closers.append(mav.close)
    probe = SpareProbe(spare)
    closers.append(probe.close)

    processes: dict[str, subprocess.Popen[Any] | None] = {
        f"agent {k}": p for k, p in run.agents.items()
    }
    processes |= {"sitl-fleet": run.fleet.proc, "spare sitl-fleet": spare.proc}
    exited: set[str] = set()
    last_hello = time.monotonic()

    def step() -> None:
        nonlocal last_hello
        now = time.monotonic()
        if now - last_hello > 2.0:  # stay a client of every vehicle (they forget after 30 s)
            last_hello = now
            for client in run.truth.values():
                client.hello()
            mav.hello()
        run.pump()
        monitor.drain()
        bus.take_captured()
        mav.take_captured()
        live.update()
        probe.poll(time.monotonic())
        for name, proc in processes.items():
            if proc is not None and proc.poll() is not None and name not in exited:
                exited.add(name)
                report.crashes.append(f"{name} exited with {proc.returncode} under fuzz")

    # Some flight first: every kind captured, every vehicle's mode heard.
    deadline = time.monotonic() + 20.0
    live = Liveness(run)
    while not (bus.ready() and mav.ready() and all(live.modes.get(k) for k in run.truth)):
        step()
        if time.monotonic() > deadline:
            raise RuntimeError("no corpus: too little captured from the flight")
    modes_before = {k: set(v) for k, v in live.modes.items()}
    params_before = read_params(run, step)
    live = Liveness(run)  # fresh: the waits above are not the fuzz's
    now = time.monotonic()
    duration = max(ends_at - now, 5.0) if ends_at is not None else _estimate_wall_s(run)
    if fuzz_for_s is not None:
        duration = min(duration, fuzz_for_s)
    started = time.monotonic()
    sent_bus = sent_mav = 0
    while (sent_bus < bus_count or sent_mav < mav_count) and not exited:
        now = time.monotonic()
        share = min((now - started) / duration, 1.0)
        due_bus = min(round(bus_count * share), bus_count) - sent_bus
        due_mav = min(round(mav_count * share), mav_count) - sent_mav
        corpus = bus.corpus()
        arrived = run.all_status("arrived")
        before = sent_bus + sent_mav
        # In slices, so the watch keeps up between them.
        for _ in range(4):
            if due_bus > 0:
                n = min(due_bus, 50)
                bus.send(n, corpus)
                sent_bus, due_bus = sent_bus + n, due_bus - n
            if due_mav > 0:
                n = min(due_mav, 50)
                mav.send(n)
                sent_mav, due_mav = sent_mav + n, due_mav - n
            step()
        if arrived:
            report.sent_after_arrival += sent_bus + sent_mav - before
        if not to_arrival and fuzz_for_s is not None and now - started > fuzz_for_s:
            break
    for _ in range(25):  # the last inputs' effects, before the verdicts
        step()
        time.sleep(0.02)
    report.hangs += live.hangs()
    params_after = read_params(run, step)
    for k, values in params_before.items():
        changed = {n for n, v in values.items() if params_after[k].get(n) != v}
        if changed or not values:
            report.wrongly_accepted.append(f"vehicle {k} parameters changed: {sorted(changed)}")
    if probe.silence.check(time.monotonic()) > HANG_S:
        report.hangs.append(
            f"spare sitl-fleet silent {probe.silence.check(time.monotonic()):.1f} s"
        )
    if monitor.longest_drain_s > HANG_S:
        report.hangs.append(f"GCS drain took {monitor.longest_drain_s:.1f} s")
    for k, modes in live.modes.items():  # GUIDED and armed throughout, as the agents keep it
        if modes - modes_before.get(k, set()):
            report.wrongly_accepted.append(
                f"vehicle {k} mode/armed {sorted(modes_before.get(k, set()))} -> {sorted(modes)}"
            )
    if live.worst_position_m > LINK_POSITION_TOLERANCE_M:
        report.wrongly_accepted.append(
            f"an agent published a position {live.worst_position_m:.2f} m off its vehicle's fix"
        )
    report.notes += [
        f"GCS monitor: {monitor.checked} messages out of its decoders checked; longest drain "
        f"{monitor.longest_drain_s * 1000:.0f} ms",
        f"flying vehicles: {sum(len(v) for v in params_after.values())} parameters read back; "
        f"agents' positions against their vehicles' fixes {live.compared} times, worst "
        f"{live.worst_position_m:.3f} m",
        f"longest silence: agents {max(s.longest for s in live.agents.values()):.2f} s, "
        f"vehicles {max(s.longest for s in live.vehicles.values()):.2f} s, spare fleet "
        f"{probe.silence.longest:.2f} s",
    ]
    for k, (_, refused) in sorted(monitor.refused_by.items()):
        top = sorted(refused.items(), key=lambda kv: -kv[1])
        report.notes.append(
            f"agent {k} refused on the bus {sum(refused.values())}: "
            + ", ".join(f"{r} {n}" for r, n in top[:8])
        )
    ignored = mav.vehicle_twin.ignored + sum((t.ignored for t in mav.link_twins.values()),
                                             Counter())  # fmt: skip
    report.notes.append(
        "passed signing, changed nothing (twins of the signed targets): "
        + ", ".join(f"{k} {n}" for k, n in ignored.most_common(6))
    )


def _estimate_wall_s(run: SwarmRun) -> float:
    """Wall seconds the flight still takes, roughly: the centroid's distance at cruise speed."""
    distance = run.centroid_distance(set(run.watch.positions))
    vehicle_s = distance / run.scenario.params.cruise_speed_mps
    return max(0.75 * vehicle_s / run.speedup, 5.0)


def _agent_log(text: str, k: int, report: Report, fuzzed: bool) -> None:
    if "Traceback" in text:
        report.crashes.append(f"agent {k} logged a traceback")
    if "callback failed" in text:
        report.crashes.append(f"agent {k}: a bus callback raised")
    if not fuzzed:
        return
    refused = re.findall(r"signing refused (.*) packet\(s\) in all on this link", text)
    if refused:
        report.notes.append(f"agent {k}'s link refused {refused[-1]}")
    # No decodable mission mutant is delivered: a changed mission here came through anyway.
    changed = text.count("changed beyond its obstacles in flight")
    if changed:
        report.wrongly_accepted.append(f"agent {k}: {changed} changed missions heard in flight")
    updates = text.count("obstacle map updated in flight")
    if updates:
        report.notes.append(
            f"agent {k}: {updates} obstacle-map update(s) in flight: the GCS's own repeats of "
            "the mission, sent until every agent had it (the same mission, taken as an update)"
        )


def _fleet_faults(fleet: FleetProcess, name: str, report: Report) -> None:
    faults = len(
        re.findall(r"vehicle \d+: [a-z ]+ failed|non-finite state|Traceback", fleet.stderr)
    )
    if faults:
        report.crashes.append(f"{name}: {faults} exceptions or resets logged")


# --- the table ---------------------------------------------------------------------------------


def _top(verdicts: Counter[str], prefix: str, n: int = 4) -> str:
    items = [(k[len(prefix) :], v) for k, v in verdicts.items() if k.startswith(prefix)]
    items.sort(key=lambda kv: -kv[1])
    return ", ".join(f"{k} {v}" for k, v in items[:n])


def print_report(report: Report, counts: tuple[int, int], seed: int, speedup: float) -> None:
    bus_total = sum(t.sent + t.withheld for t in report.bus.values())
    print(f"\nbus: {bus_total} mutants (seed {seed}), s1_n3 flying at --speedup {speedup:g}")
    print(f"{'kind':<8} {'made':>7} {'sent':>7} {'refused':>8} {'identical':>9} {'valid':>7} "
          f"{'withheld':>8} {'malformed':>9} {'crash':>5}  top refusal reasons")  # fmt: skip
    for kind, t in report.bus.items():
        v = t.verdicts
        print(
            f"{kind:<8} {t.sent + t.withheld:>7} {t.sent:>7} {v['refused']:>8} "
            f"{v['identical']:>9} {v['valid']:>7} {t.withheld:>8} {v['malformed']:>9} "
            f"{v['crash']:>5}  {_top(v, 'refused:')}"
        )
    sent = {k: t.sent for k, t in report.bus.items()}
    print("  made: mutants; sent: delivered; refused .. crash: the decoder's verdict in process;"
          " withheld: well-formed spoofs")  # fmt: skip
    print(f"  to the 3 agents (states, missions, commands): "
          f"{sent['state'] + sent['mission'] + sent['command']}; to the GCS monitor (states, "
          f"diags, vehicle models; missions and commands on its session too): "
          f"{sent['state'] + sent['diag'] + sent['vehicle']}")  # fmt: skip
    mav_total = sum(t.sent for t in report.mavlink.values())
    print(f"\nMAVLink: {mav_total} mutants (seed {seed})")
    for name, target in report.mavlink.items():
        verdicts = ", ".join(f"{k} {v}" for k, v in target.verdicts.most_common())
        print(f"  {name:<28} sent {target.sent:>7}  twin: {verdicts}")
    print("  twin verdicts: refused by signing; bad framing or CRC; ignored: decoded, nothing "
          "changed; changed: an addressed\n  command acted (the unsigned spare: its handlers); "
          "unknown message id; other_system: not the agent's vehicle")  # fmt: skip
    print()
    for note in report.notes:
        print("  " + note)
    f, b = report.flight, report.baseline
    print(f"\n{'flight':<10} {'arrived':<8} {'time s':>7} {'min sep m':>10} {'clearance m':>12} "
          f"{'tick p99 ms':>12} {'missed ticks':>12}")  # fmt: skip
    for label, row in (("baseline", b), ("fuzzed", f)):
        if row is None:
            continue
        time_s = "-" if row.time_s is None else f"{row.time_s:.1f}"
        print(f"{label:<10} {row.arrived!s:<8} {time_s:>7} {row.min_separation_m:>10.2f} "
              f"{row.min_clearance_m:>12.2f} {row.tick_p99_ms:>12.2f} "
              f"{row.missed_deadlines:>12}")  # fmt: skip
    print(f"  exit codes (fuzzed run): {f.exit_codes}")
    if report.sent_after_arrival:
        print(f"  {report.sent_after_arrival} inputs went after the arrival (swarm holding)")
    collisions = f.min_separation_m < report.collision_distance_m or f.min_clearance_m < 0.0
    unaffected = f.arrived and not collisions
    if b is not None and b.time_s is not None and f.time_s is not None:
        unaffected = unaffected and abs(f.time_s - b.time_s) <= 0.15 * b.time_s
    bad_exit = {k: c for k, c in f.exit_codes.items() if c not in (0, None)}
    print("\nbars")
    for label, items in (
        ("crashes", report.crashes + [f"{k} exit {c}" for k, c in bad_exit.items()]),
        ("hangs", report.hangs),
        ("wrongly accepted", report.wrongly_accepted),
    ):
        print(f"  {label:<18} {len(items):>3}  {'PASS' if not items else 'FAIL'}")
        for item in items[:10]:
            print(f"      {item}")
    print(f"  flight unaffected  {'yes' if unaffected else 'NO':>3}  "
          f"{'PASS' if unaffected else 'FAIL'} (arrived, no collision"
          f"{', time within 15 % of the baseline' if b is not None else ''})")  # fmt: skip
    print(f"\nwall {report.wall_s:.0f} s; bus {counts[0]}, MAVLink {counts[1]} asked")


def run_campaign(
    bus_count: int,
    mavlink_count: int,
    seed: int = 1,
    speedup: float = 1.0,
    baseline: bool = True,
    flight_seed: int = 1,
    to_arrival: bool = True,
    fuzz_for_s: float | None = None,
) -> Report:
    """The whole campaign (the benchmark's, and a small one for the tests)."""
    started = time.monotonic()
    report = Report()
    scenario = load_scenario(S1_N3)
    report.collision_distance_m = 2.0 * scenario.params.aircraft_radius_m
    # The agents' links log every refused burst; a campaign refuses many.
    logging.getLogger("agent.mavlink.link").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        pace: float | None = None
        if baseline:
            (Path(tmp) / "base").mkdir()
            report.baseline = fly(Path(tmp) / "base", scenario, flight_seed, speedup, report,
                                  None)  # fmt: skip
            pace = 0.8 * report.baseline.guiding_wall_s  # done before the arrival
        work = Path(tmp) / "fuzz"
        work.mkdir()
        report.flight = fly(
            work, scenario, flight_seed, speedup, report, (bus_count, mavlink_count), seed,
            pace, to_arrival, fuzz_for_s,
        )  # fmt: skip
    report.wall_s = time.monotonic() - started
    return report


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--count", type=int, default=100_000, help="bus mutants")
    p.add_argument("--mavlink-count", type=int, default=100_000, help="MAVLink mutants")
    p.add_argument("--seed", type=int, default=1, help="the mutants' seed")
    p.add_argument("--flight-seed", type=int, default=1, help="the scenario's seed")
    p.add_argument("--speedup", type=float, default=1.0, help="of the flight (and the SITL)")
    p.add_argument("--no-baseline", action="store_true", help="skip the unfuzzed flight")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    report = run_campaign(
        args.count, args.mavlink_count, args.seed, args.speedup, not args.no_baseline,
        args.flight_seed,
    )  # fmt: skip
    print_report(report, (args.count, args.mavlink_count), args.seed, args.speedup)


if __name__ == "__main__":
    main()
