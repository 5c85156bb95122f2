"""What the agent learns of its autopilot besides telemetry: its velocity loop, from its
parameters, and whether its pilot has taken it back."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

from agent.mavlink.link import Heartbeat, MavlinkLink
from agent.mavlink.modes import Autopilot, FlightMode, custom_mode
from agent.vehicle import (
    ARDUCOPTER_PARAMS,
    DEFAULT_RESPONSE,
    PX4_PARAMS,
    VelocityResponse,
    response_from_params,
)

log = logging.getLogger(__name__)

PARAM_READ_TIMEOUT_S = 5.0
"""Wall seconds to read the vehicle's velocity-loop parameters before assuming the defaults."""


class OverrideWatch:
    """Tells when the vehicle has left guided mode while the agent flies it: only after a
    heartbeat has shown guided mode since guiding began, so an older heartbeat still carrying
    the previous mode cannot count."""

    def __init__(self, autopilot: Autopilot) -> None:
        self.guided = custom_mode(autopilot, FlightMode.GUIDED)
        self.seen_guided = False

    def taken(self, heartbeat: Heartbeat | None) -> bool:
        if heartbeat is None:
            return False
        if heartbeat.custom_mode == self.guided:
            self.seen_guided = True
            return False
        return self.seen_guided


def read_response(link: MavlinkLink, agent_id: int, idle: Callable[[], None]) -> VelocityResponse:
    """The vehicle's velocity loop from its autopilot's parameters; the stock ArduCopter loop,
    with a warning, when they cannot be read."""
    px4 = link.autopilot is Autopilot.PX4
    names = PX4_PARAMS if px4 else ARDUCOPTER_PARAMS
    values = link.read_params(names, PARAM_READ_TIMEOUT_S, idle)
    response = response_from_params(px4, values)
    if response is None:
        missing = [n for n in names if n not in values]
        log.warning(
            "agent %d: cannot read the vehicle's velocity loop (%s); assuming %s",
            agent_id, ", ".join(missing) or "values out of range", DEFAULT_RESPONSE.source,
        )  # fmt: skip
        return DEFAULT_RESPONSE
    log.info(
        "agent %d: vehicle %s: accel %.2f m/s^2, jerk %.1f m/s^3, lean %.0f deg, speed %.1f m/s"
        " -> MPC lag %.2f s", agent_id, response.source, response.accel_limit_mps2,
        response.jerk_max_mps3, math.degrees(response.lean_max_rad), response.speed_max_mps,
        response.lag_s,
    )  # fmt: skip
    return response
