"""The live ground station: fly a scenario with real `swarm-agent` processes against `sitl-fleet`
(or attached vehicles), watch every vehicle over MAVLink and every agent over the bus, record and
summarise the run.

The run goes in three steps. (1) Every watched vehicle's heartbeat (its system id, which its
agent is told), then the agents start. (2) The mission goes out on the bus, repeated until no
agent waits for it (a Zenoh put is not retained for late joiners), while every agent arms,
climbs and reports "ready". (3) The go, repeated until every agent reports "guiding"; t = 0 is
the go. The run's clock is the vehicles' own (GLOBAL_POSITION_INT time_boot_ms, of the vehicle
furthest ahead), so the recording and the summary line up with the in-process simulator's;
events before the go are recorded at negative times.

Attached vehicles given as udpout:HOST:PORT are watched over the GCS's own MAVLink link to that
port (the built-in SITL serves many clients on each vehicle's port). Any other connection
(udp:/udpin:, tcp:, serial) belongs to the agent alone, and the GCS watches that vehicle through
its agent's state on the bus: position, speed and heading, no mode or arming.

Ctrl-C and SIGTERM only request the abort; the loop acts on it at its next poll, so nothing
half-written is cut short, and every process is ended and the summary written before return.
"""

from __future__ import annotations

import contextlib
import math
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal, NamedTuple, Protocol, TextIO, cast

import numpy as np
import zenoh

from agent import frames, wire
from agent.bus import Bus, BusConfigError, BusSettings
from agent.guidance.saa import d_mean, swarm_topology
from agent.loop import MissionSpec
from agent.mavlink_link import autopilot_of, mode_label
from gcs.launch import GCS_SLOT, SwarmLauncher
from gcs.metrics import RunMetrics, pair_distances, pair_rows
from gcs.recorder import RunRecorder, SinkFactory, default_blueprint
from gcs.scenario import Scenario
from gcs.sim import PHYSICS_SUBSTEP_S, FloatArray, mission_geometry, run_summary
from gcs.trace import SwarmFrame
from sitl.mav import MavCodec, Message, dialect

Outcome = Literal["arrived", "aborted", "collision", "lost_vehicle", "timeout", "failed"]
"""How a run ended; "failed": the swarm could not be started (fleet or bus)."""

GCS_BUS_ID = 255
"""Bus id of the ground station's session: its MAVLink system id, outside the agents' ids
(1..wire.MAX_AGENT_ID = 250), so no agent's state is ever refused as the GCS's own."""
LINK_LOST_S = 3.0
"""Wall seconds without any message from a vehicle before it counts as lost (the run ends)."""
LINK_WARN_S = 1.0
"""Wall seconds of silence before a vehicle's link is warned about."""
STALE_AGENT_S = 1.0
"""Wall seconds without a state or diagnostics from an agent before it is warned about."""
LOW_SEPARATION = 2.0
"""Pairs closer than this many collision distances (two aircraft radii) are warned about..."""
SEPARATION_CLEAR = 1.1
"""...and the warning clears only 10 % beyond that, so a pair at the limit warns once."""
DIAG_FRESH_S = 1.0
"""Wall seconds a diag stays the agent's current one in the frames."""
MISSION_REPEAT_S = 1.0
GO_REPEAT_S = 0.5
GO_TIMEOUT_S = 20.0
"""Wall seconds for every agent to report guiding after the go."""
HELLO_EVERY_S = 2.0
"""GCS heartbeats keep the vehicles streaming to us."""
POSITION_RATE_HZ = 5.0
"""Position rate asked of a vehicle that sends the GCS none (one a guidance tick)."""
ABORT_CONFIRM_S = 5.0
STATUS_EVERY_S = 1.0
ALERT_CHECK_S = 0.1
"""Wall seconds between checks for silent links and stale agents."""
CONTACT_CHECK_MS = round(1000.0 * PHYSICS_SUBSTEP_S)
"""Vehicle milliseconds between contact checks at most: the in-process simulator's step."""
FRESH_DIAGS_MAX = 20_000
"""Diagnostics waiting for the recorder; beyond it the oldest go (nobody is taking them)."""
DIAG_RING_CAPACITY = 4096
"""Diagnostics waiting in Zenoh for the loop: 16 s of 50 agents at 5 Hz."""


@dataclass
class Vehicle:
    """What the GCS last heard from one vehicle (over MAVLink, or through its agent)."""

    xyz: tuple[float, float, float] | None = None
    speed: float = 0.0
    heading: float = 0.0
    time_boot_ms: int = 0
    mode: str = wire.UNKNOWN_MODE
    armed: bool = False
    heard_at: float = -math.inf
    position_at: float = -math.inf
    """When the last position came (wall clock)."""
    system_id: int | None = None
    """MAVLink system id, from the vehicle's first heartbeat."""
    via_bus: bool = False
    """Watched through its agent's state on the bus: no MAVLink link of the GCS's own."""


