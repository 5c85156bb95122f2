"""Position plausibility: a reported position is trusted only as far as the vehicle's speed
allows from where it was (a GPS glitch, a spoofed or corrupted report, a clock gone wrong).

Pure, one gate per tracked vehicle: each peer in the peer table, and the agent's own fix. The
gate dead-reckons the last trusted position along the reported velocity (a glitch moves the
position, not the velocity, which a GNSS receiver measures from Doppler and an EKF from the
inertial sensors) and accepts a report within `margin_m + speed_mps * gap` of that estimate,
`gap` being the time since the report before. A report beyond is replaced by the estimate,
which is what the guidance and the swarm then see. A jump that holds for `reset_after_s`
is taken as the new truth (as an autopilot's EKF resets to GPS after a long rejection): from
then on the gate follows it. Time going backwards (a reboot) restarts the gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PLAUSIBLE_SPEED_MPS = 15.0
"""The speed the gate allows between two reports beyond dead reckoning: above the guidance's
10 m/s cap and a multicopter's gust, far below the jump of a glitch over one tick."""
GATE_MARGIN_M = 3.0
"""Deviation from dead reckoning always allowed (GNSS noise, a tick's quantisation)."""
TRUST_RESET_S = 10.0
"""Seconds a jump must hold before it is trusted."""


@dataclass(frozen=True)
class Gated:
    """The gate's answer for one report."""

    x: float
    y: float
    trusted: bool
    """False: the report was beyond what the speed allows; x, y are the dead-reckoned estimate."""


class PositionGate:
    """Trusts a track of reported positions as far as its speed allows."""

    def __init__(
        self,
        speed_mps: float = PLAUSIBLE_SPEED_MPS,
        margin_m: float = GATE_MARGIN_M,
        reset_after_s: float = TRUST_RESET_S,
    ) -> None:
        if not (speed_mps > 0.0 and margin_m >= 0.0 and reset_after_s > 0.0):
            raise ValueError("a position gate needs a positive speed and reset time")
        self.speed_mps, self.margin_m, self.reset_after_s = speed_mps, margin_m, reset_after_s
        self._time_s: float | None = None
        self._x = self._y = self._vx = self._vy = 0.0
        self._rejected_since: float | None = None
        self.rejected_total = 0
        """Reports replaced by the estimate, over the gate's life."""
        self.resets_total = 0
        """Jumps taken as the new truth after holding `reset_after_s`."""

    @property
    def rejecting(self) -> bool:
        """Whether the latest report was replaced by the estimate."""
        return self._rejected_since is not None

    def check(self, time_s: float, x: float, y: float, vx: float, vy: float) -> Gated:
        """The position to believe for a report measured at `time_s`."""
        if not all(math.isfinite(v) for v in (time_s, x, y, vx, vy)):
            raise ValueError("a position report must be finite")
        last = self._time_s
        if last is None or time_s < last - 1e-9:  # first, or its clock went back (a reboot)
            return self._accept(time_s, x, y, vx, vy)
        gap = time_s - last
        # Dead reckoning: the mean of the two velocities over the gap.
        ex = self._x + 0.5 * (self._vx + vx) * gap
        ey = self._y + 0.5 * (self._vy + vy) * gap
        if math.hypot(x - ex, y - ey) <= self.margin_m + self.speed_mps * gap:
            return self._accept(time_s, x, y, vx, vy)
        since = self._rejected_since if self._rejected_since is not None else time_s
        if time_s - since >= self.reset_after_s - 1e-9:
            self.resets_total += 1
            return self._accept(time_s, x, y, vx, vy)
        self.rejected_total += 1
        self._time_s, self._x, self._y, self._vx, self._vy = time_s, ex, ey, vx, vy
        self._rejected_since = since
        return Gated(ex, ey, False)

    def _accept(self, time_s: float, x: float, y: float, vx: float, vy: float) -> Gated:
        self._time_s, self._x, self._y, self._vx, self._vy = time_s, x, y, vx, vy
        self._rejected_since = None
        return Gated(x, y, True)
