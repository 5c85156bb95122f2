"""PX4 multicopter: custom_mode = main_mode << 16 | sub_mode << 24 (px4_custom_mode.h), booting
in Hold (AUTO.LOITER); OFFBOARD only while setpoints arrive within COM_OF_LOSS_T, and left for
the COM_OBL_RC_ACT failsafe when they stop (after COM_FAIL_ACT_T in Hold, as PX4 gives a pilot
time to take over); NAV_TAKEOFF to an AMSL altitude (at least MIS_TAKEOFF_ALT) in AUTO.TAKEOFF,
then Hold; auto-disarm COM_DISARM_PRFLT after arming without a takeoff and COM_DISARM_LAND after
landing; refusals acked TEMPORARILY_REJECTED, as PX4's commander does. It refuses to arm in its
manual modes without manual control (there are no pilot sticks here)."""

from __future__ import annotations

import math
from enum import IntEnum

from agent.mavlink.codec import Message, dialect
from agent.mavlink.modes import (
    PX4_AUTO_MODES,
    PX4_MANUAL_MODES,
    PX4_NEEDS_POSITION,
    PX4_NO_ARMING,
    Px4Mode,
    px4_requested_mode,
)
from sitl import telemetry
from sitl.autopilot.base import TARGET_REACHED_M, VehicleBase
from sitl.autopilot.commands import MAX_TAKEOFF_ALT_M, Params
from sitl.autopilot.common import ACCEPTED, DENIED, TEMPORARILY_REJECTED, Outbox, finite
from sitl.autopilot.setpoints import PX4_LOCAL_FRAMES, Setpoint
from sitl.dynamics import CommandRow, Snapshot
from sitl.params import PX4

# COM_OBL_RC_ACT / NAV_RCL_ACT values that name an automatic mode.
_PX4_OFFBOARD_LOSS = {3: Px4Mode.AUTO_RTL, 4: Px4Mode.AUTO_LAND, 5: Px4Mode.AUTO_LOITER}
_PX4_MANUAL_LOSS = {1: Px4Mode.AUTO_LOITER, 2: Px4Mode.AUTO_RTL, 3: Px4Mode.AUTO_LAND}


