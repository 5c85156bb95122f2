"""What the ground station watches for besides positions: the agents' diagnostics from the bus
(`DiagLog`, `DiagFeed`, `diag_values`) and the alerts on silent links, stale agents and low
separation (`Alerts`, `lost_link`). Times are wall-clock readings handed in by the caller."""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from agent.bus import Bus, wire
from gcs.live.watch import Vehicle
from gcs.metrics import pair_distances, pair_rows
from gcs.sim import FloatArray

LINK_LOST_S = 3.0
"""Wall seconds without any message from a vehicle before it counts as lost (the run ends)."""
BUS_LINK_LOST_S = 15.0
"""The same for a vehicle watched only through its agent's state on the bus: over a radio link
(loss, TCP's retransmission stalls) seconds of silence are normal, and the agents fly on their
own regardless, so the GCS ends the run only when a vehicle stays silent this long."""
LINK_WARN_S = 1.0
"""Wall seconds of silence before a vehicle's link is warned about."""
STALE_AGENT_S = 1.0
"""Wall seconds without a state or diagnostics from an agent before it is warned about."""
LOW_SEPARATION = 2.0
"""Pairs closer than this many collision distances (two aircraft radii) are warned about..."""
SEPARATION_CLEAR = 1.1
"""...and the warning clears only 10 % beyond that, so a pair at the limit warns once."""
DIAG_FRESH_S = 1.0
"""Wall seconds a diag stays the agent's current one in the frames, beyond the interval between
that agent's diags (`wire.DiagMessage.interval_ms`)."""
ALERT_CHECK_S = 0.1
"""Wall seconds between checks for silent links and stale agents."""
FRESH_DIAGS_MAX = 20_000
"""Diagnostics waiting for the recorder; beyond it the oldest go (nobody is taking them)."""
DIAG_RING_CAPACITY = 4096
"""Diag payloads waiting in Zenoh for the loop: 16 s of 50 agents sending one per tick at 5 Hz,
80 s at the agents' default 1 Hz."""


@dataclass
class TickCount:
    """A count of ticks over a run (slack used, say), per agent: the larger of the guiding
    ticks heard here and the agent's own running count, which also covers the ticks of its
    diags lost on the way or sent before this GCS heard it."""

    by_id: Counter[int] = field(default_factory=Counter)
    total: int = 0
    _heard: Counter[int] = field(default_factory=Counter)
    _told: dict[int, int] = field(default_factory=dict)

    def add(self, agent_id: int, heard: bool, told: int) -> None:
        self._heard[agent_id] += heard
        self._told[agent_id] = max(self._told.get(agent_id, 0), told)
        count = max(self._heard[agent_id], self._told[agent_id])
        self.total += count - self.by_id[agent_id]
        self.by_id[agent_id] = count


@dataclass
class DiagLog:
    """Agents' diagnostics from the bus, one per tick (filled by `DiagFeed.drain`). The counts
    of slack, fallback and inaccurate ticks are `TickCount`s, so a diag lost, or an agent that
    sends its diags seldom, changes none."""

    latest: dict[int, tuple[wire.DiagMessage, float]] = field(default_factory=dict)
    solver_ms: list[float] = field(default_factory=list)
    tick_ms: list[float] = field(default_factory=list)
    """Of every guiding tick heard."""
    slack: TickCount = field(default_factory=TickCount)
    fallback: TickCount = field(default_factory=TickCount)
    inaccurate: TickCount = field(default_factory=TickCount)
    safety_overrides_by_id: dict[int, int] = field(default_factory=dict)
    """Each agent's own count of setpoints its safety layer replaced (the latest it sent)."""
    fresh: deque[wire.DiagMessage] = field(default_factory=lambda: deque(maxlen=FRESH_DIAGS_MAX))
    """Every diag not yet recorded (`take_fresh`)."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def slack_ticks(self) -> int:
        return self.slack.total

    @property
    def fallback_ticks(self) -> int:
        return self.fallback.total

    @property
    def inaccurate_ticks(self) -> int:
        return self.inaccurate.total

    @property
    def slack_by_id(self) -> Counter[int]:
        return self.slack.by_id

    @property
    def fallback_by_id(self) -> Counter[int]:
        return self.fallback.by_id

    def add(self, diag: wire.DiagMessage, now: float) -> None:
        """One tick's diag (the ticks of a payload in order, oldest first)."""
        with self.lock:
            self.latest[diag.id] = (diag, now)
            self.fresh.append(diag)
            overrides = self.safety_overrides_by_id.get(diag.id, 0)
            self.safety_overrides_by_id[diag.id] = max(overrides, diag.safety_overrides)
            guiding = diag.status == "guiding"
            if guiding:
                self.solver_ms.append(diag.solver_ms)
                self.tick_ms.append(diag.tick_ms)
            self.slack.add(diag.id, guiding and diag.slack_used, diag.slack_ticks)
            self.fallback.add(diag.id, guiding and diag.fallback, diag.fallback_ticks)
            inaccurate = guiding and diag.solver_status == "inaccurate"
            self.inaccurate.add(diag.id, inaccurate, diag.inaccurate_ticks)

    def take_fresh(self) -> list[wire.DiagMessage]:
        with self.lock:
            out = list(self.fresh)
            self.fresh.clear()
        return out

    def current(self, now: float) -> dict[int, wire.DiagMessage]:
        """Each agent's latest diag, if heard within DIAG_FRESH_S (plus the agent's interval
        between diags) of `now`."""
        with self.lock:
            latest = dict(self.latest)
        return {
            k: diag
            for k, (diag, heard) in latest.items()
            if now - heard <= DIAG_FRESH_S + diag.interval_ms / 1000.0
        }

    def heard(self) -> dict[int, float]:
        """When each agent's latest diag came."""
        with self.lock:
            return {k: heard for k, (_, heard) in self.latest.items()}


