"""`VehicleBase`: the flight core every simulated autopilot shares.

Modes, arming, the closed-loop flight of a setpoint, hold, return and land, the telemetry
streams and the dispatch of incoming messages to the handlers (`CommandHandling`,
`ServiceHandling`, the setpoint handlers here). A personality (`sitl.autopilot.arducopter`,
`sitl.autopilot.px4`) supplies its modes and the hooks below.
"""

from __future__ import annotations

import math
from enum import IntEnum
from functools import cached_property

from agent.mavlink.codec import Message, dialect
from sitl import telemetry
from sitl.autopilot import setpoints
from sitl.autopilot.commands import CommandHandling
from sitl.autopilot.common import ACCEPTED, Handler, Outbox
from sitl.autopilot.services import ServiceHandling
from sitl.autopilot.setpoints import Setpoint
from sitl.dynamics import MOTORS_OFF, CommandRow, Snapshot

POSITION_TAU_S = 1.0  # position loop near the point: commanded speed = distance / tau
POSITION_BRAKE_SHARE = 0.5  # farther out it asks for a speed it can shed at this share of the
# velocity loop's acceleration (that loop lags, so it needs the margin), as ArduCopter's
# position controller does with its square-root controller
LAND_FAST_ABOVE_M = 10.0  # above it landing descends at the descent limit (ArduPilot, PX4 alike)
CLIMB_HOLD_EPS_MPS = 1e-3  # a commanded climb rate this small means "hold altitude"
TARGET_REACHED_M = 0.1  # a takeoff is done this close below its altitude


