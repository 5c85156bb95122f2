"""The packed binary codec of the bulk messages, state and diag (layouts below; see
`agent.bus.wire`)."""

from __future__ import annotations

import math
import operator
import re
import struct
from collections.abc import Sequence
from dataclasses import replace
from typing import Any, Final

from agent.bus.wire.schema import (
    _JSON_VERSION,
    _REASON_NAME,
    _STATUSES,
    MAX_ABS_COORD_M,
    MAX_AGENT_ID,
    MAX_ALT_M,
    MAX_DIAG_MS,
    MAX_DIAG_TICKS,
    MAX_INPUT,
    MAX_PAYLOAD_BYTES,
    MAX_PREDICTED,
    MAX_SEQ,
    MAX_SPEED_MPS,
    MAX_TIME_BOOT_MS,
    MIN_AGENT_ID,
    MODE_CHARS,
    SCHEMA_VERSION,
    SOLVER_STATUSES,
    UNKNOWN_MODE,
    DiagMessage,
    StateMessage,
    WireError,
)

# --- binary: framing ---------------------------------------------------------------------------

STATE_TAG: Final = 0xA5
DIAG_TAG: Final = 0xA6
_KINDS: Final = {STATE_TAG: "state", DIAG_TAG: "diag"}


def _binary(payload: bytes | bytearray | memoryview, tag: int) -> bytes:
    """The payload, once its size, tag and version say it is a binary `tag` of this schema."""
    data = bytes(payload)
    kind = _KINDS[tag]
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(data)} bytes > {MAX_PAYLOAD_BYTES}")
    if not data:
        raise WireError("malformed", "empty payload")
    if data[0] == ord("{"):
        match = _JSON_VERSION.match(data)
        version = int(match[1]) if match else None
        if version == SCHEMA_VERSION:  # this schema's JSON: a mission or command, say
            raise WireError("wrong_kind", f"a JSON message; a {kind} of schema {version} is binary")
        raise WireError(
            "version",
            f"a JSON {kind} of schema version {'unknown' if version is None else version} "
            f"(an agent older than schema 4?); this build speaks the binary {kind} of schema "
            f"version {SCHEMA_VERSION}",
        )
    if data[0] not in _KINDS:
        raise WireError("malformed", f"not a meshswarm payload (first byte 0x{data[0]:02x})")
    if len(data) < 2:
        raise WireError("malformed", "truncated before the schema version")
    if data[1] != SCHEMA_VERSION:
        raise WireError("version", f"schema version {data[1]}, this build speaks {SCHEMA_VERSION}")
    if data[0] != tag:
        raise WireError("wrong_kind", f"kind {_KINDS[data[0]]!r}, expected {kind!r}")
    return data


# Integer units on the wire (what one count of the code is worth).
_CM: Final = 100.0
"""Positions and velocities: 1 cm, 1 cm/s."""
_DEG_E7: Final = 1.0e7
"""Latitude and longitude: 1e-7 deg (about 1.1 cm), as MAVLink's GLOBAL_POSITION_INT."""
_MM: Final = 1000.0
"""Altitude: 1 mm, as MAVLink."""
_HEADING: Final = 32767.0 / math.pi
"""Heading: pi / 32767 rad, about 9.6e-5 rad (0.0055 deg: 1 cm sideways at 100 m)."""
_US: Final = 1000.0
"""Tick and solve times: 1 microsecond."""
_HEADING_CODE: Final = 32767
_HEADING_BOUND: Final = math.pi + 1e-9


def _code(value: float, key: str, scale: float, bound: float, low: float | None = None) -> int:
    """A value checked finite and within [low (default -bound), bound], in wire units."""
    number = float(value)
    if not math.isfinite(number):
        raise WireError("non_finite", f"{key!r} is not finite")
    lowest = -bound if low is None else low
    if not lowest <= number <= bound:
        raise WireError("out_of_range", f"{key!r} = {number} outside [{lowest}, {bound}]")
    return round(number * scale)


def _quantum(value: float, scale: float) -> float:
    """What a receiver reads of `value` sent in units of 1/scale."""
    return round(float(value) * scale) / scale


def _heading_code(value: float) -> int:
    # round(pi * 32767 / pi) can come out one above 32767 by float error: clip within the range.
    code = _code(value, "heading", _HEADING, _HEADING_BOUND)
    return min(max(code, -_HEADING_CODE), _HEADING_CODE)


