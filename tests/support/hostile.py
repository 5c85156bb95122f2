"""Hostile-message makers for fuzzing: well-formed MAVLink messages with hostile field values
(`hostile_message`), bus payloads no encoder of this schema sends (`forge_state`; an agent of
schema 3's JSON, `schema3_state` and `schema3_diag`) and a flood of hostile payloads on the swarm
bus (`flood`)."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from agent.bus import Bus, wire
from agent.mavlink.codec import Message, dialect

__all__ = ["flood", "forge_state", "hostile_message", "schema3_diag", "schema3_state"]

_HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, -1.0, 4.0, 10.0, 21196.0)
_COMMANDS = (400, 22, 21, 20, 176, 511, 512, 510, 520, 410, 519, 246, 65535)
_NOT_SEQ = [i for i in range(wire.STATE_SIZE) if not 5 <= i < 9]
"""Offsets of a binary state outside its sequence number (bytes 5..8)."""


def hostile_message(rng: np.random.Generator, target: int) -> Message:
    """A well-formed message for `target` with hostile or random field values (fuzzing)."""

    def f() -> float:
        return float(_HOSTILE_FLOATS[int(rng.integers(0, len(_HOSTILE_FLOATS)))])

    def i(low: int, high: int) -> int:
        return int(rng.integers(low, high))

    d = dialect
    kind = i(0, 10)
    if kind == 0:
        cmd = _COMMANDS[i(0, len(_COMMANDS))]
        return d.MAVLink_command_long_message(target, 1, cmd, 0, *(f() for _ in range(7)))
    if kind == 1:
        cmd = _COMMANDS[i(0, len(_COMMANDS))]
        return d.MAVLink_command_int_message(
            target, 1, i(0, 256), cmd, 0, 0, f(), f(), f(), f(),
            i(-(2**31), 2**31), i(-(2**31), 2**31), f(),
        )  # fmt: skip
    if kind == 2:
        return d.MAVLink_set_position_target_local_ned_message(
            0, target, 1, i(0, 30), i(0, 65536), *(f() for _ in range(11))
        )
    if kind == 3:
        return d.MAVLink_set_position_target_global_int_message(
            0, target, 1, i(0, 30), i(0, 65536), i(-(2**31), 2**31), i(-(2**31), 2**31),
            *(f() for _ in range(9)),
        )  # fmt: skip
    if kind == 4:
        names = (b"WPNAV_SPEED", b"GUID_TIMEOUT", b"PSC_JERK_XY", b"SIM_TAU_ATT", b"SYSID_THISMAV")
        name = names[i(0, len(names))] if i(0, 2) else rng.bytes(i(0, 17))
        return d.MAVLink_param_set_message(target, 1, name, f(), i(0, 11))
    if kind == 5:
        return d.MAVLink_param_request_read_message(target, 1, rng.bytes(i(0, 17)), i(-5, 40))
    if kind == 6:
        return d.MAVLink_set_mode_message(target, i(0, 256), i(0, 2**32))
    if kind == 7:
        return d.MAVLink_request_data_stream_message(target, 1, i(0, 256), i(0, 65536), i(0, 3))
    if kind == 8:
        return d.MAVLink_file_transfer_protocol_message(0, target, 1, list(rng.bytes(251)))
    return d.MAVLink_timesync_message(i(0, 2**62), i(-(2**62), 2**62))


def forge_state(real: wire.StateMessage, **codes: int) -> bytes:
    """The binary state of `real` with some fields replaced by raw wire codes (names of
    `wire.STATE_FIELDS`, e.g. x=10**9, flags=0x80, version=7): what no encoder would send."""
    codes_now = wire.STATE_STRUCT.unpack(wire.encode_state(real))
    fields = dict(zip(wire.STATE_FIELDS, codes_now, strict=True))
    unknown = set(codes) - set(fields)
    assert not unknown, f"no such state field(s): {sorted(unknown)}"
    fields.update(codes)
    return wire.STATE_STRUCT.pack(*fields.values())


def schema3_state(m: wire.StateMessage) -> bytes:
    """The state as an agent of schema 3 sent it (JSON): what a mismatched agent sends."""
    return _schema3(
        "state",
        {
            "id": m.id, "seq": m.seq, "t": m.time_boot_ms, "x": m.x, "y": m.y,
            "lat": m.lat_deg, "lon": m.lon_deg, "alt": m.alt_m, "V": m.speed,
            "psi": m.heading, "vx": m.vx, "vy": m.vy, "status": m.status, "mode": m.mode,
            "armed": m.armed,
        },
    )  # fmt: skip


def schema3_diag(m: wire.DiagMessage) -> bytes:
    """The diag as an agent of schema 3 sent it (JSON, one per tick)."""
    return _schema3(
        "diag",
        {
            "id": m.id, "seq": m.seq, "t": m.time_boot_ms, "status": m.status,
            "tick_ms": m.tick_ms, "solver_ms": m.solver_ms, "solver_status": m.solver_status,
            "slack": m.slack_used, "fallback": m.fallback, "active": m.active_constraints,
            "neighbours": list(m.visible_neighbours), "predicted": [list(p) for p in m.predicted],
            "missed": m.missed_deadlines, "rejected": dict(m.rejected),
            "u": list(m.command), "sp": list(m.setpoint), "so": m.safety_overrides,
            "sx": m.overridden,
        },
    )  # fmt: skip


def _schema3(kind: str, body: dict[str, object]) -> bytes:
    return json.dumps({"v": 3, "kind": kind, **body}, separators=(",", ":")).encode()


def flood(
    bus: Bus,
    swarm: str,
    victims: list[int],
    stop: threading.Event,
    captured: Callable[[], dict[int, wire.StateMessage]],
    rng: np.random.Generator,
    rate_hz: float = 500.0,
) -> int:
    """Publish hostile payloads on the victims' state keys until stopped: random bytes, real
    states with bits flipped, cut short or with out-of-range codes and reserved bits, schema 3's
    JSON and a future version, a diag, spoofed ids, replays of real states and forged far-ahead
    sequence numbers, about `rate_hz` a second. Returns how many were sent."""
    i = 0
    while not stop.is_set():
        i += 1
        k = victims[i % len(victims)]
        real = captured().get(k)
        choice = (i // len(victims)) % 9  # every victim gets every kind
        payload: bytes
        if real is None or choice == 0:
            payload = rng.bytes(int(rng.integers(0, 300)))
        elif choice == 1:  # a bit flipped (not in seq: that would be a well-formed spoof)
            flipped = bytearray(wire.encode_state(real))
            flipped[_NOT_SEQ[int(rng.integers(0, len(_NOT_SEQ)))]] ^= 1 << int(rng.integers(0, 8))
            payload = bytes(flipped)  # refused, or a replay of the real one
        elif choice == 2:  # a code out of range, or a reserved bit set
            payload = forge_state(real, x=2**31 - 1) if i % 2 else forge_state(real, flags=0x80)
        elif choice == 3:  # a mismatched agent: schema 3's JSON, or a version from the future
            payload = schema3_state(real) if i % 2 else forge_state(real, version=7)
        elif choice == 4:  # a replay of a real, already delivered state
            payload = wire.encode_state(real)
        elif choice == 5:  # forged far-ahead sequence number and position
            payload = wire.encode_state(replace(real, seq=real.seq + 10**6, x=0.0, y=0.0))
        elif choice == 6:
            payload = wire.encode_state(real)[: int(rng.integers(0, wire.STATE_SIZE))]
        elif choice == 7:  # another agent's id on this key
            payload = wire.encode_state(replace(real, id=k % wire.MAX_AGENT_ID + 1))
        else:
            payload = wire.encode_diag(
                wire.DiagMessage(k, i, 0, "guiding", 0.0, 0.0, "solved", False, False, 0, (), (), 0)
            )
        bus.put_raw(wire.state_key(swarm, k), payload)
        if i % 10 == 0:
            time.sleep(10.0 / rate_hz)  # pacing only: the payloads are not timed
    return i
