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
  went quiet is held by its autopilot once its last setpoint times out), until
  `forget_after_s`, when it is forgotten. A link that is slow but steady makes a peer old,
  never silent: latency alone neither flags nor drops it.

The age needs the measurement's time on this agent's clock. With `clock="shared"` (the
in-process simulator; vehicles on one `sitl-fleet`; synchronised clocks) a state's
`time_boot_ms` is on it already. With `clock="own"` (the default: every vehicle's clock booted
at its own time) each peer's offset is estimated as the least `heard - sent` seen from it,
creeping up by `CLOCK_DRIFT` so a drifting clock is followed: the age then counts the delay
beyond the least one seen (jitter, queueing, retransmission) but not the link's base latency,
which no receiver can tell from a clock offset without a common time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PEER_STALE_S = 1.0
"""Seconds of silence after which a peer is only a prediction (the agent's default)."""
PEER_DROP_S = 3.0
"""Seconds of silence after which a peer leaves the topology and is lost: a static threat
(the agent's default; ArduPilot holds a guided velocity setpoint 3 s, then stops)."""
PEER_FORGET_S = 30.0
"""Seconds of silence after which a lost peer is forgotten (at least the drop time). Bounded:
the static threat is a guess of where a held vehicle is, and PX4 returns home after its
offboard-loss hold (COM_FAIL_ACT_T, 5 s); ArduPilot holds longer, so this errs long."""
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
        if self.clock == "shared":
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
        self._entries[state.id] = _Entry(state, heard_s, measured, offset)

    def ids(self) -> list[int]:
        """Peers in the topology (heard within the drop time at the last view)."""
        return sorted(i for i, e in self._entries.items() if e.lost_at is None)

    def view(self, now_s: float) -> PeerView:
        """Peers known at now_s: predicted to now_s, the silent ones lost, then forgotten."""
        ids: list[int] = []
        lost_ids: list[int] = []
        for peer_id in sorted(self._entries):
            entry = self._entries[peer_id]
            silence = now_s - entry.heard_s
            if silence > self.forget_after_s:
                del self._entries[peer_id]
            elif silence > self.drop_after_s:
                if entry.lost_at is None:
                    self.dropped_total += 1
                    # Frozen where it was predicted when it went silent: after its last
                    # setpoint times out a vehicle's autopilot holds it.
                    drop_s = entry.heard_s + self.drop_after_s
                    entry.lost_at = _predicted(entry, drop_s)
                lost_ids.append(peer_id)
            else:
                entry.lost_at = None
                ids.append(peer_id)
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
            positions[row] = _predicted(entry, now_s)
            ages[row] = max(now_s - entry.measured_s, 0.0)
            stale[row] = now_s - entry.heard_s > self.stale_after_s
            speeds[row] = entry.state.speed
            headings[row] = entry.state.heading
        lost = np.empty((len(lost_ids), 3))
        for row, peer_id in enumerate(lost_ids):
            entry = self._entries[peer_id]
            assert entry.lost_at is not None
            lost[row, :2] = entry.lost_at
            lost[row, 2] = max(now_s - entry.measured_s, 0.0)
        return PeerView(
            np.asarray(ids, dtype=np.int64), positions, speeds, headings, stale, ages, lost,
            np.asarray(lost_ids, dtype=np.int64),
        )  # fmt: skip


def _predicted(entry: _Entry, at_s: float) -> FloatArray:
    """The entry's state extrapolated along its velocity to `at_s` (never backwards)."""
    s = entry.state
    age = max(at_s - entry.measured_s, 0.0)
    return np.array((s.x + age * s.vx, s.y + age * s.vy))