def _value(code: int, key: str, scale: float, bound: float, low: float | None = None) -> float:
    """The value of a wire code, refused outside [low (default -bound), bound]."""
    number = code / scale
    lowest = -bound if low is None else low
    if not lowest <= number <= bound:
        raise WireError("out_of_range", f"{key!r} = {number} outside [{lowest}, {bound}]")
    return number


def _agent_id(value: int, key: str = "id") -> int:
    if not MIN_AGENT_ID <= value <= MAX_AGENT_ID:
        raise WireError(
            "out_of_range", f"{key!r} = {value} outside [{MIN_AGENT_ID}, {MAX_AGENT_ID}]"
        )
    return value


def _uint(value: int, key: str, high: int) -> int:
    """An integer the sender puts in an unsigned field of at most `high`."""
    try:
        number = operator.index(value)  # ints and numpy's; no floats
    except TypeError:
        raise WireError("malformed", f"{key!r} must be an integer") from None
    if not 0 <= number <= high:
        raise WireError("out_of_range", f"{key!r} = {number} outside [0, {high}]")
    return number


def _enum(options: tuple[str, ...], value: str, key: str) -> int:
    try:
        return options.index(value)
    except ValueError:
        raise WireError("out_of_range", f"{key!r} = {value!r} is not one of {options}") from None


def _enum_value(options: tuple[str, ...], code: int, key: str) -> Any:
    if code >= len(options):
        raise WireError("out_of_range", f"{key!r} code {code} (there are {len(options)})")
    return options[code]


def _flags(value: int, known: int, key: str) -> int:
    if value & ~known:
        raise WireError("malformed", f"{key!r} has reserved bits set (0x{value:02x})")
    return value


# --- binary: the flight mode -------------------------------------------------------------------

_MODE_ALPHABET: Final = "\0ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.?"
"""40 symbols, the first padding: three of them fit a uint16 (40**3 = 64000 <= 65536), so 12
characters take 8 bytes (DEC's RADIX-50, narrowed to what mode names use)."""
_MODE_CODE: Final = {c: i for i, c in enumerate(_MODE_ALPHABET)}
_SENDABLE_MODE = re.compile(rf"[A-Z0-9_.?]{{1,{MODE_CHARS}}}")


def sendable_mode(mode: str) -> str:
    """The mode name as the state carries it: `agent.mavlink.modes.mode_label`'s names (upper
    case, digits, '_', '.'; a custom_mode number) and UNKNOWN_MODE pass; anything else (longer
    than MODE_CHARS, lower case, control characters) is UNKNOWN_MODE, as decoders have always
    shown a mode unfit to print: it is cosmetic."""
    return mode if _SENDABLE_MODE.fullmatch(mode) else UNKNOWN_MODE


def _pack_mode(mode: str) -> tuple[int, ...]:
    codes = [_MODE_CODE[c] for c in sendable_mode(mode)]
    codes += [0] * (MODE_CHARS - len(codes))
    return tuple(
        codes[i] * 1600 + codes[i + 1] * 40 + codes[i + 2] for i in range(0, MODE_CHARS, 3)
    )


