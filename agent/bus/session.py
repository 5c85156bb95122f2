"""The Zenoh session of one swarm member: its state and diagnostics out, peers' states, the
mission and GCS commands in, and (for the ground station and tests) every agent's diagnostics.

Zenoh is opened here and nowhere else. Incoming states pass `StateFilter`; subscriber callbacks
run on Zenoh's threads and only decode, filter and queue, and the heavy streams (states,
diagnostics) wait in rings inside Zenoh, drained by the caller's thread at its own pace.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

import zenoh

from agent.bus import wire
from agent.bus.filters import RateLimitedWarner, StateFilter
from agent.bus.settings import BusConfigError, BusSettings, zenoh_config

T = TypeVar("T")

log = logging.getLogger(__name__)

MAX_QUEUED = 4096
"""Accepted messages waiting for the loop; beyond it the oldest are discarded (and counted)."""


class Bus:
    """One Zenoh session: publishes this agent's state and diagnostics, collects peers' states,
    the mission and GCS commands. Use as a context manager; `close` is idempotent."""

    def __init__(
        self,
        settings: BusSettings,
        swarm: str,
        own_id: int,
        clock: Callable[[], float],
        forget_after_s: float,
        warn_interval_s: float = 5.0,
        wall_clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.swarm = wire.check_swarm_name(swarm)
        self.own_id = own_id
        self.clock = clock
        self._lock = threading.Lock()
        # Warnings are limited on the wall clock: vehicle time stops when telemetry does.
        self.warner = RateLimitedWarner(log, wall_clock, warn_interval_s)
        self.filter = StateFilter(own_id, clock, forget_after_s, self.warner)
        self._states: deque[tuple[wire.StateMessage, float]] = deque()
        self._mission: wire.MissionMessage | None = None
        self._commands: deque[wire.CommandMessage] = deque()
        self._vehicles: dict[int, wire.VehicleMessage] = {}
        """Peers' vehicle models heard since the last `take_vehicles` (the latest of each)."""
        self.callback_errors = 0
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:
            raise BusConfigError(f"cannot open zenoh session: {exc}") from exc
        self._closed = False
        remote = zenoh.Locality.REMOTE  # our own puts are not peers
        # A state is news only until the next one (5 Hz): best effort, never waiting for a lost
        # one to be sent again. Over a link with datagrams (quic/...?mixed_rel=1) the states then
        # travel as QUIC datagrams while missions and commands stay on a reliable stream, so a
        # lossy radio delays none of them behind a retransmission; over TCP nothing changes.
        self._state_pub = self.session.declare_publisher(
            wire.state_key(swarm, own_id), express=True,
            reliability=zenoh.Reliability.BEST_EFFORT,
            congestion_control=zenoh.CongestionControl.DROP,
        )  # fmt: skip
        self._diag_pub = self.session.declare_publisher(wire.diag_key(swarm, own_id))
        self._vehicle_pub = self.session.declare_publisher(wire.vehicle_key(swarm, own_id))
        # Peers' states wait in a ring inside Zenoh (Rust, no GIL) and are decoded by the
        # caller's thread in `pump`: Zenoh's thread never takes the GIL from a guidance tick,
        # and a flood costs a bounded ring, the oldest entries dropped first.
        self._state_sub = self.session.declare_subscriber(
            wire.all_states_key(swarm), zenoh.handlers.RingChannel(MAX_QUEUED),
            allowed_origin=remote,
        )  # fmt: skip
        self._subs: list[zenoh.Subscriber[Any]] = [
            self._state_sub,
            self.session.declare_subscriber(wire.mission_key(swarm), self._on_mission),
            self.session.declare_subscriber(wire.command_key(swarm), self._on_command),
            self.session.declare_subscriber(
                wire.all_vehicles_key(swarm), self._on_vehicle, allowed_origin=remote
            ),
        ]

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        close_quietly([*self._subs, self._state_pub, self._diag_pub, self._vehicle_pub],
                       self.session)  # fmt: skip

    # --- out ---------------------------------------------------------------------------------

    def publish_state(self, state: wire.StateMessage) -> None:
        self._state_pub.put(wire.encode_state(state))

    def publish_diag(self, diag: wire.DiagMessage) -> None:
        self._diag_pub.put(wire.encode_diag(diag))

    def publish_diags(self, batch: Sequence[wire.DiagMessage]) -> None:
        """Several ticks' diagnostics in one payload (`wire.encode_diags`): one message on the
        link instead of one per tick."""
        self._diag_pub.put(wire.encode_diags(batch))

    def publish_vehicle(self, vehicle: wire.VehicleMessage) -> None:
        self._vehicle_pub.put(wire.encode_vehicle(vehicle))

    def publish_encoded(self, kind: str, payload: bytes) -> None:
        """Bytes on this agent's own publisher of `kind` ("state", "diag", "vehicle"), with its
        Zenoh options (the state's express): the bus benchmark's way to weigh another encoding
        over the very same framing."""
        publishers = {
            "state": self._state_pub,
            "diag": self._diag_pub,
            "vehicle": self._vehicle_pub,
        }
        publishers[kind].put(payload)

    def put_raw(self, key: str, payload: bytes) -> None:
        """Publish arbitrary bytes on any key (the GCS side and tests use it)."""
        self.session.put(key, payload)

    # --- in ----------------------------------------------------------------------------------

    def _guarded(self, handle: Callable[[str, bytes], None], sample: zenoh.Sample) -> None:
        # Nothing a payload does may escape into Zenoh's thread.
        try:
            handle(str(sample.key_expr), sample.payload.to_bytes())
        except Exception:
            self.callback_errors += 1
            log.exception("bus: callback failed")

    def pump(self) -> None:
        """Decode and filter the states waiting in the ring, stamped with the clock now: call
        it often (the agent does at every telemetry poll), so the stamp is close to arrival."""
        while (sample := self._state_sub.try_recv()) is not None:
            self._guarded(self._handle_state, sample)

    def _on_mission(self, sample: zenoh.Sample) -> None:
        self._guarded(self._handle_mission, sample)

    def _on_command(self, sample: zenoh.Sample) -> None:
        self._guarded(self._handle_command, sample)

    def _on_vehicle(self, sample: zenoh.Sample) -> None:
        self._guarded(self._handle_vehicle, sample)

    def _handle_state(self, key: str, payload: bytes) -> None:
        with self._lock:
            state = self.filter.admit(key, payload)
            if state is None:
                return
            if len(self._states) >= MAX_QUEUED:
                self._states.popleft()
                self.filter.rejected["queue_overflow"] += 1
            self._states.append((state, self.clock()))

    def _decode_or_count(self, decode: Callable[[bytes], T], payload: bytes, kind: str) -> T | None:
        """decode(payload), or None with the refusal counted and warned as "<kind>_<reason>"."""
        try:
            return decode(payload)
        except wire.WireError as exc:
            with self._lock:
                self.filter.rejected[f"{kind}_{exc.reason}"] += 1
            self.warner.warn(f"{kind}_{exc.reason}", str(exc))
            return None

    def _handle_mission(self, key: str, payload: bytes) -> None:
        mission = self._decode_or_count(wire.decode_mission, payload, "mission")
        if mission is None:
            return
        with self._lock:
            self._mission = mission

    def _handle_command(self, key: str, payload: bytes) -> None:
        command = self._decode_or_count(wire.decode_command, payload, "command")
        if command is None or command.target_id not in (0, self.own_id):
            return
        with self._lock:
            self._commands.append(command)

    def _handle_vehicle(self, key: str, payload: bytes) -> None:
        vehicle = self._decode_or_count(wire.decode_vehicle, payload, "vehicle")
        if vehicle is None or vehicle.id == self.own_id:
            return
        if wire.agent_id_of_key(key, "vehicle") != vehicle.id:
            with self._lock:
                self.filter.rejected["vehicle_key_mismatch"] += 1
            self.warner.warn("vehicle_key_mismatch", f"{key}: carries id {vehicle.id}")
            return
        with self._lock:  # one entry per id: a flood costs at most one per agent id
            self._vehicles[vehicle.id] = vehicle

    def take_vehicles(self) -> list[wire.VehicleMessage]:
        """Peers' vehicle models heard since the last call, the latest of each, by id."""
        with self._lock:
            out = [self._vehicles[k] for k in sorted(self._vehicles)]
            self._vehicles.clear()
        return out

    def take_states(self) -> list[tuple[wire.StateMessage, float]]:
        """Accepted peer states since the last call, with the clock reading when heard."""
        self.pump()
        with self._lock:
            out = list(self._states)
            self._states.clear()
        return out

    def mission(self) -> wire.MissionMessage | None:
        """The latest valid mission heard, if any."""
        with self._lock:
            return self._mission

    def take_commands(self) -> list[wire.CommandMessage]:
        with self._lock:
            out = list(self._commands)
            self._commands.clear()
        return out

    def rejected(self) -> Mapping[str, int]:
        with self._lock:
            return dict(self.filter.rejected)

    # --- every agent's diagnostics (the GCS, tests) ------------------------------------------

    def subscribe_diags(self, capacity: int) -> DiagSubscription:
        """Every agent's diagnostics of this swarm, waiting in a ring of `capacity` payloads
        inside Zenoh (no GIL taken from the caller's loop) until `DiagSubscription.drain`, which
        hands out every tick of each payload, oldest first."""
        sub = self.session.declare_subscriber(
            wire.all_diags_key(self.swarm), zenoh.handlers.RingChannel(capacity)
        )
        self._subs.append(sub)
        return RingSubscription(sub, capacity, wire.decode_diags)

    def subscribe_vehicles(self) -> VehicleSubscription:
        """Every agent's vehicle model of this swarm (rare messages: a small ring)."""
        sub = self.session.declare_subscriber(
            wire.all_vehicles_key(self.swarm), zenoh.handlers.RingChannel(256)
        )
        self._subs.append(sub)
        return RingSubscription(sub, 256, lambda payload: (wire.decode_vehicle(payload),))