def diag_values(diag: wire.DiagMessage) -> dict[str, float]:
    """A diag as the recorder's series (`gcs.record.DIAG_SERIES`)."""
    return {
        "solve_ms": diag.solver_ms,
        "tick_ms": diag.tick_ms,
        "slack": float(diag.slack_used),
        "fallback": float(diag.fallback),
        "active_constraints": float(diag.active_constraints),
        "visible_neighbours": float(len(diag.visible_neighbours)),
        "missed_deadlines": float(diag.missed_deadlines),
        "safety_override": float(diag.overridden),
    }


class DiagFeed:
    """Every agent's diagnostics, waiting in the bus's ring until `drain` adds them to a DiagLog
    on the caller's thread (a Zenoh callback would contend for the GIL with the watch loop, and
    under load Zenoh then drops samples)."""

    def __init__(
        self, bus: Bus, diags: DiagLog, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.diags = diags
        self.clock = clock
        self._sub = bus.subscribe_diags(DIAG_RING_CAPACITY)

    def drain(self) -> None:
        """Add what waits (every tick of each payload), at most a ring's worth of payloads: a
        flood cannot hold the watch loop here."""
        now = self.clock()
        for diag in self._sub.drain():
            self.diags.add(diag, now)


def lost_link(vehicles: Mapping[int, Vehicle], now: float) -> str | None:
    """Why a vehicle counts as lost (heard, then silent for over LINK_LOST_S, or
    BUS_LINK_LOST_S if watched through the bus), or None."""
    for k, v in vehicles.items():
        limit = BUS_LINK_LOST_S if v.via_bus else LINK_LOST_S
        if v.heard_at > -math.inf and now - v.heard_at > limit:
            what = "no position from its agent" if v.via_bus else "no MAVLink"
            return f"vehicle {k}: {what} for {now - v.heard_at:.1f} s"
    return None


class Alert(NamedTuple):
    """An alert that just started (a warning) or just cleared, about one vehicle."""

    agent_id: int
    started: bool
    text: str


@dataclass
class Alerts:
    """Conditions warned about once when they start, and noted once when they clear: silent
    links and stale agents (`check_silence`), pairs too close (`check_separation`)."""

    active: set[str] = field(default_factory=set)
    close_pairs: set[int] = field(default_factory=set)
    """Pairs (their index in `pair_rows`) under the low-separation warning."""
    last_check: float = -math.inf
    """Wall time of the last `check_silence` that checked."""

    def update(self, key: str, on: bool) -> bool | None:
        """True when `key` just started, False when it just cleared, None if unchanged."""
        if on == (key in self.active):
            return None
        if on:
            self.active.add(key)
        else:
            self.active.discard(key)
        return on

    def _change(self, key: str, on: bool, agent_id: int, started: str, cleared: str) -> list[Alert]:
        change = self.update(key, on)
        return [] if change is None else [Alert(agent_id, change, started if change else cleared)]

    def check_silence(
        self,
        now: float,
        vehicles: Mapping[int, Vehicle],
        agent_heard: Mapping[int, float],
        diags: DiagLog,
    ) -> list[Alert]:
        """Link and agent silence (no state, no diag), every ALERT_CHECK_S (they are timed in
        whole seconds)."""
        if now - self.last_check < ALERT_CHECK_S:
            return []
        self.last_check = now
        diag_heard = diags.heard()
        out = []
        for k, v in vehicles.items():
            silent = v.heard_at > -math.inf and now - v.heard_at > LINK_WARN_S
            what = "position from its agent" if v.via_bus else "MAVLink"
            out += self._change(
                f"link {k}", silent, k, f"link lost: no {what} for over {LINK_WARN_S:g} s",
                "link back",
            )  # fmt: skip
            heard = max(agent_heard.get(k, -math.inf), diag_heard.get(k, -math.inf))
            stale = heard > -math.inf and now - heard > STALE_AGENT_S
            out += self._change(
                f"agent {k}", stale, k,
                f"agent stale: no state or diagnostics for over {STALE_AGENT_S:g} s",
                "agent heard again",
            )  # fmt: skip
        return out

    def check_separation(
        self, ids: Sequence[int], positions: FloatArray, aircraft_radius: float
    ) -> list[Alert]:
        """Pairs closer than LOW_SEPARATION collision distances, warned once (after the go:
        before it the vehicles may sit close on the ground)."""
        if len(ids) < 2:
            return []
        distance = pair_distances(positions)
        rows_i, rows_j = pair_rows(len(ids))
        limit = LOW_SEPARATION * 2.0 * aircraft_radius
        close = set(np.flatnonzero(distance < limit).tolist())
        still = {p for p in self.close_pairs if distance[p] < SEPARATION_CLEAR * limit}
        pairs = close | still
        out = []
        for p in sorted(pairs ^ self.close_pairs):  # only the pairs that changed
            i, j, d = ids[rows_i[p]], ids[rows_j[p]], float(distance[p])
            out += self._change(
                f"separation {i} {j}", p in pairs, i,
                f"low separation: {d:.2f} m from vehicle {j} (warned below {limit:g} m, "
                "twice the collision distance)",
                f"separation from vehicle {j} back to {d:.2f} m",
            )  # fmt: skip
        self.close_pairs = pairs
        return out
