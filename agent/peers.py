"""The peer table: what this agent knows of the others, aged on its own vehicle's clock.

Pure: states go in with the time they were heard (this agent's vehicle seconds, so a SITL run
faster than real time ages peers faster too). A state is a timed measurement, and two clocks
matter for it:
- its **age**, the time since it was measured (latency included): every peer is placed at its
  last report extrapolated along its last velocity by the age, and the guidance grows the
  room it keeps from it with the age (`agent.guidance.threats.uncertainty_growth`);
- its **silence**, the time since anything was heard from it: one silent for longer than
  `stale_after_s` is flagged stale (only a prediction); after `drop_after_s` it leaves the
  topology and is *lost*: a static threat where it was last predicted (a vehicle whose agent
  went quiet is held by its autopilot once its last setpoint times out), tracked for
  `LOST_TRACK_S` (a vehicle near it holds meanwhile: its agent may be alive behind a partition),
  until
  `forget_after_s` (by default never), when it is forgotten. A link that is slow but steady
  makes a peer old, never silent: latency alone neither flags nor drops it.
- its **plausibility**: a reported position beyond what the peer's speed allows from its track
  (a GPS glitch, a corrupted report) is not believed; the peer is dead-reckoned along its
  reported velocity instead (`agent.plausibility`).

The age needs the measurement's time on this agent's clock. With `clock="shared"` (the
in-process simulator; vehicles on one `sitl-fleet`; synchronised clocks) a state's
`time_boot_ms` is on it already. With `clock="own"` (the default: every vehicle's clock booted
at its own time) each peer's offset is estimated as the least `heard - sent` seen from it,
creeping up by `CLOCK_DRIFT` so a drifting clock is followed: the age then counts the delay
beyond the least one seen (jitter, queueing, retransmission) but not the link's base latency,
which no receiver can tell from a clock offset without a common time.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage
from agent.plausibility import PositionGate

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PEER_STALE_S = 1.0
"""Seconds of silence after which a peer is only a prediction (the agent's default)."""
PEER_DROP_S = 3.0
"""Seconds of silence after which a peer leaves the topology and is lost: a static threat
(the agent's default; ArduPilot holds a guided velocity setpoint 3 s, then stops)."""
PEER_FORGET_S = math.inf
"""Seconds of silence after which a lost peer is forgotten (at least the drop time): by
default never, within a mission. A vehicle whose agent went silent is held by its autopilot
where it stopped (ArduPilot's guided timeout holds it until told otherwise), and a swarm that
forgot it would fly into it; a peer heard again rejoins. Bounded only if asked
(`forget_after_s`, e.g. for PX4 vehicles, which return home after their offboard-loss hold)."""
REBOOT_STEP_S = 1.0
"""A peer's clock going back by more than this (a reboot's time_boot_ms from zero; a late
message is never that much older than one before it) starts its entry over."""
MAX_EXTRAPOLATION_S = PEER_DROP_S
"""A peer's state is extrapolated along its velocity for at most this long (ArduPilot's guided
timeout: a vehicle whose agent stopped commanding is held after it), however old the state: an
agent cut from its autopilot still says where it was, with its status, and must not be flown
on in the prediction. The threat's room still grows with the full age."""
LOST_TRACK_S = 30.0
"""Seconds of silence a peer lost while it flew the mission is tracked (`PeerView.tracked`):
an agent cannot tell a peer whose agent is down (held where it stopped) from one whose link to
it alone is down (flying on, as behind a partition of the bus), so a vehicle near it holds as
long (`agent.decision`), and the two hold alike."""
PEER_BRAKE_MPS2 = 2.5
"""Deceleration a peer is predicted to stop at once nobody commands it, until its vehicle
message says its own (`PeerTable.set_braking`): ArduCopter's stock WPNAV_ACCEL, the gentlest
of the loops flown here (a live kill showed the vehicle stopping 8 m beyond a prediction that
left the braking out)."""
PEER_BRAKE_RANGE_MPS2 = (0.5, 15.0)
"""The decelerations a peer's vehicle message is believed within (ArduCopter's WPNAV_ACCEL
range 0.5-5 m/s^2, PX4's MPC_ACC_HOR_MAX 2-15 m/s^2, the paper's ideal vehicle 10): a claim
beyond is clamped, so a garbled or hostile message cannot move a lost peer's stop point
further than a real vehicle could."""
MESH_STATUSES: frozenset[str] = frozenset({"ready", "guiding", "arrived", "blocked"})
"""Statuses of a peer that flies the mission with the swarm (in its mesh and its arrival).
Any other (its agent restarting, cut from its autopilot, overridden by a pilot, held after an
abort) makes it only an obstacle: a static threat where it is predicted."""
IN_FLIGHT_STATUSES: frozenset[str] = MESH_STATUSES - {"ready"}
"""A peer in one of these has had the go."""


def unheard_members(
    members: Sequence[int], own_id: int, heard_s: Mapping[int, float], since_s: float
) -> list[int]:
    """The members (other than `own_id`) not heard since `since_s`, by the times in `heard_s`:
    whom an agent waits for before it reports ready."""
    return [k for k in members if k != own_id and heard_s.get(k, -math.inf) < since_s]
CLOCK_DRIFT = 1.0e-3
"""Seconds per second the estimated clock offset of a peer may creep up by (1000 ppm: far
above a crystal's 50 ppm), so the least delay seen follows a drifting clock."""

PeerClock = Literal["shared", "own"]


def _no_floats() -> FloatArray:
    return np.zeros(0)


def _no_lost() -> FloatArray:
    return np.zeros((0, 3))


@dataclass(frozen=True)
class PeerView:
    """Known peers at one instant, rows aligned: ids (M,), positions (M, 2), speeds, headings.

    The rows are the peers heard within the drop time (the topology's); the lost ones are
    only threats, in `lost`."""

    ids: IntArray
    positions: FloatArray
    speeds: FloatArray
    headings: FloatArray
    stale: NDArray[np.bool_]
    """True where the row is a prediction, not a fresh report."""
    ages: FloatArray = field(default_factory=_no_floats)
    """(M,) seconds since each row's state was measured (zeros if not given)."""
    lost: FloatArray = field(default_factory=_no_lost)
    """(G, 3) lost peers as rows (x, y, age): where each was last predicted, and how old its
    last state is."""
    lost_ids: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tracked: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Peers lost within LOST_TRACK_S while they flew the mission (also in `lost`): the
    guidance of a vehicle near one holds meanwhile (`agent.decision`)."""

    def __post_init__(self) -> None:
        if self.ages.shape[0] != self.ids.shape[0]:
            object.__setattr__(self, "ages", np.zeros(self.ids.shape[0]))


@dataclass
class _Entry:
    state: StateMessage
    heard_s: float
    measured_s: float
    """When the state was measured, on this agent's clock."""
    offset_s: float
    """With clock "own": estimated (peer clock -> own clock) offset, least delay included."""
    gate: PositionGate
    """Its track's plausibility: a position beyond what its speed allows is not believed."""
    lost_at: FloatArray | None = None
    """Where it was predicted when it went silent past the drop time."""


class PeerTable:
    """Latest state of every peer, with ageing."""

    def __init__(
        self,
        own_id: int,
        stale_after_s: float,
        drop_after_s: float,
        *,
        forget_after_s: float | None = None,
        clock: PeerClock = "own",
    ) -> None:
        if not 0.0 < stale_after_s <= drop_after_s:
            raise ValueError("peer ageing needs 0 < stale_after_s <= drop_after_s")
        forget = max(PEER_FORGET_S, drop_after_s) if forget_after_s is None else forget_after_s
        if forget < drop_after_s:
            raise ValueError("peer ageing needs drop_after_s <= forget_after_s")
        self.own_id = own_id
        self.stale_after_s = stale_after_s
        self.drop_after_s = drop_after_s
        self.forget_after_s = forget
        self.clock: PeerClock = clock
        self._entries: dict[int, _Entry] = {}
        self.dropped_total = 0
        """Peers dropped from the topology after going silent, over the table's life."""
        self._last_sent: dict[int, float] = {}
        """Each peer's latest clock reading (kept when it is forgotten: a reboot shows)."""
        self._own_clock: set[int] = set()
        """Peers whose clock went back (rebooted) with a shared clock: read as on their own."""
        self.implausible_total = 0
        """Peer positions not believed (beyond what the peer's speed allows), over its life."""
        self._braking: dict[int, float] = {}
        """Each peer's deceleration from its vehicle message (PEER_BRAKE_MPS2 until heard)."""

    def set_braking(self, peer_id: int, decel_mps2: float) -> None:
        """The deceleration peer `peer_id` stops at once nobody commands it (its vehicle model's
        acceleration bound, symmetric on ArduCopter and PX4 loops), clamped to
        PEER_BRAKE_RANGE_MPS2; kept over the peer's silences and restarts (the same airframe)."""
        if peer_id == self.own_id or not math.isfinite(decel_mps2):
            return
        low, high = PEER_BRAKE_RANGE_MPS2
        self._braking[peer_id] = min(max(decel_mps2, low), high)

    def braking(self, peer_id: int) -> float:
        return self._braking.get(peer_id, PEER_BRAKE_MPS2)

    def update(self, state: StateMessage, heard_s: float) -> None:
        """Record a state heard at `heard_s`; own id and older sequence numbers are ignored
        (the bus filter refuses them first; this keeps the table consistent on its own)."""
        if state.id == self.own_id:
            return
        entry = self._entries.get(state.id)
        sent_s = state.time_boot_ms * 1e-3
        if entry is not None and heard_s - entry.heard_s < self.drop_after_s:
            if state.seq <= entry.state.seq:
                return
        else:
            entry = None  # new, or back after a silence: it may have restarted, clock and all
        last_sent = self._last_sent.get(state.id)
        if last_sent is not None and sent_s < last_sent - REBOOT_STEP_S:
            # Its clock went back: the vehicle rebooted, and its clock is no longer shared.
            self._own_clock.add(state.id)
            entry = None
        self._last_sent[state.id] = sent_s
        if self.clock == "shared" and state.id not in self._own_clock:
            # A measurement cannot be from the future: a clock ahead is read as no delay.
            offset = 0.0
            measured = min(sent_s, heard_s)
        else:
            delay = heard_s - sent_s  # the peer's clock offset plus this message's delay
            if entry is None or sent_s < entry.measured_s - entry.offset_s:
                offset = delay  # first heard, or its clock went back (a reboot)
            else:
                creep = CLOCK_DRIFT * max(heard_s - entry.heard_s, 0.0)
                offset = min(entry.offset_s + creep, delay)
            measured = sent_s + offset
        # A peer back after a silence may have been anywhere meanwhile: its gate starts over.
        gate = entry.gate if entry is not None else PositionGate()
        gated = gate.check(measured, state.x, state.y, state.vx, state.vy)
        if not gated.trusted:
            self.implausible_total += 1
            state = dataclasses.replace(state, x=gated.x, y=gated.y)
        self._entries[state.id] = _Entry(state, heard_s, measured, offset, gate)

    def ids(self) -> list[int]:
        """Peers in the topology (heard within the drop time at the last view)."""
        return sorted(i for i, e in self._entries.items() if e.lost_at is None)

    def view(self, now_s: float) -> PeerView:
        """Peers known at now_s: predicted to now_s, the silent ones lost, then forgotten."""
        ids: list[int] = []
        lost_ids: list[int] = []
        tracks: list[int] = []
        """Lost peers that were flying the mission when they went silent, for LOST_TRACK_S."""
        for peer_id in sorted(self._entries):
            entry = self._entries[peer_id]
            silence = now_s - entry.heard_s
            if silence > self.forget_after_s:
                del self._entries[peer_id]
            elif silence > self.drop_after_s:
                if entry.lost_at is None:
                    self.dropped_total += 1
                    # Frozen where it stops: after its last setpoint times out a vehicle's
                    # autopilot brakes and holds it.
                    entry.lost_at = _stop_point(entry, self.braking(peer_id))
                lost_ids.append(peer_id)
                if silence <= LOST_TRACK_S and entry.state.status in MESH_STATUSES:
                    tracks.append(peer_id)
            else:
                entry.lost_at = None
                if entry.state.status in MESH_STATUSES:
                    ids.append(peer_id)
                else:  # heard, but not flying the mission: only an obstacle
                    lost_ids.append(peer_id)
        m = len(ids)
        positions = np.empty((m, 2))
        speeds = np.empty(m)
        headings = np.empty(m)
        ages = np.empty(m)
        stale = np.zeros(m, dtype=np.bool_)
        for row, peer_id in enumerate(ids):
            entry = self._entries[peer_id]
            # Always extrapolate by the age: even a fresh report is up to a tick old, and a
            # late one by its latency too.
            positions[row] = _predicted(entry, now_s, self.braking(peer_id))
            ages[row] = max(now_s - entry.measured_s, 0.0)
            stale[row] = now_s - entry.heard_s > self.stale_after_s
            speeds[row] = entry.state.speed
            headings[row] = entry.state.heading
        rows: list[tuple[int, FloatArray, float]] = []
        for peer_id in lost_ids:
            entry = self._entries[peer_id]
            held = entry.lost_at
            if held is None:  # heard, not in the mission: where it is predicted now
                held = _predicted(entry, now_s, self.braking(peer_id))
            rows.append((peer_id, held, max(now_s - entry.measured_s, 0.0)))
        lost = np.array([(*xy, age) for _, xy, age in rows], dtype=np.float64).reshape(-1, 3)
        return PeerView(
            np.asarray(ids, dtype=np.int64), positions, speeds, headings, stale, ages, lost,
            np.asarray([peer_id for peer_id, _, _ in rows], dtype=np.int64),
            np.asarray(tracks, dtype=np.int64),
        )  # fmt: skip


def _predicted(entry: _Entry, at_s: float, brake: float) -> FloatArray:
    """The entry's state extrapolated to `at_s` (never backwards): along its velocity for
    MAX_EXTRAPOLATION_S, then braking at `brake` to a stop (a vehicle whose setpoints stopped
    coming flies the last one until its autopilot's timeout, then stops)."""
    s = entry.state
    age = max(at_s - entry.measured_s, 0.0)
    flown = min(age, MAX_EXTRAPOLATION_S)
    x, y = s.x + flown * s.vx, s.y + flown * s.vy
    speed = math.hypot(s.vx, s.vy)
    braking = min(age - flown, speed / brake)
    if braking > 0.0:
        distance = speed * braking - 0.5 * brake * braking * braking
        x, y = x + s.vx / speed * distance, y + s.vy / speed * distance
    return np.array((x, y))


def _stop_point(entry: _Entry, brake: float) -> FloatArray:
    """Where the entry's vehicle comes to rest, braking at `brake`, if nobody commands it from
    its state on."""
    speed = math.hypot(entry.state.vx, entry.state.vy)
    return _predicted(entry, entry.measured_s + MAX_EXTRAPOLATION_S + speed / brake, brake)