def close_quietly(entities: list[Any], session: Any) -> None:
    """Undeclare, then close the session. Over a lossy link Zenoh's close handshake can time
    out (ZError): the session is going either way, and a caller ending a run must still write
    what it recorded, so that is logged, never raised."""
    for entity in entities:
        try:
            entity.undeclare()
        except zenoh.ZError as exc:
            log.warning("bus: undeclare failed while closing (%s)", exc)
    try:
        session.close()
    except zenoh.ZError as exc:
        log.warning("bus: the session did not close cleanly (%s)", exc)


class RingSubscription(Generic[T]):
    """Messages of one kind from every agent, waiting in a Zenoh ring until `drain` decodes them
    on the caller's thread (a payload may hold several: a diag carries ticks); undecodable
    payloads are counted, not raised."""

    def __init__(self, sub: Any, capacity: int, decode: Callable[[bytes], Sequence[T]]) -> None:
        self._sub, self.capacity, self._decode = sub, capacity, decode
        self.rejected = 0
        self._faulted = False

    def drain(self, limit: int | None = None) -> list[T]:
        """The messages of what waits now (at most `limit` payloads, by default one ring's
        worth, so a flood cannot keep the caller here), in order."""
        out: list[T] = []
        for _ in range(self.capacity if limit is None else limit):
            sample = self._sub.try_recv()
            if sample is None:
                break
            try:
                out.extend(self._decode(sample.payload.to_bytes()))
            except wire.WireError:
                self.rejected += 1
            except Exception:  # a decoder that is not total: a bug, but never the caller's crash
                self.rejected += 1
                if not self._faulted:
                    self._faulted = True
                    log.exception("bus decoder raised on a payload (refused; a bug to report)")
        return out


