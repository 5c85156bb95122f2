"""Hostile-message makers for fuzzing: well-formed MAVLink messages with hostile field values
(`hostile_message`) and a flood of hostile payloads on the swarm bus (`flood`)."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from agent.bus import Bus, wire
from agent.mavlink.codec import Message, dialect

__all__ = ["flood", "hostile_message"]

_HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1.0, -1.0, 4.0, 10.0, 21196.0)
_COMMANDS = (400, 22, 21, 20, 176, 511, 512, 510, 520, 410, 519, 246, 65535)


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
        names = (b"WPNAV_SPEED", b"GUID_TIMEOUT", b"PSC_JERK_XY", b"SIM_TAU_TRK", b"SYSID_THISMAV")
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


def flood(
    bus: Bus,
    swarm: str,
    victims: list[int],
    stop: threading.Event,
    captured: Callable[[], dict[int, wire.StateMessage]],
    rng: np.random.Generator,
    rate_hz: float = 500.0,
) -> int:
    """Publish hostile payloads on the victims' state keys until stopped: random bytes, NaN,
    wrong types, kinds and versions, spoofed ids, replays of real states and forged far-ahead
    sequence numbers, about `rate_hz` a second. Returns how many were sent."""
    i = 0
    version = f'"v":{wire.SCHEMA_VERSION}'
    while not stop.is_set():
        i += 1
        k = victims[i % len(victims)]
        real = captured().get(k)
        choice = i % 8
        payload: bytes
        if real is None or choice == 0:
            payload = rng.bytes(int(rng.integers(0, 300)))
        elif choice == 1:
            payload = wire.encode_state(real).replace(b'"x":', b'"x":NaN,"q":', 1)
        elif choice == 2:
            payload = f'{{{version},"kind":"state","id":"one"}}'.encode()
        elif choice == 3:
            payload = wire.encode_state(real).replace(version.encode(), b'"v":7')
        elif choice == 4:  # a replay of a real, already delivered state
            payload = wire.encode_state(real)
        elif choice == 5:  # forged far-ahead sequence number and position
            payload = wire.encode_state(replace(real, seq=real.seq + 10**6, x=0.0, y=0.0))
        elif choice == 6:
            payload = b"[" * 5000
        else:
            payload = wire.encode_diag(
                wire.DiagMessage(k, i, 0, "guiding", 0.0, 0.0, "x", False, False, 0, (), (), 0)
            )
        bus.put_raw(wire.state_key(swarm, k), payload)
        if i % 10 == 0:
            time.sleep(10.0 / rate_hz)  # pacing only: the payloads are not timed
    return i
