"""The state every part of a simulated autopilot reads and writes, and what a personality
declares about itself."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from enum import IntEnum
from typing import ClassVar

from agent import frames
from agent.mavlink.codec import Message
from sitl.autopilot.common import statustext
from sitl.autopilot.setpoints import Setpoint
from sitl.params import ParamStore, ParamTable


class VehicleState:
    """One simulated autopilot (system id, component 1): its identity, mode, arming, setpoint,
    parameters, stream intervals and pending STATUSTEXTs. The handler mixins and `VehicleBase`
    build on it; a personality sets the class constants."""

    AUTOPILOT: ClassVar[int]
    """HEARTBEAT autopilot (MAV_AUTOPILOT_*)."""
    FLIGHT_SW_VERSION: ClassVar[int]
    PARAMS: ClassVar[ParamTable]
    DEFAULT_RATES_HZ: ClassVar[Mapping[int, float]]
    LOCAL_FRAMES: ClassVar[frozenset[int]]
    """SET_POSITION_TARGET_LOCAL_NED frames it flies."""
    REFUSED: ClassVar[int]
    """COMMAND_ACK result of a command the present state refuses."""
    COMMAND_LONG_ALT_FRAME: ClassVar[int]
    """How a COMMAND_LONG altitude (takeoff param7) is read."""
    LAND_MODE: ClassVar[int]
    RTL_MODE: ClassVar[int]
    NAN_IS_UNSET: ClassVar[bool]
    """A NaN in an optional command param means 'not given' (PX4, and MAVSDK talking to it)
    rather than a malformed command (ArduPilot)."""
    BOOT_MODE: ClassVar[IntEnum]
    mode: IntEnum
    """The flight mode; its value is the HEARTBEAT custom_mode."""

    def __init__(
        self,
        system_id: int,
        home: frames.GeoPoint,
        ready_after_s: float = 0.0,
        params: ParamStore | None = None,
    ) -> None:
        if not 1 <= system_id <= 250:
            raise ValueError(f"system id {system_id} is outside 1..250")
        if not (math.isfinite(ready_after_s) and ready_after_s >= 0.0):
            raise ValueError("ready_after_s must be a non-negative number")
        self.system_id = system_id
        self.home = home
        self.ready_after_s = ready_after_s
        self.params = params if params is not None else ParamStore(system_id, table=self.PARAMS)
        self.params_version = 0
        self.reboot_requested = False
        """Set by MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN; the fleet then boots a new autopilot."""
        """Bumped on every accepted PARAM_SET, so the fleet re-reads limits and gains."""
        self.counters: Counter[str] = Counter()
        self.mode = self.BOOT_MODE
        self.armed = False
        self.setpoint: Setpoint | None = None
        self._takeoff_alt: float | None = None
        self._alt_hold: float | None = None
        self._rtl_alt = 0.0
        self._rtl_phase = "climb"
        self._landed_since: float | None = None
        self._flown = False
        """Airborne since the last arming."""
        self._intervals: dict[int, float | None] = {
            mid: 1.0 / hz for mid, hz in self.DEFAULT_RATES_HZ.items()
        }
        self._next_due: dict[int, float] = dict.fromkeys(self._intervals, 0.0)
        self._pending: list[Message] = []  # unsolicited messages for every client

    def ready(self, now_s: float) -> bool:
        return now_s >= self.ready_after_s

    def _say(self, severity: int, text: str) -> None:
        self._pending.append(statustext(severity, text))

    def _set_interval(self, msg_id: int, interval_s: float | None, now_s: float) -> None:
        self._intervals[msg_id] = interval_s
        self._next_due[msg_id] = now_s
