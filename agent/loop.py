"""The agent process's loop: preflight, then one guidance tick per sampling period of vehicle time.

The decision itself is `agent.decision.Guidance`, the pure step the in-process simulator flies
too. `Agent` is the shell around it: it paces ticks by the vehicle's time_boot_ms (so a SITL at
10x flies the whole swarm at 10x), runs the failsafes, and leaves the vehicle holding on the way
out.

Clocks: peer ageing and tick pacing use vehicle time (seconds of time_boot_ms); telemetry age,
command deadlines and warning rates use the wall clock given (monotonic seconds), because
vehicle time stops exactly when telemetry does.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import math
import threading
import time
from collections.abc import Callable

from agent.autopilot import OverrideWatch, read_response
from agent.bus import Bus, wire
from agent.config import AgentConfig, Stats, tick_phase_ms, ticks_per_diag
from agent.decision import Decision, Guidance
from agent.diag import DiagContext, count_outcome, solve_outcome, tick_diag
from agent.guidance.params import ConfigError, GuidanceParams
from agent.guidance.setpoint import altitude_hold_climb_rate
from agent.mavlink.link import LinkError, MavlinkLink, ShutdownError
from agent.mavlink.messages import OwnState, own_state
from agent.mavlink.modes import Autopilot, FlightMode, mode_label
from agent.mission import MissionSpec
from agent.peers import (
    IN_FLIGHT_STATUSES,
    PeerTable,
    PeerView,
    unheard_members,
)  # fmt: skip
from agent.plausibility import PositionGate
from agent.vehicle import (
    DEFAULT_RESPONSE,
    VelocityResponse,
    tuned_for,
)

log = logging.getLogger(__name__)

VEHICLE_REPEAT_STATES = 25
"""The vehicle model is said again every this many states (5 s at 5 Hz)."""


ENDED_FROM: dict[str, tuple[wire.AgentStatus, ...]] = {
    # A blocked agent already holds, braking on the velocity loop: a position hold taken at
    # speed would overshoot towards the obstacle.
    "hold": ("guiding", "arrived", "ready"),
    # once held, the user may want it home
    "abort": ("guiding", "arrived", "ready", "holding", "blocked"),
}
"""The statuses in which the GCS's end-of-flight commands are acted on."""


# --- the process shell -------------------------------------------------------------------------