class Px4Vehicle(VehicleBase):
    """PX4 multicopter. Setpoints are recorded in every mode (they are PX4's offboard signal)
    and flown in OFFBOARD; without RC, a manual offboard-loss action falls to NAV_RCL_ACT, as
    PX4 does since its fix of offboard-to-Position without RC (PR 26289)."""

    AUTOPILOT = dialect.MAV_AUTOPILOT_PX4
    FLIGHT_SW_VERSION = telemetry.PX4_FLIGHT_SW_VERSION
    PARAMS = PX4
    DEFAULT_RATES_HZ = telemetry.PX4_DEFAULT_RATES_HZ
    LOCAL_FRAMES = PX4_LOCAL_FRAMES
    REFUSED = TEMPORARILY_REJECTED
    COMMAND_LONG_ALT_FRAME = dialect.MAV_FRAME_GLOBAL  # PX4's NAV_TAKEOFF param7 is AMSL
    LAND_MODE = Px4Mode.AUTO_LAND
    RTL_MODE = Px4Mode.AUTO_RTL
    NAN_IS_UNSET = True
    BOOT_MODE = Px4Mode.AUTO_LOITER  # PX4's commander starts in Hold
    mode: Px4Mode
    _failsafe_pending: tuple[Px4Mode, float] | None = None
    """The failsafe action waiting out COM_FAIL_ACT_T in Hold, and when it is due."""

    def mode_flags(self) -> int:
        f = dialect
        flags = f.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in PX4_MANUAL_MODES:
            flags |= f.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in PX4_NEEDS_POSITION:
            flags |= f.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.mode in PX4_AUTO_MODES:
            flags |= f.MAV_MODE_FLAG_AUTO_ENABLED
        return int(flags)

    def offboard_signal(self, now_s: float) -> bool:
        """PX4's offboard 'proof of life': a setpoint younger than COM_OF_LOSS_T."""
        sp = self.setpoint
        return sp is not None and now_s < sp.received_s + self.params["COM_OF_LOSS_T"]

    def _target(self) -> Setpoint | None:
        return self.setpoint if self.mode == Px4Mode.OFFBOARD else None

    def _landing(self) -> bool:
        return self.mode == Px4Mode.AUTO_LAND or (
            self.mode == Px4Mode.AUTO_RTL and self._rtl_phase == "land"
        )

    def _ground_disarm(self) -> tuple[float, str] | None:
        if self._flown:
            delay, reason = self.params["COM_DISARM_LAND"], "Landing detected: disarmed"
        else:
            delay, reason = self.params["COM_DISARM_PRFLT"], "No takeoff after arming: disarmed"
        return (delay, reason) if delay > 0.0 else None

    def _final_descent_mps(self) -> float:
        return self.params["MPC_LAND_SPEED"]

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        if self.mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            self._offboard_lost(snap, now_s)
        pending = self._failsafe_pending
        if pending is not None and now_s >= pending[1]:
            self._failsafe_pending = None
            self._say(dialect.MAV_SEVERITY_CRITICAL, f"Failsafe: {pending[0].name}")
            self._enter(pending[0], snap)
        if self.mode == Px4Mode.AUTO_TAKEOFF:
            return self._takeoff_climb(snap)
        if self.mode == Px4Mode.OFFBOARD and self.setpoint is not None:
            return self._fly_setpoint(self.setpoint, snap, now_s)
        if self.mode == Px4Mode.AUTO_RTL:
            return self._rtl(snap)
        if self.mode == Px4Mode.AUTO_LAND:
            return self._land(snap)
        return self._hold(snap)

    def _offboard_lost(self, snap: Snapshot, now_s: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        mode = _PX4_OFFBOARD_LOSS.get(action)
        if mode is None:  # a manual mode: no RC here, so the manual-control-loss action
            mode = _PX4_MANUAL_LOSS[int(self.params["NAV_RCL_ACT"])]
        self.counters["offboard_loss_failsafes"] += 1
        delay = self.params["COM_FAIL_ACT_T"]
        if delay > 0.0 and mode != Px4Mode.AUTO_LOITER:
            # PX4 holds first, so a pilot (or the GCS) can take over before the action.
            self._say(
                dialect.MAV_SEVERITY_CRITICAL,
                f"Offboard signal lost: hold, failsafe {mode.name} in {delay:g} s",
            )
            self._enter(Px4Mode.AUTO_LOITER, snap)
            self._failsafe_pending = (mode, now_s + delay)
            return
        self._say(dialect.MAV_SEVERITY_CRITICAL, f"Offboard signal lost: failsafe {mode.name}")
        self._enter(mode, snap)

    def _takeoff_climb(self, snap: Snapshot) -> CommandRow:
        target = self._takeoff_alt
        if target is None or snap.alt >= target - TARGET_REACHED_M:
            self._enter(Px4Mode.AUTO_LOITER, snap)  # PX4 holds once up
            self._alt_hold = target
            return self._hold(snap)
        # Straight up at MPC_TKO_SPEED, slowing into the altitude through the altitude loop.
        tau = self.params.gains().tau_alt_s
        climb = min(self.params["MPC_TKO_SPEED"], (target - snap.alt) / tau)
        return CommandRow(climb_rate=climb)

    def _takeoff_target(self, above_home: float, snap: Snapshot) -> float:
        """PX4's takeoff altitude: the one asked for but at least MIS_TAKEOFF_ALT (also for no
        altitude, NaN), and never below the present one."""
        least = self.params["MIS_TAKEOFF_ALT"]
        target = above_home if math.isfinite(above_home) and above_home > least else least
        return max(target, snap.alt)

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        reason = None
        if mode in PX4_NEEDS_POSITION and not self.ready(now_s):
            reason = "no position estimate yet"
        elif mode == Px4Mode.AUTO_MISSION:
            reason = "no mission"
        elif mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            reason = "no offboard setpoints"
        return f"{mode.name} refused: {reason}" if reason is not None else None

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_RETURN_ALT"]

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        # The setpoint record stays: it is the offboard signal, whatever the mode.
        self._failsafe_pending = None  # any mode change (a pilot's) ends a failsafe's hold
        if mode == Px4Mode.AUTO_TAKEOFF:
            self._takeoff_alt = self._takeoff_target(math.nan, snap)

    def _arm_refusal(self, now_s: float) -> str | None:
        if not self.ready(now_s):
            return "Arming denied: no position estimate yet"
        if self.mode in PX4_NO_ARMING:
            return f"Arming denied: {self.mode.name} prevents arming"
        if self.mode in PX4_MANUAL_MODES:
            return "Arming denied: no manual control input"
        if self.mode == Px4Mode.OFFBOARD and not self.offboard_signal(now_s):
            return "Arming denied: no offboard setpoints"
        return None

    def set_mode(self, custom_mode: int, snap: Snapshot, now_s: float) -> bool:
        accepted = super().set_mode(custom_mode, snap, now_s)
        if accepted:  # someone chose a mode, even the Hold it is in: theirs, no failsafe action
            self._failsafe_pending = None
        return accepted

    def _disarm(self, reason: str) -> None:
        super()._disarm(reason)
        self._failsafe_pending = None  # or the next arming would fly it at once
        # After landing PX4 falls back to Hold rather than stay in a mode it cannot arm in.
        if self.mode in PX4_NO_ARMING or self.mode == Px4Mode.AUTO_TAKEOFF:
            self.mode = Px4Mode.AUTO_LOITER  # (the resets of a mode change are done)

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        above_home = self._takeoff_alt_above_home(alt, frame)
        if above_home is None:
            return int(DENIED)
        if above_home > MAX_TAKEOFF_ALT_M:  # NaN and a low altitude mean MIS_TAKEOFF_ALT
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: altitude too high")
            return int(DENIED)
        # Disarmed, this only selects AUTO.TAKEOFF: arming in it then takes off.
        if not self.set_mode(Px4Mode.AUTO_TAKEOFF, snap, now_s):
            return int(self.REFUSED)
        self._takeoff_alt = self._takeoff_target(above_home, snap)
        self._landed_since = None
        return int(ACCEPTED)

    def _do_set_mode(self, p: Params, snap: Snapshot, now_s: float) -> int:
        if not finite(p[0], p[1]):
            return int(DENIED)
        # PX4 reads the three params as bytes; an unset sub mode (NaN) is none.
        sub = int(p[2]) & 0xFF if finite(p[2]) else 0
        mode, valid = px4_requested_mode(int(p[0]) & 0xFF, int(p[1]) & 0xFF, sub)
        if not valid:
            self._say(dialect.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return int(self.REFUSED)
        if mode is None:
            self.counters["unknown_mode"] += 1
            return int(ACCEPTED)  # as PX4: nothing to change, and not refused
        return self._mode_result(mode, snap, now_s)

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        # PX4 turns SET_MODE into DO_SET_MODE (main and sub mode from custom_mode) and acks that.
        custom = int(msg.custom_mode)
        p = (float(msg.base_mode), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF))
        self._ack(msg, dialect.MAV_CMD_DO_SET_MODE, self._do_set_mode(p, snap, now_s), out)

    def _accept_setpoint(self, kind: str) -> bool:
        self.counters[kind] += 1
        return True

    def _on_request_data_stream(
        self, msg: Message, snap: Snapshot, now_s: float, out: Outbox
    ) -> None:
        self.counters["ignored_REQUEST_DATA_STREAM"] += 1  # PX4 knows SET_MESSAGE_INTERVAL only