DiagSubscription = RingSubscription[wire.DiagMessage]
VehicleSubscription = RingSubscription[wire.VehicleMessage]


class SwarmEmulator:
    """One session publishing the states and diagnostics of many agent ids (benchmarks that
    stand in for a swarm). Unlike an agent's `Bus`, it blocks when its queue is full: fifty
    agents' traffic through one session made Zenoh drop at this one sender, which fifty real
    sessions would not; a receiver too slow then shows as a publisher falling behind."""

    def __init__(self, settings: BusSettings, swarm: str, ids: range) -> None:
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:
            raise BusConfigError(f"cannot open zenoh session: {exc}") from exc
        block = zenoh.CongestionControl.BLOCK
        self._states = {
            k: self.session.declare_publisher(
                wire.state_key(swarm, k), express=True, congestion_control=block
            )
            for k in ids
        }
        self._diags = {
            k: self.session.declare_publisher(wire.diag_key(swarm, k), congestion_control=block)
            for k in ids
        }

    def publish(self, state: wire.StateMessage, diag: wire.DiagMessage) -> None:
        self._states[state.id].put(wire.encode_state(state))
        self._diags[diag.id].put(wire.encode_diag(diag))

    def close(self) -> None:
        close_quietly([*self._states.values(), *self._diags.values()], self.session)
