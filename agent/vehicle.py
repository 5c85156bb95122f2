"""The vehicle as the swarm sees it: the columns of a fleet's state array (eq. 1's x, y, V, psi)
and the closed-loop vehicle's physical limits. The guidance, the SITL's model and the scenario
format share them, so they live on the agent's side."""

from __future__ import annotations

from dataclasses import dataclass

# State columns of the fleet array.
X, Y, SPEED, HEADING = 0, 1, 2, 3
STATE_WIDTH = 4


@dataclass(frozen=True)
class VehicleLimits:
    """Physical limits of the closed-loop vehicle (not of the guidance)."""

    speed_min_mps: float = 0.0
    """Lowest speed the vehicle flies; a multicopter can hover (0)."""
    speed_max_mps: float = 10.0
    """Highest horizontal speed."""
    accel_min_mps2: float = -10.0
    """Strongest deceleration along the flight path (negative)."""
    accel_max_mps2: float = 10.0
    """Strongest acceleration along the flight path."""
    lateral_accel_max_mps2: float = 5.0
    """Largest acceleration normal to the path; bounds the turn rate to a_n / V."""
    turn_rate_max_rps: float = 2.0
    """Turn-rate cap of the flight control system, whatever the speed."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.speed_min_mps < self.speed_max_mps:
            raise ValueError("vehicle limits need 0 <= speed_min_mps < speed_max_mps")
        if not self.accel_min_mps2 < 0.0 < self.accel_max_mps2:
            raise ValueError("vehicle limits need accel_min_mps2 < 0 < accel_max_mps2")
        if self.lateral_accel_max_mps2 <= 0.0 or self.turn_rate_max_rps <= 0.0:
            raise ValueError("vehicle limits need positive lateral acceleration and turn rate")
