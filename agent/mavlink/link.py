"""The agent's MAVLink connection to its autopilot: the socket shell around the pure converters.

`mavutil` is used only for its transports (udp:, udpin:, udpout:, tcp:, serial), and its
connection's codec is replaced by our own MAVLink 2 instance of the dialect chosen in
`agent.mavlink.codec`, so no module globals or the MAVLINK20 environment variable decide the
protocol; that codec also signs what the agent sends and, with a key, refuses what the vehicle
sends unsigned, wrongly signed or replayed (counted in `counters`, logged at most every 5 s).
`MavlinkLink` owns the connection: heartbeat wait, stream requests, commands checked
against COMMAND_ACK with retries and deadlines, and setpoints. Every wait takes an `idle`
callback that runs between polls, so the caller can publish, stream setpoints or cancel (by
raising).
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from pymavlink import mavutil

from agent.mavlink.codec import (
    MavCodec,
    Message,
    RefusalLog,
    SigningConfig,
    describe_refusals,
    dialect,
)
from agent.mavlink.messages import (
    ACCEPTED,
    AGENT_COMPONENT_ID,
    AUTOPILOT_COMPONENT_ID,
    HOVER_PERIOD_MS,
    IN_PROGRESS,
    LEGACY_STREAMS,
    OFFBOARD_PRESTREAM_MS,
    RETRYABLE,
    STATUS_STREAMED,
    STREAMED,
    PositionFix,
    command_long,
    companion_heartbeat,
    param_name,
    position_fix,
    position_hold_setpoint,
    velocity_setpoint,
)
from agent.mavlink.modes import Autopilot, FlightMode, autopilot_of, custom_mode, set_mode_params

log = logging.getLogger(__name__)


class LinkError(RuntimeError):
    """The vehicle did not do what was asked before the deadline; the message says what."""


# --- the socket shell --------------------------------------------------------------------------


@dataclass
class Heartbeat:
    autopilot: Autopilot | None
    custom_mode: int
    armed: bool
    received_s: float


class ShutdownError(Exception):
    """Raised by an `idle` callback to abandon a wait (shutdown)."""


Idle = Callable[[], None]


def _no_idle() -> None:
    return None


class MavlinkLink:
    """One MAVLink connection to one vehicle (`target_system`, component 1).

    `clock` is the wall clock for deadlines and retries (monotonic seconds); vehicle time comes
    from the telemetry itself. `signing`: MAVLink 2 signing of the link (every packet sent is
    signed; only validly signed packets are taken from the vehicle, bar the codec's
    unsigned-allowed radio messages); `wall_clock` dates its signatures (Unix seconds)."""

    def __init__(
        self,
        connection: str,
        target_system: int,
        source_system: int,
        baud: int = 115200,
        clock: Callable[[], float] = time.monotonic,
        signing: SigningConfig | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.target_system = target_system
        self.source_system = source_system
        self.clock = clock
        try:
            self._conn = mavutil.mavlink_connection(
                connection, baud=baud, source_system=source_system,
                source_component=AGENT_COMPONENT_ID, autoreconnect=True,
            )  # fmt: skip
        except Exception as exc:  # pymavlink raises anything from serial, socket or parsing
            raise LinkError(f"cannot open MAVLink connection {connection!r}: {exc}") from exc
        self._codec = MavCodec(source_system, AGENT_COMPONENT_ID, signing, wall_clock)
        # mavutil's own codec (and dialect globals) stay unused: ours encodes and decodes.
        self._conn.mav = dialect.MAVLink(self._conn, source_system, AGENT_COMPONENT_ID)
        # A UDP read is one datagram, decoded on its own; TCP and serial are byte streams.
        self._datagrams = isinstance(self._conn, mavutil.mavudp)
        self.refusals = RefusalLog()
        self._confirmation = 0
        self.heartbeat: Heartbeat | None = None
        self.fix: PositionFix | None = None
        self.fix_received_s = -math.inf
        """Wall time the latest fix arrived (for tick latency)."""
        self.yaw: float | None = None
        self.landed_state: int | None = None
        self._acks: deque[tuple[int, int]] = deque(maxlen=64)
        self.param_values: dict[str, float] = {}
        """Every parameter the autopilot has sent, by name (float-valued parameters only are
        read: an integer in PX4's bytewise encoding would need its type)."""
        self.counters: Counter[str] = Counter()
        self._last_heartbeat_sent = -math.inf
        self._setpoint_sent_ms: int | None = None
        """Vehicle time (time_boot_ms) of the latest setpoint sent."""

    @property
    def signing_enabled(self) -> bool:
        return self._codec.signing_enabled

    def close(self) -> None:
        if self.refusals.total:
            log.warning(
                "vehicle %d: signing refused %s packet(s) in all on this link",
                self.target_system, describe_refusals(self.refusals.total),
            )  # fmt: skip
        with contextlib.suppress(Exception):
            self._conn.close()

    # --- I/O -----------------------------------------------------------------------------------

    def send(self, msg: Message) -> None:
        try:
            self._conn.write(self._codec.encode(msg))
        except OSError as exc:  # e.g. nobody listening yet on udpout; the next tick retries
            self.counters["send_errors"] += 1
            log.debug("mavlink send failed: %s", exc)

    def _read(self, timeout_s: float) -> bytes:
        fd = getattr(self._conn, "fd", None)
        if fd is not None:
            try:
                ready, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
            except (OSError, ValueError):
                ready = []
            if not ready:
                return b""
        try:
            data = self._conn.recv()
        except Exception:  # a closed or broken transport; autoreconnect handles tcp
            self.counters["bad"] += 1
            return b""
        if not data and fd is None:
            time.sleep(min(timeout_s, 0.005))  # transports without a file descriptor
        return bytes(data) if data else b""

    def poll(self, timeout_s: float) -> list[Message]:
        """Receive what arrives within timeout_s (returning once something did), update the
        telemetry, and keep our companion heartbeat going (1 Hz)."""
        now = self.clock()
        if now - self._last_heartbeat_sent >= 1.0:
            self._last_heartbeat_sent = now
            self.send(companion_heartbeat())
        out: list[Message] = []
        data = self._read(timeout_s)
        while data:
            received = self.clock()
            result = self._codec.decode(data) if self._datagrams else self._codec.feed(data)
            self.counters["bad"] += result.bad + result.unknown
            if result.refused:
                self._refused(result.refused, received)
            for msg in result.messages:
                if self._accept(msg, received):
                    out.append(msg)
            data = self._read(0.0)
        return out

    def _refused(self, refused: Counter[str], now: float) -> None:
        self.counters.update(refused)
        self.refusals.add(refused)
        told = self.refusals.due(now)
        if told:
            log.warning(
                "vehicle %d: signing refused %s packet(s)%s", self.target_system,
                describe_refusals(told),
                "; is signing set up on the autopilot, with this key?"
                if self.counters["messages"] == 0 else "",
            )  # fmt: skip

    def _accept(self, msg: Message, received_s: float) -> bool:
        kind = msg.get_type()
        if msg.get_srcSystem() != self.target_system:
            self.counters["other_system"] += 1
            return False
        self.counters["messages"] += 1
        if msg.get_srcComponent() != AUTOPILOT_COMPONENT_ID:
            return True
        if kind == "GLOBAL_POSITION_INT":
            fix = position_fix(msg)
            if fix is not None:
                self.fix, self.fix_received_s = fix, received_s
        elif kind == "ATTITUDE":
            if math.isfinite(msg.yaw):
                self.yaw = float(msg.yaw)
        elif kind == "HEARTBEAT":
            if msg.type != dialect.MAV_TYPE_GCS:
                self.heartbeat = Heartbeat(
                    autopilot_of(msg),
                    int(msg.custom_mode),
                    bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED),
                    received_s,
                )
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state)
        elif kind == "COMMAND_ACK":
            if int(getattr(msg, "target_system", 0)) in (0, self.source_system):
                self._acks.append((int(msg.command), int(msg.result)))
        elif kind == "PARAM_VALUE":
            name = param_name(msg.param_id)
            if name and math.isfinite(msg.param_value):
                self.param_values[name] = float(msg.param_value)
        elif kind == "STATUSTEXT":
            text = bytes(msg.text).split(b"\0", 1)[0] if isinstance(msg.text, bytes) else msg.text
            log.info("vehicle %d: %s", self.target_system, str(text).strip())
        return True

    def wait(self, condition: Callable[[], bool], timeout_s: float, what: str, idle: Idle) -> None:
        """Poll until condition() holds; LinkError naming `what` at the deadline."""
        deadline = self.clock() + timeout_s
        while not condition():
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                raise LinkError(f"vehicle {self.target_system}: no {what} within {timeout_s:g} s")
            self.poll(min(remaining, 0.05))
            idle()

    # --- protocol ------------------------------------------------------------------------------

    @property
    def autopilot(self) -> Autopilot:
        hb = self.heartbeat
        return hb.autopilot if hb is not None and hb.autopilot is not None else Autopilot.ARDUPILOT

    def wait_heartbeat(self, timeout_s: float, idle: Idle = _no_idle) -> Heartbeat:
        self.wait(lambda: self.heartbeat is not None, timeout_s, "heartbeat", idle)
        assert self.heartbeat is not None
        return self.heartbeat

    def command(
        self,
        command: int,
        params: Iterable[float] = (),
        timeout_s: float = 10.0,
        retry_s: float = 1.0,
        idle: Idle = _no_idle,
    ) -> int:
        """COMMAND_LONG until ACCEPTED, retried every retry_s on no answer or a retryable
        refusal; returns ACCEPTED or raises LinkError with the last result."""
        params = tuple(params)
        deadline = self.clock() + timeout_s
        last: int | None = None
        attempt = 0
        while self.clock() < deadline:
            self._acks.clear()
            self.send(command_long(self.target_system, command, params, attempt))
            attempt += 1
            # After a retryable refusal this waits out retry_s too, rather than spin on it.
            resend_at = min(self.clock() + retry_s, deadline)
            while self.clock() < resend_at:
                self.poll(min(resend_at - self.clock(), 0.05))
                idle()
                results = [r for c, r in self._acks if c == command]
                self._acks.clear()
                for result in results:
                    last = result
                    if result == ACCEPTED:
                        return ACCEPTED
                    if result == IN_PROGRESS:
                        resend_at = deadline  # keep listening for the final answer
                    elif result in RETRYABLE:
                        self.counters["refused"] += 1
                    else:
                        raise LinkError(f"command {command} refused with result {result}")
        raise LinkError(
            f"vehicle {self.target_system}: command {command} not accepted within "
            f"{timeout_s:g} s (last result {last})"
        )

    def request_streams(
        self,
        rate_hz: float,
        timeout_s: float = 10.0,
        idle: Idle = _no_idle,
        legacy: bool = False,
    ) -> None:
        """Ask for position and attitude at rate_hz with SET_MESSAGE_INTERVAL; an autopilot
        that refuses it (or `legacy`) gets REQUEST_DATA_STREAM. Returns once positions arrive."""
        interval_us = 1e6 / rate_hz
        wanted = [(m, interval_us) for m in STREAMED] + [(m, 1e6) for m in STATUS_STREAMED]
        try:
            if legacy:
                raise LinkError("REQUEST_DATA_STREAM asked for")
            for msg_id, period in wanted:
                self.command(
                    dialect.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, period),
                    timeout_s=min(3.0, timeout_s), idle=idle,
                )  # fmt: skip
        except LinkError as exc:
            log.info("SET_MESSAGE_INTERVAL not used (%s); REQUEST_DATA_STREAM instead", exc)
            for stream in LEGACY_STREAMS:
                self.send(
                    dialect.MAVLink_request_data_stream_message(
                        self.target_system, AUTOPILOT_COMPONENT_ID, stream, round(rate_hz), 1
                    )
                )
        self.wait(lambda: self.fix is not None, timeout_s, "position telemetry", idle)

    def read_params(
        self, names: Iterable[str], timeout_s: float, idle: Idle = _no_idle
    ) -> dict[str, float]:
        """PARAM_REQUEST_READ each name (asked again every second) until all have answered or
        the deadline; returns what arrived, by name."""
        wanted = tuple(names)
        deadline = self.clock() + timeout_s
        while True:
            missing = [n for n in wanted if n not in self.param_values]
            if not missing or self.clock() >= deadline:
                return {n: self.param_values[n] for n in wanted if n in self.param_values}
            for name in missing:
                self.send(
                    dialect.MAVLink_param_request_read_message(
                        self.target_system, AUTOPILOT_COMPONENT_ID, name.encode("ascii"), -1
                    )
                )
            resend_at = min(self.clock() + 1.0, deadline)
            while self.clock() < resend_at and any(n not in self.param_values for n in wanted):
                self.poll(min(resend_at - self.clock(), 0.05))
                idle()

    def set_mode(self, mode: FlightMode, timeout_s: float, idle: Idle = _no_idle) -> None:
        """Switch mode, retried while refused (an EKF without position refuses GUIDED), and
        confirmed by the heartbeat."""
        deadline = self.clock() + timeout_s
        params = set_mode_params(self.autopilot, mode)
        while True:
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                raise LinkError(f"vehicle {self.target_system}: mode {mode.value} not reached")
            self.command(dialect.MAV_CMD_DO_SET_MODE, params, timeout_s=remaining, idle=idle)
            try:
                self._wait_mode(mode, min(3.0, max(deadline - self.clock(), 0.0)), idle)
                return
            except LinkError:
                continue

    def arm(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        self.command(dialect.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), timeout_s=timeout_s, idle=idle)
        self.wait(
            lambda: self.heartbeat is not None and self.heartbeat.armed, 5.0, "armed state", idle
        )

    def takeoff(self, relative_alt_m: float, timeout_s: float, idle: Idle = _no_idle) -> None:
        """MAV_CMD_NAV_TAKEOFF to relative_alt_m above home (PX4 takes it AMSL)."""
        alt = relative_alt_m
        if self.autopilot is Autopilot.PX4 and self.fix is not None:
            alt = self.fix.point.alt_m - self.fix.relative_alt_m + relative_alt_m
        self.command(
            dialect.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, alt),
            timeout_s=timeout_s, idle=idle,
        )  # fmt: skip

    def send_velocity(
        self, v_east: float, v_north: float, psi_rate: float, v_up: float = 0.0
    ) -> None:
        t = self.fix.time_boot_ms if self.fix is not None else 0
        self._setpoint_sent_ms = t
        self.send(velocity_setpoint(self.target_system, t, v_east, v_north, psi_rate, v_up))

    def keep_guided(self) -> None:
        """Call often while in guided mode with nothing to fly. PX4 leaves OFFBOARD without a
        setpoint stream, so it gets a hover setpoint every HOVER_PERIOD_MS of vehicle time (paced
        by telemetry, so a faster SITL gets them as often in its time, and a silent one none);
        ArduPilot's GUIDED holds by itself."""
        fix = self.fix
        if self.autopilot is not Autopilot.PX4 or fix is None:
            return
        last = self._setpoint_sent_ms
        if last is None or not 0 <= fix.time_boot_ms - last < HOVER_PERIOD_MS:
            self.send_velocity(0.0, 0.0, 0.0)

    def _keeping_guided(self, idle: Idle) -> Idle:
        def streaming() -> None:
            self.keep_guided()
            idle()

        return streaming

    def enter_guided(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """Switch to the mode the agent flies its setpoints in: GUIDED on ArduPilot; OFFBOARD on
        PX4, which refuses it unless setpoints already stream, so hover setpoints stream for
        OFFBOARD_PRESTREAM_MS of vehicle time first and go on during the switch."""
        if self.autopilot is Autopilot.PX4:
            streaming = self._keeping_guided(idle)
            self.wait(lambda: self.fix is not None, timeout_s, "position telemetry", idle)
            assert self.fix is not None
            start = self.fix.time_boot_ms
            self.wait(
                lambda: self.fix is not None
                and self.fix.time_boot_ms - start >= OFFBOARD_PRESTREAM_MS,
                timeout_s, "setpoint stream", streaming,
            )  # fmt: skip
            idle = streaming
        self.set_mode(FlightMode.GUIDED, timeout_s, idle)

    def hold(self, timeout_s: float = 5.0, idle: Idle = _no_idle) -> None:
        """Leave the vehicle holding where it is: on ArduPilot a GUIDED position target (no
        timeout, no RC needed), on PX4 AUTO.LOITER (with hover setpoints until it is there, so a
        slow switch cannot trip the offboard-loss failsafe first)."""
        if self.autopilot is Autopilot.PX4:
            self.set_mode(FlightMode.HOLD, timeout_s, self._keeping_guided(idle))
            return
        if self.fix is not None:
            self.send(
                position_hold_setpoint(self.target_system, self.fix.time_boot_ms, self.fix.point)
            )

    def return_to_launch(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """NAV_RETURN_TO_LAUNCH (ArduPilot RTL, PX4 AUTO.RTL), confirmed by the heartbeat."""
        self._mode_command(dialect.MAV_CMD_NAV_RETURN_TO_LAUNCH, FlightMode.RTL, timeout_s, idle)

    def land(self, timeout_s: float, idle: Idle = _no_idle) -> None:
        """NAV_LAND (ArduPilot LAND, PX4 AUTO.LAND), confirmed by the heartbeat."""
        self._mode_command(dialect.MAV_CMD_NAV_LAND, FlightMode.LAND, timeout_s, idle)

    def _mode_command(self, command: int, mode: FlightMode, timeout_s: float, idle: Idle) -> None:
        deadline = self.clock() + timeout_s
        self.command(command, (), timeout_s=timeout_s, idle=idle)
        self._wait_mode(mode, max(deadline - self.clock(), 0.5), idle)

    def _wait_mode(self, mode: FlightMode, timeout_s: float, idle: Idle) -> None:
        wanted = custom_mode(self.autopilot, mode)
        self.wait(
            lambda: self.heartbeat is not None and self.heartbeat.custom_mode == wanted,
            timeout_s, f"mode {mode.value}", idle,
        )  # fmt: skip