@dataclass
class DiagLog:
    """Agents' diagnostics from the bus (filled by `DiagFeed.drain`)."""

    latest: dict[int, tuple[wire.DiagMessage, float]] = field(default_factory=dict)
    solver_ms: list[float] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    slack_ticks: int = 0
    fallback_ticks: int = 0
    inaccurate_ticks: int = 0
    slack_by_id: Counter[int] = field(default_factory=Counter)
    fallback_by_id: Counter[int] = field(default_factory=Counter)
    fresh: deque[wire.DiagMessage] = field(default_factory=lambda: deque(maxlen=FRESH_DIAGS_MAX))
    """Every diag not yet recorded (`take_fresh`)."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, diag: wire.DiagMessage, now: float) -> None:
        with self.lock:
            self.latest[diag.id] = (diag, now)
            self.fresh.append(diag)
            if diag.status != "guiding":
                return
            self.solver_ms.append(diag.solver_ms)
            self.tick_ms.append(diag.tick_ms)
            self.slack_ticks += diag.slack_used
            self.fallback_ticks += diag.fallback
            self.inaccurate_ticks += diag.solver_status == "inaccurate"
            self.slack_by_id[diag.id] += diag.slack_used
            self.fallback_by_id[diag.id] += diag.fallback

    def take_fresh(self) -> list[wire.DiagMessage]:
        with self.lock:
            out = list(self.fresh)
            self.fresh.clear()
        return out


def diag_values(diag: wire.DiagMessage) -> dict[str, float]:
    """A diag as the recorder's series (`gcs.recorder.DIAG_SERIES`)."""
    return {
        "solve_ms": diag.solver_ms,
        "tick_ms": diag.tick_ms,
        "slack": float(diag.slack_used),
        "fallback": float(diag.fallback),
        "active_constraints": float(diag.active_constraints),
        "visible_neighbours": float(len(diag.visible_neighbours)),
        "missed_deadlines": float(diag.missed_deadlines),
    }


def mode_name(heartbeat: Message) -> str:
    """The flight mode a HEARTBEAT reports (see `mode_label`)."""
    return mode_label(autopilot_of(heartbeat), int(heartbeat.custom_mode))


class PacketHeader(NamedTuple):
    """The header fields of one MAVLink packet the watch reads without decoding it."""

    msg_id: int
    seq: int
    system: int
    size: int
    """Bytes of the whole packet (header, payload, checksum, signature)."""


def packet_header(data: bytes) -> PacketHeader | None:
    """The header of the MAVLink (v1 or v2) packet at the start of `data`, or None if it does
    not start with one. Nothing is checked beyond the framing: no checksum, no signature."""
    if len(data) >= 8 and data[0] == 0xFE:  # v1: STX LEN SEQ SYS COMP MSGID payload CRC
        return PacketHeader(data[5], data[2], data[3], data[1] + 8)
    if len(data) >= 12 and data[0] == 0xFD:
        # v2: STX LEN INCOMPAT COMPAT SEQ SYS COMP MSGID(3, little-endian) payload CRC [SIG]
        signed = data[2] & 0x01
        msg_id = data[7] | data[8] << 8 | data[9] << 16
        return PacketHeader(msg_id, data[4], data[5], data[1] + 12 + (13 if signed else 0))
    return None


