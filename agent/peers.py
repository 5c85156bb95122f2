"""The peer table: what this agent knows of the others, aged on its own vehicle's clock.

Pure: states go in with the time they were heard (this agent's vehicle seconds, so a SITL run
faster than real time ages peers faster too). Every peer is placed at its last report
extrapolated along its last velocity by the report's age; one silent for longer than
`stale_after_s` is flagged stale (a moving threat at its predicted position) and after
`drop_after_s` it is forgotten, leaving both topology and threat sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.bus.wire import StateMessage

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

PEER_STALE_S = 1.0
"""Seconds of silence after which a peer is only a prediction (the agent's default)."""
PEER_DROP_S = 3.0
"""Seconds of silence after which a peer is forgotten (the agent's default)."""


@dataclass(frozen=True)
class PeerView:
    """Known peers at one instant, rows aligned: ids (M,), positions (M, 2), speeds, headings."""

    ids: IntArray
    positions: FloatArray
    speeds: FloatArray
    headings: FloatArray
    stale: NDArray[np.bool_]
    """True where the row is a prediction, not a fresh report."""


@dataclass
class _Entry:
    state: StateMessage
    heard_s: float


class PeerTable:
    """Latest state of every peer, with ageing."""

    def __init__(self, own_id: int, stale_after_s: float, drop_after_s: float) -> None:
        if not 0.0 < stale_after_s <= drop_after_s:
            raise ValueError("peer ageing needs 0 < stale_after_s <= drop_after_s")
        self.own_id = own_id
        self.stale_after_s = stale_after_s
        self.drop_after_s = drop_after_s
        self._entries: dict[int, _Entry] = {}
        self.dropped_total = 0
        """Peers forgotten after going silent, over the table's life."""

    def update(self, state: StateMessage, heard_s: float) -> None:
        """Record a state heard at `heard_s`; own id and older sequence numbers are ignored
        (the bus filter refuses them first; this keeps the table consistent on its own)."""
        if state.id == self.own_id:
            return
        entry = self._entries.get(state.id)
        if (
            entry is not None
            and state.seq <= entry.state.seq
            and heard_s - entry.heard_s < self.drop_after_s
        ):
            return
        self._entries[state.id] = _Entry(state, heard_s)

    def ids(self) -> list[int]:
        return sorted(self._entries)

    def view(self, now_s: float) -> PeerView:
        """Peers known at now_s (dropping the ones silent for longer than drop_after_s)."""
        for peer_id in [
            i for i, e in self._entries.items() if now_s - e.heard_s > self.drop_after_s
        ]:
            del self._entries[peer_id]
            self.dropped_total += 1
        ids = sorted(self._entries)
        m = len(ids)
        positions = np.empty((m, 2))
        speeds = np.empty(m)
        headings = np.empty(m)
        stale = np.zeros(m, dtype=np.bool_)
        for row, peer_id in enumerate(ids):
            entry = self._entries[peer_id]
            s = entry.state
            age = max(now_s - entry.heard_s, 0.0)
            # Always extrapolate by the age: even a fresh report is up to a tick old.
            positions[row] = (s.x + age * s.vx, s.y + age * s.vy)
            stale[row] = age > self.stale_after_s
            speeds[row] = s.speed
            headings[row] = s.heading
        return PeerView(np.asarray(ids, dtype=np.int64), positions, speeds, headings, stale)
