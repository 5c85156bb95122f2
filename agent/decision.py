"""The agent's decision step, pure: its own measured state and its peer view in, the velocity and
turn-rate setpoint of the next period out, through the guidance tick (`agent_tick`), the setpoint
shaping and the failure fallback. The agent process and the in-process simulator both fly it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agent.guidance.mpc import TrackingMpc
from agent.guidance.setpoint import SetpointShaper
from agent.guidance.tick import TickResult, agent_tick
from agent.mission import MissionSpec
from agent.peers import PeerView

log = logging.getLogger(__name__)


class Kinematics(Protocol):
    """A vehicle's measured horizontal state in the mission frame (`OwnState` is one)."""

    @property
    def x(self) -> float: ...
    @property
    def y(self) -> float: ...
    @property
    def vx(self) -> float: ...
    @property
    def vy(self) -> float: ...
    @property
    def speed(self) -> float: ...
    @property
    def heading(self) -> float: ...


@dataclass(frozen=True)
class Decision:
    """One tick's output: the setpoint (mission frame) and what produced it."""

    v_east: float
    v_north: float
    psi_rate: float
    arrived: bool
    result: TickResult | None
    """None when the tick failed and the stop fallback was commanded."""
    neighbour_ids: tuple[int, ...] = ()


class Guidance:
    """The guidance of one agent over its mission; stateful only through its warm-started MPC
    and its setpoint shaper."""

    def __init__(self, agent_id: int, spec: MissionSpec) -> None:
        self.agent_id = agent_id
        self.spec = spec
        p = spec.params
        self.mpc = TrackingMpc(p)
        self.shaper = SetpointShaper(
            p.sample_period_s, p.speed_max_mps, p.velocity_lag_s, p.accel_tangential_max_mps2
        )
        self.tick_errors = 0

    def step(self, own: Kinematics, peers: PeerView) -> Decision:
        positions = np.vstack([[own.x, own.y], peers.positions])
        speeds = np.concatenate([[own.speed], peers.speeds])
        headings = np.concatenate([[own.heading], peers.headings])
        fresh = positions[np.concatenate([[True], ~peers.stale])]
        arrived = bool(
            np.linalg.norm(fresh.mean(axis=0) - self.spec.mission.target)
            <= self.spec.arrival_radius_m
        )
        base = self.shaper.base(np.array([own.vx, own.vy]))
        try:
            result = agent_tick(
                0, positions, speeds, headings, self.spec.mission, self.mpc,
                setpoint_velocity=base,
            )  # fmt: skip
        except Exception:
            # The MPC has its own fallback for an infeasible QP; this is for anything else.
            # A multicopter is safest stopped: its own controller then holds it.
            self.tick_errors += 1
            log.exception("agent %d: guidance tick failed; commanding a stop", self.agent_id)
            self.shaper.reset()
            return Decision(0.0, 0.0, 0.0, arrived, None)
        ve, vn = self.shaper(base, result.solution.accel)
        rate = result.u_heading  # the body turns with the path (eq. 22's u_psi)
        if not all(math.isfinite(v) for v in (ve, vn, rate)):
            self.tick_errors += 1
            self.shaper.reset()
            return Decision(0.0, 0.0, 0.0, arrived, result)
        ids = np.concatenate([[self.agent_id], peers.ids])
        neighbours = tuple(int(ids[r]) for r in result.visible_neighbours)
        return Decision(ve, vn, rate, arrived, result, neighbours)
