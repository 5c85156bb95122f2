"""What the decision-step tests hand `Guidance.step`: a vehicle's measured state and an empty
peer view."""

from __future__ import annotations

import math

import numpy as np

from agent.peers import PeerView

NO_PEERS = PeerView(
    np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
    np.zeros(0, dtype=bool),
)  # fmt: skip
"""A vehicle alone: no peer heard."""


class Own:
    """A measured state (`agent.decision.Kinematics`) from position and velocity."""

    def __init__(self, x: float, y: float, vx: float, vy: float) -> None:
        self.x, self.y, self.vx, self.vy = x, y, vx, vy
        self.speed, self.heading = math.hypot(vx, vy), math.atan2(vy, vx)
