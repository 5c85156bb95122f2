"""Simulated multicopter autopilots: flight modes, arming, setpoints, parameters, streams.

Pure: decoded MAVLink messages and the vehicle's kinematic snapshot go in with the simulated time;
replies and one tick's closed-loop command (`sitl.dynamics.CommandRow`) come out. No sockets, no
clocks (see `sitl.fleet`). `VehicleBase` (`base`) is what every personality shares: telemetry
streams and the closed-loop flight of a setpoint, hold, return and land, with the command
protocol (`commands`), setpoint parsing (`setpoints`), the parameter protocol and the
housekeeping messages (`services`). Each personality behaves like its autopilot where a client
can tell: `ArduCopterVehicle` (`arducopter`) and `Px4Vehicle` (`px4`).

Simplifications: roll and pitch are only the tilt that makes the horizontal acceleration; there
are no pilot sticks, so manual modes in the air hold position (ArduPilot's STABILIZE and
ALT_HOLD; PX4 refuses to arm in its manual modes without manual control, and so does this);
hold-like modes brake and hold where they stop; message rates are per vehicle, not per link.
"""

from __future__ import annotations

from sitl.autopilot.arducopter import ArduCopterVehicle
from sitl.autopilot.base import VehicleBase
from sitl.autopilot.common import Outbox
from sitl.autopilot.px4 import Px4Vehicle
from sitl.autopilot.setpoints import Setpoint
from sitl.dynamics import CommandRow

VEHICLE_CLASSES: dict[str, type[VehicleBase]] = {"ardupilot": ArduCopterVehicle, "px4": Px4Vehicle}
"""Personality name (sitl-fleet --autopilot) -> vehicle class."""

__all__ = [
    "VEHICLE_CLASSES",
    "ArduCopterVehicle",
    "CommandRow",
    "Outbox",
    "Px4Vehicle",
    "Setpoint",
    "VehicleBase",
]