DECODED_MESSAGES = frozenset(
    {dialect.MAVLINK_MSG_ID_HEARTBEAT, dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
)
"""What `MavlinkWatch` reads; any other message only says that the link is alive."""
_POLL_BATCH = 64
"""Datagrams read from one socket before the others get their turn."""


class MavlinkWatch:
    """One UDP socket per vehicle (system 255, component 190), all registered once on one
    selector. Only heartbeats and positions are decoded (`DECODED_MESSAGES`): a datagram of one
    other packet counts as link activity from its header alone, which at 50 vehicles saves most
    of the watch's CPU. `bus_watched` vehicles have no socket: their agents' states fill them
    (`apply_state`)."""

    def __init__(
        self,
        addresses: dict[int, tuple[str, int]],
        origin: frames.GeoPoint,
        *,
        bus_watched: Iterable[int] = (),
    ) -> None:
        self.origin = origin
        self.vehicles = {k: Vehicle() for k in addresses}
        self.vehicles.update({k: Vehicle(via_bus=True) for k in bus_watched})
        self.events: list[tuple[int, str]] = []
        """(id, text) of mode and arming changes since the last `take_events`."""
        self._links: dict[socket.socket, tuple[int, tuple[str, int], MavCodec]] = {}
        self._codecs: dict[int, MavCodec] = {}
        self._selector = selectors.DefaultSelector()
        for k, address in addresses.items():
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)  # each ready socket is read until it is empty
            self._codecs[k] = MavCodec(255, 190, None, time.time)
            self._links[sock] = (k, address, self._codecs[k])
            self._selector.register(sock, selectors.EVENT_READ, k)
        self._last_hello = -math.inf

    def close(self) -> None:
        self._selector.close()
        for sock in self._links:
            sock.close()

    def hello(self, now: float) -> None:
        """Every HELLO_EVERY_S: a GCS heartbeat to each vehicle, and a position stream request
        to a vehicle that is heard but sends none on this link (an autopilot whose stream rates
        are per link). Never asked otherwise: the built-in SITL's rates are per vehicle, and a
        request from the GCS would change its agent's telemetry too."""
        if now - self._last_hello < HELLO_EVERY_S:
            return
        self._last_hello = now
        heartbeat = dialect.MAVLink_heartbeat_message(
            dialect.MAV_TYPE_GCS, dialect.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
        )
        for sock, (k, address, codec) in self._links.items():
            v = self.vehicles[k]
            out = [heartbeat]
            if v.system_id is not None and now - v.position_at > 2.0 * HELLO_EVERY_S:
                out.append(
                    dialect.MAVLink_command_long_message(
                        v.system_id, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / POSITION_RATE_HZ,
                        0, 0, 0, 0, 0,
                    )
                )  # fmt: skip
            for msg in out:
                with contextlib.suppress(OSError):  # e.g. nobody there yet: the next hello retries
                    sock.sendto(codec.encode(msg), address)

    def poll(self, timeout_s: float, now: Callable[[], float]) -> bool:
        """Read what arrives within timeout_s (reading on while more comes, for at most about
        timeout_s more); True if any position changed."""
        moved = False
        if not self._links:  # every vehicle watched through the bus: the poll's pace is all
            time.sleep(timeout_s)
            return False
        events = self._selector.select(timeout_s)
        # Keep the loop's pace under a flood: what is left waits in the kernel for the next poll.
        deadline = time.monotonic() + timeout_s
        while events:
            t = now()
            for key, _ in events:
                sock = cast(socket.socket, key.fileobj)
                k = key.data
                for _ in range(_POLL_BATCH):
                    try:
                        data = sock.recv(4096)
                    except BlockingIOError:
                        break
                    except OSError:  # ICMP port unreachable from an earlier hello
                        continue
                    moved |= self.receive(k, data, t)
            if time.monotonic() > deadline:
                break
            events = self._selector.select(0.0)
        return moved

    def receive(self, k: int, data: bytes, now: float) -> bool:
        """One datagram from vehicle k's link; True if it moved the vehicle. A datagram of
        exactly one packet the watch does not read is not decoded (the built-in SITL sends one
        packet a datagram); anything else is, in full."""
        header = packet_header(data)
        v = self.vehicles[k]
        if (
            header is not None
            and header.size == len(data)
            and header.msg_id not in DECODED_MESSAGES
        ):
            if v.system_id is not None and header.system == v.system_id:
                v.heard_at = now  # as _apply: only the vehicle's own messages count
            return False
        moved = False
        for msg in self._codecs[k].decode(data).messages:
            moved |= self._apply(v, k, msg, now)
        return moved

    def _apply(self, v: Vehicle, k: int, msg: Message, now: float) -> bool:
        kind = msg.get_type()
        source = int(msg.get_srcSystem())
        if v.system_id is None:
            # The vehicle is whoever first sends an autopilot's heartbeat on this link.
            if kind != "HEARTBEAT" or int(msg.type) == dialect.MAV_TYPE_GCS:
                return False
            if int(msg.autopilot) == dialect.MAV_AUTOPILOT_INVALID:
                return False
            v.system_id = source
        elif source != v.system_id:
            return False  # another system on the same link (a GCS, a companion computer)
        v.heard_at = now
        if kind == "HEARTBEAT":
            armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            self._set_mode(v, k, mode_name(msg), armed)
        elif kind == "GLOBAL_POSITION_INT":
            point = frames.GeoPoint(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            v.xyz = frames.geodetic_to_enu(point, self.origin)
            v_north, v_east = msg.vx * 0.01, msg.vy * 0.01
            v.speed = math.hypot(v_east, v_north)
            if v.speed > 0.5 or msg.hdg == 65535:
                v.heading = math.atan2(v_north, v_east)
            else:  # hovering: the velocity's direction is noise, the yaw is not
                v.heading = frames.yaw_to_psi(math.radians(msg.hdg * 0.01))
            v.time_boot_ms = int(msg.time_boot_ms)
            v.position_at = now
            return True
        return False

    def _set_mode(self, v: Vehicle, k: int, mode: str, armed: bool) -> None:
        if mode != v.mode:
            self.events.append((k, f"mode {v.mode} -> {mode}"))
        if armed != v.armed:
            self.events.append((k, "armed" if armed else "disarmed"))
        v.mode, v.armed = mode, armed

    def apply_state(self, state: wire.StateMessage, now: float) -> bool:
        """An agent's state, for a vehicle watched through the bus; True if it moved it."""
        v = self.vehicles.get(state.id)
        if v is None or not v.via_bus or state.status == "failsafe_telemetry":
            return False  # not bus-watched, or the agent's own link is down: a stale position
        if state.mode != wire.UNKNOWN_MODE:  # the agent has heard its vehicle's heartbeat
            self._set_mode(v, state.id, state.mode, state.armed)
        v.heard_at = now
        v.xyz = (state.x, state.y, state.alt_m - self.origin.alt_m)
        v.speed, v.heading, v.time_boot_ms = state.speed, state.heading, state.time_boot_ms
        return True

    def system_ids(self) -> dict[int, int]:
        """The MAVLink system id of every vehicle heard on its own link, by agent id."""
        return {k: v.system_id for k, v in self.vehicles.items() if v.system_id is not None}

    def take_events(self) -> list[tuple[int, str]]:
        out, self.events = self.events, []
        return out


@dataclass
class Alerts:
    """Conditions warned about once when they start, and noted once when they clear."""

    active: set[str] = field(default_factory=set)

    def update(self, key: str, on: bool) -> bool | None:
        """True when `key` just started, False when it just cleared, None if unchanged."""
        if on == (key in self.active):
            return None
        if on:
            self.active.add(key)
        else:
            self.active.discard(key)
        return on


@dataclass
class StopRequest:
    """Set by the SIGINT/SIGTERM handler; the loop acts on it at its next poll."""

    reason: str | None = None


class _StopError(Exception):
    """Raised by the loop, at a poll, when a stop was requested."""


class _StartError(Exception):
    """The fleet or the bus session could not be started."""


class AgentProcesses(Protocol):
    """What a run needs of whoever started its agents: `gcs.launch.SwarmLauncher`, or a
    benchmark's stand-in for agents that are no processes."""

    @property
    def swarm(self) -> str: ...

    @property
    def agents(self) -> Mapping[int, subprocess.Popen[bytes]]: ...

    def start_agents(self, target_systems: dict[int, int] | None = None) -> None: ...

    def exited(self) -> list[int]:
        """Agents that exited on their own."""
        ...


@dataclass
class LiveRun:
    """The loop's state, so the phases and the ending share it."""

    scenario: Scenario
    launcher: AgentProcesses
    bus: Bus
    watch: MavlinkWatch
    diags: DiagLog
    recorder: RunRecorder
    status_out: TextIO | None
    metrics: RunMetrics
    status: dict[int, str] = field(default_factory=dict)
    t0_ms: int | None = None
    time_s: float = 0.0
    ticks: int = 0
    skipped_ticks: int = 0
    """Ticks of the vehicles' clock that got no frame (a poll spanned several)."""
    arrived_at: float | None = None
    started_wall: float = 0.0
    reason: str = ""
    stop: StopRequest = field(default_factory=StopRequest)
    diag_feed: DiagFeed | None = None
    """Where `diags` is filled from at each pump (None: filled by whoever made the run)."""
    ending: bool = False
    """Set once the run's outcome is decided: polls no longer act on a stop request."""
    agent_heard: dict[int, float] = field(default_factory=dict)
    """Wall time each agent's state was last heard."""
    alerts: Alerts = field(default_factory=Alerts)
    last_frame: SwarmFrame | None = None
    _close_pairs: set[int] = field(default_factory=set)
    """Pairs (their index in `pair_rows`) under the low-separation warning."""
    _observed_ms: int | None = None
    """Vehicle time of the last contact check (`observe`)."""
    _unobserved: bool = False
    """Whether a position changed since."""
    _last_alerts: float = -math.inf
    _pending: list[tuple[int, str, int | None, str]] = field(default_factory=list)
    """Events before t = 0: (vehicle time ms, text, agent id, level), recorded at the go."""
    _last_print: float = -math.inf

    @property
    def ids(self) -> list[int]:
        return sorted(self.watch.vehicles)

    def pump(self, timeout_s: float = 0.05) -> bool:
        if self.stop.reason is not None and not self.ending:
            raise _StopError(self.stop.reason)
        now = time.monotonic()
        self.watch.hello(now)
        moved = self.watch.poll(timeout_s, time.monotonic)
        for state, heard in self.bus.take_states():
            self.agent_heard[state.id] = heard
            moved |= self.watch.apply_state(state, heard)
            if self.status.get(state.id) != state.status:
                self.event(f"agent status {state.status}", state.id)
            self.status[state.id] = state.status
        for k, text in self.watch.take_events():
            self.event(text, k)
        if self.diag_feed is not None:
            self.diag_feed.drain()
        self._record_diags()
        self._check_alerts(time.monotonic())
        self._print_status(now)
        return moved

    def observe(self, positions: FloatArray, moved: bool, *, tick: bool = False) -> None:
        """Contact checks (the metrics' separation and clearance, the low-separation warnings)
        of the positions now, if any changed since the last check: at most every
        CONTACT_CHECK_MS of vehicle time, as the in-process simulator checks at each physics
        sub-step (50 vehicles' positions come much more often), and at a tick always, so what a
        frame records the metrics have seen (t = 0 included)."""
        self._unobserved |= moved
        now_ms = self.vehicle_time_ms()
        if self._observed_ms is not None:
            if not self._unobserved:
                return
            if not tick and now_ms - self._observed_ms < CONTACT_CHECK_MS:
                return
        self._observed_ms, self._unobserved = now_ms, False
        self.metrics.observe_positions(positions, self.scenario.obstacle_array)
        self._check_separation(positions)

    def clock_s(self) -> float:
        """Run time now (vehicle seconds since the go); 0 before it."""
        return 0.0 if self.t0_ms is None else (self.vehicle_time_ms() - self.t0_ms) / 1000.0

    def stamp(self) -> str:
        return "preflight" if self.t0_ms is None else f"t={self.clock_s():.1f}s"

    def event(self, text: str, agent_id: int | None = None, level: str = "INFO") -> None:
        if self.t0_ms is None:  # t = 0 is not known yet: placed on sim_time at the go
            self._pending.append((self.vehicle_time_ms(), text, agent_id, level))
            return
        self.recorder.log_event(self.clock_s(), text, level=level, agent_id=agent_id)

    def start_clock(self) -> None:
        """t = 0 now: the events so far go on sim_time at their (negative) times."""
        self.t0_ms = self.vehicle_time_ms()
        self.started_wall = time.monotonic()
        pending, self._pending = self._pending, []
        for stamp_ms, text, agent_id, level in pending:
            self.recorder.log_event(
                (stamp_ms - self.t0_ms) / 1000.0, text, level=level, agent_id=agent_id
            )

    def say(self, line: str) -> None:
        if self.status_out is not None:
            print(line, file=self.status_out, flush=True)

    def lost(self) -> str | None:
        """Why a vehicle counts as lost (link silent or agent exited), or None."""
        now = time.monotonic()
        for k, v in self.watch.vehicles.items():
            if v.heard_at > -math.inf and now - v.heard_at > LINK_LOST_S:
                what = "no position from its agent" if v.via_bus else "no MAVLink"
                return f"vehicle {k}: {what} for {now - v.heard_at:.1f} s"
        for k in self.launcher.exited():
            return f"agent {k} exited with code {self.launcher.agents[k].returncode}"
        return None

    def describe_agents(self) -> str:
        return ", ".join(f"{k} {self.status.get(k, 'not heard')}" for k in self.ids)

    def positions(self) -> FloatArray | None:
        xyz = [self.watch.vehicles[k].xyz for k in self.ids]
        if any(p is None for p in xyz):
            return None
        return np.array([p[:2] for p in xyz if p is not None])

    def vehicle_time_ms(self) -> int:
        return max(v.time_boot_ms for v in self.watch.vehicles.values())

    def frame(self, positions: FloatArray) -> SwarmFrame:
        n, n_p = len(self.ids), self.scenario.params.horizon_steps
        obstacles = self.scenario.obstacle_array
        topology = swarm_topology(positions, obstacles)
        predicted = np.full((n, n_p, 2), np.nan)
        solve_ms = np.full(n, np.nan)
        slack = np.zeros(n, dtype=bool)
        fallback = np.zeros(n, dtype=bool)
        command = np.full((n, 2), np.nan)
        now = time.monotonic()
        with self.diags.lock:
            latest = dict(self.diags.latest)
        for row, k in enumerate(self.ids):
            if k not in latest or now - latest[k][1] > DIAG_FRESH_S:
                continue  # no current diag: NaN rather than a stale solution
            diag = latest[k][0]
            path = np.array(diag.predicted, dtype=np.float64).reshape(-1, 2)[:n_p]
            predicted[row, : path.shape[0]] = path
            solve_ms[row] = diag.solver_ms
            slack[row], fallback[row] = diag.slack_used, diag.fallback
            if diag.status == "guiding":  # otherwise no command was flown this tick
                command[row] = diag.command
        vehicles = [self.watch.vehicles[k] for k in self.ids]
        headings = np.array([v.heading for v in vehicles])
        swarm_d_mean = d_mean(positions, topology)
        self.metrics.observe_tick(
            self.time_s,
            positions,
            headings,
            topology.arcs[topology.visible],
            topology.n_subswarms,
            swarm_d_mean,
        )
        self.last_frame = SwarmFrame(
            time_s=self.time_s,
            positions=positions,
            speeds=np.array([v.speed for v in vehicles]),
            headings=headings,
            u_speed=command[:, 0],  # each agent's latest (u_V, u_psi), from its diag
            u_heading=command[:, 1],
            arcs=topology.arcs,
            arc_visible=topology.visible,
            subswarm=topology.subswarm,
            predicted=predicted,
            solve_ms=solve_ms,
            slack_used=slack,
            fallback=fallback,
            d_mean_m=swarm_d_mean,
        )
        return self.last_frame

    def _record_diags(self) -> None:
        fresh = self.diags.take_fresh()
        if self.t0_ms is None:
            return  # only the flight's diagnostics are series on sim_time
        for diag in fresh:
            t = (diag.time_boot_ms - self.t0_ms) / 1000.0
            if t >= 0.0:
                self.recorder.log_diag(t, diag.id, diag_values(diag))

    def _alert(self, key: str, on: bool, agent_id: int, started: str, cleared: str) -> None:
        change = self.alerts.update(key, on)
        if change is None:
            return
        text = started if change else cleared
        self.event(text, agent_id, level="WARN" if change else "INFO")
        self.say(f"{'WARN' if change else 'ok  '} {self.stamp()} vehicle {agent_id}: {text}")

    def _check_alerts(self, now: float) -> None:
        """Link and agent silence, every ALERT_CHECK_S (they are timed in whole seconds)."""
        if now - self._last_alerts < ALERT_CHECK_S:
            return
        self._last_alerts = now
        with self.diags.lock:
            diag_heard = {k: heard for k, (_, heard) in self.diags.latest.items()}
        for k, v in self.watch.vehicles.items():
            silent = v.heard_at > -math.inf and now - v.heard_at > LINK_WARN_S
            what = "position from its agent" if v.via_bus else "MAVLink"
            self._alert(
                f"link {k}", silent, k, f"link lost: no {what} for over {LINK_WARN_S:g} s",
                "link back",
            )  # fmt: skip
            heard = max(self.agent_heard.get(k, -math.inf), diag_heard.get(k, -math.inf))
            stale = heard > -math.inf and now - heard > STALE_AGENT_S
            self._alert(
                f"agent {k}", stale, k,
                f"agent stale: no state or diagnostics for over {STALE_AGENT_S:g} s",
                "agent heard again",
            )  # fmt: skip

    def _check_separation(self, positions: FloatArray) -> None:
        """Pairs closer than LOW_SEPARATION collision distances, warned once (after the go:
        before it the vehicles may sit close on the ground)."""
        if len(self.ids) < 2:
            return
        distance = pair_distances(positions)
        rows_i, rows_j = pair_rows(len(self.ids))
        limit = LOW_SEPARATION * 2.0 * self.metrics.aircraft_radius
        close = set(np.flatnonzero(distance < limit).tolist())
        still = {p for p in self._close_pairs if distance[p] < SEPARATION_CLEAR * limit}
        pairs = close | still
        for p in sorted(pairs ^ self._close_pairs):  # only the pairs that changed
            i, j, d = self.ids[rows_i[p]], self.ids[rows_j[p]], float(distance[p])
            self._alert(
                f"separation {i} {j}", p in pairs, i,
                f"low separation: {d:.2f} m from vehicle {j} (warned below {limit:g} m, "
                "twice the collision distance)",
                f"separation from vehicle {j} back to {d:.2f} m",
            )  # fmt: skip
        self._close_pairs = pairs

    def _print_status(self, now: float) -> None:
        if self.status_out is None or now - self._last_print < STATUS_EVERY_S:
            return
        self._last_print = now
        self.say(self.status_table(now))

    def status_table(self, now: float) -> str:
        """A plain-text status block: one summary line, one row per vehicle."""
        ids = self.ids
        n = len(ids)
        count = Counter(self.status.get(k) for k in ids)
        f = self.last_frame
        if self.t0_ms is None:
            head = f"preflight  ready {count['ready']}/{n}  guiding {count['guiding']}/{n}"
        else:
            head = f"t={self.clock_s():7.1f}s  guiding {count['guiding']}/{n}"
            head += f"  arrived {count['arrived']}/{n}"
            if f is not None:
                labels = np.unique(f.subswarm).size
                head += f"  d_mean {f.d_mean_m:.1f} m  sub-swarms {labels}"
            if math.isfinite(self.metrics.min_separation_m):
                head += f"  min separation {self.metrics.min_separation_m:.1f} m"
        with self.diags.lock:
            latest = dict(self.diags.latest)
            slack, fallback = Counter(self.diags.slack_by_id), Counter(self.diags.fallback_by_id)
        lines = [
            head,
            f"{'id':>4} {'sys':>4} {'mode':<9} {'armed':<5} {'link':>6} {'agent':<18} "
            f"{'x [m]':>8} {'y [m]':>8} {'alt':>6} {'V':>5} {'nbrs':>4} {'sub':>3} "
            f"{'solve ms':>8} {'slack':>5} {'fallback':>8}",
        ]
        for row, k in enumerate(ids):
            v = self.watch.vehicles[k]
            link = "-" if v.heard_at == -math.inf else f"{max(now - v.heard_at, 0.0):.1f}s"
            x, y, alt = ("-", "-", "-") if v.xyz is None else (f"{c:.1f}" for c in v.xyz)
            diag = latest.get(k)
            fresh = diag is not None and now - diag[1] <= DIAG_FRESH_S
            nbrs = str(len(diag[0].visible_neighbours)) if diag is not None and fresh else "-"
            solve = f"{diag[0].solver_ms:.2f}" if diag is not None and fresh else "-"
            sub = str(int(f.subswarm[row])) if f is not None and row < f.subswarm.size else "-"
            if v.mode == wire.UNKNOWN_MODE:  # no heartbeat yet (bus-watched: no report yet)
                mode, armed = v.mode, "-"
            else:
                mode, armed = v.mode, "yes" if v.armed else "no"
            system = "-" if v.system_id is None else str(v.system_id)
            lines.append(
                f"{k:>4} {system:>4} {mode:<9} {armed:<5} {link:>6} "
                f"{self.status.get(k, '-'):<18} {x:>8} {y:>8} {alt:>6} {v.speed:>5.1f} "
                f"{nbrs:>4} {sub:>3} {solve:>8} {slack[k]:>5} {fallback[k]:>8}"
            )
        return "\n".join(lines)


def run_live(
    scenario: Scenario,
    seed: int,
    out_dir: Path,
    speedup: float,
    *,
    status_out: TextIO | None = sys.stdout,
    preflight_timeout_s: float = 120.0,
    attach: Sequence[str] = (),
    autopilot: str = "ardupilot",
    extra_sinks: SinkFactory | None = None,
    finish: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Fly one live run; returns its summary (the `swarm-gcs sim` row plus `outcome`,
    `reason` and `recording`). Ends every child process before returning, on any exit.

    attach: one MAVLink connection per vehicle (no fleet is started); extra_sinks: a live viewer
    besides DIR/run.rrd; finish: called with the summary before the signal handlers are
    restored, so what it writes cannot be cut short by a second Ctrl-C or SIGTERM."""
    out_dir.mkdir(parents=True, exist_ok=True)
    swarm = f"live-{uuid.uuid4().hex[:8]}"  # a fresh key space: no stray swarm can join in
    mission = wire.encode_mission(MissionSpec.from_scenario(scenario).to_wire())
    stop = StopRequest()
    diags = DiagLog()
    metrics = RunMetrics(aircraft_radius=scenario.params.aircraft_radius_m)
    run: LiveRun | None = None
    outcome: Outcome = "aborted"
    reason = ""
    with _stop_on_signals(stop):
        with contextlib.ExitStack() as stack:
            recorder = stack.enter_context(
                live_recorder(out_dir / "run.rrd", f"{scenario.name}_seed{seed}_live", extra_sinks)
            )
            recorder.log_mission(mission_geometry(scenario))
            try:
                try:
                    launcher, bus, watch, feed = _start(
                        stack, scenario, seed, out_dir, speedup, swarm, attach, diags, autopilot
                    )
                except (RuntimeError, OSError, BusConfigError) as exc:
                    raise _StartError(f"could not start the swarm: {exc}") from exc
                run = LiveRun(
                    scenario, launcher, bus, watch, diags, recorder, status_out, metrics,
                    stop=stop, diag_feed=feed,
                )  # fmt: skip
                outcome = _fly(run, mission, preflight_timeout_s)
                reason = run.reason
            except _StopError as exc:
                outcome, reason = "aborted", str(exc)
            except _StartError as exc:
                outcome, reason = "failed", str(exc)
            if run is None and stop.reason is not None:  # stopped before the loop began
                outcome, reason = "aborted", stop.reason
            if metrics.collided_pairs or metrics.obstacle_hits:
                outcome = "collision"  # the most important fact about a run, whatever ended it
                reason = f"{_collisions(metrics)}; the run then ended: {reason}"
            if run is not None:
                run.reason = reason
                _end(run, outcome)
            else:
                recorder.log_event(0.0, f"mission ended: {outcome} ({reason})", level="WARN")
        # Every child is ended and the recording closed.
        summary = _summary(scenario, seed, speedup, run, diags, metrics, outcome, reason)
        if finish is not None:
            finish(summary)
    return summary


def live_recorder(
    path: Path, name: str, extra_sinks: SinkFactory | None = None, **options: Any
) -> RunRecorder:
    """The recorder of a live run: small batches for live viewing; a batch the recorder's
    thread is too far behind to take is dropped (counted, and said in an event) rather than
    stall the watch. `options` go to RunRecorder (a benchmark's what-ifs)."""
    return RunRecorder(
        path, name=name, extra_sinks=extra_sinks, blueprint=default_blueprint(live=True),
        batch_frames=5, drop_when_behind=True, **options,
    )  # fmt: skip


class DiagFeed:
    """Every agent's diagnostics, waiting in a Zenoh ring until `drain` decodes them into a
    DiagLog on the caller's thread. A Python callback would run on Zenoh's receiving thread and
    contend for the GIL with the watch loop; under load Zenoh then drops samples. The ring
    (Rust, no GIL) holds DIAG_RING_CAPACITY, seconds of 50 agents' diagnostics."""

    def __init__(self, bus: Bus, swarm: str, diags: DiagLog) -> None:
        self.diags = diags
        self._sub = bus.session.declare_subscriber(
            wire.all_diags_key(swarm), zenoh.handlers.RingChannel(DIAG_RING_CAPACITY)
        )

    def drain(self) -> None:
        """Decode what waits, at most a ring's worth: a flood cannot hold the watch loop here."""
        now = time.monotonic()
        for _ in range(DIAG_RING_CAPACITY):
            sample = self._sub.try_recv()
            if sample is None:
                return
            # Monitoring only: a malformed diag is dropped (the agents' filters count theirs).
            with contextlib.suppress(wire.WireError):
                self.diags.add(wire.decode_diag(sample.payload.to_bytes()), now)

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


def _start(
    stack: contextlib.ExitStack,
    scenario: Scenario,
    seed: int,
    out_dir: Path,
    speedup: float,
    swarm: str,
    attach: Sequence[str],
    diags: DiagLog,
    autopilot: str = "ardupilot",
) -> tuple[SwarmLauncher, Bus, MavlinkWatch, DiagFeed]:
    """The fleet (unless attached), the GCS's bus session, its feed of the agents'
    diagnostics (into `diags`) and its MAVLink watch, each registered on `stack` to be ended.
    The agents start later, once their vehicles are heard."""
    launcher = stack.enter_context(
        SwarmLauncher(
            out_dir, swarm, scenario, speedup, seed, agent_args=("--abort-action", "hold"),
            attach=attach, fleet_args=("--autopilot", autopilot),
        )
    )  # fmt: skip
    if not attach:
        launcher.start_fleet()
    bus = stack.enter_context(
        Bus(
            BusSettings(listen=(launcher.endpoint(GCS_SLOT),)),
            swarm,
            GCS_BUS_ID,
            time.monotonic,
            3.0,
        )
    )

    feed = DiagFeed(bus, swarm, diags)
    stack.callback(feed.close)
    addresses = launcher.addresses
    bus_watched = [k for k in range(1, launcher.n + 1) if k not in addresses]
    watch = MavlinkWatch(addresses, launcher.origin, bus_watched=bus_watched)
    stack.callback(watch.close)
    return launcher, bus, watch, feed


def _fly(run: LiveRun, mission: bytes, preflight_timeout_s: float) -> Outcome:
    """Preflight (heartbeats, agents started, mission out, every agent ready), then the go and
    the watched flight."""
    outcome = _preflight(run, mission, preflight_timeout_s)
    return outcome if outcome is not None else _flight(run)


def _preflight(run: LiveRun, mission: bytes, timeout_s: float) -> Outcome | None:
    """Until every agent is ready and every vehicle's position known; an outcome if the run
    ends before (a vehicle lost, or the time is up)."""
    deadline = time.monotonic() + timeout_s

    def ended(waiting_for: str) -> Outcome | None:
        if (why := run.lost()) is not None:
            run.reason = why
            return "lost_vehicle"
        if time.monotonic() > deadline:
            run.reason = f"preflight not done in {timeout_s:.0f} s: {waiting_for}"
            return "timeout"
        return None

    vehicles = run.watch.vehicles
    while silent := [k for k, v in vehicles.items() if not v.via_bus and v.system_id is None]:
        if (outcome := ended(f"no heartbeat from vehicle(s) {silent}")) is not None:
            return outcome
        run.pump()
    run.launcher.start_agents(run.watch.system_ids())
    run.event("agents started")
    last_mission = -math.inf
    early: set[int] = set()
    while True:
        ready = all(run.status.get(k) in ("ready", "guiding") for k in run.ids)
        if ready and run.positions() is not None:
            return None
        now = time.monotonic()
        waiting = any(run.status.get(k) in (None, "waiting_mission") for k in run.ids)
        if waiting and now - last_mission >= MISSION_REPEAT_S:
            last_mission = now
            run.bus.put_raw(wire.mission_key(run.launcher.swarm), mission)
        for k in run.ids:
            if run.status.get(k) == "guiding" and k not in early:
                early.add(k)
                run.event("started guiding before the go", k, level="WARN")
        if (outcome := ended(run.describe_agents())) is not None:
            return outcome
        run.pump()


def _flight(run: LiveRun) -> Outcome:
    """The go (t = 0), repeated until every agent guides, and the watched flight."""
    run.start_clock()
    run.event("go: every agent ready, t = 0")
    go = wire.encode_command(wire.CommandMessage("go"))
    go_deadline = time.monotonic() + GO_TIMEOUT_S
    last_go = -math.inf
    all_guiding = False
    while True:
        now = time.monotonic()
        if not all_guiding:
            if all(run.status.get(k) in ("guiding", "arrived") for k in run.ids):
                all_guiding = True
                run.event("every agent guiding")
            elif now > go_deadline:
                run.reason = f"not every agent guiding {GO_TIMEOUT_S:.0f} s after the go: " + (
                    run.describe_agents()
                )
                return "timeout"
            elif now - last_go >= GO_REPEAT_S:
                last_go = now
                run.bus.put_raw(wire.command_key(run.launcher.swarm), go)
        if (outcome := flight_step(run)) is not None:
            return outcome


def flight_step(run: LiveRun) -> Outcome | None:
    """One pass of the watched flight, after the go: poll the links and the bus, check for
    contacts, and on each tick of the vehicles' clock record a frame and test for arrival and
    the time limit. The outcome once the run is over (why in `run.reason`), else None. The
    flight loop and the GCS benchmark both run on it."""
    assert run.t0_ms is not None
    moved = run.pump()
    positions = run.positions()
    assert positions is not None  # every vehicle's position was known before the go
    # Between ticks too (every CONTACT_CHECK_MS): no contact slips by between frames.
    run.observe(positions, moved)
    if (why := run.lost()) is not None:
        run.reason = why
        return "lost_vehicle"
    # Tick on the vehicles' clock; a poll that spans several periods yields one frame.
    dt = run.scenario.params.sample_period_s
    tick = math.floor((run.vehicle_time_ms() - run.t0_ms) / 1000.0 / dt + 1e-9)
    if tick < run.ticks:
        return None
    run.skipped_ticks += tick - run.ticks
    run.time_s = tick * dt
    run.ticks = tick + 1
    run.observe(positions, moved, tick=True)
    run.recorder.log_frame(run.frame(positions))
    radius = run.scenario.arrival_radius_m
    if np.linalg.norm(positions.mean(axis=0) - run.scenario.target_array) <= radius:
        run.arrived_at = run.time_s
        run.reason = f"centroid within {radius:.0f} m of the target"
        return "arrived"
    if run.time_s >= run.scenario.duration_s:
        run.reason = f"duration {run.scenario.duration_s:.0f} s reached"
        return "timeout"
    return None


def _end(run: LiveRun, outcome: Outcome) -> None:
    """Record and say how the run ended, then end the flight: "hold" after an arrival, "abort"
    otherwise (the agents' abort action: hold for the vehicles this GCS started), and wait a
    bounded time for the agents to say so; the launcher then ends every process. An agent that
    never heard it still holds: SIGTERM makes a flying agent leave its vehicle holding."""
    run.ending = True
    if run.t0_ms is None:  # ended before the go: its events still go on sim_time
        run.start_clock()
    level = "INFO" if outcome == "arrived" else "WARN"
    run.event(f"mission ended: {outcome} ({run.reason})", level=level)
    run.say(f"{run.stamp()} mission ended: {outcome} ({run.reason}); holding every vehicle")
    command = wire.CommandMessage("hold" if outcome == "arrived" else "abort")
    run.bus.put_raw(wire.command_key(run.launcher.swarm), wire.encode_command(command))
    deadline = time.monotonic() + ABORT_CONFIRM_S
    flying = ("guiding", "arrived", "ready")
    while time.monotonic() < deadline and any(run.status.get(k) in flying for k in run.ids):
        run.pump()


def _collisions(metrics: RunMetrics) -> str:
    parts = []
    if metrics.collided_pairs:
        parts.append(f"{len(metrics.collided_pairs)} vehicle pair(s) in contact")
    if metrics.obstacle_hits:
        parts.append(f"{len(metrics.obstacle_hits)} obstacle contact(s)")
    return ", ".join(parts)


def _summary(
    scenario: Scenario,
    seed: int,
    speedup: float,
    run: LiveRun | None,
    diags: DiagLog,
    metrics: RunMetrics,
    outcome: Outcome,
    reason: str,
) -> dict[str, Any]:
    started = run is not None and run.started_wall > 0.0
    wall = time.monotonic() - run.started_wall if run is not None and started else 0.0
    sim_time = run.time_s if run is not None else 0.0
    with diags.lock:
        summary = run_summary(
            scenario,
            seed,
            metrics,
            sim_time_s=sim_time,
            wall_time_s=wall,
            arrived_at_s=run.arrived_at if run is not None else None,
            qp_slack_ticks=diags.slack_ticks,
            fallback_ticks=diags.fallback_ticks,
            qp_inaccurate_ticks=diags.inaccurate_ticks,
            solver_ms=list(diags.solver_ms),
            tick_ms=list(diags.tick_ms),
        )
    summary["real_time_factor"] = sim_time / max(wall, 1e-9)
    summary.update(outcome=outcome, reason=reason, recording="run.rrd", speedup=speedup)
    return summary


@contextlib.contextmanager
def _stop_on_signals(stop: StopRequest) -> Iterator[None]:
    """SIGINT and SIGTERM request the abort while inside; the first one says why, later ones
    change nothing (the ending is bounded). Signal handlers belong to the main thread:
    elsewhere, nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        if stop.reason is None:
            ctrl_c = signum == signal.SIGINT
            stop.reason = "interrupted by the user (Ctrl-C)" if ctrl_c else "terminated (SIGTERM)"

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
