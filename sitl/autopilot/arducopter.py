"""ArduPilot Copter: Copter's custom-mode numbers and COMMAND_ACK result codes, GUIDED's 3 s
velocity timeout (GUID_TIMEOUT), LAND disarming on touch-down, auto-disarm on the ground after
DISARM_DELAY, and a pre-arm/EKF wait (`ready_after_s`) that refuses arming and position modes
with MAV_RESULT_FAILED. STABILIZE and ALT_HOLD in the air hold position (no pilot sticks)."""

from __future__ import annotations

from enum import IntEnum

from agent.mavlink.codec import Message, dialect
from agent.mavlink.modes import CopterMode
from sitl import telemetry
from sitl.autopilot import setpoints
from sitl.autopilot.base import TARGET_REACHED_M, VehicleBase
from sitl.autopilot.commands import MAX_TAKEOFF_ALT_M, Params
from sitl.autopilot.common import ACCEPTED, DENIED, FAILED, UNSUPPORTED, Outbox, finite
from sitl.dynamics import CommandRow, Snapshot
from sitl.params import ARDUPILOT

NEEDS_POSITION = frozenset(
    {CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.POSHOLD, CopterMode.BRAKE}
)
ARMABLE = frozenset(
    {
        CopterMode.STABILIZE,
        CopterMode.ALT_HOLD,
        CopterMode.GUIDED,
        CopterMode.LOITER,
        CopterMode.POSHOLD,
    }
)
USER_TAKEOFF = frozenset(
    {CopterMode.GUIDED, CopterMode.LOITER, CopterMode.ALT_HOLD, CopterMode.POSHOLD}
)
GUIDED_LIKE = frozenset(
    {CopterMode.GUIDED, CopterMode.LOITER, CopterMode.RTL, CopterMode.POSHOLD, CopterMode.BRAKE}
)


class ArduCopterVehicle(VehicleBase):
    """ArduPilot Copter."""

    AUTOPILOT = dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
    FLIGHT_SW_VERSION = telemetry.FLIGHT_SW_VERSION
    PARAMS = ARDUPILOT
    DEFAULT_RATES_HZ = telemetry.DEFAULT_RATES_HZ
    LOCAL_FRAMES = setpoints.LOCAL_FRAMES
    REFUSED = FAILED
    # COMMAND_LONG altitudes (takeoff) are relative to home, as ArduPilot takes them.
    COMMAND_LONG_ALT_FRAME = dialect.MAV_FRAME_GLOBAL_RELATIVE_ALT
    LAND_MODE = CopterMode.LAND
    RTL_MODE = CopterMode.RTL
    NAN_IS_UNSET = False
    BOOT_MODE = CopterMode.STABILIZE
    mode: CopterMode

    def mode_flags(self) -> int:
        flags = dialect.MAV_MODE_FLAG_STABILIZE_ENABLED | dialect.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in GUIDED_LIKE:
            flags |= dialect.MAV_MODE_FLAG_GUIDED_ENABLED
        return int(flags)

    def _landing(self) -> bool:
        return self.mode == CopterMode.LAND or (
            self.mode == CopterMode.RTL and self._rtl_phase == "land"
        )

    def _ground_disarm(self) -> tuple[float, str] | None:
        if self._landing():
            return 0.0, "Land complete: disarmed"
        delay = self.params["DISARM_DELAY"]
        return (delay, "Auto disarmed on the ground") if delay > 0.0 else None

    def _final_descent_mps(self) -> float:
        return self.params["LAND_SPEED"] / 100.0

    def _fly(self, snap: Snapshot, now_s: float) -> CommandRow:
        if self._takeoff_alt is not None and snap.alt >= self._takeoff_alt - TARGET_REACHED_M:
            self._alt_hold, self._takeoff_alt = self._takeoff_alt, None
        if self.mode == CopterMode.GUIDED:
            return self._guided(snap, now_s)
        if self.mode == CopterMode.RTL:
            return self._rtl(snap)
        if self.mode == CopterMode.LAND:
            return self._land(snap)
        return self._hold(snap)

    def _guided(self, snap: Snapshot, now_s: float) -> CommandRow:
        sp = self.setpoint
        if (
            sp is not None
            and sp.position is None
            and now_s - sp.received_s > self.params["GUID_TIMEOUT"]
        ):
            # ArduPilot's GUIDED timeout: stop and hold when velocity setpoints stop coming.
            self.setpoint = None
            self._alt_hold = None
            self.counters["guided_timeouts"] += 1
            sp = None
        if sp is None:
            return self._hold(snap)
        return self._fly_setpoint(sp, snap, now_s)

    def _mode_refusal(self, mode: IntEnum, now_s: float) -> str | None:
        if mode in NEEDS_POSITION and not self.ready(now_s):
            return f"Mode change to {mode.name} failed: no EKF"
        return None

    def _rtl_return_alt_m(self) -> float:
        return self.params["RTL_ALT"] / 100.0

    def _on_entered(self, mode: IntEnum, snap: Snapshot) -> None:
        self.setpoint = None  # GUIDED starts afresh

    def _arm_refusal(self, now_s: float) -> str | None:
        if not self.ready(now_s):
            return "PreArm: EKF not ready, waiting for position"
        if self.mode not in ARMABLE:
            return f"Arm: Mode {self.mode.name} not armable"
        return None

    def _disarm(self, reason: str) -> None:
        super()._disarm(reason)
        self.setpoint = None

    def _takeoff(self, alt: float, frame: int, snap: Snapshot, now_s: float) -> int:
        above_home = self._takeoff_alt_above_home(alt, frame)
        if above_home is None:
            return int(DENIED)
        if not finite(above_home) or not 0.0 < above_home <= MAX_TAKEOFF_ALT_M:
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: bad altitude")
            return int(DENIED)
        if not self.armed or self.mode not in USER_TAKEOFF or not snap.on_ground:
            self._say(dialect.MAV_SEVERITY_WARNING, "Takeoff refused: arm on ground in GUIDED")
            return int(FAILED)
        self._takeoff_alt = above_home
        self._landed_since = None
        return int(ACCEPTED)

    def _do_set_mode(self, p: Params, snap: Snapshot, now_s: float) -> int:
        if not finite(p[0], p[1]) or p[1] < 0 or p[1] > 2**32:
            return int(DENIED)
        if not int(p[0]) & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(UNSUPPORTED)
        return self._mode_result(int(p[1]), snap, now_s)

    def _on_set_mode(self, msg: Message, snap: Snapshot, now_s: float, out: Outbox) -> None:
        if msg.base_mode & dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._mode_result(msg.custom_mode, snap, now_s)
        else:
            result = int(UNSUPPORTED)
        # ArduPilot acks the SET_MODE message with its message id as the command.
        self._ack(msg, dialect.MAVLINK_MSG_ID_SET_MODE, result, out)

    def _accept_setpoint(self, kind: str) -> bool:
        if self.mode != CopterMode.GUIDED:
            self.counters["setpoint_not_guided"] += 1
            return False
        self.counters[kind] += 1
        return True
