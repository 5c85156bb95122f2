"""One agent process's configuration, its running counts and its pacing: what `agent.cli`
validates and `agent.loop.Agent` flies by."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from agent.bus import BusSettings, wire
from agent.mavlink.codec import SigningConfig
from agent.mission import MissionSpec
from agent.peers import PEER_DROP_S, PEER_STALE_S, PeerClock

DEFAULT_DIAG_HZ = 1.0
"""Diagnostics on the bus per second of vehicle time. Each carries every tick since the
previous one (`wire.encode_diags`), so the rate only sets how late the GCS hears them and how
often it gets the predicted points: 1 Hz costs an agent about 0.35 kB/s of its link."""


@dataclass(frozen=True)
class AgentConfig:
    """One agent process, validated by the CLI."""

    agent_id: int
    connection: str
    mission: MissionSpec | None
    """None: wait for the mission the GCS publishes on the bus."""
    swarm: str = "default"
    bus: BusSettings = field(default_factory=BusSettings)
    target_system: int | None = None
    """The vehicle's MAVLink system id; None: the agent id."""
    baud: int = 115200
    abort_action: wire.AbortAction = "hold"
    telemetry_timeout_s: float = 1.0
    """Wall seconds without a position fix after which the agent stops commanding."""
    peer_stale_s: float = PEER_STALE_S
    """Vehicle seconds after which a silent peer is only a prediction."""
    peer_drop_s: float = PEER_DROP_S
    """Vehicle seconds after which a silent peer leaves the mesh (a static threat a while)."""
    peer_clock: PeerClock = "own"
    """Whether the peers' vehicle clocks are this vehicle's ("shared": one SITL process, or
    synchronised autopilots), so a state's age is known whole; "own": each booted at its own
    time, and only the delay beyond the least seen from a peer is known."""
    stream_rate_hz: float = 20.0
    heartbeat_timeout_s: float = 30.0
    preflight_timeout_s: float = 180.0
    """Wall seconds for the whole preflight (an ArduPilot EKF can take a minute)."""
    velocity_lag_s: float | None = None
    """Time constant of this vehicle's velocity loop, for the MPC's model (replaces the
    mission's `velocity_lag_s`); None: the mission's value."""
    actuation_delay_s: float | None = None
    """Delay from a state measured to its setpoint acting, which the MPC predicts over
    (replaces the mission's `actuation_delay_s`); None: the mission's value."""
    mission_timeout_s: float = math.inf
    """Wall seconds to wait for a mission on the bus."""
    vehicle_model: Literal["read", "mission"] = "read"
    """read: the guidance models the vehicle's velocity loop from its autopilot's parameters
    (stock ArduCopter's when they cannot be read); mission: as the mission's parameters say."""
    wait_go: bool = False
    """After preflight, hold at altitude (status ready) until the GCS's go command."""
    signing: SigningConfig | None = None
    """MAVLink 2 signing of the autopilot link (`--signing-key`); None: unsigned."""
    diag_hz: float = DEFAULT_DIAG_HZ
    """Diagnostics published per second of vehicle time, each with the ticks since the last;
    at or above the tick rate one per tick, each with its predicted points."""

    @property
    def vehicle_id(self) -> int:
        return self.agent_id if self.target_system is None else self.target_system


@dataclass
class Stats:
    ticks: int = 0
    missed_deadlines: int = 0
    tick_ms: list[float] = field(default_factory=list)
    """Telemetry received -> setpoint sent, per tick, ms."""
    compute_ms: list[float] = field(default_factory=list)
    """Tick start -> setpoint sent (the guidance itself), per tick, ms."""
    telemetry_failsafes: int = 0
    slack_ticks: int = 0
    fallback_ticks: int = 0
    inaccurate_ticks: int = 0
    """Running counts, over the ticks whose diag says guiding, that the diags carry."""


def ticks_per_diag(diag_hz: float, sample_period_s: float) -> int:
    """Ticks one diag carries: one diag every 1/diag_hz of vehicle time, at most one per tick
    and at least one per `wire.MAX_DIAG_TICKS`."""
    return min(max(round(1.0 / (diag_hz * sample_period_s)), 1), wire.MAX_DIAG_TICKS)


def tick_phase_ms(agent_id: int, period_ms: int) -> int:
    """Offset of this agent's ticks within the period, spread by the golden ratio over ids.

    Vehicles of a real swarm never tick in step. Here they share one SITL clock, and agents
    started together would all wake on the same telemetry sample and queue for the same cores;
    spread out, each tick finds the CPU free. The peer table extrapolates every state to the
    tick's time, so the guidance does not depend on the phases."""
    return int(((agent_id * 0.6180339887498949) % 1.0) * period_ms)
