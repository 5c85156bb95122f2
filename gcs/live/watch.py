"""The GCS's MAVLink watch: what it last heard from each vehicle (`Vehicle`), over its own link
or through the vehicle's agent on the bus (`MavlinkWatch`). Decoding is agent.mavlink's."""

from __future__ import annotations

import contextlib
import math
import selectors
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import cast

from agent import frames
from agent.bus import wire
from agent.mavlink.codec import MavCodec, Message, RefusalLog, SigningConfig, dialect
from agent.mavlink.messages import gcs_heartbeat, own_state, packet_header, position_fix
from agent.mavlink.modes import mode_name

HELLO_EVERY_S = 2.0
"""GCS heartbeats keep the vehicles streaming to us."""
POSITION_RATE_HZ = 5.0
"""Position rate asked of a vehicle that sends the GCS none (one a guidance tick)."""


@dataclass
class Vehicle:
    """What the GCS last heard from one vehicle (over MAVLink, or through its agent)."""

    xyz: tuple[float, float, float] | None = None
    speed: float = 0.0
    heading: float = 0.0
    time_boot_ms: int = 0
    mode: str = wire.UNKNOWN_MODE
    armed: bool = False
    heard_at: float = -math.inf
    position_at: float = -math.inf
    """When the last position came (wall clock)."""
    system_id: int | None = None
    """MAVLink system id, from the vehicle's first heartbeat on the GCS's own link; watched
    through the bus: the agent's id, once the agent has heard its vehicle (agent k flies, and
    takes telemetry only from, system id k)."""
    via_bus: bool = False
    """Watched through its agent's state on the bus: no MAVLink link of the GCS's own (so
    `system_id` is the agent's word, not heard by the GCS)."""