class Agent:
    """The agent process around one vehicle link and one bus session."""

    def __init__(
        self,
        config: AgentConfig,
        stop: threading.Event,
        link_factory: Callable[[AgentConfig], MavlinkLink] | None = None,
        bus_factory: Callable[[AgentConfig, Callable[[], float]], Bus] | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.stop = stop
        self.clock = wall_clock
        self.status: wire.AgentStatus = "preflight"
        self.stats = Stats()
        self._seq = 0
        self._last_idle_publish = -math.inf
        self.link = (link_factory or _default_link)(config)
        self.bus = (bus_factory or _default_bus)(config, self.vehicle_time_s)
        self.spec = config.mission
        self.peers = PeerTable(
            config.agent_id, config.peer_stale_s, config.peer_drop_s, clock=config.peer_clock
        )
        self.guidance: Guidance | None = None
        self._mission_msg: wire.MissionMessage | None = None
        """The mission flown (the last update taken)."""
        self._mission_seen: wire.MissionMessage | None = None
        """The last mission payload looked at in flight, taken or not."""
        """The bus message the mission came from (None: from a file)."""
        self.response: VelocityResponse | None = None
        """The vehicle's velocity loop as read at preflight (None: the mission's model)."""
        self._vehicle_message: wire.VehicleMessage | None = None
        self.own: OwnState | None = None
        self.own_gate = PositionGate()
        self._gating_since: int | None = None
        """Vehicle time (ms) since which the own position has not been believed."""
        self._failsafe_since = -math.inf
        """Wall time the telemetry failsafe began (a heartbeat after it must show guided)."""
        self._lost_said: set[int] = set()
        """Peers lost in flight that the log has said so of (`_say_lost_peers`)."""
        self._diags: list[wire.DiagMessage] = []
        """Ticks' diagnostics not yet published (`_publish_diag`)."""
        self._ticks_per_diag = 1
        self._diag_interval_ms = 0

    def current_status(self) -> wire.AgentStatus:
        # a call, so the type checker does not carry a narrowed status across other calls
        return self.status

    def vehicle_time_s(self) -> float:
        fix = self.link.fix
        return fix.time_boot_ms * 1e-3 if fix is not None else 0.0

    def close(self) -> None:
        self.bus.close()
        self.link.close()

    # --- publishing ----------------------------------------------------------------------------

    def _update_own(self) -> OwnState | None:
        """The vehicle's state from its latest fix, its position through the plausibility gate
        (a jump beyond what the speed allows, a GPS glitch, is dead-reckoned over instead): what
        the guidance flies by and the swarm is told."""
        fix = self.link.fix
        if fix is None or self.spec is None:
            return None
        own = own_state(fix, self.link.yaw, self.spec.origin)
        if self.own is not None and own.time_boot_ms == self.own.time_boot_ms:
            return self.own  # the same fix: gated once
        gated = self.own_gate.check(own.time_boot_ms * 1e-3, own.x, own.y, own.vx, own.vy)
        if not gated.trusted:
            if self._gating_since is None:
                self._gating_since = own.time_boot_ms
                log.warning(
                    "agent %d: own position jumped beyond what the speed allows; "
                    "dead-reckoning", self.config.agent_id,
                )  # fmt: skip
            own = dataclasses.replace(own, x=gated.x, y=gated.y)
        elif self._gating_since is not None:
            log.warning("agent %d: own position plausible again", self.config.agent_id)
            self._gating_since = None
        self.own = own
        return self.own

    def publish_state(self) -> None:
        if self._diags and self._diags[-1].status != self.status:
            # The ticks before a change of status go first: a GCS that acts on the status
            # (ends its run on "holding", say) has had them.
            self._flush_diags()
        own = self.own
        if own is None:
            return
        self._seq += 1
        p = own.point
        beat = self.link.heartbeat
        mode = wire.UNKNOWN_MODE if beat is None else mode_label(beat.autopilot, beat.custom_mode)
        try:
            self.bus.publish_state(
                wire.StateMessage(
                    id=self.config.agent_id,
                    seq=self._seq,
                    time_boot_ms=own.time_boot_ms,
                    x=own.x,
                    y=own.y,
                    lat_deg=p.lat_deg,
                    lon_deg=p.lon_deg,
                    alt_m=p.alt_m,
                    speed=own.speed,
                    heading=own.heading,
                    vx=own.vx,
                    vy=own.vy,
                    status=self.status,
                    mode=mode,
                    armed=beat is not None and beat.armed,
                )
            )
            if self._vehicle_message is not None and self._seq % VEHICLE_REPEAT_STATES == 0:
                self.bus.publish_vehicle(self._vehicle_message)  # for a GCS that joined late
        except Exception:  # a closing session must not take the loop down
            log.exception("agent %d: state publish failed", self.config.agent_id)

    def _publish_vehicle(self, params: GuidanceParams) -> None:
        """Say what the vehicle's parameters were and which model the guidance flies by."""
        r = self.response or DEFAULT_RESPONSE
        source = r.source if self.response is not None else "the mission's model"
        message = wire.VehicleMessage(
            id=self.config.agent_id, source=source, read=dict(r.read),
            accel_max_mps2=params.accel_tangential_max_mps2, jerk_max_mps3=r.jerk_max_mps3,
            lean_max_deg=math.degrees(r.lean_max_rad), speed_max_mps=params.speed_max_mps,
            lag_s=params.velocity_lag_s,
        )  # fmt: skip
        try:
            self.bus.publish_vehicle(message)
        except Exception:  # a closing session must not take the loop down
            log.exception("agent %d: vehicle publish failed", self.config.agent_id)
        self._vehicle_message = message

    def _idle(self) -> None:
        """Runs between polls of every wait: cancels on shutdown, keeps the swarm informed."""
        if self.stop.is_set():
            raise ShutdownError()
        self.bus.pump()  # peers' states stamped close to their arrival, even before guiding
        now = self.clock()
        period = self.spec.params.sample_period_s if self.spec is not None else 0.2
        if now - self._last_idle_publish >= period:
            self._last_idle_publish = now
            self._update_own()
            self.publish_state()

    # --- phases --------------------------------------------------------------------------------

    def wait_for_mission(self) -> MissionSpec:
        self.status = "waiting_mission"
        deadline = self.clock() + self.config.mission_timeout_s
        refused: str | None = None
        while True:
            msg = self.bus.mission()
            if msg is not None:
                try:
                    spec = MissionSpec.from_wire(msg)
                    self._mission_msg = msg
                    return spec
                except ConfigError as exc:
                    if str(exc) != refused:
                        refused = str(exc)
                        log.error("agent %d: mission refused: %s", self.config.agent_id, exc)
            if self.clock() > deadline:
                raise LinkError("no valid mission heard on the bus")
            self.link.poll(0.1)
            self._idle()

    def preflight(self) -> None:
        """Streams, guided mode, arm, take off to the mission altitude; returns once there."""
        assert self.spec is not None
        cfg, link, idle = self.config, self.link, self._idle
        self.status = "preflight"
        link.wait_heartbeat(cfg.heartbeat_timeout_s, idle)
        link.request_streams(cfg.stream_rate_hz, cfg.heartbeat_timeout_s, idle)
        if cfg.vehicle_model == "read":
            self.response = read_response(link, cfg.agent_id, idle)
        deadline = self.clock() + cfg.preflight_timeout_s

        def left() -> float:
            return max(deadline - self.clock(), 0.1)

        fix = link.fix
        assert fix is not None
        home_alt = fix.point.alt_m - fix.relative_alt_m
        climb_to = self.spec.origin.alt_m + self.spec.altitude_m - home_alt
        if climb_to < 1.0:
            raise LinkError(f"mission altitude is {climb_to:.1f} m above home; refusing")
        hb = link.heartbeat
        airborne = hb is not None and hb.armed and fix.relative_alt_m > 0.5 * climb_to
        px4 = link.autopilot is Autopilot.PX4
        # ArduPilot takes off and flies in GUIDED. PX4 takes off in AUTO.TAKEOFF (then holds),
        # and refuses OFFBOARD until setpoints stream, so it starts in Hold and enters OFFBOARD
        # at altitude. Either first mode is retried while the EKF is not ready.
        link.set_mode(FlightMode.HOLD if px4 else FlightMode.GUIDED, left(), idle)
        if not airborne:
            link.arm(left(), idle)
            link.takeoff(climb_to, left(), idle)
            link.wait(
                lambda: link.fix is not None and link.fix.relative_alt_m >= 0.95 * climb_to,
                left(), "takeoff altitude", idle,
            )  # fmt: skip
        if px4:
            link.enter_guided(left(), idle)
        self._wait_for_members(deadline)
        self.status = "ready"
        log.info(
            "agent %d: ready at %.1f m", cfg.agent_id, link.fix.relative_alt_m if link.fix else 0
        )

    def _wait_for_members(self, deadline: float) -> None:
        """Hover until every other member of the swarm has been heard within the drop time: a
        peer never heard is in no threat set (in the lab at 30 % loss, pairs whose bus link had
        not come up flew into each other). A swarm already flying (an agent restarted in flight)
        is joined at once: a member missing then is the lost-peer logic's. LinkError at the
        preflight deadline, naming the members not heard."""
        assert self.spec is not None
        heard: dict[int, float] = {}
        said: list[int] | None = None
        while True:
            flying = False
            for state, heard_s in self.bus.take_states():
                self.peers.update(state, heard_s)
                heard[state.id] = heard_s
                flying |= state.status in IN_FLIGHT_STATUSES
            if flying:
                return
            missing = unheard_members(
                self.spec.members, self.config.agent_id, heard,
                self.vehicle_time_s() - self.config.peer_drop_s,
            )  # fmt: skip
            if not missing:
                if said:
                    log.info("agent %d: heard every member of the swarm", self.config.agent_id)
                return
            if missing != said:
                log.info("agent %d: waiting to hear peer(s) %s", self.config.agent_id, missing)
                said = missing
            if self.clock() > deadline:
                raise LinkError(f"peer(s) {missing} of the swarm not heard in the preflight time")
            self.link.poll(0.1)
            self.link.keep_guided()
            self._idle()

    def wait_for_go(self) -> bool:
        """Hold at altitude until go (True) or abort (False, after the abort action), in guided
        mode: ArduPilot holds by itself there, PX4 on the hover setpoints `keep_guided` sends."""
        log.info("agent %d: ready; waiting for go", self.config.agent_id)
        while True:
            for command in self.bus.take_commands():
                if command.action == "go":
                    return True
                if command.action in ("abort", "hold"):
                    self._end_on(command.action)
                    return False
            self.link.poll(0.05)
            self.link.keep_guided()
            self._idle()

    def hold_until_stopped(self) -> None:
        """Keep the swarm and the GCS informed until the process is told to stop."""
        while True:
            self.link.poll(0.1)
            self._idle()

    def _end_on(self, command: wire.CommandAction) -> None:
        """The GCS ended the flight: "hold" (the mission is over) holds where the vehicle is;
        "abort" flies the configured abort action."""
        if command == "hold":
            action: wire.AbortAction = "hold"
            log.info("agent %d: mission over; holding", self.config.agent_id)
            self.status = "holding"
        else:
            action = self.config.abort_action
            log.warning("agent %d: abort from the GCS: %s", self.config.agent_id, action)
            self.status = "aborted"
        try:
            if action == "rtl":
                self.link.return_to_launch(10.0, self._idle)
            elif action == "land":
                self.link.land(10.0, self._idle)
            else:
                self.link.hold(10.0, self._idle)
        except LinkError as exc:
            log.error("agent %d: %s failed: %s", self.config.agent_id, action, exc)

    def guide(self) -> None:
        """Tick on vehicle time until stopped (arrival and abort keep the agent publishing)."""
        assert self.spec is not None
        cfg, link = self.config, self.link
        spec = self.spec
        # The guidance flies this vehicle's own velocity loop: as read from it (unless told to keep
        # the mission's model), then as given on the command line.
        params = spec.params if self.response is None else tuned_for(spec.params, self.response)
        params = dataclasses.replace(
            params,
            velocity_lag_s=_given_or(cfg.velocity_lag_s, params.velocity_lag_s),
            actuation_delay_s=_given_or(cfg.actuation_delay_s, params.actuation_delay_s),
        )
        spec = dataclasses.replace(spec, params=params)
        self.guidance = Guidance(cfg.agent_id, spec)
        self._publish_vehicle(params)
        period_ms = round(self.spec.params.sample_period_s * 1000)
        self._ticks_per_diag = ticks_per_diag(cfg.diag_hz, self.spec.params.sample_period_s)
        self._diag_interval_ms = (
            0 if self._ticks_per_diag == 1 else min(self._ticks_per_diag * period_ms, 0xFFFF)
        )
        next_tick_ms: int | None = None
        # Everything alive now (modules, sessions, the MPC) lives as long as the process: take
        # it out of the collector's reach, or a full collection (~13 ms over the ~65k objects
        # numpy, scipy and zenoh bring) would now and then land inside a tick.
        gc.collect()
        gc.freeze()
        self.status = "guiding"
        override = OverrideWatch(link.autopilot)
        while not self.stop.is_set():
            link.poll(0.05)
            self.bus.pump()
            for command in self.bus.take_commands():
                if self.status in ENDED_FROM.get(command.action, ()):
                    self._end_on(command.action)
            self._take_obstacle_update()
            commanding = ("guiding", "blocked", "failsafe_telemetry")
            if self.status in commanding and override.taken(link.heartbeat):
                # A pilot, the GCS or the autopilot's own failsafe took the vehicle out of
                # guided mode: it is theirs now, never fought back.
                log.warning(
                    "agent %d: vehicle left guided mode (custom_mode %s); not commanding",
                    cfg.agent_id, link.heartbeat.custom_mode if link.heartbeat else "?",
                )  # fmt: skip
                self.status = "overridden"
            fix = link.fix
            if fix is None or self.clock() - link.fix_received_s > cfg.telemetry_timeout_s:
                self._telemetry_failsafe()
                continue
            if self.current_status() == "failsafe_telemetry":
                beat = link.heartbeat
                if beat is None or beat.received_s < self._failsafe_since:
                    # Back, but resumed only on a heartbeat since that still shows guided mode
                    # (the watch above): a pilot or a failsafe may have taken it meanwhile.
                    self._telemetry_failsafe()
                    continue
                log.warning("agent %d: telemetry back, still in guided mode; resuming",
                            cfg.agent_id)  # fmt: skip
                self.status = "guiding"
                self.guidance.restart()
                next_tick_ms = None
            now_ms = fix.time_boot_ms
            if next_tick_ms is None or now_ms < next_tick_ms - 10 * period_ms:
                # first tick, or the vehicle rebooted
                next_tick_ms = now_ms + tick_phase_ms(cfg.agent_id, period_ms)
            if now_ms < next_tick_ms:
                continue
            behind = (now_ms - next_tick_ms) // period_ms
            self.stats.missed_deadlines += behind
            next_tick_ms += (behind + 1) * period_ms
            self.tick()

    def _take_obstacle_update(self) -> None:
        """The GCS republished this mission with other obstacles (one reported in flight, one
        lifted): the guidance flies the new map from the next tick. Anything else changed in
        it (target, parameters, frame) is refused: that is a new mission, not an update."""
        msg = self.bus.mission()
        if msg is None or msg is self._mission_seen or self._mission_msg is None:
            return
        self._mission_seen = msg  # looked at once; a refused one never becomes the baseline
        previous = self._mission_msg
        if msg == previous:  # the GCS's repeats of the mission flown: nothing to update
            return
        same = dataclasses.replace(msg, obstacles=previous.obstacles) == previous
        if not same or self.guidance is None:
            log.error(
                "agent %d: mission %r changed beyond its obstacles in flight; ignored",
                self.config.agent_id, msg.mission_id,
            )  # fmt: skip
            return
        try:
            update = MissionSpec.from_wire(msg)
        except ConfigError as exc:
            log.error("agent %d: obstacle update refused: %s", self.config.agent_id, exc)
            return
        self._mission_msg = msg
        log.warning(
            "agent %d: obstacle map updated in flight (%d obstacles)",
            self.config.agent_id, len(msg.obstacles),
        )  # fmt: skip
        self.guidance.set_mission(update.mission)
        if self.status == "blocked":
            self.status = "guiding"

    def _telemetry_failsafe(self) -> None:
        if self.status == "guiding":
            self._failsafe_since = self.clock()
            self.stats.telemetry_failsafes += 1
            log.error(
                "agent %d: no telemetry for %.1f s; not commanding (the vehicle's own timeout "
                "holds it)", self.config.agent_id, self.config.telemetry_timeout_s,
            )  # fmt: skip
            self.status = "failsafe_telemetry"
        now = self.clock()
        if now - self._last_idle_publish >= 0.5:
            self._last_idle_publish = now
            self.publish_state()  # stale position, but the status tells the swarm and GCS

    def _say_lost_peers(self, view: PeerView) -> None:
        """Log each peer that fell silent in flight, and when it is heard again."""
        lost = set(view.tracked.tolist())
        if fresh := sorted(lost - self._lost_said):
            log.warning(
                "agent %d: peer(s) %s silent %.0f s: held as static threats where they stop",
                self.config.agent_id, fresh, self.config.peer_drop_s,
            )  # fmt: skip
        if back := sorted(self._lost_said & set(view.ids.tolist())):
            log.info("agent %d: peer(s) %s heard again", self.config.agent_id, back)
        self._lost_said = (self._lost_said | lost) - set(back)

    def tick(self) -> None:
        """One guidance tick on the latest fix."""
        assert self.guidance is not None and self.spec is not None
        began = self.clock()
        own = self._update_own()
        assert own is not None
        now_s = own.time_boot_ms * 1e-3
        for vehicle in self.bus.take_vehicles():
            self.peers.set_braking(vehicle.id, vehicle.accel_max_mps2)
        for state, heard_s in self.bus.take_states():
            self.peers.update(state, heard_s)
        view = self.peers.view(now_s)
        self._say_lost_peers(view)
        decision: Decision | None = None
        if self.status in ("guiding", "blocked"):
            decision = self.guidance.step(own, view)
            if decision.blocked and self.status == "guiding":
                # The vehicle brakes on its velocity loop (stop setpoints from the safety
                # layer, every tick): a position hold at speed would overshoot towards the
                # obstacle and come back.
                self.status = "blocked"
            if decision.arrived and not decision.blocked:
                self.status = "arrived"
                log.info("agent %d: swarm arrived; holding", self.config.agent_id)
                self.link.hold(5.0, self._idle)
            else:
                # AMSL, as the autopilot holds it: the tangent plane's "up" sinks with range.
                mission_alt = self.spec.origin.alt_m + self.spec.altitude_m
                climb = altitude_hold_climb_rate(mission_alt, own.point.alt_m)
                self.link.send_velocity(decision.v_east, decision.v_north, decision.psi_rate, climb)
        sent = self.clock()
        tick_ms = 1e3 * (sent - self.link.fix_received_s)
        self.stats.ticks += 1
        self.stats.tick_ms.append(tick_ms)
        self.stats.compute_ms.append(1e3 * (sent - began))
        if len(self.stats.tick_ms) > 100_000:  # bounded, for very long flights
            del self.stats.tick_ms[:50_000], self.stats.compute_ms[:50_000]
        self.publish_state()
        self._publish_diag(own, decision, tick_ms)

    def _publish_diag(self, own: OwnState, decision: Decision | None, tick_ms: float) -> None:
        """This tick's diagnostics, published with the ticks before it every `_ticks_per_diag`
        (the running counts carried, so the GCS's sums need no diag to arrive)."""
        outcome = solve_outcome(decision)
        if self.status == "guiding":
            count_outcome(self.stats, outcome)
        context = DiagContext(
            agent_id=self.config.agent_id,
            seq=self._seq,
            time_boot_ms=own.time_boot_ms,
            status=self.status,
            rejected=self.bus.rejected(),
            safety_overrides=self.guidance.safety_overrides if self.guidance is not None else 0,
            interval_ms=self._diag_interval_ms,
        )
        self._diags.append(tick_diag(context, decision, outcome, tick_ms, self.stats))
        if len(self._diags) >= self._ticks_per_diag:
            self._flush_diags()

    def _flush_diags(self) -> None:
        batch, self._diags = self._diags, []
        if not batch:
            return
        try:
            self.bus.publish_diags(batch)
        except Exception:  # a closing session must not take the loop down
            log.exception("agent %d: diag publish failed", self.config.agent_id)

    def shutdown(self) -> None:
        """Leave the vehicle holding if this agent was flying it."""
        if self.status in ("guiding", "ready", "blocked"):
            try:
                self.link.hold(3.0)
            except LinkError as exc:
                log.error("agent %d: hold on shutdown failed: %s", self.config.agent_id, exc)
        self.status = "stopped"
        self._update_own()
        self.publish_state()

    def run(self) -> int:
        """The whole life of the agent; returns the process exit status."""
        try:
            if self.spec is None:
                self.spec = self.wait_for_mission()
            self.preflight()
            if self.config.wait_go and not self.wait_for_go():
                self.hold_until_stopped()
                return 0
            self.guide()
            return 0
        except ShutdownError:
            return 0
        except LinkError as exc:
            log.error("agent %d: %s", self.config.agent_id, exc)
            return 1
        finally:
            self.shutdown()


def _given_or(value: float | None, default: float) -> float:
    return default if value is None else value


def _default_link(config: AgentConfig) -> MavlinkLink:
    return MavlinkLink(
        config.connection, config.vehicle_id, config.agent_id, config.baud,
        signing=config.signing,
    )  # fmt: skip


def _default_bus(config: AgentConfig, vehicle_clock: Callable[[], float]) -> Bus:
    return Bus(config.bus, config.swarm, config.agent_id, vehicle_clock, config.peer_drop_s)
