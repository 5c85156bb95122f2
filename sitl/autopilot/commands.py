"""COMMAND_LONG / COMMAND_INT: arming, takeoff, mode changes, landing and return, message
intervals and one-off messages, each acked with the result its autopilot would give."""

from __future__ import annotations

from agent.mavlink.codec import Message, dialect
from sitl import telemetry
from sitl.autopilot.common import ACCEPTED, DENIED, FAILED, UNSUPPORTED, Outbox, finite
from sitl.autopilot.setpoints import GLOBAL_AMSL_FRAMES, GLOBAL_REL_FRAMES, LOCAL_FRAMES
from sitl.autopilot.state import VehicleState
from sitl.dynamics import Snapshot

FORCE_DISARM_MAGIC = 21196.0  # COMPONENT_ARM_DISARM param2 that forces a disarm in flight
MAX_TAKEOFF_ALT_M = 1_000.0
MAX_INTERVAL_US = 2**31 - 1  # MESSAGE_INTERVAL's int32 field

Params = tuple[float, ...]
"""A command's param1..param7 (COMMAND_INT's x and y scaled to degrees)."""


class CommandHandling(VehicleState):
    """The command protocol; `VehicleBase` provides the flight core it drives and a
    personality the hooks below."""

    # --- provided by VehicleBase ---------------------------------------------------------

    def set_mode(self, custom_mode: int, snap: Snapshot, now_s: float) -> bool:
        raise NotImplementedError

    def status(self, snap: Snapshot, now_s: float) -> telemetry.VehicleStatus:
        raise NotImplementedError

    def _arm(self, now_s: float) -> int:
        raise NotImplementedError

    def _disarm(self, reason: str) -> None:
        raise NotImplementedError

    # --- personality hooks ---------------------------------------------------------------

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        raise NotImplementedError

    def _do_set_mode(self, p: Params, snap: Snapshot, now_s: float) -> int:
        raise NotImplementedError

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        raise NotImplementedError

    # --- handlers ------------------------------------------------------------------------

    def _ack(self, msg: Message, command: int, result: int, out: Outbox) -> None:
        out.to_sender.append(
            dialect.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        if result != ACCEPTED:
            self.counters[f"command_{command}_result_{result}"] += 1

    def _on_command_long(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        result = self._command(msg.command, p, self.COMMAND_LONG_ALT_FRAME, snap, now_s, out)
        self._ack(msg, msg.command, result, out)

    def _on_command_int(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        result = self._command(msg.command, p, msg.frame, snap, now_s, out)
        self._ack(msg, msg.command, result, out)

    def _mode_result(self, custom_mode: int, snap: Snapshot, now_s: float) -> int:
        return int(ACCEPTED) if self.set_mode(custom_mode, snap, now_s) else int(self.REFUSED)

    def _command(
        self, command: int, p: Params, frame: int, snap: Snapshot, now_s: float, out: Outbox
    ) -> int:
        c = dialect
        if command == c.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(p, snap, now_s)
        if command == c.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], frame, snap, now_s)
        if command == c.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p, snap, now_s)
        if command == c.MAV_CMD_NAV_LAND:
            return self._mode_result(self.LAND_MODE, snap, now_s)
        if command == c.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self._mode_result(self.RTL_MODE, snap, now_s)
        if command == c.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._message_interval_command(p[0], p[1], now_s)
        if command == c.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._report_interval(p[0], out)
        if command == c.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0]) if finite(p[0]) and 0 <= p[0] < 2**24 else -1
            return self._send_now(mid, snap, now_s, out)
        if command == c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._send_now(c.MAVLINK_MSG_ID_AUTOPILOT_VERSION, snap, now_s, out)
        if command == c.MAV_CMD_GET_HOME_POSITION:
            return self._send_now(c.MAVLINK_MSG_ID_HOME_POSITION, snap, now_s, out)
        if command == c.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if p[0] != 1.0:
                return int(UNSUPPORTED)  # only "reboot the autopilot"
            # Done by the fleet once the ack is out, whatever the state: a fault injector's
            # tool (a real autopilot may refuse it in flight). The vehicle comes back
            # disarmed, in its boot mode, its clock from zero, its parameters kept.
            self.reboot_requested = True
            return int(ACCEPTED)
        self.counters["unsupported_commands"] += 1
        return int(UNSUPPORTED)

    def _arm_disarm(self, p: Params, snap: Snapshot, now_s: float) -> int:
        if not finite(p[0]) or not (finite(p[1]) or self.NAN_IS_UNSET):
            return int(DENIED)
        if p[0] == 1.0:
            return self._arm(now_s)
        if p[0] == 0.0:
            if not self.armed:
                return int(ACCEPTED)
            if not snap.on_ground and p[1] != FORCE_DISARM_MAGIC:
                self._say(dialect.MAV_SEVERITY_CRITICAL, "Disarm refused: vehicle is flying")
                return int(self.REFUSED)
            self._disarm("Disarmed by command")
            return int(ACCEPTED)
        return int(UNSUPPORTED)  # ArduPilot's and PX4's answer to another param1

    def _send_now(self, mid: int, snap: Snapshot, now_s: float, out: Outbox) -> int:
        builder = telemetry.BUILDERS.get(mid)
        if builder is None:
            return int(FAILED)  # ArduPilot: a message it cannot send is FAILED
        reply = builder(self.status(snap, now_s), snap, now_s)
        if reply is None:
            return int(FAILED)
        out.to_sender.append(reply)
        return int(ACCEPTED)

    def _report_interval(self, msg_id: float, out: Outbox) -> int:
        mid = int(msg_id) if finite(msg_id) else -1
        if mid not in self._intervals:
            # As ArduPilot: FAILED, and the interval reported as 0 (not available).
            if 0 <= mid < 2**24:
                out.to_sender.append(dialect.MAVLink_message_interval_message(mid, 0))
            return int(FAILED)
        interval = self._intervals[mid]
        us = -1 if interval is None else int(interval * 1e6)
        out.to_sender.append(dialect.MAVLink_message_interval_message(mid, us))
        return int(ACCEPTED)

    def _message_interval_command(self, msg_id: float, interval_us: float, now_s: float) -> int:
        if not finite(msg_id, interval_us):
            return int(DENIED)
        mid = int(msg_id)
        if mid not in self._intervals:
            return int(FAILED)  # as ArduPilot for a message it does not stream
        if interval_us > MAX_INTERVAL_US:
            return int(DENIED)
        if interval_us < 0 and mid == dialect.MAVLINK_MSG_ID_HEARTBEAT:
            # One client must not make the vehicle vanish for every other ground station.
            return int(DENIED)
        if interval_us < 0:
            self._set_interval(mid, None, now_s)
        elif interval_us == 0:
            self._set_interval(mid, 1.0 / self.DEFAULT_RATES_HZ[mid], now_s)
        else:
            self._set_interval(mid, max(interval_us * 1e-6, 1e-3), now_s)
        return int(ACCEPTED)

    def _takeoff_alt_above_home(self, alt: float, frame: int) -> float | None:
        """A takeoff altitude in a frame, as height above home; None for a frame not flown."""
        if frame in GLOBAL_AMSL_FRAMES:
            return alt - self.home.alt_m
        if frame in GLOBAL_REL_FRAMES or frame in LOCAL_FRAMES:
            return alt
        return None