def _unpack_mode(words: Sequence[int]) -> str:
    """The mode name of the state's words; UNKNOWN_MODE for a packing no encoder makes (a word
    beyond the alphabet, padding inside, nothing): the state still stands, as the position in it
    is what its peers' collision avoidance needs."""
    if any(w >= 64000 for w in words):
        return UNKNOWN_MODE
    text = "".join(_MODE_ALPHABET[c] for w in words for c in (w // 1600, w // 40 % 40, w % 40))
    return sendable_mode(text.rstrip("\0"))


# --- binary: state -----------------------------------------------------------------------------

# offset field          type  unit (resolution)
#   0    tag 0xA5        u8
#   1    schema version  u8    SCHEMA_VERSION
#   2    id              u8    1..250
#   3    status          u8    position in AgentStatus
#   4    flags           u8    bit 0 armed; the rest reserved (zero)
#   5    seq             u32
#   9    time_boot_ms    u32   ms
#  13    x               i32   cm (+-1000 km)
#  17    y               i32   cm
#  21    lat             i32   1e-7 deg
#  25    lon             i32   1e-7 deg
#  29    alt             i32   mm (+-100 km)
#  33    speed           u16   cm/s (<= 200 m/s)
#  35    heading         i16   pi/32767 rad (9.6e-5 rad), [-32767, 32767]
#  37    vx              i16   cm/s
#  39    vy              i16   cm/s
#  41    mode            4 x u16, three characters of _MODE_ALPHABET each (12, NUL-padded)
#  49    (end)
STATE_STRUCT: Final = struct.Struct("<BBBBBIIiiiiiHhhh4H")
STATE_FIELDS: Final = (
    "tag", "version", "id", "status", "flags", "seq", "time_boot_ms", "x", "y", "lat", "lon",
    "alt", "speed", "heading", "vx", "vy", "mode0", "mode1", "mode2", "mode3",
)  # fmt: skip
"""STATE_STRUCT's fields in order (tools that forge or dissect a state use them)."""
STATE_SIZE: Final = STATE_STRUCT.size
_ARMED: Final = 0x01


def quantise_state(m: StateMessage) -> StateMessage:
    """The state as every receiver decodes it: each quantity at its wire resolution (see the
    layout), the mode as `sendable_mode` says. Guidance reads x, y, vx, vy, speed and heading,
    all to 1 cm, 1 cm/s and 1e-4 rad: far below the GPS's own noise."""
    return replace(
        m,
        x=_quantum(m.x, _CM),
        y=_quantum(m.y, _CM),
        lat_deg=_quantum(m.lat_deg, _DEG_E7),
        lon_deg=_quantum(m.lon_deg, _DEG_E7),
        alt_m=_quantum(m.alt_m, _MM),
        speed=_quantum(m.speed, _CM),
        heading=min(max(round(m.heading * _HEADING), -_HEADING_CODE), _HEADING_CODE) / _HEADING,
        vx=_quantum(m.vx, _CM),
        vy=_quantum(m.vy, _CM),
        mode=sendable_mode(m.mode),
        armed=bool(m.armed),
    )


def encode_state(m: StateMessage) -> bytes:
    """STATE_SIZE bytes; WireError (a ValueError) on a value out of the schema's bounds."""
    return STATE_STRUCT.pack(
        STATE_TAG,
        SCHEMA_VERSION,
        _agent_id(m.id),
        _enum(_STATUSES, m.status, "status"),
        _ARMED if m.armed else 0,
        _uint(m.seq, "seq", MAX_SEQ),
        _uint(m.time_boot_ms, "time_boot_ms", MAX_TIME_BOOT_MS),
        _code(m.x, "x", _CM, MAX_ABS_COORD_M),
        _code(m.y, "y", _CM, MAX_ABS_COORD_M),
        _code(m.lat_deg, "lat", _DEG_E7, 90.0),
        _code(m.lon_deg, "lon", _DEG_E7, 180.0),
        _code(m.alt_m, "alt", _MM, MAX_ALT_M),
        _code(m.speed, "speed", _CM, MAX_SPEED_MPS, 0.0),
        _heading_code(m.heading),
        _code(m.vx, "vx", _CM, MAX_SPEED_MPS),
        _code(m.vy, "vy", _CM, MAX_SPEED_MPS),
        *_pack_mode(m.mode),
    )


def decode_state(payload: bytes | bytearray | memoryview) -> StateMessage:
    """Bytes -> StateMessage; raises WireError(reason) on anything not a valid state."""
    data = _binary(payload, STATE_TAG)
    if len(data) != STATE_SIZE:
        raise WireError("malformed", f"a state is {STATE_SIZE} bytes, got {len(data)}")
    (
        _, _, agent_id, status, flags, seq, boot_ms, x, y, lat, lon, alt, speed, heading, vx, vy,
        *mode,
    ) = STATE_STRUCT.unpack(data)  # fmt: skip
    _flags(flags, _ARMED, "flags")
    return StateMessage(
        id=_agent_id(agent_id),
        seq=seq,
        time_boot_ms=boot_ms,
        x=_value(x, "x", _CM, MAX_ABS_COORD_M),
        y=_value(y, "y", _CM, MAX_ABS_COORD_M),
        lat_deg=_value(lat, "lat", _DEG_E7, 90.0),
        lon_deg=_value(lon, "lon", _DEG_E7, 180.0),
        alt_m=_value(alt, "alt", _MM, MAX_ALT_M),
        speed=_value(speed, "speed", _CM, MAX_SPEED_MPS, 0.0),
        heading=_value(heading, "heading", _HEADING, _HEADING_BOUND),
        vx=_value(vx, "vx", _CM, MAX_SPEED_MPS),
        vy=_value(vy, "vy", _CM, MAX_SPEED_MPS),
        status=_enum_value(_STATUSES, status, "status"),
        mode=_unpack_mode(mode),
        armed=bool(flags & _ARMED),
    )


# --- binary: diag ------------------------------------------------------------------------------

# A diag payload: a header, the newest tick's predicted points and refusal counts, then one
# record per tick (oldest first).
#
# header (24 bytes)
#   0    tag 0xA6              u8
#   1    schema version        u8
#   2    id                    u8    1..250
#   3    ticks                 u8    records that follow, 1..255
#   4    interval_ms           u16   ms between this agent's diags
#   6    safety_overrides      u32   running count (as of the newest tick, like the three below)
#  10    slack_ticks           u32   running count
#  14    fallback_ticks        u32   running count
#  18    inaccurate_ticks      u32   running count
#  22    predicted points      u8    P
#  23    refusal reasons       u8    R (<= 64)
# then P x (i32 x, i32 y) cm; R x (u8 length, that many bytes of [a-z0-9_], u32 count);
# then per tick (37 bytes, then its neighbours)
#   0    time_boot_ms          u32   ms
#   4    seq                   u32
#   8    status                u8    position in AgentStatus
#   9    flags                 u8    bit 0 slack used, 1 fallback, 2 safety override; rest zero
#  10    solver_status         u8    position in SOLVER_STATUSES
#  11    active_constraints    u8
#  12    tick                  u32   us
#  16    solve                 u32   us
#  20    missed_deadlines      u32   running count
#  24    u_V, u_psi            2 x f32  m/s^2, rad/s (float32: 7 digits)
#  32    setpoint east, north  2 x i16  cm/s
#  36    visible neighbours    u8    K, then K x u8 agent ids
DIAG_HEAD: Final = struct.Struct("<BBBBHIIIIBB")
DIAG_TICK: Final = struct.Struct("<IIBBBBIIIffhhB")
_POINT: Final = struct.Struct("<ii")
_COUNT: Final = struct.Struct("<I")
_SLACK, _FALLBACK, _OVERRIDE = 0x01, 0x02, 0x04
_MAX_REASONS: Final = 64
_F32: Final = struct.Struct("<f")


def _f32(value: float) -> float:
    """What a receiver reads of a float32 field."""
    out: float = _F32.unpack(_F32.pack(value))[0]
    return out


def quantise_diags(batch: Sequence[DiagMessage]) -> tuple[DiagMessage, ...]:
    """A batch as every receiver decodes it (`decode_diags`): times to the microsecond, the
    command to float32, setpoints and predicted points to the centimetre; and what the payload
    carries once, as of the newest tick (its predicted points, refusal counts, running counts
    and interval), on every tick, the predicted points on the newest alone."""
    newest, last = batch[-1], len(batch) - 1
    return tuple(
        replace(
            m,
            tick_ms=_quantum(m.tick_ms, _US),
            solver_ms=_quantum(m.solver_ms, _US),
            predicted=tuple((_quantum(a, _CM), _quantum(b, _CM)) for a, b in newest.predicted)
            if i == last
            else (),
            rejected=dict(newest.rejected),
            command=(_f32(m.command[0]), _f32(m.command[1])),
            setpoint=(_quantum(m.setpoint[0], _CM), _quantum(m.setpoint[1], _CM)),
            safety_overrides=newest.safety_overrides,
            slack_ticks=newest.slack_ticks,
            fallback_ticks=newest.fallback_ticks,
            inaccurate_ticks=newest.inaccurate_ticks,
            interval_ms=newest.interval_ms,
            slack_used=bool(m.slack_used),
            fallback=bool(m.fallback),
            overridden=bool(m.overridden),
        )
        for i, m in enumerate(batch)
    )


def encode_diags(batch: Sequence[DiagMessage]) -> bytes:
    """One payload of one agent's ticks (oldest first, 1..MAX_DIAG_TICKS); what it carries once
    is taken from the newest (see `quantise_diags`). WireError on a value out of bounds."""
    if not 1 <= len(batch) <= MAX_DIAG_TICKS:
        raise WireError(
            "out_of_range", f"a diag carries 1..{MAX_DIAG_TICKS} ticks, not {len(batch)}"
        )
    newest = batch[-1]
    agent_id = _agent_id(newest.id)
    if any(m.id != agent_id for m in batch):
        raise WireError("malformed", "a diag carries the ticks of one agent")
    if len(newest.predicted) > MAX_PREDICTED:
        raise WireError("out_of_range", f"more than {MAX_PREDICTED} predicted points")
    if len(newest.rejected) > _MAX_REASONS:
        raise WireError("out_of_range", f"more than {_MAX_REASONS} refusal reasons")
    head = DIAG_HEAD.pack(
        DIAG_TAG, SCHEMA_VERSION, agent_id, len(batch),
        _uint(newest.interval_ms, "interval_ms", 0xFFFF),
        _uint(newest.safety_overrides, "safety_overrides", MAX_SEQ),
        _uint(newest.slack_ticks, "slack_ticks", MAX_SEQ),
        _uint(newest.fallback_ticks, "fallback_ticks", MAX_SEQ),
        _uint(newest.inaccurate_ticks, "inaccurate_ticks", MAX_SEQ),
        len(newest.predicted), len(newest.rejected),
    )  # fmt: skip
    parts = [head]
    for px, py in newest.predicted:
        parts.append(
            _POINT.pack(
                _code(px, "predicted", _CM, MAX_ABS_COORD_M),
                _code(py, "predicted", _CM, MAX_ABS_COORD_M),
            )
        )
    for reason, count in newest.rejected.items():
        name = reason.encode("ascii", "replace")
        if not _REASON_NAME.fullmatch(name):
            raise WireError("malformed", f"refusal reason {reason[:40]!r}")
        parts.append(bytes((len(name),)) + name + _COUNT.pack(_uint(count, "rejected", MAX_SEQ)))
    for m in batch:
        parts.append(_encode_tick(m))
    payload = b"".join(parts)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    return payload


def _encode_tick(m: DiagMessage) -> bytes:
    if len(m.visible_neighbours) > MAX_AGENT_ID:
        raise WireError("out_of_range", f"more than {MAX_AGENT_ID} neighbours")
    flags = (
        (_SLACK if m.slack_used else 0)
        | (_FALLBACK if m.fallback else 0)
        | (_OVERRIDE if m.overridden else 0)
    )
    return DIAG_TICK.pack(
        _uint(m.time_boot_ms, "time_boot_ms", MAX_TIME_BOOT_MS),
        _uint(m.seq, "seq", MAX_SEQ),
        _enum(_STATUSES, m.status, "status"),
        flags,
        _enum(SOLVER_STATUSES, m.solver_status, "solver_status"),
        _uint(m.active_constraints, "active_constraints", 0xFF),
        _code(m.tick_ms, "tick_ms", _US, MAX_DIAG_MS, 0.0),
        _code(m.solver_ms, "solver_ms", _US, MAX_DIAG_MS, 0.0),
        _uint(m.missed_deadlines, "missed_deadlines", MAX_SEQ),
        _finite(m.command[0], "u", MAX_INPUT),
        _finite(m.command[1], "u", MAX_INPUT),
        _code(m.setpoint[0], "sp", _CM, MAX_SPEED_MPS),
        _code(m.setpoint[1], "sp", _CM, MAX_SPEED_MPS),
        len(m.visible_neighbours),
    ) + bytes(_agent_id(k, "neighbours") for k in m.visible_neighbours)


def encode_diag(m: DiagMessage) -> bytes:
    """A diag payload of one tick (an agent sending every tick)."""
    return encode_diags((m,))


class _Reader:
    """Sequential reads of a payload; running out is "malformed", never struct.error."""

    def __init__(self, data: bytes, offset: int) -> None:
        self.data, self.offset = data, offset

    def take(self, layout: struct.Struct) -> tuple[Any, ...]:
        end = self.offset + layout.size
        if end > len(self.data):
            raise WireError("malformed", f"truncated at byte {self.offset} of {len(self.data)}")
        out = layout.unpack_from(self.data, self.offset)
        self.offset = end
        return out

    def raw(self, n: int) -> bytes:
        end = self.offset + n
        if end > len(self.data):
            raise WireError("malformed", f"truncated at byte {self.offset} of {len(self.data)}")
        out = self.data[self.offset : end]
        self.offset = end
        return out


def decode_diags(payload: bytes | bytearray | memoryview) -> tuple[DiagMessage, ...]:
    """Bytes -> the ticks of one diag payload, oldest first; WireError(reason) on anything not
    a valid diag."""
    r = _Reader(_binary(payload, DIAG_TAG), 0)
    (
        _, _, agent_id, ticks, interval_ms, overrides, slack, fallback, inaccurate, n_points,
        n_reasons,
    ) = r.take(DIAG_HEAD)  # fmt: skip
    _agent_id(agent_id)
    if ticks == 0:
        raise WireError("malformed", "a diag carries at least one tick")
    if n_reasons > _MAX_REASONS:
        raise WireError("out_of_range", f"{n_reasons} refusal reasons > {_MAX_REASONS}")
    predicted = tuple(
        (_value(x, "predicted", _CM, MAX_ABS_COORD_M), _value(y, "predicted", _CM, MAX_ABS_COORD_M))
        for x, y in (r.take(_POINT) for _ in range(n_points))
    )
    rejected: dict[str, int] = {}
    for _ in range(n_reasons):
        name = r.raw(r.raw(1)[0])
        if not _REASON_NAME.fullmatch(name):
            raise WireError("malformed", f"refusal reason {name[:40]!r}")
        if name.decode() in rejected:
            raise WireError("malformed", f"refusal reason {name.decode()!r} twice")
        rejected[name.decode()] = r.take(_COUNT)[0]
    out = []
    for i in range(ticks):
        (
            boot_ms, seq, status, flags, solver, active, tick_us, solve_us, missed, u_speed,
            u_heading, sp_east, sp_north, n_neighbours,
        ) = r.take(DIAG_TICK)  # fmt: skip
        _flags(flags, _SLACK | _FALLBACK | _OVERRIDE, "flags")
        neighbours = tuple(_agent_id(k, "neighbours") for k in r.raw(n_neighbours))
        out.append(
            DiagMessage(
                id=agent_id,
                seq=seq,
                time_boot_ms=boot_ms,
                status=_enum_value(_STATUSES, status, "status"),
                tick_ms=_value(tick_us, "tick_ms", _US, MAX_DIAG_MS, 0.0),
                solver_ms=_value(solve_us, "solver_ms", _US, MAX_DIAG_MS, 0.0),
                solver_status=_enum_value(SOLVER_STATUSES, solver, "solver_status"),
                slack_used=bool(flags & _SLACK),
                fallback=bool(flags & _FALLBACK),
                active_constraints=active,
                visible_neighbours=neighbours,
                predicted=predicted if i == ticks - 1 else (),
                missed_deadlines=missed,
                rejected=dict(rejected),
                command=(_finite(u_speed, "u", MAX_INPUT), _finite(u_heading, "u", MAX_INPUT)),
                setpoint=(
                    _value(sp_east, "sp", _CM, MAX_SPEED_MPS),
                    _value(sp_north, "sp", _CM, MAX_SPEED_MPS),
                ),
                safety_overrides=overrides,
                overridden=bool(flags & _OVERRIDE),
                slack_ticks=slack,
                fallback_ticks=fallback,
                inaccurate_ticks=inaccurate,
                interval_ms=interval_ms,
            )
        )
    if r.offset != len(r.data):
        raise WireError("malformed", f"{len(r.data) - r.offset} bytes after the last tick")
    return tuple(out)


def _finite(value: float, key: str, bound: float) -> float:
    """A float (sent, or read off the wire), refused if not finite or beyond +-bound."""
    value = float(value)
    if not math.isfinite(value):
        raise WireError("non_finite", f"{key!r} is not finite")
    if not -bound <= value <= bound:
        raise WireError("out_of_range", f"{key!r} = {value} outside [{-bound}, {bound}]")
    return value


def decode_diag(payload: bytes | bytearray | memoryview) -> DiagMessage:
    """The newest tick of a diag payload (the one with the predicted points)."""
    return decode_diags(payload)[-1]
