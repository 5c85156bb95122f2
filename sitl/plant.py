"""The fleets the in-process simulator flies, behind one interface (`FleetPlant`): each takes the
agents' decisions and flies them for one period.

`IdealFleet` is the paper's ideal flight control: eq. 1 with each agent's (u_V, u_psi) applied
exactly. `SetpointFleet` is the built-in SITL's closed loop without MAVLink (`[sim] vehicle =
"sitl"`): a fleet airborne at one altitude, flown by streams of horizontal velocity setpoints,
each taking effect after an actuation delay, with the same `sitl.dynamics` response and the same
treatment of a turning setpoint stream as the SITL's autopilots in GUIDED, so a live run's
flight can be reproduced deterministically and fast. The delay stands for the wall-clock
latency of the live chain (telemetry -> agent -> setpoint), which a SITL running K times faster
sees K times longer.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from agent.decision import Decision
from agent.vehicle import STATE_WIDTH, VehicleLimits
from sitl import dynamics
from sitl.model import step_fleet_traced, velocity_of

FloatArray = NDArray[np.float64]


class FleetPlant(Protocol):
    """N vehicles flown by their agents' decisions."""

    @property
    def horizontal(self) -> FloatArray:
        """(N, 4) east, north, speed, course now."""
        ...

    def velocities(self) -> FloatArray:
        """(N, 2) measured velocity, east and north."""
        ...

    def follow(self, decisions: Sequence[Decision]) -> None:
        """Take one decision per vehicle, to fly from now on."""
        ...

    def advance(self, duration_s: float) -> FloatArray:
        """Fly for duration_s; the (S, N, 2) positions at every physics step."""
        ...

    def coast(self, rows: NDArray[np.bool_]) -> None:
        """These vehicles got no new command this period: each keeps the velocity it was told
        last (an autopilot flying its last setpoint until its timeout)."""
        ...


class IdealFleet:
    """The paper's ideal vehicle: eq. 1 with the inputs (u_V, u_psi) applied exactly, within the
    vehicle's limits. A decision without a guidance result (the tick failed) brakes."""

    def __init__(self, states: FloatArray, limits: VehicleLimits, physics_dt: float) -> None:
        self.limits, self.physics_dt = limits, physics_dt
        self._states = np.array(states, dtype=np.float64)
        n = self._states.shape[0]
        self._u_speed, self._u_heading = np.zeros(n), np.zeros(n)

    @property
    def horizontal(self) -> FloatArray:
        return self._states

    def velocities(self) -> FloatArray:
        return velocity_of(self._states)

    def follow(self, decisions: Sequence[Decision]) -> None:
        for i, d in enumerate(decisions):
            r = d.result
            self._u_speed[i] = self.limits.accel_min_mps2 if r is None else r.u_speed
            self._u_heading[i] = 0.0 if r is None else r.u_heading

    def coast(self, rows: NDArray[np.bool_]) -> None:
        # eq. 1 with no input flies straight on at its speed
        self._u_speed[rows] = 0.0
        self._u_heading[rows] = 0.0

    def advance(self, duration_s: float) -> FloatArray:
        self._states, trace = step_fleet_traced(
            self._states, self._u_speed, self._u_heading, self.limits, duration_s,
            self.physics_dt,
        )  # fmt: skip
        return trace


class SetpointFleet:
    """N vehicles holding altitude, each following its latest velocity setpoint (ENU, m/s)."""

    def __init__(
        self,
        states: FloatArray,
        limits: VehicleLimits,
        altitude_m: float,
        delay_s: float = 0.0,
        gains: dynamics.Gains | None = None,
        physics_dt: float = 0.02,
    ) -> None:
        """states: (N, 4) initial (east, north, speed, course) as in `sitl.model`."""
        n = states.shape[0]
        if states.shape != (n, STATE_WIDTH):
            raise ValueError(f"states must be (N, {STATE_WIDTH})")
        if delay_s < 0.0 or physics_dt <= 0.0:
            raise ValueError("delay must not be negative and the physics step must be positive")
        self.limits = limits
        self.delay_s, self.physics_dt = delay_s, physics_dt
        self.model = dynamics.FleetModel([limits] * n, [gains or dynamics.Gains()] * n)
        self.state = dynamics.FleetState.zeros(n)
        self.state.horizontal[:] = states
        self.state.alt[:] = altitude_m
        self.state.yaw[:] = states[:, 3]
        self.state.settle(slice(None), self.model.drag_per_s)
        self.commands = dynamics.FleetCommands.hold(n)
        self.commands.motors_on[:] = True
        self.commands.alt_target[:] = altitude_m
        self.now_s = 0.0
        # Already flying: each vehicle holds its initial velocity until its first setpoint.
        self._setpoints = velocity_of(states)
        self._pending: deque[tuple[float, FloatArray]] = deque()

    @property
    def horizontal(self) -> FloatArray:
        """(N, 4) east, north, speed, course now."""
        return self.state.horizontal

    def velocities(self) -> FloatArray:
        """(N, 2) measured velocity, east and north."""
        return velocity_of(self.state.horizontal)

    def follow(self, decisions: Sequence[Decision]) -> None:
        self.command(np.array([(d.v_east, d.v_north) for d in decisions]))

    def coast(self, rows: NDArray[np.bool_]) -> None:
        """Nothing to do: their last decision's setpoint was sent again."""

    def command(self, setpoints: FloatArray) -> None:
        """Send one velocity setpoint per vehicle now; each takes effect after the delay."""
        self._pending.append((self.now_s + self.delay_s, np.array(setpoints, dtype=np.float64)))

    def advance(self, duration_s: float) -> FloatArray:
        """Fly for duration_s; returns the (S, N, 2) positions at every physics step."""
        steps = max(1, round(duration_s / self.physics_dt))
        trace = np.empty((steps, len(self.state), 2))
        for k in range(steps):
            while self._pending and self._pending[0][0] <= self.now_s + 1e-9:
                self._receive(self._pending.popleft()[1])
            self._apply_stream()
            self.state = dynamics.step(self.state, self.commands, self.model, self.physics_dt)
            self.now_s += self.physics_dt
            trace[k] = self.state.horizontal[:, :2]
        return trace

    def _receive(self, setpoints: FloatArray) -> None:
        self._setpoints = setpoints

    def _apply_stream(self) -> None:
        self.commands.vel_east[:] = self._setpoints[:, 0]
        self.commands.vel_north[:] = self._setpoints[:, 1]