DECODED_MESSAGES = frozenset(
    {dialect.MAVLINK_MSG_ID_HEARTBEAT, dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
)
"""What `MavlinkWatch` reads; any other message only says that the link is alive."""
_POLL_BATCH = 64
"""Datagrams read from one socket before the others get their turn."""


class MavlinkWatch:
    """One UDP socket per vehicle (system 255, component 190), all registered once on one
    selector. Only heartbeats and positions are decoded (`DECODED_MESSAGES`): a datagram of one
    other packet counts as link activity from its header alone, which at 50 vehicles saves most
    of the watch's CPU. `bus_watched` vehicles have no socket: their agents' states fill them
    (`apply_state`).

    `signing`: vehicle k's MAVLink 2 signing, by id. A signed link signs the GCS's heartbeats
    and stream requests, and takes from the vehicle only validly signed packets (also for link
    activity: a forged packet cannot keep a lost vehicle looking alive); refusals are counted
    in `refusals`. Without a key for it, a vehicle is read as it comes, signed or not (the
    built-in SITL streams a signed vehicle's telemetry to an unsigned ground station too, but
    refuses its stream requests)."""

    def __init__(
        self,
        addresses: dict[int, tuple[str, int]],
        origin: frames.GeoPoint,
        *,
        bus_watched: Iterable[int] = (),
        signing: Mapping[int, SigningConfig] | None = None,
    ) -> None:
        self.origin = origin
        self.vehicles = {k: Vehicle() for k in addresses}
        self.vehicles.update({k: Vehicle(via_bus=True) for k in bus_watched})
        self.events: list[tuple[int, str]] = []
        """(id, text) of mode and arming changes since the last `take_events`."""
        self._links: dict[socket.socket, tuple[int, tuple[str, int], MavCodec]] = {}
        self._codecs: dict[int, MavCodec] = {}
        self._selector = selectors.DefaultSelector()
        for k, address in addresses.items():
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)  # each ready socket is read until it is empty
            self._codecs[k] = MavCodec(255, 190, (signing or {}).get(k), time.time)
            self._links[sock] = (k, address, self._codecs[k])
            self._selector.register(sock, selectors.EVENT_READ, k)
        self._last_hello = -math.inf
        self.refusals = {k: RefusalLog() for k in self._codecs}
        """Packets each vehicle's signing refused."""

    def close(self) -> None:
        self._selector.close()
        for sock in self._links:
            sock.close()

    def hello(self, now: float) -> None:
        """Every HELLO_EVERY_S: a GCS heartbeat to each vehicle, and a position stream request
        to a vehicle that is heard but sends none on this link (an autopilot whose stream rates
        are per link). Never asked otherwise: the built-in SITL's rates are per vehicle, and a
        request from the GCS would change its agent's telemetry too."""
        if now - self._last_hello < HELLO_EVERY_S:
            return
        self._last_hello = now
        heartbeat = gcs_heartbeat()
        for sock, (k, address, codec) in self._links.items():
            v = self.vehicles[k]
            out = [heartbeat]
            if v.system_id is not None and now - v.position_at > 2.0 * HELLO_EVERY_S:
                out.append(
                    dialect.MAVLink_command_long_message(
                        v.system_id, 1, dialect.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                        dialect.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1e6 / POSITION_RATE_HZ,
                        0, 0, 0, 0, 0,
                    )
                )  # fmt: skip
            for msg in out:
                with contextlib.suppress(OSError):  # e.g. nobody there yet: the next hello retries
                    sock.sendto(codec.encode(msg), address)

    def poll(self, timeout_s: float, now: Callable[[], float]) -> bool:
        """Read what arrives within timeout_s (reading on while more comes, for at most about
        timeout_s more of the clock `now`); True if any position changed."""
        moved = False
        if not self._links:  # every vehicle watched through the bus: the poll's pace is all
            time.sleep(timeout_s)
            return False
        events = self._selector.select(timeout_s)
        # Keep the loop's pace under a flood: what is left waits in the kernel for the next poll.
        deadline = now() + timeout_s
        while events:
            t = now()
            for key, _ in events:
                sock = cast(socket.socket, key.fileobj)
                k = key.data
                for _ in range(_POLL_BATCH):
                    try:
                        data = sock.recv(4096)
                    except BlockingIOError:
                        break
                    except OSError:  # ICMP port unreachable from an earlier hello
                        continue
                    moved |= self.receive(k, data, t)
            if now() > deadline:
                break
            events = self._selector.select(0.0)
        return moved

    def receive(self, k: int, data: bytes, now: float) -> bool:
        """One datagram from vehicle k's link; True if it moved the vehicle. A datagram of
        exactly one packet the watch does not read is not decoded (the built-in SITL sends one
        packet a datagram); anything else is, in full."""
        header = packet_header(data)
        v = self.vehicles[k]
        codec = self._codecs[k]
        if (
            header is not None
            and header.size == len(data)
            and header.msg_id not in DECODED_MESSAGES
        ):
            refusal = codec.check(data)  # a signature is checked without decoding the payload
            if refusal is not None:
                self.refusals[k].add(Counter({refusal: 1}))
            elif v.system_id is not None and header.system == v.system_id:
                v.heard_at = now  # as _apply: only the vehicle's own messages count
            return False
        moved = False
        result = codec.decode(data)
        if result.refused:
            self.refusals[k].add(result.refused)
        for msg in result.messages:
            moved |= self._apply(v, k, msg, now)
        return moved

    def _apply(self, v: Vehicle, k: int, msg: Message, now: float) -> bool:
        kind = msg.get_type()
        source = int(msg.get_srcSystem())
        if v.system_id is None:
            # The vehicle is whoever first sends an autopilot's heartbeat on this link.
            if kind != "HEARTBEAT" or int(msg.type) == dialect.MAV_TYPE_GCS:
                return False
            if int(msg.autopilot) == dialect.MAV_AUTOPILOT_INVALID:
                return False
            v.system_id = source
        elif source != v.system_id:
            return False  # another system on the same link (a GCS, a companion computer)
        v.heard_at = now
        if kind == "HEARTBEAT":
            armed = bool(msg.base_mode & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            self._set_mode(v, k, mode_name(msg), armed)
        elif kind == "GLOBAL_POSITION_INT":
            fix = position_fix(msg)
            if fix is None:
                return False
            state = own_state(fix, None, self.origin)  # the agent's own reading of it
            v.xyz = (state.x, state.y, state.up)
            v.speed, v.heading, v.time_boot_ms = state.speed, state.heading, state.time_boot_ms
            v.position_at = now
            return True
        return False

    def _set_mode(self, v: Vehicle, k: int, mode: str, armed: bool) -> None:
        if mode != v.mode:
            self.events.append((k, f"mode {v.mode} -> {mode}"))
        if armed != v.armed:
            self.events.append((k, "armed" if armed else "disarmed"))
        v.mode, v.armed = mode, armed

    def apply_state(self, state: wire.StateMessage, now: float) -> bool:
        """An agent's state, for a vehicle watched through the bus; True if it moved it."""
        v = self.vehicles.get(state.id)
        if v is None or not v.via_bus or state.status == "failsafe_telemetry":
            return False  # not bus-watched, or the agent's own link is down: a stale position
        if state.mode != wire.UNKNOWN_MODE:  # the agent has heard its vehicle's heartbeat
            self._set_mode(v, state.id, state.mode, state.armed)
            # The launcher starts a bus-watched vehicle's agent without --target-system: the
            # vehicle it heard is system id k.
            v.system_id = state.id
        v.heard_at = now
        v.xyz = (state.x, state.y, state.alt_m - self.origin.alt_m)
        v.speed, v.heading, v.time_boot_ms = state.speed, state.heading, state.time_boot_ms
        return True

    def system_ids(self) -> dict[int, int]:
        """The MAVLink system id of every vehicle heard on its own link, by agent id."""
        return {
            k: v.system_id
            for k, v in self.vehicles.items()
            if v.system_id is not None and not v.via_bus
        }

    def send(self, k: int, msg: Message) -> bool:
        """Send one message to vehicle k on the GCS's own link (signed where the link is);
        False if the GCS has no link to it."""
        for sock, (j, address, codec) in self._links.items():
            if j == k:
                with contextlib.suppress(OSError):
                    sock.sendto(codec.encode(msg), address)
                    return True
        return False

    def system_id(self, k: int) -> int | None:
        v = self.vehicles.get(k)
        return v.system_id if v is not None else None

    def take_events(self) -> list[tuple[int, str]]:
        out, self.events = self.events, []
        return out
