"""The Zenoh adapter of the agent: session configuration, own state out, peers' states in.

Zenoh stays inside this module. Incoming payloads pass `StateFilter` (pure, clock injected),
which refuses and counts garbage, replays and out-of-order sequence numbers, key/payload id
mismatches and anyone claiming this agent's own id; warnings about them are rate-limited so a
flood cannot fill the log. Subscriber callbacks run on Zenoh's threads and only decode, filter
and queue; the agent's loop takes what arrived at its own pace.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

import zenoh

from agent import wire

T = TypeVar("T")

log = logging.getLogger(__name__)

ZenohMode = Literal["peer", "client"]
MAX_QUEUED = 4096
"""Accepted messages waiting for the loop; beyond it the oldest are discarded (and counted)."""


class BusConfigError(ValueError):
    """The bus settings were refused; the message says which and why."""


@dataclass(frozen=True)
class BusSettings:
    """How to join the Zenoh network."""

    mode: ZenohMode | None = "peer"
    """peer: talk to other peers directly (one machine, no router); client: through a router;
    None: as the config file says (peer without one)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. tcp/127.0.0.1:7447."""
    connect: tuple[str, ...] = ()
    """Endpoints (peers or a zenohd router) to connect to."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file, read first; the fields above then override it."""

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", None):
            raise BusConfigError(f"zenoh mode must be peer or client, got {self.mode!r}")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise BusConfigError("client mode needs --zenoh-connect ENDPOINT (a zenohd router)")
        for endpoint in (*self.listen, *self.connect):
            proto, sep, address = endpoint.partition("/")
            if not sep or not proto or not address:
                raise BusConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/HOST:PORT")


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """The session configuration: file (if any), then mode and endpoints. Explicit endpoints
    switch multicast scouting off, so tests and fielded swarms join only whom they are told."""
    try:
        config = (
            zenoh.Config.from_file(str(settings.config_file))
            if settings.config_file is not None
            else zenoh.Config()
        )
        if settings.mode is not None or settings.config_file is None:
            config.insert_json5("mode", json.dumps(settings.mode or "peer"))
        if settings.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
        if settings.listen or settings.connect:
            config.insert_json5("scouting/multicast/enabled", "false")
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise BusConfigError(f"zenoh configuration refused: {exc}") from exc
    return config


class RateLimitedWarner:
    """At most one warning per reason per `interval_s` (on the injected clock), with the number
    suppressed since the last one."""

    def __init__(
        self, logger: logging.Logger, clock: Callable[[], float], interval_s: float = 5.0
    ) -> None:
        self.logger, self.clock, self.interval_s = logger, clock, interval_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter[str] = Counter()

    def warn(self, reason: str, detail: str) -> bool:
        now = self.clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval_s:
            self._suppressed[reason] += 1
            return False
        self._last[reason] = now
        suppressed = self._suppressed.pop(reason, 0)
        more = f" (+{suppressed} more since last warning)" if suppressed else ""
        self.logger.warning("bus: rejected %s: %s%s", reason, detail[:200], more)
        return True


class StateFilter:
    """Admission of peers' state payloads. Pure apart from the injected clock (seconds).

    A sequence number must exceed the last accepted one from that id, by at most
    `max_seq_jump` (so one forged huge number cannot lock the real sender out as "replays");
    a peer silent for `forget_after_s` may start again from any number (an agent restarted).
    """

    def __init__(
        self,
        own_id: int,
        clock: Callable[[], float],
        forget_after_s: float,
        warner: RateLimitedWarner | None = None,
        max_seq_jump: int = 1000,
    ) -> None:
        self.own_id = own_id
        self.max_seq_jump = max_seq_jump
        self.clock = clock
        self.forget_after_s = forget_after_s
        self.warner = warner
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._last: dict[int, tuple[int, float]] = {}

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] += 1
        if self.warner is not None:
            self.warner.warn(reason, detail)

    def admit(self, key: str, payload: bytes) -> wire.StateMessage | None:
        """The state if accepted, else None (counted under its reason)."""
        try:
            state = wire.decode_state(payload)
        except wire.WireError as exc:
            self._reject(exc.reason, f"{key}: {exc}")
            return None
        if state.id == self.own_id:
            self._reject("spoofed_own_id", f"{key}: claims this agent's id {state.id}")
            return None
        if wire.agent_id_of_state_key(key) != state.id:
            self._reject("key_mismatch", f"{key}: carries id {state.id}")
            return None
        now = self.clock()
        last = self._last.get(state.id)
        if last is not None and now - last[1] < self.forget_after_s:
            if state.seq <= last[0]:
                self._reject("replay", f"id {state.id}: seq {state.seq} after {last[0]}")
                return None
            if state.seq - last[0] > self.max_seq_jump:
                self._reject("seq_jump", f"id {state.id}: seq {state.seq} after {last[0]}")
                return None
        self._last[state.id] = (state.seq, now)
        self.accepted += 1
        return state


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
        self.callback_errors = 0
        try:
            self.session = zenoh.open(zenoh_config(settings))
        except zenoh.ZError as exc:
            raise BusConfigError(f"cannot open zenoh session: {exc}") from exc
        self._closed = False
        remote = zenoh.Locality.REMOTE  # our own puts are not peers
        self._state_pub = self.session.declare_publisher(
            wire.state_key(swarm, own_id), express=True
        )
        self._diag_pub = self.session.declare_publisher(wire.diag_key(swarm, own_id))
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
        ]

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        # zenoh's stubs leave these untyped
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        self._state_pub.undeclare()  # type: ignore[no-untyped-call]
        self._diag_pub.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]

    # --- out ---------------------------------------------------------------------------------

    def publish_state(self, state: wire.StateMessage) -> None:
        self._state_pub.put(wire.encode_state(state))

    def publish_diag(self, diag: wire.DiagMessage) -> None:
        self._diag_pub.put(wire.encode_diag(diag))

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


def parse_endpoints(values: Sequence[str] | None) -> tuple[str, ...]:
    """Flatten repeated or comma-separated endpoint flags."""
    out: list[str] = []
    for value in values or ():
        out.extend(v.strip() for v in value.split(",") if v.strip())
    return tuple(out)


def settings_from_flags(
    mode: str | None, listen: Sequence[str] | None, connect: Sequence[str] | None, config: Any
) -> BusSettings:
    if mode is None and not config:
        mode = "peer"
    return BusSettings(
        mode=mode,  # type: ignore[arg-type]  # checked in __post_init__
        listen=parse_endpoints(listen),
        connect=parse_endpoints(connect),
        config_file=Path(config) if config else None,
    )