class VehicleBase(CommandHandling, ServiceHandling):
    """What every simulated autopilot shares; a personality subclass supplies its modes,
    arming, takeoff and the hooks below (and those of `CommandHandling`)."""

    # --- personality hooks ---------------------------------------------------------------

    @property
    def custom_mode(self) -> int:
        return int(self.mode)

    def mode_flags(self) -> int:
        """HEARTBEAT base_mode flags of the present mode (besides custom-mode and armed)."""
        raise NotImplementedError

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        """Why the autopilot would refuse to switch to `mode` now (a STATUSTEXT); None: it
        would not."""
        raise NotImplementedError

    def _rtl_return_alt_m(self) -> float:
        raise NotImplementedError

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        """What entering `mode` sets up besides the shared resets."""
        raise NotImplementedError

    def _landing(self) -> bool:
        raise NotImplementedError

    def _ground_disarm(self) -> tuple[float, str] | None:
        """(delay, reason) of the auto-disarm of a vehicle on the ground; None: none."""
        raise NotImplementedError

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        """The armed vehicle's mode logic and command for this tick."""
        raise NotImplementedError

    def _arm_refusal(self, now_s: float) -> str | None:
        raise NotImplementedError

    def _accept_setpoint(self, kind: str) -> bool:
        raise NotImplementedError

    def _final_descent_mps(self) -> float:
        """Descent rate of a landing below LAND_FAST_ABOVE_M."""
        raise NotImplementedError

    def _target(self) -> Setpoint | None:
        """The setpoint being flown (echoed in POSITION_TARGET_LOCAL_NED)."""
        return self.setpoint

    # --- status --------------------------------------------------------------------------

    def landed_state(self, snap: Snapshot) -> int:
        if not self.armed or (snap.on_ground and self._takeoff_alt is None):
            return int(dialect.MAV_LANDED_STATE_ON_GROUND)
        if self._takeoff_alt is not None:
            return int(dialect.MAV_LANDED_STATE_TAKEOFF)
        if self._landing():
            return int(dialect.MAV_LANDED_STATE_LANDING)
        return int(dialect.MAV_LANDED_STATE_IN_AIR)

    def status(self, snap: Snapshot, now_s: float) -> telemetry.VehicleStatus:
        target = self._target()
        return telemetry.VehicleStatus(
            system_id=self.system_id,
            home=self.home,
            custom_mode=self.custom_mode,
            mode_flags=self.mode_flags(),
            armed=self.armed,
            ready=self.ready(now_s),
            landed_state=self.landed_state(snap),
            target=target.echo if target is not None else None,
            autopilot=self.AUTOPILOT,
            flight_sw_version=self.FLIGHT_SW_VERSION,
            param_capability=self.params.table.param_capability,
            glitch_east_m=self.params["SIM_GPS_GLITCH_E"],
            glitch_north_m=self.params["SIM_GPS_GLITCH_N"],
        )

    # --- telemetry -----------------------------------------------------------------------

    def telemetry(self, snap: Snapshot, now_s: float) -> list[Message]:
        """Messages due at now_s (streams), plus any pending unsolicited ones."""
        out, self._pending = self._pending, []
        status: telemetry.VehicleStatus | None = None
        for mid, interval in self._intervals.items():
            if interval is None or now_s < self._next_due[mid]:
                continue
            due = self._next_due[mid] + interval
            self._next_due[mid] = due if due > now_s else now_s + interval
            status = status or self.status(snap, now_s)
            msg = telemetry.BUILDERS[mid](status, snap, now_s)
            if msg is not None:
                out.append(msg)
        return out

    # --- control -------------------------------------------------------------------------

    def control(self, snap: Snapshot, now_s: float) -> CommandRow:
        """Advance the mode logic to now_s and return this tick's closed-loop command."""
        if not self.armed or self._auto_disarm(snap, now_s):
            return MOTORS_OFF
        self._flown = self._flown or not snap.on_ground
        return self._fly(snap, now_s)

    def _auto_disarm(self, snap: Snapshot, now_s: float) -> bool:
        if not snap.on_ground or self._takeoff_alt is not None:
            self._landed_since = None
            return False
        if self._landed_since is None:
            self._landed_since = now_s
        rule = self._ground_disarm()
        if rule is not None and now_s - self._landed_since >= rule[0]:
            self._disarm(rule[1])
            return True
        return False

    def _vertical_hold(self, snap: Snapshot) -> float:
        if self._takeoff_alt is not None:
            return self._takeoff_alt
        if self._alt_hold is None:
            self._alt_hold = snap.alt
        return self._alt_hold

    def _hold(self, snap: Snapshot) -> CommandRow:
        return CommandRow(alt_target=self._vertical_hold(snap))

    def _towards(self, snap: Snapshot, east: float, north: float) -> tuple[float, float, float]:
        """Velocity to fly to a point and stop there: distance / tau close in, farther out the
        speed from which the vehicle can still brake to the point, capped at the speed limit."""
        de, dn = east - snap.east, north - snap.north
        dist = math.hypot(de, dn)
        if dist < 0.05:
            return 0.0, 0.0, dist
        brake = POSITION_BRAKE_SHARE * self.params.gains().accel_max_mps2
        linear = brake * POSITION_TAU_S**2  # where distance / tau and the braking curve meet
        speed = (
            dist / POSITION_TAU_S
            if dist <= linear
            else math.sqrt(2.0 * brake * (dist - 0.5 * linear))
        )
        speed = min(self.params.speed_max_mps(), speed)
        return de / dist * speed, dn / dist * speed, dist

    def _fly_setpoint(self, sp: Setpoint, snap: Snapshot, now_s: float) -> CommandRow:
        """The command that flies a setpoint: a position (with its velocity as feed-forward),
        or a velocity (climb rate 0 holds the altitude)."""
        ve = vn = 0.0
        alt_t, climb = math.nan, 0.0
        if sp.position is not None:
            ve, vn, _ = self._towards(snap, sp.position[0], sp.position[1])
            if sp.velocity is not None:
                ve, vn = ve + sp.velocity[0], vn + sp.velocity[1]
            # The altitude flown to is the one held after: ArduPilot's position controller
            # keeps its vertical target when velocity setpoints follow with vz = 0.
            alt_t = self._alt_hold = sp.position[2]
        elif sp.velocity is not None:
            ve, vn, up = sp.velocity
            if abs(up) > CLIMB_HOLD_EPS_MPS:
                climb, self._alt_hold = up, None
            else:
                alt_t = self._vertical_hold(snap)
        if self._takeoff_alt is not None:  # finish the takeoff climb before vertical setpoints
            alt_t, climb = self._takeoff_alt, 0.0
        yaw_t = sp.yaw if sp.yaw is not None else math.nan
        yaw_rate = sp.yaw_rate if sp.yaw is None and sp.yaw_rate is not None else 0.0
        return CommandRow(ve, vn, alt_t, climb, yaw_t, yaw_rate)

    def _begin_rtl(self, snap: Snapshot, return_alt_m: float) -> None:
        self._rtl_alt = max(return_alt_m, snap.alt)
        self._rtl_phase = "land" if snap.on_ground else "climb"

    def _rtl(self, snap: Snapshot) -> CommandRow:
        if self._rtl_phase == "climb":
            if snap.alt >= self._rtl_alt - 0.2:
                self._rtl_phase = "return"
            else:
                return CommandRow(alt_target=self._rtl_alt)
        if self._rtl_phase == "return":
            ve, vn, dist = self._towards(snap, 0.0, 0.0)
            if dist < 0.5 and snap.speed < 0.3:
                self._rtl_phase = "land"
            else:
                return CommandRow(ve, vn, alt_target=self._rtl_alt)
        ve, vn, _ = self._towards(snap, 0.0, 0.0)
        return CommandRow(ve, vn, climb_rate=-self._descent_rate(snap))

    def _descent_rate(self, snap: Snapshot) -> float:
        if snap.alt > LAND_FAST_ABOVE_M:
            return self.params.gains().descent_max_mps
        return self._final_descent_mps()

    def _land(self, snap: Snapshot) -> CommandRow:
        return CommandRow(climb_rate=-self._descent_rate(snap))

    # --- modes ---------------------------------------------------------------------------

    def set_mode(self, custom_mode: int, snap: Snapshot, now_s: float) -> bool:
        """Switch flight mode as the autopilot would; False (and a STATUSTEXT) if refused."""
        try:
            mode = type(self.BOOT_MODE)(custom_mode)
        except ValueError:
            self.counters["unknown_mode"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, f"Unknown flight mode {custom_mode}")
            return False
        refusal = self._mode_refusal(mode, now_s)
        if refusal is not None:
            self.counters["mode_refused"] += 1
            self._say(dialect.MAV_SEVERITY_WARNING, refusal)
            return False
        self._enter(mode, snap)
        return True

    def _enter(self, mode: IntEnum, snap: Snapshot) -> None:
        """Switch to `mode` (already checked); staying in it changes nothing."""
        if mode == self.mode:
            return
        self.mode = mode
        self._takeoff_alt = None
        self._alt_hold = None
        if mode == self.RTL_MODE:
            self._begin_rtl(snap, self._rtl_return_alt_m())
        self._on_entered(mode, snap)

    # --- arming --------------------------------------------------------------------------

    def _arm(self, now_s: float) -> int:
        if self.armed:
            return int(ACCEPTED)
        refusal = self._arm_refusal(now_s)
        if refusal is not None:
            self._say(dialect.MAV_SEVERITY_CRITICAL, refusal)
            return int(self.REFUSED)
        self.armed = True
        self._flown = False
        self._landed_since = now_s
        self._alt_hold = None
        return int(ACCEPTED)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._flown = False
        self._takeoff_alt = None
        self._alt_hold = None
        self._landed_since = None
        self._say(dialect.MAV_SEVERITY_INFO, reason)

    # --- incoming messages ---------------------------------------------------------------

    @cached_property
    def _handlers(self) -> dict[str, Handler]:
        """Message type -> this vehicle's handler (bound, so a personality's override)."""
        return {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_position_target_global,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "TIMESYNC": self._on_timesync,
        }

    def is_for_me(self, msg: Message) -> bool:
        target = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return target in (0, self.system_id) and component in (0, 1)

    def handle(self, msg: Message, snap: Snapshot, now_s: float) -> Outbox:
        """React to one decoded message; unknown or malformed input is counted, never raised."""
        out = Outbox()
        kind = msg.get_type()
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == 1:
            self.counters["own_echo"] += 1
            return out
        if not self.is_for_me(msg):
            self.counters["other_target"] += 1
            return out
        handler = self._handlers.get(kind)
        if handler is None:
            if kind != "HEARTBEAT":
                self.counters["ignored_" + kind] += 1
            return out
        handler(msg, snap, now_s, out)
        out.to_all.extend(self._pending)
        self._pending = []
        return out

    # --- setpoints -----------------------------------------------------------------------

    def _on_position_target_local(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        self._take_target(msg, setpoints.local_target(msg, snap, self.LOCAL_FRAMES), now_s)

    def _on_position_target_global(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        self._take_target(msg, setpoints.global_target(msg, self.home), now_s)

    def _take_target(
        self, msg: Message, target: setpoints.Target | setpoints.Refusal, now_s: float
    ) -> None:
        if isinstance(target, setpoints.Refusal):
            self.counters[target.value] += 1
        elif self._accept_setpoint("setpoints"):
            self.setpoint = setpoints.accepted_setpoint(msg, target, now_s)
